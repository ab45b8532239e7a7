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
        cam = DdsCamera(link, stale_after_s=3.0)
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
        with pytest.raises(StaleFrames, match="no stereo pair for 3.0 s"):
            while True:
                cam.grab(1)
        assert time.monotonic() - t0 < 8.0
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


def test_hand_back_applies_the_scripted_correction_in_the_stand_in():
    """INSERTION 'done': the 'surgeon' put the needle into the tissue by hand; the camera shows it."""
    from console.backends.dds_robot import DdsRobotConfig, connect
    from core.geometry import make_T

    domain = _domain()
    proc = start_stand_in(domain, "--camera-hz", "4")
    cam_link = DdsLink(domain)
    try:
        robot = connect(DdsRobotConfig(domain_id=domain, connect_timeout_s=30.0))
        cam = DdsCamera(cam_link)
        cam.wait_ready(30.0)
        a, b = cam.grab(2)
        bim = robot.bimanual({"g1": make_T(np.eye(3), [0, 0, 0]), "g2": make_T(np.eye(3), [0, 0, 0])})
        teleop = robot.teleop(bim)
        assert teleop.take_over("INSERTION", 1)
        teleop.hand_back("done")
        cam.grab(1)  # a pair rendered before the correction may still be on its way
        c = cam.grab(1)[0]

        def changed(f, g):
            return float(np.mean(np.abs(f.left.astype(int) - g.left.astype(int)).max(axis=2) > 60))

        print(f"changed pixels: noise {changed(a, b):.2e}, after the correction {changed(b, c):.2e}")
        assert changed(a, b) < 1e-4  # sensor noise alone
        assert changed(b, c) > 10 * max(changed(a, b), 1e-5)  # the needle moved
        robot.close()
    finally:
        cam_link.close()
        _stop(proc)
