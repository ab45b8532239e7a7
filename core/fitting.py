"""Robust model fitting: RANSAC planes and lines, projections and point-plane distances.

Used by the 3D suture alignment (pad and wound-top planes, the wound centre line) and by the
needle pose estimator (the needle plane). Every fit is a vectorised numpy RANSAC driven by a
passed ``numpy.random.Generator`` (so a seed reproduces it bit for bit, which Open3D's
multi-threaded ``segment_plane`` does not promise, and importing Open3D alone costs ~1.4 s
here), scored by MSAC (inliers weighted by their residual, so among hypotheses with equal
support the tighter one wins) on a random subset of at most a few thousand points, and then
refined by total least squares on all the inliers.

Shapes: points are ``(N, 3)`` (lines also accept ``(N, 2)``); units are whatever the points
are in (metres throughout stitch), thresholds in the same unit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core.geometry import Array

IndexArray = NDArray[np.intp]

# Hypotheses are scored in chunks so that (chunk x N) distance matrices stay small.
_CHUNK_ELEMS = 1_000_000
# Hypotheses are ranked on at most this many points (see _score_set).
_SCORE_POINTS = 4000
# Hypotheses are scored this many at a time, checking after each batch whether enough have
# been (see _msac_select), at a chance below _MISS_PROBABILITY of missing every good sample.
_ADAPTIVE_CHUNK = 8
_MISS_PROBABILITY = 1e-8
# Refit-then-reselect rounds after RANSAC (converges in 1-2 for inlier sets this size).
_REFINE_ROUNDS = 3


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class PlaneFit:
    """Plane ``normal . (x - point) = 0``; ``inliers`` index the fitted points.

    ``point`` is the inlier centroid, ``normal`` a unit vector, ``rms`` the root-mean-square
    orthogonal residual of the inliers.
    """

    point: Array
    normal: Array
    inliers: IndexArray
    rms: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "point", _frozen(np.asarray(self.point, dtype=float)))
        object.__setattr__(self, "normal", _frozen(np.asarray(self.normal, dtype=float)))
        object.__setattr__(self, "inliers", _frozen(np.asarray(self.inliers, dtype=np.intp)))

    @property
    def offset(self) -> float:
        """d in ``normal . x + d = 0``."""
        return float(-self.normal @ self.point)

    def signed_distance(self, points: Array) -> Array:
        """(N,) signed distances of (N, 3) points (positive on the normal's side)."""
        return point_plane_distance(points, self)

    def project(self, points: Array) -> Array:
        """(N, 3) orthogonal projections onto the plane."""
        return project_to_plane(points, self)

    def facing(self, viewpoint: Array) -> "PlaneFit":
        """The same plane with its normal flipped, if needed, to point towards ``viewpoint``."""
        if float(self.normal @ (np.asarray(viewpoint, dtype=float) - self.point)) >= 0:
            return self
        return PlaneFit(self.point, -self.normal, self.inliers, self.rms)


@dataclass(frozen=True, eq=False)
class LineFit:
    """Line ``point + t * direction``; ``inliers`` index the fitted points.

    ``point`` is the inlier centroid, ``direction`` a unit vector (sign: its largest-magnitude
    component is positive, so a fit is reproducible), ``rms`` the inliers' RMS distance.
    """

    point: Array
    direction: Array
    inliers: IndexArray
    rms: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "point", _frozen(np.asarray(self.point, dtype=float)))
        object.__setattr__(self, "direction", _frozen(np.asarray(self.direction, dtype=float)))
        object.__setattr__(self, "inliers", _frozen(np.asarray(self.inliers, dtype=np.intp)))

    def parameters(self, points: Array) -> Array:
        """(N,) line coordinates t of the points' orthogonal projections."""
        return (np.asarray(points, dtype=float) - self.point) @ self.direction

    def at(self, t: Array) -> Array:
        """(N, D) points at line coordinates t."""
        return self.point + np.asarray(t, dtype=float).reshape(-1, 1) * self.direction

    def distance(self, points: Array) -> Array:
        """(N,) orthogonal distances of points to the line."""
        return point_line_distance(points, self)


