"""Stereo depth: disparity backends, disparity -> depth, and coloured pointclouds.

The paper computes disparity with RAFT-Stereo on a GPU. Here any object satisfying
:class:`DisparityBackend` can produce it; the CPU default is OpenCV semi-global matching
(:class:`SgbmBackend`, 3-way mode) with its disparity search range derived from the rig and
the depth range the scene can occupy, so no effort is spent on impossible matches. Both
phases build their backends through a :data:`DisparityFactory` (``(rig, z_min_m, z_max_m)
-> backend``; the default is ``SgbmBackend.for_rig``), so a learned backend (RAFT-Stereo,
...) plugs in once, for the suture plan and the needle alike, by implementing ``compute``
and ``narrowed`` (which may return the backend itself when it has no search range).

Open3D is used for one thing only, :func:`voxel_downsample` (a display-sized scene cloud),
and imported inside it: the planes and lines are fitted by the seeded numpy RANSAC of
``core.fitting`` (reproducible bit for bit from a ``Generator``, which Open3D's
multi-threaded ``segment_plane`` is not, and without Open3D's ~1.4 s import).

Conventions: images are rectified (see :class:`core.camera.StereoRig`), a left pixel (u, v)
with disparity d matches the right pixel (u - d, v); disparity maps are ``(H, W)`` float32
pixels in the left image with NaN where there is no valid match. Pointclouds are in the left
camera frame, metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import partial
from typing import Callable, Literal, Protocol, runtime_checkable

import cv2
import numpy as np
from numpy.typing import NDArray

from core.camera import Intrinsics, StereoRig
from core.geometry import Array

# A region of interest in the left image, pixels, half-open: (x0, y0, x1, y1).
Roi = tuple[int, int, int, int]
# Which camera a disparity map, image and mask belong to.
View = Literal["left", "right"]


@runtime_checkable
class DisparityBackend(Protocol):
    """Anything that turns a rectified grey pair into a left disparity map."""

    name: str

    def compute(
        self, left_gray: NDArray[np.uint8], right_gray: NDArray[np.uint8], roi: Roi | None = None
    ) -> NDArray[np.float32]:
        """(H, W) float32 disparity of the left image in px, NaN where invalid.

        With ``roi`` only that part of the left image is matched (everything outside is NaN),
        which is what makes per-frame stereo on a needle crop cheap.
        """
        ...

    def narrowed(self, d_lo: float, d_hi: float) -> "DisparityBackend":
        """The same matcher searching only disparities d_lo..d_hi (px), e.g. those a coarse
        pass found around the region of interest; never wider than this backend's range.
        A backend without a search range to narrow returns itself."""
        ...


# Builds a backend for a rig and the depths (metres, left camera) the scene can occupy.
DisparityFactory = Callable[[StereoRig, float, float], DisparityBackend]


def to_gray(image: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """(H, W) or (H, W, 3) RGB uint8 -> (H, W) uint8 grey."""
    img = np.asarray(image)
    if img.ndim == 2:
        return img.astype(np.uint8, copy=False)
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img.astype(np.uint8, copy=False), cv2.COLOR_RGB2GRAY)
    raise ValueError(f"expected an (H, W) or (H, W, 3) image, got shape {img.shape}")


def disparity_range(rig: StereoRig, z_min_m: float, z_max_m: float) -> tuple[int, int]:
    """(min_disparity, num_disparities) covering depths z_min..z_max, num a multiple of 16.

    d = fx * B / Z, so the far limit gives the smallest disparity and the near one the largest.
    """
    if not (0 < z_min_m < z_max_m) or not math.isfinite(z_max_m):
        raise ValueError(f"depth range must satisfy 0 < z_min < z_max, got {z_min_m}, {z_max_m}")
    fb = rig.intrinsics.fx * rig.baseline_m
    d_min = max(0, int(math.floor(fb / z_max_m)))
    d_max = int(math.ceil(fb / z_min_m))
    num = max(16, int(math.ceil((d_max - d_min + 1) / 16.0)) * 16)
    return d_min, num


@dataclass(frozen=True)
class SgbmParams:
    """OpenCV StereoSGBM settings; P1/P2 follow OpenCV's advice 8 / 32 * block_size^2."""

    min_disparity: int = 0
    num_disparities: int = 64
    block_size: int = 5
    uniqueness_ratio: int = 10
    speckle_window: int = 100
    speckle_range: int = 2
    # Left-right consistency: a left match is kept only if the right image's own disparity
    # at the matched pixel agrees within this many px (negative: no check). It removes the
    # pixels seen by the left camera only (beside a depth edge), which SGM otherwise fills
    # with the nearer surface's disparity ("fattening"). OpenCV's own disp12MaxDiff has no
    # effect in this build (checked on rendered scenes), so the check is done here; it costs
    # a second matching pass. Off by default: on Middlebury cones it trades 81 % -> 74 % valid
    # for 4.6 % -> 3.1 % bad-2, and it hardly thins the fattening beside a raised edge.
    lr_max_diff: float = -1.0
    pre_filter_cap: int = 63
    min_texture: float = 1.0  # grey-level std in the block below which a match is refused
    mode: int = cv2.STEREO_SGBM_MODE_SGBM_3WAY
    threads: int = 2

    def __post_init__(self) -> None:
        if self.num_disparities < 16 or self.num_disparities % 16:
            raise ValueError(f"num_disparities must be a positive multiple of 16, got {self.num_disparities}")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError(f"block_size must be odd and positive, got {self.block_size}")
        if self.min_disparity < 0:
            raise ValueError(f"min_disparity must be >= 0, got {self.min_disparity}")

    @property
    def max_disparity(self) -> int:
        return self.min_disparity + self.num_disparities


