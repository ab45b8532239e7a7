"""The controller needs nothing but its ports: arms that are not the simulator's, frames from a
list, the real perception and a world that does nothing (as on a real dVRK)."""

from __future__ import annotations

import numpy as np
import pytest

from core.control import machine as m
from core.control.controller import Controller
from core.control.ports import NullWorld, StereoFrame
from core.robot import ARM_NAMES, Bimanual, JointState, MotionOutcome, MotionRejected, OperatingState, PoseStamped


class Clock:
    """A TimeDriver whose time passes only when someone waits."""

    def __init__(self) -> None:
        self.t = 0.0

    def now_s(self) -> float:
        return self.t

    def sleep(self, duration_s: float) -> None:
        self.t += max(0.0, duration_s)

    def wait_until(self, done, timeout_s=None) -> bool:
        self.t += 0.01
        return bool(done())


class Handle:
    def __init__(self, ok: bool) -> None:
        self._ok = ok

    def is_busy(self) -> bool:
        return False

    def wait(self, timeout_s=None) -> bool:
        return self._ok

    def outcome(self) -> MotionOutcome:
        return MotionOutcome.REACHED if self._ok else MotionOutcome.STOPPED


class KinematicJaw:
    def __init__(self, arm: "KinematicPSM") -> None:
        self.arm, self.angle = arm, 0.0

    def measured_js(self) -> JointState:
        return JointState(np.array([self.angle]), np.zeros(1), self.arm.clock.t)

    def setpoint_js(self) -> JointState:
        return self.measured_js()

    def move_jp(self, angle_rad: float) -> Handle:
        self.arm._check()
        self.angle = float(angle_rad)
        self.arm.commands.append(("jaw", angle_rad))
        return Handle(True)


class KinematicPSM:
    """A CRTK arm that reaches every goal at once (no simulator class involved)."""

    def __init__(self, name: str, T: np.ndarray, clock: Clock) -> None:
        self._name, self.T, self.clock = name, T.copy(), clock
        self.state = OperatingState.ENABLED
        self.commands: list[tuple[str, object]] = []
        self._jaw = KinematicJaw(self)

    @property
    def name(self) -> str:
        return self._name

    @property
    def jaw(self) -> KinematicJaw:
        return self._jaw

    def _check(self) -> None:
        if self.state is not OperatingState.ENABLED:
            raise MotionRejected(f"{self._name} is {self.state.value}")

    def measured_cp(self) -> PoseStamped:
        return PoseStamped(self.T.copy(), self.clock.t)

    def setpoint_cp(self) -> PoseStamped:
        return self.measured_cp()

    def move_cp(self, goal: np.ndarray) -> Handle:
        self._check()
        self.T = np.asarray(goal, float).copy()
        self.commands.append(("move_cp", self.T.copy()))
        return Handle(True)

    def servo_cp(self, goal: np.ndarray) -> None:
        self._check()
        self.T = np.asarray(goal, float).copy()
        self.commands.append(("servo_cp", self.T.copy()))

    def hold(self) -> None:
        self.commands.append(("hold", None))

    def operating_state(self) -> OperatingState:
        return self.state

    def is_homed(self) -> bool:
        return True

    def is_busy(self) -> bool:
        return False

    def fault_reason(self) -> str | None:
        return None

    def state_command(self, cmd: str) -> None:
        if cmd == "pause":
            self.state = OperatingState.PAUSED
        elif cmd in ("resume", "enable"):
            self.state = OperatingState.ENABLED


class ListCamera:
    """A frame source replaying pre-recorded pairs (a folder, a bag: here rendered once)."""

    def __init__(self, rig, pairs: list[StereoFrame]) -> None:
        self._rig, self._pairs, self._i = rig, pairs, 0
        self._latest: StereoFrame | None = None

    @property
    def rig(self):
        return self._rig

    def grab(self, k: int) -> list[StereoFrame]:
        out = [self._pairs[(self._i + j) % len(self._pairs)] for j in range(k)]
        self._i += k
        self._latest = out[-1]
        return out

    def latest(self) -> StereoFrame | None:
        return self._latest


@pytest.fixture(scope="module")
def recorded():
    """Ten stereo pairs of the default start (g1 holding the needle beside the wound) and the
    arms' poses then, in the arms' base frames, as a lab would record them."""
    from core.scenario import Scenario, WoundConfig
    from core.sim.trial import build_sim

    sc = Scenario(wound=WoundConfig(sutures=2))
    sim = build_sim(sc, 3, corrections=None)
    pairs = [StereoFrame(f.left.copy(), f.right.copy(), 0.0, i) for i, f in enumerate(sim.camera.grab(10))]
    poses = {a: sim.robot.arm(a).measured_cp().T.copy() for a in ARM_NAMES}
    bases = {a: sim.robot.T_left_base(a) for a in ARM_NAMES}
    return sc, sim.camera.rig, pairs, poses, bases


def _ports_controller(recorded):
    """The controller on CRTK test doubles, replayed frames, the real perception and a world
    that does nothing: nothing of the simulator's behind its ports."""
    from console.weights import load_needle_segmenter
    from core.perception import PipelinePerception

    sc, rig, pairs, poses, bases = recorded
    clock = Clock()
    arms = {a: KinematicPSM(a, poses[a], clock) for a in ARM_NAMES}
    robot = Bimanual(arms["g1"], arms["g2"], bases["g1"], bases["g2"], clock)
    perception = PipelinePerception.default(rig, sc.camera.distance_m, load_needle_segmenter(), sc.needle.radius_m)
    ctrl = Controller(robot, ListCamera(rig, pairs), perception, NullWorld(), n_sutures=2,
                      rng=np.random.default_rng(0))
    return ctrl, arms, perception


