"""Task physics of the simulated suturing world: grasps, drops, insertion, the thread, cinching.

Every outcome is computed from measured quantities of the world: the TRUE gripper poses (the
simulated dVRK's kinematic error included), the TRUE needle pose, the thread's geometry and
the wound's. Nothing rolls dice per failure type: the only randomness here is how the slack
thread falls when it is let go (``thread_falls``), a property of the world. The controller
never sees any of this; it sees images.

Model and constants (metres / radians; W, H the ridge width and height):

Grasp (``close_jaw``). The jaw plane (tool x-z) must cut the needle wire: the candidates are
the wire points with tool y = 0 on the arc and the ends of the wire within the fingers' width
``JAW_RADIUS_M`` of that plane, wherever else the plane cuts the arc (none: the jaw closed
past an end of the needle -> miss); the one nearest the jaw centre is taken.
It is caught if it lies within the closing jaws: ``|x| <= JAW_CAPTURE_HALF_M`` (half the
opening at the grasp point) and ``JAW_Z_MIN_M <= z <= JAW_Z_MAX_M`` (between the pivot and
the finger tips), with the wire no more than ``GRASP_MAX_TILT_RAD`` off the jaw's y axis.
A free needle then seats in the jaw: it is shifted to x = 0 and rotated so the wire lies in
the jaw's face plane. While another jaw still holds it (handover), seating waits for that
jaw to open: this is the paper's "snap" at release, whose size is the grasp's misfit.

Drop (``open_jaw``). Opening the only jaw that holds a needle that is not in the tissue
drops it onto the pad.

Insertion (``insert``). The tip's true path (the held needle carried by g1's true poses) is
intersected with the ridge walls x = -W/2 (entry) and x = +W/2 (exit). The bite is stable if
the entry height is within ``INSERT_HEIGHT_TOL`` (= H / 6) of mid-height, both entry and
exit are inside the walls by ``WALL_MARGIN_M``, the needle plane is within
``INSERT_PLANE_TOL_RAD`` of the wound cross-section (its normal along the wound), the tip's
approach tilt (tip-to-centre line from vertical) within ``INSERT_TILT_TOL_RAD`` of the
paper's 20 degrees, and the twist's pivot (the commanded rotation axis) within
``INSERT_PIVOT_TOL_M`` of the true needle centre (else the needle is dragged off its own arc
through the tissue). Plane and tilt misfits are the alignment step's result (error type A
when the controller aligned the needle); the others are insertion errors (I).

Thread. When the needle is released in the tissue the slack falls to a side
``side ~ N(THREAD_REST_MEAN_M, THREAD_REST_SD_M)`` (in front > 0) with a drape height
``~ N(THREAD_DRAPE_MEAN_M, THREAD_DRAPE_SD_M)`` above the ridge top, clipped to
[0, THREAD_DRAPE_MAX_M]. A jaw sweeping down the wound centre catches the thread if its true
finger tips pass below the drape (``sweep_thread``); a caught thread is lifted to
``THREAD_FRONT_M`` in front. A jaw that lets go springs the thread back towards its rest
side by ``THREAD_SPRING``: ``side = rest + (1 - THREAD_SPRING) (side - rest)``. When g2
closes on the needle tip with the thread behind the needle, the thread is caught in g2's jaw
with the needle (a tangle) if it lies within ``JAW_CAPTURE_HALF_M + THREAD_CATCH_M`` of the
needle plane, else it ends crossed under the needle (a cross-stitch); both are thread errors.

Slip (``slip_in_jaw``). A needle held by one jaw may turn in it about the pinch axis (tool
x) through the pinched wire point: on grasp, and under the tissue's load at insertion; the
angles come from the scenario's errors (``core.sim.errors``), drawn by the world.

Extraction (``extract``): the needle is out if the jaw holding it twisted it about a pivot
within ``INSERT_PIVOT_TOL_M`` of its true centre and no part of it is left inside the ridge.

Cinching and closure (``cinch``). A stitch forms when the needle is out and the pull reaches
``CINCH_MIN_FRACTION`` of the planned D_i with a clean thread. It closes the wound gap at its
site if the bite is level (entry and exit heights within ``close_height_tol`` = H / 10 of
each other: an uneven bite pulls the wall edges past each other instead of together), holds
the full wall (both within ``close_depth_tol`` = H / 5 of mid-height) and lies within a
quarter of the suture spacing of its site along the wound.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from core.geometry import Array, axis_angle_to_R, invert_T, make_T, normalize, transform_points
from core.sim.world import JAW_LENGTH_M, JAW_RADIUS_M, JAW_TIP_M, thread_from_swage
from core.sim.world_state import (
    Bite,
    Stitch,
    ThreadState,
    WorldState,
    with_needle_pose,
    with_thread_points,
)

JAW_CAPTURE_HALF_M = 0.0020
JAW_Z_MIN_M = -(JAW_LENGTH_M - 0.002)
JAW_Z_MAX_M = JAW_TIP_M
GRASP_MAX_TILT_RAD = math.radians(50.0)

WALL_MARGIN_M = 0.0010
INSERT_PLANE_TOL_RAD = math.radians(15.0)
INSERT_TILT_RAD = math.radians(20.0)
INSERT_TILT_TOL_RAD = math.radians(30.0)
INSERT_PIVOT_TOL_M = 0.003

THREAD_REST_MEAN_M = 0.0025
THREAD_REST_SD_M = 0.0020
THREAD_DRAPE_MEAN_M = 0.0020
THREAD_DRAPE_SD_M = 0.0015
THREAD_DRAPE_MAX_M = 0.006
THREAD_FRONT_M = 0.006
THREAD_SPRING = 0.9
THREAD_CATCH_M = 0.002

CINCH_MIN_FRACTION = 0.9


def insert_height_tol(height_m: float) -> float:
    return height_m / 6.0


def close_height_tol(height_m: float) -> float:
    return height_m / 10.0


def close_depth_tol(height_m: float) -> float:
    return height_m / 5.0


@dataclass(frozen=True)
class GraspResult:
    """Whether a closing jaw caught the wire, and why not; lengths in metres."""

    caught: bool
    reason: str  # 'ok', 'past the needle end', 'wire outside the jaw', 'wire too oblique'
    t_arc: float = float("nan")  # arc angle of the caught point (0 = tip)
    offset_m: float = float("nan")  # distance of the wire from the jaw centre line
    misfit_rad: float = float("nan")  # angle of the wire out of the jaw's face plane
    depth_m: float = float("nan")  # where along the jaw the wire is (tool z; 0 = grasp point)


@dataclass(frozen=True)
class InsertionResult:
    """The bite a true insertion path made."""

    stable: bool
    cause: str  # 'ok' or the first failed check
    alignment: bool  # the failure is a misalignment of the needle (plane / tilt)
    entry: Array
    exit: Array
    height_err_m: float
    plane_err_rad: float
    tilt_err_rad: float
    pivot_err_m: float


# --- grasping ------------------------------------------------------------------------------


def _wire_crossing(T_tool_needle: Array, radius: float, arc: float) -> list[float]:
    """Arc angles t in [0, arc] where the needle wire crosses the jaw plane (tool y = 0)."""
    A = radius * T_tool_needle[1, 0]
    B = radius * T_tool_needle[1, 1]
    C = T_tool_needle[1, 3]
    M = math.hypot(A, B)
    if M < 1e-12 or abs(C) > M:
        return []
    base = math.atan2(B, A)
    d = math.acos(max(-1.0, min(1.0, -C / M)))
    roots = []
    for t in (base + d, base - d):
        t = (t + 2 * math.pi) % (2 * math.pi)
        if t <= arc + 1e-9:
            roots.append(min(t, arc))
    return roots


def grasp_check(T_world_tool: Array, T_world_needle: Array, radius: float, arc: float) -> GraspResult:
    """Would a jaw closing at ``T_world_tool`` catch the wire? (Pure geometry.)"""
    T_tool_needle = invert_T(T_world_tool) @ T_world_needle
    roots = _wire_crossing(T_tool_needle, radius, arc)
    # The fingers are 2 JAW_RADIUS_M wide: an end within that of the jaw plane is pinched too,
    # whether or not the plane also cuts the wire elsewhere (far along the arc, outside the jaw).
    ends = [(t, transform_points(T_tool_needle, radius * np.array([math.cos(t), math.sin(t), 0.0])))
            for t in (0.0, arc)]
    roots = roots + [t for t, p in ends if abs(p[1]) <= JAW_RADIUS_M]
    if not roots:
        return GraspResult(False, "past the needle end")

    def local(t: float) -> tuple[Array, Array]:
        p = transform_points(T_tool_needle, radius * np.array([math.cos(t), math.sin(t), 0.0]))
        tan = T_tool_needle[:3, :3] @ np.array([-math.sin(t), math.cos(t), 0.0])
        return p, tan

    t = min(roots, key=lambda r: float(np.linalg.norm(local(r)[0])))  # nearest the jaw centre
    p, tan = local(t)
    offset = abs(float(p[0]))
    misfit = math.asin(min(1.0, abs(float(tan[0]))))
    tilt = math.acos(min(1.0, abs(float(tan[1]))))
    if offset > JAW_CAPTURE_HALF_M or not JAW_Z_MIN_M <= p[2] <= JAW_Z_MAX_M:
        return GraspResult(False, "wire outside the jaw", t, offset, misfit, float(p[2]))
    if tilt > GRASP_MAX_TILT_RAD:
        return GraspResult(False, "wire too oblique", t, offset, misfit, float(p[2]))
    return GraspResult(True, "ok", t, offset, misfit, float(p[2]))


def seat_in_jaw(T_tool_needle: Array, radius: float, t: float) -> Array:
    """The needle pose after the closing jaw centres the wire point at arc angle t."""
    p = transform_points(T_tool_needle, radius * np.array([math.cos(t), math.sin(t), 0.0]))
    tan = normalize(T_tool_needle[:3, :3] @ np.array([-math.sin(t), math.cos(t), 0.0]))
    proj = tan.copy()
    proj[0] = 0.0
    R_fix = np.eye(3)
    if np.linalg.norm(proj) > 1e-9:
        proj = normalize(proj)
        axis = np.cross(tan, proj)
        if np.linalg.norm(axis) > 1e-12:
            R_fix = axis_angle_to_R(axis, math.asin(min(1.0, float(np.linalg.norm(axis)))))
    p_seat = np.array([0.0, p[1], p[2]])
    T_fix = make_T(R_fix, p_seat - R_fix @ p)
    return T_fix @ T_tool_needle


def close_jaw(world: WorldState, arm: str, T_world_tool: Array) -> tuple[WorldState, GraspResult]:
    """Close ``arm``'s jaw at its true pose; the needle is caught or not, the thread may be."""
    needle = world.needle
    if world.holder == arm:
        return world, GraspResult(True, "already held")
    res = grasp_check(T_world_tool, needle.T_world_needle, needle.radius_m, needle.arc_rad)
    if not res.caught:
        return world, res
    T_tool_needle = invert_T(T_world_tool) @ needle.T_world_needle
    if world.holder in ("g1", "g2"):  # a handover: both hold until one lets go
        return dataclasses.replace(world, second=arm, T_second_needle=T_tool_needle), res
    if world.holder == "tissue":  # the needle is fixed in the tissue: the jaw adapts
        return dataclasses.replace(world, holder=arm, T_tool_needle=T_tool_needle), res
    seated = seat_in_jaw(T_tool_needle, needle.radius_m, res.t_arc)
    w = dataclasses.replace(world, holder=arm, T_tool_needle=seated)
    return with_needle_pose(w, T_world_tool @ seated), res


