"""3D suture alignment (the paper's Phase A): stereo pointclouds -> a :class:`SuturePlan`.

The steps follow STITCH 2.0, Methods, "3D Suture Alignment", one function each:

1. RANSAC planes of the wound top surface and of the phantom pad (:func:`fit_surface_plane`).
2. Wound height H = distance between the two planes (:func:`wound_height`).
3. The wound-centre points projected onto the top plane and a centre line fitted by RANSAC
   (:func:`fit_centreline`); its ends give the wound length L.
4. n suture positions evenly spaced along it with the margin of ``core.suture_rule``
   (:func:`suture_positions`).
5. The width direction = top-surface normal x centre line; its magnitude W from the extent of
   the wound-surface points projected onto it (:func:`wound_width`).
6. Insertion / extraction = position -/+ W/2 along the width direction and H/2 down
   (:func:`insertion_extraction_points`): mid-height on the wound boundary. The insertion side
   is the image-left (-x camera) wall, as in the simulator's ground truth.
7. The per-suture thread length d and cinch distances D_i (``core.suture_rule``).

Beyond the paper's description, three things make it hold up on real stereo: the wound's
ends are checked against what the camera sees past them (a plan is refused rather than cut
short when an instrument hides an end), W is read per slice along the wound with each edge
taken from the view in which stereo matching does not widen it, and the stereo itself runs
coarse-to-fine (the wound located at half size, full resolution only around it).

The RANSAC fits are ``core.fitting``'s seeded numpy RANSAC, not Open3D's ``segment_plane``
(which the issue names): a plan must be reproducible bit for bit from its seed (the plan hash
is what the operator approves), Open3D's multi-threaded RANSAC does not promise that, and
importing Open3D alone costs ~1.4 s of the planning budget. Open3D does the display
downsampling (``core.stereo.voxel_downsample``).

Everything is in the left camera frame (OpenCV axes), metres. :func:`plan_from_images` runs
the whole chain from a rectified stereo pair; :func:`align` runs the geometry alone on three
segmented pointclouds (what the tests drive with synthetic clouds).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from core.camera import StereoRig
from core.fitting import LineFit, PlaneFit, fit_line_ransac, fit_plane_ransac
from core.geometry import Array, normalize
from core.segmentation import GeometricWoundSegmenter, WoundMasks, WoundNotElongatedError, WoundSegmenter
from core.stereo import (
    DisparityBackend,
    DisparityFactory,
    Roi,
    SgbmBackend,
    cropped_rig,
    points_from_disparity,
    resize_image,
    right_view_disparity,
    scaled_rig,
    to_gray,
)
from core.suture_plan import PlanDiagnostics, PlaneEstimate, SuturePlan
from core.suture_rule import (
    cinch_distance,
    suture_offsets,
    suture_spacing,
    thread_length_per_suture,
)

# Visibility of (N, 3) left-frame points: what the camera sees along the ray to each point.
NEARER, AT, BEYOND, UNKNOWN = 1, 2, -1, 0  # something in front / a surface at it / past it / no depth
Visibility = Callable[[Array], np.ndarray]


class AlignmentError(ValueError):
    """The images or clouds do not support a plan; the message names the problem."""


class PlanCancelled(Exception):
    """Planning stopped between its stages because ``cancelled()`` said so (a hold need not
    wait for the whole plan)."""


Cancelled = Callable[[], bool] | None


def _stop_if(cancelled: Cancelled, before: str) -> None:
    if cancelled is not None and cancelled():
        raise PlanCancelled(f"planning cancelled before {before}")


@dataclass(frozen=True)
class AlignmentConfig:
    """Tuning of the alignment; defaults suit a 250-450 mm working distance."""

    top_threshold_m: float = 0.0008  # RANSAC inlier band of the wound top plane
    pad_threshold_m: float = 0.0015  # ... of the pad plane (seen farther and more obliquely)
    line_threshold_m: float = 0.0008  # ... of the centre line, in the top plane
    # At >= 50 % inliers a 3-point sample misses 150 times with p < 1e-8; with more inliers
    # the fit stops earlier at the same p (adaptive RANSAC, see core.fitting).
    iterations: int = 150
    max_fit_points: int = 20000  # seeded random subsample above this (keeps RANSAC ~50 ms)
    # W is read off the (q, 1-q) quantiles of the surface points across the wound and
    # rescaled by 1 / (1 - 2q): the top face projects to a near-uniform distribution over
    # [-W/2, W/2], for which that estimate is unbiased, while a few stray points beyond the
    # edges (stereo "fattening" at the ridge's depth edge, segmentation leaks) cannot move it
    # the way they would move a max - min extent.
    width_quantile: float = 0.02
    width_slice_m: float = 0.005  # W is the median over slices this long (see wound_width)
    # Centre-line ends: the first and last point of the longest run without a gap larger
    # than this along the line (isolated stray points beyond the ends are ignored), where a
    # gap is bridged unless the camera sees past the line there: a needle or instrument
    # crossing the wound hides it, and the wound continues under it.
    end_gap_m: float = 0.002
    depth_margin_m: float = 0.0015  # "nearer" / "beyond" a point means by more than this
    end_trim_m: float = 0.0005  # each end is read 0.5 mm inside the run (see _robust_end)
    min_points: int = 50  # per segmented cloud
    min_spacing_m: float = 0.003  # closer sutures than this cannot be placed distinctly
    max_plane_angle_rad: float = float(np.deg2rad(15.0))  # top vs pad: the wound is flat


@dataclass(frozen=True, eq=False)
class Centreline:
    """The fitted wound centre line on the top plane: start/end (3,), unit direction."""

    start: Array
    end: Array
    direction: Array
    fit: LineFit

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.end - self.start))


# --- The paper's steps ---------------------------------------------------------------------


def fit_surface_plane(
    points: Array, threshold_m: float, cfg: AlignmentConfig, rng: np.random.Generator, what: str
) -> PlaneFit:
    """RANSAC plane of a segmented cloud, normal towards the camera (the left frame's origin)."""
    if len(points) < cfg.min_points:
        raise AlignmentError(f"too few {what} points with depth ({len(points)}) to fit its plane")
    sample = _subsample(points, cfg.max_fit_points, rng)
    try:
        fit = fit_plane_ransac(sample, threshold_m, cfg.iterations, rng)
    except ValueError as exc:
        raise AlignmentError(f"cannot fit the {what} plane: {exc}") from exc
    if len(fit.inliers) < cfg.min_points:
        raise AlignmentError(f"the {what} is not planar: only {len(fit.inliers)} RANSAC inliers")
    return fit.facing(np.zeros(3))


def wound_height(top: PlaneFit, pad: PlaneFit) -> float:
    """H: the distance of the top plane (at its inlier centroid) above the pad plane."""
    return float(pad.signed_distance(top.point[None])[0])


def fit_centreline(
    centre_points: Array,
    top: PlaneFit,
    cfg: AlignmentConfig,
    rng: np.random.Generator,
    visibility: Visibility | None = None,
    surface_points: Array | None = None,
) -> Centreline:
    """Project the wound-centre points onto the top plane and fit a line by RANSAC.

    The direction is oriented from the near end to the far end of the wound (away from the
    camera and up the image), the order in which sutures are numbered. The ends are where
    the wound stops along the line: the extent of the centre-line inliers together with the
    top-surface points (``surface_points``; the thin cut is hidden by a crossing needle far
    more easily than the whole top face is).
    """
    if len(centre_points) < cfg.min_points:
        raise AlignmentError(
            f"too few wound-centre points with depth ({len(centre_points)}) to fit the centre line"
        )
    projected = top.project(_subsample(centre_points, cfg.max_fit_points, rng))
    try:
        fit = fit_line_ransac(projected, cfg.line_threshold_m, cfg.iterations, rng)
    except ValueError as exc:
        raise AlignmentError(f"cannot fit the wound centre line: {exc}") from exc
    # Keep the line in the top plane exactly (the projected points are; the fit is to ~1e-16).
    direction = normalize(fit.direction - (fit.direction @ top.normal) * top.normal)
    if direction @ np.array([0.0, -1.0, 1.0]) < 0:
        direction = -direction
    fit = LineFit(top.project(fit.point[None])[0], direction, fit.inliers, fit.rms)
    t = fit.parameters(projected[fit.inliers])
    if surface_points is not None:
        on_top = surface_points[np.abs(top.signed_distance(surface_points)) <= cfg.top_threshold_m]
        t = np.concatenate([t, fit.parameters(top.project(on_top))])
    t = np.sort(t)
    t0, t1 = _longest_run(t, _gaps_to_keep(t, fit, cfg, visibility))
    run = t[(t >= t0) & (t <= t1)]
    t0, t1 = _robust_end(run, cfg.end_trim_m), -_robust_end(-run[::-1], cfg.end_trim_m)
    if visibility is not None:
        for name, t_end, sign in (("near", t0, -1.0), ("far", t1, 1.0)):
            _check_end_visible(fit, t_end, sign, cfg, visibility, name)
    return Centreline(fit.at(t0)[0], fit.at(t1)[0], direction, fit)


def _check_end_visible(
    line: LineFit, t_end: float, sign: float, cfg: AlignmentConfig, visibility: Visibility, name: str
) -> None:
    """Refuse a plan whose wound end is not seen to be one: 1-4 mm past a real end the camera
    sees past the line (the pad or the end wall behind it); past an instrument hiding the
    wound it sees the instrument, and where the segmentation stopped short, more wound."""
    steps = t_end + sign * np.arange(0.001, 0.0041, 0.0005)
    vis = visibility(line.at(steps))
    if np.count_nonzero(vis == BEYOND) > len(vis) // 2:
        return
    if np.count_nonzero(vis == AT) > len(vis) // 2:
        raise AlignmentError(
            f"the wound seems to continue past its {name} end (part of it was not segmented); "
            "check the view and the lighting"
        )
    why = "hidden behind something nearer the camera" if np.any(vis == NEARER) else "outside the image or without depth"
    raise AlignmentError(
        f"the {name} end of the wound is not visible ({why}); clear the view of the whole "
        "wound before planning"
    )


def _gaps_to_keep(
    t: Array, line: LineFit, cfg: AlignmentConfig, visibility: Visibility | None
) -> Array:
    """Indices i of the real breaks t[i] -> t[i+1]: wider than ``end_gap_m`` and not hidden."""
    gaps = np.flatnonzero(np.diff(t) > cfg.end_gap_m)
    if visibility is None:
        return gaps
    keep = []
    for i in gaps:
        samples = line.at(np.arange(t[i] + 0.25 * cfg.end_gap_m, t[i + 1], 0.25 * cfg.end_gap_m))
        # A real break shows what lies beyond the wound; under an occluder the camera sees
        # the occluder, or (on an untextured instrument) nothing it can match.
        if np.count_nonzero(visibility(samples) == BEYOND) > len(samples) // 2:
            keep.append(i)
    return np.asarray(keep, dtype=np.intp)


def suture_positions(centreline: Centreline, n: int, cfg: AlignmentConfig) -> tuple[Array, float]:
    """(n, 3) positions evenly spaced along the centre line (margin s/2 at each end), and s."""
    L = centreline.length
    s = suture_spacing(L, n)
    if s < cfg.min_spacing_m:
        raise AlignmentError(
            f"wound too short for {n} sutures: {L * 1000:.1f} mm gives {s * 1000:.1f} mm spacing, "
            f"below the {cfg.min_spacing_m * 1000:.1f} mm minimum"
        )
    offsets = suture_offsets(L, n)
    return centreline.start + offsets[:, None] * centreline.direction, s


def wound_width(
    surface_points: Array,
    top: PlaneFit,
    centreline: Centreline,
    cfg: AlignmentConfig,
    right_view_points: Array | None = None,
) -> tuple[Array, float, float]:
    """Width direction (top normal x centre line, towards image right), W, and the offset of
    the surface's middle from the centre line across the wound (a diagnostic).

    W is the extent of the top-surface points projected on that direction, read robustly:
    per slice of the wound (``width_slice_m`` along it) from quantiles (see
    ``AlignmentConfig.width_quantile``), and the median over the slices, so that junk beside
    a few mm of the wound (an instrument's matching artefacts at the wound's height, a
    thread) cannot move it. With ``right_view_points`` (the right camera's points, in the
    left frame) the image-left edge is read from them and the image-right edge from the
    left view's: in each view one edge borders a strip of pad that only that camera sees,
    which stereo matching paints with the wound's depth and so widens it (by ~0.5-0.8 mm at
    350 mm); the other edge is clean.
    """
    w_dir = normalize(np.cross(top.normal, centreline.direction))
    if w_dir[0] < 0:  # camera +x is image right: the extraction side
        w_dir = -w_dir
    q = cfg.width_quantile
    t_l, x_l = _along_across(surface_points, top, centreline, w_dir, cfg)
    if len(x_l) < cfg.min_points:
        raise AlignmentError(f"too few wound-surface points on the top plane ({len(x_l)})")
    t_r, x_r = (t_l, x_l) if right_view_points is None else _along_across(
        right_view_points, top, centreline, w_dir, cfg
    )
    n_slices = max(1, int(centreline.length // cfg.width_slice_m))
    edges = np.linspace(0.0, centreline.length, n_slices + 1)
    lo_s, hi_s = [], []
    for a, b in zip(edges[:-1], edges[1:]):
        xl, xr = x_l[(t_l >= a) & (t_l < b)], x_r[(t_r >= a) & (t_r < b)]
        if len(xl) >= cfg.min_points and len(xr) >= cfg.min_points:
            hi_s.append(np.quantile(xl, 1.0 - q))
            lo_s.append(np.quantile(xr, q))
    if not hi_s:
        raise AlignmentError("too few wound-surface points along the wound to measure its width")
    lo, hi = float(np.median(lo_s)), float(np.median(hi_s))
    W = (hi - lo) / (1.0 - 2.0 * q)
    return w_dir, W, (hi + lo) / 2.0


def _along_across(
    points: Array, top: PlaneFit, line: Centreline, w_dir: Array, cfg: AlignmentConfig
) -> tuple[Array, Array]:
    """Along- and across-wound coordinates of the points on the top plane, between the ends."""
    P = points[np.abs(top.signed_distance(points)) <= cfg.top_threshold_m]
    t = (P - line.start) @ line.direction
    keep = (t >= 0.0) & (t <= line.length)
    return t[keep], (P[keep] - line.fit.point) @ w_dir


def insertion_extraction_points(
    positions: Array, w_dir: Array, W: float, up: Array, H: float
) -> tuple[Array, Array]:
    """Insertion (-W/2, image-left wall) and extraction (+W/2) points, H/2 below the top."""
    down = -(H / 2.0) * up
    return positions - (W / 2.0) * w_dir + down, positions + (W / 2.0) * w_dir + down


# --- Putting it together --------------------------------------------------------------------


def align(
    surface: Array,
    phantom: Array,
    centre: Array,
    n: int,
    rng: np.random.Generator,
    cfg: AlignmentConfig = AlignmentConfig(),
    valid_depth_frac: float = 1.0,
    right_view_points: Array | None = None,
    visibility: Visibility | None = None,
) -> SuturePlan:
    """The suture plan from three segmented (N, 3) clouds in the left camera frame.

    Optional: ``right_view_points``, the right camera's points (left frame) for the clean
    image-left wound edge (see :func:`wound_width`), and ``visibility`` of points in the left
    view, to follow the centre line under an occluding instrument (see ``end_gap_m``).
    """
    if n < 1:
        raise AlignmentError(f"need at least one suture, got n = {n}")
    surface, phantom, centre = (_finite(c) for c in (surface, phantom, centre))
    top = fit_surface_plane(surface, cfg.top_threshold_m, cfg, rng, "wound surface")
    pad = fit_surface_plane(phantom, cfg.pad_threshold_m, cfg, rng, "phantom pad")
    angle = float(np.arccos(np.clip(top.normal @ pad.normal, -1.0, 1.0)))
    if angle > cfg.max_plane_angle_rad:
        raise AlignmentError(
            f"wound top and pad planes differ by {np.degrees(angle):.1f} deg; the method assumes "
            "a flat raised wound (check the segmentation)"
        )
    H = wound_height(top, pad)
    if H <= 0:
        raise AlignmentError(f"the wound top is not above the pad (height {H * 1000:.1f} mm)")
    line = fit_centreline(centre, top, cfg, rng, visibility, surface)
    positions, s = suture_positions(line, n, cfg)
    right = None if right_view_points is None else _finite(right_view_points)
    w_dir, W, _ = wound_width(surface, top, line, cfg, right)
    insertion, extraction = insertion_extraction_points(positions, w_dir, W, top.normal, H)
    d = thread_length_per_suture(s, W, H)
    diag = PlanDiagnostics(
        surface_points=len(surface),
        phantom_points=len(phantom),
        centre_points=len(centre),
        top_inliers=len(top.inliers),
        pad_inliers=len(pad.inliers),
        centre_inliers=len(line.fit.inliers),
        top_rms_m=top.rms,
        pad_rms_m=pad.rms,
        centre_rms_m=line.fit.rms,
        plane_angle_deg=float(np.degrees(angle)),
        valid_depth_frac=float(valid_depth_frac),
    )
    return SuturePlan(
        n=n,
        positions=positions,
        insertion=insertion,
        extraction=extraction,
        centreline=np.vstack([line.start, line.end]),
        direction=line.direction,
        width_direction=w_dir,
        top_plane=_estimate(top),
        pad_plane=_estimate(pad),
        width_m=W,
        height_m=H,
        length_m=line.length,
        spacing_m=s,
        thread_length_m=d,
        cinch_m=np.array([cinch_distance(n, i, d) for i in range(1, n + 1)]),
        diagnostics=diag,
    )


def plan_from_disparity(
    left_rgb: Array,
    disparity: Array,
    rig: StereoRig,
    segmenter: WoundSegmenter,
    n: int,
    rng: np.random.Generator,
    cfg: AlignmentConfig = AlignmentConfig(),
    disparity_right: Array | None = None,
    cancelled: Cancelled = None,
) -> SuturePlan:
    """Segment the wound on the left image + disparity and align the sutures.

    ``disparity_right`` (the right view's, see ``core.stereo.right_view_disparity``) is
    optional and sharpens the width (see :func:`wound_width`). ``cancelled`` is asked before
    the segmentation and before the alignment (:class:`PlanCancelled`).
    """
    disparity = np.asarray(disparity, dtype=np.float32)
    valid = np.isfinite(disparity) & (disparity > 0)
    frac = float(valid.mean()) if valid.size else 0.0
    if frac < 0.01:
        raise AlignmentError(
            f"no usable depth: only {frac:.1%} of the pixels have a valid disparity "
            "(NaN depth, a blank image or an uncalibrated pair?)"
        )
    _stop_if(cancelled, "the wound segmentation")
    masks = _segment(segmenter, left_rgb, disparity, rig, rng, n, cfg)
    _stop_if(cancelled, "the alignment")
    clouds = [points_from_disparity(disparity, rig, m) for m in (masks.surface, masks.phantom, masks.centre)]
    right = None
    if disparity_right is not None:
        right_mask = surface_in_right_view(masks.surface, disparity)
        right = points_from_disparity(np.asarray(disparity_right, dtype=np.float32), rig, right_mask, view="right")
    return align(
        *clouds, n=n, rng=rng, cfg=cfg, valid_depth_frac=frac, right_view_points=right,
        visibility=disparity_visibility(disparity, rig, cfg.depth_margin_m),
    )


def surface_in_right_view(surface: np.ndarray, disparity: Array, grow_px: int = 3) -> np.ndarray:
    """The wound surface's pixels in the right image: the left mask carried over by its
    disparity (u -> u - d) and grown a little, so that only the wound's own top (and not an
    instrument at the same height beside it) gives the right view's points."""
    ys, xs = np.nonzero(surface)
    d = disparity[ys, xs]
    ok = np.isfinite(d)
    xr = np.rint(xs[ok] - d[ok]).astype(int)
    inside = (xr >= 0) & (xr < surface.shape[1])
    out = np.zeros(surface.shape, np.uint8)
    out[ys[ok][inside], xr[inside]] = 1
    k = np.ones((2 * grow_px + 1, 2 * grow_px + 1), np.uint8)
    return cv2.dilate(out, k).astype(bool)


def disparity_visibility(disparity: Array, rig: StereoRig, margin_m: float) -> Visibility:
    """Visibility of left-frame points against the left view's measured depth."""
    K = rig.intrinsics
    Z_map = rig.depth_from_disparity(disparity)

    def visibility(points: Array) -> np.ndarray:
        P = np.atleast_2d(points)
        out = np.full(len(P), UNKNOWN, dtype=np.int8)
        uv = np.rint(K.project(P))
        ok = np.all(np.isfinite(uv), axis=1)
        ok[ok] = (uv[ok, 0] >= 0) & (uv[ok, 0] < K.width) & (uv[ok, 1] >= 0) & (uv[ok, 1] < K.height)
        idx = np.flatnonzero(ok)
        Z = Z_map[uv[idx, 1].astype(int), uv[idx, 0].astype(int)]
        known = np.isfinite(Z)
        dz = Z - P[idx, 2]
        out[idx[known & (dz < -margin_m)]] = NEARER
        out[idx[known & (np.abs(dz) <= margin_m)]] = AT
        out[idx[known & (dz > margin_m)]] = BEYOND
        return out

    return visibility


def plan_from_images(
    left_rgb: Array,
    right_rgb: Array,
    rig: StereoRig,
    backend: DisparityBackend,
    segmenter: WoundSegmenter,
    n: int,
    rng: np.random.Generator,
    cfg: AlignmentConfig = AlignmentConfig(),
    coarse_backend: DisparityBackend | None = None,
    cancelled: Cancelled = None,
) -> SuturePlan:
    """The full Phase A chain on a rectified stereo pair (uint8 RGB, the rig's image size).

    With ``coarse_backend`` (a backend for the half-size rig, ``core.stereo.scaled_rig``) the
    wound is first located on half-size images and full-resolution stereo runs only on a
    region around it: the same plan for a fraction of the matching cost (a wound the
    half-size pass does not find is looked for on the whole full-size pair). ``cancelled`` is
    asked between the stages (locating, stereo, segmentation, alignment); once it returns
    True planning stops with :class:`PlanCancelled`.
    """
    check_stereo_pair(left_rgb, right_rgb, rig)
    _stop_if(cancelled, "the stereo matching")
    if coarse_backend is None:
        return _plan_full_size(left_rgb, right_rgb, rig, backend, segmenter, n, rng, cfg, cancelled)
    try:
        roi_l, roi_r, (d_lo, d_hi) = locate_wound(left_rgb, right_rgb, rig, coarse_backend, segmenter, rng,
                                                  n=n, cfg=cfg)
    except AlignmentError as half:
        # At half size a far camera's depth steps (z^2 / (f b) per pixel of disparity) can be
        # coarser than the band that tells the wound's top from the pad: look for it on the
        # full-size pair before saying there is none.
        _stop_if(cancelled, "the full-resolution stereo matching")
        try:
            return _plan_full_size(left_rgb, right_rgb, rig, backend, segmenter, n, rng, cfg, cancelled)
        except AlignmentError as full:
            if str(full) == str(half):
                raise
            raise AlignmentError(f"{half}; at full resolution: {full}") from full
    _stop_if(cancelled, "the full-resolution stereo matching")
    backend = backend.narrowed(d_lo, d_hi)
    # Work on the crop holding both regions: the same rectified pair, with the principal
    # point moved, so every later step touches only the pixels around the wound.
    x0, y0 = min(roi_l[0], roi_r[0]), min(roi_l[1], roi_r[1])
    x1, y1 = max(roi_l[2], roi_r[2]), max(roi_l[3], roi_r[3])
    crop = cropped_rig(rig, (x0, y0, x1, y1))
    left_rgb_c = np.ascontiguousarray(left_rgb[y0:y1, x0:x1])
    left, right = to_gray(left_rgb_c), to_gray(np.ascontiguousarray(right_rgb[y0:y1, x0:x1]))
    shift = lambda r: (r[0] - x0, r[1] - y0, r[2] - x0, r[3] - y0)  # noqa: E731
    disparity = backend.compute(left, right, shift(roi_l))
    disparity_right = right_view_disparity(backend, left, right, shift(roi_r))
    return plan_from_disparity(left_rgb_c, disparity, crop, segmenter, n, rng, cfg, disparity_right, cancelled)


def _plan_full_size(left_rgb: Array, right_rgb: Array, rig: StereoRig, backend: DisparityBackend,
                    segmenter: WoundSegmenter, n: int, rng: np.random.Generator, cfg: AlignmentConfig,
                    cancelled: Cancelled) -> SuturePlan:
    """The chain with full-resolution stereo over the whole pair."""
    left, right = to_gray(left_rgb), to_gray(right_rgb)
    disparity = backend.compute(left, right)
    disparity_right = right_view_disparity(backend, left, right)
    return plan_from_disparity(left_rgb, disparity, rig, segmenter, n, rng, cfg, disparity_right, cancelled)


def locate_wound(
    left_rgb: Array,
    right_rgb: Array,
    rig: StereoRig,
    coarse_backend: DisparityBackend,
    segmenter: WoundSegmenter,
    rng: np.random.Generator,
    scale: float = 0.5,
    disparity_margin_px: float = 8.0,
    n: int | None = None,
    cfg: AlignmentConfig = AlignmentConfig(),
) -> tuple[Roi, Roi, tuple[float, float]]:
    """Regions of the left and right images (full resolution) that hold the wound and enough
    pad around it for the pad plane, and the span of (full-resolution) disparities in them,
    found on images resized by ``scale``. ``n`` (sutures) lets a too-short wound be named."""
    small = scaled_rig(rig, scale)
    L, R = resize_image(left_rgb, small), resize_image(right_rgb, small)
    disparity = coarse_backend.compute(to_gray(L), to_gray(R))
    masks = _segment(segmenter, L, disparity, small, rng, n, cfg)
    ys, xs = np.nonzero(masks.surface)
    K = rig.intrinsics
    x0, x1 = xs.min() / scale, (xs.max() + 1) / scale
    y0, y1 = ys.min() / scale, (ys.max() + 1) / scale
    # Pad on either side of the ridge: 1.5 ridge widths, at least 48 px; along it a third
    # of its length more (the coarse pass may lose a piece beyond a crossing needle).
    mx = max(48.0, 1.5 * (x1 - x0))
    my = max(48.0, (y1 - y0) / 3.0)
    roi_l = _int_roi(x0 - mx, y0 - my, x1 + mx, y1 + my, K.width, K.height)
    sx0, sy0, sx1, sy1 = (int(v * scale) for v in roi_l)
    d = disparity[sy0:sy1, sx0:sx1]
    d = d[np.isfinite(d)] / scale
    if len(d) == 0:
        raise AlignmentError("no usable depth around the wound")
    d_lo, d_hi = np.quantile(d, [0.005, 0.995])
    d_lo, d_hi = float(d_lo - disparity_margin_px), float(d_hi + disparity_margin_px)
    # The same region in the right image sits one disparity to the left.
    roi_r = _int_roi(roi_l[0] - d_hi, roi_l[1], roi_l[2] - d_lo, roi_l[3], K.width, K.height)
    return roi_l, roi_r, (d_lo, d_hi)


def _segment(
    segmenter: WoundSegmenter,
    left_rgb: Array,
    disparity: Array,
    rig: StereoRig,
    rng: np.random.Generator,
    n: int | None,
    cfg: AlignmentConfig,
) -> WoundMasks:
    """The segmenter's masks, its refusal as an :class:`AlignmentError`; a raised region
    that is no elongated wound is named against the length n sutures need."""
    try:
        return segmenter.segment(left_rgb, disparity, rig, rng)
    except WoundNotElongatedError as exc:
        if n is None:
            raise AlignmentError(f"no wound in view: {exc}") from exc
        need = n * cfg.min_spacing_m
        found = f"the raised region found is {exc.length_m * 1000:.1f} mm long ({exc.width_m * 1000:.1f} mm wide)"
        if exc.length_m < need:
            raise AlignmentError(
                f"wound too short for {n} sutures: {found}; {n} sutures at the "
                f"{cfg.min_spacing_m * 1000:.1f} mm minimum spacing need at least {need * 1000:.1f} mm"
            ) from exc
        raise AlignmentError(
            f"no linear wound in view: {found}, not elongated enough to be a wound "
            f"(n = {n} would need {need * 1000:.1f} mm)"
        ) from exc
    except ValueError as exc:
        raise AlignmentError(str(exc)) from exc


def _int_roi(x0: float, y0: float, x1: float, y1: float, w: int, h: int) -> Roi:
    return (max(0, int(x0)), max(0, int(y0)), min(w, int(np.ceil(x1))), min(h, int(np.ceil(y1))))


def check_stereo_pair(left: Array, right: Array, rig: StereoRig) -> None:
    """Raise :class:`AlignmentError` naming what is wrong with a stereo pair, if anything."""
    left, right = np.asarray(left), np.asarray(right)
    if left.shape != right.shape:
        raise AlignmentError(
            f"left and right images differ in size: {left.shape[1::-1]} vs {right.shape[1::-1]}"
        )
    K = rig.intrinsics
    if left.shape[:2] != (K.height, K.width):
        raise AlignmentError(
            f"images are {left.shape[1]}x{left.shape[0]} but the rig is calibrated for "
            f"{K.width}x{K.height}"
        )
    for name, img in (("left", left), ("right", right)):
        if img.dtype != np.uint8:
            raise AlignmentError(f"{name} image must be uint8, got {img.dtype}")
        sample = img[::4, ::4]  # a blank frame is blank everywhere: a sparse look suffices
        if float(sample.max()) < 8 or float(sample.std()) < 1.0:
            raise AlignmentError(f"{name} image is blank (black or uniform frame): no signal")


def _estimate(fit: PlaneFit) -> PlaneEstimate:
    return PlaneEstimate(
        tuple(float(v) for v in fit.point), tuple(float(v) for v in fit.normal), len(fit.inliers),
        fit.rms,
    )


def _finite(points: Array) -> Array:
    P = np.asarray(points, dtype=float).reshape(-1, 3)
    return P[np.all(np.isfinite(P), axis=1)]


def _subsample(points: Array, k: int, rng: np.random.Generator) -> Array:
    if len(points) <= k:
        return points
    return points[rng.choice(len(points), size=k, replace=False)]


def _robust_end(t_sorted: Array, trim: float, window: float = 0.004) -> float:
    """The start of a sorted run of line coordinates, insensitive to its outermost points.

    Depth noise scatters the last points a few tenths of a mm past a real end, so the
    minimum overshoots. With rho the points' density per metre near the end, the k-th point
    (k = rho * trim) lies k / rho past the end on average: step back from it by that much.
    """
    span = min(window, float(t_sorted[-1] - t_sorted[0]))
    n = int(np.searchsorted(t_sorted, t_sorted[0] + span, side="right"))
    if span <= 0 or n < 10:
        return float(t_sorted[0])
    rho = n / span
    k = int(round(rho * trim))
    if k < 1:
        return float(t_sorted[0])
    return float(t_sorted[k] - (k + 0.5) / rho)


def _longest_run(t_sorted: Array, breaks: Array) -> tuple[float, float]:
    """(first, last) of the longest run of sorted values between the given break indices."""
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [len(t_sorted) - 1]])
    k = int(np.argmax(t_sorted[ends] - t_sorted[starts]))
    return float(t_sorted[starts[k]]), float(t_sorted[ends[k]])


@dataclass(frozen=True)
class SuturePlanner:
    """The configured Phase A pipeline: disparity backends, segmenter and alignment tuning."""

    backend: DisparityBackend
    segmenter: WoundSegmenter
    coarse_backend: DisparityBackend | None = None
    cfg: AlignmentConfig = AlignmentConfig()

    @classmethod
    def default(
        cls, rig: StereoRig, z_min_m: float, z_max_m: float,
        backend_factory: DisparityFactory | None = None,
    ) -> "SuturePlanner":
        """Backends from ``backend_factory`` (default ``SgbmBackend.for_rig``) at full and half
        size searching depths z_min..z_max, the geometric segmenter."""
        backend_factory = backend_factory or SgbmBackend.for_rig
        return cls(
            backend=backend_factory(rig, z_min_m, z_max_m),
            segmenter=GeometricWoundSegmenter(),
            coarse_backend=backend_factory(scaled_rig(rig, 0.5), z_min_m, z_max_m),
        )

    def plan(
        self, left_rgb: Array, right_rgb: Array, rig: StereoRig, n: int, rng: np.random.Generator,
        cancelled: Cancelled = None,
    ) -> SuturePlan:
        """The plan (:func:`plan_from_images`); :class:`PlanCancelled` once ``cancelled()``."""
        return plan_from_images(
            left_rgb, right_rgb, rig, self.backend, self.segmenter, n, rng, self.cfg,
            self.coarse_backend, cancelled,
        )
