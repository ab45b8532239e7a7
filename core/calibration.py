"""Stereo calibration in the formats users have, and rectification into a :class:`StereoRig`.

Two text formats (the console reads and writes the files; this module only parses and
formats text):

* **OpenCV FileStorage YAML**, as written by ``cv2.stereoCalibrate`` users: ``K1, D1, K2, D2,
  R, T`` (``M1``/``M2`` accepted for ``K1``/``K2``, as in OpenCV's stereo sample) and the image
  size (``image_width`` + ``image_height``, or ``image_size``/``imageSize`` = [w, h]); optional
  ``R1, R2, P1, P2`` rectification. ``R, T`` map left-camera points into the right camera:
  ``p_right = R @ p_left + T`` (OpenCV's convention), so a rectified rig has ``T = (-B, 0, 0)``.
* **ROS ``camera_info`` YAML**, one file per camera (``camera_calibration_parsers`` layout):
  ``image_width, image_height, camera_matrix, distortion_coefficients,
  rectification_matrix, projection_matrix``; the right camera's ``P[0, 3] = -fx * B``.

A calibration that is not already rectified is rectified with ``cv2.stereoRectify`` (or with
its stored R1/R2/P1/P2), giving the rectified rig and the remap tables for both images.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from typing import Any, Mapping

import cv2
import numpy as np
import yaml

from core.camera import Intrinsics, StereoRig
from core.geometry import Array, make_T


class CalibrationError(ValueError):
    """A calibration that cannot be used; the message names the offending key."""


@dataclass(frozen=True)
class StereoCalibration:
    """A (possibly unrectified) stereo calibration, OpenCV conventions.

    K1, K2: (3, 3); D1, D2: (k,) distortion (OpenCV order k1 k2 p1 p2 [k3 ...]); R: (3, 3) and
    T: (3,) metres with ``p_right = R p_left + T``; image_size: (width, height) px. R1, R2
    (3, 3) and P1, P2 (3, 4) are the rectification if it is known.
    """

    K1: Array
    D1: Array
    K2: Array
    D2: Array
    R: Array
    T: Array
    image_size: tuple[int, int]
    R1: Array | None = None
    R2: Array | None = None
    P1: Array | None = None
    P2: Array | None = None

    def __post_init__(self) -> None:
        shapes = {"K1": (3, 3), "K2": (3, 3), "R": (3, 3), "T": (3,)}
        for name, shape in shapes.items():
            a = np.asarray(getattr(self, name), dtype=float)
            if a.size != int(np.prod(shape)):
                raise CalibrationError(f"{name}: expected {shape[0]}x{shape[-1] if len(shape) > 1 else 1} values, got {a.size}")
            object.__setattr__(self, name, a.reshape(shape))
        for name in ("D1", "D2"):
            a = np.asarray(getattr(self, name), dtype=float).reshape(-1)
            if a.size not in (0, 4, 5, 8, 12, 14):
                raise CalibrationError(f"{name}: expected 4, 5, 8, 12 or 14 distortion coefficients, got {a.size}")
            object.__setattr__(self, name, a)
        for name, shape in (("R1", (3, 3)), ("R2", (3, 3)), ("P1", (3, 4)), ("P2", (3, 4))):
            v = getattr(self, name)
            if v is not None:
                a = np.asarray(v, dtype=float)
                if a.size != shape[0] * shape[1]:
                    raise CalibrationError(f"{name}: expected {shape[0]}x{shape[1]} values, got {a.size}")
                object.__setattr__(self, name, a.reshape(shape))
        for name in ("K1", "D1", "K2", "D2", "R", "T"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise CalibrationError(f"{name}: contains non-finite values")
        w, h = self.image_size
        if int(w) <= 0 or int(h) <= 0:
            raise CalibrationError(f"image size: must be positive, got {w}x{h}")
        object.__setattr__(self, "image_size", (int(w), int(h)))
        for name in ("K1", "K2"):
            K = getattr(self, name)
            if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1.0) > 1e-9:
                raise CalibrationError(f"{name}: not a camera matrix (need fx, fy > 0 and K[2,2] = 1)")
        if abs(np.linalg.det(self.R) - 1.0) > 1e-3 or not np.allclose(self.R @ self.R.T, np.eye(3), atol=1e-3):
            raise CalibrationError("R: not a rotation matrix")
        if np.linalg.norm(self.T) <= 0:
            raise CalibrationError("T: the baseline must not be zero")

    @property
    def is_rectified(self) -> bool:
        """Already rectified: equal pinhole cameras, no distortion, right camera on the +x axis."""
        return bool(
            np.allclose(self.K1, self.K2, atol=1e-6)
            and abs(self.K1[0, 1]) < 1e-9
            and not np.any(self.D1)
            and not np.any(self.D2)
            and np.allclose(self.R, np.eye(3), atol=1e-9)
            and self.T[0] < 0
            and np.allclose(self.T[1:], 0.0, atol=1e-9)
        )


def calibration_from_rig(rig: StereoRig) -> StereoCalibration:
    """The calibration of a rectified rig (no distortion, T = (-B, 0, 0))."""
    K = rig.intrinsics.K
    P1 = np.hstack([K, np.zeros((3, 1))])
    P2 = P1.copy()
    P2[0, 3] = -K[0, 0] * rig.baseline_m
    return StereoCalibration(
        K1=K, D1=np.zeros(5), K2=K, D2=np.zeros(5), R=np.eye(3),
        T=np.array([-rig.baseline_m, 0.0, 0.0]),
        image_size=(rig.intrinsics.width, rig.intrinsics.height),
        R1=np.eye(3), R2=np.eye(3), P1=P1, P2=P2,
    )


# ----------------------------------------------------------------------------- OpenCV YAML
class _OpenCvLoader(yaml.SafeLoader):
    """PyYAML loader that understands OpenCV's ``!!opencv-matrix`` tag."""


