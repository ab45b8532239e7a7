"""The robot boundary's value types and helpers (the Protocol conformance of the simulator
is tested in test_sim_dvrk.py)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.geometry import axis_angle_to_R, make_T, wxyz_to_R
from core.robot import Bimanual, PoseStamped, RobotError, check_pose


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.floats(-1, 1), min_size=3, max_size=3).filter(lambda v: np.linalg.norm(v) > 1e-3),
    st.floats(0.0, 3.1),
    st.lists(st.floats(-0.2, 0.2), min_size=3, max_size=3),
)
def test_pose_stamped_helpers_round_trip(axis, angle, t):
    T = make_T(axis_angle_to_R(np.array(axis), angle), np.array(t))
    p = PoseStamped(T=T, t_s=1.5)
    np.testing.assert_allclose(p.position, t)
    assert p.wxyz[0] >= 0
    np.testing.assert_allclose(wxyz_to_R(p.wxyz), T[:3, :3], atol=1e-6)


def test_check_pose_rejects_bad_goals():
    good = make_T(np.eye(3), [0.0, 0.0, -0.15])
    check_pose(good)
    for bad, msg in [
        (np.eye(3), "4x4"),
        (np.full((4, 4), np.nan), "not finite"),
        (make_T(2 * np.eye(3), [0, 0, 0]), "rigid"),
        (make_T(np.diag([1.0, 1.0, -1.0]), [0, 0, 0]), "rigid"),
    ]:
        with pytest.raises(ValueError, match=msg):
            check_pose(bad)


class _Arm:
    def __init__(self, fail: Exception | None):
        self.held = False
        self.fail = fail

    def hold(self):
        self.held = True
        if self.fail is not None:
            raise self.fail


@pytest.mark.parametrize("error", [RobotError("feed lost"), OSError("connection reset"), ValueError("bug")])
def test_bimanual_hold_reaches_both_arms_even_if_one_fails(error):
    g1, g2 = _Arm(fail=error), _Arm(fail=None)
    robot = Bimanual(g1, g2, np.eye(4), np.eye(4), driver=None)  # type: ignore[arg-type]
    with pytest.raises(type(error)) as info:
        robot.hold()
    assert info.value is error
    assert g1.held and g2.held
    assert robot.arm("g2") is g2
    with pytest.raises(KeyError):
        robot.arm("psm3")


def test_bimanual_hold_re_raises_the_first_error_when_both_fail():
    g1, g2 = _Arm(fail=OSError("socket closed")), _Arm(fail=RobotError("feed lost"))
    robot = Bimanual(g1, g2, np.eye(4), np.eye(4), driver=None)  # type: ignore[arg-type]
    with pytest.raises(OSError, match="socket closed"):
        robot.hold()
    assert g1.held and g2.held
