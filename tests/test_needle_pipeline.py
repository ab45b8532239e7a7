"""The needle pipeline end to end on rendered scenes, and its "not found" results.

Most tests replace the U-Net by the renderer's own label images (an oracle segmenter,
wired in where the pipeline segments), so they check the geometry and the control flow and
do not depend on trained weights; the slow test at the end runs the shipped U-Net.
"""

import dataclasses
from dataclasses import dataclass

import numpy as np
import pytest

import core.needle.pipeline as pl
from core.geometry import angle_between
from core.needle.endpoints import HeldEnd
from core.needle.pose import Quality
from core.scenario import Scenario
from core.sim.needle_poses import sample_needle_scene
from core.sim.render import add_sensor_noise, render_clean
from core.sim.scene import Label
from core.sim.world import make_scene, rig_from_camera


@dataclass
class _Masks:
    needle: np.ndarray
    thread: np.ndarray
    gripper: np.ndarray


def _oracle(monkeypatch, labels_by_image):
    """Segment by the truth labels of whichever rendered image the pipeline looks at."""

    def locate(left, right, segmenter, cfg, baseline_m, mapper=map):
        boxes = [pl.bounding_box(labels_by_image[id(im)] == Label.NEEDLE, cfg.roi_margin_px,
                                 im.shape[:2]) for im in (left, right)]
        return None if None in boxes else pl.NeedleRois(*boxes)

    def segment(image, box, segmenter, cfg):
        lab = labels_by_image[id(image)][box[1] : box[3], box[0] : box[2]]
        return lab == Label.NEEDLE, lab == Label.THREAD, lab == Label.GRIPPER

    monkeypatch.setattr(pl, "locate_needle", locate)
    monkeypatch.setattr(pl, "needle_extent", lambda image, box, segmenter, cfg: box)  # boxes from the labels
    monkeypatch.setattr(pl, "segment_crop", segment)


def _frames(kind, seed, n=10, monkeypatch=None):
    rng = np.random.default_rng(seed)
    sc = Scenario()
    rig = rig_from_camera(sc.camera)
    scene = sample_needle_scene(make_scene(sc, rng), rig, kind, rng)
    clean = render_clean(rig, scene)
    frames = [(p.left, p.right) for p in (add_sensor_noise(clean, 2.0, rng) for _ in range(n))]
    if monkeypatch is not None:
        labels = {}
        for left, right in frames:
            labels[id(left)], labels[id(right)] = clean.truth.labels_left, clean.truth.labels_right
        _oracle(monkeypatch, labels)
    return rig, sc, clean.truth.needle, frames


def _no_segmenter(image):
    raise AssertionError("the oracle replaces the segmenter")


@pytest.mark.parametrize("kind,seed", [("facing", 1), ("turned_away", 2)])
def test_render_to_estimate_is_submillimetre(kind, seed, monkeypatch):
    rig, sc, truth, frames = _frames(kind, seed, monkeypatch=monkeypatch)
    cfg = pl.pipeline_config("stitch2", radius_m=sc.needle.radius_m)
    est = pl.estimate_needle(frames, rig, _no_segmenter, cfg, np.random.default_rng(0))
    pose = est.result
    assert pose.found, pose
    assert np.linalg.norm(pose.tip - truth.tip) < 1.0e-3
    assert np.linalg.norm(pose.swage - truth.swage) < 1.5e-3
    assert np.degrees(angle_between(pose.normal, truth.normal)) < 3.0
    assert pose.n_measurements == 10 and pose.covariance.shape == (13, 13)
    # the measurements after the first reuse its region of interest (no "locate" stage)
    assert est.measurements[1].rois is not None