def slip_in_jaw(world: WorldState, arm: str, T_world_tool: Array, angle_rad: float) -> WorldState:
    """The needle held by ``arm`` alone turns by ``angle_rad`` in the jaw: about the pinch axis
    (tool x) through the pinched wire point, so it turns in its own plane (a slip on grasp,
    or the tissue's load on the tip). Not held, held by two jaws, or no angle: unchanged."""
    if angle_rad == 0.0 or world.holder != arm or world.second or world.T_tool_needle is None:
        return world
    needle = world.needle
    res = grasp_check(T_world_tool, needle.T_world_needle, needle.radius_m, needle.arc_rad)
    if not math.isfinite(res.depth_m):
        return world
    pivot = np.array([0.0, 0.0, res.depth_m])
    R = axis_angle_to_R(np.array([1.0, 0.0, 0.0]), angle_rad)
    T_tool_needle = make_T(R, pivot - R @ pivot) @ world.T_tool_needle
    w = dataclasses.replace(world, T_tool_needle=T_tool_needle)
    return with_needle_pose(w, T_world_tool @ T_tool_needle)


def catch_thread_on_grasp(world: WorldState, arm: str) -> WorldState:
    """g2 closing on the tip with the thread behind the needle tangles or crosses the thread."""
    th = world.thread
    if not th.behind or th.held_by:
        return world
    if -th.side_m <= JAW_CAPTURE_HALF_M + THREAD_CATCH_M:
        return dataclasses.replace(world, thread=dataclasses.replace(th, caught_on=arm))
    return dataclasses.replace(world, thread=dataclasses.replace(th, crossed=True))


