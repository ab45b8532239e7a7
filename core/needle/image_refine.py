"""The needle circle refined against both images' sub-pixel centre lines (skeletons).

The pointcloud's circle (``core.needle.circle_3d``) inherits the matcher's errors where the
wire runs along the epipolar lines; the centre lines are precise to a fraction of a pixel in
both images. The circle is refined against them (:func:`stereo_skeleton_refine`), from more
starts where the pointcloud's circle is poor (circles read off the images' ellipses, the
mirrored circle, perturbed normals), with stray mask pixels trimmed
(:func:`refine_on_skeletons`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from core.camera import Intrinsics
from core.geometry import Array, normalize
from core.needle.circle import arc_coverage, circle_at, plane_basis

_HUBER_K = 2.0  # residuals beyond 2 sigma get linearly (not quadratically) growing cost
_MAX_PIXELS = 160  # skeleton pixels per image used by the stereo refinement
_MIN_FIT_PIXELS = 6  # fewer pixels in an image fit no ellipse and refine no circle
_SHORT_ARC = 0.75  # seen over less of its arc, a needle's circle is refined from every start
# The circle's samples (0.5 degree apart) that skeleton pixels are paired with, and how far
# from its last pairing a pixel's nearest sample is searched during the refinement.
_T_DENSE = np.linspace(0.0, 2 * np.pi, 720, endpoint=False)
_COS_DENSE, _SIN_DENSE = np.cos(_T_DENSE)[:, None], np.sin(_T_DENSE)[:, None]
_PAIR_WINDOW = 10
_WINDOW_OFFSETS = np.arange(-_PAIR_WINDOW, _PAIR_WINDOW + 1)


@dataclass(frozen=True)
class SkeletonFit:
    """A circle fitted to both images' skeletons (:func:`refine_on_skeletons`).

    ``angles``: the left skeleton pixels on the circle (its inliers), in ``plane_basis``;
    ``misfit_px``: the median distance of *all* skeleton pixels of both images from the
    projected circles (a check that the circle is the needle's); ``inlier_share``: the share
    of skeleton pixels within the trimming distance.
    """

    center: Array
    normal: Array
    angles: Array
    misfit_px: float
    inlier_share: float


def refine_on_skeletons(
    c: Array,
    n: Array,
    radius: float,
    uv_left: Array,
    uv_right: Array,
    intrinsics: Intrinsics,
    baseline_m: float,
    restart_px: float = 0.8,
    trim_px: float = 3.0,
    arc_rad: float | None = None,
    prior: tuple[Array, Array] | None = None,
) -> SkeletonFit:
    """:func:`stereo_skeleton_refine` made robust: stray pixels trimmed, other starts tried.

    1. refine from the pointcloud's circle; if the skeletons stay farther than
       ``restart_px`` (median), or they cover less than :data:`_SHORT_ARC` of the needle's
       ``arc_rad`` (a short arc fits two circles, mirrored about the line of sight, almost
       equally well), also from the images' ellipse circles
       (:func:`ellipse_starts`) and the perturbed starts (:func:`refinement_starts`), and
       keep the circle closest to all pixels (mean distance, each capped at ``trim_px``);
    2. a mask component that is not the needle (a glint on another jaw, a blob on the
       thread) pulls the Huber fit by its whole distance: after each refinement kept,
       pixels farther than ``trim_px`` from its circle are dropped and the circle refined
       again on the rest.

    ``prior`` (centre, normal): the same stationary needle's circle from the previous
    measurement of an estimate, itself the winner of such a search. Where restarts are due
    it and its mirror are tried first (the two circles a short arc leaves to choose from),
    and the search above runs only if neither comes within ``restart_px``: a short arc
    then costs three refinements instead of ten.
    """
    K = intrinsics
    uv_left, uv_right = np.asarray(uv_left, float), np.asarray(uv_right, float)

    def refine(c0: Array, n0: Array, keep_l: Array | None = None, keep_r: Array | None = None) -> _Candidate:
        """Refined on the kept pixels (all by default), measured against all of them."""
        uv_l = uv_left if keep_l is None else uv_left[keep_l]
        uv_r = uv_right if keep_r is None else uv_right[keep_r]
        c1, n1 = stereo_skeleton_refine(c0, n0, radius, uv_l, uv_r, K, baseline_m)
        dl, angles = skeleton_distances(c1, n1, radius, uv_left, K)
        dr = skeleton_distances(c1, n1, radius, uv_right, K, baseline_m)[0]
        d = np.concatenate([dl, dr])
        # the mean distance, each capped: a circle that leaves a short piece of wire
        # unexplained scores worse, while a stray blob costs every circle alike
        return _Candidate(c1, n1, dl, dr, angles, float(np.mean(np.minimum(d, trim_px))), float(np.median(d)))

    def trimmed(fit: _Candidate) -> _Candidate:
        keep_l, keep_r = fit.dl <= trim_px, fit.dr <= trim_px
        if (keep_l.all() and keep_r.all()) or min(keep_l.sum(), keep_r.sum()) < _MIN_FIT_PIXELS:
            return fit
        return refine(fit.center, fit.normal, keep_l, keep_r)

    best = trimmed(refine(c, n))
    short = arc_rad is not None and arc_coverage(best.angles[best.dl <= trim_px], arc_rad) < _SHORT_ARC
    search = best.median > restart_px or short
    if search and prior is not None:
        for c0, n0 in ((prior[0], prior[1]), refinement_starts(prior[0], prior[1], radius)[0]):
            cand = refine(c0, n0)
            if cand.score < best.score:
                best = trimmed(cand)
        search = best.median > restart_px
    if search:
        # the images' own circles and the mirrored one first; the perturbed starts only if
        # none of those comes close (each refinement costs ~10-25 ms)
        perturbed = refinement_starts(c, n, radius)
        for i, starts in enumerate((ellipse_starts(uv_left, uv_right, K, baseline_m, radius) + perturbed[:1],
                                    perturbed[1:])):
            if i == 1 and best.median <= restart_px:
                break
            for c0, n0 in starts:
                cand = refine(c0, n0)
                if cand.score < best.score:
                    best = trimmed(cand)
    inl = best.dl <= trim_px
    share = float(np.mean(np.concatenate([inl, best.dr <= trim_px])))
    return SkeletonFit(best.center, best.normal, best.angles[inl] if inl.any() else best.angles,
                       best.median, share)


@dataclass(frozen=True)
class _Candidate:
    """A refined circle with its pixels' distances (left ``dl``, right ``dr``, px) and the
    left pixels' angles; ``score`` ranks candidates, ``median`` is the needle check."""

    center: Array
    normal: Array
    dl: Array
    dr: Array
    angles: Array
    score: float
    median: float


def stereo_skeleton_refine(
    c: Array,
    n: Array,
    radius: float,
    uv_left: Array,
    uv_right: Array,
    intrinsics: Intrinsics,
    baseline_m: float,
    iterations: int = 12,
) -> tuple[Array, Array]:
    """Centre and normal whose projections best follow both images' skeleton pixels.

    The pointcloud circle fit inherits the matcher's errors where the wire runs along the
    epipolar lines; the skeletons themselves are precise to a fraction of a pixel in both
    images. Each skeleton pixel is paired with its nearest point on the projected circle and
    the residual is its distance to the circle's projected tangent there (point-to-tangent,
    as in ICP), Huber-weighted; Gauss-Newton on centre and normal, radius known.

    The pointcloud does not enter the cost: on sub-pixel centre lines the images alone gave
    better normals and tips than with the matcher's depths added (which carry its bias
    along the wire), on 200 benchmark scenes.

    Returns (centre, normal); the start where the refinement diverges.
    :func:`skeleton_distances` then tells how well the circle follows the pixels.
    """
    K = intrinsics
    fx, fy, cx, cy = K.fx, K.fy, K.cx, K.cy
    c0, n0 = c, n
    uv_l, uv_r = _subsample(uv_left, _MAX_PIXELS), _subsample(uv_right, _MAX_PIXELS)
    n_left = len(uv_l)
    uv = np.vstack([uv_l, uv_r])
    uv_u, uv_v = uv[:, 0], uv[:, 1]
    offset = np.zeros((len(uv), 3))
    offset[n_left:, 0] = baseline_m
    h = np.array([1e-6, 1e-6, 1e-6, 1e-5, 1e-5])
    probes = np.vstack([np.zeros(5), np.diag(h)])
    pairing: Array | None = None
    for _ in range(iterations):
        e1, e2 = plane_basis(n)
        P = c + radius * (_COS_DENSE * e1 + _SIN_DENSE * e2)  # circle_at(c, n, radius, _T_DENSE)
        Z = P[:, 2]
        if np.any(Z <= 0.0):
            break  # stepped behind the camera (projection NaN): diverged, checked below
        # the projected samples: left u, right u (the camera shifted by the baseline), v
        su_l = fx * P[:, 0] / Z + cx
        su_r = su_l - fx * baseline_m / Z
        sv = fy * P[:, 1] / Z + cy
        pairing = _nearest_samples(su_l, su_r, sv, uv_u, uv_v, n_left, pairing)
        t = _T_DENSE[pairing]
        cos_t, sin_t = np.cos(t)[None, :, None], np.sin(t)[None, :, None]

        def residuals(deltas: Array) -> Array:
            """(D, M) point-to-tangent residuals, px, for D parameter changes (D, 5)."""
            nn = n + deltas[:, 3:4] * e1 + deltas[:, 4:5] * e2
            nn /= np.sqrt(np.add.reduce(nn * nn, axis=1, keepdims=True))
            a1 = e1 - (nn @ e1)[:, None] * nn
            a1 /= np.sqrt(np.add.reduce(a1 * a1, axis=1, keepdims=True))
            a2 = _cross_rows(nn, a1)
            X = (c + deltas[:, :3])[:, None, :] + radius * (cos_t * a1[:, None] + sin_t * a2[:, None]) - offset
            T = -sin_t * a1[:, None] + cos_t * a2[:, None]
            X0, X1, Z = X[..., 0], X[..., 1], X[..., 2]
            u = fx * X0 / Z + cx
            v = fy * X1 / Z + cy
            du = fx * (T[..., 0] * Z - X0 * T[..., 2])
            dv = fy * (T[..., 1] * Z - X1 * T[..., 2])
            norm = np.maximum(np.hypot(du, dv), 1e-18)
            return ((uv_u - u) * -dv + (uv_v - v) * du) / norm

        R = residuals(probes)
        r0 = R[0]
        scale = max(1.4826 * float(np.median(np.abs(r0))), 0.3)
        a = np.abs(r0) / (_HUBER_K * scale)
        w = np.sqrt(np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-12)))
        J = ((R[1:] - r0) / h[:, None]).T
        step = _least_squares(J * w[:, None], -r0 * w)
        cost0 = _huber_cost(r0, scale)
        for _ in range(4):  # backtrack: a wrong pairing must not throw the circle away
            if _huber_cost(residuals(step[None])[0], scale) < cost0:
                break
            step = step / 2.0
        else:
            break
        n = n + step[3] * e1 + step[4] * e2
        n = n / math.sqrt(float(n @ n))
        c = c + step[:3]
        if float(step[:3] @ step[:3]) < 4e-12 and float(step[3:] @ step[3:]) < 4e-10:  # 2 um, 0.001 deg
            break
    if (np.linalg.norm(c - c0) > radius / 2 or abs(n @ n0) < np.cos(np.radians(25.0))
            or c[2] <= radius):
        c, n = c0, n0  # diverged (nothing in the images matched): keep the pointcloud fit
    return c, n