def test_single_measurement_configs_and_roi_reuse(monkeypatch):
    rig, sc, truth, frames = _frames("held", 3, n=2, monkeypatch=monkeypatch)
    for name in ("stitch1", "no-ekf"):
        cfg = pl.pipeline_config(name, radius_m=sc.needle.radius_m)
        est = pl.estimate_needle(frames, rig, _no_segmenter, cfg, np.random.default_rng(0))
        assert len(est.measurements) == 1
        assert est.result.found and est.result.n_measurements == 1
    m0 = pl.measure_needle(*frames[0], rig, _no_segmenter, cfg, np.random.default_rng(0),
                           clock=iter(np.arange(0, 100, 0.001)).__next__)
    assert "locate" in m0.timings_ms
    m1 = pl.measure_needle(*frames[1], rig, _no_segmenter, cfg, np.random.default_rng(0),
                           rois=m0.rois, clock=iter(np.arange(0, 100, 0.001)).__next__)
    assert "locate" not in m1.timings_ms and m1.circle is not None


def test_no_needle_in_view_is_a_result_not_a_crash():
    rig = rig_from_camera(Scenario().camera)
    K = rig.intrinsics
    blank = np.full((K.height, K.width, 3), (200, 110, 110), np.uint8)  # bare pad

    def nothing(image):
        z = np.zeros(image.shape[:2], np.float32)
        return _Masks(z, z, z)

    cfg = pl.pipeline_config("stitch2", radius_m=0.0127)
    est = pl.estimate_needle([(blank, blank)] * 10, rig, nothing, cfg, np.random.default_rng(0))
    assert not est.result.found and "no needle in view" in est.result.reason

    def everything(image):
        o = np.ones(image.shape[:2], np.float32)
        return _Masks(o, 0 * o, 0 * o)

    est = pl.estimate_needle([(blank, blank)] * 10, rig, everything, cfg, np.random.default_rng(0))
    assert not est.result.found  # a "needle" filling the image is a segmentation failure
    with pytest.raises(ValueError, match="uint8"):
        pl.measure_needle(blank[:10], blank, rig, nothing, cfg, np.random.default_rng(0))


def test_nan_disparity_gives_not_found(monkeypatch):
    rig, sc, truth, frames = _frames("facing", 4, n=10, monkeypatch=monkeypatch)
    monkeypatch.setattr(pl, "roi_disparity", lambda left, right, roi, *a, **k: np.full(
        (roi[3] - roi[1], roi[2] - roi[0]), np.nan, np.float32))
    cfg = pl.pipeline_config("stitch2", radius_m=sc.needle.radius_m)
    est = pl.estimate_needle(frames, rig, _no_segmenter, cfg, np.random.default_rng(0))
    assert not est.result.found and "valid disparity" in est.result.reason


def test_all_updates_gated_out_is_a_weak_pose(monkeypatch):
    rig, sc, truth, frames = _frames("facing", 5, n=10, monkeypatch=monkeypatch)
    real = pl.measure_needle
    calls = []

    def shifted(*a, **k):
        m = real(*a, **k)
        calls.append(1)
        if len(calls) > 7 and m.circle is not None:  # the update measurements jump 3 cm
            c = m.circle
            m = pl.dataclasses.replace(m, circle=pl.dataclasses.replace(
                c, center=c.center + 0.03, tip=c.tip + 0.03, swage=c.swage + 0.03))
        return m

    monkeypatch.setattr(pl, "measure_needle", shifted)
    cfg = pl.pipeline_config("stitch2", radius_m=sc.needle.radius_m, refine_tip=False)
    pose = pl.estimate_needle(frames, rig, _no_segmenter, cfg, np.random.default_rng(0)).result
    assert pose.found and pose.quality is Quality.WEAK and "gated out" in pose.note
    assert np.all(np.isfinite(pose.state))
    assert np.linalg.norm(pose.center - truth.center) < 1e-3


@pytest.mark.slow
def test_shipped_unet_end_to_end():
    from console.weights import load_needle_segmenter

    seg = load_needle_segmenter()
    rig, sc, truth, frames = _frames("held", 6)
    cfg = pl.pipeline_config("stitch2", radius_m=sc.needle.radius_m)
    pose = pl.estimate_needle(frames, rig, seg, cfg, np.random.default_rng(0)).result
    assert pose.found, pose
    assert np.linalg.norm(pose.tip - truth.tip) < 1.0e-3
    assert np.degrees(angle_between(pose.normal, truth.normal)) < 5.0


