"""Can the arms carry a plan out? Checked when the plan is made, before the surgeon approves.

The check is a dry run of the subtasks themselves: each suture's pre-insertion, insertion,
thread sweep, extraction (with its cinch and any regrasps) and handover are planned by the
same functions the controller runs (:mod:`core.control.subtasks`), from a nominal needle (the
semicircle of the nominal radius, held where the subtasks grasp it, carried along the planned
motions) instead of an estimate; every tool goal they ask for is checked against the arms'
reach (:class:`~core.control.workspace.Reach`: a box per arm in its base frame, less a
``margin_m`` kept for the estimates' errors). So the prediction is the motion the arm will
actually be asked to make, within the estimates' errors: a cinch pull that leaves g2's reach
is predicted with the regrasps that will finish it (``Prediction.regrasps``), and a suture no
plan can carry out is refused with the reason, before the needle is in the tissue.

Refusals are typed by the subtask that cannot be carried out (``core.events.ERROR_TYPES``):
the insertion (I), the pre-insertion alignment (A), the extraction grasp or the handover
(M), the thread sweep or the cinch pull (T: the thread cannot be managed or cinched).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from core.control import subtasks as st
from core.control.machine import Phase
from core.control.workspace import Reach, Workspace
from core.events import ErrorType
from core.geometry import Array, make_T
from core.needle.pose import NeedlePose, Quality
from core.suture_plan import SuturePlan

__all__ = ["Prediction", "Refusal", "Workspace", "check_plan", "predict", "refusal_type"]

_KIND: dict[Phase, ErrorType] = {Phase.PRE_INSERTION: "A", Phase.INSERTION: "I", Phase.THREAD_SWEEP: "T",
                                 Phase.EXTRACTION: "M", Phase.HANDOVER: "M"}


def refusal_type(sub: st.SubtaskPlan, k: int) -> ErrorType:
    """The error type of step ``k`` of ``sub`` when it cannot be carried out (at planning or
    refused by the robot), by what could not be done: the cinch pull with its regrasps or the
    thread sweep (T), the insertion (I), a grasp in the extraction or handover (M), the
    pre-insertion alignment (A)."""
    if sub.phase is Phase.EXTRACTION and k in _cinch_steps(sub):
        return "T"
    return _KIND[sub.phase]


@dataclass(frozen=True)
class Refusal:
    """Suture ``suture`` cannot be carried out: the subtask that cannot, the error type it
    fails with and why."""

    suture: int
    phase: Phase
    error_type: ErrorType
    reason: str


@dataclass(frozen=True)
class Prediction:
    """What the dry run of suture ``suture`` predicts: a refusal, or the regrasps its cinch
    needs (0: g2 pulls D_i alone) and how far g2 pulls itself (m)."""

    suture: int
    refusal: Refusal | None = None
    regrasps: int = 0
    g2_pull_m: float = 0.0


def _nominal(T_left_needle: Array, radius: float) -> NeedlePose:
    """The nominal needle (a semicircle) at a pose, as an exact estimate."""
    R, c = T_left_needle[:3, :3], T_left_needle[:3, 3]
    return NeedlePose(center=c, normal=R[:, 2], radius_m=radius, tip=c + radius * R[:, 0],
                      swage=c - radius * R[:, 0], covariance=np.eye(13) * 1e-10, n_measurements=1,
                      confidence=1.0, quality=Quality.GOOD)


def _held_by_g1(T_left_needle: Array, radius: float, p: st.SubtaskParams, near: Array) -> Array:
    """g1's tool pose holding the needle 2 mm below its swage end (the handover grasp, the
    wire ``handover_grasp_depth_m`` deep in the jaw)."""
    t = math.pi - p.handover_grasp_below_swage_m / radius
    point, tan = st.arc_point(T_left_needle, radius, t)
    T = st.grasp_pose(point, tan, T_left_needle[:3, 0], near=near)
    return st.translate(T, p.handover_grasp_depth_m * T[:3, 2])


def _carry(sub: st.SubtaskPlan, arm: str, T_tool: Array) -> Array:
    """Where ``arm`` ends after ``sub`` (its last pose goal, else where it was)."""
    for step in sub.steps:
        for mv in step.moves:
            if mv.arm == arm and mv.T_left_tool is not None:
                T_tool = mv.T_left_tool
    return T_tool


def _misses(sub: st.SubtaskPlan, reach: Reach) -> tuple[str, str, float, int] | None:
    """The first (arm, step, distance outside, step index) of ``sub``'s pose goals out of reach."""
    for k, step in enumerate(sub.steps):
        for mv in step.moves:
            if mv.T_left_tool is not None:
                miss = reach.miss(mv.arm, mv.T_left_tool[:3, 3])
                if miss > 0.0:
                    return mv.arm, step.name, miss, k
    return None


def _cinch_steps(sub: st.SubtaskPlan) -> range:
    """The indices of the extraction's cinch steps (g2's pull to the cinch, regrasps included)."""
    ev = [s.event for s in sub.steps]
    first = next(k for k, e in enumerate(ev) if e in ("pull", "cinch"))
    return range(first, ev.index("cinch") + 1)


