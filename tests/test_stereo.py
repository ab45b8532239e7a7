"""Disparity backend, depth and pointcloud on synthetic rectified pairs with known answers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.camera import Intrinsics, StereoRig
from core.stereo import (
    DisparityBackend,
    SgbmBackend,
    SgbmParams,
    depth_from_disparity,
    PointCloud,
    disparity_range,
    pointcloud,
    voxel_downsample,
)


def _texture(rng, h, w):
    noise = rng.uniform(0, 255, (h, w)).astype(np.float32)
    return cv2.GaussianBlur(noise, (0, 0), 1.2)


def _pair_with_disparity(a, b=0.0, c=0.0, h=120, w=200, seed=0):
    """A rectified pair whose left pixel (u, v) has disparity d = a + b u + c v."""
    rng = np.random.default_rng(seed)
    tex = _texture(rng, h, w + 100)
    x, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    left = tex[:, 50 : 50 + w]
    # The right pixel x shows the left pixel u with u - d(u) = x, i.e. u = (x + a + c v) / (1 - b).
    u_src = (x + a + c * v) / (1.0 - b)
    right = cv2.remap(tex, u_src + 50, v, cv2.INTER_CUBIC)
    d = a + b * x + c * v
    return np.clip(left, 0, 255).astype(np.uint8), np.clip(right, 0, 255).astype(np.uint8), d


def _rig(w=200, h=120, f=300.0, b=0.05):
    return StereoRig(Intrinsics(f, f, w / 2, h / 2, w, h), b)


def test_sgbm_recovers_constant_subpixel_disparity():
    left, right, d = _pair_with_disparity(23.4)
    backend = SgbmBackend(SgbmParams(min_disparity=0, num_disparities=48))
    assert isinstance(backend, DisparityBackend)
    D = backend.compute(left, right)
    assert D.dtype == np.float32 and D.shape == left.shape
    core = D[10:-10, 60:-10]
    assert np.isfinite(core).mean() > 0.95
    assert abs(np.nanmedian(core) - 23.4) < 0.25
    # Left of column 23 the match lies outside the right image: (almost) all NaN, never 0.
    assert np.isnan(D[:, :23]).mean() > 0.95
    assert np.all(np.isnan(D) | (D > 0))


def test_pixels_near_the_left_border_are_matched_when_their_match_is_in_view():
    """OpenCV gives up on the first min + num columns; the padded search does not."""
    left, right, _ = _pair_with_disparity(23.4)
    D = SgbmBackend(SgbmParams(min_disparity=16, num_disparities=48)).compute(left, right)
    band = D[10:-10, 30:60]  # 30 <= u < 64 = min + num
    assert np.isfinite(band).mean() > 0.9
    assert abs(np.nanmedian(band) - 23.4) < 0.25


def test_sgbm_slanted_plane_and_min_disparity_offset():
    left, right, d = _pair_with_disparity(30.0, 0.04, 0.02)
    D = SgbmBackend(SgbmParams(min_disparity=16, num_disparities=32)).compute(left, right)
    ok = np.isfinite(D[10:-10, 70:-10])
    err = np.abs(D[10:-10, 70:-10] - d[10:-10, 70:-10])[ok]
    assert ok.mean() > 0.9 and np.median(err) < 0.3


def test_roi_matches_full_frame_inside_and_is_nan_outside():
    left, right, _ = _pair_with_disparity(20.0)
    backend = SgbmBackend(SgbmParams(min_disparity=8, num_disparities=32))
    full = backend.compute(left, right)
    roi = (120, 30, 180, 90)
    crop = backend.compute(left, right, roi=roi)
    inside = crop[30:90, 120:180]
    assert np.isfinite(inside).mean() > 0.95
    assert np.nanmedian(np.abs(inside - full[30:90, 120:180])) < 0.1
    outside = crop.copy()
    outside[30:90, 120:180] = np.nan
    assert np.all(np.isnan(outside))


def test_compute_rejects_mismatched_sizes_and_bad_roi():
    backend = SgbmBackend()
    with pytest.raises(ValueError, match="differ in size"):
        backend.compute(np.zeros((100, 120), np.uint8), np.zeros((100, 130), np.uint8))
    with pytest.raises(ValueError, match="does not overlap"):
        backend.compute(np.zeros((100, 120), np.uint8), np.zeros((100, 120), np.uint8), roi=(200, 0, 300, 50))


def test_black_frame_gives_no_valid_disparity():
    black = np.zeros((120, 200), np.uint8)
    D = SgbmBackend(SgbmParams(num_disparities=32)).compute(black, black)
    assert np.isfinite(D).mean() < 0.01


def test_disparity_range_covers_depth_range():
    rig = _rig(f=1600.0, b=0.06)
    d_min, num = disparity_range(rig, 0.25, 0.45)
    assert num % 16 == 0
    assert d_min <= 1600 * 0.06 / 0.45 and d_min + num >= 1600 * 0.06 / 0.25
    with pytest.raises(ValueError):
        disparity_range(rig, 0.5, 0.3)
    b = SgbmBackend.for_rig(rig, 0.25, 0.45)
    assert b.params.min_disparity == d_min and b.params.num_disparities == num


def test_depth_and_pointcloud_drop_invalid_and_round_trip():
    rig = _rig()
    K = rig.intrinsics
    rng = np.random.default_rng(0)
    Z = rng.uniform(0.2, 0.6, (K.height, K.width))
    disp = rig.disparity_from_depth(Z).astype(np.float32)
    disp[:5] = np.nan
    disp[5:8] = 0.0
    disp[8, :] = -3.0
    disp[9, :] = np.inf
    assert np.allclose(depth_from_disparity(disp, rig)[20:], Z[20:], rtol=1e-5)
    img = rng.integers(0, 255, (K.height, K.width, 3), dtype=np.uint8)
    mask = np.ones_like(disp, bool)
    mask[:, :10] = False
    pc = pointcloud(disp, rig, img, mask)
    assert len(pc) == (K.height - 10) * (K.width - 10)
    assert np.all(np.isfinite(pc.points))
    u, v = pc.pixels[:, 0], pc.pixels[:, 1]
    assert np.allclose(pc.points[:, 2], Z[v, u], rtol=1e-5)
    assert np.array_equal(pc.colours, img[v, u])
    # Points reproject onto their source pixels.
    assert np.allclose(K.project(pc.points), pc.pixels, atol=1e-3)
    sub = pc.in_mask(np.pad(np.ones((10, 10), bool), ((20, K.height - 30), (20, K.width - 30))))
    assert len(sub) == 100


def test_pointcloud_rejects_size_mismatch():
    rig = _rig()
    with pytest.raises(ValueError, match="rig's camera"):
        pointcloud(np.ones((10, 10), np.float32), rig, np.zeros((10, 10, 3), np.uint8))


def test_left_right_check_keeps_consistent_matches_and_drops_inconsistent_ones():
    left, right, _ = _pair_with_disparity(20.0)
    lr = SgbmBackend(SgbmParams(num_disparities=32, lr_max_diff=1.0))
    D = lr.compute(left, right)
    assert np.isfinite(D[10:-10, 40:-10]).mean() > 0.9
    # Against an unrelated right image the two directions rarely agree.
    noise = np.random.default_rng(9).integers(0, 255, left.shape, dtype=np.uint8)
    plain = SgbmBackend(SgbmParams(num_disparities=32, uniqueness_ratio=0)).compute(left, noise)
    checked = SgbmBackend(SgbmParams(num_disparities=32, uniqueness_ratio=0, lr_max_diff=1.0)).compute(left, noise)
    assert np.isfinite(checked).sum() < 0.5 * np.isfinite(plain).sum()


def test_voxel_downsample_averages_points_and_colours_per_voxel():
    rng = np.random.default_rng(3)
    a = rng.uniform(0.0, 0.004, (40, 3))  # one 10 mm voxel at the cloud's min corner
    b = 0.053 + rng.uniform(0.0, 0.004, (60, 3))  # another, inside the sixth voxel along each axis
    pts = np.vstack([a, b])
    cols = np.vstack([np.full((40, 3), (10, 20, 30)), rng.integers(0, 256, (60, 3))]).astype(np.uint8)
    pix = np.column_stack([np.arange(100), np.arange(100) * 2]).astype(np.int32)
    down = voxel_downsample(PointCloud(pts, cols, pix), 0.01)
    assert len(down) == 2
    order = np.argsort(down.points[:, 0])
    np.testing.assert_allclose(down.points[order], [a.mean(axis=0), b.mean(axis=0)], atol=1e-12)
    np.testing.assert_array_equal(down.colours[order[0]], (10, 20, 30))
    np.testing.assert_allclose(down.colours[order[1]], cols[40:].mean(axis=0), atol=0.51)
    assert {tuple(p) for p in down.pixels} <= {tuple(p) for p in pix}  # pixels of input points
    # A voxel finer than the spacing keeps every point.
    assert len(voxel_downsample(PointCloud(pts, cols, pix), 1e-6)) == 100


def test_voxel_downsample_empty_and_bad_voxel():
    empty = PointCloud(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros((0, 2), np.int32))
    assert len(voxel_downsample(empty, 0.001)) == 0
    one = PointCloud(np.zeros((1, 3)), np.zeros((1, 3), np.uint8), np.zeros((1, 2), np.int32))
    for bad in (0.0, -0.001, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="voxel size"):
            voxel_downsample(one, bad)
