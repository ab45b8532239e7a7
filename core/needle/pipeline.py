"""The 6D needle pose estimator (the paper's Phase B), one function per step.

One **measurement** (a rectified stereo pair in, a labelled circle out):

1. find the needle: the U-Net on both images downscaled 4x (skipped when the previous
   measurement's regions of interest are passed in: the needle is stationary while it is
   measured; the located boxes are then narrowed to the needle's extent by the U-Net at half
   resolution), then the U-Net on full-resolution crops around it in both images; mask
   pieces farther from the largest than the needle's diameter are dropped;
2. flood-fill the needle region in both crops with its mean colour (specular spots out);
3. disparity of the flood-filled pair on the needle's region only, searching only the
   disparities the two masks allow (any ``core.stereo.DisparityBackend``, built by a
   ``DisparityFactory``; the default is semi-global matching tuned for filled crops);
4. the Zhang-Suen skeleton of the left mask, applied to the depth: the needle pointcloud;
5. RANSAC plane + 3D circle of known radius from the pointcloud, then (an addition to the
   paper) the circle refined against both images' sub-pixel centre lines, from the previous
   measurement's circle before any other start (a measurement whose needle one image barely
   sees is refused); endpoints along the arc, completed to the known half circle where a jaw
   hides one end; tip and swage told apart by the thread (``core.needle.circle_3d``,
   ``image_refine``, ``endpoints``).

A full **estimate**: ``n_init + n_update`` measurements -> the EKF (``core.needle.ekf``) ->
tip refinement on the last pair's disparity (``core.needle.tip``) -> a :class:`NeedlePose`.
:class:`NeedleEstimator` takes the pairs one at a time (measured as the camera delivers them,
so the estimate is ready about one measurement after the last frame); :func:`estimate_needle`
takes them all, can be cancelled between measurements, and with a parallel ``mapper`` from
the caller segments the two images, and the next pair, beside the current measurement.

Configurations reproduce the paper's ablation: ``stitch1`` (full mask, no flood-fill, no
skeleton, no EKF, no tip refinement), ``no-ekf`` (one measurement, no tip refinement),
``stitch2`` (everything).

``core`` reads no clock: pass ``clock`` (e.g. ``time.perf_counter``) to get per-stage
timings in the results; without it they are empty.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Callable, Iterable, Literal, Protocol, Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from core.camera import StereoRig
from core.geometry import Array
from core.needle.circle import circle_from_angles, within_arc
from core.needle.circle_3d import fit_needle_circle
from core.needle.ekf import EkfConfig, EkfEstimate, ekf_needle_estimate
from core.needle.endpoints import (ARC_TOLERANCE_RAD, CircleMeasurement, HeldEnd, complete_arc, label_tip_and_swage,
                                   with_held_end)
from core.needle.flood_fill import flood_fill_mean
from core.needle.image_refine import refine_on_skeletons
from core.needle.pose import L, N, R, RADIUS, NeedleNotFound, NeedlePose, NeedleResult, Quality
from core.needle.skeleton import centreline, largest_component, skeletonize_mask
from core.needle.tip import CROP_PX, refine_tip, tip_crop_window
from core.stereo import DisparityBackend, DisparityFactory, SgbmBackend, to_gray

Box = tuple[int, int, int, int]  # (u0, v0, u1, v1) half-open pixels
Image = NDArray[np.uint8]
CropMask = tuple[NDArray[np.bool_], Box]  # a (v1 - v0, u1 - u0) mask and the box it fills

COARSE_SCALE = 4
EXTENT_SCALE = 2  # the located boxes are searched at half resolution for the needle's extent
# The right image's search band is segmented on a window of these multiples (rows, columns
# of the 4x downscaled image; a 1280x960 image's 320x240 is a multiple): :func:`coarse_box`.
_BAND_GRID = (16, 64)
_COARSE_SHARE, _FINE_SHARE = 0.2, 0.02  # smaller mask components (share of the largest) are noise
_MIN_POINTS = 15
# Mask pieces farther apart than the needle's diameter (2.5 radii allows for a depth read
# off the wrong piece) are not the needle's.
_PIECE_REACH, _PIECE_SLACK_PX = 2.5, 8.0
# The two images of one needle have centre lines of about one length; one under this share
# of the other means an instrument blocks that view.
_MIN_SEEN_SHARE = 0.3
_GROW_PX, _MAX_GROW = 48, 3  # how a crop that cuts the needle is grown
_THREAD_RADIUS_M = 0.003  # look for thread this close to an endpoint (its projection)
_JAW_RADIUS_M = 0.0015  # a jaw this close to where the visible arc stops hides the rest
# Depths the tip window's matcher searches, relative to the EKF tip: the needle itself and
# the pad and ridge behind it, so the background gets its own (small) disparity.
_TIP_DEPTH_RANGE_M = (-0.015, 0.12)
# Nominal 1-sigma noise of a single measurement, for the covariance of one-shot poses.
_SINGLE_STD = EkfConfig(min_std_position_m=0.002, min_std_normal=0.05, min_std_radius_m=0.0005)


class NeedleMasks(Protocol):
    """Per-pixel probabilities (H, W) in [0, 1] (``core.segmentation.unet.Masks``)."""

    needle: NDArray[np.float32]
    thread: NDArray[np.float32]
    gripper: NDArray[np.float32]


Segmenter = Callable[[Image], NeedleMasks]
Clock = Callable[[], float]
# Applies a function to each item, like the builtin ``map`` (a thread pool's ``map`` runs
# them side by side; OpenCV and torch release the GIL).
Mapper = Callable[[Callable[[Any], Any], Iterable[Any]], Iterable[Any]]
# The timed stages of a measurement and of an estimate (the keys of ``timings_ms``);
# "segment" holds both images' U-Net crops and the stray-piece filter, "stereo" the
# disparity search and matching.
Stage = Literal["locate", "segment", "stereo", "skeleton", "circle_fit", "stereo_refine", "endpoints",
                "measurements", "ekf", "tip_refinement"]


class ConfigName(StrEnum):
    """The paper's ablation configurations (their values are the names in JSON and on the CLI)."""

    STITCH1 = "stitch1"
    NO_EKF = "no-ekf"
    STITCH2 = "stitch2"
    STITCH2_REPLACE_TIP = "stitch2-replace-tip"


