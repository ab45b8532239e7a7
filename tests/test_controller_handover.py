"""The handover's re-measure: g2 aligns, the aligned needle is measured again, and views that
disagree (a mirrored circle) or an aligned needle not seen make g2 align again before g1 closes.

The arms are kinematic (every goal reached exactly), the world answers nothing (as a real
dVRK's), and the perception is scripted: the needle is rigid in g2's jaw from the extraction
grasp on, and each handover estimate is what the script says (the needle, its mirror image
or nothing). What is checked is where g1 is sent to close: on the needle, or not."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.control import machine as m
from core.control import subtasks as st
from core.control.controller import Controller, ControllerConfig
from core.control.ports import NeedleReading, NullWorld
from core.geometry import axis_angle_to_R, make_T
from core.needle.pose import NeedleNotFound, NeedlePose, Quality
from core.robot import Bimanual
from tests.test_controller_ports import Clock, KinematicPSM, ListCamera
from tests.test_subtasks import R_NEEDLE, make_plan, pose_from_T


def _mirrored(est: NeedlePose) -> NeedlePose:
    """The circle a single view confuses with the needle: tip and swage swapped across a
    diameter tilted out of the needle's plane (what the pipeline returned in dev trial 1)."""
    R = axis_angle_to_R(est.tip - est.swage, math.radians(115.0))
    c = est.center + np.array([0.0, 0.0, 0.008])
    T = make_T(R @ est.T_left_needle[:3, :3], c)
    return pose_from_T(T @ make_T(axis_angle_to_R(np.array([0.0, 0.0, 1.0]), math.pi), np.zeros(3)))


class ScriptedPerception:
    """The plan is given; the needle is rigid in g1 until g2 closes on it at the extraction,
    then rigid in g2. Each HANDOVER estimate is the next entry of ``script``: 'true', 'mirror'
    or 'none'."""

    def __init__(self, arms: dict, script: list[str], extraction_bias_m: float = 0.0) -> None:
        self.arms, self.script = arms, list(script)
        self.bias = np.array([extraction_bias_m, 0.0, 0.0])  # the extraction's estimate this far off
        self.ctrl: Controller | None = None
        self.T_g1_needle = np.linalg.inv(arms["g1"].T) @ make_T(
            axis_angle_to_R(np.array([0.0, 1.0, 0.0]), 0.3), arms["g1"].T[:3, 3] + [0.0, 0.0, -0.012])
        self.T_g2_needle: np.ndarray | None = None
        self.handover_views: list[str] = []

    def plan(self, frame, n, rng, cancelled=lambda: False):
        return make_plan(n=n)

    def n_frames(self, config: str) -> int:
        return 1

    def truth(self) -> NeedlePose:
        if self.T_g2_needle is not None:
            return pose_from_T(self.arms["g2"].T @ self.T_g2_needle)
        return pose_from_T(self.arms["g1"].T @ self.T_g1_needle)

    def needle(self, frames, config, rng, cancelled=lambda: False, held=None, more=None) -> NeedleReading:
        assert self.ctrl is not None
        phase = self.ctrl.state.phase
        est = self.truth()
        if phase is m.Phase.EXTRACTION:
            # where g1 left it in the tissue: from g2's grasp on, rigid in g2's jaw
            self.arms["g2"].on_close = lambda T: setattr(self, "T_g2_needle", np.linalg.inv(T) @ est.T_left_needle)
            return NeedleReading(pose_from_T(make_T(est.T_left_needle[:3, :3], est.center + self.bias)), 1, 0.0)
        if phase is m.Phase.HANDOVER:
            view = self.script.pop(0)
            self.handover_views.append(view)
            if view == "none":
                return NeedleReading(NeedleNotFound("no needle in view"), 1, 0.0)
            if view == "mirror":
                est = _mirrored(est)
        return NeedleReading(est, 1, 0.0)


class GraspingPSM(KinematicPSM):
    """A kinematic arm that reports where it is when its jaw closes after opening."""

    on_close = None

    def __init__(self, *a) -> None:
        super().__init__(*a)
        jaw = self.jaw
        move = jaw.move_jp

        def move_jp(angle):
            was = jaw.angle
            h = move(angle)
            if angle <= 0.0 < was and self.on_close is not None:
                self.on_close(self.T.copy())
                self.on_close = None
            return h

        jaw.move_jp = move_jp