def _nearest_samples(
    su_l: Array, su_r: Array, sv: Array, uv_u: Array, uv_v: Array, n_left: int, last: Array | None
) -> Array:
    """(M,) index of each pixel's nearest projected circle sample (left pixels first).

    A Gauss-Newton step moves the circle by a fraction of a pixel, so each pixel's nearest
    sample is searched within :data:`_PAIR_WINDOW` samples of its ``last`` pairing; where
    one lands on the window's edge (the nearest may lie beyond), or on the first iteration,
    every pixel is searched over all samples (k-d trees). A pixel far off the circle (a
    stray) can keep a nearer local match than the global one; on the 120 measurements of
    12 bench scenes the refined circles were the k-d trees' to 1 nm.
    """
    if last is not None:
        idx = (last[:, None] + _WINDOW_OFFSETS) % len(_T_DENSE)
        su = np.concatenate([su_l[idx[:n_left]], su_r[idx[n_left:]]])
        d2 = (su - uv_u[:, None]) ** 2 + (sv[idx] - uv_v[:, None]) ** 2
        k = np.argmin(d2, axis=1)
        if not np.any((k == 0) | (k == len(_WINDOW_OFFSETS) - 1)):
            return idx[np.arange(len(idx)), k]
    left = cKDTree(np.column_stack([su_l, sv])).query(np.column_stack([uv_u[:n_left], uv_v[:n_left]]))[1]
    right = cKDTree(np.column_stack([su_r, sv])).query(np.column_stack([uv_u[n_left:], uv_v[n_left:]]))[1]
    return np.concatenate([left, right])


