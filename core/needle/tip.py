"""Needle tip refinement (the paper's last step): image tip pixel, depth from the EKF circle.

The EKF's endpoints average many circle fits, but an endpoint from a fit sits where the
segmentation ended, not where the needle ends. The paper crops 200x200 pixels of the
disparity image around the EKF tip, thresholds it adaptively (the needle stands out in
front of what lies behind it), thins the result to a 1-pixel skeleton and takes the
skeleton's end as the tip pixel. Depth straight from that pixel's disparity is too noisy, so
the tip is where the pixel's ray meets the EKF circle.

Zhang thinning stops about half the wire's width short of the mask's end: at the centre of
the end's inscribed circle, which is where a round-ended wire's end point is (and a sharp tip
thins all the way to its point), so the skeleton's end pixel is used as it is.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from core.camera import Intrinsics
from core.geometry import Array
from core.needle.circle import circle_at, plane_basis
from core.needle.skeleton import skeleton_endpoints, skeletonize_mask

CROP_PX = 200


def tip_crop_window(
    tip_uv: Array, image_shape: tuple[int, int], size: int = CROP_PX
) -> tuple[int, int, int, int]:
    """(u0, v0, u1, v1) of a ``size`` x ``size`` window centred on the tip, inside the image."""
    h, w = image_shape
    u0 = int(np.clip(round(tip_uv[0]) - size // 2, 0, max(w - size, 0)))
    v0 = int(np.clip(round(tip_uv[1]) - size // 2, 0, max(h - size, 0)))
    return u0, v0, min(u0 + size, w), min(v0 + size, h)


def adaptive_disparity_mask(disparity: Array, block_px: int = 31, offset_px: float = 1.0) -> NDArray:
    """Pixels whose disparity exceeds their neighbourhood mean by ``offset_px``.

    The mean over a ``block_px`` window is the OpenCV mean-adaptive threshold, done in float
    so sub-pixel disparity is not quantised; invalid (NaN) disparity counts as far away.
    Pinholes are closed (3x3).
    """
    d = np.asarray(disparity, dtype=np.float32)
    ok = np.isfinite(d)
    if not ok.any():
        return np.zeros(d.shape, bool)
    filled = np.where(ok, d, np.float32(np.nanmin(d)))
    mean = cv2.boxFilter(filled, -1, (block_px, block_px), borderType=cv2.BORDER_REPLICATE)
    mask = (ok & (filled > mean + offset_px)).astype(np.uint8)
    # Close the pinholes of unmatched pixels: a hole in the band would loop the skeleton.
    return cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)).astype(bool)


def skeleton_tip_pixel(mask: NDArray, near_uv: Array, max_dist_px: float) -> Array | None:
    """(2,) (u, v) of the mask's skeleton end nearest ``near_uv`` (crop coordinates).

    Uses the component of the mask closest to ``near_uv``; None when no skeleton end lies
    within ``max_dist_px`` of it.
    """
    m = np.asarray(mask, dtype=np.uint8)
    n, lab = cv2.connectedComponents(m, connectivity=8)
    if n <= 1:
        return None
    pts = np.argwhere(lab > 0)
    d2 = (pts[:, 1] - near_uv[0]) ** 2 + (pts[:, 0] - near_uv[1]) ** 2
    comp = lab == lab[tuple(pts[int(np.argmin(d2))])]
    ends = skeleton_endpoints(skeletonize_mask(comp))
    if len(ends) == 0:
        return None
    de = np.hypot(ends[:, 1] - near_uv[0], ends[:, 0] - near_uv[1])
    k = int(np.argmin(de))
    if de[k] > max_dist_px:
        return None
    return np.array([ends[k, 1], ends[k, 0]], dtype=float)


def ray_circle_point(
    ray: Array, center: Array, normal: Array, radius: float, near: Array, span_rad: float = 0.6
) -> Array:
    """The point of the circle, within ``span_rad`` of ``near``'s angle, closest to the ray.

    The ray starts at the camera centre (the origin) with unit direction ``ray``; unlike a
    ray-plane intersection this stays well-posed when the needle is seen edge-on.
    """
    e1, e2 = plane_basis(normal)
    q = near - center
    t0 = float(np.arctan2(q @ e2, q @ e1))
    t = t0 + np.linspace(-span_rad, span_rad, 241)
    for _ in range(3):
        P = circle_at(center, normal, radius, t)
        dist = np.linalg.norm(P - np.outer(P @ ray, ray), axis=1)
        k = int(np.argmin(dist))
        step = t[1] - t[0]
        t = t[k] + np.linspace(-step, step, 21)
    return circle_at(center, normal, radius, t[10])


def refine_tip(
    disparity_crop: Array,
    crop_origin_uv: tuple[int, int],
    intrinsics: Intrinsics,
    center: Array,
    normal: Array,
    radius: float,
    tip: Array,
    max_shift_px: float = 25.0,
    max_shift_m: float = 0.003,
    band_px: int = 6,
) -> Array | None:
    """The refined 3D tip (left camera frame), or None when the crop shows no tip.

    ``disparity_crop`` is the disparity image (px, NaN = invalid) of the window
    ``crop_origin_uv`` + its shape, around the EKF tip ``tip``. Only the thresholded pixels
    within ``band_px`` of the EKF circle's projection count; a tip more than
    ``max_shift_m`` from the EKF's is not believed (None: keep the EKF tip).
    """
    uv = intrinsics.project(tip[None])[0]
    if not np.all(np.isfinite(uv)):
        return None
    origin = np.asarray(crop_origin_uv, dtype=float)
    near = uv - origin
    mask = adaptive_disparity_mask(disparity_crop) & circle_band(
        disparity_crop.shape, origin, intrinsics, center, normal, radius, band_px)
    px = skeleton_tip_pixel(mask, near, max_shift_px)
    if px is None:
        return None
    ray = intrinsics.rays((px + origin)[None])[0]
    refined = ray_circle_point(ray, center, normal, radius, tip)
    if np.linalg.norm(refined - tip) > max_shift_m:
        return None
    return refined


def circle_band(
    shape: tuple[int, int],
    origin_uv: Array,
    intrinsics: Intrinsics,
    center: Array,
    normal: Array,
    radius: float,
    band_px: int,
) -> NDArray[np.bool_]:
    """Pixels of a crop within ``band_px`` of the EKF circle's projection.

    What stands out of the disparity next to the needle (a jaw holding it, the thread) is
    not the needle; the EKF circle says where the wire runs, so only a band around it counts.
    """
    P = circle_at(center, normal, radius, np.linspace(0.0, 2 * np.pi, 361))
    uv = intrinsics.project(P) - origin_uv
    band = np.zeros(shape, np.uint8)
    ok = np.all(np.isfinite(uv), axis=1)
    if ok.sum() >= 2:
        pts = np.round(uv[ok] * 16).astype(np.int32)
        cv2.polylines(band, [pts], False, 1, 2 * band_px + 1, cv2.LINE_8, shift=4)
    return band.astype(bool)
