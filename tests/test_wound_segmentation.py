"""Wound segmentation from colour and depth cues, on synthetic views with known masks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from core.camera import Intrinsics, StereoRig
from core.segmentation import GeometricWoundSegmenter, SegmentationError, WoundMasks, WoundSegmenter

W_PX, H_PX = 320, 240


def _top_down_view(raised=True, cut=True, light=1.0, seed=0):
    """A camera 300 mm straight above a pad, a 9 x 150 px ridge 10 mm high with a dark cut."""
    rig = StereoRig(Intrinsics(600.0, 600.0, W_PX / 2, H_PX / 2, W_PX, H_PX), 0.05)
    fb = 600.0 * 0.05
    rng = np.random.default_rng(seed)
    disparity = np.full((H_PX, W_PX), fb / 0.30, np.float32)
    ridge = np.zeros((H_PX, W_PX), bool)
    ridge[45:195, 140:170] = True
    slit = np.zeros_like(ridge)
    slit[45:195, 153:157] = True
    if raised:
        disparity[ridge] = fb / 0.29
    disparity[:, :20] = np.nan  # no match possible at the left border
    img = rng.uniform(140, 235, (H_PX, W_PX, 3)) * light
    if cut:
        img[slit] *= 0.15
    return np.clip(img, 0, 255).astype(np.uint8), disparity, rig, ridge, slit


def test_segments_pad_ridge_top_and_cut():
    img, disp, rig, ridge, slit = _top_down_view()
    seg = GeometricWoundSegmenter()
    assert isinstance(seg, WoundSegmenter)
    masks = seg.segment(img, disp, rig, np.random.default_rng(0))
    iou = (masks.surface & ridge).sum() / (masks.surface | ridge).sum()
    assert iou > 0.95
    # The cut, minus the margin kept from the region's ends.
    assert (masks.centre & slit).sum() / slit.sum() > 0.85
    assert not np.any(masks.centre & ~slit)
    # The phantom is pad, clear of the ridge.
    assert masks.phantom.sum() > 0.7 * (~ridge).sum()
    assert not np.any(masks.phantom & ridge)


@pytest.mark.parametrize("light", [0.5, 1.4])
def test_cut_found_under_other_lighting(light):
    img, disp, rig, _, slit = _top_down_view(light=light)
    masks = GeometricWoundSegmenter().segment(img, disp, rig, np.random.default_rng(0))
    assert (masks.centre & slit).sum() / slit.sum() > 0.85


def test_no_raised_wound_is_reported():
    img, disp, rig, _, _ = _top_down_view(raised=False)
    with pytest.raises(SegmentationError, match="no wound in view"):
        GeometricWoundSegmenter().segment(img, disp, rig, np.random.default_rng(0))


def test_no_cut_is_reported():
    img, disp, rig, _, _ = _top_down_view(cut=False)
    with pytest.raises(SegmentationError, match="no wound centre"):
        GeometricWoundSegmenter().segment(img, disp, rig, np.random.default_rng(0))


def test_no_depth_is_reported():
    img, disp, rig, _, _ = _top_down_view()
    with pytest.raises(SegmentationError, match="only 0 pixels have depth"):
        GeometricWoundSegmenter().segment(img, np.full_like(disp, np.nan), rig, np.random.default_rng(0))


def test_masks_are_frozen_and_same_size():
    m = np.zeros((4, 5), bool)
    masks = WoundMasks(m, m, m)
    with pytest.raises(ValueError):
        masks.centre[0, 0] = True
    with pytest.raises(ValueError, match="one size"):
        WoundMasks(m, np.zeros((4, 6), bool), m)


def test_rendered_scene_with_true_depth_matches_labels():
    """On the simulator's render (its true depth as disparity), masks agree with its labels."""
    from core.scenario import Scenario
    from core.sim.render import render_stereo
    from core.sim.scene import Label
    from core.sim.world import make_scene, rig_from_camera

    sc = Scenario()
    rng = np.random.default_rng(3)
    rig = rig_from_camera(sc.camera)
    scene = make_scene(sc, rng)  # needle and instruments in view
    pair = render_stereo(rig, scene, rng, 6)
    disp = rig.disparity_from_depth(pair.truth.depth_left).astype(np.float32)
    masks = GeometricWoundSegmenter().segment(pair.left, disp, rig, np.random.default_rng(0))
    labels = pair.truth.labels_left
    centre = labels == Label.WOUND_CENTER
    assert (masks.centre & centre).sum() / masks.centre.sum() > 0.9
    assert (masks.centre & centre).sum() / centre.sum() > 0.7
    wound = np.isin(labels, [Label.WOUND_SURFACE, Label.WOUND_CENTER])
    assert (masks.surface & wound).sum() / masks.surface.sum() > 0.97
    assert (masks.phantom & (labels == Label.PAD)).sum() / masks.phantom.sum() > 0.99
    assert dataclasses.is_dataclass(masks)