class SgbmBackend:
    """Semi-global matching (OpenCV StereoSGBM), the tuned CPU default."""

    name = "sgbm"

    def __init__(self, params: SgbmParams | None = None) -> None:
        self.params = params or SgbmParams()

    @classmethod
    def for_rig(
        cls, rig: StereoRig, z_min_m: float, z_max_m: float, **overrides: int
    ) -> "SgbmBackend":
        """SGBM searching exactly the disparities that depths z_min..z_max produce."""
        d_min, num = disparity_range(rig, z_min_m, z_max_m)
        return cls(SgbmParams(min_disparity=d_min, num_disparities=num, **overrides))

    @classmethod
    def factory(cls, **overrides) -> DisparityFactory:
        """A :data:`DisparityFactory` of SGBM backends with these :class:`SgbmParams` set
        (e.g. tuned for flood-filled needle crops); ``SgbmBackend.for_rig`` is the plain one."""
        return partial(cls.for_rig, **overrides)

    def _matcher(self) -> cv2.StereoSGBM:
        p = self.params
        cn_bs2 = p.block_size * p.block_size
        return cv2.StereoSGBM.create(
            minDisparity=0,  # the offset is applied by cropping (see compute)
            numDisparities=p.num_disparities,
            blockSize=p.block_size,
            P1=8 * cn_bs2,
            P2=32 * cn_bs2,
            disp12MaxDiff=-1,
            preFilterCap=p.pre_filter_cap,
            uniquenessRatio=p.uniqueness_ratio,
            speckleWindowSize=p.speckle_window,
            speckleRange=p.speckle_range,
            mode=p.mode,
        )

    def compute(
        self, left_gray: NDArray[np.uint8], right_gray: NDArray[np.uint8], roi: Roi | None = None
    ) -> NDArray[np.float32]:
        left, right = to_gray(left_gray), to_gray(right_gray)
        if left.shape != right.shape:
            raise ValueError(
                f"left and right images differ in size: {left.shape[::-1]} vs {right.shape[::-1]}"
            )
        h, w = left.shape
        x0, y0, x1, y1 = (0, 0, w, h) if roi is None else _clip_roi(roi, w, h)
        p = self.params
        lr = p.lr_max_diff >= 0
        # Search d = min_disparity + d' with d' in [0, num): crop the right image shifted by
        # min_disparity and match with OpenCV's minDisparity = 0, so the columns no match can
        # reach are never computed. A left column u needs left context down to u - num (the
        # first num columns of a crop cannot match) and, for the right-to-left pass, up to
        # u + num; blocks and SGM paths need a little context around the crop.
        m, dmin, num = p.block_size, p.min_disparity, p.num_disparities
        # Columns left of the image are black padding: a pixel near the left border whose
        # match lies inside the right image is still matched (OpenCV would give up on the
        # first min + num columns, which can be most of a wide-baseline close-up frame).
        pad = max(0, dmin + num + m - x0)
        if pad:
            left = cv2.copyMakeBorder(left, 0, 0, pad, 0, cv2.BORDER_CONSTANT, value=0)
            right = cv2.copyMakeBorder(right, 0, 0, pad, 0, cv2.BORDER_CONSTANT, value=0)
        px0, px1, pw = x0 + pad, x1 + pad, w + pad
        xs, ys = px0 - num - m, max(0, y0 - m)
        xe, ye = min(pw, px1 + m + (num if lr else 0)), min(h, y1 + m)
        L = np.ascontiguousarray(left[ys:ye, xs:xe])
        R = np.ascontiguousarray(right[ys:ye, xs - dmin : xe - dmin])
        cv2.setNumThreads(p.threads)
        matcher = self._matcher()
        disp = _fixed_to_float(matcher.compute(L, R))
        if lr:
            # The right view's disparity: match the mirrored pair (right becomes the reference).
            disp_r = _fixed_to_float(matcher.compute(R[:, ::-1].copy(), L[:, ::-1].copy())[:, ::-1])
            disp = _lr_consistent(disp, disp_r, p.lr_max_diff)
        crop = disp[y0 - ys : y1 - ys, px0 - xs : px1 - xs] + np.float32(dmin)
        # A match in the padding (u - d < 0) is no match, and d = 0 is a point at infinity.
        crop[(np.arange(x0, x1, dtype=np.float32)[None, :] - crop < 0) | (crop <= 0)] = np.nan
        if p.min_texture > 0:
            # SGM still "matches" flat regions (a black frame, a blown-out highlight) because
            # every disparity costs the same there; refuse matches without texture instead.
            crop[_local_std(left[y0:y1, px0:px1], p.block_size) < p.min_texture] = np.nan
        out = np.full((h, w), np.nan, dtype=np.float32)
        out[y0:y1, x0:x1] = crop
        return out

    def narrowed(self, d_lo: float, d_hi: float) -> "SgbmBackend":
        """The same matcher searching only disparities d_lo..d_hi (px), e.g. those a coarse
        pass found around the region of interest; never wider than this backend's range."""
        p = self.params
        lo = max(p.min_disparity, int(np.floor(d_lo)))
        hi = min(p.max_disparity, int(np.ceil(d_hi)))
        num = max(16, int(np.ceil((hi - lo + 1) / 16.0)) * 16)
        return SgbmBackend(replace(p, min_disparity=lo, num_disparities=num))