def test_one_whole_suture_through_the_ports_alone(recorded):
    ctrl, arms, _ = _ports_controller(recorded)
    for _ in range(10):
        ctrl.step()
        if ctrl.state.phase is m.Phase.AWAITING_APPROVAL:
            break
    assert ctrl.state.phase is m.Phase.AWAITING_APPROVAL and ctrl.plan is not None
    assert not any(arm.commands for arm in arms.values())  # nothing moves before the approval
    ctrl.submit(m.Approve(ctrl.state.suture_hash, "dr-a", 1))
    for _ in range(50):
        ctrl.step()
        if ctrl.state.suture == 2 or ctrl.state.phase in (m.Phase.FAILED, m.Phase.PAUSED):
            break
    # before suture 2 it plans again from fresh images (the tissue may have moved)
    assert ctrl.state.phase is m.Phase.PLANNING and ctrl.state.suture == 2, [e.kind for e in ctrl.events]
    ctrl.step()
    kinds = [e.kind for e in ctrl.events]
    assert ctrl.state.phase is m.Phase.AWAITING_APPROVAL and ctrl.state.suture == 2, kinds
    replan = next(e for e in ctrl.events if e.kind == "replan")
    assert replan.data["suture"] == 2 and len(replan.data["insertion_moved_mm"]) == 1
    subtasks = [e.data["name"] for e in ctrl.events if e.kind == "subtask"]
    assert subtasks == ["PRE_INSERTION", "INSERTION", "THREAD_SWEEP", "EXTRACTION"]
    assert kinds.count("suture_done") == 1 and kinds.count("needle_estimate") >= 2
    # the arms were commanded through CRTK calls only: joint-space moves, servo streams, jaws
    used = {c for arm in arms.values() for c, _ in arm.commands}
    assert {"move_cp", "servo_cp", "jaw"} <= used
    # a pause holds and pauses the (non-simulated) arms at once
    ctrl.request_pause("test")
    assert all(arm.state is OperatingState.PAUSED for arm in arms.values())
    assert all(arm.commands[-1][0] == "hold" for arm in arms.values())


def test_a_hold_during_a_needle_estimate_stops_it_before_the_next_measurement(recorded):
    """The pause arrives as perception starts: the controller reaches PAUSED at once, without
    finishing the estimate (no needle_estimate event), and nothing moved."""
    ctrl, arms, _ = _ports_controller(recorded)
    camera = ctrl.camera
    while ctrl.state.phase is not m.Phase.AWAITING_APPROVAL:
        ctrl.step()
    ctrl.submit(m.Approve(ctrl.state.suture_hash, "dr-a", 1))
    grab = camera.grab

    def grab_then_pause(k):
        out = grab(k)
        ctrl.request_pause("console")  # from another thread, as the console's pause would
        return out

    camera.grab = grab_then_pause
    evs = ctrl.step()
    assert ctrl.state.phase is m.Phase.PAUSED and ctrl.state.interrupted is m.Phase.PRE_INSERTION
    assert [e.kind for e in evs] == ["pause", "transition"]
    assert not any(c == "move_cp" or c == "servo_cp" for arm in arms.values() for c, _ in arm.commands)


class _PausingBackend:
    """A disparity backend that, on its first match, asks for a hold (as the console's pause
    arriving mid-planning would, from another thread), then matches as the wrapped one."""

    def __init__(self, inner, on_compute) -> None:
        self.inner, self.on_compute, self.calls = inner, on_compute, 0

    def compute(self, *args, **kw):
        self.calls += 1
        self.on_compute()
        return self.inner.compute(*args, **kw)

    def __getattr__(self, name):
        return getattr(self.inner, name)


@pytest.mark.parametrize("replan", [False, True])
def test_a_hold_during_planning_stops_it_before_the_next_stage(recorded, replan):
    """The pause arrives while the planner locates the wound (the first plan, or a re-plan
    from fresh images): the machine reaches PAUSED at once, without a new plan (no transition
    to AWAITING_APPROVAL, no replan event, no full-resolution stereo); resumed, it plans again."""
    import dataclasses

    ctrl, _, perception = _ports_controller(recorded)
    ctrl.step()  # IDLE -> PLANNING
    old = None
    if replan:  # planned once, then planning again (as before each later suture)
        ctrl.step()
        old = ctrl.plan
        assert ctrl.state.phase is m.Phase.AWAITING_APPROVAL and old is not None
        ctrl.state, _ = m.transition(ctrl.state, m.Phase.PLANNING, ctrl.t_s, "re-plan")
    n_before = len(ctrl.events)
    planner = perception.planner
    coarse = _PausingBackend(planner.coarse_backend, lambda: ctrl.request_pause("console"))
    full = _PausingBackend(planner.backend, lambda: None)
    perception.planner = dataclasses.replace(planner, coarse_backend=coarse, backend=full)
    assert ctrl.state.phase is m.Phase.PLANNING
    evs = ctrl.step()
    assert ctrl.state.phase is m.Phase.PAUSED and ctrl.state.interrupted is m.Phase.PLANNING
    assert [e.kind for e in evs] == ["pause", "transition"] and ctrl.events[n_before:] == evs
    assert coarse.calls >= 1 and full.calls == 0  # stopped after locating the wound
    assert ctrl.plan is old
    perception.planner = planner
    ctrl.submit(m.Resume("dr-a"))
    assert ctrl.state.phase is m.Phase.PLANNING
    ctrl.step()
    assert ctrl.state.phase is m.Phase.AWAITING_APPROVAL and ctrl.plan is not None and ctrl.plan is not old
