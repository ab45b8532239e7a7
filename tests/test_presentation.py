"""The needle's presentation pose (core.control.presentation) on a trial's own start pose."""

import dataclasses

import numpy as np
import pytest

from core.control.presentation import (PresentParams, arc_points, ball_points, present_target, ridge_clearance_m,
                                       tool_clearance_m, view_margin_px)
from core.control.subtasks import site_frame
from core.control.workspace import Reach
from core.geometry import transform_points
from core.scenario import CameraConfig, Scenario
from core.sim.dvrk import default_T_world_base
from core.sim.trial import START_ASIDE_WORLD, trial_workspace
from core.sim.world import make_scene, rig_from_camera
from test_subtasks import make_plan

CLOSE = CameraConfig(distance_mm=256.0, focal_px=1773.0, baseline_mm=62.0, tilt_deg=32.0)
FAR = CameraConfig(distance_mm=450.0, focal_px=1400.0, baseline_mm=45.0, tilt_deg=25.0)


def start(camera: CameraConfig, seed: int, radius_mm: float = 13.6):
    """The trial's start (core.sim.trial.build_sim): g1 holding the needle beside the wound;
    the rig, plan, reach, g1's and g2's poses (left frame) and the needle's points (world)."""
    sc = dataclasses.replace(Scenario(), camera=camera,
                             needle=dataclasses.replace(Scenario().needle, radius_mm=radius_mm))
    scene = make_scene(sc, np.random.default_rng(seed))
    rig = rig_from_camera(camera)
    T_world_g1 = next(g.T_world_tool for g in scene.grippers if g.name == "g1").copy()
    T_world_g1[:3, 3] += START_ASIDE_WORLD
    needle_world = scene.needle.points_world(100) + START_ASIDE_WORLD
    reach = Reach({n: rig.T_left_world @ default_T_world_base(n) for n in ("g1", "g2")}, trial_workspace())
    T_left_g2 = rig.T_left_world @ next(g.T_world_tool for g in scene.grippers if g.name == "g2")
    return rig, make_plan(rig.T_left_world, 6), reach, rig.T_left_world @ T_world_g1, T_left_g2, needle_world


def margin_px(rig, P_world) -> float:
    """The needle's smallest distance from an edge of either image (px), by the rig's own
    projections (not the module's)."""
    K = rig.intrinsics
    out = np.inf
    for uv in (rig.project_left(P_world), rig.project_right(P_world)):
        out = min(out, float(np.min([uv[:, 0], K.width - 1 - uv[:, 0], uv[:, 1], K.height - 1 - uv[:, 1]])))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_close_rig_presents_the_needle_inside_both_images(seed):
    rig, plan, reach, T_g1, T_g2, needle = start(CLOSE, seed)
    p = PresentParams()
    assert margin_px(rig, needle) < 0.0  # the start pose: the needle partly off the right image
    pr = present_target(rig, plan, 1, T_g1, T_g1[None, :3, 3], reach, p, T_left_other=T_g2, reach_m=2 * 0.0136)
    # the ball the model rests on (the needle anywhere within 2 r of g1's jaw) gains the most
    # margin the constraints allow; the needle itself is then well inside both images
    assert pr is not None and pr.margin_before_px < 0.0 and pr.margin_after_px > pr.margin_before_px + 250.0
    move_left = pr.T_left_tool[:3, 3] - T_g1[:3, 3]
    assert np.allclose(pr.T_left_tool[:3, :3], T_g1[:3, :3])  # a translation: the grasp is kept
    moved = needle + rig.T_world_left[:3, :3] @ move_left
    assert margin_px(rig, moved) >= p.margin_px
    # the ball the prediction rests on holds the needle (every point within 2 r of the grasp)
    d = np.linalg.norm(transform_points(rig.T_left_world, needle) - T_g1[:3, 3], axis=1)
    assert d.max() <= 2 * 0.0136 + 1e-6
    # reachable, never lower, and clear of the ridge (or no nearer than it was)
    assert reach.miss("g1", pr.T_left_tool[:3, 3]) == 0.0
    assert move_left @ site_frame(plan, 1)[:3, 2] >= -1e-9
    c0, c1 = T_g1[None, :3, 3], pr.T_left_tool[None, :3, 3]
    assert c1[0, 2] >= c0[0, 2] - 1e-9  # no nearer the camera
    ridge = [ridge_clearance_m(plan, c) - 2 * 0.0136 for c in (c0, c1)]  # the ball's: its centre's less 2 r
    assert ridge[1] >= min(ridge[0], p.clearance_m) - 1e-9
    g2 = [tool_clearance_m(T_g2, p.shaft_m, c) for c in (c0, c1)]  # g1's jaw from g2's jaw and shaft
    assert g2[1] >= min(g2[0], p.tool_clearance_m) - 1e-9


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_far_rig_needs_no_presentation_or_gets_a_good_one(seed):
    rig, plan, reach, T_g1, T_g2, needle = start(FAR, seed, radius_mm=12.7)
    p = PresentParams()
    assert margin_px(rig, needle) >= p.margin_px  # the default-like setup sees it at the start
    ball = ball_points(T_g1[:3, 3], 2 * 0.0127)
    pr = present_target(rig, plan, 1, T_g1, T_g1[None, :3, 3], reach, p, T_left_other=T_g2, reach_m=2 * 0.0127)
    before = float(view_margin_px(rig, ball))
    if before >= p.margin_px:
        assert pr is None  # a good view is left alone
    else:
        assert pr is not None and pr.margin_after_px >= p.margin_px
        moved = needle + rig.T_world_left[:3, :3] @ (pr.T_left_tool[:3, 3] - T_g1[:3, 3])
        assert margin_px(rig, moved) >= p.margin_px