def _fixed_to_float(raw: NDArray[np.int16]) -> NDArray[np.float32]:
    """OpenCV's 4-bit fixed-point disparity (minDisparity 0) -> float px, NaN for no match."""
    out = raw.astype(np.float32) / 16.0
    out[raw < 0] = np.nan
    return out


def _lr_consistent(disp_l: NDArray[np.float32], disp_r: NDArray[np.float32], tol: float) -> NDArray[np.float32]:
    """Left disparities whose matched right pixel (u - d) carries the same disparity +- tol."""
    h, w = disp_l.shape
    u = np.arange(w, dtype=np.float32)[None, :]
    ur = np.rint(u - np.nan_to_num(disp_l, nan=-1e6)).astype(np.int64)
    inside = (ur >= 0) & (ur < w) & np.isfinite(disp_l)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    back = np.full((h, w), np.nan, np.float32)
    back[inside] = disp_r[rows[inside], ur[inside]]
    with np.errstate(invalid="ignore"):
        ok = np.abs(disp_l - back) <= tol
    return np.where(ok, disp_l, np.nan).astype(np.float32)


def _local_std(img: NDArray[np.uint8], k: int) -> NDArray[np.float32]:
    """Grey-level standard deviation in each k x k window."""
    f = img.astype(np.float32)
    mean = cv2.boxFilter(f, -1, (k, k))
    sq = cv2.boxFilter(f * f, -1, (k, k))
    return np.sqrt(np.maximum(sq - mean * mean, 0.0))