def _opencv_matrix(loader: yaml.SafeLoader, node: yaml.Node) -> dict:
    return loader.construct_mapping(node, deep=True)


_OpenCvLoader.add_constructor("tag:yaml.org,2002:opencv-matrix", _opencv_matrix)


def _load_yaml(text: str, what: str) -> Mapping[str, Any]:
    # OpenCV writes a "%YAML:1.0" directive that PyYAML does not accept.
    body = re.sub(r"^\s*%YAML[:\s]\s*[0-9.]+\s*$", "", text, count=1, flags=re.MULTILINE)
    try:
        data = yaml.load(body, Loader=_OpenCvLoader)
    except yaml.YAMLError as exc:
        raise CalibrationError(f"{what} is not valid YAML: {exc}") from exc
    if not isinstance(data, Mapping):
        raise CalibrationError(f"{what} must be a YAML mapping of calibration keys")
    return data


def _matrix(data: Mapping[str, Any], key: str, shape: tuple[int, int] | None) -> Array:
    """A matrix from an opencv-matrix / ROS {rows, cols, data} mapping or a plain list."""
    if key not in data:
        raise CalibrationError(f"{key}: missing")
    v = data[key]
    try:
        if isinstance(v, Mapping):
            if "data" not in v:
                raise CalibrationError(f"{key}: a matrix needs 'data'")
            a = np.asarray(v["data"], dtype=float).reshape(-1)
            rows, cols = int(v.get("rows", 1)), int(v.get("cols", a.size))
            if rows * cols != a.size:
                raise CalibrationError(f"{key}: rows x cols = {rows}x{cols} but {a.size} values")
            a = a.reshape(rows, cols)
        else:
            a = np.asarray(v, dtype=float)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, CalibrationError):
            raise
        raise CalibrationError(f"{key}: not a numeric matrix ({exc})") from exc
    if shape is not None:
        if a.size != shape[0] * shape[1]:
            raise CalibrationError(f"{key}: expected {shape[0]}x{shape[1]} values, got {a.size}")
        a = a.reshape(shape)
    if not np.all(np.isfinite(a)):
        raise CalibrationError(f"{key}: contains non-finite values")
    return a


def _first_key(data: Mapping[str, Any], *keys: str) -> str | None:
    return next((k for k in keys if k in data), None)


def _image_size(data: Mapping[str, Any]) -> tuple[int, int]:
    if "image_width" in data or "image_height" in data:
        try:
            return int(data["image_width"]), int(data["image_height"])
        except KeyError as exc:
            raise CalibrationError(f"{exc.args[0]}: missing (image_width and image_height go together)") from exc
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"image_width/image_height: not integers ({exc})") from exc
    key = _first_key(data, "image_size", "imageSize", "size")
    if key is None:
        raise CalibrationError("image size: missing (image_width + image_height, or image_size: [w, h])")
    a = _matrix(data, key, None).reshape(-1)
    if a.size != 2:
        raise CalibrationError(f"{key}: expected [width, height], got {a.size} values")
    return int(a[0]), int(a[1])


