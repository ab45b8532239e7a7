"""The errors of a real setup, drawn per trial: what the controller believes vs. what is.

A scenario's ``errors`` section gives magnitudes (``core.scenario.ErrorsConfig``); each trial
draws their directions and signs from its own seed, so a method comparison on one seed sees
the same errors. Defaults and where they come from (none was chosen to reproduce a figure):

============================  =======  ===========================================================
key                           default  source
============================  =======  ===========================================================
``handeye_mm`` / ``_deg``     0.5/0.1  assumed: the paper's arms are RNN-calibrated against the
                                       camera, which absorbs most of the registration error and
                                       leaves "sub-millimetre" inaccuracies (its Limitations);
                                       the rotation is about the arm's base (RCM): 0.26 mm at 15 cm
``needle_radius_mm``          0.2      assumed: a curved needle's radius after handling differs
                                       from the catalogue's; perception is told the catalogue value
``stereo_baseline_pct``       0.3      assumed: a checkerboard stereo calibration's baseline error
``stereo_rot_deg``            0.02     assumed: residual rotation about the vertical axis; at
                                       1600 px it shifts disparity by 0.56 px
``stereo_rect_px``            0.3      typical RMS reprojection/rectification residual of an
                                       OpenCV stereo calibration (0.1-0.5 px)
(stereo, coupled)                      the arms' registration is measured through the same rig,
                                       so it shares the stereo scale error at the work site
                                       (:func:`registration_through_stereo`)
``slip_grasp_deg``            1.0      assumed: the needle turns in the jaw as it closes (the
                                       paper's handover "snap" is the large case of this)
``slip_load_deg``             1.0      assumed: the tissue's resistance turns the needle in g1's jaw
``tissue_shift_mm``           0.5      assumed: a silicone pad drags with each cinch; modelled
                                       as a rigid shift of the pad in its plane, mostly along the
                                       pull (+x), which moves every later insertion point
============================  =======  ===========================================================
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from core.camera import StereoRig
from core.geometry import Array, axis_angle_to_R, make_T, normalize
from core.scenario import ErrorsConfig


@dataclass(frozen=True)
class ErrorDraw:
    """One trial's realisation of its scenario's errors.

    ``T_err_base``: per arm, the registration the controller is given is
    ``T_left_base_true @ T_err_base[arm]`` (an error about the arm's base);
    ``radius_offset_m``: true minus nominal radius;
    ``baseline_scale``: the perception rig's baseline over the true one; ``right_shift_px``:
    (dx, dy) the rendered right image is shifted by (a rig slightly off from the rectified
    one perception assumes); ``slip_*_rad``: 1-sigma slip angles; ``tissue_shift_m``: per cinch."""

    T_err_base: dict[str, Array]
    radius_offset_m: float
    baseline_scale: float
    right_shift_px: tuple[float, float]
    slip_grasp_rad: float
    slip_load_rad: float
    tissue_shift_m: float


def _unit(rng: np.random.Generator) -> Array:
    return normalize(rng.normal(size=3))


def _sign(rng: np.random.Generator) -> float:
    return 1.0 if rng.random() < 0.5 else -1.0


def draw_errors(cfg: ErrorsConfig, focal_px: float, rng: np.random.Generator) -> ErrorDraw:
    """Directions and signs of ``cfg``'s errors for one trial (same draws for every method)."""
    T_err = {}
    for arm in ("g1", "g2"):
        R = axis_angle_to_R(_unit(rng), math.radians(cfg.handeye_deg))
        T_err[arm] = make_T(R, cfg.handeye_mm / 1000.0 * _unit(rng))
    radius = _sign(rng) * cfg.needle_radius_mm / 1000.0
    scale = 1.0 + _sign(rng) * cfg.stereo_baseline_pct / 100.0
    dx = _sign(rng) * focal_px * math.radians(cfg.stereo_rot_deg)
    dy = _sign(rng) * cfg.stereo_rect_px
    return ErrorDraw(T_err, radius, scale, (float(dx), float(dy)), math.radians(cfg.slip_grasp_deg),
                     math.radians(cfg.slip_load_deg), cfg.tissue_shift_mm / 1000.0)


def perceived_rig(rig: StereoRig, draw: ErrorDraw) -> StereoRig:
    """The stereo rig as its (slightly wrong) calibration describes it: what perception uses."""
    return dataclasses.replace(rig, baseline_m=rig.baseline_m * draw.baseline_scale)


def stereo_scale(rig: StereoRig, draw: ErrorDraw, point_left: Array) -> float:
    """How much farther than it is perception places ``point_left`` (left frame, m): with a
    baseline b' for b and the right image moved by dx, the disparity d = f b / Z is seen as
    d - dx, so Z' / Z = (b' / b) d / (d - dx); X and Y scale with Z."""
    d = rig.intrinsics.fx * rig.baseline_m / float(point_left[2])
    return draw.baseline_scale * d / (d - draw.right_shift_px[0])


def registration_through_stereo(rig: StereoRig, draw: ErrorDraw) -> Array:
    """The camera-to-arm registration is measured through the same stereo rig (the paper's
    arm calibration is trained on camera observations), so it shares the stereo error at the
    work site: perception sees the site scaled by ``stereo_scale`` about the left camera, and
    so does the registration, as a shift of (k - 1) times the site. Returned as the transform
    applied (on the left) to the true ``T_left_base``; what is left over is the scale's
    variation across the site, beside the hand-eye residual ``T_err_base``."""
    site = (rig.T_left_world @ np.array([0.0, 0.0, 0.01, 1.0]))[:3]
    k = stereo_scale(rig, draw, site)
    return make_T(np.eye(3), (k - 1.0) * site)


def shift_image(img: Array, dx: float, dy: float) -> Array:
    """``img`` (H, W, C) moved by (dx, dy) px, bilinear, edges repeated (same dtype)."""
    if dx == 0.0 and dy == 0.0:
        return img
    import cv2

    M = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])
    h, w = img.shape[:2]
    return cv2.warpAffine(img, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def tissue_shift(draw: ErrorDraw, rng: np.random.Generator) -> Array:
    """The pad's displacement after one cinch (world, m): in the pad plane, mostly along +x."""
    if draw.tissue_shift_m == 0.0:
        return np.zeros(3)
    a = rng.normal(0.0, math.radians(30.0))
    return draw.tissue_shift_m * np.array([math.cos(a), math.sin(a), 0.0])