def _run_to_handover_grasp(script: list[str], extraction_bias_m: float = 0.0, **cfg) -> tuple[Controller, NeedlePose, np.ndarray, list[str]]:
    """Suture 1 and suture 2's handover with ``script``; returns the controller, the needle
    and g1's pose when g1's jaw closed at the handover, and the views the handover used."""
    clock = Clock()
    g1 = make_T(axis_angle_to_R(np.array([1.0, 0, 0]), 2.5), np.array([-0.02, 0.005, 0.045]))
    g2 = make_T(axis_angle_to_R(np.array([0, 1.0, 0]), 2.5), np.array([0.03, 0.0, 0.04]))
    arms = {"g1": GraspingPSM("g1", g1, clock), "g2": GraspingPSM("g2", g2, clock)}
    robot = Bimanual(arms["g1"], arms["g2"], np.eye(4), np.eye(4), clock)
    perception = ScriptedPerception(arms, script, extraction_bias_m)
    ctrl = Controller(robot, ListCamera(None, [None]), perception, NullWorld(), n_sutures=2,
                      rng=np.random.default_rng(0), config=ControllerConfig(**cfg))
    perception.ctrl = ctrl
    closed: list[tuple[np.ndarray, NeedlePose]] = []
    for _ in range(200):
        if ctrl.state.phase is m.Phase.AWAITING_APPROVAL:
            ctrl.submit(m.Approve(ctrl.state.suture_hash, "dr-a", ctrl.state.suture))
        if ctrl.state.phase is m.Phase.HANDOVER and arms["g1"].on_close is None and not closed:
            arms["g1"].on_close = lambda T: closed.append((T, perception.truth()))
        ctrl.step()
        if closed or ctrl.state.phase in (m.Phase.FAILED, m.Phase.PAUSED) or ctrl.finished:
            break
    assert closed, [e.kind for e in ctrl.events]
    assert not perception.script  # every scripted view was asked for
    T_g1, true = closed[0]
    return ctrl, true, T_g1, perception.handover_views


def _wire_in_jaw(true: NeedlePose, T_g1: np.ndarray) -> np.ndarray:
    """The true grasp point (2 mm below the true swage end) in g1's tool frame when it closed."""
    p = st.SubtaskParams()
    t = st._arc_angle(true, true.swage) - p.handover_grasp_below_swage_m / R_NEEDLE
    point, _ = st.arc_point(true.T_left_needle, R_NEEDLE, t)
    return (np.linalg.inv(T_g1) @ np.append(point, 1.0))[:3]


def _decisions(ctrl: Controller) -> list[str]:
    return [e.data["decision"] for e in ctrl.events if e.kind == "handover_check"]


def test_views_that_agree_drive_the_grasp_from_the_aligned_view():
    ctrl, true, T_g1, views = _run_to_handover_grasp(["true", "true"])
    assert views == ["true", "true"]
    assert _decisions(ctrl) == ["the views agree: g1's grasp planned from the aligned view"]
    depth = st.SubtaskParams().handover_grasp_depth_m
    assert np.allclose(_wire_in_jaw(true, T_g1), [0.0, 0.0, -depth], atol=1e-6)
    # the aligned needle: normal along the wound, endpoints level
    assert abs(true.normal @ make_plan().direction) == pytest.approx(1.0, abs=1e-6)
    assert true.tip[2] == pytest.approx(true.swage[2], abs=1e-6)


def test_a_mirrored_first_view_is_caught_before_g2_aligns_by_the_extraction_estimate_carried_along_g2():
    ctrl, true, T_g1, views = _run_to_handover_grasp(["mirror", "true"])
    assert views == ["mirror", "true"]
    d = _decisions(ctrl)
    assert d[0].startswith("the first view disagrees with the extraction's estimate") and d[-1].startswith("the views agree")
    gap = next(e for e in ctrl.events if e.kind == "handover_check").data["gap_mm"]
    assert gap > 2.0
    depth = st.SubtaskParams().handover_grasp_depth_m
    assert np.allclose(_wire_in_jaw(true, T_g1), [0.0, 0.0, -depth], atol=1e-6)


