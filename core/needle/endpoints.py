"""The needle's endpoints: a hidden end put back, and the tip told from the swage end.

Where a jaw hides one end, the known half-circle arc puts that end back
(:func:`complete_arc`). The thread is attached at the swage end, so the endpoint whose image
projection is nearer to the thread (the segmentation's thread channel) is the swage end: the
thread starts there and touches it, while elsewhere it can only pass by. The normal's sign
then follows the needle model's convention (``core.needle.pose``).

The robot knows one more cue the images may lack: which end its own grasp holds (g2 takes
the tip at the extraction, g1 the swage end at the handover). :class:`HeldEnd` says so, and
:func:`with_held_end` adds it to a measurement's thread evidence in the same form.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from core.camera import Intrinsics
from core.geometry import Array
from core.needle.circle import CircleFit, angle_on, circle_at
from core.needle.pose import state_vector

ARC_TOLERANCE_RAD = 0.15  # a visible arc this close to the needle's is the whole needle
_JAW_SHARE = 0.1  # gripper pixels on this share of the disc past an arc's end hide the rest
_WEAK_EVIDENCE = 0.3  # how sure "the thread went in where an instrument hides an end" is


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


def complete_arc(
    fit: CircleFit,
    arc_rad: float,
    gripper_mask: NDArray[np.bool_],
    intrinsics: Intrinsics,
    radius_px: float,
    origin_uv: tuple[int, int] = (0, 0),
    tolerance_rad: float = ARC_TOLERANCE_RAD,
    beyond_m: float = 0.0015,
    held_point: Array | None = None,
) -> CircleFit:
    """The ends of a needle of known arc (a half circle in the paper), seen partly hidden.

    A visible arc as long as the needle's is centred on the needle: its ends move to the
    middle -/+ half the arc, which cancels equal errors at both ends. A shorter one is
    hidden where a jaw lies on (at least :data:`_JAW_SHARE` of) the disc of ``radius_px``
    around the points one to three times ``beyond_m`` past an end (the segmentation's
    gripper pixels where the wire would continue): hidden at one end, that end is put one
    arc length from the other; at both ends, the arc is centred (each end gets half of what
    is missing). Otherwise (no jaw at either end, or a longer arc) the fit is returned as
    it is. ``held_point`` (3,): where one end is known to be held (left frame, m;
    :class:`HeldEnd`: the robot's own grasp, or the tissue it left the tip in), if it is:
    one thing holds the needle there, so where both ends look hidden only the end nearer
    that point is (measured in trials: a shadow's edge beside the free end, read as
    gripper, centred the arc and put both ends 9 degrees off).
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
        if ha and hb and held_point is not None:
            ha = bool(np.linalg.norm(fit.end_a - held_point) <= np.linalg.norm(fit.end_b - held_point))
            hb = not ha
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


@dataclass(frozen=True)
class HeldEnd:
    """Something holds the needle near one of its ends, known from the robot's own actions
    (not from the images): a jaw's grasp (``point_left``: its grasp point through the arm's
    registration), or the tissue the robot left the needle in (the point: where the tip went
    out). ``point_left`` (3,) is in the left camera frame (m); ``end`` is the end held there."""

    point_left: Array
    end: Literal["tip", "swage"]


def held_end_evidence(circle: CircleMeasurement, held: HeldEnd) -> float:
    """How far ``held`` agrees with the labels of ``circle``, in [-1, 1], in the thread cue's
    form: (d_far - d_near) / (d_far + d_near) with d the distances (3D) from ``held``'s point
    of the end the labels say is held and of the other one. Near 1 when the labelled end is
    at the point and the other a chord away; near 0 when the point is midway (no evidence)."""
    held_p, other_p = (circle.tip, circle.swage) if held.end == "tip" else (circle.swage, circle.tip)
    d_held = float(np.linalg.norm(held_p - held.point_left))
    d_other = float(np.linalg.norm(other_p - held.point_left))
    return (d_other - d_held) / max(d_other + d_held, 1e-12)


def with_held_end(circle: CircleMeasurement, held: HeldEnd) -> CircleMeasurement:
    """``circle`` with ``held``'s evidence (:func:`held_end_evidence`) added to its thread
    evidence (clipped to [-1, 1]); relabelled (tip and swage swapped, the normal reversed) when
    the sum says the labels were the wrong way round."""
    ev = float(np.clip(circle.swage_evidence + held_end_evidence(circle, held), -1.0, 1.0))
    if ev >= 0.0:
        return dataclasses.replace(circle, swage_evidence=ev)
    return dataclasses.replace(circle, tip=circle.swage, swage=circle.tip, normal=-circle.normal, swage_evidence=-ev)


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