def parse_opencv_yaml(text: str) -> StereoCalibration:
    """Parse an OpenCV FileStorage YAML stereo calibration."""
    data = _load_yaml(text, "OpenCV calibration")

    def get(name: str, aliases: tuple[str, ...], shape: tuple[int, int] | None) -> Array:
        key = _first_key(data, name, *aliases)
        if key is None:
            raise CalibrationError(f"{name}: missing")
        return _matrix(data, key, shape)

    K1 = get("K1", ("M1", "cameraMatrix1"), (3, 3))
    D1 = get("D1", ("distCoeffs1",), None).reshape(-1)
    K2 = get("K2", ("M2", "cameraMatrix2"), (3, 3))
    D2 = get("D2", ("distCoeffs2",), None).reshape(-1)
    R = get("R", (), (3, 3))
    T = get("T", (), None).reshape(-1)
    size = _image_size(data)
    rect = {k: _matrix(data, k, None) for k in ("R1", "R2", "P1", "P2") if k in data}
    if rect and len(rect) != 4:
        missing = sorted({"R1", "R2", "P1", "P2"} - set(rect))
        raise CalibrationError(f"{missing[0]}: missing (R1, R2, P1, P2 go together)")
    return StereoCalibration(K1=K1, D1=D1, K2=K2, D2=D2, R=R, T=T, image_size=size, **rect)


def opencv_yaml(calib: StereoCalibration) -> str:
    """The calibration as OpenCV FileStorage YAML text (what ``cv2.FileStorage`` writes)."""
    fs = cv2.FileStorage("", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY | cv2.FILE_STORAGE_FORMAT_YAML)
    fs.write("image_width", int(calib.image_size[0]))
    fs.write("image_height", int(calib.image_size[1]))
    for name in ("K1", "D1", "K2", "D2", "R"):
        a = np.asarray(getattr(calib, name), dtype=np.float64)
        fs.write(name, a.reshape(1, -1) if a.ndim == 1 else a)
    fs.write("T", calib.T.reshape(3, 1).astype(np.float64))
    for name in ("R1", "R2", "P1", "P2"):
        v = getattr(calib, name)
        if v is not None:
            fs.write(name, np.asarray(v, dtype=np.float64))
    return fs.releaseAndGetString()


# ----------------------------------------------------------------------------- ROS camera_info
def _parse_camera_info(text: str, which: str) -> dict[str, Any]:
    data = _load_yaml(text, f"{which} camera_info")

    def mat(key: str, shape: tuple[int, int] | None) -> Array:
        try:
            return _matrix(data, key, shape)
        except CalibrationError as exc:
            raise CalibrationError(f"{which} camera_info: {exc}") from None

    try:
        size = int(data["image_width"]), int(data["image_height"])
    except KeyError as exc:
        raise CalibrationError(f"{which} camera_info: {exc.args[0]}: missing") from None
    except (TypeError, ValueError):
        raise CalibrationError(f"{which} camera_info: image_width/image_height: not integers") from None
    model = data.get("distortion_model", "plumb_bob")
    if model not in ("plumb_bob", "rational_polynomial"):
        raise CalibrationError(f"{which} camera_info: distortion_model: {model!r} is not supported (plumb_bob, rational_polynomial)")
    return {
        "size": size,
        "K": mat("camera_matrix", (3, 3)),
        "D": mat("distortion_coefficients", None).reshape(-1),
        "R": mat("rectification_matrix", (3, 3)),
        "P": mat("projection_matrix", (3, 4)),
    }


def parse_ros_camera_info(left_text: str, right_text: str) -> StereoCalibration:
    """Parse a left + right pair of ROS ``camera_info`` YAML texts."""
    left = _parse_camera_info(left_text, "left")
    right = _parse_camera_info(right_text, "right")
    if left["size"] != right["size"]:
        raise CalibrationError(f"image size: left {left['size']} and right {right['size']} differ")
    P2 = right["P"]
    if abs(P2[0, 0]) < 1e-12 or P2[0, 3] >= 0:
        raise CalibrationError("right camera_info: projection_matrix: P[0,3] must be -fx * baseline < 0")
    baseline = -P2[0, 3] / P2[0, 0]
    R1, R2 = left["R"], right["R"]
    # Rectified frames differ by -B along x: p_rect_r = p_rect_l - (B, 0, 0).
    R = R2.T @ R1
    T = -R2.T @ np.array([baseline, 0.0, 0.0])
    return StereoCalibration(
        K1=left["K"], D1=left["D"], K2=right["K"], D2=right["D"], R=R, T=T,
        image_size=left["size"], R1=R1, R2=R2, P1=left["P"], P2=P2,
    )


def _camera_info_text(name: str, size: tuple[int, int], K: Array, D: Array, R: Array, P: Array) -> str:
    def m(a: Array) -> dict:
        a = np.atleast_2d(np.asarray(a, dtype=float))
        return {"rows": int(a.shape[0]), "cols": int(a.shape[1]), "data": [float(x) for x in a.reshape(-1)]}

    doc = {
        "image_width": int(size[0]),
        "image_height": int(size[1]),
        "camera_name": name,
        "camera_matrix": m(K),
        "distortion_model": "plumb_bob" if len(D) <= 5 else "rational_polynomial",
        "distortion_coefficients": m(np.asarray(D).reshape(1, -1)),
        "rectification_matrix": m(R),
        "projection_matrix": m(P),
    }
    return yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)