def open_jaw(world: WorldState, arm: str, T_world_tool: Array) -> WorldState:
    """Open ``arm``'s jaw: let go of the needle (it seats in the other jaw, stays in the
    tissue, or drops) and of the thread (which springs back)."""
    w = world
    if w.thread.held_by == arm:
        w = let_go_thread(w, arm)
    if w.second == arm:
        return dataclasses.replace(w, second="", T_second_needle=None)
    if w.holder != arm:
        return w
    if w.second:  # handover: the other jaw keeps it and the needle snaps into its seat
        other = w.second
        T_other_needle = w.T_second_needle
        T_world_other = w.needle.T_world_needle @ invert_T(T_other_needle)
        res = grasp_check(T_world_other, w.needle.T_world_needle, w.needle.radius_m, w.needle.arc_rad)
        seated = seat_in_jaw(T_other_needle, w.needle.radius_m, res.t_arc)
        w = dataclasses.replace(w, holder=other, T_tool_needle=seated, second="", T_second_needle=None)
        return with_needle_pose(w, T_world_other @ seated)
    if w.bite is not None and w.bite.stable and not _extracted(w):
        return dataclasses.replace(w, holder="tissue", T_tool_needle=None)
    return drop(w)


def _extracted(world: WorldState) -> bool:
    """The needle has left the tissue: no needle point is inside the ridge."""
    wound = world.scene.wound
    P = world.needle.points_world(48)
    inside = (np.abs(P[:, 0]) < wound.width_m / 2.0) & (P[:, 2] > 0) & (P[:, 2] < wound.height_m)
    return not bool(np.any(inside))