@dataclass(frozen=True)
class PipelineConfig:
    """Which of the paper's steps run, and their parameters."""

    name: ConfigName
    flood_fill: bool = True
    skeleton: bool = True
    ekf: bool = True
    refine_tip: bool = True
    stereo_refine: bool = True
    complete_arc: bool = True
    n_init: int = 7
    n_update: int = 3
    # The paper's 10-15 measurements: more pairs (up to this many) while fewer than
    # n_update measurements after the initial ones passed the gate
    max_measurements: int = 15
    radius_m: float | None = None  # the needle's known radius (the paper assumes it)
    arc_rad: float = float(np.pi)  # the needle's arc: a half circle
    mask_threshold: float = 0.5
    roi_margin_px: int = 12
    max_roi_px: int = 640  # a needle region larger than this is a segmentation failure
    sgbm_block: int = 3  # the default matcher's block on the needle crop
    tip_sgbm_block: int = 5  # ... and on the tip window
    plane_threshold_m: float = 0.0015
    ransac_iterations: int = 200
    gate_sigma: float = 3.0
    max_misfit_px: float = 1.5  # a circle farther from the skeletons is not the needle
    restart_misfit_px: float = 0.8  # farther than this: refine from the other starts too
    tip_fusion: bool = True  # the refined tip updates the EKF tip (False: replaces it)
    tip_pixel_sigma_px: float = 1.5  # 1-sigma image error of the refined tip pixel

    @property
    def n_measurements(self) -> int:
        """The pairs every estimate takes."""
        return self.n_init + self.n_update if self.ekf else 1

    @property
    def measurement_limit(self) -> int:
        """The most pairs an estimate takes (:attr:`max_measurements` with the EKF)."""
        return max(self.max_measurements, self.n_measurements) if self.ekf else 1

    @property
    def ekf_config(self) -> EkfConfig:
        return EkfConfig(n_init=self.n_init, n_update=self.n_update, gate_sigma=self.gate_sigma)


CONFIGS: dict[ConfigName, PipelineConfig] = {
    ConfigName.STITCH1: PipelineConfig(ConfigName.STITCH1, flood_fill=False, skeleton=False, ekf=False,
                                       refine_tip=False, stereo_refine=False, complete_arc=False),
    ConfigName.NO_EKF: PipelineConfig(ConfigName.NO_EKF, ekf=False, refine_tip=False),
    ConfigName.STITCH2: PipelineConfig(ConfigName.STITCH2),
    # The paper's tip step verbatim: the refined tip replaces the EKF's (for the ablation).
    ConfigName.STITCH2_REPLACE_TIP: PipelineConfig(ConfigName.STITCH2_REPLACE_TIP, tip_fusion=False),
}


def pipeline_config(name: ConfigName | str, radius_m: float | None = None, **overrides) -> PipelineConfig:
    """A named configuration (``stitch1``, ``no-ekf``, ``stitch2``, ...) with the known radius."""
    try:
        key = ConfigName(name)
    except ValueError:
        raise ValueError(f"unknown needle pipeline configuration {name!r} (known: {', '.join(CONFIGS)})") from None
    return dataclasses.replace(CONFIGS[key], radius_m=radius_m, **overrides)


@dataclass(frozen=True)
class NeedleRois:
    """Where the needle is in each image (full-resolution boxes), for the next measurement."""

    left: Box
    right: Box


@dataclass(frozen=True)
class Measurement:
    """One measurement's outcome: the circle, or why there is none; and what it cost."""

    circle: CircleMeasurement | None
    reason: str
    rois: NeedleRois | None
    timings_ms: dict[Stage, float] = field(default_factory=dict)
    # Kept for the tip refinement of the last pair: each image's needle mask and its box.
    left_mask: CropMask | None = None
    right_mask: CropMask | None = None


@dataclass(frozen=True)
class Estimate:
    """A full estimate: the pose (or not found), its measurements and per-stage timings."""

    result: NeedleResult
    measurements: tuple[Measurement, ...]
    timings_ms: dict[Stage, float]


class _Stopwatch:
    def __init__(self, clock: Clock | None) -> None:
        self.clock = clock
        self.ms: dict[Stage, float] = {}
        self._t = clock() if clock else 0.0

    def lap(self, stage: Stage) -> None:
        if self.clock is None:
            return
        t = self.clock()
        self.ms[stage] = self.ms.get(stage, 0.0) + 1000.0 * (t - self._t)
        self._t = t


# ----------------------------------------------------------------------------- step 1
def mask_components(
    prob: NDArray[np.float32], threshold: float, min_px: int, min_share: float
) -> NDArray[np.bool_]:
    """The thresholded mask without specks: components of ``min_px`` and a share of the largest.

    A jaw can cut the needle in two; the short piece beyond it is kept (it holds an end).
    """
    m = (prob >= threshold).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return np.zeros(m.shape, bool)
    area = stats[:, cv2.CC_STAT_AREA]
    keep = area >= max(min_px, min_share * area[1:].max())
    keep[0] = False  # the background
    return keep[lab]


