"""The five subtasks of the augmented-dexterity controller as pure geometry.

Each ``plan_*`` function turns the suture plan (``core.alignment.SuturePlan``), a fresh
needle estimate (``core.needle.pose.NeedlePose``) and the grippers' measured poses into a
:class:`SubtaskPlan`: an ordered tuple of :class:`Step` s, each a set of simultaneous
gripper moves followed by one named physical event (a jaw closing, the insertion, a thread
sweep ...). The controller executes the moves on the robot and lets the task world answer
the events; on a real dVRK the same plans run and the world answers by itself.

Everything is in the LEFT camera frame (metres, radians), through the site frame of suture
i (:func:`site_frame`): origin at the suture position on the wound top, x across the wound
towards the extraction wall (the plan's width direction), y along the wound, z up.

The paper's parameters are the defaults of :class:`SubtaskParams`:

* insertion: tip on the planned point, translate one wound width (9 mm), rotate 40 degrees
  about the wound centre line's direction through the needle centre, translate 2 mm, release;
* thread sweep: g1 down the wound centre, lift, move right (it then holds the thread during
  extraction); g2 down the centre, lift on the other side, home;
* extraction: g2 grasps 2 mm from the tip, twists out mirroring the insertion, pulls the
  thread by D_i = n d - (i - 1) d;
* alignment and handover: needle normal parallel to the wound, endpoints level, g1 grasps
  2 mm below the swage end, g2 releases (optionally measured again once aligned, g1's grasp
  planned from that estimate: :func:`plan_handover_grasp`);
* pre-insertion: normal along the wound, tip-to-centre line 20 degrees from vertical, g1 to
  the next insertion point while g2 holds the thread forward.

The needle estimate is assumed rigid in its jaw, so a needle target becomes a tool target by
``T_tool_goal = T_needle_goal @ inv(T_needle_est) @ T_tool_now``; for the same reason the
insertion may use the pre-insertion estimate carried along the jaw's measured motion
(:func:`carried_estimate`), which is what the controller does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np

from core.suture_plan import SuturePlan
from core.control.machine import Phase
from core.control.workspace import Reach
from core.geometry import Array, axis_angle_to_R, invert_T, make_T, normalize
from core.needle.pose import NeedlePose

Arm = Literal["g1", "g2"]
ARMS: tuple[Arm, ...] = get_args(Arm)
# The physical event a step ends with, which the task world answers ("" = none).
StepEvent = Literal["", "grasp", "release", "insert_start", "insert_end", "sweep", "sweep_hold",
                    "let_go_thread", "extract", "grasp_thread", "pull", "release_thread", "cinch"]
EVENTS: tuple[StepEvent, ...] = get_args(StepEvent)
# Thread management: STITCH 2.0's (g1 then g2 sweep, g1 holds), STITCH 1.0's push (g2 alone), none.
ThreadMode = Literal["stitch2", "push", "none"]
TRANSLATE_STEP = "translate one wound width"  # the insertion step the twist pivot belongs to


@dataclass(frozen=True)
class SubtaskParams:
    """The controller's parameters (paper defaults; metres and radians)."""

    insert_translate_m: float | None = None  # None: one wound width from the plan (9 mm)
    insert_rotate_rad: float = math.radians(40.0)
    insert_final_m: float = 0.002
    insert_tilt_rad: float = math.radians(20.0)  # tip-to-centre line from vertical
    standoff_m: float = 0.004  # pre-insertion tip distance in front of the wall
    extract_grasp_from_tip_m: float = 0.002
    extract_pullout_m: float = 0.015  # after the twist: clear the needle body of the tissue
    handover_grasp_below_swage_m: float = 0.002
    # The wire this deep in g1's jaw at the handover (tool z = -depth). The jaw catches a wire
    # from about 7 mm behind the grasp point to the finger tips 1.2 mm beyond it, so aiming at
    # the grasp point itself misses an approach that falls 1.2 mm short; 3 mm deep leaves about
    # 4 mm either way (as ``regrasp_depth_m`` for the thread). The needle hangs in mid-air
    # there: the fingers passing beyond the wire touch nothing.
    handover_grasp_depth_m: float = 0.003
    approach_m: float = 0.008  # jaw approach distance before a grasp
    sweep_tip_clearance_m: float = 0.0003  # finger tips above the ridge top when sweeping
    sweep_height_m: float = 0.010  # travel height above the ridge top
    sweep_side_m: float = 0.022  # "move right" / "the other side": clear of the needle tip
    retreat_m: float = 0.010
    handover_height_m: float = 0.035  # needle centre above the ridge top at handover
    twist_waypoints: int = 2
    cinch_direction_site: tuple[float, float, float] = (-0.2, 0.7, 0.7)  # along the wound, up
    jaw_tip_m: float = 0.0012  # finger tips beyond the grasp point (gripper geometry)
    jaw_open_rad: float = 0.5  # about 4.5 mm between the fingers at the grasp point
    jaw_closed_rad: float = 0.0
    # Regrasps of the thread when the cinch pull D_i leaves g2's reach (see plan_extraction):
    regrasp_from_exit_m: float = 0.006  # g1 takes the taut thread this far out of the exit
    regrasp_depth_m: float = 0.003  # the thread this deep in g1's jaw (tolerance both ways)
    regrasp_clear_m: float = 0.025  # a stroke ends this far short of the swage (needle, g2)
    regrasp_min_m: float = 0.010  # a shorter stroke is no stroke: the pull cannot be finished
    regrasp_max: int = 12  # more strokes than this: the suture is refused
    # Where g2 holds the thread during the pre-insertion (site frame from the insertion point:
    # towards the insertion side, back along the wound, up): low on the insertion side,
    # beyond the needle's reach, so g2's shaft does not hide the needle from the camera.
    g2_hold_across_m: float = 0.030
    g2_hold_back_m: float = 0.008
    g2_hold_up_m: float = 0.003
    # A thread sweep runs along the wound centre from this many suture spacings before the
    # suture to ``sweep_end_m`` before it.
    sweep_start_spacings: float = 0.8
    sweep_end_m: float = 0.002
    sweep_approach_tilt: float = 0.4  # the sweeping jaw's approach, down and this much across (tan)
    # The extraction grasp's approach: down, this much towards the insertion side and this
    # much back along the wound (behind the needle plane, far from the camera).
    extract_approach_across: float = 0.5
    extract_approach_back: float = 0.8
    # Where g1 waits once it let go of the thread in the extraction (from the suture site:
    # towards the insertion side, up), clear of the view of the handover over the next suture.
    g1_away_across_m: float = 0.035
    g1_away_up_m: float = 0.030

    def translate_m(self, plan: SuturePlan) -> float:
        return plan.width_m if self.insert_translate_m is None else self.insert_translate_m


