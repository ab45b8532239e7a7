"""The status's plan and needle are built where the 3D view's are (console.scene_view)."""

from __future__ import annotations

import dataclasses

import numpy as np

from console.scene_view import centre_sigma_m, needle_world, plan_world
from core.geometry import axis_angle_to_R, invert_T, make_T, transform_points
from tests.test_subtasks import make_plan, some_needle


def test_plan_and_needle_in_the_world_frame_through_in_frame():
    T_left_world = make_T(axis_angle_to_R(np.array([1.0, 0.2, 0.0]), 2.4), np.array([0.01, -0.02, 0.15]))
    T_world_left = invert_T(T_left_world)
    world_plan = make_plan()  # the same plan, in the world frame
    cov = np.eye(13) * 1e-8
    cov[:3, :3] = np.diag([1e-6, 4e-6, 9e-6])
    est = dataclasses.replace(some_needle(), covariance=cov)
    snap = {"plan": make_plan(T_left_world), "plan_hash": "ab", "suture_hash": "cd", "needle": est,
            "needle_found": True}
    p = plan_world(snap, T_world_left)
    assert p["frame"] == "world" and p["hash"] == "ab" and p["suture_hash"] == "cd" and p["n"] == world_plan.n
    for k in ("insertion", "extraction", "centreline"):
        assert np.allclose(p[k], getattr(world_plan, k), atol=1e-12)
    n = needle_world(snap, T_world_left)
    assert np.allclose(n["center_world"], transform_points(T_world_left, est.center))
    assert np.allclose(n["tip_world"], transform_points(T_world_left, est.tip))
    assert np.allclose(n["normal_world"], T_world_left[:3, :3] @ est.normal)
    assert np.isclose(n["sigma_m"], np.sqrt(14e-6 / 3.0)) and np.isclose(n["sigma_m"], centre_sigma_m(cov))
    # a replay has no registration: as recorded, in the left camera frame
    assert plan_world(snap, None)["frame"] == "left_camera"
    assert np.array_equal(needle_world(snap, None)["center_world"], est.center)
    assert needle_world({"needle": None, "needle_found": False}, None) == {"found": False}
    assert plan_world({"plan": None}, T_world_left) is None