def bounding_box(mask: NDArray[np.bool_], margin: int, shape: tuple[int, int], scale: int = 1) -> Box | None:
    """Box around a mask's pixels (scaled to full resolution), grown by ``margin``, clipped."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    h, w = shape
    return (
        max(int(xs.min()) * scale - margin, 0),
        max(int(ys.min()) * scale - margin, 0),
        min((int(xs.max()) + 1) * scale + margin, w),
        min((int(ys.max()) + 1) * scale + margin, h),
    )


def coarse_box(image: Image, window: Box, segmenter: Segmenter, cfg: PipelineConfig,
               mapper: Mapper = map, grid: tuple[int, int] | None = None) -> Box | None:
    """Full-resolution box of the needle found by the U-Net in ``window`` downscaled 4x
    (with a parallel ``mapper``, its two halves side by side: :func:`needle_probabilities`).

    ``grid`` (rows, columns of the downscaled image): the U-Net runs on the window grown to
    multiples of these within the image (more of the image around it, rather than the
    network's zero padding) and its output is cut back to the window: a handful of input
    shapes, so oneDNN compiles each once instead of one per search (~6 ms each).
    A region larger than any needle in view (``max_roi_px``) keeps only the largest piece;
    if that is still too large, nothing was found.
    """
    u0, v0, u1, v1 = window
    w, h = (u1 - u0) // COARSE_SCALE, (v1 - v0) // COARSE_SCALE
    s0, t0, s1, t1 = _grid_window(window, image.shape[:2], grid) if grid else window
    small = cv2.resize(image[t0:t1, s0:s1], ((s1 - s0) // COARSE_SCALE, (t1 - t0) // COARSE_SCALE),
                       interpolation=cv2.INTER_AREA)
    a, b = (u0 - s0) // COARSE_SCALE, (v0 - t0) // COARSE_SCALE
    prob = needle_probabilities(small, segmenter, mapper)[b : b + h, a : a + w]
    mask = mask_components(prob, cfg.mask_threshold, 3, _COARSE_SHARE)
    shape = (v1 - v0, u1 - u0)
    margin = cfg.roi_margin_px + COARSE_SCALE
    box = bounding_box(mask, margin, shape, COARSE_SCALE)
    if box is not None and max(box[2] - box[0], box[3] - box[1]) > cfg.max_roi_px:
        box = bounding_box(mask_components(mask.astype(np.float32), 0.5, 3, 1.0), margin, shape,
                           COARSE_SCALE)
    if box is None or max(box[2] - box[0], box[3] - box[1]) > cfg.max_roi_px:
        return None
    return (box[0] + u0, box[1] + v0, box[2] + u0, box[3] + v0)


def _grid_window(window: Box, shape: tuple[int, int], grid: tuple[int, int]) -> Box:
    """``window`` grown to sides of multiples of ``grid`` (rows, columns) downscaled pixels,
    shifted inwards at the image's edge and clipped to it; ``window`` itself unless it lies
    on the downscaling's pixel grid (the grown window's downscaled pixels are then the
    window's own, exactly: INTER_AREA at an integer scale averages aligned blocks)."""
    f = COARSE_SCALE
    if any(v % f for v in window):
        return window

    def side(lo: int, hi: int, step: int, size: int) -> tuple[int, int]:
        top = size // f * f
        n = min(-(-(hi - lo) // step) * step, top)
        start = max(min(lo, top - n), 0)
        return start, start + n

    (u0, u1), (v0, v1) = (side(window[0], window[2], grid[1] * f, shape[1]),
                          side(window[1], window[3], grid[0] * f, shape[0]))
    if u0 > window[0] or u1 < window[2] or v0 > window[1] or v1 < window[3]:
        return window
    return (u0, v0, u1, v1)


def needle_probabilities(image: Image, segmenter: Segmenter, mapper: Mapper = map) -> NDArray[np.float32]:
    """The segmenter's needle channel of ``image``. With a parallel ``mapper`` and a segmenter
    that says how far its outputs reach (``reach_px``, ``multiple``: the U-Net's), the two
    halves of the image's longer side run side by side, each with that many pixels of the
    other: the same values (to float rounding), sooner on two cores (locating is the one step
    with nothing to run beside it). Halves across the longer side overlap least, and let a
    short wide band (the right image's search) be split too.
    """
    reach, multiple = getattr(segmenter, "reach_px", None), getattr(segmenter, "multiple", None)
    axis = 1 if image.shape[1] > image.shape[0] else 0
    n = image.shape[axis]
    cut = None if multiple is None else (n // 2) // multiple * multiple
    if mapper is map or reach is None or cut is None or cut < reach or n - cut < reach:
        return segmenter(image).needle

    def part(span: slice) -> NDArray[np.float32]:
        window = (slice(None), span) if axis else (span, slice(None))
        return segmenter(np.ascontiguousarray(image[window])).needle

    first, second = mapper(part, (slice(0, cut + reach), slice(cut - reach, n)))
    if axis:
        return np.hstack([first[:, :cut], second[:, reach:]])
    return np.vstack([first[:cut], second[reach:]])


def locate_needle(
    left: Image, right: Image, segmenter: Segmenter, cfg: PipelineConfig, baseline_m: float,
    mapper: Mapper = map,
) -> NeedleRois | None:
    """Coarse regions of interest from the U-Net on the images downscaled 4x, or None.

    The right image is searched only where the left box allows: the same rows (rectified)
    and columns left of its right edge (disparity is positive). With a known radius both
    boxes grow by one needle radius. A parallel ``mapper`` segments each image's halves side
    by side (:func:`needle_probabilities`); the right band on a window of :data:`_BAND_GRID`
    multiples (:func:`coarse_box`).
    """
    h, w = left.shape[:2]
    lbox = coarse_box(left, (0, 0, w, h), segmenter, cfg, mapper)
    if lbox is None:
        return None
    band = (0, lbox[1], lbox[2], lbox[3])
    if band[2] - band[0] < 2 * COARSE_SCALE or band[3] - band[1] < 2 * COARSE_SCALE:
        return None
    rbox = coarse_box(right, band, segmenter, cfg, mapper, _BAND_GRID)
    if rbox is None:
        return None
    if cfg.radius_m is not None:
        # A jaw or a dim stretch can hide part of the wire from the coarse search; the rest
        # of the needle lies within one radius of what was seen. The radius in pixels is
        # r * d / baseline, with d the disparity between the two boxes. (Growing a box less
        # where its seen part already spans the needle's diameter lost the needle in 1 of
        # 100 bench scenes: a stray coarse piece can make a box look wide.)
        d = 0.5 * (lbox[0] + lbox[2] - rbox[0] - rbox[2])
        grow = int(np.clip(cfg.radius_m * d / baseline_m, 0, cfg.max_roi_px / 4)) if d > 0 else 0
        lbox, rbox = (_grown(b, grow, (h, w)) for b in (lbox, rbox))
    return NeedleRois(lbox, rbox)


def needle_extent(image: Image, box: Box, segmenter: Segmenter, cfg: PipelineConfig) -> Box:
    """The needle's own box (grown by ``roi_margin_px``) inside a located box, from the U-Net
    on the box at half resolution; ``box`` itself where that finds nothing.

    A located box is grown by a whole needle radius past what the coarse search saw, so it
    is mostly background; at half resolution the wire (a few pixels wide) is still found,
    for a quarter of the full-resolution crop's cost. The full-resolution crop is then cut
    at this box, and grown where its mask reaches an edge (:func:`segment_whole_needle`).
    """
    u0, v0, u1, v1 = box
    w, h = (u1 - u0) // EXTENT_SCALE, (v1 - v0) // EXTENT_SCALE
    if min(w, h) < 2:
        return box
    small = cv2.resize(image[v0:v1, u0:u1], (w, h), interpolation=cv2.INTER_AREA)
    mask = mask_components(segmenter(small).needle, cfg.mask_threshold, 3, _FINE_SHARE)
    found = bounding_box(mask, cfg.roi_margin_px + EXTENT_SCALE, (v1 - v0, u1 - u0), EXTENT_SCALE)
    if found is None:
        return box
    return (found[0] + u0, found[1] + v0, found[2] + u0, found[3] + v0)


def _grown(box: Box, px: int, shape: tuple[int, int]) -> Box:
    h, w = shape
    return (max(box[0] - px, 0), max(box[1] - px, 0), min(box[2] + px, w), min(box[3] + px, h))


def segment_crop(image: Image, box: Box, segmenter: Segmenter, cfg: PipelineConfig):
    """Full-resolution needle, thread and gripper masks in ``box`` (crop coordinates)."""
    u0, v0, u1, v1 = box
    masks = segmenter(np.ascontiguousarray(image[v0:v1, u0:u1]))
    needle = mask_components(masks.needle, cfg.mask_threshold, 12, _FINE_SHARE)
    return needle, masks.thread >= cfg.mask_threshold, masks.gripper >= cfg.mask_threshold


def grow_box(mask: NDArray[np.bool_], box: Box, shape: tuple[int, int], step: int) -> Box:
    """``box`` grown by ``step`` on each side where the mask (in it) touches its edge."""
    h, w = shape
    u0, v0, u1, v1 = box
    if mask[:, :2].any():
        u0 = max(u0 - step, 0)
    if mask[:, -2:].any():
        u1 = min(u1 + step, w)
    if mask[:2].any():
        v0 = max(v0 - step, 0)
    if mask[-2:].any():
        v1 = min(v1 + step, h)
    return (u0, v0, u1, v1)


def segment_whole_needle(image: Image, box: Box, segmenter: Segmenter, cfg: PipelineConfig):
    """(box, masks) of :func:`segment_crop`, the box grown until the needle is inside it.

    The coarse search can miss a dim or half-hidden stretch of wire, and a crop that cuts
    the needle would cut the arc: where the mask reaches the crop's edge, look further.
    """
    shape = image.shape[:2]
    for _ in range(_MAX_GROW):
        masks = segment_crop(image, box, segmenter, cfg)
        bigger = grow_box(masks[0], box, shape, _GROW_PX)
        if bigger == box or max(bigger[2] - bigger[0], bigger[3] - bigger[1]) > cfg.max_roi_px:
            return box, masks
        box = bigger
    return box, segment_crop(image, box, segmenter, cfg)


@dataclass(frozen=True)
class TimedCrop:
    """:func:`segment_whole_needle`'s (box, masks) and the milliseconds it took (0 without
    a clock)."""

    result: tuple[Box, tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.bool_]]]
    ms: float


def segment_crop_timed(image: Image, box: Box, segmenter: Segmenter, cfg: PipelineConfig,
                       clock: Clock | None = None) -> TimedCrop:
    """:func:`segment_whole_needle` with its own time (it may run on another thread)."""
    t0 = clock() if clock else 0.0
    result = segment_whole_needle(image, box, segmenter, cfg)
    return TimedCrop(result, 1000.0 * (clock() - t0) if clock else 0.0)


def _segment_job(image: Image, box: Box, located: bool, segmenter: Segmenter, cfg: PipelineConfig,
                 clock: Clock | None) -> TimedCrop:
    """:func:`segment_crop_timed` at ``box``, or (``located``) at its :func:`needle_extent`
    (timed with it)."""
    if not located:
        return segment_crop_timed(image, box, segmenter, cfg, clock)
    t0 = clock() if clock else 0.0
    crop = segment_crop_timed(image, needle_extent(image, box, segmenter, cfg), segmenter, cfg)
    return TimedCrop(crop.result, 1000.0 * (clock() - t0) if clock else 0.0)


def near_pieces(mask: NDArray[np.bool_], anchor: NDArray[np.bool_], reach_px: float) -> NDArray[np.bool_]:
    """The mask's components within ``reach_px`` of ``anchor`` (its largest component).

    Every piece of a needle of radius r lies within its diameter 2r of every other (a jaw
    cuts it into pieces); the U-Net's false needle on the other instrument's metal lies
    farther away and would bend the circle fit.
    """
    if not anchor.any():
        return anchor
    dist = cv2.distanceTransform((~anchor).astype(np.uint8), cv2.DIST_L2, 3)
    n, lab = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    vs, us = np.nonzero(mask)
    gap = np.full(n, np.inf, np.float32)
    np.minimum.at(gap, lab[vs, us], dist[vs, us])  # each piece's nearest pixel to the anchor
    keep = gap <= reach_px
    keep[0] = False  # the background
    return keep[lab]


# ----------------------------------------------------------------------------- step 3
def disparity_search(left_mask: NDArray, left_box: Box, right_mask: NDArray, right_box: Box) -> tuple[int, int] | None:
    """(min_disparity, num_disparities) that the two needle masks allow, row by row."""
    vl, l0, l1 = _row_extents(left_mask, left_box)
    vr, r0, r1 = _row_extents(right_mask, right_box)
    _, il, ir = np.intersect1d(vl, vr, assume_unique=True, return_indices=True)
    if len(il) < 3:
        return None
    a, b = l0[il] - r0[ir], l1[il] - r1[ir]
    d_lo = max(int(np.floor(np.percentile(np.minimum(a, b), 2))) - 12, 0)
    d_hi = int(np.ceil(np.percentile(np.maximum(a, b), 98))) + 12
    return d_lo, max(16, int(np.ceil((d_hi - d_lo) / 16.0)) * 16)


def _row_extents(mask: NDArray, box: Box) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp]]:
    """Image rows holding mask pixels, and each row's first and last mask column (image px)."""
    m = np.asarray(mask, dtype=bool)
    rows = np.flatnonzero(m.any(axis=1))
    first = m[rows].argmax(axis=1)
    last = m.shape[1] - 1 - m[rows, ::-1].argmax(axis=1)
    return rows + box[1], first + box[0], last + box[0]