@dataclass(frozen=True)
class Move:
    """One gripper motion: a tool pose (``T_left_tool``), a jaw angle, or both in turn.

    ``path`` (servo) streams a straight Cartesian line; otherwise ``move_cp`` is used.
    """

    arm: Arm
    T_left_tool: Array | None = None
    jaw_rad: float | None = None
    path: bool = False

    def __post_init__(self) -> None:
        if self.arm not in ARMS:
            raise ValueError(f"unknown arm {self.arm!r}")
        if self.T_left_tool is None and self.jaw_rad is None:
            raise ValueError("a move needs a pose or a jaw angle")


@dataclass(frozen=True)
class Step:
    """Moves done together, then the physical event ``event`` (see ``EVENTS``)."""

    name: str
    moves: tuple[Move, ...] = ()
    event: StepEvent = ""
    arm: Arm | Literal[""] = ""  # the arm the event concerns

    def __post_init__(self) -> None:
        if self.event not in EVENTS:
            raise ValueError(f"unknown step event {self.event!r}")
        if self.event and self.arm not in ARMS:
            raise ValueError(f"step event {self.event!r} needs an arm")


@dataclass(frozen=True)
class SubtaskPlan:
    """A subtask as steps; ``pivot_left`` is the commanded twist axis point (insertion),
    ``pull_m`` the planned thread pull (extraction)."""

    phase: Phase
    suture: int
    steps: tuple[Step, ...]
    pivot_left: Array | None = None
    pull_m: float = 0.0
    info: dict = field(default_factory=dict)


