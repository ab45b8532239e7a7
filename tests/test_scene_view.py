"""The 3D view's scene cloud: recomputed from the camera's newest pair once per subtask
(each phase change), not on every frame of the view loop."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np

from console.scene_view import SceneView
from core.camera import Intrinsics, StereoRig
from core.control.controller import RunStatus
from core.control.machine import Phase
from core.frames import StereoFrame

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
    plan = SimpleNamespace(in_frame=lambda T, frame: SimpleNamespace(
        insertion=pts, extraction=pts + [0.009, 0, 0], centreline=pts))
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
