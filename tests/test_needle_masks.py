"""Flood-fill, Zhang-Suen skeleton and the "no needle" results of the pose types."""

import cv2
import numpy as np
import pytest

from core.needle.flood_fill import flood_fill_mean
from core.needle.pose import NeedleNotFound, NeedlePose, Quality
from core.needle.skeleton import skeleton_endpoints, skeletonize_mask


def _arc_mask(width=5):
    m = np.zeros((200, 300), np.uint8)
    cv2.ellipse(m, (150, 150), (100, 100), 0, 180, 360, 1, width)
    return m.astype(bool)


def test_flood_fill_paints_the_needle_one_colour_and_leaves_the_rest():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (200, 300, 3), dtype=np.uint8)
    mask = _arc_mask()
    img[mask] = 150
    ys, xs = np.nonzero(mask)
    img[ys[:20], xs[:20]] = 255  # a specular spot
    out = flood_fill_mean(img, mask, grow_px=1)
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert len(np.unique(out[grown].reshape(-1, 3), axis=0)) == 1
    assert np.array_equal(out[~grown], img[~grown])
    assert np.array_equal(flood_fill_mean(img, np.zeros((200, 300), bool)), img)
    with pytest.raises(ValueError):
        flood_fill_mean(img, np.zeros((10, 10), bool))


def test_skeleton_is_one_pixel_wide_with_two_ends():
    skel = skeletonize_mask(_arc_mask(width=6))
    nb = cv2.filter2D(skel.astype(np.float32), -1, np.ones((3, 3), np.float32)) - skel
    assert skel.sum() > 250
    assert np.mean(nb[skel] <= 2) > 0.97  # thin: almost every pixel has at most 2 neighbours
    ends = skeleton_endpoints(skel)
    assert len(ends) == 2
    assert {tuple(np.sign(e[1] - 150) for e in ends)} == {(-1.0,), (1.0,)} or len({int(e[1] > 150) for e in ends}) == 2
    assert not skeletonize_mask(np.zeros((5, 5), bool)).any()


def _pose(**kw):
    args = dict(center=[0, 0, 0.3], normal=[0, 0, 1.0], radius_m=0.01, tip=[0.01, 0, 0.3],
                swage=[-0.01, 0, 0.3], covariance=np.eye(13) * 1e-8, n_measurements=10,
                confidence=0.9, quality=Quality.GOOD)
    args.update(kw)
    return NeedlePose(**args)


def test_a_pose_is_never_nan_and_not_found_is_a_result():
    p = _pose()
    assert p.found and p.state.shape == (13,)
    T = p.T_left_needle
    assert np.allclose(T[:3, 0], [1, 0, 0]) and np.allclose(T[:3, 2], [0, 0, 1])
    for bad in (dict(center=[np.nan, 0, 0.3]), dict(covariance=np.full((13, 13), np.inf)),
                dict(radius_m=float("nan")), dict(confidence=1.5), dict(tip=[0, 0])):
        with pytest.raises(ValueError):
            _pose(**bad)
    nf = NeedleNotFound("no needle in view")
    assert not nf.found and "view" in nf.reason


@pytest.mark.parametrize("width_px", [3.0, 4.0, 5.75])
@pytest.mark.parametrize("centre_y", [1203, 1204])
def test_the_centre_line_is_sub_pixel_on_the_wire_axis(width_px, centre_y):
    """A wire 3-6 px wide (the needle at 450-250 mm) drawn at 8x and shrunk, its axis between
    pixels: the skeleton is a quarter pixel off the axis (median), the centre line under
    0.12 px (measured 0.07-0.09)."""
    from core.needle.skeleton import centreline

    big = np.zeros((1600, 2400), np.uint8)
    cv2.ellipse(big, (1200, centre_y), (803, 803), 0, 185, 355, 255, int(8 * width_px))
    mask = cv2.resize(big, (300, 200), interpolation=cv2.INTER_AREA) >= 128
    sk = skeletonize_mask(mask)
    c, r = (np.array([1200.0, centre_y]) - 3.5) / 8, 803.0 / 8  # 1x pixel centres
    vs, us = np.nonzero(sk)
    err_skel = np.abs(np.hypot(us - c[0], vs - c[1]) - r)
    uv = centreline(sk, mask)
    err_line = np.abs(np.hypot(uv[:, 0] - c[0], uv[:, 1] - c[1]) - r)
    assert uv.shape == (len(vs), 2)
    assert np.median(err_skel) > 0.2
    assert np.median(err_line) < 0.12
    assert centreline(np.zeros((5, 5), bool), np.zeros((5, 5), bool)).shape == (0, 2)