class Unreachable(ValueError):
    """A subtask the arms cannot carry out within their reach (why, for the surgeon)."""


# --- frames ----------------------------------------------------------------------------------


def site_frame(plan: SuturePlan, i: int) -> Array:
    """T_left_site of suture i (1-based): x across (to extraction), y along, z up, at the top."""
    if not 1 <= i <= plan.n:
        raise ValueError(f"suture {i} outside 1..{plan.n}")
    x = normalize(plan.width_direction)
    y = normalize(plan.direction - (plan.direction @ x) * x)
    z = np.cross(x, y)
    return make_T(np.column_stack([x, y, z]), plan.positions[i - 1])


def needle_frame(center: Array, tip_dir: Array, normal: Array) -> Array:
    """T_left_needle with x towards the tip, z the normal (the ``Needle`` convention)."""
    n = normalize(normal)
    x = normalize(tip_dir - (tip_dir @ n) * n)
    return make_T(np.column_stack([x, np.cross(n, x), n]), center)


def tool_for_needle(T_left_tool: Array, T_left_needle_est: Array, T_left_needle_goal: Array) -> Array:
    """Tool pose that brings the (rigidly held) estimated needle to ``T_left_needle_goal``."""
    return T_left_needle_goal @ invert_T(T_left_needle_est) @ T_left_tool


def rotate_about(T: Array, axis: Array, angle: float, point: Array) -> Array:
    """T rotated by ``angle`` about the line through ``point`` along ``axis``."""
    R = axis_angle_to_R(axis, angle)
    return make_T(R, point - R @ point) @ T


def translate(T: Array, v: Array) -> Array:
    out = T.copy()
    out[:3, 3] = out[:3, 3] + v
    return out


def arc_point(T_left_needle: Array, radius: float, t: float) -> tuple[Array, Array]:
    """Point and unit tangent (towards the swage) at arc angle t of a needle frame."""
    R, c = T_left_needle[:3, :3], T_left_needle[:3, 3]
    p = c + radius * (R @ np.array([math.cos(t), math.sin(t), 0.0]))
    tan = R @ np.array([-math.sin(t), math.cos(t), 0.0])
    return p, tan


def grasp_pose(point: Array, tangent: Array, approach: Array, near: Array | None = None) -> Array:
    """Jaw pose grasping a wire at ``point``: tool y along the wire, z the approach
    (made perpendicular to the wire), x = y cross z (the opening direction).

    The two jaws are alike, so the pose rolled half a turn about z grasps the same way; with
    ``near`` (a current tool pose) the one needing the smaller wrist rotation is returned."""
    y = normalize(tangent)
    z = normalize(approach - (approach @ y) * y)
    T = make_T(np.column_stack([np.cross(y, z), y, z]), point)
    if near is not None:
        flipped = T @ np.diag([-1.0, -1.0, 1.0, 1.0])
        if _rot_angle(flipped[:3, :3], near[:3, :3]) < _rot_angle(T[:3, :3], near[:3, :3]):
            return flipped
    return T


def _rot_angle(Ra: Array, Rb: Array) -> float:
    return float(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1.0) / 2.0, -1.0, 1.0)))


def carried_estimate(est: NeedlePose, T_left_tool_then: Array, T_left_tool_now: Array) -> NeedlePose:
    """The estimate of a needle held rigidly in a jaw, carried along the jaw's measured motion."""
    import dataclasses

    T = T_left_tool_now @ invert_T(T_left_tool_then)
    move = lambda q: T[:3, :3] @ q + T[:3, 3]  # noqa: E731
    return dataclasses.replace(est, center=move(est.center), tip=move(est.tip), swage=move(est.swage),
                               normal=T[:3, :3] @ est.normal)


# --- targets ----------------------------------------------------------------------------------


