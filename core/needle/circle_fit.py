"""One needle measurement from its pointcloud: RANSAC plane, 3D circle, endpoints, tip/swage.

The paper's circle fit (from STITCH 1.0): a RANSAC plane removes pointcloud outliers and
gives the needle's normal; the plane inliers projected onto the plane give the circle's
centre and radius; the endpoints are the two farthest points along the arc. Additions that
make it sub-millimetre:

* the needle radius is known (the paper's assumption), so the in-plane fit has only the
  centre to find, and a RANSAC over circles of that radius picks the inliers first;
* the circle is then refined against the centre lines of *both* images (sub-pixel curves,
  unlike the matcher's disparity where the wire runs along the epipolar lines), from more
  starts where the pointcloud's circle is poor (circles read off the images' ellipses), with
  stray mask pixels trimmed;
* where a jaw hides one end, the known half-circle arc puts that end back.

Tip versus swage: the thread is attached at the swage end, so the endpoint whose image
projection is nearer to the thread (the segmentation's thread channel) is the swage end:
the thread starts there and touches it, while elsewhere it can only pass by. The normal's
sign then follows the needle model's convention (``core.needle.pose``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from core.camera import Intrinsics
from core.fitting import fit_plane_ransac
from core.geometry import Array, normalize
from core.needle.pose import state_vector

_GN_ITERATIONS = 8
_HUBER_K = 2.0  # residuals beyond 2 sigma get linearly (not quadratically) growing cost
_MAX_PIXELS = 160  # skeleton pixels per image used by the stereo refinement
_MIN_FIT_PIXELS = 6  # fewer pixels in an image fit no ellipse and refine no circle
ARC_TOLERANCE_RAD = 0.15  # a visible arc this close to the needle's is the whole needle
_JAW_SHARE = 0.1  # gripper pixels on this share of the disc past an arc's end hide the rest
_WEAK_EVIDENCE = 0.3  # how sure "the thread went in where an instrument hides an end" is
_SHORT_ARC = 0.75  # seen over less of its arc, a needle's circle is refined from every start


@dataclass(frozen=True)
class CircleMeasurement:
    """One measurement: a needle circle in the left camera frame, endpoints labelled.

    ``swage_evidence`` in [-1, 1]: +1 when all nearby thread pixels sat at the swage end
    chosen here, 0 when there was no thread to tell the ends apart (the labels are a guess).
    """

    center: Array
    normal: Array
    radius_m: float
    tip: Array
    swage: Array
    swage_evidence: float
    n_points: int
    n_inliers: int
    rms_m: float

    @property
    def state(self) -> Array:
        """The paper's 13-D state ``[c, l, r, n, radius]`` (l = tip, r = swage), ``(13,)``."""
        return state_vector(self.center, self.tip, self.swage, self.normal, self.radius_m)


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
    """Two unit vectors (e1, e2) with e1 x e2 = normal: the plane's 2D coordinate axes."""
    n = normalize(normal)
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = normalize(_cross(helper, n))
    return e1, _cross(n, e1)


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
    D = P[None, :, :] - centre[:, None, :]
    h = np.einsum("hnk,hk->hn", D, n)
    radial = np.linalg.norm(D - h[..., None] * n[:, None, :], axis=2) - radius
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