def test_view_margin_matches_the_rig_projection():
    rig = rig_from_camera(CLOSE)
    P_world = np.random.default_rng(0).uniform(-0.05, 0.05, (50, 3))
    got = float(view_margin_px(rig, transform_points(rig.T_left_world, P_world)))
    assert got == pytest.approx(margin_px(rig, P_world), abs=1e-6)


def first_estimate(present: bool, seed: int = 503, until_found: bool = False):
    """A close-camera dev setup (dev seed 503's draw, the camera 256 mm away) run with the
    real perception up to its first pre-insertion estimate (or the first found one):
    (present events, estimate events, the trial)."""
    from console.weights import load_needle_segmenter, shipped_corrections
    from core.perception import PipelinePerception
    from core.sim.bench import trial_config
    from core.sim.streams import stream
    from core.sim.trial import SimTrial
    from core.sim.trial_scenarios import TrialRanges, draw_trial_scenario
    from core.control import machine as m

    s = stream("dev").seed(seed)
    sc = draw_trial_scenario(Scenario(), TrialRanges(), s)
    sc = dataclasses.replace(sc, camera=dataclasses.replace(sc.camera, distance_mm=256.0))
    cfg = trial_config("stitch2")
    if not present:
        cfg = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, present=None))
    seg = load_needle_segmenter()
    run = SimTrial(sc, cfg, s, lambda rig, r: PipelinePerception.default(rig, sc.camera.distance_m, seg, r),
                   corrections=shipped_corrections())
    for _ in range(40):
        evs = run.step()
        if any(e.kind == "needle_estimate" and (e.data["success"] or not until_found) for e in evs) \
                or run.finished or run.state.phase is not m.Phase.PRE_INSERTION and run.events[-1].kind == "failure":
            break
    kinds = lambda k: [e for e in run.events if e.kind == k]  # noqa: E731
    return kinds("present"), kinds("needle_estimate"), run


@pytest.mark.slow
def test_presenting_the_needle_finds_the_first_estimate_a_close_camera_missed():
    # without a presentation the needle is mostly off the right image: no estimate
    pres, ests, _ = first_estimate(present=False)
    assert pres == [] and ests and not any(e.data["success"] for e in ests)
    # with it, g1 carries the needle into both views once no estimate was found, and there it is
    pres, ests, run = first_estimate(present=True, until_found=True)
    assert len(pres) == 1 and pres[0].data["subtask"] == "PRE_INSERTION" and pres[0].data["margin_before_px"] < 0
    assert pres[0].data["reason"].startswith("no needle estimate")
    missed = [e for e in ests if e.t_s <= pres[0].t_s]
    assert missed and not any(e.data["success"] for e in missed)
    found = [e for e in ests if e.t_s > pres[0].t_s]
    assert found and found[0].data["success"] and found[0].data["truth"]["tip_err_mm"] < 2.0
    # and the pre-insertion goes on from that estimate, unasked
    assert [e.data["outcome"] for e in run.events if e.kind == "subtask"] == ["ok"]
    assert not any(e.kind in ("review", "failure") for e in run.events)


def test_a_pause_during_the_presentation_holds_and_resume_presents_again():
    from core.control import machine as m
    from core.robot import OperatingState
    from core.scenario import ErrorsConfig, WoundConfig
    from test_trial import new_run, step_paused_mid_motion

    from core.needle.pose import NeedleNotFound
    from test_trial import TruthPerception

    class MissesFirst(TruthPerception):  # the first estimate finds no needle
        def needle(self, frames, config, rng, cancelled=lambda: False, held=None, more=None):
            reading = super().needle(frames, config, rng, cancelled, held)
            return reading if self.calls > 1 else dataclasses.replace(reading, result=NeedleNotFound("not seen"))

    sc = Scenario(camera=CLOSE, wound=WoundConfig(sutures=2), errors=ErrorsConfig.off())
    trial = new_run(scenario=sc, perception=MissesFirst())
    trial.controller.config = dataclasses.replace(trial.controller.config, estimate_tries=1)
    while trial.state.phase is not m.Phase.PRE_INSERTION:
        trial.step()
    run, sim = trial.controller, trial.sim.dvrk
    evs = step_paused_mid_motion(run)  # the console's pause arrives mid-presentation
    assert [e.kind for e in evs] == ["needle_estimate", "present", "pause", "transition"]
    evs = evs[1:]
    assert evs[0].data["reason"].startswith("no needle estimate (not seen)")
    assert run.state.phase is m.Phase.PAUSED and run.state.interrupted is m.Phase.PRE_INSERTION
    assert all(run.robot.arm(n).operating_state() is OperatingState.PAUSED for n in ("g1", "g2"))
    still = sim.true_T_world_tool("g1")
    sim.step(0.5)
    assert np.allclose(still, sim.true_T_world_tool("g1"))  # it holds, short of the goal
    goal = np.array(evs[0].data["target_left_mm"]) / 1000.0
    assert np.linalg.norm(run._tool_left("g1")[:3, 3] - goal) > 0.002
    run.submit(m.Resume("ann"))
    evs = run.step()  # the interrupted step from its start: measure (here it is found) and go on
    ests = [e for e in evs if e.kind == "needle_estimate"]
    assert ests and ests[0].data["success"] and not any(e.kind == "present" for e in evs)
    assert [e.data["outcome"] for e in evs if e.kind == "subtask"] == ["ok"]