def insertion_needle_pose(plan: SuturePlan, i: int, radius: float, tilt_rad: float) -> Array:
    """Needle pose with its tip on insertion point i, normal along the wound (+y of the site)
    and the tip-to-centre line ``tilt_rad`` from vertical, the tip on the wound side, so the
    tip's direction of travel points across the wound, ``tilt_rad`` above horizontal."""
    S = site_frame(plan, i)
    x, y, z = S[:3, 0], S[:3, 1], S[:3, 2]
    tip_dir = math.sin(tilt_rad) * x - math.cos(tilt_rad) * z  # centre -> tip
    tip = plan.insertion[i - 1]
    return needle_frame(tip - radius * tip_dir, tip_dir, y)


# --- subtasks ---------------------------------------------------------------------------------


def plan_pre_insertion(plan: SuturePlan, i: int, est: NeedlePose, tools: dict[str, Array],
                       p: SubtaskParams) -> SubtaskPlan:
    """Rotate the needle (normal along the wound, tip-to-centre 20 degrees from vertical) and
    bring the tip to ``standoff_m`` in front of insertion point i; g2 holds the thread
    forward meanwhile (it pushes on the -x side, in front of the needle plane)."""
    S = site_frame(plan, i)
    x, y, z = S[:3, 0], S[:3, 1], S[:3, 2]
    goal = translate(insertion_needle_pose(plan, i, est.radius_m, p.insert_tilt_rad), -p.standoff_m * x)
    T_g1 = tool_for_needle(tools["g1"], est.T_left_needle, goal)
    # (``g2_hold_*``: g2's shaft does not hide the needle when the insertion measures it)
    hold_point = plan.insertion[i - 1] - p.g2_hold_across_m * x - p.g2_hold_back_m * y + p.g2_hold_up_m * z
    T_g2 = grasp_pose(hold_point, x, -z, near=tools["g2"])
    steps = (
        Step("align needle, hold thread", (Move("g1", T_g1), Move("g2", T_g2, p.jaw_closed_rad))),
    )
    return SubtaskPlan(Phase.PRE_INSERTION, i, steps)


def plan_insertion(plan: SuturePlan, i: int, est: NeedlePose, tools: dict[str, Array],
                   p: SubtaskParams) -> SubtaskPlan:
    """Tip to the insertion point, then the 3-step twist (9 mm, 40 degrees, 2 mm), release."""
    S = site_frame(plan, i)
    x, y, z = S[:3, 0], S[:3, 1], S[:3, 2]
    goal = insertion_needle_pose(plan, i, est.radius_m, p.insert_tilt_rad)
    T0 = tool_for_needle(tools["g1"], est.T_left_needle, goal)
    T1 = translate(T0, p.translate_m(plan) * x)
    pivot = goal[:3, 3] + p.translate_m(plan) * x  # the estimated centre after the translation
    twist = []
    for k in range(1, p.twist_waypoints + 1):
        twist.append(rotate_about(T1, -y, p.insert_rotate_rad * k / p.twist_waypoints, pivot))
    T3 = translate(twist[-1], p.insert_final_m * x)
    T_out = translate(T3, -p.retreat_m * x + p.retreat_m * z)
    g2_home = tools.get("g2_home")
    steps = [
        Step("begin", (), "insert_start", "g1"),
        Step("tip to insertion point", (Move("g1", T0, path=True),)
             + ((Move("g2", g2_home),) if g2_home is not None else ())),
        Step(TRANSLATE_STEP, (Move("g1", T1, path=True),)),
    ]
    steps += [Step(f"twist {k + 1}", (Move("g1", T, path=True),)) for k, T in enumerate(twist)]
    steps += [
        Step("translate 2 mm", (Move("g1", T3, path=True),), "insert_end", "g1"),
        Step("release", (Move("g1", jaw_rad=p.jaw_open_rad),), "release", "g1"),
        Step("retreat", (Move("g1", T_out),)),
    ]
    return SubtaskPlan(Phase.INSERTION, i, tuple(steps), pivot_left=pivot,
                       info={"pivot_tool": invert_T(T1) @ np.append(pivot, 1.0)})