def predict(plan: SuturePlan, i: int, reach: Reach, radius_m: float, tools: Mapping[str, Array],
            p: st.SubtaskParams = st.SubtaskParams()) -> Prediction:
    """Dry-run suture ``i`` from the tools' poses ``tools`` ('g1', 'g2', 'g2_home'; left
    frame), the needle of nominal radius ``radius_m`` in g1."""
    ws = reach.workspace

    def refuse(phase: Phase, why: str, kind: ErrorType | None = None) -> Prediction:
        return Prediction(i, Refusal(i, phase, kind or _KIND[phase], why))

    tools = dict(tools)
    # pre-insertion: the needle in g1, held as the handover leaves it, U-shaped over the site
    S = st.site_frame(plan, i)
    T_n = st.needle_frame(S[:3, 3] + p.handover_height_m * S[:3, 2], S[:3, 0], S[:3, 1])
    g1 = _held_by_g1(T_n, radius_m, p, tools["g1"])
    est = _nominal(T_n, radius_m)
    pre = st.plan_pre_insertion(plan, i, est, {**tools, "g1": g1}, p)
    g1_aligned = _carry(pre, "g1", g1)
    est = _nominal(g1_aligned @ np.linalg.inv(g1) @ T_n, radius_m)
    tools = {**tools, "g1": g1_aligned, "g2": _carry(pre, "g2", tools["g2"])}
    ins = st.plan_insertion(plan, i, est, tools, p)
    T3 = next(s.moves[0].T_left_tool for s in ins.steps if s.event == "insert_end")
    T_in = T3 @ np.linalg.inv(g1_aligned) @ est.T_left_needle  # the needle left in the tissue
    tools = {**tools, "g1": _carry(ins, "g1", g1_aligned), "g2": _carry(ins, "g2", tools["g2"])}
    sweep = st.plan_thread_sweep(plan, i, tools, p, "stitch2")
    tools = {**tools, "g1": _carry(sweep, "g1", tools["g1"]), "g2": _carry(sweep, "g2", tools["g2"])}
    for sub in (pre, ins, sweep):
        hit = _misses(sub, reach)
        if hit is not None:
            return refuse(sub.phase, f"{hit[1]!r} lies {1000 * hit[2]:.0f} mm outside {hit[0]}'s workspace "
                                     f"(margin {1000 * ws.margin_m:.0f} mm)")
    try:
        ext = st.plan_extraction(plan, i, _nominal(T_in, radius_m), tools, p, reach=reach)
    except st.Unreachable as exc:
        return refuse(Phase.EXTRACTION, str(exc), "T")
    hit = _misses(ext, reach)
    if hit is not None:
        return refuse(Phase.EXTRACTION, f"{hit[1]!r} lies {1000 * hit[2]:.0f} mm outside {hit[0]}'s workspace "
                                    f"(margin {1000 * ws.margin_m:.0f} mm)", refusal_type(ext, hit[3]))
    if i < plan.n:  # the handover over the next site, the needle where the extraction leaves it
        T_grasp = next(s.moves[0].T_left_tool for s in ext.steps if s.name == "g2 to 2 mm from the tip")
        T_end = _carry(ext, "g2", T_grasp)
        T_hand_needle = T_end @ np.linalg.inv(T_grasp) @ T_in
        hand = st.plan_handover(plan, i + 1, _nominal(T_hand_needle, radius_m),
                                {**tools, "g1": _carry(ext, "g1", tools["g1"]), "g2": T_end}, p)
        hit = _misses(hand, reach)
        if hit is not None:
            return refuse(Phase.HANDOVER, f"{hit[1]!r} lies {1000 * hit[2]:.0f} mm outside {hit[0]}'s workspace "
                                      f"(margin {1000 * ws.margin_m:.0f} mm)")
    return Prediction(i, None, int(ext.info["regrasps"]), float(ext.info["g2_pull_m"]))


def check_plan(plan: SuturePlan, T_left_base: Mapping[str, Array], ws: Workspace,
               p: st.SubtaskParams = st.SubtaskParams(), radius_m: float = 0.012,
               tools: Mapping[str, Array] | None = None) -> dict[int, Refusal]:
    """The sutures of ``plan`` the arms cannot carry out (by suture index; empty: all can).

    ``tools``: the tools' poses now (left frame: 'g1', 'g2', 'g2_home'); without them each
    arm is taken to start from its home over the wound (orientations matter little here)."""
    reach = Reach(T_left_base, ws)
    out: dict[int, Refusal] = {}
    for i in range(1, plan.n + 1):
        pr = predict(plan, i, reach, radius_m, tools or _default_tools(plan), p)
        if pr.refusal is not None:
            out[i] = pr.refusal
    return out


def _default_tools(plan: SuturePlan) -> dict[str, Array]:
    S = st.site_frame(plan, 1)
    R = np.column_stack([S[:3, 1], S[:3, 0], -S[:3, 2]])
    mid = plan.positions.mean(axis=0) + 0.04 * S[:3, 2]
    g1 = make_T(R, mid - 0.03 * S[:3, 0])
    g2 = make_T(R, mid + 0.03 * S[:3, 0])
    return {"g1": g1, "g2": g2, "g2_home": g2}