def point_plane_distance(points: Array, plane: PlaneFit) -> Array:
    """(N,) signed distances of (N, 3) points to a plane (positive on the normal's side)."""
    return (np.asarray(points, dtype=float) - plane.point) @ plane.normal


def project_to_plane(points: Array, plane: PlaneFit) -> Array:
    """(N, 3) orthogonal projections of (N, 3) points onto a plane."""
    P = np.asarray(points, dtype=float)
    return P - np.outer(point_plane_distance(P, plane), plane.normal)


def point_line_distance(points: Array, line: LineFit) -> Array:
    """(N,) orthogonal distances of (N, D) points to a line."""
    R = np.asarray(points, dtype=float) - line.point
    return np.linalg.norm(R - np.outer(R @ line.direction, line.direction), axis=1)


def fit_plane_lstsq(points: Array) -> tuple[Array, Array, float]:
    """Total-least-squares plane of (N >= 3, 3) points: (centroid, unit normal, rms)."""
    P = _check_points(points, dims=(3,), min_n=3, what="plane")
    c = P.mean(axis=0)
    _, s, Vt = np.linalg.svd(P - c, full_matrices=False)
    _check_spread(s, rank=2, what="plane")
    return c, Vt[2], float(s[2] / np.sqrt(len(P)))


def fit_line_lstsq(points: Array) -> tuple[Array, Array, float]:
    """Total-least-squares line of (N >= 2, D) points: (centroid, unit direction, rms)."""
    P = _check_points(points, dims=(2, 3), min_n=2, what="line")
    c = P.mean(axis=0)
    _, s, Vt = np.linalg.svd(P - c, full_matrices=False)
    _check_spread(s, rank=1, what="line")
    rms = float(np.sqrt(np.sum(s[1:] ** 2) / len(P)))
    return c, _canonical_sign(Vt[0]), rms


def fit_plane_ransac(
    points: Array,
    threshold_m: float,
    iterations: int,
    rng: np.random.Generator,
) -> PlaneFit:
    """RANSAC plane of (N, 3) points: inliers lie within ``threshold_m`` of it.

    Raises ``ValueError`` for fewer than 3 points, non-finite points, a non-positive
    threshold, or points that do not span a plane (all coincident or collinear).
    """
    P = _check_points(points, dims=(3,), min_n=3, what="plane")
    _check_ransac_args(threshold_m, iterations)
    c0 = P.mean(axis=0)
    _check_spread(np.linalg.svd(P - c0, compute_uv=False), rank=2, what="plane")

    samples = rng.integers(0, len(P), size=(iterations, 3))
    a, b, c = P[samples[:, 0]], P[samples[:, 1]], P[samples[:, 2]]
    n = np.cross(b - a, c - a)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-12 * max(1.0, float(np.abs(P).max())) ** 2
    if not np.any(ok):
        raise ValueError("plane RANSAC: every sample was degenerate (collinear points)")
    normals = n[ok] / norm[ok, None]
    anchors = a[ok]

    offsets = np.sum(normals * anchors, axis=1)

    S = _score_set(P, rng)

    def residuals(i0: int, i1: int) -> Array:
        return np.abs(S @ normals[i0:i1].T - offsets[i0:i1]).T

    best = _msac_select(residuals, len(normals), len(S), threshold_m, 3)
    d = np.abs((P - anchors[best]) @ normals[best])
    inliers = np.flatnonzero(d <= threshold_m)
    for _ in range(_REFINE_ROUNDS):
        if len(inliers) < 3:
            break
        centroid, normal, _ = _lstsq_plane_or_none(P[inliers])
        if normal is None:
            break
        new = np.flatnonzero(np.abs((P - centroid) @ normal) <= threshold_m)
        if len(new) < 3 or np.array_equal(new, inliers):
            break
        inliers = new
    centroid, normal, _ = _lstsq_plane_or_none(P[inliers])
    if normal is None:
        raise ValueError("plane RANSAC: the inliers do not span a plane")
    rms = float(np.sqrt(np.mean(((P[inliers] - centroid) @ normal) ** 2)))
    return PlaneFit(centroid, normal, inliers, rms)