def _sweep(plan: SuturePlan, i: int, arm: str, p: SubtaskParams, side: float, hold: bool,
           approach: Array, near: Array) -> list[Step]:
    """One jaw down the wound centre towards suture i at thread height, then lifting aside."""
    S = site_frame(plan, i)
    x, y, z = S[:3, 0], S[:3, 1], S[:3, 2]
    top = plan.positions[i - 1]
    start = top - p.sweep_start_spacings * plan.spacing_m * y
    end = top - p.sweep_end_m * y
    low = p.sweep_tip_clearance_m + p.jaw_tip_m  # grasp point height so the tips clear the top
    R = grasp_pose(np.zeros(3), x, approach, near=near)[:3, :3]
    T_above = make_T(R, start + p.sweep_height_m * z)
    T_down = make_T(R, start + low * z)
    T_along = make_T(R, end + low * z)
    T_lift = make_T(R, end + p.sweep_height_m * z + side * p.sweep_side_m * x)
    ev = "sweep_hold" if hold else "sweep"
    return [
        Step(f"{arm} above the wound centre", (Move(arm, T_above, p.jaw_closed_rad),)),
        Step(f"{arm} down to the thread", (Move(arm, T_down, path=True),)),
        Step(f"{arm} down the wound centre", (Move(arm, T_along, path=True),), ev, arm),
        Step(f"{arm} lift the thread", (Move(arm, T_lift, path=True),)),
    ]


def plan_thread_sweep(plan: SuturePlan, i: int, tools: dict[str, Array], p: SubtaskParams,
                      mode: ThreadMode) -> SubtaskPlan:
    """``mode``: 'stitch2' (g1 then g2, g1 holds), 'push' (STITCH 1.0: g2 alone), 'none'."""
    if mode not in get_args(ThreadMode):
        raise ValueError(f"unknown thread management {mode!r}")
    S = site_frame(plan, i)
    z = S[:3, 2]
    x = S[:3, 0]
    steps: list[Step] = []
    down_left = normalize(-z - p.sweep_approach_tilt * x)
    down_right = normalize(-z + p.sweep_approach_tilt * x)
    if mode == "stitch2":
        g1 = _sweep(plan, i, "g1", p, +1.0, True, down_left, tools["g1"])
        g2 = _sweep(plan, i, "g2", p, -1.0, False, down_right, tools["g2"])
        # g2 travels to its start above the wound while g1 lifts the thread aside.
        lift = g1[-1]
        steps += g1[:-1] + [Step(lift.name + "; g2 above the wound centre", lift.moves + g2[0].moves)] + g2[1:]
    elif mode == "push":
        steps += _sweep(plan, i, "g2", p, -1.0, True, down_right, tools["g2"])
    if mode != "none":
        steps.append(Step("g2 home", (Move("g2", tools["g2_home"]),), "let_go_thread", "g2"))
    return SubtaskPlan(Phase.THREAD_SWEEP, i, tuple(steps))