def _fill_into(window: Image, origin: tuple[int, int], mask: NDArray[np.bool_], box: Box) -> None:
    """Flood-fill, in place, the part of ``mask`` (in ``box``) inside the image window."""
    wx, wy = origin
    h, w = window.shape[:2]
    u0, v0 = max(box[0], wx), max(box[1], wy)
    u1, v1 = min(box[2], wx + w), min(box[3], wy + h)
    if u1 <= u0 or v1 <= v0:
        return
    sub = mask[v0 - box[1] : v1 - box[1], u0 - box[0] : u1 - box[0]]
    region = window[v0 - wy : v1 - wy, u0 - wx : u1 - wx]
    region[:] = flood_fill_mean(region, sub)


def needle_sgbm_factory(block: int) -> DisparityFactory:
    """The default matcher for needle crops: SGBM without the texture gate (the flood-filled
    needle is uniform on purpose) and without uniqueness or speckle filtering."""
    return SgbmBackend.factory(block_size=block, min_texture=0.0, speckle_window=0, uniqueness_ratio=0)


def search_backend(factory: DisparityFactory, rig: StereoRig, search: tuple[int, int]) -> DisparityBackend:
    """A backend from ``factory`` searching exactly ``search`` = (min, num) disparities, px.

    The factory takes depths; they are chosen a little wider than the disparities and the
    backend then narrowed to them, so a depth <-> disparity rounding never shifts the search.
    """
    d_lo, num = search
    d_hi = d_lo + num - 1
    fb = rig.intrinsics.fx * rig.baseline_m
    return factory(rig, fb / (d_hi + 1), fb / max(d_lo - 1, 0.5)).narrowed(d_lo, d_hi)


