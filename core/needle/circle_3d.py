"""The paper's circle fit (from STITCH 1.0) on a needle pointcloud.

A RANSAC plane removes pointcloud outliers and gives the needle's normal; the plane inliers
projected onto the plane give the circle's centre and radius; the endpoints are the two
farthest points along the arc. With the needle's radius known (the paper's assumption) the
in-plane fit has only the centre to find, and a RANSAC over circles of that radius picks the
inliers first.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from core.fitting import fit_plane_ransac
from core.geometry import Array
from core.needle.circle import CircleFit, circle_from_angles, fit_circle_2d, plane_basis



def circle_ransac_inliers(
    P: Array, radius: float, threshold_m: float, iterations: int, rng: np.random.Generator
) -> NDArray[np.intp]:
    """Indices of the points near the best circle of about ``radius`` through 3 of them.

    Wrong disparities come in runs (a stretch of wire along the epipolar lines matched at
    the wrong shift), and a plane through the good stretch and a bad one can still collect
    many points; a circle of the known radius cannot, so it selects the inliers first.
    """
    idx = rng.integers(0, len(P), size=(iterations, 3))
    a, b, c = P[idx[:, 0]], P[idx[:, 1]], P[idx[:, 2]]
    ab, ac = b - a, c - a
    axn = np.cross(ab, ac)
    den = 2.0 * np.sum(axn * axn, axis=1)
    ok = den > 1e-18
    centre = a[ok] + (
        np.sum(ac * ac, axis=1)[ok, None] * np.cross(axn[ok], ab[ok])
        + np.sum(ab * ab, axis=1)[ok, None] * np.cross(ac[ok], axn[ok])
    ) / den[ok, None]
    r = np.linalg.norm(centre - a[ok], axis=1)
    good = np.abs(r - radius) < 0.2 * radius
    if not np.any(good):
        return np.arange(len(P))
    centre, n = centre[good], axn[ok][good]
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    # (H, N) heights over each circle's plane and squared distances from its centre, as
    # matrix products (about the points' mean, so nothing large cancels) rather than an
    # (H, N, 3) array of differences
    m = P.mean(axis=0)
    Q, centre = P - m, centre - m
    h = Q @ n.T - np.sum(centre * n, axis=1)
    h = h.T
    d2 = np.sum(Q * Q, axis=1)[None, :] - 2.0 * (centre @ Q.T) + np.sum(centre * centre, axis=1)[:, None]
    radial = np.sqrt(np.maximum(d2 - h * h, 0.0)) - radius
    dist2 = h * h + radial * radial
    cost = np.minimum(dist2, threshold_m**2).sum(axis=1)
    best = int(np.argmin(cost))
    return np.flatnonzero(dist2[best] <= threshold_m**2)


def fit_needle_circle(
    points: Array,
    rng: np.random.Generator,
    radius_m: float | None = None,
    plane_threshold_m: float = 0.0015,
    iterations: int = 200,
) -> CircleFit:
    """The paper's circle fit on an (N, 3) needle pointcloud (left camera frame, metres).

    [known radius: RANSAC circle inliers] -> RANSAC plane -> inliers projected onto the plane
    -> 2D circle (centre; radius too unless ``radius_m`` is known) -> the visible arc's
    two ends. ``n_points`` counts all the points given.
    Raises ``ValueError`` for too few or degenerate points.
    """
    P = np.asarray(points, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) < 10:
        raise ValueError(f"circle fit needs at least 10 points, got shape {P.shape}")
    if radius_m is not None:
        keep = circle_ransac_inliers(P, radius_m, plane_threshold_m, iterations, rng)
        if len(keep) >= 10:
            P = P[keep]
    plane = fit_plane_ransac(P, plane_threshold_m, iterations, rng)
    inl = P[plane.inliers]
    if len(inl) < 10:
        raise ValueError(f"circle fit: only {len(inl)} plane inliers")
    e1, e2 = plane_basis(plane.normal)
    Q = inl - plane.point
    xy = np.column_stack([Q @ e1, Q @ e2])
    c2, r = fit_circle_2d(xy, radius_m)
    if not np.isfinite(r) or r <= 0:
        raise ValueError("circle fit: degenerate circle")
    c = plane.point + c2[0] * e1 + c2[1] * e2
    n = plane.normal
    d = inl - c
    dist = np.abs(np.linalg.norm(d - np.outer(d @ n, n), axis=1) - r)
    rms = float(np.sqrt(np.mean(dist**2 + (d @ n) ** 2)))
    return circle_from_angles(c, n, r, np.arctan2(d @ e2, d @ e1), len(points), len(inl), rms)
