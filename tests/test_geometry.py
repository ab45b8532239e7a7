"""Rigid-transform helpers: round trips and known answers."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from core.geometry import (
    R_to_axis_angle,
    R_to_wxyz,
    angle_between,
    axis_angle_to_R,
    invert_T,
    look_at_R,
    make_T,
    transform_points,
    wxyz_to_R,
)

unit = st.floats(-1.0, 1.0, allow_nan=False)
axes = st.tuples(unit, unit, unit).filter(lambda v: np.linalg.norm(v) > 0.1)
angles = st.floats(0.0, np.pi, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(axes, angles)
def test_axis_angle_round_trip(axis, angle):
    R = axis_angle_to_R(np.array(axis), angle)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)
    axis2, angle2 = R_to_axis_angle(R)
    assert np.allclose(axis_angle_to_R(axis2, angle2), R, atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(axes, angles)
def test_quaternion_round_trip(axis, angle):
    R = axis_angle_to_R(np.array(axis), angle)
    q = R_to_wxyz(R)
    assert q[0] >= 0 and np.isclose(np.linalg.norm(q), 1.0)
    assert np.allclose(wxyz_to_R(q), R, atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(axes, angles, st.tuples(unit, unit, unit))
def test_invert_T_undoes_transform(axis, angle, t):
    T = make_T(axis_angle_to_R(np.array(axis), angle), np.array(t))
    P = np.random.default_rng(0).normal(size=(10, 3))
    assert np.allclose(transform_points(invert_T(T), transform_points(T, P)), P)
    assert np.allclose(invert_T(T) @ T, np.eye(4), atol=1e-12)


def test_rotation_known_answer():
    R = axis_angle_to_R(np.array([0.0, 0.0, 1.0]), np.pi / 2)
    assert np.allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    assert np.isclose(angle_between(np.array([1.0, 0, 0]), np.array([0, 1.0, 0])), np.pi / 2)


def test_look_at_gives_opencv_axes():
    R = look_at_R(np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0]))
    assert np.allclose(R[:, 2], [0, 0, -1])  # z forward
    assert np.allclose(R[:, 0], [1, 0, 0])  # x right
    assert np.allclose(R[:, 1], [0, -1, 0])  # y = z cross x: right-handed, down in the image
    assert np.isclose(np.linalg.det(R), 1.0)