def drop(world: WorldState) -> WorldState:
    """The needle falls and lies flat on the pad below where it was."""
    n = world.needle
    c = n.center.copy()
    c[2] = n.wire_diameter_m / 2.0
    yaw = math.atan2(n.T_world_needle[1, 0], n.T_world_needle[0, 0])
    T = make_T(axis_angle_to_R(np.array([0.0, 0.0, 1.0]), yaw), c)
    w = dataclasses.replace(world, holder="pad", T_tool_needle=None, second="", T_second_needle=None)
    return with_needle_pose(w, T)


# --- insertion -------------------------------------------------------------------------------


def _wall_crossing(P: Array, x_wall: float) -> Array | None:
    """First point of the polyline P (N, 3) where x crosses ``x_wall`` going +x."""
    for a, b in zip(P[:-1], P[1:]):
        if a[0] < x_wall <= b[0]:
            s = (x_wall - a[0]) / (b[0] - a[0])
            return a + s * (b - a)
    return None


def insert(world: WorldState, suture: int, tool_path: list[Array], pivot_world: Array,
           twist_index: int = 1) -> tuple[WorldState, InsertionResult]:
    """The needle in g1 driven along g1's true ``tool_path`` (T_world_tool, one per waypoint).

    ``pivot_world`` is where the commanded twist axis truly was (the estimated needle
    centre after the translation, carried by the true g1 motion); the path's second pose
    ``tool_path[twist_index]`` is g1 after the translation, where the twist starts. Returns the world with the bite recorded.
    """
    if world.holder != "g1":
        raise ValueError(f"insertion needs the needle in g1, it is held by {world.holder}")
    wound = world.scene.wound
    needle = world.needle
    T_needle0 = tool_path[0] @ world.T_tool_needle
    tips = []
    for T_tool in tool_path:
        T_n = T_tool @ world.T_tool_needle
        tips.append(transform_points(T_n, needle.radius_m * np.array([1.0, 0.0, 0.0])))
    P = np.vstack(tips)
    half_w, H = wound.width_m / 2.0, wound.height_m
    entry = _wall_crossing(P, -half_w)
    if entry is None:
        entry = P[0] if -half_w <= P[0][0] <= half_w else P[-1]
    exit_ = _wall_crossing(P, half_w)
    # Needle orientation at the wall: plane vs the wound cross-section, approach tilt.
    nrm = T_needle0[:3, 2]
    plane_err = math.asin(min(1.0, math.hypot(nrm[0], nrm[2])))
    c0 = T_needle0[:3, 3]
    tip0 = P[0]
    v = tip0 - c0  # centre -> tip, in the needle plane
    tilt = math.atan2(v[0], -v[2])  # 0 = tip straight below the centre, + = towards +x
    tilt_err = abs(tilt - INSERT_TILT_RAD)
    # The twist turns about the commanded pivot; the needle's true centre at that moment
    # when the twist starts is where it should have been.
    c_twist = (tool_path[min(twist_index, len(tool_path) - 1)] @ world.T_tool_needle)[:3, 3]
    pivot_err = float(np.linalg.norm((pivot_world - c_twist)[[0, 2]]))
    h_err = float(entry[2] - H / 2.0)
    # A misaligned needle fails whatever else goes wrong with it: alignment is checked first.
    checks = [
        (plane_err <= INSERT_PLANE_TOL_RAD, "needle plane not across the wound", True),
        (tilt_err <= INSERT_TILT_TOL_RAD, "needle tilt wrong for the wall", True),
        (exit_ is not None, "the tip never came out of the +x wall", False),
        (WALL_MARGIN_M <= entry[2] <= H - WALL_MARGIN_M, "entry outside the wall", False),
        (exit_ is None or WALL_MARGIN_M <= exit_[2] <= H - WALL_MARGIN_M, "exit outside the wall", False),
        (abs(h_err) <= insert_height_tol(H), "tip at the wrong height", False),
        (pivot_err <= INSERT_PIVOT_TOL_M, "twist dragged the needle off its arc", False),
    ]
    cause, alignment = "ok", False
    for ok, why, is_align in checks:
        if not ok:
            cause, alignment = why, is_align
            break
    stable = cause == "ok"
    exit_pt = exit_ if exit_ is not None else P[-1]
    bite = Bite(suture=suture, entry=entry, exit=exit_pt, stable=stable)
    res = InsertionResult(stable, cause, alignment, entry, exit_pt, h_err, plane_err, tilt_err, pivot_err)
    return dataclasses.replace(world, bite=bite), res


