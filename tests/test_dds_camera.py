"""The stand-in's stereo camera over DDS (Image + CameraInfo) through DdsCamera, a FrameSource."""

import time

import numpy as np
import pytest

from console.backends.cameras import CameraError, DdsCamera
from console.backends.dds import DdsLink
from console.recorder import RunRecorder
from core.control.ports import StaleFrames
from core.scenario import Scenario
from tests.test_dds_robot import _domain, _stop, start_stand_in


def test_stand_in_camera_pairs_then_stale_after_kill(tmp_path):
    domain = _domain()
    proc = start_stand_in(domain, "--camera-hz", "4")
    link = DdsLink(domain)
    try:
        cam = DdsCamera(link, stale_after_s=1.0)
        rig = cam.wait_ready(30.0)
        sc = Scenario().camera
        assert (rig.intrinsics.width, rig.intrinsics.height) == (sc.width, sc.height)
        assert rig.intrinsics.fx == pytest.approx(sc.focal_px)
        assert rig.baseline_m == pytest.approx(sc.baseline_m)
        frames = cam.grab(2)
        assert [f.left.shape for f in frames] == [(sc.height, sc.width, 3)] * 2
        assert frames[1].t_s > frames[0].t_s and frames[1].seq > frames[0].seq
        f = frames[0]
        assert f.left.std() > 10 and not np.array_equal(f.left, f.right)  # a scene, two views
        assert cam.latest() is frames[1]
        with RunRecorder(tmp_path, rig, name="cam") as rec:
            assert rec.record_frame(f.left, f.right, f.t_s)
        proc.kill()
        t0 = time.monotonic()
        with pytest.raises(StaleFrames, match="no stereo pair for 1.0 s"):
            while True:
                cam.grab(1)
        assert time.monotonic() - t0 < 3.0
    finally:
        link.close()
        _stop(proc)


def test_no_camera_info_is_one_clear_error():
    link = DdsLink(_domain())
    try:
        cam = DdsCamera(link)
        with pytest.raises(CameraError, match="no camera info on /stereo/left/camera_info, /stereo/right/camera_info"):
            cam.wait_ready(0.5)
    finally:
        link.close()