def roi_disparity(
    left: Image,
    right: Image,
    roi: Box,
    search: tuple[int, int],
    backend: DisparityBackend,
    fill: tuple[CropMask, CropMask] | None = None,
    context_px: int = 5,
) -> NDArray[np.float32]:
    """Disparity (px, NaN = unmatched) of the left image's ``roi``, shaped like the roi.

    Only the window the matcher needs is cut from the pair (the roi, plus the ``search`` =
    (min, num) range to its left and ``context_px`` around it), flood-filled if ``fill`` gives
    the (mask, box) of each image's needle, and matched by ``backend`` (which searches that
    range, see :func:`search_backend`).
    """
    h, w = left.shape[:2]
    x0, y0, x1, y1 = roi
    xs, ys = max(0, x0 - search[0] - search[1] - context_px), max(0, y0 - context_px)
    xe, ye = min(w, x1 + context_px), min(h, y1 + context_px)
    L = left[ys:ye, xs:xe].copy()
    R = right[ys:ye, xs:xe].copy()
    if fill is not None:
        _fill_into(L, (xs, ys), *fill[0])
        _fill_into(R, (xs, ys), *fill[1])
    disp = backend.compute(to_gray(L), to_gray(R), roi=(x0 - xs, y0 - ys, x1 - xs, y1 - ys))
    return disp[y0 - ys : y1 - ys, x0 - xs : x1 - xs]


# ----------------------------------------------------------------------------- step 4
def needle_points(
    disparity: NDArray[np.float32], mask: NDArray[np.bool_], box: Box, rig: StereoRig
) -> Array:
    """(N, 3) left-camera points of the mask pixels with valid disparity (both box-shaped)."""
    u0, v0 = box[:2]
    d = disparity
    ok = mask & np.isfinite(d) & (d > 0)
    vs, us = np.nonzero(ok)
    z = rig.intrinsics.fx * rig.baseline_m / d[vs, us].astype(np.float64)
    return rig.intrinsics.deproject(np.column_stack([us + u0, vs + v0]), z)


# ----------------------------------------------------------------------------- one measurement
@dataclass(frozen=True)
class SegmentedPair:
    """A measurement's first step on one pair: the needle in both images, or why not.

    ``rois`` are the boxes the masks fill (``left``: needle, thread and gripper masks;
    ``right_needle``), ``next_rois`` the needle's own boxes for the next measurement.
    """

    reason: str
    timings_ms: dict[Stage, float]
    rois: NeedleRois | None = None
    next_rois: NeedleRois | None = None
    left: tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.bool_]] | None = None
    right_needle: NDArray[np.bool_] | None = None


def segment_pair(
    left: Image,
    right: Image,
    rig: StereoRig,
    segmenter: Segmenter,
    cfg: PipelineConfig,
    rois: NeedleRois | None = None,
    clock: Clock | None = None,
    mapper: Mapper = map,
    crops: tuple[TimedCrop, TimedCrop] | None = None,
) -> SegmentedPair:
    """Step 1 of :func:`measure_needle`: locate (without ``rois``) and segment the needle in
    both images (side by side if ``mapper`` runs in parallel), stray pieces dropped.

    ``crops``: both images' :func:`segment_crop_timed` at ``rois``, if already done (e.g.
    beside the previous measurement); the "segment" stage then counts the longer of the two
    (they ran side by side) and the stray-piece filter.
    """
    K = rig.intrinsics
    for name, img in (("left", left), ("right", right)):
        if img.shape != (K.height, K.width, 3) or img.dtype != np.uint8:
            raise ValueError(f"{name} image must be ({K.height}, {K.width}, 3) uint8, got {img.shape} {img.dtype}")
    sw = _Stopwatch(clock)
    if crops is not None:
        if rois is None:
            raise ValueError("crops segmented ahead need the regions of interest they were cut at")
        if clock is not None:
            sw.ms["segment"] = max(crops[0].ms, crops[1].ms)
    else:
        if rois is None:
            rois = locate_needle(left, right, segmenter, cfg, rig.baseline_m, mapper)
            sw.lap("locate")
            if rois is None:
                return SegmentedPair("no needle in view", sw.ms)
            jobs = ((left, rois.left, True), (right, rois.right, True))
        else:
            jobs = ((left, rois.left, False), (right, rois.right, False))
        crops = tuple(mapper(lambda job: _segment_job(*job, segmenter, cfg, clock), jobs))
    (box_l, (lmask, lthread, lgripper)), (box_r, (rmask, _, _)) = crops[0].result, crops[1].result
    rois = NeedleRois(box_l, box_r)
    if not lmask.any() or not rmask.any():
        sw.lap("segment")
        return SegmentedPair("the segmentation found no needle", sw.ms)
    if cfg.radius_m is not None:
        anchor_l, anchor_r = largest_component(lmask), largest_component(rmask)
        # the disparity of the largest pieces; the needle's diameter in pixels is 2 r d / b
        d = (np.nonzero(anchor_l)[1].mean() + rois.left[0]) - (np.nonzero(anchor_r)[1].mean() + rois.right[0])
        if d > 0:
            reach = _PIECE_REACH * cfg.radius_m * d / rig.baseline_m + _PIECE_SLACK_PX
            # (a mask in one piece is its own largest piece: nothing to drop)
            if np.count_nonzero(anchor_l) < np.count_nonzero(lmask):
                lmask = near_pieces(lmask, anchor_l, reach)
            if np.count_nonzero(anchor_r) < np.count_nonzero(rmask):
                rmask = near_pieces(rmask, anchor_r, reach)
    shape = left.shape[:2]
    next_rois = NeedleRois(_box_in_image(lmask, rois.left, cfg.roi_margin_px, shape),
                           _box_in_image(rmask, rois.right, cfg.roi_margin_px, shape))
    sw.lap("segment")
    return SegmentedPair("", sw.ms, rois, next_rois, (lmask, lthread, lgripper), rmask)


