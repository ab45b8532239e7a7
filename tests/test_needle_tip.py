"""Tip refinement on a synthetic disparity crop, and the ray-circle intersection."""

import cv2
import numpy as np

from core.camera import Intrinsics
from core.needle.circle_fit import plane_basis
from core.needle.tip import (
    adaptive_disparity_mask,
    ray_circle_point,
    refine_tip,
    tip_crop_window,
)

K = Intrinsics(1600.0, 1600.0, 639.5, 479.5, 1280, 960)
FB = 1600.0 * 0.06


def _scene(normal):
    c = np.array([0.004, -0.003, 0.30])
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    r = 0.0127
    e1, e2 = plane_basis(n)
    t = np.linspace(0.0, np.pi, 400)
    arc = c + r * (np.outer(np.cos(t), e1) + np.outer(np.sin(t), e2))
    disp = np.full((K.height, K.width), FB / 0.36, np.float32)  # the pad, 6 cm behind
    uv = K.project(arc)
    cv2.polylines(disp, [np.round(uv * 16).astype(np.int32)], False, float(FB / 0.30), 4,
                  cv2.LINE_8, shift=4)
    return c, n, r, arc, disp


def test_tip_is_found_from_a_guess_two_millimetres_off():
    for normal in ([0.0, 0.2, -1.0], [0.6, 0.1, -1.0], [0.0, 1.0, -0.5]):
        c, n, r, arc, disp = _scene(normal)
        tip_true = arc[0]
        e1, e2 = plane_basis(n)
        guess = c + r * (np.cos(0.16) * e1 + np.sin(0.16) * e2)  # ~2 mm along the arc
        win = tip_crop_window(K.project(guess[None])[0], disp.shape)
        assert win[2] - win[0] == 200 and win[3] - win[1] == 200
        crop = disp[win[1] : win[3], win[0] : win[2]].copy()
        crop[np.random.default_rng(0).random(crop.shape) < 0.02] = np.nan  # unmatched pixels
        tip = refine_tip(crop, win[:2], K, c, n, r, guess)
        assert tip is not None
        assert np.linalg.norm(tip - tip_true) < 0.4e-3
        assert abs(np.linalg.norm(tip - c) - r) < 1e-6  # on the EKF circle


def test_no_tip_in_a_flat_crop_gives_none():
    flat = np.full((200, 200), 300.0, np.float32)
    c = np.array([0.0, 0.0, 0.3])
    assert refine_tip(flat, (540, 380), K, c, np.array([0, 0, -1.0]), 0.01, c + [0.01, 0, 0]) is None
    assert not adaptive_disparity_mask(np.full((50, 50), np.nan)).any()


def test_ray_meets_the_circle_even_seen_edge_on():
    c = np.array([0.0, 0.0, 0.3])
    n = np.array([1.0, 0.0, 0.0])  # the plane contains the optical axis: seen edge-on
    e1, e2 = plane_basis(n)
    p = c + 0.01 * (np.cos(0.3) * e1 + np.sin(0.3) * e2)
    ray = p / np.linalg.norm(p)
    q = ray_circle_point(ray, c, n, 0.01, c + 0.01 * (np.cos(0.1) * e1 + np.sin(0.1) * e2))
    assert np.linalg.norm(q - p) < 1e-5