def plan_extraction(plan: SuturePlan, i: int, est: NeedlePose, tools: dict[str, Array],
                    p: SubtaskParams, reach: Reach | None = None) -> SubtaskPlan:
    """g2 grasps 2 mm from the tip, twists out (mirroring the insertion), pulls D_i.

    With ``reach`` known, a pull D_i that would carry g2 out of its reach is cut at the edge
    of it and finished by g1 as a person would: g1 takes the taut thread just out of the
    exit, pulls it along the thread, lets go and takes it again nearer the tissue, until D_i
    is drawn (:func:`plan_regrasps`); ``info['regrasps']`` counts the strokes. Raises
    :class:`Unreachable` when even that cannot be done."""
    S = site_frame(plan, i)
    x, y, z = S[:3, 0], S[:3, 1], S[:3, 2]
    T_n = est.T_left_needle
    t = p.extract_grasp_from_tip_m / est.radius_m
    point, tan = arc_point(T_n, est.radius_m, t)
    # The wire there runs in the wound's cross-section, so the jaw comes in across it, from
    # behind the needle plane (far from the camera) and above: the shaft stays behind the
    # needle in the camera's view while it is measured and handed over.
    approach = normalize(-z - p.extract_approach_across * x - p.extract_approach_back * y)
    T_grasp = grasp_pose(point, tan, approach, near=tools["g2"])
    T_pre = translate(T_grasp, -p.approach_m * T_grasp[:3, 2])
    pivot = est.center
    twist = [rotate_about(T_grasp, -y, p.insert_rotate_rad * k / p.twist_waypoints, pivot)
             for k in range(1, p.twist_waypoints + 1)]
    pull_dir = normalize(x + z)
    T_out = translate(twist[-1], p.extract_pullout_m * pull_dir)
    D_i = float(plan.cinch_m[i - 1])
    # Cinch: pull D_i along the wound (the way the running suture goes on) and up, clear of
    # the tissue; one move, the thread following the jaw.
    d = p.cinch_direction_site
    cinch_dir = normalize(d[0] * x + d[1] * y + d[2] * z)
    # g1 lets go and clears the view of the handover over the next suture.
    g1_away = make_T(tools["g1"][:3, :3], plan.positions[i - 1] - p.g1_away_across_m * x + p.g1_away_up_m * z)
    g2_pull = D_i if reach is None else min(D_i, reach.extent("g2", T_out[:3, 3], cinch_dir))
    T_cinch = translate(T_out, g2_pull * cinch_dir)
    strokes: list[float] = []
    if g2_pull < D_i:
        # the swage where the cinch leaves it (the needle rigid in g2's jaw since the grasp)
        swage = (T_cinch @ invert_T(T_grasp) @ np.append(est.swage, 1.0))[:3]
        regrasp, strokes = plan_regrasps(plan, i, swage, D_i - g2_pull, tools["g1"], p, reach)
        cinch_moves = [Step(f"pull {1000 * g2_pull:.0f} mm, to the edge of g2's reach", (Move("g2", T_cinch),),
                            "pull", "g2")]
        cinch_moves += regrasp
        cinch_moves += [Step("g1 clear of the view", (Move("g1", g1_away),)),
                        Step("thread cinched", (), "cinch", "g2")]
    else:
        cinch_moves = [Step("cinch", (Move("g2", T_cinch),), "cinch", "g2")]
    steps = [
        Step("g2 approach", (Move("g2", T_pre, p.jaw_open_rad),)),
        Step("g2 to 2 mm from the tip", (Move("g2", T_grasp, path=True),)),
        Step("g2 grasp", (Move("g2", jaw_rad=p.jaw_closed_rad),), "grasp", "g2"),
    ]
    steps += [Step(f"twist out {k + 1}", (Move("g2", T, path=True),)) for k, T in enumerate(twist)]
    steps += [
        Step("pull the needle out; g1 lets go of the thread",
             (Move("g2", T_out, path=True), Move("g1", g1_away, p.jaw_open_rad)), "extract", "g2"),
        Step("thread free of g1", (), "let_go_thread", "g1"),
    ]
    steps += cinch_moves
    if i < plan.n:  # then the needle goes to the handover position over the next suture
        nxt = site_frame(plan, i + 1)
        # the estimated centre carried by the tool's translation goes over the next site (a
        # pure translation of the tool: no rotation product to lose orthonormality in)
        centre = T_n[:3, 3] + T_cinch[:3, 3] - T_grasp[:3, 3]
        T_hand = translate(T_cinch, nxt[:3, 3] + p.handover_height_m * nxt[:3, 2] - centre)
        steps.append(Step("needle to the handover position", (Move("g2", T_hand),)))
    return SubtaskPlan(Phase.EXTRACTION, i, tuple(steps), pivot_left=pivot, pull_m=D_i,
                       info={"pivot_tool": invert_T(T_grasp) @ np.append(pivot, 1.0), "g2_pull_m": g2_pull,
                             "regrasps": len(strokes)})