def complete_arc(
    fit: CircleFit,
    arc_rad: float,
    gripper_mask: NDArray[np.bool_],
    intrinsics: Intrinsics,
    radius_px: float,
    origin_uv: tuple[int, int] = (0, 0),
    tolerance_rad: float = ARC_TOLERANCE_RAD,
    beyond_m: float = 0.0015,
) -> CircleFit:
    """The ends of a needle of known arc (a half circle in the paper), seen partly hidden.

    A visible arc as long as the needle's is centred on the needle: its ends move to the
    middle -/+ half the arc, which cancels equal errors at both ends. A shorter one is
    hidden where a jaw lies on (at least :data:`_JAW_SHARE` of) the disc of ``radius_px``
    around the points one to three times ``beyond_m`` past an end (the segmentation's
    gripper pixels where the wire would continue): hidden at one end, that end is put one
    arc length from the other; at both ends, the arc is centred (each end gets half of what
    is missing). Otherwise (no jaw at either end, or a longer arc) the fit is returned as
    it is.
    """
    c, n, r = fit.center, fit.normal, fit.radius_m
    ta = angle_on(c, n, fit.end_a)
    extent = float(np.mod(angle_on(c, n, fit.end_b) - ta, 2 * np.pi))
    if abs(extent - arc_rad) <= tolerance_rad:
        mid = ta + extent / 2.0
        ta, tb = mid - arc_rad / 2.0, mid + arc_rad / 2.0
    elif extent < arc_rad:
        # Where the wire would go on past each end, one to three times beyond_m (a wire
        # held at its end runs on between the jaw's fingers, or dark in their shadow,
        # before the jaw shows): a jaw there hides it.
        disc = np.pi * radius_px**2

        def jaw_past(t0: float, sign: float) -> bool:
            pts = np.stack([circle_at(c, n, r, t0 + sign * k * beyond_m / r) for k in (1, 2, 3)])
            return any(mask_pixels_near(gripper_mask, p, radius_px, origin_uv) >= _JAW_SHARE * disc
                       for p in intrinsics.project(pts))

        ha, hb = jaw_past(ta, -1.0), jaw_past(ta + extent, 1.0)
        if not (ha or hb):
            return fit
        tb = ta + extent
        if ha and hb:
            ta, tb = ta - (arc_rad - extent) / 2.0, tb + (arc_rad - extent) / 2.0
        elif ha:
            ta = tb - arc_rad
        else:
            tb = ta + arc_rad
        return dataclasses.replace(fit, end_a=circle_at(c, n, r, ta), end_b=circle_at(c, n, r, tb),
                                   hidden_a=ha, hidden_b=hb)
    else:
        return fit
    return dataclasses.replace(fit, end_a=circle_at(c, n, r, ta), end_b=circle_at(c, n, r, tb))


def mask_pixels_near(
    mask: NDArray[np.bool_], uv: Array, radius_px: float, origin_uv: tuple[int, int] = (0, 0)
) -> int:
    """Number of mask pixels within ``radius_px`` of pixel ``uv`` (mask offset by origin)."""
    if not np.all(np.isfinite(uv)):
        return 0
    u = uv[0] - origin_uv[0]
    v = uv[1] - origin_uv[1]
    h, w = mask.shape
    r = int(np.ceil(radius_px))
    u0, u1 = max(int(u) - r, 0), min(int(u) + r + 1, w)
    v0, v1 = max(int(v) - r, 0), min(int(v) + r + 1, h)
    if u0 >= u1 or v0 >= v1:
        return 0
    vv, uu = np.mgrid[v0:v1, u0:u1]
    near = (uu - u) ** 2 + (vv - v) ** 2 <= radius_px**2
    return int(np.count_nonzero(mask[v0:v1, u0:u1] & near))


def distance_to_mask(mask: NDArray[np.bool_], uv: Array, origin_uv: tuple[int, int], cap_px: float) -> float:
    """Distance in px from pixel ``uv`` to the nearest mask pixel, at most ``cap_px``."""
    h, w = mask.shape
    u, v = int(round(uv[0] - origin_uv[0])), int(round(uv[1] - origin_uv[1]))
    if not (np.all(np.isfinite(uv)) and 0 <= u < w and 0 <= v < h) or not mask.any():
        return float(cap_px)
    r = int(np.ceil(cap_px))
    sub = mask[max(v - r, 0) : v + r + 1, max(u - r, 0) : u + r + 1]
    ys, xs = np.nonzero(sub)
    if len(ys) == 0:
        return float(cap_px)
    d = np.hypot(xs + max(u - r, 0) - u, ys + max(v - r, 0) - v).min()
    return float(min(d, cap_px))