def fit_line_ransac(
    points: Array,
    threshold: float,
    iterations: int,
    rng: np.random.Generator,
) -> LineFit:
    """RANSAC line of (N, D) points (D = 2 or 3): inliers lie within ``threshold`` of it.

    Raises ``ValueError`` for fewer than 2 points, non-finite points, a non-positive
    threshold, or all points coincident.
    """
    P = _check_points(points, dims=(2, 3), min_n=2, what="line")
    _check_ransac_args(threshold, iterations)
    c0 = P.mean(axis=0)
    _check_spread(np.linalg.svd(P - c0, compute_uv=False), rank=1, what="line")

    samples = rng.integers(0, len(P), size=(iterations, 2))
    a, b = P[samples[:, 0]], P[samples[:, 1]]
    u = b - a
    norm = np.linalg.norm(u, axis=1)
    ok = norm > 1e-12 * max(1.0, float(np.abs(P).max()))
    if not np.any(ok):
        raise ValueError("line RANSAC: every sample was degenerate (coincident points)")
    dirs = u[ok] / norm[ok, None]
    anchors = a[ok]

    S = _score_set(P, rng)

    def residuals(i0: int, i1: int) -> Array:
        R = S[None, :, :] - anchors[i0:i1, None, :]
        t = np.einsum("hnk,hk->hn", R, dirs[i0:i1])
        sq = np.einsum("hnk,hnk->hn", R, R) - t * t
        return np.sqrt(np.maximum(sq, 0.0))

    best = _msac_select(residuals, len(dirs), len(S), threshold, 2)
    line = LineFit(anchors[best], dirs[best], np.arange(0), 0.0)
    inliers = np.flatnonzero(point_line_distance(P, line) <= threshold)
    for _ in range(_REFINE_ROUNDS):
        if len(inliers) < 2:
            break
        c, v = _lstsq_line_or_none(P[inliers])
        if v is None:
            break
        new = np.flatnonzero(point_line_distance(P, LineFit(c, v, inliers, 0.0)) <= threshold)
        if len(new) < 2 or np.array_equal(new, inliers):
            break
        inliers = new
    c, v = _lstsq_line_or_none(P[inliers])
    if v is None:
        raise ValueError("line RANSAC: the inliers are all one point")
    fit = LineFit(c, v, inliers, 0.0)
    rms = float(np.sqrt(np.mean(point_line_distance(P[inliers], fit) ** 2)))
    return LineFit(c, v, inliers, rms)


def _score_set(P: Array, rng: np.random.Generator) -> Array:
    """The points hypotheses are scored on: a seeded random subset of a large set.

    Ranking hypotheses needs far fewer points than the final refinement (which uses them
    all): with 4000 points an inlier fraction is known to about +-1.6 %.
    """
    if len(P) <= _SCORE_POINTS:
        return P
    return P[rng.choice(len(P), size=_SCORE_POINTS, replace=False)]


