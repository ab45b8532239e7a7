"""Pinhole projection, the rectified rig, and the rig the simulator builds from a scenario."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.camera import Intrinsics, StereoRig
from core.geometry import axis_angle_to_R, make_T
from core.scenario import CameraConfig
from core.sim.world import rig_from_camera

K = Intrinsics(fx=1600.0, fy=1580.0, cx=639.5, cy=479.5, width=1280, height=960)

pixels = st.tuples(st.floats(-200, 1480), st.floats(-200, 1160))
depths = st.floats(0.05, 5.0)
points = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(0.05, 5.0))


@given(pixels, depths)
def test_deproject_then_project_returns_the_pixel(uv, z):
    P = K.deproject(np.array([uv]), np.array([z]))
    assert P[0, 2] == pytest.approx(z)
    assert np.allclose(K.project(P), [uv], atol=1e-6)


@given(points)
def test_project_then_deproject_returns_the_point(p):
    P = np.array([p])
    uv = K.project(P)
    assert np.allclose(K.deproject(uv, P[:, 2]), P, atol=1e-9)


@given(pixels)
def test_rays_are_unit_and_project_back_to_their_pixel(uv):
    d = K.rays(np.array([uv]))
    assert np.linalg.norm(d) == pytest.approx(1.0)
    assert np.allclose(K.project(d * 0.7), [uv], atol=1e-6)


def test_points_behind_the_camera_project_to_nan():
    uv = K.project(np.array([[0.1, 0.0, -0.5], [0.0, 0.0, 0.0]]))
    assert np.all(np.isnan(uv))


@given(st.floats(0.05, 10.0), st.floats(0.01, 0.5))
def test_depth_and_disparity_are_inverse(z, baseline):
    rig = StereoRig(K, baseline)
    d = rig.disparity_from_depth(np.array([z]))
    assert d[0] == pytest.approx(K.fx * baseline / z)
    assert rig.depth_from_disparity(d)[0] == pytest.approx(z)


def test_non_positive_disparity_and_depth_give_nan():
    rig = StereoRig(K, 0.06)
    assert np.all(np.isnan(rig.depth_from_disparity(np.array([0.0, -3.0, np.nan]))))
    assert np.all(np.isnan(rig.disparity_from_depth(np.array([0.0, -1.0, np.inf]))))


@settings(max_examples=50)
@given(points, st.floats(-np.pi, np.pi), st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)))
def test_rectified_rig_matches_along_rows_with_disparity_fB_over_Z(p, angle, t):
    T_world_left = make_T(axis_angle_to_R(np.array([0.3, -0.5, 0.8]), angle), np.array(t))
    rig = StereoRig(K, 0.06, T_world_left)
    P_left = np.array([p])
    P_world = (T_world_left[:3, :3] @ P_left.T).T + T_world_left[:3, 3]
    uv_l, uv_r = rig.project_left(P_world), rig.project_right(P_world)
    assert np.allclose(uv_l, K.project(P_left), atol=1e-6)
    assert uv_l[0, 1] == pytest.approx(uv_r[0, 1], abs=1e-6)
    assert uv_l[0, 0] - uv_r[0, 0] == pytest.approx(K.fx * 0.06 / p[2], rel=1e-6)


def test_scaled_intrinsics_keep_pixel_centres():
    half = K.scaled(0.5)
    assert (half.width, half.height) == (640, 480)
    P = np.array([[0.05, -0.02, 0.4]])
    assert np.allclose(half.project(P), (K.project(P) + 0.5) * 0.5 - 0.5)


def test_invalid_rigs_and_intrinsics_are_rejected():
    with pytest.raises(ValueError):
        Intrinsics(0.0, 1.0, 0.0, 0.0, 10, 10)
    with pytest.raises(ValueError):
        StereoRig(K, 0.0)
    with pytest.raises(ValueError):
        StereoRig(K, 0.06, np.full((4, 4), np.nan))


@given(st.floats(100, 1000), st.floats(0, 75))
def test_scenario_rig_looks_at_the_wound_from_the_configured_distance_and_tilt(distance_mm, tilt_deg):
    rig = rig_from_camera(CameraConfig(distance_mm=distance_mm, tilt_deg=tilt_deg))
    Kc = rig.intrinsics
    origin_left = rig.world_to_left(np.zeros((1, 3)))[0]
    assert np.allclose(origin_left, [0.0, 0.0, distance_mm / 1000.0], atol=1e-9)
    z_axis = rig.T_world_left[:3, 2]
    assert np.degrees(np.arccos(-z_axis[2])) == pytest.approx(tilt_deg, abs=1e-6)
    assert np.allclose(rig.project_left(np.zeros((1, 3))), [[Kc.cx, Kc.cy]])
    # World x is image right; the wound (world +y) runs up the image.
    uv = rig.project_left(np.array([[0.01, 0.0, 0.0], [0.0, 0.01, 0.0]]))
    assert uv[0, 0] > Kc.cx and uv[0, 1] == pytest.approx(Kc.cy, abs=1e-6)
    assert uv[1, 1] < Kc.cy
    # The right camera sits one baseline along the left camera's x axis.
    d = rig.T_world_right[:3, 3] - rig.T_world_left[:3, 3]
    assert np.allclose(d, rig.baseline_m * rig.T_world_left[:3, 0])