def _least_squares(A: Array, b: Array) -> Array:
    """argmin |A x - b| by the normal equations on unit-norm columns (A is (M, 5), tall and
    well conditioned once scaled; ``lstsq``'s SVD costs more than the rest of a step)."""
    s = np.sqrt(np.add.reduce(A * A, axis=0))
    if np.any(s < 1e-300):
        return np.linalg.lstsq(A, b, rcond=None)[0]
    As = A / s
    try:
        return np.linalg.solve(As.T @ As, As.T @ b) / s
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(A, b, rcond=None)[0]


def skeleton_distances(
    c: Array, n: Array, radius: float, uv: Array, intrinsics: Intrinsics, shift_m: float = 0.0
) -> tuple[Array, Array]:
    """(N,) px distances of skeleton pixels to the projected circle, and their (N,) angles.

    ``shift_m`` is the camera's x offset from the left camera (the baseline for the right
    image); the angles are the nearest circle points' in ``plane_basis(n)``.
    """
    t = np.linspace(0.0, 2 * np.pi, 720, endpoint=False)
    P = circle_at(c, n, radius, t) - [shift_m, 0.0, 0.0]
    if len(uv) == 0 or np.any(P[:, 2] <= 0.0):
        return np.full(len(uv), np.inf), np.zeros(len(uv))
    dist, idx = cKDTree(intrinsics.project(P)).query(np.asarray(uv, float))
    return dist, t[idx]


