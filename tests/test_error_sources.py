"""Each error source of a real setup is applied where it should be, and only there."""

import dataclasses
import math

import numpy as np
import pytest

from core.control import machine as m
from core.control.reach import Workspace, check_plan
from core.control.subtasks import Step
from core.geometry import invert_T
from core.metrics import table_row
from core.scenario import ErrorsConfig, Scenario, WoundConfig
from core.sim import physics as ph
from core.sim.streams import DEVELOPMENT, REPORTING, TRAINING, SPAN
from core.sim.trial import TRIAL_ARM_CONFIG, build_sim
from core.sim.trial_scenarios import TrialRanges, draw_trial_scenario
from test_subtasks import make_plan

OFF = ErrorsConfig.off()


def only(**kw) -> Scenario:
    return Scenario(wound=WoundConfig(sutures=2), errors=dataclasses.replace(OFF, **kw))


def test_defaults_are_on_and_off_is_exact():
    assert Scenario().errors.handeye_mm > 0 and Scenario().errors.tissue_shift_mm > 0
    sim = build_sim(only(), 5, corrections=None)
    for arm in ("g1", "g2"):
        assert np.array_equal(sim.robot.T_left_base(arm), sim.camera.rig.T_left_world @ sim.dvrk.T_world_base(arm))
    assert sim.perceived_rig.baseline_m == sim.camera.rig.baseline_m
    assert sim.world.state.needle.radius_m == pytest.approx(sim.nominal_radius_m)


def test_handeye_error_is_in_the_controllers_registration_only():
    sim = build_sim(only(handeye_mm=1.0, handeye_deg=0.2), 5, corrections=None)
    for arm in ("g1", "g2"):
        true = sim.camera.rig.T_left_world @ sim.dvrk.T_world_base(arm)
        told = sim.robot.T_left_base(arm)
        E = invert_T(true) @ told  # the error, in the base frame
        assert np.linalg.norm(E[:3, 3]) == pytest.approx(0.001, rel=1e-6)
        angle = math.degrees(math.acos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)))
        assert angle == pytest.approx(0.2, rel=1e-3)


def test_the_registration_shares_the_stereo_scale_at_the_site():
    from core.sim.errors import stereo_scale

    sim = build_sim(only(stereo_baseline_pct=1.0, stereo_rot_deg=0.05), 5, corrections=None)
    rig = sim.camera.rig
    site = (rig.T_left_world @ np.array([0.0, 0.0, 0.01, 1.0]))[:3]
    k = stereo_scale(rig, sim.errors, site)
    assert abs(k - 1) > 0.005
    for arm in ("g1", "g2"):
        true = rig.T_left_world @ sim.dvrk.T_world_base(arm)
        shift = sim.robot.T_left_base(arm)[:3, 3] - true[:3, 3]
        assert np.allclose(shift, (k - 1) * site)
        assert np.allclose(sim.robot.T_left_base(arm)[:3, :3], true[:3, :3])


def test_needle_radius_is_known_only_nominally():
    sc = only(needle_radius_mm=0.3)
    sim = build_sim(sc, 5, corrections=None)
    assert sim.nominal_radius_m == pytest.approx(sc.needle.radius_m)
    assert abs(sim.world.state.needle.radius_m - sc.needle.radius_m) == pytest.approx(0.0003, abs=1e-9)


def test_stereo_calibration_error_perception_rig_and_rendered_right_image():
    from core.scenario import NoiseConfig

    def sc(**kw):
        return dataclasses.replace(only(**kw), noise=NoiseConfig(sensor_sigma=0.0))

    exact = build_sim(sc(), 5, corrections=None)
    off = build_sim(sc(stereo_baseline_pct=1.0, stereo_rect_px=2.0), 5, corrections=None)
    assert abs(off.perceived_rig.baseline_m / off.camera.rig.baseline_m - 1) == pytest.approx(0.01)
    # the rendering rig is the true one
    assert off.camera.rig.baseline_m == exact.camera.rig.baseline_m
    assert np.array_equal(off.camera.rig.T_world_left, exact.camera.rig.T_world_left)
    a, b = exact.camera.grab(1)[0], off.camera.grab(1)[0]
    assert np.array_equal(a.left, b.left)  # the left image is untouched
    assert not np.array_equal(a.right, b.right)
    dy = off.errors.right_shift_px[1]
    assert abs(dy) == 2.0 and off.errors.right_shift_px[0] == 0.0
    k = int(dy)  # the right image's content moved by dy rows
    ra, rb = a.right.astype(int), b.right.astype(int)
    if k > 0:
        assert np.abs(rb[k:] - ra[:-k]).max() <= 1
    else:
        assert np.abs(rb[:k] - ra[-k:]).max() <= 1


def test_slip_turns_the_needle_about_the_pinched_point():
    sim = build_sim(only(), 5, corrections=None)
    w = sim.world.state
    T_tool = sim.dvrk.true_T_world_tool("g1")
    res = ph.grasp_check(T_tool, w.needle.T_world_needle, w.needle.radius_m, w.needle.arc_rad)
    w2 = ph.slip_in_jaw(w, "g1", T_tool, math.radians(5.0))
    assert not np.allclose(w2.T_tool_needle, w.T_tool_needle)
    res2 = ph.grasp_check(T_tool, w2.needle.T_world_needle, w2.needle.radius_m, w2.needle.arc_rad)
    assert res2.caught and res2.depth_m == pytest.approx(res.depth_m, abs=1e-6)  # the pinch holds
    moved = np.linalg.norm(w2.needle.tip - w.needle.tip)
    assert 0.0005 < moved < 0.004
    assert ph.slip_in_jaw(w, "g1", T_tool, 0.0) is w


