"""Flood-fill the segmented needle with its mean colour before stereo (the paper's step 2).

The needle is polished steel: its specular spots differ between the two views, so a stereo
matcher that sees them finds wrong correspondences and the needle pointcloud gets noisy.
Painting the whole needle region in each image with that region's average colour leaves a
uniform band whose outline is all the matcher can use, and the outline is the same in both
views.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

Image = NDArray[np.uint8]
Mask = NDArray[np.bool_]


def flood_fill_mean(image: Image, mask: Mask, grow_px: int = 1) -> Image:
    """A copy of ``image`` (H, W, 3) with ``mask`` (H, W) painted in the mask's mean colour.

    ``grow_px`` dilates the mask first so the anti-aliased rim, half needle and half
    background, is painted too. An empty mask returns an unchanged copy.
    """
    if image.ndim != 3 or image.shape[:2] != mask.shape:
        raise ValueError(f"image {image.shape} and mask {mask.shape} do not match")
    out = image.copy()
    region = mask.astype(np.uint8)
    if grow_px > 0:
        k = 2 * grow_px + 1
        region = cv2.dilate(region, np.ones((k, k), np.uint8))
    sel = region.astype(bool)
    if not sel.any():
        return out
    mean = image[mask].mean(axis=0) if mask.any() else image[sel].mean(axis=0)
    out[sel] = np.round(mean).astype(np.uint8)
    return out
