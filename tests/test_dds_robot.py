"""DdsPSM against the `stitch sim-dvrk --dds` stand-in in another process, over real DDS.

Loopback only (the stand-in and this test on one host), a random domain id per test module
so parallel runs do not hear each other, every wait bounded.
"""

import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from console.backends import ros_msgs as msg
from console.backends.dds import LOOPBACK_CONFIG
from console.backends.dds_robot import DdsRobotConfig, NoRobot, connect, load_registration
from core.robot import GoalRejected, MotionOutcome, MotionRejected, OperatingState, RobotFault, StaleData

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("CYCLONEDDS_URI", LOOPBACK_CONFIG)  # this host only (the stand-in inherits it)


def _domain() -> int:
    return random.SystemRandom().randint(100, 230)


def start_stand_in(domain: int, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [sys.executable, "-m", "console.cli", "sim-dvrk", "--dds", "--domain", str(domain), *extra],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.wait(10)


@pytest.fixture(scope="module")
def remote(tmp_path_factory):
    domain = _domain()
    reg = tmp_path_factory.mktemp("reg") / "registration.json"
    proc = start_stand_in(domain, "--camera-hz", "0", "--registration-out", str(reg))
    try:
        robot = connect(DdsRobotConfig(domain_id=domain, connect_timeout_s=30.0))
    except Exception:
        _stop(proc)
        raise
    yield robot, reg
    robot.close()
    _stop(proc)


def _offset(T, dx):
    T = T.copy()
    T[:3, 3] += dx
    return T


def test_raw_octets_are_the_wire_form_of_sequence_uint8():
    """The fast image serialiser writes exactly what Cyclone's own sequence<uint8> writes."""
    from dataclasses import dataclass

    from cyclonedds.idl import IdlStruct
    from cyclonedds.idl import types as t

    @dataclass
    class Ref(IdlStruct, typename="ref::CompressedImage_"):
        header: msg.Header
        format: str
        data: t.sequence[t.uint8]

    data = bytes(range(256)) * 3 + b"\x01\x02\x03"
    ours = msg.CompressedImage(msg.header(1.25, "cam"), "jpeg", data).serialize()
    ref = Ref(msg.header(1.25, "cam"), "jpeg", list(data)).serialize()
    assert ours == ref
    assert msg.CompressedImage.deserialize(ours).data == data


def test_pose_round_trip_and_bad_quaternion():
    from core.geometry import axis_angle_to_R, make_T

    T = make_T(axis_angle_to_R(np.array([0.3, -0.5, 0.8]), 2.5), [0.01, -0.02, -0.1])
    back = msg.pose_T(msg.PoseStamped.deserialize(msg.PoseStamped(pose=msg.pose_msg(T)).serialize()).pose)
    np.testing.assert_allclose(back, T, atol=1e-12)
    with pytest.raises(ValueError, match="unit quaternion"):
        msg.pose_T(msg.Pose(orientation=msg.Quaternion(0, 0, 0, 0)))


def test_connect_reads_both_arms_and_registration(remote):
    robot, reg = remote
    for arm in robot.arms.values():
        assert arm.operating_state() is OperatingState.ENABLED and arm.is_homed()
        assert np.all(np.isfinite(arm.measured_cp().T))
    T = load_registration(reg)
    bim = robot.bimanual(T)
    np.testing.assert_allclose(bim.T_left_base("g2"), T["g2"])


def test_move_cp_moves_the_remote_arm_and_handle_follows_is_busy(remote):
    robot, _ = remote
    g1 = robot.arms["g1"]
    start = g1.measured_cp().T
    goal = _offset(start, [0.006, 0.0, 0.0])
    h = g1.move_cp(goal)
    assert h.is_busy()
    assert h.wait(5.0) and h.outcome() is MotionOutcome.REACHED
    np.testing.assert_allclose(g1.measured_cp().position, goal[:3, 3], atol=1e-6)
    h = g1.jaw.move_jp(0.4)
    assert h.wait(5.0)
    assert abs(g1.jaw.measured_js().position[0] - 0.4) < 1e-9
    back = g1.move_cp(start)
    jaw = g1.jaw.move_jp(0.2)  # a jaw motion alongside does not cut the arm's short
    assert back.wait(5.0) and jaw.wait(5.0)
    assert back.outcome() is jaw.outcome() is MotionOutcome.REACHED


def test_pause_holds_the_remote_arm_within_the_watchdog_period(remote):
    """pause -> PAUSED seen back from the other process; the arm stops there."""
    robot, _ = remote
    g2 = robot.arms["g2"]
    start = g2.measured_cp().T
    latencies = []
    for i in range(10):
        h = g2.move_cp(_offset(start, [0.0, 0.015 if i % 2 == 0 else -0.015, 0.0]))
        time.sleep(0.08)
        t0 = time.perf_counter()
        g2.state_command("pause")
        latencies.append(time.perf_counter() - t0)
        assert g2.operating_state() is OperatingState.PAUSED
        assert h.outcome() is MotionOutcome.STOPPED
        p0 = g2.measured_cp().position
        time.sleep(0.1)
        np.testing.assert_allclose(g2.measured_cp().position, p0, atol=1e-9)  # zero motion after hold
        with pytest.raises(MotionRejected, match="PAUSED"):
            g2.move_cp(start)
        g2.state_command("resume")
    g2.move_cp(start).wait(5.0)
    ms = np.array(latencies) * 1000
    print(f"pause -> remote PAUSED: median {np.median(ms):.1f} ms, max {ms.max():.1f} ms (n={len(ms)})")
    assert np.median(ms) <= 30.0, ms
    assert ms.max() <= 200.0, ms


def test_bad_goals_are_refused_locally_or_by_the_robot(remote):
    robot, _ = remote
    g1 = robot.arms["g1"]
    bad = g1.measured_cp().T
    bad[0, 0] = np.nan
    with pytest.raises(GoalRejected, match="not finite"):
        g1.move_cp(bad)
    far = _offset(g1.measured_cp().T, [0.5, 0.0, 0.0])  # outside the stand-in's workspace
    h = g1.move_cp(far)
    assert not h.wait(2.0)
    assert h.outcome() is MotionOutcome.STOPPED
    assert "workspace" in (g1.last_error() or "")
    assert g1.operating_state() is OperatingState.ENABLED


def test_teleop_take_over_and_hand_back(remote):
    robot, reg = remote
    bim = robot.bimanual(load_registration(reg))
    teleop = robot.teleop(bim, timeout_s=5.0)
    bim.g1.state_command("pause")  # an operator's pause, then the take-over
    assert teleop.take_over("THREAD_SWEEP", 1) is True
    assert bim.g1.operating_state() is OperatingState.ENABLED  # teleop needs it; it holds still
    assert teleop.enabled is True
    teleop.hand_back("retry")
    assert teleop.enabled is False
    assert all(a.operating_state() is OperatingState.ENABLED and not a.is_busy() for a in (bim.g1, bim.g2))


def test_tracking_fault_is_reported_with_its_reason(remote):
    robot, _ = remote
    g2 = robot.arms["g2"]
    g2.servo_cp(_offset(g2.measured_cp().T, [0.02, 0.0, 0.0]))  # 20 mm jump: the arm faults
    ok = robot.arms["g2"].driver.wait_until(lambda: g2.operating_state() is OperatingState.FAULT, 2.0)
    assert ok
    with pytest.raises(RobotFault, match="tracking error"):
        g2.move_cp(g2.measured_cp().T)
    for cmd in ("disable", "enable", "home"):
        g2.state_command(cmd)
    assert g2.driver.wait_until(lambda: not g2.is_busy(), 10.0)
    assert g2.operating_state() is OperatingState.ENABLED and g2.fault_reason() is None


def test_no_robot_on_the_domain_is_one_clear_error():
    domain = _domain()
    t0 = time.monotonic()
    with pytest.raises(NoRobot, match=f"no dVRK on DDS domain {domain}.*/PSM1/measured_cp"):
        connect(DdsRobotConfig(domain_id=domain, connect_timeout_s=1.0))
    assert time.monotonic() - t0 < 5.0


def test_killed_stand_in_is_stale_within_one_second(tmp_path):
    domain = _domain()
    reg = tmp_path / "reg.json"
    proc = start_stand_in(domain, "--camera-hz", "0", "--registration-out", str(reg))
    try:
        robot = connect(DdsRobotConfig(domain_id=domain, connect_timeout_s=30.0))
        bim = robot.bimanual(json.loads(reg.read_text()))
        h = bim.g1.move_cp(_offset(bim.g1.measured_cp().T, [0.0, 0.03, 0.0]))
        proc.kill()
        t0 = time.monotonic()
        with pytest.raises(StaleData, match="measured_cp"):
            h.wait(5.0)  # a wait on the lost arm ends in StaleData (unless the move had ended)...
            while True:  # ... and so does every read after the 0.5 s limit
                bim.g1.measured_cp()
                time.sleep(0.01)
        assert time.monotonic() - t0 < 1.5  # 0.5 s limit + the last sample's age, on a loaded machine
        with pytest.raises(StaleData):  # g2's last sample may be a little younger than g1's
            end = time.monotonic() + 0.5
            while time.monotonic() < end:
                bim.g2.measured_cp()
                time.sleep(0.01)
        with pytest.raises(StaleData):
            bim.g1.move_cp(bim.g1.setpoint_cp().T)
        bim.hold()  # a hold still goes out (and never raises for a lost feed)
        robot.close()
    finally:
        _stop(proc)


def test_pause_sent_just_before_the_feed_goes_stale_ends_at_the_stale_limit(tmp_path):
    """The robot dies just after its last sample: the pause cannot be confirmed, and says so
    once the feed is stale (0.5 s), not after the 5 s confirmation timeout."""
    domain = _domain()
    reg = tmp_path / "reg.json"
    proc = start_stand_in(domain, "--camera-hz", "0", "--registration-out", str(reg))
    try:
        robot = connect(DdsRobotConfig(domain_id=domain, connect_timeout_s=30.0, confirm_timeout_s=5.0))
        psm = robot.arms["g1"]
        proc.kill()
        proc.wait(10)
        t0 = time.monotonic()
        with pytest.raises(StaleData, match="measured_cp"):
            psm.state_command("pause")  # sent while the last sample is still young (or already stale)
        assert time.monotonic() - t0 < 1.5
        robot.close()
    finally:
        _stop(proc)


def test_namespace_and_arm_names_are_options():
    domain = _domain()
    proc = start_stand_in(domain, "--camera-hz", "0", "--namespace", "lab1")
    try:
        with pytest.raises(NoRobot, match="/PSM1/measured_cp"):
            connect(DdsRobotConfig(domain_id=domain, connect_timeout_s=3.0))  # wrong namespace
        cfg = DdsRobotConfig(domain_id=domain, namespace="/lab1", arms=(("g1", "PSM2"), ("g2", "PSM1")),
                             connect_timeout_s=30.0)
        robot = connect(cfg)
        try:
            assert robot.arms["g1"].ros_name == "PSM2"
            assert robot.arms["g1"].operating_state() is OperatingState.ENABLED
        finally:
            robot.close()
    finally:
        _stop(proc)
