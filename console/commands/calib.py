"""`stitch calib`: read a stereo calibration the way users have it, rectify it, write it out.

Reads OpenCV FileStorage YAML (``--opencv FILE``, as ``cv2.stereoCalibrate`` users write it)
or a left + right pair of ROS ``camera_info`` YAML files (``--ros LEFT RIGHT``), rectifies
it with OpenCV if it is not rectified yet, prints the rectified rig, and optionally writes
the calibration back in either format (``--out`` OpenCV YAML, ``--ros-out DIR``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from console.errors import UserError


def register(add) -> None:
    p = add(None, "calib", "check, rectify and convert a stereo calibration (OpenCV or ROS YAML)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--opencv", metavar="FILE", help="OpenCV FileStorage YAML (K1 D1 K2 D2 R T, image size)")
    src.add_argument("--ros", nargs=2, metavar=("LEFT", "RIGHT"), help="ROS camera_info YAML of each camera")
    p.add_argument("--alpha", type=float, default=0.0, help="stereoRectify free scaling: 0 valid pixels only .. 1 all (default 0)")
    p.add_argument("--out", metavar="FILE", default=None, help="write the calibration as OpenCV FileStorage YAML")
    p.add_argument("--ros-out", metavar="DIR", default=None, help="write left.yaml and right.yaml ROS camera_info files")
    p.set_defaults(func=run)


def _read(path: str) -> str:
    p = Path(path)
    try:
        return p.read_text()
    except FileNotFoundError:
        raise UserError(f"{p}: calibration file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{p}: cannot read the calibration ({exc})") from None


def load_calibration(opencv: str | None = None, ros: tuple[str, str] | None = None):
    """The :class:`core.calibration.StereoCalibration` in the given file(s); UserError if bad."""
    from core.calibration import CalibrationError, parse_opencv_yaml, parse_ros_camera_info

    if (opencv is None) == (ros is None):
        raise UserError("give either an OpenCV calibration file or a left + right pair of ROS camera_info files")
    try:
        if opencv is not None:
            return parse_opencv_yaml(_read(opencv))
        return parse_ros_camera_info(_read(ros[0]), _read(ros[1]))
    except CalibrationError as exc:
        where = opencv if opencv is not None else f"{ros[0]} + {ros[1]}"
        raise UserError(f"{where}: {exc}") from None


def _write(path: Path, text: str) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    except OSError as exc:
        raise UserError(f"{path}: cannot write ({exc})") from None


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from core.calibration import CalibrationError, opencv_yaml, rectify, ros_camera_info_yaml, with_rectification

    if not 0.0 <= args.alpha <= 1.0:
        raise UserError(f"--alpha: must be between 0 and 1, got {args.alpha}")
    calib = load_calibration(args.opencv, tuple(args.ros) if args.ros else None)
    try:
        rect = rectify(calib, alpha=args.alpha)
    except (CalibrationError, ValueError) as exc:
        raise UserError(f"cannot rectify this calibration: {exc}") from None
    K = rect.rig.intrinsics
    w, h = calib.image_size
    print(f"image size {w}x{h}; {'already rectified' if rect.maps is None else 'rectified with OpenCV'}")
    print(f"rectified: fx {K.fx:.2f} fy {K.fy:.2f} cx {K.cx:.2f} cy {K.cy:.2f} px, baseline {rect.rig.baseline_m * 1000:.3f} mm")
    if rect.maps is not None:
        angle = np.degrees(np.arccos(np.clip((np.trace(rect.R1) - 1) / 2, -1, 1)))
        print(f"left camera rotated by {angle:.3f} deg into the rectified frame")
    # Store the rectification, so readers of the written files need not recompute it.
    out_calib = calib if rect.maps is None else with_rectification(calib, args.alpha)
    if args.out:
        _write(Path(args.out), opencv_yaml(out_calib))
        print(f"wrote {args.out}")
    if args.ros_out:
        left, right = ros_camera_info_yaml(out_calib, alpha=args.alpha)
        _write(Path(args.ros_out) / "left.yaml", left)
        _write(Path(args.ros_out) / "right.yaml", right)
        print(f"wrote {Path(args.ros_out) / 'left.yaml'}, {Path(args.ros_out) / 'right.yaml'}")
    return 0