def refinement_starts(c: Array, n: Array, radius: float, tilt_rad: float = np.radians(20.0)) -> list[tuple[Array, Array]]:
    """Other starting circles for :func:`stereo_skeleton_refine` when the pointcloud's is poor.

    A circle's image is an ellipse that two circles explain, their normals mirrored about
    the line of sight (the classic ambiguity; stereo tells them apart only weakly at a short
    baseline): that one first, then the normal tilted both ways about both in-plane axes,
    then the centre half a radius nearer and farther along the line of sight (a small
    needle close up has little depth texture on its wire).
    """
    d = normalize(c)
    starts = [(c, normalize(2.0 * (n @ d) * d - n))]
    e1, e2 = plane_basis(n)
    for axis in (e1, e2):
        for sign in (1.0, -1.0):
            starts.append((c, normalize(np.cos(tilt_rad) * n + sign * np.sin(tilt_rad) * axis)))
    starts += [(c - 0.5 * radius * d, n), (c + 0.5 * radius * d, n)]
    return starts


def ellipse_starts(
    uv_left: Array, uv_right: Array, intrinsics: Intrinsics, baseline_m: float, radius: float
) -> list[tuple[Array, Array]]:
    """Starting circles read off the images alone, for when the pointcloud's circle is wrong.

    A small needle close up, or one whose wire runs along the epipolar lines, can leave the
    matcher too few right disparities for any pointcloud fit; the skeletons still trace the
    needle's ellipse. An ellipse fitted to the left skeleton gives the circle (weak
    perspective): its depth from the disparity between the left and right ellipses' centres
    (or from the known radius over the major semi-axis), its centre on the left ellipse
    centre's ray, and its normal tilted from the line of sight by ``arccos(minor / major)``
    towards either end of the minor axis (the two mirrored circles of one ellipse). Where
    the pixels fall apart into pieces, the largest piece's ellipse gives more starts.
    """
    K = intrinsics
    starts = []
    pieces = (_largest_cluster(uv_left), _largest_cluster(uv_right))
    views = [(uv_left, uv_right)]
    if len(pieces[0]) < len(uv_left) or len(pieces[1]) < len(uv_right):
        views.append(pieces)
    for uv_l, uv_r in views:
        left = _fit_ellipse(uv_l)
        if left is None:
            continue
        (cu, cv), semi_major, semi_minor, minor_dir = left
        depths = [K.fx * radius / semi_major]
        right = _fit_ellipse(uv_r)
        if right is not None and cu - right[0][0] > 0:
            depths.insert(0, K.fx * baseline_m / (cu - right[0][0]))
        cos_t = float(np.clip(semi_minor / semi_major, 0.0, 1.0))
        sin_t = float(np.sqrt(1.0 - cos_t**2))
        for z in depths:
            c = K.deproject(np.array([[cu, cv]]), np.array([z]))[0]
            view = normalize(c)
            m = np.array([minor_dir[0], minor_dir[1], 0.0])
            m = normalize(m - (m @ view) * view)
            starts += [(c, normalize(-cos_t * view + s * sin_t * m)) for s in (1.0, -1.0)]
    return starts


