"""Circle primitives in 3D: plane bases, points at angles, arcs and their ends, 2D fits.

The shared vocabulary of the needle measurement (``core.needle.circle_3d``,
``core.needle.image_refine``, ``core.needle.endpoints``, ``core.needle.tip``): a circle is a
centre ``c`` (3,), a unit normal ``n`` (3,) and a radius ``r`` in metres; angles about it are
measured in ``plane_basis(n)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.geometry import Array, normalize

_GN_ITERATIONS = 8


@dataclass(frozen=True)
class CircleFit:
    """A 3D circle with the visible arc's two ends; ``normal`` is the plane's, sign unset.

    Seen from ``+normal`` the visible arc runs counter-clockwise from ``end_a`` to ``end_b``.
    """

    center: Array
    normal: Array
    radius_m: float
    end_a: Array
    end_b: Array
    n_points: int
    n_inliers: int
    rms_m: float
    hidden_a: bool = False  # the end was put back behind a jaw (:func:`complete_arc`)
    hidden_b: bool = False


def _cross(a: Array, b: Array) -> Array:
    """Cross product of two (3,) vectors (np.cross costs ~10x more at this size)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def plane_basis(normal: Array) -> tuple[Array, Array]:
    """Two unit vectors (e1, e2) with e1 x e2 = normal: the plane's 2D coordinate axes.

    In plain floats: the refinements call it every iteration, and numpy's overhead on
    3-vectors is most of its cost. Raises ValueError on a zero-length normal.
    """
    x, y, z = (float(v) for v in np.asarray(normal, dtype=float).reshape(3))
    s = math.sqrt(x * x + y * y + z * z)
    if not s >= 1e-12:
        raise ValueError("cannot normalize a zero-length vector")
    x, y, z = x / s, y / s, z / s
    # e1 = helper x n, helper the x axis (or y where n is near it)
    a, b, c = (0.0, -z, y) if abs(x) < 0.9 else (z, 0.0, -x)
    s = math.sqrt(a * a + b * b + c * c)
    a, b, c = a / s, b / s, c / s
    return np.array([a, b, c]), np.array([y * c - z * b, z * a - x * c, x * b - y * a])


def fit_circle_2d(xy: Array, radius: float | None = None) -> tuple[Array, float]:
    """Geometric least-squares circle of (N, 2) points: (centre (2,), radius).

    Starts from the algebraic (Kasa) fit and refines the orthogonal distances with
    Gauss-Newton; with ``radius`` given only the centre is fitted.
    """
    x, y = xy[:, 0], xy[:, 1]
    A = np.column_stack([2 * x, 2 * y, np.ones(len(xy))])
    sol, *_ = np.linalg.lstsq(A, x * x + y * y, rcond=None)
    c = sol[:2]
    r = float(np.sqrt(max(sol[2] + c @ c, 1e-18)))
    if radius is not None:
        r = float(radius)
    for _ in range(_GN_ITERATIONS):
        d = xy - c
        dist = np.linalg.norm(d, axis=1)
        dist = np.maximum(dist, 1e-12)
        res = dist - r
        J = -d / dist[:, None]
        if radius is None:
            J = np.column_stack([J, -np.ones(len(xy))])
        step, *_ = np.linalg.lstsq(J, -res, rcond=None)
        c = c + step[:2]
        if radius is None:
            r = float(r + step[2])
        if np.linalg.norm(step) < 1e-9:
            break
    return c, r


def arc_ends(angles: Array) -> tuple[float, float]:
    """The visible arc's ends (start, end) in radians from point angles about the centre.

    The two farthest points along the arc bound its largest angular gap; the arc runs
    counter-clockwise from ``start`` to ``end`` (``end`` may exceed ``start`` by up to 2 pi).
    """
    a = np.sort(np.mod(angles, 2 * np.pi))
    gaps = np.diff(np.concatenate([a, [a[0] + 2 * np.pi]]))
    g = int(np.argmax(gaps))
    start = a[(g + 1) % len(a)]
    end = a[g]
    if end < start:
        end += 2 * np.pi
    return float(start), float(end)


def within_arc(angles: Array, arc_rad: float) -> Array:
    """The angles inside the ``arc_rad`` window that holds most of them.

    A needle shows at most its own arc; pixels beyond it (thread taken for wire next to the
    swage, a glint) would stretch the farthest-points rule past the needle's ends.
    """
    a = np.sort(np.mod(np.asarray(angles, dtype=float), 2 * np.pi))
    if len(a) == 0:
        return a
    ext = np.concatenate([a, a + 2 * np.pi])
    counts = np.searchsorted(ext, a + arc_rad, side="right") - np.arange(len(a))
    i = int(np.argmax(counts))
    return ext[i : i + int(counts[i])]


def circle_distance(points: Array, c: Array, n: Array, r: float) -> Array:
    """(N,) 3D distances of (N, 3) points to the circle (centre c, unit normal n, radius r)."""
    d = np.asarray(points, dtype=float) - c
    h = d @ n
    radial = np.linalg.norm(d - np.outer(h, n), axis=1) - r
    return np.sqrt(h * h + radial * radial)


def circle_at(c: Array, n: Array, r: float, t: float | Array) -> Array:
    """The point at angle ``t`` (radians, in ``plane_basis(n)``) of a 3D circle: (3,) for
    one angle, (N, 3) for (N,) angles."""
    e1, e2 = plane_basis(n)
    t = np.asarray(t, dtype=float)[..., None]
    return c + r * (np.cos(t) * e1 + np.sin(t) * e2)


def angle_on(c: Array, n: Array, p: Array) -> float:
    """Angle of point ``p`` about the circle's centre, in ``plane_basis(n)``."""
    e1, e2 = plane_basis(n)
    return float(np.arctan2((p - c) @ e2, (p - c) @ e1))


def circle_from_angles(
    c: Array, n: Array, r: float, angles: Array, n_points: int, n_inliers: int, rms: float
) -> CircleFit:
    """A :class:`CircleFit` whose ends are the two farthest of ``angles`` along the arc."""
    start, end = arc_ends(angles)
    return CircleFit(c, n, r, circle_at(c, n, r, start), circle_at(c, n, r, end),
                     n_points, n_inliers, rms)


def arc_coverage(angles: Array, arc_rad: float, bin_rad: float = np.radians(6.0)) -> float:
    """Share of an arc of ``arc_rad`` that the angles (radians) occupy, in bins of ``bin_rad``."""
    if len(angles) == 0:
        return 0.0
    bins = np.unique(np.floor(np.mod(angles, 2 * np.pi) / bin_rad))
    return float(min(len(bins) * bin_rad / arc_rad, 1.0))