def measure_needle(
    left: Image,
    right: Image,
    rig: StereoRig,
    segmenter: Segmenter,
    cfg: PipelineConfig,
    rng: np.random.Generator,
    rois: NeedleRois | None = None,
    clock: Clock | None = None,
    backend_factory: DisparityFactory | None = None,
    mapper: Mapper = map,
    segmented: SegmentedPair | None = None,
    prior: tuple[Array, Array] | None = None,
    held: HeldEnd | None = None,
) -> Measurement:
    """One measurement: stereo pair in, labelled circle (or the reason for none) out.

    ``backend_factory`` builds the disparity backend (default :func:`needle_sgbm_factory`);
    ``mapper`` (like ``map``) segments the two images, side by side if it runs in parallel.
    ``segmented``: this pair's :func:`segment_pair` with these ``rois``, if already done.
    ``prior``: (centre, normal) of the previous measurement's circle of this stationary
    needle, the first start where the refinement would search (``refine_on_skeletons``).
    ``held``: where one end is known to be held (:class:`HeldEnd`), if it is: only that end
    is put back when both look hidden behind a jaw (:func:`complete_arc`).
    """
    K = rig.intrinsics
    if segmented is None:
        segmented = segment_pair(left, right, rig, segmenter, cfg, rois, clock, mapper)
    if segmented.reason:
        return Measurement(None, segmented.reason, segmented.next_rois, dict(segmented.timings_ms))
    sw = _Stopwatch(clock)
    sw.ms.update(segmented.timings_ms)
    rois, next_rois, rmask = segmented.rois, segmented.next_rois, segmented.right_needle
    lmask, lthread, lgripper = segmented.left
    search = disparity_search(lmask, rois.left, rmask, rois.right)
    if search is None:
        return Measurement(None, "the needle masks of the two images do not overlap", next_rois, sw.ms)
    fill = ((lmask, rois.left), (rmask, rois.right)) if cfg.flood_fill else None
    backend = search_backend(backend_factory or needle_sgbm_factory(cfg.sgbm_block), rig, search)
    disp = _disparity_near_mask(left, right, rois.left, next_rois.left, search, backend, fill, cfg.sgbm_block)
    sw.lap("stereo")
    sample = skeletonize_mask(lmask) if cfg.skeleton else lmask
    P = needle_points(disp, sample, rois.left, rig)
    sw.lap("skeleton")
    if len(P) < _MIN_POINTS:
        reason = f"too few needle points with valid disparity ({len(P)})"
        return Measurement(None, reason, next_rois, sw.ms)
    z = float(np.median(P[:, 2]))
    try:
        fit = fit_needle_circle(P, rng, cfg.radius_m, cfg.plane_threshold_m, cfg.ransac_iterations)
    except ValueError as exc:
        return Measurement(None, f"circle fit failed: {exc}", next_rois, sw.ms)
    sw.lap("circle_fit")
    if cfg.stereo_refine and cfg.radius_m is not None:
        uv_l = centreline(sample if cfg.skeleton else skeletonize_mask(lmask), lmask) + rois.left[:2]
        uv_r = centreline(skeletonize_mask(rmask), rmask) + rois.right[:2]
        if min(len(uv_l), len(uv_r)) < _MIN_SEEN_SHARE * max(len(uv_l), len(uv_r)):
            # One view is blocked: the other image alone does not fix the depth.
            blocked = "left" if len(uv_l) < len(uv_r) else "right"
            reason = f"the needle is mostly hidden in the {blocked} image"
            return Measurement(None, reason, next_rois, sw.ms)
        sk = refine_on_skeletons(fit.center, fit.normal, fit.radius_m, uv_l, uv_r, K, rig.baseline_m,
                                 cfg.restart_misfit_px, arc_rad=cfg.arc_rad, prior=prior)
        sw.lap("stereo_refine")
        if sk.misfit_px > cfg.max_misfit_px:
            reason = f"the fitted circle misses the needle's skeletons by {sk.misfit_px:.1f} px"
            return Measurement(None, reason, next_rois, sw.ms)
        c, n, angles = sk.center, sk.normal, sk.angles
        if cfg.complete_arc:
            angles = within_arc(angles, cfg.arc_rad + ARC_TOLERANCE_RAD)
        fit = circle_from_angles(c, n, fit.radius_m, angles, fit.n_points, fit.n_inliers, fit.rms_m)
    origin = rois.left[:2]
    if cfg.complete_arc:
        seen = (fit.end_a, fit.end_b)
        fit = complete_arc(fit, cfg.arc_rad, lgripper, K, _JAW_RADIUS_M * K.fx / z, origin,
                           held_point=None if held is None else held.point_left)
    else:
        seen = None
    far = None if cfg.radius_m is None else cfg.radius_m * K.fx / z
    circle = label_tip_and_swage(fit, lthread, K, _THREAD_RADIUS_M * K.fx / z, origin, far,
                                 lgripper, seen)
    sw.lap("endpoints")
    return Measurement(circle, "", next_rois, sw.ms, (lmask, rois.left), (rmask, rois.right))


def _disparity_near_mask(
    left: Image, right: Image, box: Box, near: Box | None, search: tuple[int, int],
    backend: DisparityBackend, fill: tuple[CropMask, CropMask] | None, context_px: int,
) -> NDArray[np.float32]:
    """:func:`roi_disparity` of ``box``, matched only on its part inside ``near`` (the
    needle's own box, NaN elsewhere): a crop grown to find the whole needle is mostly
    background, which the matcher need not see."""
    if near is None:
        return roi_disparity(left, right, box, search, backend, fill, context_px)
    inner = (max(box[0], near[0]), max(box[1], near[1]), min(box[2], near[2]), min(box[3], near[3]))
    if inner == box:
        return roi_disparity(left, right, box, search, backend, fill, context_px)
    out = np.full((box[3] - box[1], box[2] - box[0]), np.nan, np.float32)
    out[inner[1] - box[1] : inner[3] - box[1], inner[0] - box[0] : inner[2] - box[0]] = roi_disparity(
        left, right, inner, search, backend, fill, context_px)
    return out


def _box_in_image(mask: NDArray[np.bool_], box: Box, margin: int, shape: tuple[int, int]) -> Box | None:
    """:func:`bounding_box` (in the image) of a mask that fills ``box``, found on the box."""
    b = bounding_box(mask, 0, mask.shape)
    if b is None:
        return None
    h, w = shape
    return (max(b[0] + box[0] - margin, 0), max(b[1] + box[1] - margin, 0),
            min(b[2] + box[0] + margin, w), min(b[3] + box[1] + margin, h))


# ----------------------------------------------------------------------------- full estimate
def _pose_from_state(x: Array, P: Array, n: int, confidence: float, quality: Quality, note: str) -> NeedlePose:
    return NeedlePose(center=x[:3], normal=x[N], radius_m=float(x[RADIUS]), tip=x[L], swage=x[R],
                      covariance=P, n_measurements=n, confidence=float(np.clip(confidence, 0, 1)),
                      quality=quality, note=note)


def single_measurement_pose(circle: CircleMeasurement) -> NeedlePose:
    """A pose from one measurement; its covariance is nominal (one fit has no spread)."""
    conf = abs(circle.swage_evidence)
    quality = Quality.GOOD if conf >= 0.5 else Quality.WEAK
    note = "one measurement, nominal covariance"
    if conf < 0.5:
        note += "; the thread did not clearly mark the swage end"
    return _pose_from_state(circle.state, np.diag(_SINGLE_STD.min_std**2), 1, conf, quality, note)