def _largest_cluster(uv: Array, link_px: float = 3.0) -> Array:
    """The (M, 2) pixels of the largest group linked by gaps under ``link_px``.

    A blob of false needle pixels apart from the wire can pass for the far side of its
    ellipse; the wire's own pixels alone give a second, independent ellipse.
    """
    uv = np.asarray(uv, dtype=float)
    if len(uv) < 2:
        return uv
    pairs = cKDTree(uv).query_pairs(link_px, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(uv), len(uv)))
    _, labels = connected_components(graph, directed=False)
    return uv[labels == np.argmax(np.bincount(labels))]


def _fit_ellipse(uv: Array, rounds: int = 3) -> tuple[tuple[float, float], float, float, Array] | None:
    """(centre, semi-major, semi-minor, unit minor-axis direction) of (N, 2) pixels, or None.

    Refitted ``rounds`` times on the pixels near the last ellipse (Sampson distance within
    2.5 medians, at least 2 px): a false mask component must not bend the needle's ellipse.
    """
    uv = np.asarray(uv, dtype=np.float32)
    for _ in range(rounds):
        if len(uv) < _MIN_FIT_PIXELS:
            return None
        (cu, cv), (w, h), angle = cv2.fitEllipseDirect(uv)
        if not (np.isfinite([cu, cv, w, h, angle]).all() and min(w, h) > 0):
            return None
        t = np.radians(angle)
        along_w = np.array([np.cos(t), np.sin(t)])
        across = np.array([-along_w[1], along_w[0]])
        x, y = (uv - [cu, cv]) @ along_w, (uv - [cu, cv]) @ across
        a2, b2 = (w / 2.0) ** 2, (h / 2.0) ** 2
        dist = np.abs(x * x / a2 + y * y / b2 - 1.0) / np.maximum(np.hypot(2 * x / a2, 2 * y / b2), 1e-12)
        near = dist <= max(2.5 * float(np.median(dist)), 2.0)
        if near.all():
            break
        uv = uv[near]
    minor = along_w if w < h else across
    return (float(cu), float(cv)), max(w, h) / 2.0, min(w, h) / 2.0, minor


def _subsample(uv: Array, k: int) -> Array:
    """At most ``k`` of the (N, 2) pixels, evenly spread over their order."""
    uv = np.asarray(uv, dtype=float)
    if len(uv) <= k:
        return uv
    return uv[np.linspace(0, len(uv) - 1, k).astype(int)]


def _cross_rows(a: Array, b: Array) -> Array:
    """Row-wise cross products of two (D, 3) arrays (np.cross's formula, without its overhead)."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


def _huber_cost(r: Array, scale: float) -> float:
    a = np.abs(r) / (_HUBER_K * scale)
    return float(np.sum(np.where(a <= 1.0, a * a, 2.0 * a - 1.0)))