def label_tip_and_swage(
    fit: CircleFit,
    thread_mask: NDArray[np.bool_],
    intrinsics: Intrinsics,
    radius_px: float,
    origin_uv: tuple[int, int] = (0, 0),
    far_radius_px: float | None = None,
    gripper_mask: NDArray[np.bool_] | None = None,
    seen_ends: tuple[Array, Array] | None = None,
) -> CircleMeasurement:
    """Tell the tip from the swage end by the thread in the left image.

    The thread *starts* at the swage end, touching it, while elsewhere it may only pass
    by: the end nearer to a thread pixel (distances capped at ``radius_px``) is the swage
    end; ``swage_evidence`` is then (d_tip - d_swage) / (d_tip + d_swage). A thread that
    crosses the ring of ``radius_px`` around an end twice passes by that end and is no
    evidence there.

    An instrument can hide the swage end and the thread's first millimetres with it: the
    thread then comes out from under the instrument. When no thread starts near either
    end, weaker cues decide, in this order, each with evidence :data:`_WEAK_EVIDENCE`: the
    one end :func:`complete_arc` found hidden behind a jaw; the one end an instrument
    touches (``gripper_mask`` pixels on :data:`_JAW_SHARE` of the disc of ``radius_px``);
    else the thread distances capped at ``far_radius_px`` (e.g. the needle's radius),
    counting half. The normal is signed so that the arc runs counter-clockwise about it
    from the tip to the swage.

    ``seen_ends`` are where the visible arc ended (``end_a``'s first) before
    :func:`complete_arc` put a hidden end back: a thread comes out from under the jaw
    there, so the cues are read at those points.
    """
    uv = intrinsics.project(np.stack(seen_ends if seen_ends is not None else (fit.end_a, fit.end_b)))
    d = [distance_to_mask(thread_mask, p, origin_uv, radius_px) for p in uv]
    d = [radius_px if di < radius_px and thread_passes_by(thread_mask, p, radius_px, origin_uv) else di
         for di, p in zip(d, uv)]
    disc = np.pi * radius_px**2
    touching = [gripper_mask is not None
                and mask_pixels_near(gripper_mask, p, radius_px, origin_uv) >= _JAW_SHARE * disc
                for p in uv]
    if min(d) < radius_px:
        evidence = (d[0] - d[1]) / (d[0] + d[1])
    elif fit.hidden_a != fit.hidden_b:
        evidence = _WEAK_EVIDENCE if fit.hidden_b else -_WEAK_EVIDENCE
    elif touching[0] != touching[1]:
        evidence = _WEAK_EVIDENCE if touching[1] else -_WEAK_EVIDENCE
    elif far_radius_px is not None and far_radius_px > radius_px:
        fa, fb = (distance_to_mask(thread_mask, p, origin_uv, far_radius_px) for p in uv)
        evidence = 0.5 * (fa - fb) / (fa + fb) if fa + fb > 0 else 0.0
    else:
        evidence = 0.0
    if evidence >= 0:  # end_b is the swage: tip -> swage is counter-clockwise about +normal
        tip, swage, n, ev = fit.end_a, fit.end_b, fit.normal, evidence
    else:
        tip, swage, n, ev = fit.end_b, fit.end_a, -fit.normal, -evidence
    return CircleMeasurement(
        fit.center, n, fit.radius_m, tip, swage, float(ev), fit.n_points, fit.n_inliers, fit.rms_m
    )


def thread_passes_by(
    thread_mask: NDArray[np.bool_], uv: Array, ring_px: float, origin_uv: tuple[int, int] = (0, 0)
) -> bool:
    """Whether the thread crosses the ring of ``ring_px`` around pixel ``uv`` twice or more.

    A thread that starts at a point leaves its ring once; one that passes by enters and
    leaves it.
    """
    t = np.linspace(0.0, 2 * np.pi, 64, endpoint=False)
    u = np.rint(uv[0] - origin_uv[0] + ring_px * np.cos(t)).astype(int)
    v = np.rint(uv[1] - origin_uv[1] + ring_px * np.sin(t)).astype(int)
    h, w = thread_mask.shape
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    on = np.zeros(len(t), bool)
    on[inside] = thread_mask[v[inside], u[inside]]
    runs = int(np.count_nonzero(on & ~np.roll(on, 1)))
    return runs >= 2


def _subsample(uv: Array, k: int) -> Array:
    """At most ``k`` of the (N, 2) pixels, evenly spread over their order."""
    uv = np.asarray(uv, dtype=float)
    if len(uv) <= k:
        return uv
    return uv[np.linspace(0, len(uv) - 1, k).astype(int)]


