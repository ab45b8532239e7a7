"""Wound segmentation: masks of the wound centre, the wound (top) surface and the phantom pad.

The paper prompts SAM for these three masks. :class:`WoundSegmenter` is the interface any
segmenter implements (a SAM-based one can be added behind it). The default,
:class:`GeometricWoundSegmenter`, needs no training and no ground truth; it reads the scene
the way the method's own assumption describes it (a flat, raised linear wound on a flat pad):

1. the pad is the dominant plane of the scene pointcloud (RANSAC);
2. the wound's top surface is what stands above the pad by a common height (the mode of the
   height histogram of everything raised more than ``min_height_m``: grippers, needle and
   thread rise too, but not at one height), kept as the largest connected region in that
   height band;
3. the wound centre is the dark cut along that top surface: pixels much darker than the
   surface right around them (a local ratio, so it holds under any lighting and shadows);
4. the phantom is the rest of the pad plane, kept clear of the wound's edges.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol, runtime_checkable

import cv2
import numpy as np
from numpy.typing import NDArray

from core.camera import StereoRig
from core.fitting import PlaneFit, fit_plane_ransac
from core.geometry import Array
from core.stereo import points_from_disparity, to_gray

Mask = NDArray[np.bool_]


class SegmentationError(ValueError):
    """The images show no wound (or no pad) that can be segmented; the message says why."""


class WoundNotElongatedError(SegmentationError):
    """A raised flat region stands on the pad but is not a linear wound: too short for its
    width. ``length_m`` and ``width_m`` are its measured 3D extent along and across its
    longest axis, so the caller (who knows n) can say whether it is too short for n sutures."""

    def __init__(self, message: str, length_m: float, width_m: float) -> None:
        super().__init__(message)
        self.length_m = length_m
        self.width_m = width_m


@dataclass(frozen=True, eq=False)
class WoundMasks:
    """(H, W) boolean masks over the left image."""

    centre: Mask
    surface: Mask
    phantom: Mask

    def __post_init__(self) -> None:
        shapes = {m.shape for m in (self.centre, self.surface, self.phantom)}
        if len(shapes) != 1 or len(next(iter(shapes))) != 2:
            raise ValueError("wound masks must be three (H, W) arrays of one size")
        for name in ("centre", "surface", "phantom"):
            m = np.asarray(getattr(self, name), dtype=bool)
            m.setflags(write=False)
            object.__setattr__(self, name, m)


@runtime_checkable
class WoundSegmenter(Protocol):
    """Anything that segments the wound centre, wound surface and phantom in the left image."""

    def segment(
        self,
        left_rgb: NDArray[np.uint8],
        disparity: NDArray[np.float32],
        rig: StereoRig,
        rng: np.random.Generator,
    ) -> WoundMasks:
        """Masks for the left image; raise :class:`SegmentationError` if there is no wound."""
        ...


@dataclass(frozen=True)
class GeometricSegmenterConfig:
    pad_threshold_m: float = 0.002  # RANSAC band of the pad plane
    min_height_m: float = 0.002  # anything lower is pad (the shallowest wound is 2 mm)
    max_height_m: float = 0.05  # anything higher is not phantom
    height_bin_m: float = 0.0005  # histogram bin for the top-surface height
    band_m: float = 0.0015  # half-width of the top-surface height band
    dark_ratio: float = 0.45  # the cut is darker than this fraction of the surface around it
    min_region_px: int = 200  # smaller raised regions are not a wound
    min_elongation: float = 1.5  # length / width of the top surface region in the image (foreshortened)
    pad_margin_px: int = 6  # phantom pixels kept this far from the wound's edge
    max_fit_points: int = 20000
    iterations: int = 100


class GeometricWoundSegmenter:
    """Depth and colour cues only: pad plane, raised flat top, dark cut (see the module)."""

    def __init__(self, cfg: GeometricSegmenterConfig | None = None) -> None:
        self.cfg = cfg or GeometricSegmenterConfig()

    def segment(
        self,
        left_rgb: NDArray[np.uint8],
        disparity: NDArray[np.float32],
        rig: StereoRig,
        rng: np.random.Generator,
    ) -> WoundMasks:
        cfg = self.cfg
        d = np.asarray(disparity)
        K = rig.intrinsics
        if d.shape != (K.height, K.width):
            raise ValueError(f"disparity {d.shape} does not match the rig's {K.height}x{K.width} camera")
        valid = np.isfinite(d) & (d > 0)
        P = points_from_disparity(d, rig, valid)  # row-major order, as np.nonzero(valid)
        pad = self.fit_pad(P, rng)
        height = np.full(valid.shape, np.nan)
        height[valid] = pad.signed_distance(P)
        surface = self.top_surface(height, lambda m: points_from_disparity(d, rig, m & valid))
        centre = self.centre_cut(to_gray(left_rgb), surface)
        keep_off = cv2.dilate(
            surface.astype(np.uint8), np.ones((2 * cfg.pad_margin_px + 1,) * 2, np.uint8)
        ).astype(bool)
        with np.errstate(invalid="ignore"):
            phantom = (np.abs(height) <= cfg.pad_threshold_m) & ~keep_off
        return WoundMasks(centre=centre, surface=surface, phantom=phantom)

    def fit_pad(self, points: Array, rng: np.random.Generator) -> PlaneFit:
        """The dominant plane of the scene, normal towards the camera."""
        cfg = self.cfg
        if len(points) < 100:
            raise SegmentationError(f"no wound in view: only {len(points)} pixels have depth")
        if len(points) > cfg.max_fit_points:
            points = points[rng.choice(len(points), cfg.max_fit_points, replace=False)]
        try:
            pad = fit_plane_ransac(points, cfg.pad_threshold_m, cfg.iterations, rng)
        except ValueError as exc:
            raise SegmentationError(f"no phantom pad in view: {exc}") from exc
        if len(pad.inliers) < 0.2 * len(points):
            raise SegmentationError(
                "no phantom pad in view: no plane covers a fifth of the pixels with depth"
            )
        return pad.facing(np.zeros(3))

    def top_surface(self, height: Array, points_of: Callable[[Mask], Array] | None = None) -> Mask:
        """The largest elongated region at the common height of what stands above the pad.

        If the band holds raised regions but none is elongated, the largest is measured in
        3D (``points_of`` gives a mask's (N, 3) points) and :class:`WoundNotElongatedError`
        says how long and wide it is.
        """
        cfg = self.cfg
        with np.errstate(invalid="ignore"):
            raised = (height > cfg.min_height_m) & (height < cfg.max_height_m)
        h = height[raised]
        if len(h) < cfg.min_region_px:
            raise SegmentationError("no wound in view: nothing stands above the pad")
        bins = np.arange(cfg.min_height_m, cfg.max_height_m + cfg.height_bin_m, cfg.height_bin_m)
        counts, edges = np.histogram(h, bins=bins)
        # Two-bin window, so a top face straddling a bin edge still wins.
        k = int(np.argmax(counts[:-1] + counts[1:]))
        in_peak = (h >= edges[k]) & (h < edges[k + 2])
        h_top = float(np.median(h[in_peak]))
        with np.errstate(invalid="ignore"):
            band = np.abs(height - h_top) <= cfg.band_m
        # Close small holes (the cut, missing matches) before taking components.
        band_u8 = cv2.morphologyEx(band.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
        n, lab, stats, _ = cv2.connectedComponentsWithStats(band_u8, connectivity=8)
        best, best_area, largest, largest_area = 0, 0, 0, 0
        for i in range(1, n):
            area = int(stats[i, cv2.CC_STAT_AREA])
            if area < cfg.min_region_px:
                continue
            if area > largest_area:
                largest, largest_area = i, area
            if area > best_area and _elongation(_component(lab, stats, i)) >= cfg.min_elongation:
                best, best_area = i, area
        if best == 0 and largest and points_of is not None:
            L, W = _extent_m(points_of(lab == largest))
            if L > 0:
                raise WoundNotElongatedError(
                    f"the raised region on the pad is {L * 1000:.1f} mm long and {W * 1000:.1f} mm "
                    f"wide (at {h_top * 1000:.1f} mm height): not an elongated wound",
                    L, W,
                )
        if best == 0:
            raise SegmentationError(
                "no wound in view: no elongated raised surface found above the pad "
                f"(largest raised height band at {h_top * 1000:.1f} mm)"
            )
        return _with_collinear_pieces(lab, stats, best, cfg.min_region_px // 10)

    def centre_cut(self, gray: NDArray[np.uint8], surface: Mask) -> Mask:
        """The dark cut: surface pixels far darker than the surface right around them.

        The reference is local (a grey-level closing wider than the cut but narrower than
        the surface), so a shadow across the wound, dark as it is, is not taken for the cut.
        """
        cfg = self.cfg
        # The local reference: a closing k wide, k = 0.4 x the surface's width (the cut is
        # about a tenth of it). Work in the surface's bounding box, with room for the filters.
        k = max(5, int(0.4 * _region_width_px(surface)) | 1)
        ys, xs = np.nonzero(surface)
        m = k + 9
        y0, y1 = max(0, ys.min() - m), min(surface.shape[0], ys.max() + m + 1)
        x0, x1 = max(0, xs.min() - m), min(surface.shape[1], xs.max() + m + 1)
        surf = surface[y0:y1, x0:x1]
        # Fill the cut's gap in the surface mask so its pixels are candidates, then stay off
        # the region's outer edge (shading and mixed pixels live there).
        filled = cv2.morphologyEx(surf.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((9, 9), np.uint8))
        inner = cv2.erode(filled, np.ones((5, 5), np.uint8)).astype(bool)
        if not np.any(inner & surf):
            raise SegmentationError("no wound centre found: the raised surface is too thin")
        g = gray[y0:y1, x0:x1].astype(np.float32)
        if float(np.median(g[inner & surf])) < 5.0:
            raise SegmentationError("no wound in view: the wound surface is too dark to see the cut")
        around = cv2.morphologyEx(g, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
        cut = inner & (g < cfg.dark_ratio * np.maximum(around, 1.0))
        if cut.sum() < 20:
            raise SegmentationError("no wound centre found: no dark cut along the raised surface")
        centre = np.zeros_like(surface)
        centre[y0:y1, x0:x1] = cut
        return centre


def _extent_m(points: Array) -> tuple[float, float]:
    """(length, width) of a flat (N, 3) patch: the 1-99 % quantile spans along its first two
    principal axes (stray edge points do not stretch it); (0, 0) for too few points."""
    P = np.asarray(points, dtype=float)
    if len(P) < 10:
        return 0.0, 0.0
    _, vecs = np.linalg.eigh(np.cov((P - P.mean(axis=0)).T))
    spans = [np.subtract(*np.quantile(P @ vecs[:, k], [0.99, 0.01])) for k in (2, 1)]
    return float(spans[0]), float(spans[1])


def _region_width_px(mask: Mask) -> float:
    """Width of an elongated pixel region: sqrt(12) x its spread across its axis."""
    ys, xs = np.nonzero(mask)
    ev = np.linalg.eigvalsh(np.cov(np.vstack([xs, ys]).astype(float)))
    return float(np.sqrt(12.0 * max(ev[0], 0.0)))


def _with_collinear_pieces(lab: NDArray[np.int32], stats: NDArray, best: int, min_px: int) -> Mask:
    """The chosen region plus the parts of other band pieces lying on its axis, within its
    width.

    A needle or instrument crossing the wound cuts its top surface into pieces; those
    beyond the crossing are still the wound (and may be joined, through matching artefacts
    at the same height, to things beside it: only their part in the corridor is kept).
    """
    ys, xs = _component(lab, stats, best)
    c = np.array([xs.mean(), ys.mean()])
    _, vecs = np.linalg.eigh(np.cov(np.vstack([xs, ys]).astype(float)))
    normal = vecs[:, 0]  # across the region
    half = np.quantile(np.abs((np.column_stack([xs, ys]) - c) @ normal), 0.98) + 2.0
    keep = lab == best
    for i in range(1, len(stats)):
        if i == best or stats[i, cv2.CC_STAT_AREA] < min_px:
            continue
        py, px = _component(lab, stats, i)
        inside = np.abs((np.column_stack([px, py]) - c) @ normal) <= half
        if np.count_nonzero(inside) >= min_px:
            keep[py[inside], px[inside]] = True
    return keep


def _component(lab: NDArray[np.int32], stats: NDArray, i: int) -> tuple[Array, Array]:
    """Pixel coordinates (ys, xs) of component i, looked up inside its bounding box only."""
    x, y = stats[i, cv2.CC_STAT_LEFT], stats[i, cv2.CC_STAT_TOP]
    w, h = stats[i, cv2.CC_STAT_WIDTH], stats[i, cv2.CC_STAT_HEIGHT]
    ys, xs = np.nonzero(lab[y : y + h, x : x + w] == i)
    return ys + y, xs + x


def _elongation(pixels: tuple[Array, Array]) -> float:
    """Length / width of a pixel region (ys, xs) from its second moments."""
    ys, xs = pixels
    if len(xs) < 3:
        return 0.0
    ev = np.linalg.eigvalsh(np.cov(np.vstack([xs, ys]).astype(float)))
    return float(np.sqrt(ev[1] / max(ev[0], 1e-9)))