def refine_pose_tip(
    pose: NeedlePose, left: Image, right: Image, m: Measurement, rig: StereoRig, cfg: PipelineConfig,
    backend_factory: DisparityFactory | None = None,
) -> tuple[NeedlePose, bool]:
    """The paper's tip refinement on the last pair: 200x200 disparity crop, ray vs circle.

    With ``cfg.tip_fusion`` the refined tip is one more measurement of the state's tip,
    with its own noise (``tip_pixel_sigma_px`` in the image), fused by a Kalman update on
    the tip block; without, it replaces the EKF tip as in the paper. (On the simulator the
    skeleton-based EKF tip is already better than a tip pixel from disparity, so replacing
    it loses accuracy: see the bench's ``stitch2-replace-tip``.)
    """
    K = rig.intrinsics
    uv = K.project(pose.tip[None])[0]
    if not np.all(np.isfinite(uv)) or m.left_mask is None or m.right_mask is None:
        return pose, False
    win = tip_crop_window(uv, (K.height, K.width), CROP_PX)
    fb = K.fx * rig.baseline_m
    z = pose.tip[2]
    d_lo = int(np.floor(fb / (z + _TIP_DEPTH_RANGE_M[1])))
    d_hi = int(np.ceil(fb / max(z + _TIP_DEPTH_RANGE_M[0], 1e-3)))
    search = (max(d_lo, 0), max(16, int(np.ceil((d_hi - d_lo) / 16.0)) * 16))
    backend = search_backend(backend_factory or needle_sgbm_factory(cfg.tip_sgbm_block), rig, search)
    # the crop masks fill the window where they reach into it (the needle lies inside its
    # crop: segment_whole_needle grew it until the mask left its edges)
    crop = roi_disparity(left, right, win, search, backend, (m.left_mask, m.right_mask), cfg.tip_sgbm_block)
    tip = refine_tip(crop, win[:2], K, pose.center, pose.normal, pose.radius_m, pose.tip)
    if tip is None:
        return pose, False
    if not cfg.tip_fusion:
        return dataclasses.replace(pose, tip=tip), True
    P = pose.covariance.copy()
    R_tip = np.eye(3) * (cfg.tip_pixel_sigma_px * z / K.fx) ** 2
    gain = P[L, L] @ np.linalg.inv(P[L, L] + R_tip)
    fused = pose.tip + gain @ (tip - pose.tip)
    q = fused - pose.center
    q -= (q @ pose.normal) * pose.normal  # back onto the circle the tip lies on
    fused = pose.center + pose.radius_m * q / max(np.linalg.norm(q), 1e-12)
    P[L, L] = (np.eye(3) - gain) @ P[L, L]
    return dataclasses.replace(pose, tip=fused, covariance=0.5 * (P + P.T)), True


class EstimateCancelled(Exception):
    """An estimate stopped before its next measurement because ``cancelled()`` said so."""


class NeedleEstimator:
    """One estimate fed a stereo pair at a time, so each measurement runs as its frame arrives.

    ``add`` measures a pair (the regions of interest, and the circle as the refinement's first
    start, carried over from the last measurement if it found the needle), ``finish`` runs
    the EKF and the tip refinement: fed at camera rate, the estimate is ready about one
    measurement after the last frame. :attr:`remaining` says how many more pairs it wants:
    ``n_measurements`` first, then one at a time (up to ``measurement_limit``) while the
    filter has fewer than ``n_update`` measurements within its gate, as the paper's "10-15
    measurements depending on the state confidence". :func:`estimate_needle`
    is the same on a list of pairs. ``held``: the end a jaw is known to hold (from the
    robot's own grasp), evidence added to each measurement's thread cue
    (``core.needle.endpoints.with_held_end``), and the one end put back where both look
    hidden (``complete_arc``). ``mapper`` (like the builtin ``map``, e.g. a thread pool's
    ``map`` given by the caller) segments the two images of a pair side by side; core starts
    no threads itself.
    """

    def __init__(
        self,
        rig: StereoRig,
        segmenter: Segmenter,
        cfg: PipelineConfig,
        rng: np.random.Generator,
        clock: Clock | None = None,
        backend_factory: DisparityFactory | None = None,
        mapper: Mapper = map,
        held: HeldEnd | None = None,
    ) -> None:
        self.rig, self.segmenter, self.cfg, self.rng = rig, segmenter, cfg, rng
        self.clock, self.backend_factory, self.mapper, self.held = clock, backend_factory, mapper, held
        self.measurements: list[Measurement] = []
        self._rois: NeedleRois | None = None
        self._prior: tuple[Array, Array] | None = None
        self._last_good: tuple[Image, Image, Measurement] | None = None
        self._measuring_ms = 0.0
        self._settled = False  # the filter has its n_update measurements within the gate
        self._filtered: tuple[int, EkfEstimate, float] | None = None  # (good measurements, EKF, ms)

    @property
    def remaining(self) -> int:
        """Pairs still to add before :meth:`finish` (0: it may finish)."""
        cfg, k = self.cfg, len(self.measurements)
        if k < cfg.n_measurements:
            return cfg.n_measurements - k
        if k >= cfg.measurement_limit or self._settled:
            return 0
        good = [m for m in self.measurements if m.circle is not None]
        if not good:
            return 0  # no needle in any pair: more pairs of the same scene will not find it
        self._settled = self._filter(good).n_updates >= cfg.n_update
        return 0 if self._settled else 1

    def _filter(self, good: list[Measurement]) -> EkfEstimate:
        """The EKF over the measurements that found the needle, run once per set of them
        (:attr:`remaining` asks before each pair and :meth:`add` again, :meth:`finish` at the
        end; measurements are only appended, so their count names the set)."""
        if self._filtered is None or self._filtered[0] != len(good):
            sw = _Stopwatch(self.clock)
            est = ekf_needle_estimate(np.stack([m.circle.state for m in good]),
                                      np.array([m.circle.swage_evidence for m in good]), self.cfg.ekf_config)
            sw.lap("ekf")
            self._filtered = (len(good), est, sw.ms.get("ekf", 0.0))
        return self._filtered[1]

    @property
    def rois(self) -> NeedleRois | None:
        """Where the next pair is segmented (None: the needle is located first)."""
        return self._rois

    def add(self, left: Image, right: Image, segmented: SegmentedPair | None = None) -> Measurement:
        """Measure the next pair; raises ValueError once every pair is in. ``segmented``: the
        pair's :func:`segment_pair` at :attr:`rois`, if already done (e.g. ahead, in parallel)."""
        if self.remaining <= 0:
            raise ValueError(f"configuration {self.cfg.name} wants no more stereo pairs "
                             f"(it took {len(self.measurements)})")
        sw = _Stopwatch(self.clock)
        m = measure_needle(left, right, self.rig, self.segmenter, self.cfg, self.rng, self._rois, self.clock,
                           self.backend_factory, self.mapper, segmented, self._prior, self.held)
        sw.lap("measurements")
        self._measuring_ms += sw.ms.get("measurements", 0.0)
        self._rois = m.rois if m.circle is not None else None
        self._prior = (m.circle.center, m.circle.normal) if m.circle is not None else None
        if m.circle is not None and self.held is not None:
            m = dataclasses.replace(m, circle=with_held_end(m.circle, self.held))
        self.measurements.append(m)
        if m.circle is not None:
            self._last_good = (left, right, m)
        return m

    def finish(self) -> Estimate:
        """The estimate from the pairs added (all of them: raises ValueError if any is missing).

        Never returns a NaN pose: no usable measurement gives :class:`NeedleNotFound` with the
        commonest reason; all EKF updates gated out gives the initial average, marked weak.
        """
        cfg, need = self.cfg, self.cfg.n_measurements
        if len(self.measurements) < need:
            raise ValueError(f"configuration {cfg.name} needs {need} stereo pairs, got {len(self.measurements)}")
        measurements, taken = self.measurements, len(self.measurements)
        sw = _Stopwatch(self.clock)
        if self.clock is not None:
            sw.ms["measurements"] = self._measuring_ms
        good = [m for m in measurements if m.circle is not None]
        if not good:
            reason = Counter(m.reason for m in measurements).most_common(1)[0][0]
            return Estimate(NeedleNotFound(reason, taken), tuple(measurements), sw.ms)
        if not cfg.ekf:
            pose = single_measurement_pose(good[0].circle)
        else:
            est = self._filter(good)
            sw.lap("ekf")
            if self.clock is not None:
                sw.ms["ekf"] = self._filtered[2]  # the filter's own time, wherever it ran
            attempted = min(len(good), cfg.n_init) + est.n_updates + est.n_gated_out
            used = est.n_init_used + est.n_updates
            confidence = (used / max(attempted, 1)) * max(est.tip_agreement, 0.0)
            notes = []
            if est.n_updates == 0 and est.n_gated_out > 0:
                notes.append("every update measurement was gated out; the initial average is used")
            if len(good) < taken:
                notes.append(f"{taken - len(good)} of {taken} measurements found no needle")
            if est.tip_agreement < 0.3:
                notes.append("the thread did not clearly mark the swage end")
            quality = Quality.WEAK if notes or est.n_updates == 0 else Quality.GOOD
            pose = _pose_from_state(est.x, est.P, used, confidence, quality, "; ".join(notes))
        if cfg.refine_tip and self._last_good is not None:
            pose, refined = refine_pose_tip(pose, *self._last_good, self.rig, cfg, self.backend_factory)
            sw.lap("tip_refinement")
            if not refined:
                note = "; ".join(filter(None, [pose.note, "tip refinement found no tip; EKF tip kept"]))
                pose = dataclasses.replace(pose, note=note)
        return Estimate(pose, tuple(measurements), sw.ms)


