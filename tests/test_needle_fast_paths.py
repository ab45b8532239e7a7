"""The needle measurement's fast paths give what the plain formulas give (property tests).

Each speed-up replaced a direct computation by a cheaper one claimed to be equivalent: the
claim is checked here against the direct formula, written out in the test.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage
from scipy.spatial import cKDTree

from core.geometry import normalize
from core.needle import image_refine as ir
from core.needle.circle import plane_basis
from core.needle.circle_3d import circle_ransac_inliers
from core.needle.pipeline import mask_components, near_pieces

unit = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(lambda v: np.linalg.norm(v) > 1e-3)


@given(unit, st.floats(1e-3, 1e3))
def test_plane_basis_is_a_right_handed_orthonormal_basis_of_the_plane(v, scale):
    n = normalize(np.array(v)) * scale
    e1, e2 = plane_basis(n)
    u = n / np.linalg.norm(n)
    assert np.allclose([e1 @ e1, e2 @ e2, e1 @ e2, e1 @ u, e2 @ u], [1, 1, 0, 0, 0], atol=1e-12)
    assert np.allclose(np.cross(e1, e2), u, atol=1e-12)


def test_plane_basis_refuses_a_zero_normal():
    import pytest

    with pytest.raises(ValueError, match="zero-length"):
        plane_basis(np.zeros(3))


def _ransac_direct(P, radius, threshold_m, iterations, rng):
    """The inlier selection with (H, N, 3) differences, as first written."""
    idx = rng.integers(0, len(P), size=(iterations, 3))
    a, b, c = P[idx[:, 0]], P[idx[:, 1]], P[idx[:, 2]]
    ab, ac = b - a, c - a
    axn = np.cross(ab, ac)
    den = 2.0 * np.sum(axn * axn, axis=1)
    ok = den > 1e-18
    centre = a[ok] + (np.sum(ac * ac, axis=1)[ok, None] * np.cross(axn[ok], ab[ok])
                      + np.sum(ab * ab, axis=1)[ok, None] * np.cross(ac[ok], axn[ok])) / den[ok, None]
    r = np.linalg.norm(centre - a[ok], axis=1)
    good = np.abs(r - radius) < 0.2 * radius
    if not np.any(good):
        return np.arange(len(P))
    centre, n = centre[good], axn[ok][good]
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    D = P[None, :, :] - centre[:, None, :]
    h = np.einsum("hnk,hk->hn", D, n)
    radial = np.linalg.norm(D - h[..., None] * n[:, None, :], axis=2) - radius
    dist2 = h * h + radial * radial
    best = int(np.argmin(np.minimum(dist2, threshold_m**2).sum(axis=1)))
    return np.flatnonzero(dist2[best] <= threshold_m**2)


@settings(max_examples=30, deadline=None)
@given(unit, st.floats(0.008, 0.018), st.floats(0.25, 0.45), st.integers(0, 2**31 - 1))
def test_circle_ransac_by_matrix_products_picks_the_direct_formulas_inliers(v, radius, z, seed):
    rng = np.random.default_rng(seed)
    e1, e2 = plane_basis(np.array(v))
    t = rng.uniform(0, np.pi, 150)
    P = np.array([0.01, -0.01, z]) + radius * (np.outer(np.cos(t), e1) + np.outer(np.sin(t), e2))
    P += rng.normal(0, 3e-4, P.shape)
    P[:15] += rng.normal(0, 6e-3, (15, 3))  # a run of wrong depths
    fast = circle_ransac_inliers(P, radius, 0.0015, 200, np.random.default_rng(seed))
    assert np.array_equal(fast, _ransac_direct(P, radius, 0.0015, 200, np.random.default_rng(seed)))


@settings(max_examples=40, deadline=None)
@given(st.floats(0.0, 2 * np.pi), st.floats(0.2, 1.4), st.floats(40, 160), st.integers(0, 2**31 - 1))
def test_the_pairing_window_finds_each_pixels_nearest_sample_after_a_small_step(phi, tilt, radius_px, seed):
    rng = np.random.default_rng(seed)
    t = ir._T_DENSE

    def ellipse(dx: float, dy: float, shrink: float):
        a, b = radius_px, radius_px * max(np.cos(tilt), 0.15) * shrink
        u = 640 + dx + a * np.cos(t) * np.cos(phi) - b * np.sin(t) * np.sin(phi)
        return u, 480 + dy + a * np.cos(t) * np.sin(phi) + b * np.sin(t) * np.cos(phi)

    u0, v0 = ellipse(0.0, 0.0, 1.0)
    on = rng.choice(len(t) // 2, 120, replace=False)  # a half circle of skeleton pixels
    n_left = 70  # the first 70 pixels are the left image's, the rest the right's (30 px of disparity)
    uu = u0[on] + rng.normal(0, 0.5, 120) - np.where(np.arange(120) < n_left, 0.0, 30.0)
    vv = v0[on] + rng.normal(0, 0.5, 120)
    last = ir._nearest_samples(u0, u0 - 30.0, v0, uu, vv, n_left, None)
    # a Gauss-Newton step: the projected circle moves and tilts by a fraction of a pixel
    u1, v1 = ellipse(*rng.normal(0, 0.4, 2), 1.0 + rng.normal(0, 0.002))
    got = ir._nearest_samples(u1, u1 - 30.0, v1, uu, vv, n_left, last)
    want = np.concatenate([cKDTree(np.column_stack([u1, v1])).query(np.column_stack([uu, vv])[:n_left])[1],
                           cKDTree(np.column_stack([u1 - 30.0, v1])).query(np.column_stack([uu, vv])[n_left:])[1]])
    d_got = np.hypot(np.where(np.arange(120) < n_left, u1[got], u1[got] - 30.0) - uu, v1[got] - vv)
    d_want = np.hypot(np.where(np.arange(120) < n_left, u1[want], u1[want] - 30.0) - uu, v1[want] - vv)
    assert np.allclose(d_got, d_want, atol=1e-9)  # the nearest (ties aside: the same distance)


def test_a_pixel_beyond_the_pairing_window_is_searched_over_all_samples():
    t = ir._T_DENSE
    u, v = 640 + 100 * np.cos(t), 480 + 100 * np.sin(t)
    uu, vv = u[[0, 360]], v[[0, 360]]
    stale = np.array([200, 360])  # the first pixel's last pairing is far from its nearest
    got = ir._nearest_samples(u, u, v, uu, vv, 2, stale)
    assert list(got) == [0, 360]


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.3, 0.7), st.floats(3.0, 40.0))
def test_mask_components_and_near_pieces_match_the_label_formulas(seed, threshold, reach):
    rng = np.random.default_rng(seed)
    prob = ndimage.gaussian_filter(rng.random((60, 80)), 2.0)
    prob = (prob - prob.min()) / (prob.max() - prob.min() + 1e-12)
    mask = mask_components(prob.astype(np.float32), threshold, 3, 0.05)
    m = prob >= threshold
    lab, n = ndimage.label(m, structure=np.ones((3, 3)))
    if n:
        area = np.bincount(lab.ravel())[1:]
        keep = np.flatnonzero(area >= max(3, 0.05 * area.max())) + 1
        assert np.array_equal(mask, np.isin(lab, keep))
    else:
        assert not mask.any()
    if not mask.any():
        return
    lab, n = ndimage.label(mask, structure=np.ones((3, 3)))
    anchor = lab == 1 + int(np.argmax(np.bincount(lab.ravel())[1:]))
    import cv2

    dist = cv2.distanceTransform((~anchor).astype(np.uint8), cv2.DIST_L2, 3)
    gap = np.asarray(ndimage.minimum(dist, lab, index=np.arange(n + 1)))
    want = (gap <= reach)[lab] & (lab > 0)
    assert np.array_equal(near_pieces(mask, anchor, reach), want)


def _short_arc(phi: float, tilt: float, seed: int):
    """A 12 mm needle tilted ``tilt`` from the line of sight, seen over a third of its arc
    (the case that searched every start): centre, normal, K, left and right pixels (0.2 px
    noise)."""
    from core.camera import Intrinsics

    c, radius, rng = np.array([0.004, -0.003, 0.33]), 0.012, np.random.default_rng(seed)
    d = c / np.linalg.norm(c)
    a, b = plane_basis(-d)
    n = np.cos(tilt) * -d + np.sin(tilt) * (np.cos(phi) * a + np.sin(phi) * b)
    K = Intrinsics(1600.0, 1600.0, 639.5, 479.5, 1280, 960)
    e1, e2 = plane_basis(n)
    t = np.linspace(0.3, 0.3 + np.pi / 3, 120)
    P = c + radius * (np.outer(np.cos(t), e1) + np.outer(np.sin(t), e2))
    uv_l = K.project(P) + rng.normal(size=(120, 2)) * 0.2
    uv_r = K.project(P - [0.05, 0, 0]) + rng.normal(size=(120, 2)) * 0.2
    return c, n, K, uv_l, uv_r


def _counted_refinements(monkeypatch) -> list[int]:
    calls = [0]
    plain = ir.stereo_skeleton_refine

    def counted(*args, **kwargs):
        calls[0] += 1
        return plain(*args, **kwargs)

    monkeypatch.setattr(ir, "stereo_skeleton_refine", counted)
    return calls


@settings(max_examples=20, deadline=None)
@given(st.floats(0.0, 2 * np.pi), st.floats(np.radians(30.0), np.radians(55.0)), st.integers(0, 2**31 - 1),
       st.booleans())
def test_the_previous_measurements_circle_as_a_start_gives_the_full_searchs_circle(phi, tilt, seed, mirror):
    """A short arc searched every start; started also from the last measurement's circle of
    the same needle (the search's answer on other noise, or its mirror), it needs three
    refinements and ends on the circle the full search ends on."""
    import pytest

    monkeypatch = pytest.MonkeyPatch()
    try:
        c, n, K, uv_l, uv_r = _short_arc(phi, tilt, seed)
        calls = _counted_refinements(monkeypatch)
        start = (c, ir.refinement_starts(c, n, 0.012)[0][1])  # the pointcloud's circle mirrored
        full = ir.refine_on_skeletons(*start, 0.012, uv_l, uv_r, K, 0.05, arc_rad=np.pi)
        n_full = calls[0]
        _, _, _, uv_l2, uv_r2 = _short_arc(phi, tilt, seed + 1)  # the previous frame
        prev = ir.refine_on_skeletons(*start, 0.012, uv_l2, uv_r2, K, 0.05, arc_rad=np.pi)
        prior = (prev.center, ir.refinement_starts(prev.center, prev.normal, 0.012)[0][1] if mirror else prev.normal)
        calls[0] = 0
        warm = ir.refine_on_skeletons(*start, 0.012, uv_l, uv_r, K, 0.05, arc_rad=np.pi, prior=prior)
    finally:
        monkeypatch.undo()
    assert calls[0] <= 5 < n_full  # (each kept circle may be refined once more, trimmed)
    # (the refinement stops on 2 um steps; along a short arc's flat depth two starts stop
    # up to some 10 um apart)
    assert np.linalg.norm(warm.center - full.center) < 5e-5
    assert np.degrees(np.arccos(min(abs(float(warm.normal @ full.normal)), 1.0))) < 0.1
    assert abs(warm.misfit_px - full.misfit_px) < 0.01


def test_a_wrong_previous_circle_falls_back_to_the_full_search():
    """A prior 40 mm off (the needle moved) comes nowhere near: every start is tried as before."""
    c, n, K, uv_l, uv_r = _short_arc(1.0, np.radians(40.0), 3)
    start = (c, ir.refinement_starts(c, n, 0.012)[0][1])
    full = ir.refine_on_skeletons(*start, 0.012, uv_l, uv_r, K, 0.05, arc_rad=np.pi)
    wrong = (c + [0.04, 0.0, 0.0], np.array([1.0, 0.0, 0.0]))
    warm = ir.refine_on_skeletons(*start, 0.012, uv_l, uv_r, K, 0.05, arc_rad=np.pi, prior=wrong)
    assert np.allclose(warm.center, full.center, atol=1e-9) and np.allclose(warm.normal, full.normal, atol=1e-9)


def test_the_located_search_in_two_halves_gives_the_whole_images_needle_probabilities():
    """Halves of the longer side (columns of a wide image, rows of a tall one) overlapping by
    the U-Net's reach, run side by side, give its outputs on the whole image (to float
    rounding: oneDNN sums in a shape's own order) and the same mask; a shorter overlap does
    not (the reach is not overstated much)."""
    from concurrent.futures import ThreadPoolExecutor

    import cv2

    from console.weights import load_needle_segmenter
    from core.needle.pipeline import needle_probabilities

    seg = load_needle_segmenter()
    rng = np.random.default_rng(5)
    with ThreadPoolExecutor(2) as pool:
        for h, w in ((240, 320), (232, 200), (120, 96), (64, 248)):
            image = rng.integers(60, 200, (h, w, 3)).astype(np.uint8)
            cv2.ellipse(image, (w // 2, h // 2), (w // 3, h // 3), 20.0, 0, 180, (230, 230, 230), 2)
            whole = seg(image).needle
            halves = needle_probabilities(image, seg, pool.map)
            assert np.abs(halves - whole).max() < 1e-5
            assert np.array_equal(halves >= 0.5, whole >= 0.5)
            assert np.array_equal(needle_probabilities(image, seg), whole)  # serial: the whole image

        class Shorter:
            multiple, reach_px = seg.multiple, seg.reach_px - seg.multiple

            def __call__(self, image):
                return seg(image)

        image = rng.integers(60, 200, (240, 320, 3)).astype(np.uint8)
        assert np.abs(needle_probabilities(image, Shorter(), pool.map) - seg(image).needle).max() > 1e-4


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(-150, 150), st.integers(-150, 150))
def test_the_tip_window_filled_from_the_crop_masks_matches_the_pasted_full_masks(seed, du, dv):
    """The tip window is flood-filled from the crop masks where they reach into it, as from
    the masks pasted into full frames (the needle lies inside its crop, off its edges)."""
    from core.needle.pipeline import needle_sgbm_factory, roi_disparity, search_backend
    from core.scenario import Scenario
    from core.sim.world import rig_from_camera

    import cv2

    rig = rig_from_camera(Scenario().camera)
    K = rig.intrinsics
    rng = np.random.default_rng(seed)
    left = cv2.GaussianBlur(rng.integers(0, 255, (K.height, K.width, 3)).astype(np.uint8), (5, 5), 1.5)
    right = np.roll(left, -40, axis=1)
    masks = []
    for shift in (0, 40):
        box = (500 - shift, 380, 780 - shift, 560)
        m = np.zeros((box[3] - box[1], box[2] - box[0]), np.uint8)
        cv2.ellipse(m, (140, 170), (120, 150), 0, 180, 360, 1, 5)  # a half ring, off the crop's edges
        masks.append((m.astype(bool), box))
    full = []
    for m, box in masks:
        f = np.zeros((K.height, K.width), bool)
        f[box[1] : box[3], box[0] : box[2]] = m
        full.append((f, (0, 0, K.width, K.height)))
    win = (540 + du, 300 + dv, 740 + du, 500 + dv)
    backend = search_backend(needle_sgbm_factory(5), rig, (24, 32))
    got = roi_disparity(left, right, win, (24, 32), backend, tuple(masks), 5)
    want = roi_disparity(left, right, win, (24, 32), backend, tuple(full), 5)
    assert np.array_equal(got, want, equal_nan=True)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 319), st.integers(0, 239), st.integers(1, 320), st.integers(1, 240), st.integers(0, 2**31 - 1))
def test_the_grown_search_window_downscales_to_the_windows_own_pixels(x, y, w, h, seed):
    """The right band's grid window (``coarse_box``'s ``grid``) holds the window, lies in the
    image with sides of the grid's multiples (or the image's), and its 4x downscaled pixels
    cut back to the window are exactly the window's own downscaled pixels."""
    import cv2

    from core.needle.pipeline import COARSE_SCALE as F, _BAND_GRID, _grid_window

    x1, y1 = min(x + w, 320), min(y + h, 240)
    window = (F * x, F * y, F * x1, F * y1)
    image = np.random.default_rng(seed).integers(0, 256, (960, 1280, 3)).astype(np.uint8)
    s0, t0, s1, t1 = _grid_window(window, image.shape[:2], _BAND_GRID)
    assert 0 <= s0 <= window[0] and window[2] <= s1 <= 1280 and 0 <= t0 <= window[1] and window[3] <= t1 <= 960
    assert (s1 - s0) % (F * _BAND_GRID[1]) == 0 or s1 - s0 == 1280
    assert (t1 - t0) % (F * _BAND_GRID[0]) == 0 or t1 - t0 == 960
    def down(b):
        return cv2.resize(image[b[1]:b[3], b[0]:b[2]], ((b[2] - b[0]) // F, (b[3] - b[1]) // F),
                          interpolation=cv2.INTER_AREA)
    a, b = (window[0] - s0) // F, (window[1] - t0) // F
    assert np.array_equal(down((s0, t0, s1, t1))[b : b + y1 - y, a : a + x1 - x], down(window))
    assert _grid_window((1, 0, 9, 8), image.shape[:2], _BAND_GRID) == (1, 0, 9, 8)  # off the grid: itself