def plan_regrasps(plan: SuturePlan, i: int, swage: Array, rest_m: float, T_g1: Array, p: SubtaskParams,
                  reach: Reach) -> tuple[list[Step], list[float]]:
    """g1 draws the ``rest_m`` of the cinch g2 could not: strokes along the taut thread.

    The thread runs taut from the exit (the plan's extraction point) to ``swage`` (the needle
    in g2, at the edge of its reach). g1 closes on it ``regrasp_from_exit_m`` out of the exit,
    the thread ``regrasp_depth_m`` deep in the jaw, and pulls it straight along itself (every
    mm of the stroke draws a mm through the tissue), at most to its own reach and
    ``regrasp_clear_m`` short of the swage; then lets go and takes it again as near the
    tissue as before. Returns the steps and the stroke lengths; raises :class:`Unreachable`
    if g1 has room for no stroke of ``regrasp_min_m`` (or of what is left, if less) or more
    than ``regrasp_max`` strokes are needed."""
    S = site_frame(plan, i)
    z = S[:3, 2]
    exit_ = plan.extraction[i - 1]
    u = normalize(swage - exit_)
    g0 = exit_ + p.regrasp_from_exit_m * u
    along = float(np.linalg.norm(swage - g0)) - p.regrasp_clear_m
    room = min(along, reach.extent("g1", g0, u))  # the longest stroke g1 can make
    if not room >= min(rest_m, p.regrasp_min_m):
        raise Unreachable(f"the cinch pull leaves g2's reach {1000 * rest_m:.0f} mm short and g1 can pull the thread "
                          f"only {1000 * max(room, 0.0):.0f} mm at a time")
    stroke = min(rest_m, room)
    k = int(math.ceil(rest_m / stroke - 1e-9))
    if k > p.regrasp_max:
        raise Unreachable(f"the cinch pull leaves g2's reach {1000 * rest_m:.0f} mm short: {k} regrasps of "
                          f"{1000 * stroke:.0f} mm needed (at most {p.regrasp_max})")
    T = grasp_pose(g0, u, -z, near=T_g1)
    T_take = translate(T, p.regrasp_depth_m * T[:3, 2])  # the thread at tool z = -depth
    T_pre = translate(T_take, -p.approach_m * T[:3, 2])
    strokes = [stroke] * (k - 1) + [rest_m - stroke * (k - 1)]
    steps: list[Step] = []
    for j, L in enumerate(strokes, 1):
        steps += [
            Step(f"g1 over the thread ({j}/{k})", (Move("g1", T_pre, p.jaw_open_rad),)),
            Step(f"g1 down to the thread ({j}/{k})", (Move("g1", T_take, path=True),)),
            Step(f"g1 takes the thread ({j}/{k})", (Move("g1", jaw_rad=p.jaw_closed_rad),), "grasp_thread", "g1"),
            Step(f"g1 pulls {1000 * L:.0f} mm ({j}/{k})", (Move("g1", translate(T_take, L * u), path=True),),
                 "pull", "g1"),
            Step(f"g1 lets go of the thread ({j}/{k})", (Move("g1", jaw_rad=p.jaw_open_rad),), "release_thread", "g1"),
        ]
    return steps, strokes


def _arc_angle(est: NeedlePose, point: Array) -> float:
    """Arc angle (0 at the tip, counter-clockwise about the normal) of a point near the circle."""
    T = est.T_left_needle
    v = T[:3, :3].T @ (point - T[:3, 3])
    t = math.atan2(v[1], v[0])
    return t if t >= -0.5 else t + 2 * math.pi


