"""Presenting the needle to both cameras before it is measured, as a surgeon would.

At a trial's start g1 holds the needle beside the wound where a person handed it over, a pose
chosen for no camera: with a close camera (a large disparity) the needle there falls partly
off the right image, and its first estimate, the one the whole trial rests on, fails or comes
out weak. So g1 carries the needle where both images see it, predicted without the simulator:

* with no estimate found, from g1's grasp point (its measured pose through the registration)
  and the nominal radius ``r``: g1 holds the needle somewhere on its wire and every point of
  a circle lies within its diameter of any of its points, so the needle lies in the ball of
  radius ``2 r`` about the grasp point (the model: that point, ``reach_m = 2 r``);
* with an estimate that is doubtful, from its own arc (:func:`arc_points`, ``reach_m`` 0):
  where it says the needle is, rigid in the jaw.

:func:`present_target` searches tool translations (orientation kept, so the grasp is
untouched) in the wound's site frame for the smallest that puts the model ``margin_px``
inside both rectified images, keeps it clear of the wound ridge (the plan's box) and of g2
(its jaw and shaft) or at least no nearer to them than it was, never lowers the needle nor
brings it nearer the camera (perception's stereo is tuned to the working distance), and
ends inside g1's reach.

Measured on a close-camera development setup (``docs/scenarios/close_camera_256.yaml``, 8
trials): presenting before every first estimate, from the ball (conservative by about
``r``), moved the needle 30-75 mm, up and nearer the camera, next to g2, and the estimates
there were worse (tip errors of 3-37 mm) than those of the partial view at the start (7 of 8
found, tip within 1.8 mm). So the controller measures first and presents only after an
estimate that found no needle or a doubtful one whose own arc lies near an image edge.
Pure geometry: numpy in, a frozen value out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.camera import StereoRig
from core.control.subtasks import site_frame, translate
from core.control.workspace import Reach
from core.geometry import Array, invert_T
from core.needle.pose import NeedlePose
from core.suture_plan import SuturePlan

__all__ = ["PresentParams", "Presentation", "arc_points", "ball_points", "present_target", "ridge_clearance_m",
           "view_margin_px"]


@dataclass(frozen=True)
class PresentParams:
    """How the needle is presented (metres, pixels).

    ``margin_px``: the needle's model this far inside each image edge (the wanted view);
    ``clearance_m``: the model's reach from the wound ridge; ``tool_clearance_m``: the
    model's points (for the ball, g1's jaw) from g2's jaw and shaft (``shaft_m`` of it); the search spans ``span_m`` (x across, y along, z up of the site
    frame; z only upwards) in ``step_m`` steps; ``min_move_m``: a shorter move is not worth
    making; ``tries``: presentations per subtask (each after the first doubles the wanted
    margin: a more central view)."""

    margin_px: float = 40.0
    clearance_m: float = 0.003
    tool_clearance_m: float = 0.020
    shaft_m: float = 0.10
    span_m: tuple[float, float, float] = (0.070, 0.040, 0.050)
    step_m: float = 0.003
    min_move_m: float = 0.001
    tries: int = 2


@dataclass(frozen=True)
class Presentation:
    """Where g1 presents the needle: the tool goal (left frame), the predicted view margin
    before and after (px, the worse image; negative: part of the model outside), the move (m)."""

    T_left_tool: Array
    margin_before_px: float
    margin_after_px: float
    moved_m: float


def ball_points(center: Array, reach_m: float, n: int = 48) -> Array:
    """(n, 3) points on the sphere of radius ``reach_m`` about ``center`` (a Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = math.pi * (3.0 - math.sqrt(5.0)) * k
    s = np.sqrt(1.0 - z * z)
    return np.asarray(center, float) + reach_m * np.column_stack([s * np.cos(phi), s * np.sin(phi), z])


def arc_points(est: NeedlePose, n: int = 24) -> Array:
    """(n, 3) points along an estimate's arc, tip to swage (left frame)."""
    T = est.T_left_needle
    v = T[:3, :3].T @ (est.swage - est.center)
    end = math.atan2(v[1], v[0])
    end = end if end > 0.5 else end + 2.0 * math.pi
    t = np.linspace(0.0, end, n)
    return T[:3, 3] + est.radius_m * (np.outer(np.cos(t), T[:3, 0]) + np.outer(np.sin(t), T[:3, 1]))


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


def ridge_clearance_m(plan: SuturePlan, P_left: Array) -> Array:
    """The smallest distance (m) of points ``P_left`` (..., N, 3) from the wound ridge as
    planned (a box: the centre line on its top, ``width_m`` across, ``height_m`` down,
    ``length_m`` along), over the N points: shape (...); 0 inside it."""
    R = site_frame(plan, 1)[:3, :3]
    half = np.array([0.5 * plan.width_m, 0.5 * plan.length_m, 0.5 * plan.height_m])
    centre = plan.centreline.mean(axis=0) - half[2] * R[:, 2]
    q = (np.asarray(P_left, dtype=float) - centre) @ R  # site axes: across, along, up
    return np.linalg.norm(np.maximum(np.abs(q) - half, 0.0), axis=-1).min(axis=-1)


def tool_clearance_m(T_left_tool: Array, shaft_m: float, P_left: Array) -> Array:
    """The smallest distance (m) of points ``P_left`` (..., N, 3) from a tool: the segment from
    its grasp point back along its jaw axis (tool -z) over ``shaft_m``: shape (...)."""
    a, u = T_left_tool[:3, 3], -T_left_tool[:3, 2]
    d = np.asarray(P_left, dtype=float) - a
    s = np.clip(d @ u, 0.0, shaft_m)
    return np.linalg.norm(d - s[..., None] * u, axis=-1).min(axis=-1)


def present_target(rig: StereoRig, plan: SuturePlan, i: int, T_left_tool: Array, model_left: Array,
                   reach: Reach, p: PresentParams = PresentParams(), margin_px: float | None = None,
                   T_left_other: Array | None = None, reach_m: float = 0.0) -> Presentation | None:
    """The smallest translation of g1 (at ``T_left_tool``; the held needle within ``reach_m``
    of the points ``model_left`` (N, 3), left frame) that shows the model ``margin_px`` (default
    ``p.margin_px``) inside both images, in suture ``i``'s site frame, clear of the ridge and
    of the other tool at ``T_left_other`` (g2; None: not checked); where no reachable pose
    gives that margin, the one with the largest margin (then the nearest). ``None`` when g1
    need not move: the view is not short of the margin, or no move of at least
    ``p.min_move_m`` improves it."""
    want = p.margin_px if margin_px is None else margin_px
    C = np.asarray(model_left, dtype=float)  # for the clearances: each point less reach_m
    M = np.concatenate([ball_points(c, reach_m) for c in C]) if reach_m > 0.0 else C  # for the view
    p0 = T_left_tool[:3, 3]
    before = float(view_margin_px(rig, M))
    if before >= want:
        return None
    S = site_frame(plan, i)
    axes = [np.arange(-s, s + 1e-9, p.step_m) for s in p.span_m[:2]] + [np.arange(0.0, p.span_m[2] + 1e-9, p.step_m)]
    shift = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3) @ S[:3, :3].T  # left frame
    ridge = min(float(ridge_clearance_m(plan, C)) - reach_m, p.clearance_m)  # clear, or no nearer than now
    depth = float(C[:, 2].min())  # no nearer the camera than now
    # g2: the model's points themselves (for the ball: g1's jaw) keep their distance from it,
    # so g1 does not bring the needle beside g2's jaw, where the images confuse the two
    tool = 0.0 if T_left_other is None else min(float(tool_clearance_m(T_left_other, p.shaft_m, C)),
                                                 p.tool_clearance_m)

    def clear(P: Array, of_g2: bool = True) -> Array:  # model points (..., N, 3) -> (...) bool
        ok = ridge_clearance_m(plan, P) - reach_m >= ridge - 1e-9
        if of_g2 and T_left_other is not None:
            ok &= tool_clearance_m(T_left_other, p.shaft_m, P) >= tool - 1e-9
        return ok

    moved_c = C[None, :, :] + shift[:, None, :]
    margin = view_margin_px(rig, M[None, :, :] + shift[:, None, :])
    keep = np.isfinite(margin) & clear(moved_c) & (moved_c[..., 2].min(axis=-1) >= depth - 1e-9)
    moved = np.linalg.norm(shift, axis=1)
    score = np.minimum(margin, want)
    base = invert_T(reach.T_left_base["g1"])
    for k in np.lexsort((moved, -score)):  # the best margin (up to the wanted one), then the nearest
        if not keep[k]:
            continue
        if score[k] <= before + 1.0 or moved[k] < p.min_move_m:
            return None  # the view is as good here as anywhere g1 may go
        if reach.workspace.outside("g1", (base @ np.append(p0 + shift[k], 1.0))[:3]) > 0.0:
            continue
        # straight there: the path keeps clear of the ridge too (reach: a box, convex, so the
        # ends do; g2 matters for the view at the end)
        if not np.all(clear(C[None, :, :] + np.linspace(0.0, 1.0, 9)[:, None, None] * shift[k], of_g2=False)):
            continue
        return Presentation(translate(T_left_tool, shift[k]), before, float(margin[k]), float(moved[k]))
    return None