def test_aligned_from_a_wrong_extraction_estimate_the_new_view_is_aligned_from_again():
    # the extraction's estimate 12 mm off: the true first view disagrees with it, g2 aligns from
    # it; that is no third view, so the aligned view (true) wins and g2 aligns again from it
    ctrl, true, T_g1, views = _run_to_handover_grasp(["true", "true", "true"], extraction_bias_m=0.012)
    d = _decisions(ctrl)
    assert d[0].startswith("the first view disagrees") and d[1] == "the views disagree: g2 aligns again from the new one"
    assert d[-1].startswith("the views agree")
    depth = st.SubtaskParams().handover_grasp_depth_m
    assert np.allclose(_wire_in_jaw(true, T_g1), [0.0, 0.0, -depth], atol=1e-6)


def test_without_the_re_measure_the_mirrored_view_sends_g1_off_the_needle():
    ctrl, true, T_g1, views = _run_to_handover_grasp(["mirror"], handover_remeasure=False)
    assert views == ["mirror"] and not _decisions(ctrl)
    assert np.linalg.norm(_wire_in_jaw(true, T_g1)) > 0.005  # far outside the jaw


def test_not_seen_once_aligned_g2_aligns_from_the_extraction_estimate_carried_along_g2():
    # the mirrored first view is caught, g2 aligns from the extraction's estimate; the aligned
    # needle not seen, that alignment's prediction is used
    ctrl, true, T_g1, views = _run_to_handover_grasp(["mirror", "none", "none"])
    assert views == ["mirror", "none", "none"]
    d = _decisions(ctrl)
    assert d[0].startswith("the first view disagrees") and d[-1].startswith("not seen once aligned")
    assert "the alignment's prediction is used" in d[-1]  # the prediction: the extraction's estimate
    depth = st.SubtaskParams().handover_grasp_depth_m
    assert np.allclose(_wire_in_jaw(true, T_g1), [0.0, 0.0, -depth], atol=1e-6)


def test_a_wrong_aligned_view_is_outvoted_by_the_extraction_estimate_carried_along_g2():
    ctrl, true, T_g1, views = _run_to_handover_grasp(["true", "mirror"])
    assert views == ["true", "mirror"]
    assert _decisions(ctrl) == ["the views disagree; the extraction's estimate carried along g2 sides with the "
                                "first: the alignment's prediction is used"]
    depth = st.SubtaskParams().handover_grasp_depth_m
    assert np.allclose(_wire_in_jaw(true, T_g1), [0.0, 0.0, -depth], atol=1e-6)


def test_views_that_never_agree_stop_realigning_after_the_limit():
    # the extraction's estimate 12 mm off: it sides with no view
    ctrl, true, _, views = _run_to_handover_grasp(["mirror", "true", "mirror", "true"], extraction_bias_m=0.012,
                                                  handover_realigns=2)
    d = _decisions(ctrl)
    assert len(d) == 4 and d[0].startswith("the first view disagrees")
    assert all(x.startswith("the views disagree: g2 aligns again") for x in d[1:3])
    assert d[3].startswith("the views still disagree")


class RecordingHeld(ScriptedPerception):
    """Records, per estimate, the subtask and the grasp cue the controller passed."""

    def __init__(self, *a) -> None:
        super().__init__(*a)
        self.held: list[tuple[m.Phase, int, object]] = []
        self.jaws: list[dict[str, np.ndarray]] = []  # each arm's tool point then

    def needle(self, frames, config, rng, cancelled=lambda: False, held=None, more=None) -> NeedleReading:
        self.held.append((self.ctrl.state.phase, self.ctrl.state.suture, held))
        self.jaws.append({k: a.T[:3, 3].copy() for k, a in self.arms.items()})
        return super().needle(frames, config, rng, cancelled, held)