def plan_handover(plan: SuturePlan, i: int, est: NeedlePose, tools: dict[str, Array],
                  p: SubtaskParams, align: bool = True, remeasure: bool = False) -> SubtaskPlan:
    """Align the needle over suture i (normal along the wound, endpoints
    level), g1 grasps 2 mm below the swage end, g2 releases and goes home.

    The needle is where the extraction left it (over suture i). Without ``align``
    (STITCH 1.0) it is not rotated and g1 grasps it as it hangs, approaching from above.
    With ``remeasure`` (and ``align``) g2 aligns the needle alone and ``info['remeasure_at']``
    is the index of the first grasp step: the controller measures the aligned needle there
    and plans g1's grasp from that estimate (:func:`plan_handover_grasp`) instead of from
    this one carried through the rotation; ``info['T_g2_est']`` is g2 when ``est`` was made."""
    S = site_frame(plan, i)
    x, y = S[:3, 0], S[:3, 1]
    if align:
        # Endpoints level, the arc hanging below them (a U): tip towards +x, swage towards
        # -x, normal along the wound (+y), the same face the insertion pose needs.
        goal = needle_frame(est.center, x, y)
        T_g2 = tool_for_needle(tools["g2"], est.T_left_needle, goal)
        aligned = carried_estimate(est, tools["g2"], T_g2)
    else:
        T_g2, aligned = tools["g2"], est
    grasp = plan_handover_grasp(plan, i, aligned, tools, p, align=align).steps
    if align and remeasure:
        steps = (Step("g2 aligns the needle", (Move("g2", T_g2),)),) + grasp
        return SubtaskPlan(Phase.HANDOVER, i, steps, info={"remeasure_at": 1, "T_g2_est": tools["g2"]})
    first = grasp[0]
    steps = (Step("g2 aligns the needle; g1 approaches", (Move("g2", T_g2),) + first.moves),) + grasp[1:]
    return SubtaskPlan(Phase.HANDOVER, i, steps, info={"T_g2_est": tools["g2"]})


def plan_handover_grasp(plan: SuturePlan, i: int, est: NeedlePose, tools: dict[str, Array],
                        p: SubtaskParams, align: bool = True) -> SubtaskPlan:
    """g1 takes the needle in g2 (estimate ``est``, where it is now) 2 mm below its swage
    end, the wire ``handover_grasp_depth_m`` deep in the jaw; g2 releases and goes home."""
    S = site_frame(plan, i)
    x, z = S[:3, 0], S[:3, 2]
    point, tan = _handover_point(est, p)
    # The U's ends are vertical there, so g1 comes in level from its own (-x) side: its
    # shaft then stays clear of the needle, and once the needle is turned for insertion the
    # jaw points down the wall with the shaft up towards g1's remote centre.
    approach = x if align else -z
    T_g1 = grasp_pose(point, tan, approach, near=tools["g1"])
    T_g1 = translate(T_g1, p.handover_grasp_depth_m * T_g1[:3, 2])  # the wire deep in the jaw
    T_g1_pre = translate(T_g1, -p.approach_m * T_g1[:3, 2])
    steps = (
        Step("g1 approaches", (Move("g1", T_g1_pre, p.jaw_open_rad),)),
        Step("g1 to 2 mm below the swage end", (Move("g1", T_g1, path=True),)),
        Step("g1 grasp", (Move("g1", jaw_rad=p.jaw_closed_rad),), "grasp", "g1"),
        Step("g2 release", (Move("g2", jaw_rad=p.jaw_open_rad),), "release", "g2"),
        Step("g2 home", (Move("g2", tools["g2_home"]),)),
    )
    return SubtaskPlan(Phase.HANDOVER, i, steps)


def _handover_point(est: NeedlePose, p: SubtaskParams) -> tuple[Array, Array]:
    """Where g1 takes the needle at the handover (point and wire tangent, left frame): 2 mm
    along the arc from the estimated swage end (its own estimate, not the semicircle's far
    end from the tip), towards the tip."""
    t = _arc_angle(est, est.swage) - p.handover_grasp_below_swage_m / est.radius_m
    return arc_point(est.T_left_needle, est.radius_m, t)


def handover_disagreement(a: NeedlePose, b: NeedlePose, p: SubtaskParams) -> tuple[float, float]:
    """How far apart two estimates of one needle put g1's handover grasp: the distance
    between their grasp points (m) and the angle between their wires there (rad)."""
    (pa, ta), (pb, tb) = _handover_point(a, p), _handover_point(b, p)
    return float(np.linalg.norm(pa - pb)), float(np.arccos(np.clip(abs(float(ta @ tb)), 0.0, 1.0)))
