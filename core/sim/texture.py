"""Surface textures of the phantom, defined in surface coordinates (metres), not image space.

Both cameras sample the same texture at the same surface point, so the two views are
photometrically consistent (a Lambertian surface) and a stereo matcher can match them. The
texture is multi-scale value noise: blotches of a few millimetres down to ~0.4 mm grain
(about two pixels at the default 350 mm working distance), coloured like tissue.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from core.geometry import Array

TEXEL_M = 0.0002  # texture resolution: 0.2 mm per texel

PAD_RGB_DARK = np.array([150.0, 70.0, 70.0])
PAD_RGB_LIGHT = np.array([235.0, 165.0, 155.0])
RIDGE_RGB_DARK = np.array([165.0, 80.0, 85.0])
RIDGE_RGB_LIGHT = np.array([240.0, 180.0, 170.0])


def value_noise(shape: tuple[int, int], rng: np.random.Generator, cells: tuple[int, ...]) -> Array:
    """(h, w) float32 in [0, 1]: octaves of bicubically upsampled random grids.

    ``cells`` are the octaves' cell sizes in texels; coarser octaves weigh more (amplitude
    proportional to cell size ** 0.5), which gives a natural, blotchy look.
    """
    h, w = shape
    acc = np.zeros((h, w), np.float32)
    total = 0.0
    for c in cells:
        grid = rng.random((h // c + 3, w // c + 3)).astype(np.float32)
        up = cv2.resize(grid, ((w // c + 3) * c, (h // c + 3) * c), interpolation=cv2.INTER_CUBIC)
        amp = float(c) ** 0.5
        acc += amp * up[c : c + h, c : c + w]
        total += amp
    mean, std = cv2.meanStdDev(acc)
    # Stretch to [0, 1] at +-2.3 standard deviations (about the 1st and 99th percentiles).
    scale = 1.0 / max(4.6 * float(std[0, 0]), 1e-6)
    return np.clip((acc - np.float32(mean[0, 0])) * np.float32(scale) + np.float32(0.5), 0.0, 1.0)


def _colourise(noise: Array, dark: Array, light: Array) -> Array:
    """(h, w) noise in [0, 1] -> (h, w, 3) uint8 RGB between ``dark`` and ``light``."""
    ramp = np.linspace(0.0, 1.0, 256)[:, None]
    lut = np.round(dark + ramp * (light - dark)).astype(np.uint8).reshape(256, 1, 3)
    idx = cv2.convertScaleAbs(noise, alpha=255.0)
    return cv2.LUT(cv2.merge([idx, idx, idx]), lut)


@lru_cache(maxsize=4)
def tissue_textures(seed: int, pad_size_m: tuple[float, float], ridge_extent_m: tuple[float, float]) -> tuple[Array, Array]:
    """(pad, ridge) uint8 RGB textures at ``TEXEL_M``; pad covers ``pad_size_m`` (x, y), the
    ridge texture covers its unfolded surface ``ridge_extent_m`` (u along, v around)."""
    rng = np.random.default_rng(seed)
    cells = (96, 40, 16, 6, 2)
    pad_shape = (int(np.ceil(pad_size_m[1] / TEXEL_M)) + 2, int(np.ceil(pad_size_m[0] / TEXEL_M)) + 2)
    ridge_shape = (int(np.ceil(ridge_extent_m[1] / TEXEL_M)) + 2, int(np.ceil(ridge_extent_m[0] / TEXEL_M)) + 2)
    pad = _colourise(value_noise(pad_shape, rng, cells), PAD_RGB_DARK, PAD_RGB_LIGHT)
    ridge = _colourise(value_noise(ridge_shape, rng, cells), RIDGE_RGB_DARK, RIDGE_RGB_LIGHT)
    pad.flags.writeable = False
    ridge.flags.writeable = False
    return pad, ridge