def ros_camera_info_yaml(calib: StereoCalibration, alpha: float = 0.0) -> tuple[str, str]:
    """(left, right) ROS ``camera_info`` YAML texts, with the rectification filled in."""
    R1, R2, P1, P2 = _rectification(calib, alpha)
    D1 = calib.D1 if calib.D1.size else np.zeros(5)
    D2 = calib.D2 if calib.D2.size else np.zeros(5)
    return (
        _camera_info_text("left", calib.image_size, calib.K1, D1, R1, P1),
        _camera_info_text("right", calib.image_size, calib.K2, D2, R2, P2),
    )


# ----------------------------------------------------------------------------- rectification
@dataclass(frozen=True)
class Rectification:
    """The rectified rig and, if the images need it, the remap tables (H, W) float32.

    ``maps`` is ``(left_x, left_y, right_x, right_y)``, or ``None`` when the calibration was
    already rectified. ``R1`` rotates original-left-camera points into the rectified frame.
    """

    rig: StereoRig
    R1: Array
    maps: tuple[Array, Array, Array, Array] | None

    def apply(self, left: Array, right: Array) -> tuple[Array, Array]:
        """Rectify a raw image pair (bilinear); identity when no maps are needed."""
        if self.maps is None:
            return left, right
        lx, ly, rx, ry = self.maps
        return (
            cv2.remap(left, lx, ly, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
            cv2.remap(right, rx, ry, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
        )


def _rectification(calib: StereoCalibration, alpha: float) -> tuple[Array, Array, Array, Array]:
    if calib.R1 is not None:
        return calib.R1, calib.R2, calib.P1, calib.P2
    R1, R2, P1, P2, _Q, _roi1, _roi2 = cv2.stereoRectify(
        calib.K1, calib.D1, calib.K2, calib.D2, calib.image_size, calib.R, calib.T.reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha,
    )
    return R1, R2, P1, P2


def with_rectification(calib: StereoCalibration, alpha: float = 0.0) -> StereoCalibration:
    """``calib`` with its rectification (R1, R2, P1, P2) filled in (computed if unknown)."""
    if calib.R1 is not None:
        return calib
    R1, R2, P1, P2 = _rectification(calib, alpha)
    return dataclasses.replace(calib, R1=R1, R2=R2, P1=P1, P2=P2)


def rectify(
    calib: StereoCalibration, T_world_left: Array | None = None, alpha: float = 0.0
) -> Rectification:
    """The rectified :class:`StereoRig` of ``calib`` (and remap tables if it needs them).

    ``T_world_left`` is the pose of the original left camera in the world; the rectified left
    camera shares its centre, rotated by R1. ``alpha`` is OpenCV's free scaling (0 = only
    valid pixels, 1 = all source pixels) when ``cv2.stereoRectify`` is used.
    """
    T_wl = np.eye(4) if T_world_left is None else np.asarray(T_world_left, dtype=float)
    w, h = calib.image_size
    if calib.is_rectified:
        K = calib.K1
        rig = StereoRig(
            Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h), float(-calib.T[0]), T_wl
        )
        return Rectification(rig, np.eye(3), None)
    R1, R2, P1, P2 = _rectification(calib, alpha)
    if abs(P1[0, 0] - P2[0, 0]) > 1e-6 * P1[0, 0] or abs(P1[0, 2] - P2[0, 2]) > 1e-6 * P1[0, 0]:
        raise CalibrationError("P1, P2: rectified cameras must share fx and cx (zero-disparity rectification)")
    baseline = -P2[0, 3] / P2[0, 0]
    if not baseline > 0:
        raise CalibrationError(f"P2: the rectified right camera must be at +x, got baseline {baseline}")
    intr = Intrinsics(P1[0, 0], P1[1, 1], P1[0, 2], P1[1, 2], w, h)
    maps_l = cv2.initUndistortRectifyMap(calib.K1, calib.D1, R1, P1[:, :3], (w, h), cv2.CV_32FC1)
    maps_r = cv2.initUndistortRectifyMap(calib.K2, calib.D2, R2, P2[:, :3], (w, h), cv2.CV_32FC1)
    rig = StereoRig(intr, float(baseline), T_wl @ make_T(np.asarray(R1).T, np.zeros(3)))
    return Rectification(rig, np.asarray(R1), (maps_l[0], maps_l[1], maps_r[0], maps_r[1]))