# --- thread -----------------------------------------------------------------------------------


def thread_falls(world: WorldState, rng: np.random.Generator) -> WorldState:
    """The slack falls where it will once the needle is released in the tissue."""
    side = float(rng.normal(THREAD_REST_MEAN_M, THREAD_REST_SD_M))
    drape = float(np.clip(rng.normal(THREAD_DRAPE_MEAN_M, THREAD_DRAPE_SD_M), 0.0, THREAD_DRAPE_MAX_M))
    th = ThreadState(side_m=side, rest_m=side, drape_m=drape)
    return dataclasses.replace(world, thread=th)


def sweep_thread(world: WorldState, arm: str, tip_heights_m: Array, hold: bool) -> tuple[WorldState, bool]:
    """A jaw swept down the wound centre: caught the thread if its true finger tips
    (heights in world z, metres, along the sweep) passed below the thread's drape."""
    th = world.thread
    top = world.scene.wound.height_m
    caught = bool(np.min(tip_heights_m) <= top + th.drape_m)
    if not caught:
        return world, False
    held = arm if hold else th.held_by
    th2 = dataclasses.replace(th, side_m=max(th.side_m, THREAD_FRONT_M), held_by=held or arm)
    return dataclasses.replace(world, thread=th2), True


def let_go_thread(world: WorldState, arm: str) -> WorldState:
    """``arm`` stops holding the thread forward: it springs back towards its rest side."""
    th = world.thread
    if th.held_by != arm:
        return world
    side = th.rest_m + (1.0 - THREAD_SPRING) * (th.side_m - th.rest_m)
    return dataclasses.replace(world, thread=dataclasses.replace(th, side_m=side, held_by=""))


def untangle(world: WorldState) -> WorldState:
    """A person frees the thread (off the gripper, uncrossed) and lays it in front."""
    th = dataclasses.replace(world.thread, caught_on="", crossed=False, side_m=THREAD_FRONT_M)
    return dataclasses.replace(world, thread=th)