def test_mask_pieces_beyond_the_needle_diameter_are_dropped():
    """A jaw splits the wire in two pieces (kept); a false needle on the other instrument
    lies farther than the needle's diameter from the largest piece (dropped)."""
    import cv2

    m = np.zeros((300, 400), np.uint8)
    cv2.ellipse(m, (150, 150), (60, 60), 0, 180, 250, 1, 4)  # the larger piece
    cv2.ellipse(m, (150, 150), (60, 60), 0, 280, 360, 1, 4)  # beyond the jaw
    cv2.line(m, (330, 250), (360, 270), 1, 4)  # the other jaw's glint
    mask = m.astype(bool)
    from core.needle.skeleton import largest_component

    kept = pl.near_pieces(mask, largest_component(mask), reach_px=2 * 60 + 8)
    assert kept[:, :250].sum() == mask[:, :250].sum()
    assert not kept[:, 300:].any()
    empty = np.zeros_like(mask)
    assert not pl.near_pieces(empty, empty, 100.0).any()


def test_a_needle_hidden_in_one_image_is_not_measured(monkeypatch):
    """An instrument in front of the right camera only: one image cannot fix the depth, so
    the measurement says so instead of returning a circle of any depth."""
    rng = np.random.default_rng(6)
    sc = Scenario()
    rig = rig_from_camera(sc.camera)
    clean = render_clean(rig, sample_needle_scene(make_scene(sc, rng), rig, "facing", rng))
    labels_right = clean.truth.labels_right.copy()
    vs, us = np.nonzero(labels_right == Label.NEEDLE)
    hidden = np.argsort(us)[len(us) // 5 :]  # a fifth of the wire left in the right view
    labels_right[vs[hidden], us[hidden]] = Label.GRIPPER
    pair = add_sensor_noise(clean, 2.0, rng)
    _oracle(monkeypatch, {id(pair.left): clean.truth.labels_left, id(pair.right): labels_right})
    cfg = pl.pipeline_config("stitch2", radius_m=sc.needle.radius_m)
    m = pl.measure_needle(pair.left, pair.right, rig, _no_segmenter, cfg, np.random.default_rng(0))
    assert m.circle is None and "mostly hidden in the right image" in m.reason


@pytest.mark.parametrize("kind,seed", [("held", 6), ("turned_away", 2)])
def test_the_half_resolution_extent_keeps_the_whole_needle_of_the_located_box(kind, seed):
    """The first measurement's crop is cut at the needle's extent found at half resolution,
    not at the located box (a needle radius larger each way): the shipped U-Net's needle
    mask is the same as on the located box, the crop a fraction of its pixels."""
    from console.weights import load_needle_segmenter

    seg = load_needle_segmenter()
    rig, sc, truth, frames = _frames(kind, seed, n=1)
    cfg = pl.pipeline_config("stitch2", radius_m=sc.needle.radius_m)
    left, right = frames[0]
    rois = pl.locate_needle(left, right, seg, cfg, rig.baseline_m)
    assert rois is not None
    for image, box in ((left, rois.left), (right, rois.right)):
        big_box, (big, _, _) = pl.segment_whole_needle(image, box, seg, cfg)
        extent = pl.needle_extent(image, box, seg, cfg)
        small_box, (small, _, _) = pl.segment_whole_needle(image, extent, seg, cfg)
        area = lambda b: (b[2] - b[0]) * (b[3] - b[1])
        assert area(small_box) < 0.5 * area(big_box)
        full = np.zeros(image.shape[:2], bool), np.zeros(image.shape[:2], bool)
        full[0][big_box[1] : big_box[3], big_box[0] : big_box[2]] = big
        full[1][small_box[1] : small_box[3], small_box[0] : small_box[2]] = small
        iou = np.count_nonzero(full[0] & full[1]) / np.count_nonzero(full[0] | full[1])
        assert iou > 0.97, iou


@pytest.mark.parametrize("end", ["tip", "swage"])
def test_a_known_grasp_labels_the_ends_where_no_thread_is_seen(end, monkeypatch):
    rig, sc, truth, frames = _frames("facing", 4, monkeypatch=monkeypatch)
    segment = pl.segment_crop
    monkeypatch.setattr(pl, "segment_crop", lambda *a: (lambda n, t, g: (n, np.zeros_like(t), g))(*segment(*a)))
    cfg = pl.pipeline_config("stitch2", radius_m=sc.needle.radius_m)
    blind = pl.estimate_needle(frames, rig, _no_segmenter, cfg, np.random.default_rng(0)).result
    assert blind.found and blind.quality is Quality.WEAK and "thread" in blind.note  # no thread: a guess
    held_at = truth.tip if end == "tip" else truth.swage
    jaw = HeldEnd(held_at + np.array([0.0, 0.0, -0.002]), end)  # a jaw 2 mm from that end
    for name in ("stitch2", "no-ekf"):
        cfg = pl.pipeline_config(name, radius_m=sc.needle.radius_m)
        pose = pl.estimate_needle(frames, rig, _no_segmenter, cfg, np.random.default_rng(0), held=jaw).result
        assert pose.found and pose.quality is Quality.GOOD, (name, pose.note)
        assert np.linalg.norm(pose.tip - truth.tip) < 1.5e-3 and np.linalg.norm(pose.swage - truth.swage) < 1.5e-3


@pytest.mark.parametrize("seed", [3, 6])
def test_a_known_grasp_keeps_a_false_jaw_beside_the_free_end_from_moving_it(seed, monkeypatch):
    """A jaw hides the last 20 degrees of the held end (in the left image), and gripper
    pixels (a shadow's edge read as metal) lie just past the free end: without the robot's
    grasp both ends look hidden and the arc is centred, the free end moved 10 degrees off;
    with it only the held end is put back and the free end stays where it is seen."""
    from core.geometry import transform_points

    rig, sc, truth, frames = _frames("held", seed, monkeypatch=monkeypatch)
    K, r = rig.intrinsics, truth.radius
    wire = lambda t: transform_points(truth.T_left_needle, r * np.stack([np.cos(t), np.sin(t), 0 * t], -1))
    t_tip, t_swage = (0.0, truth.arc_rad) if np.allclose(wire(np.array([0.0]))[0], truth.tip) else (truth.arc_rad, 0.0)
    inward = np.sign(t_swage - t_tip)  # along the wire from the tip to the swage end
    v, u = np.mgrid[0 : K.height, 0 : K.width]

    def discs(ts, px):
        out = np.zeros((K.height, K.width), bool)
        for q in K.project(wire(np.asarray(ts, float))):
            out |= (u - q[0]) ** 2 + (v - q[1]) ** 2 <= px**2
        return out

    hidden = discs(t_tip + inward * np.radians(np.arange(0.0, 20.5, 1.0)), 6)  # the jaw over the tip
    false_jaw = discs([t_swage + inward * 0.003 / r], 4)  # past the swage end, off the wire
    lefts = {id(left) for left, _ in frames}
    seg = pl.segment_crop

    def segment(image, box, segmenter, cfg):
        needle, thread, gripper = seg(image, box, segmenter, cfg)
        if id(image) in lefts:
            win = (slice(box[1], box[3]), slice(box[0], box[2]))
            needle, gripper = needle & ~hidden[win], gripper | hidden[win] | false_jaw[win]
        return needle, thread, gripper

    monkeypatch.setattr(pl, "segment_crop", segment)
    # (no tip refinement: the ends as the arc puts them, not as the tip's own search moves them)
    cfg = dataclasses.replace(pl.pipeline_config("stitch2", radius_m=sc.needle.radius_m), refine_tip=False)
    blind = pl.estimate_needle(frames, rig, _no_segmenter, cfg, np.random.default_rng(0)).result
    known = pl.estimate_needle(frames, rig, _no_segmenter, cfg, np.random.default_rng(0),
                               held=HeldEnd(truth.tip, "tip")).result
    assert blind.found and known.found
    assert np.linalg.norm(known.swage - truth.swage) < 1.0e-3 and np.linalg.norm(known.tip - truth.tip) < 1.5e-3
    assert np.linalg.norm(blind.swage - truth.swage) > 2.0 * np.linalg.norm(known.swage - truth.swage) + 0.5e-3