def estimate_needle(
    frames: Sequence[tuple[Image, Image]],
    rig: StereoRig,
    segmenter: Segmenter,
    cfg: PipelineConfig,
    rng: np.random.Generator,
    clock: Clock | None = None,
    backend_factory: DisparityFactory | None = None,
    cancelled: Callable[[], bool] | None = None,
    mapper: Mapper = map,
    held: HeldEnd | None = None,
    more: Callable[[int], Sequence[tuple[Image, Image]]] | None = None,
) -> Estimate:
    """A full estimate from stereo pairs of a stationary needle: ``cfg.n_measurements`` of
    them, and more (up to ``cfg.measurement_limit``) while the filter wants them
    (:attr:`NeedleEstimator.remaining`): from ``frames`` while it has them, then from
    ``more(k)`` (``k`` fresh pairs of the same scene; None: the estimate ends with the pairs
    given).

    ``backend_factory`` builds every disparity backend of the estimate (the measurements'
    and the tip refinement's); by default SGBM tuned for needle crops
    (:func:`needle_sgbm_factory`). ``cancelled`` is asked before each measurement and before the
    tip refinement (``finish``); when it returns True the estimate stops with :class:`EstimateCancelled` (a pause need not wait
    for the whole estimate). A parallel ``mapper`` (see :class:`NeedleEstimator`) also
    segments the next pair while the current one is measured: the same estimate, sooner.
    ``held``: the end a jaw is known to hold (see :class:`NeedleEstimator`).

    Never returns a NaN pose: no usable measurement gives :class:`NeedleNotFound` with the
    commonest reason; all EKF updates gated out gives the initial average, marked weak.
    """
    need = cfg.n_measurements
    if len(frames) < need:
        raise ValueError(f"configuration {cfg.name} needs {need} stereo pairs, got {len(frames)}")
    est = NeedleEstimator(rig, segmenter, cfg, rng, clock, backend_factory, mapper, held)
    frames = list(frames)
    ahead: tuple[NeedleRois, SegmentedPair] | None = None
    k = 0
    while est.remaining > 0:
        if k == len(frames):  # the filter wants another pair
            extra = list(more(1)) if more is not None else []
            if not extra:
                break
            frames.extend(extra)
        if cancelled is not None and cancelled():
            raise EstimateCancelled(f"needle estimate cancelled after {k} of {max(need, k)} measurements")
        left, right = frames[k]
        k += 1
        if mapper is map or k > need:  # (a pair beyond the first ones is measured on its own)
            est.add(left, right)
            continue
        # In parallel: this measurement's geometry beside the next pair's two U-Net crops, at
        # the regions this one found (the next measurement's, unless this one then finds no
        # needle: that pair is then segmented again where it is located). Three jobs on the
        # caller's workers: whichever finishes first takes the third.
        here = ahead[1] if ahead is not None and est.rois is not None and ahead[0] == est.rois else None
        here = here or segment_pair(left, right, rig, segmenter, cfg, est.rois, clock, mapper)
        nxt = here.next_rois if k < need and not here.reason else None
        if nxt is None or nxt.left is None or nxt.right is None:
            est.add(left, right, here)
            ahead = None
            continue
        left_next, right_next = frames[k]
        jobs = (lambda: est.add(left, right, here),
                lambda: segment_crop_timed(left_next, nxt.left, segmenter, cfg, clock),
                lambda: segment_crop_timed(right_next, nxt.right, segmenter, cfg, clock))
        _, crop_l, crop_r = mapper(_run, jobs)
        ahead = (nxt, segment_pair(left_next, right_next, rig, segmenter, cfg, nxt, clock, crops=(crop_l, crop_r)))
    if cancelled is not None and cancelled():  # the tip refinement is a stereo pass of its own
        raise EstimateCancelled(f"needle estimate cancelled after its {k} measurements, before the tip refinement")
    return est.finish()


def _run(job: Callable[[], Any]) -> Any:
    return job()
