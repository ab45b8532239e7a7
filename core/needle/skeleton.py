"""One-pixel skeletons of the needle mask (Zhang-Suen) and their end pixels.

The paper samples the depth map only on the skeleton of the U-Net mask: disparity is worst on
the needle's outline, where foreground and background mix, and best along its centre line;
the skeleton also cuts the pointcloud to a fraction, which speeds the circle fit.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray
from skimage.morphology import skeletonize

Mask = NDArray[np.bool_]

_NEIGHBOURS = np.array([[1, 1, 1], [1, 0, 1], [1, 1, 1]], np.float32)


def skeletonize_mask(mask: Mask) -> Mask:
    """Zhang-Suen skeleton of a binary mask (Zhang and Suen, 1984): one pixel wide."""
    m = np.asarray(mask, dtype=bool)
    if not m.any():
        return np.zeros_like(m)
    return skeletonize(m, method="zhang")


def skeleton_endpoints(skeleton: Mask) -> NDArray[np.intp]:
    """(K, 2) (row, col) of skeleton pixels with exactly one 8-connected neighbour."""
    s = np.asarray(skeleton, dtype=np.float32)
    nb = cv2.filter2D(s, -1, _NEIGHBOURS, borderType=cv2.BORDER_CONSTANT)
    return np.argwhere((s > 0) & (np.rint(nb) == 1))


def largest_component(mask: Mask, min_px: int = 1) -> Mask:
    """The largest 8-connected component of ``mask`` (all False if it has < ``min_px``)."""
    m = np.asarray(mask, dtype=np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return np.zeros(m.shape, bool)
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    if stats[best, cv2.CC_STAT_AREA] < min_px:
        return np.zeros(m.shape, bool)
    return lab == best


def centreline(skeleton: Mask, mask: Mask, window: int | None = None) -> NDArray[np.float64]:
    """(N, 2) sub-pixel (x, y) of the wire's centre line at each skeleton pixel.

    A skeleton pixel sits up to half a pixel off the wire's axis, and a half-pixel error
    across a small needle's ellipse tilts its fitted plane by degrees: each skeleton pixel
    is moved to the centroid of the mask pixels in the ``window`` x ``window`` square around
    it (it moves along the wire, which the circle fit does not see, and across it onto the
    axis). The window must reach past the wire's edges: by default the odd size just over
    the mask's mean width (its area over the skeleton's length), at least 5 px.
    """
    vs, us = np.nonzero(skeleton)
    if len(vs) == 0:
        return np.zeros((0, 2))
    m = np.asarray(mask, dtype=np.float32)
    if window is None:
        width = float(m.sum()) / len(vs)
        window = int(np.clip(np.ceil(width + 1.0), 5, 15))
        window += 1 - window % 2
    h, w = m.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    k = (window, window)
    count = cv2.boxFilter(m, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)[vs, us]
    sx = cv2.boxFilter(m * xs, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)[vs, us]
    sy = cv2.boxFilter(m * ys, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)[vs, us]
    ok = count > 0
    x = np.where(ok, sx / np.maximum(count, 1e-6), us)
    y = np.where(ok, sy / np.maximum(count, 1e-6), vs)
    return np.column_stack([x, y]).astype(np.float64)