def _msac_select(residuals, n_hyp: int, n_pts: int, threshold: float, sample_size: int) -> int:
    """Index of the hypothesis with the lowest MSAC cost sum(min(r^2, t^2)) among the first
    ones scored, stopping once enough have been (the adaptive RANSAC rule).

    With w the inlier fraction of the best hypothesis so far (a lower bound on the true
    one), k hypotheses all miss an all-inlier sample with probability (1 - w^m)^k; scoring
    stops when that falls below ``_MISS_PROBABILITY``. On a pad seen at 80 % inliers that is
    ~25 of the plane's 3-point samples instead of all of them. The hypotheses are drawn
    beforehand either way, so the generator's stream (and reproducibility) is unchanged.
    """
    t2 = threshold * threshold
    chunk = max(1, min(_ADAPTIVE_CHUNK, _CHUNK_ELEMS // max(n_pts, 1)))
    costs = np.full(n_hyp, np.inf)
    support = np.zeros(n_hyp, dtype=np.intp)
    for i0 in range(0, n_hyp, chunk):
        i1 = min(n_hyp, i0 + chunk)
        r = residuals(i0, i1)
        costs[i0:i1] = np.minimum(r * r, t2).sum(axis=1)
        support[i0:i1] = np.count_nonzero(r <= threshold, axis=1)
        w = support[int(np.argmin(costs[:i1]))] / max(n_pts, 1)
        if i1 >= _needed_hypotheses(w, sample_size):
            break
    return int(np.argmin(costs))


def _needed_hypotheses(w: float, m: int) -> float:
    """Samples of m points needed so that all miss the inliers (fraction w) with probability
    below ``_MISS_PROBABILITY``."""
    p_good = w**m
    if p_good >= 1.0:
        return 1.0
    if p_good <= 0.0:
        return np.inf
    return float(np.log(_MISS_PROBABILITY) / np.log1p(-p_good))


def _principal_axes(P: Array) -> tuple[Array, Array, Array]:
    """Centroid, singular values (descending) and right singular vectors (rows) of P - c.

    Via the D x D scatter matrix rather than an SVD of the (N, D) data: the same answer
    for well-conditioned data (relative to the points' spread) at a fraction of the cost.
    """
    c = P.mean(axis=0)
    Q = P - c
    evals, evecs = np.linalg.eigh(Q.T @ Q)
    order = np.argsort(evals)[::-1]
    return c, np.sqrt(np.maximum(evals[order], 0.0)), evecs[:, order].T


def _lstsq_plane_or_none(P: Array) -> tuple[Array, Array | None, float]:
    c, s, Vt = _principal_axes(P)
    if s[1] <= 1e-6 * max(s[0], 1e-300):
        return c, None, 0.0
    return c, Vt[2], float(s[2])


def _lstsq_line_or_none(P: Array) -> tuple[Array, Array | None]:
    c, s, Vt = _principal_axes(P)
    if s[0] <= 1e-12:
        return c, None
    return c, _canonical_sign(Vt[0])


def _canonical_sign(v: Array) -> Array:
    return v if v[int(np.argmax(np.abs(v)))] >= 0 else -v


def _check_points(points: Array, dims: tuple[int, ...], min_n: int, what: str) -> Array:
    P = np.asarray(points, dtype=float)
    if P.ndim != 2 or P.shape[1] not in dims:
        want = " or ".join(f"(N, {d})" for d in dims)
        raise ValueError(f"{what} fit: points must be {want}, got shape {P.shape}")
    if len(P) < min_n:
        raise ValueError(f"{what} fit: need at least {min_n} points, got {len(P)}")
    if not np.all(np.isfinite(P)):
        raise ValueError(f"{what} fit: points contain NaN or infinite values")
    return P


def _check_spread(s: Array, rank: int, what: str) -> None:
    """Raise if the centred points' singular values show fewer than ``rank`` directions."""
    if s[0] <= 1e-12 or (rank == 2 and s[1] <= 1e-9 * s[0]):
        shape = "collinear or coincident" if rank == 2 else "coincident"
        raise ValueError(f"{what} fit: degenerate input, the points are {shape}")


def _check_ransac_args(threshold: float, iterations: int) -> None:
    if not np.isfinite(threshold) or threshold <= 0:
        raise ValueError(f"RANSAC threshold must be positive, got {threshold}")
    if iterations < 1:
        raise ValueError(f"RANSAC needs at least one iteration, got {iterations}")