def test_slip_under_load_is_applied_at_insertion_start():
    def needle_after_insert_start(scenario):
        sim = build_sim(scenario, 5, corrections=None)
        sim.world.begin(m.Phase.INSERTION, 1, None)
        before = sim.world.state.T_tool_needle.copy()
        sim.world.after_step(Step("touch", (), "insert_start", "g1"))
        return before, sim.world.state.T_tool_needle

    b, a = needle_after_insert_start(only())
    assert np.array_equal(a, b)
    b, a = needle_after_insert_start(only(slip_load_deg=3.0))
    assert not np.allclose(a, b)


def test_tissue_shift_moves_the_pad_under_the_camera_and_arms():
    sim = build_sim(only(tissue_shift_mm=1.0), 5, corrections=None)
    T_left_world0 = sim.camera.rig.T_left_world.copy()
    tool_left0 = sim.camera.rig.T_left_world @ sim.dvrk.true_T_world_tool("g2")
    told0 = sim.robot.T_left_base("g2")
    sim.world._shift_tissue()
    d = sim.world.shift_world_m
    assert np.linalg.norm(d) == pytest.approx(0.001) and d[2] == 0.0
    # the pad's origin is seen moved by d; the arms relative to the camera have not moved
    origin = np.array([0, 0, 0, 1.0])
    seen = (sim.camera.rig.T_left_world @ origin)[:3] - (T_left_world0 @ origin)[:3]
    assert np.allclose(seen, T_left_world0[:3, :3] @ d)
    assert np.allclose(sim.camera.rig.T_left_world @ sim.dvrk.true_T_world_tool("g2"), tool_left0)
    assert np.array_equal(sim.robot.T_left_base("g2"), told0)


def test_reach_check_refuses_a_pull_outside_the_workspace():
    from core.sim.world import rig_from_camera

    rig = rig_from_camera(Scenario().camera)
    sim = build_sim(only(), 5, corrections=None)
    plan = make_plan(rig.T_left_world, 6)
    tb = {a: sim.robot.T_left_base(a) for a in ("g1", "g2")}
    lo, hi = TRIAL_ARM_CONFIG.workspace_min, TRIAL_ARM_CONFIG.workspace_max
    assert check_plan(plan, tb, Workspace({"g1": lo, "g2": lo}, {"g1": hi, "g2": hi})) == {}
    small = Workspace({"g1": lo, "g2": (-0.03, -0.03, -0.26)}, {"g1": hi, "g2": (0.03, 0.03, -0.03)})
    refused = check_plan(plan, tb, small)
    # the dry run finds the first subtask that leaves g2's small box (the long pulls are
    # finished by regrasps, but g2 cannot hold the thread or hand over from that box)
    assert refused and all("g2's" in r.reason for r in refused.values())


def _truth_run(seed=0):
    from test_trial import new_run

    return new_run(seed=seed)


@pytest.mark.slow
def test_a_motion_the_robot_refuses_is_a_typed_failure_not_a_pause():
    run = _truth_run()
    run.controller.workspace = None  # no plan check: the robot itself refuses
    run.sim.dvrk._hi = np.array([0.16, 0.16, -0.03])
    run.sim.dvrk._lo = np.array([-0.16, -0.16, -0.13])  # the pull's end lies deeper than this
    evs = run.run_to_end()
    fails = [e for e in evs if e.kind == "failure"]
    assert fails and fails[0].data["cause"] == "robot_refused", [e.data for e in fails]
    assert "refused" in fails[0].data["detail"] and "workspace" in fails[0].data["detail"]
    assert not any(e.kind == "pause" for e in evs)
    row = table_row([evs])
    assert row["refused"] == 1 and row["errors"]["total"] == 1


@pytest.mark.slow
def test_an_unreachable_suture_is_refused_at_planning_with_the_reason():
    run = _truth_run()
    g2 = run.controller.workspace
    run.controller.workspace = Workspace(g2.lo, {"g1": g2.hi["g1"], "g2": (0.16, 0.16, -0.03)},
                                         margin_m=0.08)  # too small a box for anything of g2's
    evs = run.run_to_end()
    check = next(e for e in evs if e.kind == "plan_check")
    assert check.data["refused"][0]["suture"] == 1
    fail = next(e for e in evs if e.kind == "failure")
    assert fail.data["cause"] == "unreachable" and fail.data["detail"].startswith("refused at planning")
    assert fail.data["subtask"] == check.data["refused"][0]["subtask"]  # failed where the dry run said


def test_streams_are_disjoint_and_training_keeps_the_plain_seeds():
    assert TRAINING.seed(7) == 7
    assert len({TRAINING.seed(0), DEVELOPMENT.seed(0), REPORTING.seed(0)}) == 3
    assert REPORTING.seed(0) - DEVELOPMENT.seed(SPAN - 1) == 1
    with pytest.raises(ValueError):
        DEVELOPMENT.seed(SPAN)


def test_trial_scenarios_are_drawn_inside_the_ranges_and_repeatable():
    r = TrialRanges()
    a = [draw_trial_scenario(Scenario(), r, DEVELOPMENT.seed(k)) for k in range(20)]
    assert a == [draw_trial_scenario(Scenario(), r, DEVELOPMENT.seed(k)) for k in range(20)]
    for sc in a:
        assert r.distance_mm[0] <= sc.camera.distance_mm <= r.distance_mm[1]
        assert r.sutures[0] <= sc.wound.sutures <= r.sutures[1]
        assert r.radius_mm[0] <= sc.needle.radius_mm <= r.radius_mm[1]
        assert sc.errors == Scenario().errors
    assert len({sc.wound.sutures for sc in a}) > 1 and len({sc.camera.focal_px for sc in a}) == 20