def _clip_roi(roi: Roi, w: int, h: int) -> Roi:
    x0, y0, x1, y1 = (int(v) for v in roi)
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
    if x1 <= x0 or y1 <= y0:
        raise ValueError(f"region of interest {roi} does not overlap the {w}x{h} image")
    return x0, y0, x1, y1


def right_view_disparity(
    backend: DisparityBackend,
    left_gray: NDArray[np.uint8],
    right_gray: NDArray[np.uint8],
    roi: Roi | None = None,
) -> NDArray[np.float32]:
    """(H, W) disparity of the RIGHT image: right pixel (x, v) matches left (x + d, v).

    Any backend gives it by matching the mirrored pair with the right image as reference.
    Each view's disparity is clean on one side of a raised object: the strip of background
    seen by one camera only lies beside the object's image-left edge in the left view and
    beside its image-right edge in the right view, and matching fills that strip with the
    object's disparity. ``roi`` is a region of the RIGHT image.
    """
    R, L = to_gray(right_gray), to_gray(left_gray)
    w = R.shape[1]
    mirrored_roi = None if roi is None else (w - roi[2], roi[1], w - roi[0], roi[3])
    mirrored = backend.compute(
        np.ascontiguousarray(R[:, ::-1]), np.ascontiguousarray(L[:, ::-1]), mirrored_roi
    )
    return np.ascontiguousarray(mirrored[:, ::-1])


def scaled_rig(rig: StereoRig, s: float) -> StereoRig:
    """The same rig with its images resized by ``s`` (for a coarse, cheap pass)."""
    return StereoRig(rig.intrinsics.scaled(s), rig.baseline_m, rig.T_world_left)


def cropped_rig(rig: StereoRig, roi: Roi) -> StereoRig:
    """The rig seen through the same crop ``roi`` of both images: the principal point moves
    and the image shrinks; frames, baseline and disparities are unchanged."""
    x0, y0, x1, y1 = roi
    K = rig.intrinsics
    return StereoRig(
        Intrinsics(K.fx, K.fy, K.cx - x0, K.cy - y0, x1 - x0, y1 - y0), rig.baseline_m, rig.T_world_left
    )


def resize_image(image: NDArray[np.uint8], rig_scaled: StereoRig) -> NDArray[np.uint8]:
    """An image resized (area-averaged) to a scaled rig's image size."""
    K = rig_scaled.intrinsics
    return cv2.resize(np.asarray(image), (K.width, K.height), interpolation=cv2.INTER_AREA)


def depth_from_disparity(disparity: Array, rig: StereoRig) -> NDArray[np.float64]:
    """(H, W) disparity px -> depth Z m via the rig (NaN where the disparity is invalid)."""
    return rig.depth_from_disparity(disparity)


@dataclass(frozen=True, eq=False)
class PointCloud:
    """A coloured pointcloud in the left camera frame.

    ``points`` (N, 3) metres, ``colours`` (N, 3) uint8 RGB, ``pixels`` (N, 2) int (u, v) of
    the left-image pixel each point came from.
    """

    points: NDArray[np.float64]
    colours: NDArray[np.uint8]
    pixels: NDArray[np.int32]

    def __post_init__(self) -> None:
        n = len(self.points)
        if self.points.shape != (n, 3) or self.colours.shape != (n, 3) or self.pixels.shape != (n, 2):
            raise ValueError("pointcloud arrays must be (N, 3), (N, 3) and (N, 2)")
        for name in ("points", "colours", "pixels"):
            getattr(self, name).setflags(write=False)

    def __len__(self) -> int:
        return len(self.points)

    def select(self, index: NDArray) -> "PointCloud":
        """The sub-cloud at a boolean mask or integer index over the points."""
        return PointCloud(self.points[index], self.colours[index], self.pixels[index])

    def in_mask(self, mask: NDArray[np.bool_]) -> "PointCloud":
        """The points whose source pixel lies in an (H, W) boolean mask."""
        return self.select(mask[self.pixels[:, 1], self.pixels[:, 0]])


