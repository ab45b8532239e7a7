"""Presenting the needle to both cameras before it is measured, as a surgeon would.

At a trial's start g1 holds the needle beside the wound where a person handed it over, a pose
chosen for no camera: with a close camera (a large disparity) the needle there falls partly
off the right image, and its first estimate, the one the whole trial rests on, fails or comes
out weak. So before the needle in g1 is measured, the controller predicts its view and, when
it is poor, g1 first carries the needle where both images see it well.

The prediction needs no estimate: g1 holds the needle somewhere on its wire and every point of
a circle lies within its diameter of any of its points, so the needle lies in the ball of
radius ``2 r`` (``r`` the nominal radius) about g1's grasp point (its measured pose through
the registration). :func:`present_target` searches tool translations (orientation kept, so
the grasp is untouched) in the wound's site frame for the smallest one that puts that whole
ball ``margin_px`` inside both rectified images, keeps it ``clearance_m`` from the wound
ridge (the plan's box: top, width, height, length) or at least no nearer than it was, never
lowers the needle, and ends inside g1's reach. Pure geometry: numpy in, a frozen value out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.camera import StereoRig
from core.control.subtasks import site_frame, translate
from core.control.workspace import Reach
from core.geometry import Array, invert_T
from core.suture_plan import SuturePlan

__all__ = ["PresentParams", "Presentation", "ball_points", "present_target", "ridge_clearance_m", "view_margin_px"]


@dataclass(frozen=True)
class PresentParams:
    """How the needle is presented (metres, pixels).

    ``margin_px``: the needle's ball this far inside each image edge (the wanted view);
    ``trigger_px``: before the first estimate, g1 presents the needle only when its ball comes
    nearer an image edge than this (0: part of it may be outside an image), so a view that
    is good enough is left as it is; ``clearance_m``: from the wound ridge; the search spans
    ``span_m`` (x across, y along, z up of the site frame; z only upwards) in ``step_m`` steps;
    ``min_move_m``: a shorter move is not worth making; ``tries``: presentations per subtask
    (each after the first doubles the wanted margin: a more central view)."""

    margin_px: float = 40.0
    trigger_px: float = 0.0
    clearance_m: float = 0.003
    span_m: tuple[float, float, float] = (0.070, 0.040, 0.050)
    step_m: float = 0.003
    min_move_m: float = 0.001
    tries: int = 2


@dataclass(frozen=True)
class Presentation:
    """Where g1 presents the needle: the tool goal (left frame), the predicted view margin
    before and after (px, the worse image; negative: part of the ball outside), the move (m)."""

    T_left_tool: Array
    margin_before_px: float
    margin_after_px: float
    moved_m: float


def ball_points(reach_m: float, n: int = 48) -> Array:
    """(n, 3) points on the sphere of radius ``reach_m`` about the origin (a Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = math.pi * (3.0 - math.sqrt(5.0)) * k
    s = np.sqrt(1.0 - z * z)
    return reach_m * np.column_stack([s * np.cos(phi), s * np.sin(phi), z])


def view_margin_px(rig: StereoRig, P_left: Array) -> Array:
    """The smallest distance (px) of points ``P_left`` (..., N, 3; left frame) from the edges of
    either rectified image, over the N points: shape (...). Negative where a point falls
    outside an image; ``-inf`` where one lies behind a camera."""
    K = rig.intrinsics
    P = np.asarray(P_left, dtype=float)
    Z = P[..., 2]
    ok = Z > 1e-3
    Zs = np.where(ok, Z, 1.0)
    v = K.fy * P[..., 1] / Zs + K.cy
    worst = np.minimum(v, K.height - 1 - v)
    for x in (P[..., 0], P[..., 0] - rig.baseline_m):  # left image, then right (rectified: shifted)
        u = K.fx * x / Zs + K.cx
        worst = np.minimum(worst, np.minimum(u, K.width - 1 - u))
    worst = np.where(ok, worst, -np.inf)
    return worst.min(axis=-1)


def ridge_clearance_m(plan: SuturePlan, p_left: Array, reach_m: float) -> Array:
    """Distance (m) from the ball of radius ``reach_m`` about each of ``p_left`` (M, 3) to the
    wound ridge as planned (a box: the centre line on its top, ``width_m`` across,
    ``height_m`` down, ``length_m`` along); negative where they overlap."""
    S = site_frame(plan, 1)
    R = S[:3, :3]
    mid = plan.centreline.mean(axis=0)
    half = np.array([0.5 * plan.width_m, 0.5 * plan.length_m, 0.5 * plan.height_m])
    centre = mid - half[2] * R[:, 2]
    q = (np.asarray(p_left, dtype=float) - centre) @ R  # site axes: across, along, up
    d = np.linalg.norm(np.maximum(np.abs(q) - half, 0.0), axis=-1)
    return d - reach_m


def present_target(rig: StereoRig, plan: SuturePlan, i: int, T_left_tool: Array, radius_m: float,
                   reach: Reach, p: PresentParams = PresentParams(), margin_px: float | None = None,
                   trigger_px: float | None = None) -> Presentation | None:
    """The smallest translation of g1 (at ``T_left_tool``, holding a needle of nominal radius
    ``radius_m``) that shows the needle's ball ``margin_px`` (default ``p.margin_px``) inside
    both images, in suture ``i``'s site frame; where no reachable pose gives that margin, the
    one with the largest margin (then the nearest). ``None`` when g1 need not move: its view
    is not short of ``trigger_px`` (default: the wanted margin), or no move of at least
    ``p.min_move_m`` improves it."""
    want = p.margin_px if margin_px is None else margin_px
    reach_m = 2.0 * radius_m
    ball = ball_points(reach_m)
    p0 = T_left_tool[:3, 3]
    before = float(view_margin_px(rig, p0 + ball))
    if before >= (want if trigger_px is None else trigger_px):
        return None
    S = site_frame(plan, i)
    axes = [np.arange(-s, s + 1e-9, p.step_m) for s in p.span_m[:2]] + [np.arange(0.0, p.span_m[2] + 1e-9, p.step_m)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    shift = g @ S[:3, :3].T  # site axes -> left frame
    cand = p0 + shift
    margin = view_margin_px(rig, cand[:, None, :] + ball[None, :, :])
    clear0 = float(ridge_clearance_m(plan, p0[None], reach_m)[0])
    need = min(clear0, p.clearance_m)  # clear of the ridge, or at least no nearer than now
    moved = np.linalg.norm(shift, axis=1)
    keep = (ridge_clearance_m(plan, cand, reach_m) >= need) & np.isfinite(margin)
    score = np.minimum(margin, want)
    order = np.lexsort((moved, -score))  # the best margin (up to the wanted one), then the nearest
    base = invert_T(reach.T_left_base["g1"])
    for k in order:
        if not keep[k]:
            continue
        if score[k] <= before + 1.0 or moved[k] < p.min_move_m:
            return None  # the view is as good here as anywhere g1 may go
        if reach.workspace.outside("g1", (base @ np.append(cand[k], 1.0))[:3]) > 0.0:
            continue
        # straight there: the path keeps its clearance too (reach: a box, convex, so the ends do)
        path = p0 + np.linspace(0.0, 1.0, 9)[:, None] * shift[k]
        if np.min(ridge_clearance_m(plan, path, reach_m)) < need - 1e-9:
            continue
        return Presentation(translate(T_left_tool, shift[k]), before, float(margin[k]), float(moved[k]))
    return None
