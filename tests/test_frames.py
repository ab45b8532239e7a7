"""Plans and needle poses change frame consistently: known rotations, inverse round trips."""

from __future__ import annotations

import numpy as np
import pytest

from core.geometry import axis_angle_to_R, invert_T, make_T
from core.needle.pose import C, L, N, R, RADIUS, NeedlePose, Quality
from core.suture_plan import PlanDiagnostics, PlaneEstimate, SuturePlan

# 90 degrees about z, then 1 m along x: x -> y, y -> -x.
T_KNOWN = make_T(axis_angle_to_R(np.array([0.0, 0.0, 1.0]), np.pi / 2), np.array([1.0, 0.0, 0.0]))


def _random_T(rng: np.random.Generator) -> np.ndarray:
    axis = rng.normal(size=3)
    return make_T(axis_angle_to_R(axis / np.linalg.norm(axis), rng.uniform(-np.pi, np.pi)), rng.normal(size=3))


def _plan() -> SuturePlan:
    n = 3
    pos = np.column_stack([np.zeros(n), [-0.01, 0.0, 0.01], np.full(n, 0.3)])
    pe = PlaneEstimate((0.0, 0.0, 0.3), (0.0, 0.0, -1.0), 100, 1e-4)
    return SuturePlan(
        n=n, positions=pos, insertion=pos - [0.004, 0, 0], extraction=pos + [0.004, 0, 0],
        centreline=np.array([[0, -0.02, 0.3], [0, 0.02, 0.3]]), direction=np.array([0.0, 1.0, 0.0]),
        width_direction=np.array([1.0, 0.0, 0.0]), top_plane=pe, pad_plane=pe, width_m=0.008,
        height_m=0.01, length_m=0.04, spacing_m=0.01, thread_length_m=0.03,
        cinch_m=np.array([0.09, 0.06, 0.03]),
        diagnostics=PlanDiagnostics(1, 1, 1, 1, 1, 1, 0.0, 0.0, 0.0, 0.0, 1.0),
    )


def _pose(rng: np.random.Generator) -> NeedlePose:
    A = rng.normal(size=(13, 13)) * 1e-3
    return NeedlePose(center=np.array([0.0, 0.0, 0.3]), normal=np.array([0.0, 0.0, -1.0]), radius_m=0.01,
                      tip=np.array([0.01, 0.0, 0.3]), swage=np.array([-0.01, 0.0, 0.3]), covariance=A @ A.T,
                      n_measurements=10, confidence=0.9, quality=Quality.GOOD, note="x")


def test_plan_in_a_known_frame():
    plan = _plan()
    w = plan.in_frame(T_KNOWN, frame="world")
    assert w.frame == "world"
    np.testing.assert_allclose(w.positions[0], [1.01, 0.0, 0.3], atol=1e-12)  # (0, -0.01) -> (0.01, 0)
    np.testing.assert_allclose(w.direction, [-1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(w.width_direction, [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(w.insertion[1], [1.0, -0.004, 0.3], atol=1e-12)
    np.testing.assert_allclose(w.top_plane.point, [1.0, 0.0, 0.3], atol=1e-12)
    np.testing.assert_allclose(w.top_plane.normal, [0.0, 0.0, -1.0], atol=1e-12)
    assert (w.width_m, w.length_m, w.diagnostics) == (plan.width_m, plan.length_m, plan.diagnostics)
    assert w.plan_hash != plan.plan_hash  # a different frame is a different plan to approve


def test_plan_round_trip_through_the_inverse():
    rng = np.random.default_rng(3)
    plan = _plan()
    for _ in range(5):
        T = _random_T(rng)
        back = plan.in_frame(T, frame="other").in_frame(invert_T(T), frame=plan.frame)
        for name in ("positions", "insertion", "extraction", "centreline", "direction", "width_direction"):
            np.testing.assert_allclose(getattr(back, name), getattr(plan, name), atol=1e-12)
        np.testing.assert_allclose(back.pad_plane.normal, plan.pad_plane.normal, atol=1e-12)
        assert SuturePlan.from_json(back.to_json()).frame == plan.frame


def test_pose_in_a_known_frame():
    pose = _pose(np.random.default_rng(0))
    w = pose.in_frame(T_KNOWN)
    np.testing.assert_allclose(w.center, [1.0, 0.0, 0.3], atol=1e-12)
    np.testing.assert_allclose(w.tip, [1.0, 0.01, 0.3], atol=1e-12)
    np.testing.assert_allclose(w.swage, [1.0, -0.01, 0.3], atol=1e-12)
    np.testing.assert_allclose(w.normal, [0.0, 0.0, -1.0], atol=1e-12)
    Rz = T_KNOWN[:3, :3]
    for a in (C, L, R, N):
        for b in (C, L, R, N):
            np.testing.assert_allclose(w.covariance[a, b], Rz @ pose.covariance[a, b] @ Rz.T, atol=1e-15)
    # the x variance of the tip becomes its y variance; the radius is untouched
    assert w.covariance[L][1, 4] == pytest.approx(pose.covariance[L][0, 3])
    assert w.covariance[RADIUS, RADIUS] == pose.covariance[RADIUS, RADIUS]
    assert (w.radius_m, w.quality, w.confidence, w.note) == (pose.radius_m, pose.quality, pose.confidence, pose.note)


def test_pose_round_trip_through_the_inverse_keeps_the_spread():
    rng = np.random.default_rng(4)
    pose = _pose(rng)
    for _ in range(5):
        T = _random_T(rng)
        moved = pose.in_frame(T)
        assert np.linalg.eigvalsh(moved.covariance) == pytest.approx(np.linalg.eigvalsh(pose.covariance), abs=1e-15)
        back = moved.in_frame(invert_T(T))
        for name in ("center", "tip", "swage", "normal", "covariance"):
            np.testing.assert_allclose(getattr(back, name), getattr(pose, name), atol=1e-12)


@pytest.mark.parametrize("T", [np.eye(3), np.diag([2.0, 1.0, 1.0, 1.0]), np.diag([-1.0, 1.0, 1.0, 1.0])])
def test_a_non_rigid_transform_is_refused(T):
    with pytest.raises(ValueError, match="T_new_old"):
        _plan().in_frame(T, frame="x")
    with pytest.raises(ValueError, match="T_new_old"):
        _pose(np.random.default_rng(1)).in_frame(T)