def pointcloud(
    disparity: Array,
    rig: StereoRig,
    image_rgb: NDArray[np.uint8],
    mask: NDArray[np.bool_] | None = None,
    view: View = "left",
) -> PointCloud:
    """Deproject every valid disparity pixel (optionally only inside ``mask``).

    Pixels with NaN, infinite or non-positive disparity are dropped, so no point is ever at
    infinity. ``image_rgb`` (H, W, 3) or grey (H, W) gives the colours. With ``view="right"``
    the disparity, image and mask are the right camera's (see :func:`right_view_disparity`)
    and ``pixels`` are right-image pixels; the points are still in the LEFT camera frame.
    """

    img = np.asarray(image_rgb)
    d = np.asarray(disparity)
    if img.shape[:2] != d.shape:
        raise ValueError(f"image {img.shape[:2]} and disparity {d.shape} differ in size")
    P, (u, v) = _deproject(d, rig, mask, view)
    rgb = img[v, u] if img.ndim == 3 else np.repeat(img[v, u][:, None], 3, axis=1)
    return PointCloud(P, np.ascontiguousarray(rgb, dtype=np.uint8), np.column_stack([u, v]).astype(np.int32))


def points_from_disparity(
    disparity: Array, rig: StereoRig, mask: NDArray[np.bool_] | None = None, view: View = "left"
) -> NDArray[np.float64]:
    """(N, 3) left-frame points of the valid pixels (as :func:`pointcloud`, without colours)."""
    return _deproject(np.asarray(disparity), rig, mask, view)[0]


def _deproject(
    d: NDArray, rig: StereoRig, mask: NDArray[np.bool_] | None, view: View
) -> tuple[NDArray[np.float64], tuple[NDArray[np.intp], NDArray[np.intp]]]:
    if view not in ("left", "right"):
        raise ValueError(f"view must be 'left' or 'right', got {view!r}")
    K = rig.intrinsics
    if d.shape != (K.height, K.width):
        raise ValueError(
            f"disparity is {d.shape[1]}x{d.shape[0]} but the rig's camera is {K.width}x{K.height}"
        )
    ok = np.isfinite(d) & (d > 0)
    if mask is not None:
        if mask.shape != d.shape:
            raise ValueError(f"mask {mask.shape} and disparity {d.shape} differ in size")
        ok &= mask.astype(bool)
    v, u = np.nonzero(ok)
    z = K.fx * rig.baseline_m / d[v, u].astype(np.float64)
    P = np.column_stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z])
    if view == "right":
        P[:, 0] += rig.baseline_m  # right camera frame -> left (T_left_right is +x baseline)
    return P, (u, v)


def voxel_downsample(cloud: PointCloud, voxel_m: float) -> PointCloud:
    """One point per occupied ``voxel_m`` cube (Open3D): the mean of its points and colours.

    Each output point keeps the left-image pixel of the first input point in its voxel (a
    representative; the mean point need not project onto any single pixel). An empty cloud
    gives an empty cloud.
    """
    if not (math.isfinite(voxel_m) and voxel_m > 0):
        raise ValueError(f"voxel size must be a positive number of metres, got {voxel_m}")
    if len(cloud) == 0:
        return cloud
    import open3d as o3d

    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.array(cloud.points, dtype=np.float64))  # a writeable copy
    pcd.colors = o3d.utility.Vector3dVector(np.asarray(cloud.colours, dtype=np.float64) / 255.0)
    down, _, members = pcd.voxel_down_sample_and_trace(
        voxel_m, pcd.get_min_bound(), pcd.get_max_bound(), False
    )
    first = np.fromiter((m[0] for m in members), dtype=np.intp, count=len(members))
    colours = np.clip(np.rint(np.asarray(down.colors) * 255.0), 0, 255).astype(np.uint8)
    return PointCloud(np.asarray(down.points, dtype=np.float64), colours, cloud.pixels[first].copy())