def _huber_cost(r: Array, scale: float) -> float:
    a = np.abs(r) / (_HUBER_K * scale)
    return float(np.sum(np.where(a <= 1.0, a * a, 2.0 * a - 1.0)))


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
    c0, n0 = c, n
    uv_l, uv_r = _subsample(uv_left, _MAX_PIXELS), _subsample(uv_right, _MAX_PIXELS)
    uv = np.vstack([uv_l, uv_r])
    offset = np.zeros((len(uv), 3))
    offset[len(uv_l):, 0] = baseline_m
    t_dense = np.linspace(0.0, 2 * np.pi, 720, endpoint=False)
    h = np.array([1e-6, 1e-6, 1e-6, 1e-5, 1e-5])
    for _ in range(iterations):
        e1, e2 = plane_basis(n)
        P = circle_at(c, n, radius, t_dense)
        if np.any(P[:, 2] <= 0.0):
            break  # stepped behind the camera (projection NaN): diverged, checked below
        t = np.concatenate([
            t_dense[cKDTree(K.project(P)).query(uv_l)[1]],
            t_dense[cKDTree(K.project(P - [baseline_m, 0.0, 0.0])).query(uv_r)[1]],
        ])
        cos_t, sin_t = np.cos(t)[None, :, None], np.sin(t)[None, :, None]

        def residuals(deltas: Array) -> Array:
            """(D, M) point-to-tangent residuals, px, for D parameter changes (D, 5)."""
            nn = n + deltas[:, 3:4] * e1 + deltas[:, 4:5] * e2
            nn /= np.linalg.norm(nn, axis=1, keepdims=True)
            a1 = e1 - (nn @ e1)[:, None] * nn
            a1 /= np.linalg.norm(a1, axis=1, keepdims=True)
            a2 = np.cross(nn, a1)
            X = (c + deltas[:, :3])[:, None, :] + radius * (cos_t * a1[:, None] + sin_t * a2[:, None]) - offset
            T = -sin_t * a1[:, None] + cos_t * a2[:, None]
            Z = X[..., 2]
            u = K.fx * X[..., 0] / Z + K.cx
            v = K.fy * X[..., 1] / Z + K.cy
            du = K.fx * (T[..., 0] * Z - X[..., 0] * T[..., 2])
            dv = K.fy * (T[..., 1] * Z - X[..., 1] * T[..., 2])
            norm = np.maximum(np.hypot(du, dv), 1e-18)
            return ((uv[:, 0] - u) * -dv + (uv[:, 1] - v) * du) / norm

        R = residuals(np.vstack([np.zeros(5), np.diag(h)]))
        r0 = R[0]
        scale = max(1.4826 * np.median(np.abs(r0)), 0.3)
        a = np.abs(r0) / (_HUBER_K * scale)
        w = np.sqrt(np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-12)))
        J = ((R[1:] - r0) / h[:, None]).T
        step, *_ = np.linalg.lstsq(J * w[:, None], -r0 * w, rcond=None)
        cost0 = _huber_cost(r0, scale)
        for _ in range(4):  # backtrack: a wrong pairing must not throw the circle away
            if _huber_cost(residuals(step[None])[0], scale) < cost0:
                break
            step = step / 2.0
        else:
            break
        n = normalize(n + step[3] * e1 + step[4] * e2)
        c = c + step[:3]
        if np.linalg.norm(step[:3]) < 2e-6 and np.linalg.norm(step[3:]) < 2e-5:  # 2 um, 0.001 deg
            break
    if (np.linalg.norm(c - c0) > radius / 2 or abs(n @ n0) < np.cos(np.radians(25.0))
            or c[2] <= radius):
        c, n = c0, n0  # diverged (nothing in the images matched): keep the pointcloud fit
    return c, n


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


def arc_coverage(angles: Array, arc_rad: float, bin_rad: float = np.radians(6.0)) -> float:
    """Share of an arc of ``arc_rad`` that the angles (radians) occupy, in bins of ``bin_rad``."""
    if len(angles) == 0:
        return 0.0
    bins = np.unique(np.floor(np.mod(angles, 2 * np.pi) / bin_rad))
    return float(min(len(bins) * bin_rad / arc_rad, 1.0))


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
    if best.median > restart_px or short:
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
