"""View data built in one place (console.scene_view): the 3D view's scene cloud, recomputed
from the camera's newest pair once per subtask (each phase change), not on every frame of the
view loop; the status's plan and needle, in the world frame as the 3D view has them."""

from __future__ import annotations

import dataclasses
import threading
from types import SimpleNamespace

import numpy as np

from console.scene_view import SceneView, centre_sigma_m, needle_world, plan_world
from core.camera import Intrinsics, StereoRig
from core.control.controller import RunStatus
from core.control.machine import Phase
from core.frames import StereoFrame
from core.geometry import axis_angle_to_R, invert_T, make_T, transform_points
from tests.test_subtasks import make_plan, some_needle

RIG = StereoRig(Intrinsics(400.0, 400.0, 159.5, 119.5, 320, 240), 0.005)


class _Camera:
    """A frame source with a new pair per grab (the view only reads ``latest``)."""

    def __init__(self) -> None:
        self.rig, self._lock, self.n = RIG, threading.Lock(), 0
        self._latest: StereoFrame | None = None

    def grab(self, k: int = 1) -> list[StereoFrame]:
        with self._lock:
            self.n += 1
            img = np.full((240, 320, 3), 40 + self.n, np.uint8)
            self._latest = StereoFrame(img, img, float(self.n), self.n)
            return [self._latest]

    def latest(self) -> StereoFrame | None:
        return self._latest


class _FlatBackend:
    """A wall 10 cm from the camera (10 px of disparity at half size); counts its computations."""

    name = "flat"
    computed = 0

    def compute(self, left, right, roi=None):
        _FlatBackend.computed += 1
        return np.full(left.shape[:2], 10.0, np.float32)


def _status(phase: Phase, suture: int = 1) -> RunStatus:
    pts = np.array([[-0.0045, 0.0, 0.1], [-0.0045, 0.01, 0.1]])
    top = SimpleNamespace(point=(0.0, 0.0, 0.095), normal=(0.0, 0.0, -1.0))  # 5 mm above the bites, facing z-
    plan = SimpleNamespace(in_frame=lambda T, frame: SimpleNamespace(
        insertion=pts, extraction=pts + [0.009, 0, 0], centreline=pts, top_plane=top))
    return RunStatus(phase=phase, suture=suture, n_sutures=2, plan=plan, plan_hash="ab" * 32,
                     suture_hash="cd" * 32, needle=None, needle_found=None, pause_source="", robot={},
                     world=None, left_image=None, t_s=0.0)


def test_the_scene_cloud_is_refreshed_once_per_subtask():
    T = np.eye(4)
    T[2, 3] = -0.07  # the wall lies at z = 3 cm in the world, inside the work site kept
    cam, now = _Camera(), {"status": _status(Phase.AWAITING_APPROVAL)}
    view = SceneView(lambda: now["status"], cam, T, 0.1, backend_factory=lambda rig, lo, hi: _FlatBackend())
    _FlatBackend.computed = 0
    cam.grab()
    first = view.frame()
    assert first.scene_version == 1 and first.scene_points is not None and len(first.scene_points) > 100
    assert np.allclose(first.scene_points[:, 2], 0.03, atol=0.002)
    versions = []
    for phase in (Phase.PRE_INSERTION, Phase.INSERTION, Phase.THREAD_SWEEP, Phase.EXTRACTION):
        now["status"] = _status(phase)
        for _ in range(5):  # the view loop at 5 Hz, the arms moving: a new camera pair each time
            cam.grab()
            versions.append(view.frame().scene_version)
    assert versions == [v for v in (2, 3, 4, 5) for _ in range(5)]  # one new cloud per subtask
    assert _FlatBackend.computed == 5  # stereo once per subtask, not per frame
    now["status"] = _status(Phase.AWAITING_APPROVAL, suture=2)  # the next suture's approval
    assert view.frame().scene_version == 6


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


def test_each_bite_has_a_pin_up_above_the_wound_top():
    """The bites lie on the walls below the top, hidden behind the wall from most views: the
    view gives each a pin from the bite up the top plane's normal to 3 mm above the top."""
    from console.scene_view import PIN_ABOVE_TOP_M, plan_pins

    plan = _status(Phase.AWAITING_APPROVAL).plan.in_frame(np.eye(4), "world")
    pins = plan_pins(plan)
    assert pins.shape == (4, 2, 3)
    np.testing.assert_allclose(pins[:, 0], np.vstack([plan.insertion, plan.extraction]))
    # the top at z = 0.095 facing -z: each head 3 mm beyond it, straight along the normal
    np.testing.assert_allclose(pins[:, 1, 2], 0.095 - PIN_ABOVE_TOP_M)
    np.testing.assert_allclose(pins[:, 1, :2], pins[:, 0, :2])
