"""The simulated dVRK: protocol conformance, limits, hold/pause/fault, jaw, servo, error model."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.geometry import R_to_axis_angle, axis_angle_to_R
from core.robot import (
    CommandRejected,
    GoalRejected,
    Jaw,
    MotionHandle,
    MotionOutcome,
    MotionRejected,
    OperatingState,
    PSM,
    RobotFault,
    StaleData,
    StepWatch,
    TimeDriver,
)
from core.sim import kinematic_error as ke
from core.sim.dvrk import FastForward, SimArmConfig, SimDVRK


def ready_sim(seed=0, **kw):
    sim = SimDVRK(np.random.default_rng(seed), **kw)
    sim.ready()
    return sim


def offset(T, dp, R=None):
    G = T.copy()
    G[:3, 3] += dp
    if R is not None:
        G[:3, :3] = R @ G[:3, :3]
    return G


def trace(sim, name, ticks):
    """(ticks + 1, 4, 4) setpoints, one per tick."""
    arm = sim.psms[name]
    out = [arm.measured_cp().T]
    for _ in range(ticks):
        sim.step()
        out.append(arm.measured_cp().T)
    return np.array(out)


def test_protocol_conformance():
    sim = ready_sim()
    for name, arm in sim.psms.items():
        assert isinstance(arm, PSM) and arm.name == name
        assert isinstance(arm.jaw, Jaw)
        assert isinstance(arm.move_cp(arm.measured_cp().T), MotionHandle)
    assert isinstance(sim.driver, TimeDriver)
    robot = sim.robot(np.eye(4))
    np.testing.assert_allclose(robot.T_left_base("g2"), sim.T_world_base("g2"))
    assert robot.arm("g1") is sim.psms["g1"]


def test_motion_needs_enabled_and_homed():
    sim = SimDVRK(np.random.default_rng(0))
    arm = sim.psms["g1"]
    T = arm.measured_cp().T
    assert arm.operating_state() is OperatingState.DISABLED
    with pytest.raises(MotionRejected, match="DISABLED"):
        arm.move_cp(offset(T, [0.001, 0, 0]))
    arm.state_command("enable")
    with pytest.raises(MotionRejected, match="not homed"):
        arm.jaw.move_jp(0.5)
    arm.state_command("home")
    assert arm.is_homed()
    assert arm.move_cp(offset(T, [0.001, 0, 0])).wait()
    with pytest.raises(CommandRejected, match="unknown"):
        arm.state_command("fly")


def test_move_cp_respects_speed_and_acceleration_limits_and_reaches_goal():
    cfg = SimArmConfig()
    sim = ready_sim()
    arm = sim.psms["g1"]
    T0 = arm.measured_cp().T
    goal = offset(T0, [0.03, -0.02, 0.01], axis_angle_to_R([1.0, 0.0, 0.0], 0.3))
    h = arm.move_cp(goal)
    Ts = trace(sim, "g1", 400)
    assert not h.is_busy() and h.outcome() is MotionOutcome.REACHED
    np.testing.assert_allclose(Ts[-1], goal, atol=1e-12)
    dt = sim.tick_s
    v = np.linalg.norm(np.diff(Ts[:, :3, 3], axis=0), axis=1) / dt
    assert v.max() <= cfg.v_max * 1.001
    assert v.max() >= 0.9 * cfg.v_max  # a long move reaches cruise speed
    acc = np.abs(np.diff(v)) / dt
    assert acc.max() <= cfg.a_max * 1.05
    w = [R_to_axis_angle(Ts[i + 1, :3, :3] @ Ts[i, :3, :3].T)[1] / dt for i in range(len(Ts) - 1)]
    assert max(w) <= cfg.w_max * 1.001
    # joint-space trajectory: the path bows away from the straight line, like the dVRK's
    p, a, b = Ts[:, :3, 3], T0[:3, 3], goal[:3, 3]
    d = (b - a) / np.linalg.norm(b - a)
    off = np.linalg.norm((p - a) - ((p - a) @ d)[:, None] * d, axis=1)
    assert 1e-5 < off.max() < 2e-3


def test_hold_stops_within_one_tick_and_nothing_moves_after():
    sim = ready_sim()
    arm = sim.psms["g2"]
    h = arm.move_cp(offset(arm.measured_cp().T, [0.0, 0.03, 0.0]))
    trace(sim, "g2", 50)
    assert h.is_busy()
    arm.hold()
    held, true_held = arm.measured_cp().T, sim.true_cp("g2").T
    Ts = trace(sim, "g2", 100)
    assert np.array_equal(Ts[-1], held) and np.abs(Ts - held).max() == 0.0
    np.testing.assert_array_equal(sim.true_cp("g2").T, true_held)
    assert h.outcome() is MotionOutcome.STOPPED and not h.wait()
    assert not arm.is_busy()


def test_pause_rejects_motion_until_resume():
    sim = ready_sim()
    arm = sim.psms["g1"]
    T = arm.measured_cp().T
    h = arm.move_cp(offset(T, [0.02, 0, 0]))
    jh = arm.jaw.move_jp(1.0)
    trace(sim, "g1", 20)
    arm.state_command("pause")
    assert arm.operating_state() is OperatingState.PAUSED
    assert h.outcome() is MotionOutcome.STOPPED and jh.outcome() is MotionOutcome.STOPPED
    paused = arm.measured_cp().T
    jaw = arm.jaw.measured_js().position[0]
    for cmd in (lambda: arm.move_cp(T), lambda: arm.servo_cp(paused), lambda: arm.jaw.move_jp(0.0)):
        with pytest.raises(MotionRejected, match="PAUSED.*resume"):
            cmd()
    with pytest.raises(CommandRejected):
        arm.state_command("enable")
    arm.state_command("pause")  # a second pause is harmless
    Ts = trace(sim, "g1", 50)
    assert np.abs(Ts - paused).max() == 0.0 and arm.jaw.measured_js().position[0] == jaw
    arm.state_command("resume")
    assert arm.move_cp(T).wait()
    np.testing.assert_allclose(arm.measured_cp().T, T)


@pytest.mark.parametrize(
    "make_goal, why",
    [
        (lambda T: np.full((4, 4), np.nan), "not finite"),
        (lambda T: offset(T, [np.inf, 0, 0]), "not finite"),
        (lambda T: offset(T, [0.5, 0, 0]), "outside the workspace"),
        (lambda T: np.diag([2.0, 1, 1, 1]) @ T, "rigid"),
    ],
)
@pytest.mark.parametrize("command", ["move_cp", "servo_cp"])
def test_invalid_goal_is_rejected_and_the_arm_holds_enabled(make_goal, why, command):
    sim = ready_sim()
    arm = sim.psms["g1"]
    T = arm.measured_cp().T
    h = arm.move_cp(offset(T, [0.01, 0, 0]))
    jaw = arm.jaw.move_jp(0.5)
    sim.step()
    with pytest.raises(GoalRejected, match=why):
        getattr(arm, command)(make_goal(T))
    assert arm.operating_state() is OperatingState.ENABLED and arm.fault_reason() is None
    assert h.outcome() is MotionOutcome.STOPPED and jaw.outcome() is MotionOutcome.STOPPED
    held = arm.measured_cp().T
    trace(sim, "g1", 20)
    np.testing.assert_array_equal(arm.measured_cp().T, held)
    assert not arm.is_busy()
    assert arm.move_cp(T).wait()  # carries on at once: no disable / enable / home


def test_invalid_goal_while_streaming_stops_the_stream():
    sim = ready_sim()
    arm = sim.psms["g2"]
    T = arm.measured_cp().T
    arm.servo_cp(offset(T, [0.005, 0, 0]))
    trace(sim, "g2", 5)
    with pytest.raises(GoalRejected, match="outside the workspace"):
        arm.servo_cp(offset(T, [0.0, 0.0, 0.5]))
    held = arm.measured_cp().T
    trace(sim, "g2", 50)
    np.testing.assert_array_equal(arm.measured_cp().T, held)
    assert arm.operating_state() is OperatingState.ENABLED


def test_servo_jump_faults_without_recovery():
    sim = ready_sim()
    arm = sim.psms["g1"]
    T = arm.measured_cp().T
    h = arm.move_cp(offset(T, [0.01, 0, 0]))
    sim.step()
    with pytest.raises(RobotFault, match="tracking error"):
        arm.servo_cp(offset(arm.measured_cp().T, [0.0, 0.0, 0.02]))
    assert arm.operating_state() is OperatingState.FAULT and "tracking error" in arm.fault_reason()
    assert h.outcome() is MotionOutcome.FAULTED
    stopped = arm.measured_cp().T
    trace(sim, "g1", 20)
    assert arm.operating_state() is OperatingState.FAULT
    np.testing.assert_array_equal(arm.measured_cp().T, stopped)
    with pytest.raises(MotionRejected, match="FAULT"):
        arm.move_cp(T)
    with pytest.raises(CommandRejected):
        arm.state_command("enable")
    arm.state_command("disable")
    arm.state_command("enable")
    assert arm.fault_reason() is None
    assert arm.move_cp(T).wait()


@pytest.mark.parametrize("bad", [float("nan"), 3.0, -1.0, "open", []])
def test_bad_jaw_goal_is_rejected_and_the_jaw_holds(bad):
    sim = ready_sim()
    g2 = sim.psms["g2"]
    h = g2.jaw.move_jp(1.0)
    sim.driver.sleep(0.3)
    with pytest.raises(GoalRejected, match="jaw goal"):
        g2.jaw.move_jp(bad)
    assert g2.operating_state() is OperatingState.ENABLED and h.outcome() is MotionOutcome.STOPPED
    held = g2.jaw.measured_js().position[0]
    sim.driver.sleep(0.3)
    assert g2.jaw.measured_js().position[0] == held
    assert g2.jaw.move_jp(0.0).wait()


def test_jaw_moves_at_its_speed_limit():
    sim = ready_sim()
    jaw = sim.psms["g2"].jaw
    t0 = sim.time_s
    h = jaw.move_jp(1.0)
    assert h.wait() and h.outcome() is MotionOutcome.REACHED
    assert sim.time_s - t0 == pytest.approx(1.0 / SimArmConfig().jaw_speed, abs=sim.tick_s)
    assert jaw.measured_js().position[0] == 1.0
    h = jaw.move_jp(0.0)
    sim.driver.sleep(0.5)
    assert h.is_busy() and jaw.measured_js().position[0] == pytest.approx(0.5, abs=0.011)
    assert jaw.setpoint_js().position[0] == 0.0


def test_servo_cp_follows_a_streamed_straight_line():
    sim = ready_sim()
    arm = sim.psms["g1"]
    T0 = arm.measured_cp().T
    direction = np.array([0.6, 0.0, -0.8])
    speed, n = 0.008, 250  # 8 mm/s for 2.5 s, one setpoint per tick
    seen = []
    for k in range(1, n + 1):
        arm.servo_cp(offset(T0, direction * speed * k * sim.tick_s))
        sim.driver.sleep(sim.tick_s)
        seen.append(arm.measured_cp().position)
    assert sim.driver.wait_until(lambda: not arm.is_busy(), 5.0)
    p = np.array(seen) - T0[:3, 3]
    cross = np.linalg.norm(p - (p @ direction)[:, None] * direction, axis=1)
    assert cross.max() < 1e-6  # straight, unlike move_cp
    lag = np.linalg.norm(p[-1] - direction * speed * n * sim.tick_s)
    assert lag < 0.001
    np.testing.assert_allclose(arm.measured_cp().T, offset(T0, direction * speed * n * sim.tick_s))


def test_new_move_cuts_the_previous_one_short():
    sim = ready_sim()
    arm = sim.psms["g1"]
    T = arm.measured_cp().T
    h1 = arm.move_cp(offset(T, [0.02, 0, 0]))
    sim.step()
    h2 = arm.move_cp(T)
    assert h1.outcome() is MotionOutcome.STOPPED and h2.wait()


def test_guard_wraps_every_step_and_command():
    entered = []

    class Guard:
        def __enter__(self):
            entered.append(1)

        def __exit__(self, *exc):
            return False

    sim = SimDVRK(np.random.default_rng(0), guard=Guard())
    n = len(entered)
    sim.step()
    sim.psms["g1"].measured_cp()
    assert len(entered) == n + 2


def run_pattern(seed):
    sim = ready_sim(seed)
    arm = sim.psms["g1"]
    T = arm.measured_cp().T
    out = []
    for dp in ([0.01, 0, 0], [0, 0.01, 0.005], [-0.01, -0.01, 0], [0.0, 0.0, -0.005]):
        T = offset(T, dp)
        arm.move_cp(T).wait()
        out.append(sim.true_cp("g1").T)
    return np.array(out)


def test_error_model_is_deterministic_by_seed_and_a_few_mm():
    a, b, c = run_pattern(3), run_pattern(3), run_pattern(4)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-6  # the noise differs
    assert np.abs(a - c)[:, :3, 3].max() < 1e-3  # but the arm's constants do not
    sim = ready_sim()
    err = np.linalg.norm(sim.true_cp("g1").position - sim.psms["g1"].measured_cp().position)
    assert 0.0005 < err < 0.008


def test_error_has_hysteresis():
    """The same commanded point, approached from opposite sides, ends at different truths."""
    sim = ready_sim()
    arm = sim.psms["g2"]
    T = arm.measured_cp().T
    truths = []
    for side in (+1, -1):
        arm.move_cp(offset(T, [0.01 * side, 0.01 * side, 0.0])).wait()
        arm.move_cp(T).wait()
        truths.append(sim.true_cp("g2").position)
    assert np.linalg.norm(truths[0] - truths[1]) > 0.0008


@settings(max_examples=50, deadline=None)
@given(st.floats(-0.08, 0.08), st.floats(-0.08, 0.08), st.floats(-0.24, -0.06))
def test_rcm_joints_round_trip(x, y, z):
    p = np.array([x, y, z])
    np.testing.assert_allclose(ke.rcm_position(ke.rcm_joints(p)), p, atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(st.floats(-0.08, 0.08), st.floats(-0.08, 0.08), st.floats(-0.24, -0.06))
def test_rcm_maps_of_one_point_are_those_of_a_batch_bit_for_bit(x, y, z):
    p = np.array([x, y, z])
    batch = np.array([p, -p])
    assert np.array_equal(ke.rcm_joints(p), ke.rcm_joints(batch)[0])  # the per-tick scalar path
    q = ke.rcm_joints(batch)
    assert np.array_equal(ke.rcm_position(q[0]), ke.rcm_position(q)[0])


def test_a_move_with_a_rotation_below_resolution_is_a_translation():
    sim = ready_sim()
    arm = sim.psms["g1"]
    start = arm.measured_cp().T.copy()
    start[:3, :3] = np.diag([1.0, -1.0, -1.0])  # exact entries: the products below are exact
    assert arm.move_cp(start).wait()
    goal = offset(start, [0.01, 0.0, 0.0])
    # rounding noise with no skew part: an angle of ~3e-8 rad (under _MIN_ANGLE) about no axis
    goal[:3, :3] = goal[:3, :3] @ np.diag([1.0, 1.0, 1.0 - 1e-15])
    assert 1e-9 < R_to_axis_angle(arm.measured_cp().T[:3, :3].T @ goal[:3, :3])[1] < 1e-7
    assert arm.move_cp(goal).wait()
    np.testing.assert_allclose(arm.measured_cp().T, goal, atol=1e-12)


def test_sleep_advances_whole_ticks():
    sim = ready_sim()
    t0 = sim.time_s
    sim.driver.sleep(0.1)
    assert sim.time_s - t0 == pytest.approx(0.1)
    assert not sim.driver.wait_until(lambda: False, timeout_s=0.05)
    assert sim.time_s - t0 == pytest.approx(0.15)


@settings(max_examples=20, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.lists(st.floats(-0.009, 0.009), min_size=3, max_size=3),
            st.floats(0.0, 0.4),
            st.integers(1, 30),
        ),
        min_size=1,
        max_size=6,
    )
)
def test_servo_limits_hold_for_any_streamed_goals(stream):
    """Any stream of reachable setpoints: per-tick speeds within the limits, then arrival."""
    cfg = SimArmConfig()
    sim = ready_sim()
    arm = sim.psms["g1"]
    seen = [arm.measured_cp().T]
    goal = seen[0]
    for dp, angle, ticks in stream:
        dp = np.array(dp) * min(1.0, 0.009 / max(np.linalg.norm(dp), 1e-12))  # reachable
        sp = arm.setpoint_cp().T
        goal = offset(sp, dp, axis_angle_to_R([0.3, -0.5, 0.8], angle))
        arm.servo_cp(goal)
        for _ in range(ticks):
            sim.step()
            seen.append(arm.measured_cp().T)
    for _ in range(1000):  # at most 10 s to settle on the last goal
        if not arm.is_busy():
            break
        sim.step()
        seen.append(arm.measured_cp().T)
    np.testing.assert_allclose(seen[-1], goal, atol=1e-9)
    Ts = np.array(seen)
    v = np.linalg.norm(np.diff(Ts[:, :3, 3], axis=0), axis=1) / sim.tick_s
    assert v.max() <= cfg.v_max * (1 + 1e-9)
    vel = np.diff(Ts[:, :3, 3], axis=0) / sim.tick_s
    acc = np.linalg.norm(np.diff(vel, axis=0), axis=1) / sim.tick_s
    assert np.max(acc, initial=0.0) <= cfg.a_max * (1 + 1e-6)
    w = [R_to_axis_angle(Ts[i + 1, :3, :3] @ Ts[i, :3, :3].T)[1] for i in range(len(Ts) - 1)]
    assert max(w) / sim.tick_s <= cfg.w_max * (1 + 1e-6)


class _WatchedDriver:
    """A time driver that reports how long ago it stepped (as a real-time thread would)."""

    def __init__(self, sim):
        self.ff = FastForward(sim)
        self.age_s = 0.0

    def now_s(self):
        return self.ff.now_s()

    def sleep(self, duration_s):
        self.ff.sleep(duration_s)

    def wait_until(self, done, timeout_s=None):
        return self.ff.wait_until(done, timeout_s)

    def seconds_since_step(self):
        return self.age_s


def test_reads_raise_stale_data_when_a_watched_driver_stops_stepping():
    sim = ready_sim(stale_after_s=0.2)
    assert isinstance(sim.driver, FastForward) and not isinstance(sim.driver, StepWatch)
    driver = _WatchedDriver(sim)
    sim.driver = driver
    assert isinstance(driver, StepWatch)
    arm = sim.psms["g1"]
    reads = (arm.measured_cp, arm.setpoint_cp, arm.jaw.measured_js, arm.jaw.setpoint_js)
    driver.age_s = 0.19
    for read in reads:
        read()
    for age in (0.21, float("inf"), float("nan")):
        driver.age_s = age
        for read in reads:
            with pytest.raises(StaleData, match="stopped stepping"):
                read()
        arm.hold()  # the safety action and the state still answer
        assert arm.operating_state() is OperatingState.ENABLED and not arm.is_busy()
    driver.age_s = 0.0
    assert arm.measured_cp().t_s == sim.time_s


def test_fast_forward_never_goes_stale():
    sim = ready_sim(stale_after_s=1e-9)
    arm = sim.psms["g2"]
    sim.driver.sleep(5.0)
    arm.measured_cp()
    arm.jaw.measured_js()
    with pytest.raises(ValueError, match="stale_after_s"):
        SimDVRK(np.random.default_rng(0), stale_after_s=0.0)