# --- extraction, cinching, closure -------------------------------------------------------------


def extract(world: WorldState, arm: str, pivot_err_m: float) -> tuple[WorldState, str]:
    """After ``arm`` twisted the needle out and pulled: '' if it is out, else why not.

    ``pivot_err_m``: how far the twist's commanded pivot truly was from the needle's centre
    (as for the insertion, a twist about another point drags the needle through the tissue).
    """
    if world.holder != arm:
        return world, f"{arm} does not hold the needle"
    if pivot_err_m > INSERT_PIVOT_TOL_M:
        return world, "the twist-out dragged the needle off its arc through the tissue"
    if not _extracted(world):
        return world, "the needle is still in the tissue after the twist-out"
    return world, ""


def cinch(world: WorldState, suture: int, pull_m: float, planned_m: float) -> tuple[WorldState, Stitch | None, str]:
    """Pull the thread by ``pull_m`` (true) against the planned D_i: the stitch forms or not.

    Returns the world (with the stitch and the gap updated), the stitch, and '' or the
    reason it did not form ('thread caught on g2', 'cross-stitch', 'short pull', 'no bite').
    """
    bite = world.bite
    if bite is None or not bite.stable or bite.suture != suture:
        return world, None, "no bite"
    th = world.thread
    if th.caught_on:
        return world, None, f"thread caught on {th.caught_on}"
    if th.crossed:
        return world, None, "cross-stitch"
    if pull_m < CINCH_MIN_FRACTION * planned_m:
        return world, None, "short pull"
    wound = world.scene.wound
    H = wound.height_m
    site = world.suture_sites_world()[suture - 1]
    depth = close_depth_tol(H)
    closed = (
        abs(bite.entry[2] - bite.exit[2]) <= close_height_tol(H)
        and abs(bite.entry[2] - H / 2.0) <= depth
        and abs(bite.exit[2] - H / 2.0) <= depth
        and abs(0.5 * (bite.entry[1] + bite.exit[1]) - site[1]) <= world.spacing_m / 4.0
    )
    stitch = Stitch(suture=suture, entry=bite.entry, exit=bite.exit, closed=bool(closed))
    gap = list(world.gap_m)
    if closed:
        gap[suture - 1] = 0.0
    w = dataclasses.replace(world, stitches=world.stitches + (stitch,), bite=None, gap_m=tuple(gap))
    return w, stitch, ""


def stitch_polylines(world: WorldState) -> tuple[Array, ...]:
    """(N, 3) thread polylines of the finished stitches, entry -> over the top -> exit."""
    H = world.scene.wound.height_m
    out = []
    for s in world.stitches:
        mid = 0.5 * (s.entry + s.exit)
        top = np.array([mid[0], mid[1], H + 0.0006])
        a = np.linspace(s.entry, top, 6)
        b = np.linspace(top, s.exit, 6)
        out.append(np.vstack([a, b[1:]]))
    return tuple(out)


def thread_points(world: WorldState) -> Array:
    """(N, 3) the free thread from the swage (deterministic by the world's thread seed).

    Before the first stitch, or while the needle is in the tissue, the slack runs from the
    swage down to the pad on the insertion side; once a stitch is done and the needle is
    out, the thread sags from the swage to the last stitch's exit point."""
    swage = world.needle.swage
    if world.stitches and world.holder != "tissue" and world.bite is None:
        anchor = world.stitches[-1].exit
        mid = 0.5 * (swage + anchor)
        sag = np.array([0.0, 0.0, -0.25 * float(np.linalg.norm(swage - anchor))])
        ctrl = mid + sag
        ctrl[2] = max(ctrl[2], 0.0005)
        s = np.linspace(0.0, 1.0, 40)[:, None]
        return (1 - s) ** 2 * swage + 2 * (1 - s) * s * ctrl + s**2 * anchor
    rng = np.random.default_rng(world.thread_seed + 7919 * len(world.stitches))
    return thread_from_swage(swage, world.scene.wound, rng)


def with_rendered_thread(world: WorldState) -> WorldState:
    """The scene's thread and stitch polylines brought up to date for the renderer."""
    w = with_thread_points(world, thread_points(world))
    return dataclasses.replace(w, scene=dataclasses.replace(w.scene, stitches=stitch_polylines(w)))