def _to_the_second_pre_insertion(views: list[str], config: ControllerConfig) -> tuple[Controller, RecordingHeld]:
    """A controller on grasping arms, run until its estimate at suture 2's pre-insertion."""
    clock = Clock()
    g1 = make_T(axis_angle_to_R(np.array([1.0, 0, 0]), 2.5), np.array([-0.02, 0.005, 0.045]))
    g2 = make_T(axis_angle_to_R(np.array([0, 1.0, 0]), 2.5), np.array([0.03, 0.0, 0.04]))
    arms = {"g1": GraspingPSM("g1", g1, clock), "g2": GraspingPSM("g2", g2, clock)}
    robot = Bimanual(arms["g1"], arms["g2"], np.eye(4), np.eye(4), clock)
    perception = RecordingHeld(arms, views)
    ctrl = Controller(robot, ListCamera(None, [None]), perception, NullWorld(), n_sutures=3,
                      rng=np.random.default_rng(0), config=config)
    perception.ctrl = ctrl
    for _ in range(300):
        if ctrl.state.phase is m.Phase.AWAITING_APPROVAL:
            ctrl.submit(m.Approve(ctrl.state.suture_hash, "dr-a", ctrl.state.suture))
        if [(p, i) for p, i, _ in perception.held][-1:] == [(m.Phase.PRE_INSERTION, 2)]:
            break
        ctrl.step()
    return ctrl, perception


def test_the_end_the_robots_own_grasp_holds_goes_with_each_estimate_until_a_person_takes_over():
    ctrl, perception = _to_the_second_pre_insertion(["true", "true"], ControllerConfig())
    seen = {(p, i): h for p, i, h in perception.held}
    # the start: a person handed the needle over, which end g1 holds is not known; at the
    # extraction the tissue holds it where the insertion left it, its tip out where it was planned
    assert seen[(m.Phase.PRE_INSERTION, 1)] is None
    in_tissue = seen[(m.Phase.EXTRACTION, 1)]
    assert in_tissue.end == "tip" and np.allclose(in_tissue.point_left, ctrl._in_tissue_planned[1].tip)
    # g2 took the tip at the extraction; g1 the swage end at the handover: each at its jaw
    at_handover, at_pre = seen[(m.Phase.HANDOVER, 2)], seen[(m.Phase.PRE_INSERTION, 2)]
    assert at_handover.end == "tip" and at_pre.end == "swage"
    jaws = {(p, i): j for (p, i, _), j in zip(perception.held, perception.jaws)}
    assert np.allclose(at_handover.point_left, jaws[(m.Phase.HANDOVER, 2)]["g2"])
    assert np.allclose(at_pre.point_left, jaws[(m.Phase.PRE_INSERTION, 2)]["g1"])
    logged = [e.data["held"] for e in ctrl.events if e.kind == "needle_estimate"]
    assert logged[0] == "" and "tissue tip" in logged and logged[-1] == "g1 swage"
    # a person takes over: they may re-seat the needle, so the next estimate has no cue
    n = len(perception.held)
    ctrl.submit(m.TakeOver("dr-a"))
    ctrl.submit(m.HandBack("dr-a", "", "re-seated the needle", "retry"))
    for _ in range(20):
        if len(perception.held) > n:
            break
        if ctrl.state.phase is m.Phase.AWAITING_APPROVAL:
            ctrl.submit(m.Approve(ctrl.state.suture_hash, "dr-a", ctrl.state.suture))
        ctrl.step()
    assert len(perception.held) > n, [e.kind for e in ctrl.events[-5:]]
    phase, suture, cue = perception.held[n]
    assert phase in (m.Phase.PRE_INSERTION, m.Phase.INSERTION) and suture == 2 and cue is None


def test_without_the_aligned_re_measure_the_handover_estimate_is_no_check_on_the_pre_insertion():
    # g2 aligns the needle after its only handover estimate: that estimate no longer says where
    # the needle is when g1 takes it, so a true pre-insertion view is not overruled by it
    ctrl, perception = _to_the_second_pre_insertion(["true"], ControllerConfig(handover_remeasure=False))
    assert [(p, i) for p, i, _ in perception.held][-1] == (m.Phase.PRE_INSERTION, 2)
    assert not [e for e in ctrl.events if e.kind == "handover_check"]
