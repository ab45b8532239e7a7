"""Calibration files in both user formats, round trips, and rectification with OpenCV."""

import cv2
import numpy as np
import pytest

from core.calibration import (
    CalibrationError,
    StereoCalibration,
    calibration_from_rig,
    opencv_yaml,
    parse_opencv_yaml,
    parse_ros_camera_info,
    rectify,
    ros_camera_info_yaml,
)
from core.geometry import axis_angle_to_R
from core.scenario import CameraConfig
from core.sim.world import rig_from_camera


def unrectified() -> StereoCalibration:
    """A realistic raw calibration: different cameras, distortion, a slightly rotated pair."""
    return StereoCalibration(
        K1=np.array([[1500.0, 0, 630], [0, 1510, 470], [0, 0, 1]]),
        D1=np.array([-0.1, 0.05, 0.001, 0.0005, 0.0]),
        K2=np.array([[1550.0, 0, 650], [0, 1540, 490], [0, 0, 1]]),
        D2=np.array([-0.08, 0.03, 0.0, 0.001, 0.0]),
        R=axis_angle_to_R(np.array([0.2, 1.0, 0.1]), 0.03),
        T=np.array([-0.06, 0.002, 0.001]),
        image_size=(1280, 960),
    )


def assert_same(a: StereoCalibration, b: StereoCalibration) -> None:
    for name in ("K1", "D1", "K2", "D2", "R", "T", "R1", "R2", "P1", "P2"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert np.allclose(x, y, atol=1e-12), name
    assert a.image_size == b.image_size


def test_opencv_yaml_round_trips_raw_and_rectified_calibrations():
    for calib in (unrectified(), calibration_from_rig(rig_from_camera(CameraConfig()))):
        assert_same(parse_opencv_yaml(opencv_yaml(calib)), calib)


def test_opencv_yaml_is_what_cv2_filestorage_reads():
    calib = unrectified()
    fs = cv2.FileStorage(opencv_yaml(calib), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    assert np.allclose(fs.getNode("K1").mat(), calib.K1)
    assert np.allclose(fs.getNode("T").mat().ravel(), calib.T)
    assert int(fs.getNode("image_width").real()) == 1280


def test_parses_files_written_by_cv2_filestorage_with_the_stereo_sample_names():
    calib = unrectified()
    fs = cv2.FileStorage("", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY | cv2.FILE_STORAGE_FORMAT_YAML)
    for name, value in (("M1", calib.K1), ("D1", calib.D1), ("M2", calib.K2), ("D2", calib.D2), ("R", calib.R), ("T", calib.T)):
        fs.write(name, np.asarray(value, dtype=np.float64).reshape(value.shape[0], -1))
    fs.write("image_size", np.array([[1280, 960]], dtype=np.float64))
    parsed = parse_opencv_yaml(fs.releaseAndGetString())
    assert_same(parsed, calib)


def test_parses_the_old_opencv_header_and_plain_lists():
    text = """%YAML:1.0
---
K1: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1500., 0., 630., 0., 1510., 470., 0., 0., 1. ]
D1: [-0.1, 0.05, 0.001, 0.0005, 0.0]
K2: [[1550, 0, 650], [0, 1540, 490], [0, 0, 1]]
D2: [-0.08, 0.03, 0.0, 0.001, 0.0]
R: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
T: [-0.06, 0.0, 0.0]
imageSize: [1280, 960]
"""
    calib = parse_opencv_yaml(text)
    assert calib.K1[0, 0] == 1500.0 and calib.K2[1, 2] == 490.0
    assert calib.image_size == (1280, 960) and not calib.is_rectified


def test_ros_camera_info_round_trips_and_keeps_the_rectification():
    calib = unrectified()
    left, right = ros_camera_info_yaml(calib)
    assert "camera_matrix:" in left and "projection_matrix:" in right
    parsed = parse_ros_camera_info(left, right)
    assert np.allclose(parsed.K1, calib.K1) and np.allclose(parsed.D2, calib.D2)
    assert np.allclose(parsed.R, calib.R, atol=1e-9)
    assert np.allclose(parsed.T, calib.T, atol=1e-9)
    again = parse_ros_camera_info(*ros_camera_info_yaml(parsed))
    assert_same(again, parsed)
    # The same rectified rig either way.
    a, b = rectify(calib).rig, rectify(parsed).rig
    assert a.intrinsics == b.intrinsics and a.baseline_m == pytest.approx(b.baseline_m)


def test_a_rectified_calibration_gives_the_rig_back_without_remapping():
    rig = rig_from_camera(CameraConfig())
    rect = rectify(parse_opencv_yaml(opencv_yaml(calibration_from_rig(rig))), rig.T_world_left)
    assert rect.maps is None
    assert rect.rig.intrinsics == rig.intrinsics and rect.rig.baseline_m == pytest.approx(rig.baseline_m)
    assert np.allclose(rect.rig.T_world_left, rig.T_world_left)
    img = np.zeros((960, 1280), np.uint8)
    assert rect.apply(img, img)[0] is img


def _bilinear(m: np.ndarray, u: float, v: float) -> float:
    return float(cv2.getRectSubPix(m, (1, 1), (u, v))[0, 0])


def test_rectification_maps_send_rectified_pixels_to_where_the_raw_cameras_saw_the_point():
    calib = unrectified()
    rect = rectify(calib)
    rig = rect.rig
    lx, ly, rx, ry = rect.maps
    rng = np.random.default_rng(0)
    P_left = np.column_stack([rng.uniform(-0.05, 0.05, 20), rng.uniform(-0.04, 0.04, 20), rng.uniform(0.25, 0.5, 20)])
    raw_l, _ = cv2.projectPoints(P_left, np.zeros(3), np.zeros(3), calib.K1, calib.D1)
    raw_r, _ = cv2.projectPoints(P_left, cv2.Rodrigues(calib.R)[0], calib.T, calib.K2, calib.D2)
    P_rect = P_left @ rect.R1.T
    uv_l = rig.intrinsics.project(P_rect)
    uv_r = rig.intrinsics.project(P_rect - [rig.baseline_m, 0.0, 0.0])
    # Rectified: same row, disparity fx * B / Z.
    assert np.allclose(uv_l[:, 1], uv_r[:, 1], atol=1e-6)
    assert np.allclose(uv_l[:, 0] - uv_r[:, 0], rig.intrinsics.fx * rig.baseline_m / P_rect[:, 2])
    inside = np.all((uv_l >= 2) & (uv_l < [1277, 957]) & (uv_r >= 2) & (uv_r < [1277, 957]), axis=1)
    assert inside.sum() >= 10
    for k in np.nonzero(inside)[0]:
        for (u, v), (mx, my), raw in (((uv_l[k]), (lx, ly), raw_l[k, 0]), ((uv_r[k]), (rx, ry), raw_r[k, 0])):
            assert _bilinear(mx, u, v) == pytest.approx(raw[0], abs=0.05)
            assert _bilinear(my, u, v) == pytest.approx(raw[1], abs=0.05)


@pytest.mark.parametrize(
    "text, message",
    [
        ("K1: [1, 2]\n", "K1: expected 3x3"),
        ("foo: 1\n", "K1: missing"),
        ("- 1\n", "must be a YAML mapping"),
        ("K1: {rows: 3, cols: 3, data: [1, 2]}\n", "K1: rows x cols = 3x3 but 2 values"),
        ("K1: [a, b]\n", "K1: not a numeric matrix"),
        ("K1: [1\n", "not valid YAML"),
    ],
)
def test_bad_opencv_files_give_errors_naming_the_key(text, message):
    with pytest.raises(CalibrationError, match=message):
        parse_opencv_yaml(text)


def test_missing_and_impossible_values_are_named():
    good = opencv_yaml(unrectified())
    with pytest.raises(CalibrationError, match="image size: missing"):
        parse_opencv_yaml(good.replace("image_width", "w").replace("image_height", "h"))
    with pytest.raises(CalibrationError, match="T: missing"):
        parse_opencv_yaml(good.replace("\nT:", "\nTT:"))
    with pytest.raises(CalibrationError, match="R: not a rotation"):
        StereoCalibration(np.eye(3), np.zeros(5), np.eye(3), np.zeros(5), 2 * np.eye(3), np.array([-0.06, 0, 0]), (640, 480))
    with pytest.raises(CalibrationError, match="T: the baseline must not be zero"):
        StereoCalibration(np.eye(3), np.zeros(5), np.eye(3), np.zeros(5), np.eye(3), np.zeros(3), (640, 480))
    with pytest.raises(CalibrationError, match="D1: expected 4, 5, 8"):
        StereoCalibration(np.eye(3), np.zeros(3), np.eye(3), np.zeros(5), np.eye(3), np.array([-0.06, 0, 0]), (640, 480))


def test_bad_ros_files_name_the_camera_and_key():
    left, right = ros_camera_info_yaml(unrectified())
    with pytest.raises(CalibrationError, match="right camera_info: projection_matrix: missing"):
        parse_ros_camera_info(left, right.replace("projection_matrix", "projection"))
    with pytest.raises(CalibrationError, match="left camera_info: distortion_model: 'fisheye'"):
        parse_ros_camera_info(left.replace("plumb_bob", "fisheye"), right)
    with pytest.raises(CalibrationError, match="image size: left"):
        parse_ros_camera_info(left, right.replace("image_width: 1280", "image_width: 640"))


def test_stitch_calib_rectifies_and_converts_between_the_formats(tmp_path, capsys):
    from console.cli import main

    raw = tmp_path / "stereo.yaml"
    raw.write_text(opencv_yaml(unrectified()))
    out, ros = tmp_path / "rect.yaml", tmp_path / "ros"
    assert main(["calib", "--opencv", str(raw), "--out", str(out), "--ros-out", str(ros)]) == 0
    assert "rectified with OpenCV" in capsys.readouterr().out
    written = parse_opencv_yaml(out.read_text())
    assert written.R1 is not None  # the rectification is stored
    expected = rectify(unrectified()).rig
    for calib in (written, parse_ros_camera_info((ros / "left.yaml").read_text(), (ros / "right.yaml").read_text())):
        rig = rectify(calib).rig
        assert rig.intrinsics == expected.intrinsics
        assert rig.baseline_m == pytest.approx(expected.baseline_m)


def test_stitch_calib_reports_bad_files_clearly(tmp_path, capsys):
    from console.cli import main

    bad = tmp_path / "bad.yaml"
    bad.write_text("K1: [1, 2, 3]\n")
    assert main(["calib", "--opencv", str(bad)]) == 2
    assert f"{bad}: K1: expected 3x3" in capsys.readouterr().err
    assert main(["calib", "--ros", str(tmp_path / "l.yaml"), str(tmp_path / "r.yaml")]) == 2
    assert "calibration file not found" in capsys.readouterr().err
