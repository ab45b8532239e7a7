"""`stitch plan --bag` / `--folder`: a ROS 2 bag written with rosbags from rendered pairs (as a
lab's `ros2 bag record` of the endoscope would look) plans the same sutures as the PNGs;
bad bags give one clear error each and write nothing."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from console.cli import main
from core.calibration import calibration_from_rig
from core.camera import Intrinsics, StereoRig
from test_plan_command import rendered  # noqa: F401 - the shared rendered pair fixture

TS = get_typestore(Stores.ROS2_HUMBLE)
LEFT, RIGHT = "/stereo/left/image_rect", "/stereo/right/image_rect"


def _header(t_ns: int, frame: str):
    Time, Header = TS.types["builtin_interfaces/msg/Time"], TS.types["std_msgs/msg/Header"]
    return Header(stamp=Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id=frame)


def _image(rgb, t_ns, frame, compressed):
    if compressed:
        ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        assert ok
        return TS.types["sensor_msgs/msg/CompressedImage"](header=_header(t_ns, frame), format="png",
                                                            data=np.frombuffer(png.tobytes(), np.uint8))
    h, w, _ = rgb.shape
    return TS.types["sensor_msgs/msg/Image"](header=_header(t_ns, frame), height=h, width=w, encoding="rgb8",
                                             is_bigendian=0, step=3 * w, data=rgb.reshape(-1).copy())


def _info(rig, side, t_ns):
    cal = calibration_from_rig(rig)
    P = cal.P1 if side == "left" else cal.P2
    ROI = TS.types["sensor_msgs/msg/RegionOfInterest"]
    return TS.types["sensor_msgs/msg/CameraInfo"](
        header=_header(t_ns, f"camera_{side}"), height=cal.image_size[1], width=cal.image_size[0],
        distortion_model="plumb_bob", d=np.zeros(5), k=cal.K1.reshape(-1), r=np.eye(3).reshape(-1),
        p=P.reshape(-1), binning_x=0, binning_y=0,
        roi=ROI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def write_bag(path, rig, left, right, *, storage=StoragePlugin.MCAP, compressed=False, n=2,
              info=True, right_image=None):
    """A bag with ``n`` stereo pairs (the right one 1 us later, as real drivers stamp) and camera info."""
    img_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    with Writer(path, version=9, storage_plugin=storage) as w:
        conns = {t: w.add_connection(t, img_type, typestore=TS) for t in (LEFT, RIGHT)}
        if info:
            infos = {s: w.add_connection(f"/stereo/{s}/camera_info", "sensor_msgs/msg/CameraInfo", typestore=TS)
                     for s in ("left", "right")}
        for i in range(n):
            t = 1_700_000_000_000_000_000 + i * 200_000_000
            if info:
                for s in ("left", "right"):
                    w.write(infos[s], t, TS.serialize_cdr(_info(rig, s, t), "sensor_msgs/msg/CameraInfo"))
            w.write(conns[LEFT], t, TS.serialize_cdr(_image(left, t, "camera_left", compressed), img_type))
            r = right if right_image is None else right_image
            w.write(conns[RIGHT], t + 1000, TS.serialize_cdr(_image(r, t + 1000, "camera_right", compressed), img_type))


def _plan(out, *args):
    assert main(["plan", *args, "--sutures", "6", "--out", str(out)]) == 0
    return json.loads((out / "plan.json").read_text())


@pytest.fixture(scope="module")
def png_plan(rendered, tmp_path_factory):
    d, _, _ = rendered
    return _plan(tmp_path_factory.mktemp("png"), "--left", str(d / "left.png"), "--right",
                 str(d / "right.png"), "--calib", str(d / "rig.yaml"))


@pytest.mark.parametrize("storage,compressed,open_as", [
    (StoragePlugin.MCAP, False, "file"),
    (StoragePlugin.MCAP, True, "folder"),
    (StoragePlugin.SQLITE3, False, "file"),
])
def test_bag_plans_the_same_sutures_as_the_pngs(rendered, png_plan, tmp_path, storage, compressed, open_as):
    _, rig, pair = rendered
    bag = tmp_path / "run"
    write_bag(bag, rig, pair.left, pair.right, storage=storage, compressed=compressed)
    target = bag if open_as == "folder" else next(p for p in bag.iterdir() if p.suffix in (".mcap", ".db3"))
    plan = _plan(tmp_path / "out", "--bag", str(target), "--left-topic", LEFT, "--right-topic", RIGHT)
    for key in ("insertion", "extraction", "positions"):
        np.testing.assert_allclose(plan[key], png_plan[key], atol=1e-12)
    assert plan == png_plan  # the whole plan, to the last digit


def test_folder_of_pairs_plans_the_same_sutures(rendered, png_plan, tmp_path):
    d, _, _ = rendered
    folder = tmp_path / "pairs"
    (folder / "left").mkdir(parents=True)
    (folder / "right").mkdir()
    for side in ("left", "right"):
        (folder / side / "0001.png").write_bytes((d / f"{side}.png").read_bytes())
    plan = _plan(tmp_path / "out", "--folder", str(folder), "--calib", str(d / "rig.yaml"))
    assert plan == png_plan  # the whole plan, to the last digit


def _fails(capsys, tmp_path, *args) -> str:
    out = tmp_path / "never"
    assert main(["plan", *args, "--out", str(out)]) == 2
    assert not out.exists()  # nothing half-written
    err = capsys.readouterr().err
    assert err.count("stitch: error:") == 1
    return err


def test_bag_without_the_topics(rendered, tmp_path, capsys):
    _, rig, pair = rendered
    write_bag(tmp_path / "b", rig, pair.left, pair.right, n=1)
    err = _fails(capsys, tmp_path, "--bag", str(tmp_path / "b"), "--left-topic", "/endoscope/left/image_raw")
    assert "no left topic '/endoscope/left/image_raw'" in err and LEFT in err


def test_bag_with_mismatched_image_sizes(rendered, tmp_path, capsys):
    _, rig, pair = rendered
    write_bag(tmp_path / "b", rig, pair.left, pair.right, n=1, right_image=pair.right[:, :-8].copy())
    err = _fails(capsys, tmp_path, "--bag", str(tmp_path / "b"))
    assert "left image is 1280x960 but right is 1272x960" in err


def test_bag_without_camera_info(rendered, tmp_path, capsys):
    _, rig, pair = rendered
    write_bag(tmp_path / "b", rig, pair.left, pair.right, n=1, info=False)
    err = _fails(capsys, tmp_path, "--bag", str(tmp_path / "b"))
    assert "no camera info for the left camera: topic '/stereo/left/camera_info'" in err


def test_bag_frame_past_the_end(rendered, tmp_path, capsys):
    _, rig, pair = rendered
    write_bag(tmp_path / "b", rig, pair.left, pair.right, n=2)
    err = _fails(capsys, tmp_path, "--bag", str(tmp_path / "b"), "--frame", "3")
    assert "no more stereo pairs (2 read)" in err


def test_a_console_recording_plans_again(rendered, png_plan, tmp_path):
    """What the recorder writes (JPEG + camera info) is a bag `stitch plan --bag` reads."""
    from console.recorder import RunRecorder

    _, rig, pair = rendered
    with RunRecorder(tmp_path, rig, name="run") as rec:
        rec.record_frame(pair.left, pair.right, 1_766_000_000.0)
    mcap = rec.close()
    plan = _plan(tmp_path / "out", "--bag", str(mcap), "--left-topic", "/stereo/left/image_rect/compressed",
                 "--right-topic", "/stereo/right/image_rect/compressed")
    err = np.linalg.norm(np.vstack([np.subtract(plan["insertion"], png_plan["insertion"]),
                                    np.subtract(plan["extraction"], png_plan["extraction"])]), axis=1)
    assert np.median(err) < 0.0005 and err.max() < 0.001, err  # JPEG at quality 85 moves it little


@pytest.mark.parametrize("layout", ["two files", "side by side"])
def test_stereo_video_gives_the_pairs(rendered, tmp_path, layout):
    from console.backends.cameras import VideoFrames
    from core.control.ports import StaleFrames

    _, rig, pair = rendered
    small = [cv2.resize(im, (320, 240), interpolation=cv2.INTER_AREA) for im in (pair.left, pair.right)]
    K = rig.intrinsics
    cal = calibration_from_rig(StereoRig(Intrinsics(K.fx / 4, K.fy / 4, K.cx / 4, K.cy / 4, 320, 240), rig.baseline_m))
    fourcc = cv2.VideoWriter_fourcc(*"MJPG")
    if layout == "two files":
        paths = [tmp_path / "l.avi", tmp_path / "r.avi"]
        for p, im in zip(paths, small):
            w = cv2.VideoWriter(str(p), fourcc, 10.0, (320, 240))
            for _ in range(3):
                w.write(cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
            w.release()
    else:
        paths = [tmp_path / "sbs.avi"]
        w = cv2.VideoWriter(str(paths[0]), fourcc, 10.0, (640, 240))
        for _ in range(3):
            w.write(cv2.cvtColor(np.hstack(small), cv2.COLOR_RGB2BGR))
        w.release()
    src = VideoFrames(paths, cal)
    frames = src.grab(3)
    assert [f.seq for f in frames] == [1, 2, 3] and frames[0].left.shape == (240, 320, 3)
    assert np.abs(frames[0].left.astype(int) - small[0]).mean() < 4.0  # MJPG is lossy
    assert np.abs(frames[0].right.astype(int) - small[1]).mean() < 4.0
    with pytest.raises(StaleFrames, match="no more stereo pairs \\(3 read\\)"):
        src.grab(1)


def test_folder_and_video_errors(rendered, tmp_path):
    from console.backends.cameras import CameraError, FolderFrames, VideoFrames

    _, rig, pair = rendered
    cal = calibration_from_rig(rig)
    (tmp_path / "empty").mkdir()
    with pytest.raises(CameraError, match="no stereo pairs"):
        FolderFrames(tmp_path / "empty", cal)
    d = tmp_path / "small"
    d.mkdir()
    for side, im in (("left", pair.left), ("right", pair.right)):
        cv2.imwrite(str(d / f"{side}_0001.png"), cv2.cvtColor(im[::2, ::2], cv2.COLOR_RGB2BGR))
    with pytest.raises(CameraError, match="images are 640x480 but the calibration is for 1280x960"):
        FolderFrames(d, cal).grab(1)
    with pytest.raises(CameraError, match="cannot open the video"):
        VideoFrames([tmp_path / "missing.avi"], cal)
