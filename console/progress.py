"""Where the trial stands, for people: from the durable log and the run's snapshot.

``GET /api/progress`` returns, for the run in progress: the five subtasks of the current
suture with the current one (elapsed and typical duration), one entry per planned suture
(done / failed with its type / skipped / corrected / current / pending), the trial clock and
an estimate of the time left, every failure with the values the world measured and what a
person would check, and the plan review numbers of the suture that awaits approval (and what
changed since the last approved plan). Phase names for people come from one table,
:data:`PHASE_NAMES`; the dashboard shows no raw enum name.
"""

from __future__ import annotations

import asyncio
import logging
import statistics
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

import numpy as np
from fastapi import APIRouter, Request

from console.snapshots import get as _get
from core.control import machine as m
from core.control.machine import Phase

log = logging.getLogger("stitch.progress")

PHASE_NAMES: dict[Phase, str] = {
    Phase.IDLE: "Starting up",
    Phase.PLANNING: "Planning the sutures",
    Phase.AWAITING_APPROVAL: "Waiting for your approval",
    Phase.HANDOVER: "Needle handover (g1 to g2 and back)",
    Phase.PRE_INSERTION: "Pre-insertion alignment",
    Phase.INSERTION: "Needle insertion",
    Phase.THREAD_SWEEP: "Thread sweep",
    Phase.EXTRACTION: "Needle extraction and cinch",
    Phase.REVIEW: "Review the needle estimate",
    Phase.PAUSED: "Paused: robot holding",
    Phase.FAILED: "Failure: robot holding",
    Phase.TAKEN_OVER: "Taken over by a person",
    Phase.DONE: "Trial finished",
    Phase.ABORTED: "Trial aborted",
}
ERROR_NAMES = {"A": "alignment", "T": "thread", "I": "insertion", "M": "missed grasp"}
# What a person would look at first, by error type (the paper's Table I categories).
CHECKS = {
    "A": "Compare the needle circle with the needle on the camera image (tip and swage the right way "
         "round?) and the planned insertion point with the wound wall; re-measure or correct the "
         "needle in g1 by hand.",
    "T": "Look for thread caught around g2, the needle or the wound edge; free it and lay it clear "
         "of the next bite.",
    "I": "Check where the needle entered against the planned point and its depth below the wound "
         "top; a shallow or tilted bite tears out: withdraw and re-seat the needle.",
    "M": "Check that the needle tip (or swage at a handover) is between the jaws that should grasp "
         "it; regrasp it by hand.",
}


def phase_name(phase: Phase | str) -> str:
    """A phase for people; ``phase`` a :class:`Phase` or its value (as the log has it)."""
    if not isinstance(phase, Phase):
        try:
            phase = Phase(phase)
        except ValueError:  # not a phase (an older log's name)
            return phase.replace("_", " ").capitalize()
    return PHASE_NAMES[phase]


@dataclass(frozen=True)
class _Rec:
    seq: int
    t_s: float
    t_wall: float
    kind: str
    data: Mapping[str, Any]


def _recs(records: Iterable[Any]) -> list[_Rec]:
    return [_Rec(int(r.seq), float(r.t_s), float(r.t_wall), str(r.kind), dict(r.data)) for r in records]


def _mm(v_m: float | None, nd: int = 2) -> float | None:
    return None if v_m is None or not np.isfinite(v_m) else round(1000.0 * float(v_m), nd)


# --- the plan review -----------------------------------------------------------------------


def plan_summary(plan: Any) -> dict[str, Any]:
    """The numbers of a plan (left camera frame) a review compares: points and sizes (m)."""
    return {
        "insertion": np.asarray(_get(plan, "insertion"), float),
        "extraction": np.asarray(_get(plan, "extraction"), float),
        "width_m": _get(plan, "width_m"),
        "height_m": _get(plan, "height_m"),
    }


def plan_review(status: Any, suture: int, approved: dict[str, Any] | None) -> dict[str, Any] | None:
    """The numbers a surgeon approves suture ``suture`` on (mm), from the run's snapshot
    (``RunStatus``: plan and needle in the left camera frame, the arms' measured tools).

    ``approved`` is the :func:`plan_summary` of the last approved plan, if known: the
    review says how far this suture's points moved since then."""
    plan = _get(status, "plan")
    if plan is None or suture < 1:
        return None
    ins, ext = np.asarray(_get(plan, "insertion"), float), np.asarray(_get(plan, "extraction"), float)
    n = len(ins)
    if suture > n:
        return None
    i = suture - 1
    out: dict[str, Any] = {"suture": suture, "n_sutures": n, "plan_hash": str(_get(status, "plan_hash", "")),
                           "width_mm": _mm(_get(plan, "width_m")), "height_mm": _mm(_get(plan, "height_m")),
                           "spacing_mm": _mm(_get(plan, "spacing_m")),
                           "bite_span_mm": _mm(float(np.linalg.norm(ext[i] - ins[i])))}
    top = _get(plan, "top_plane")
    if top is not None:  # depth of the insertion point below the fitted wound top
        depth = float(np.dot(np.asarray(top.point, float) - ins[i], np.asarray(top.normal, float)))
        out["insertion_depth_mm"] = _mm(depth)
    d = _get(plan, "thread_length_m")
    cinch = _get(plan, "cinch_m")
    out["thread_length_mm"] = _mm(d)
    out["cinch_mm"] = None if cinch is None else _mm(float(np.asarray(cinch, float)[i]))
    motions = {}
    for arm, goal in (("g1", ins[i]), ("g2", ext[i])):
        p = _get(_get(_get(status, "robot", {}), arm), "position_left_m")
        if p is not None:
            motions[arm] = _mm(float(np.linalg.norm(np.asarray(p, float) - goal)), 1)
    # The straight line from each tool now to its bite point (g1 inserts, g2 extracts): the
    # subtasks' waypoints are planned only once the needle is measured, after the approval,
    # so the status has no planned path whose extent a review could show.
    out["arm_travel_mm"] = motions
    diag = _get(plan, "diagnostics")
    unc: dict[str, Any] = {}
    if diag is not None:
        unc.update(top_rms_mm=_mm(diag.top_rms_m, 3), centre_rms_mm=_mm(diag.centre_rms_m, 3),
                   valid_depth_pct=round(100.0 * float(diag.valid_depth_frac), 1))
    needle = _get(status, "needle")
    if needle is not None:
        unc["needle_tip_3sigma_mm"] = _mm(3.0 * float(_get(needle, "endpoint_std_m", 0.0)), 2)
        unc["needle_confidence"] = round(float(_get(needle, "confidence", 0.0)), 2)
        unc["needle_quality"] = str(getattr(_get(needle, "quality"), "value", _get(needle, "quality", "")))
    out["uncertainty"] = unc
    out["changes"] = _changes(plan_summary(plan), approved, i)
    return out


def _changes(now: dict[str, Any], before: dict[str, Any] | None, i: int) -> dict[str, Any]:
    if before is None:
        return {"known": False, "text": "no approved plan to compare with (first approval of this console)"}
    if before["insertion"].shape != now["insertion"].shape:
        return {"known": True, "text": f"the number of sutures changed ({len(before['insertion'])} to "
                f"{len(now['insertion'])})"}
    d_in = float(np.linalg.norm(now["insertion"][i] - before["insertion"][i]))
    d_out = float(np.linalg.norm(now["extraction"][i] - before["extraction"][i]))
    moved = float(np.max(np.linalg.norm(now["insertion"] - before["insertion"], axis=1)))
    dw = (now["width_m"] - before["width_m"]) if now["width_m"] is not None and before["width_m"] is not None else None
    same = max(d_in, d_out, moved) < 1e-6
    text = ("the same plan as last approved" if same else
            f"insertion point moved {1000 * d_in:.2f} mm, extraction {1000 * d_out:.2f} mm since the last approved plan")
    return {"known": True, "same": same, "insertion_moved_mm": _mm(d_in), "extraction_moved_mm": _mm(d_out),
            "max_insertion_moved_mm": _mm(moved), "width_changed_mm": _mm(dw), "text": text}


# --- progress from the log -----------------------------------------------------------------


def _current_subtask(machine: m.MachineState) -> Phase | None:
    if machine.phase in m.ACTIVE:
        return machine.phase
    here = machine.interrupted if machine.phase is Phase.PAUSED else machine.phase
    if here in m.ACTIVE:
        return here
    if here is Phase.REVIEW:
        return machine.review_phase
    if machine.phase in (Phase.FAILED, Phase.TAKEN_OVER):
        return machine.failed_phase
    return None


def subtasks_of(records: list[_Rec], machine: m.MachineState, now_s: float) -> list[dict[str, Any]]:
    """The five subtasks of the current suture: done / current / review (its needle estimate
    awaits the surgeon) / failed / taken over / pending / not needed. A subtask a person took over is "failed" only if a failure was
    detected in it (since it was last entered or handed back); a voluntary take-over is not
    a failure."""
    i = machine.suture
    cur = _current_subtask(machine)
    nxt = machine.resume_phase if machine.phase is Phase.AWAITING_APPROVAL else None
    durations: dict[str, list[float]] = {}
    done_here: dict[str, float] = {}
    entered: dict[str, float] = {}
    detected = False  # a failure detected in the current subtask, not yet handed back
    for r in records:
        if r.kind == "subtask" and r.data.get("outcome") == "ok":
            durations.setdefault(str(r.data.get("name")), []).append(float(r.data.get("duration_s", 0.0)))
            if r.data.get("suture") == i:
                done_here[str(r.data.get("name"))] = float(r.data.get("duration_s", 0.0))
        elif r.kind == "transition" and r.data.get("to") in m.Phase.__members__:
            entered[str(r.data["to"])] = r.t_s
            if cur is not None and r.data["to"] == cur.value:
                detected = False
        elif r.kind == "failure" and cur is not None:
            detected = r.data.get("suture") == i and r.data.get("subtask") == cur.value
        elif r.kind == "handback":
            detected = False
    order = [p for p in m.SUBTASKS]
    pivot = cur or nxt
    k = order.index(pivot) if pivot in order else len(order)
    out = []
    for j, p in enumerate(order):
        typical = statistics.median(durations[p.value]) if durations.get(p.value) else None
        row: dict[str, Any] = {"phase": p.value, "name": phase_name(p),
                               "typical_s": None if typical is None else round(typical, 1)}
        if p is Phase.HANDOVER and i == 1:
            row["state"] = "not needed"  # the first suture starts with the needle in g1
        elif pivot is None:  # between sutures or after the trial: only what the log shows done
            row["state"] = "done" if p.value in done_here else "not reached"
            if p.value in done_here:
                row["duration_s"] = round(done_here[p.value], 1)
        elif j < k:
            row["state"] = "done"
            if p.value in done_here:
                row["duration_s"] = round(done_here[p.value], 1)
        elif j == k and cur is not None:
            row["state"] = ("failed" if machine.phase is Phase.FAILED or (machine.phase is Phase.TAKEN_OVER and detected)
                            else "taken over" if machine.phase is Phase.TAKEN_OVER
                            else "review" if Phase.REVIEW in (machine.phase, machine.interrupted) else "current")
            if p.value in entered:
                row["elapsed_s"] = round(max(0.0, now_s - entered[p.value]), 1)
        else:
            row["state"] = "next" if j == k else "pending"
        out.append(row)
    return out


def sutures_of(records: list[_Rec], machine: m.MachineState) -> list[dict[str, Any]]:
    """One entry per planned suture: done, failed (type), corrected, skipped, current, pending."""
    n = machine.n_sutures
    rows = [{"index": i, "state": "pending", "errors": [], "corrected": 0} for i in range(1, n + 1)]
    cur = 1
    for r in records:
        d = r.data
        if r.kind in ("approval", "takeover") and isinstance(d.get("suture"), int):
            cur = int(d["suture"])
        if not 1 <= cur <= n:
            continue
        row = rows[cur - 1]
        if r.kind == "failure":
            cur = int(d.get("suture", cur))
            row = rows[cur - 1]
            row["errors"].append(str(d.get("error_type", "")))
            row["state"] = "failed"
        elif r.kind == "handback":
            if d.get("error_type") and row["state"] != "failed":  # typed by the surgeon, not detected
                row["errors"].append(str(d["error_type"]))
            if d.get("choice") == "skip":
                row["state"] = "skipped"
            elif d.get("choice") == "retry":
                row["corrected"] += 1
                row["state"] = "corrected"
            elif d.get("choice") == "end":
                row["state"] = "failed" if row["errors"] else "ended"
        elif r.kind == "suture_done" and isinstance(d.get("index"), int) and 1 <= d["index"] <= n:
            row = rows[int(d["index"]) - 1]
            if row["state"] != "skipped":
                row["state"] = "done" if d.get("closed", True) else "done (gap open)"
            row["duration_s"] = round(float(d.get("duration_s", 0.0)), 1)
    if not machine.terminal and 1 <= machine.suture <= n and rows[machine.suture - 1]["state"] in ("pending", "corrected"):
        rows[machine.suture - 1]["state"] = "current" + (" (corrected)" if rows[machine.suture - 1]["corrected"] else "")
    for row in rows:
        row["label"] = row["state"] + (f" {'/'.join(row['errors'])}" if row["errors"] and "done" not in row["state"] else "")
    return rows


def failures_of(records: list[_Rec]) -> list[dict[str, Any]]:
    """Every failure with what the world measured in that subtask and what to check."""
    out = []
    last_measured: dict[tuple[Any, Any], dict[str, Any]] = {}
    for r in records:
        if r.kind == "subtask":
            last_measured[(r.data.get("name"), r.data.get("suture"))] = dict(r.data.get("measured") or {})
        elif r.kind == "failure":
            t = str(r.data.get("error_type", ""))
            sub = str(r.data.get("subtask", ""))
            out.append({"seq": r.seq, "t_s": round(r.t_s, 2), "suture": r.data.get("suture"),
                        "subtask": sub, "subtask_name": phase_name(sub), "error_type": t,
                        "error_name": ERROR_NAMES.get(t, t), "detail": str(r.data.get("detail", "")),
                        "measured": last_measured.get((sub, r.data.get("suture")), {}),
                        "check": CHECKS.get(t, "")})
        elif r.kind == "handback" and out and "handback" not in out[-1]:
            out[-1]["handback"] = {"choice": r.data.get("choice"), "error_type": r.data.get("error_type"),
                                   "note": r.data.get("note", "")}
    return out


def clock_of(records: list[_Rec], machine: m.MachineState, now_s: float, now_wall: float,
             speed: float) -> dict[str, Any]:
    """Trial clock (simulated and wall seconds) and the time left, from the sutures done."""
    start = next((r for r in records if r.kind == "trial_start"), None)
    if start is None:
        return {"elapsed_s": None, "elapsed_wall_s": None, "left_s": None, "left_text": "the trial has not started"}
    done = [float(r.data.get("duration_s", 0.0)) for r in records if r.kind == "suture_done"]
    elapsed = max(0.0, now_s - start.t_s)
    out: dict[str, Any] = {"elapsed_s": round(elapsed, 1), "elapsed_wall_s": round(max(0.0, now_wall - start.t_wall), 1)}
    if machine.terminal:
        return {**out, "left_s": 0.0, "left_text": "finished"}
    remaining = machine.n_sutures - len(done)
    if not done:
        return {**out, "left_s": None,  # no guess before the first suture: the text says so
                "left_text": f"{remaining} sutures to go; an estimate after the first suture"}
    per = statistics.mean(done)
    approvals = [r for r in records if r.kind == "approval" and r.data.get("suture") == machine.suture]
    in_current = max(0.0, now_s - approvals[-1].t_s) if approvals else 0.0
    left = max(0.0, remaining * per - min(in_current, per))
    wall = left / speed if speed > 0 else left
    return {**out, "left_s": round(left, 1), "seconds_per_suture": round(per, 1),
            "left_text": f"about {wall / 60:.1f} min ({remaining} sutures at {per:.0f} s each"
                         f"{'' if speed == 1 else f', x{speed:g} speed'})"}


class ProgressTracker:
    """Remembers the plans the run showed (by hash) so a review can say what changed since
    the last approved one; builds the progress report on request."""

    def __init__(self, max_plans: int = 64) -> None:
        self._plans: OrderedDict[str, dict[str, Any]] = OrderedDict()
        self._max = max_plans

    def observe(self, status: Any) -> None:
        h, plan = str(_get(status, "plan_hash", "") or ""), _get(status, "plan")
        if h and plan is not None and h not in self._plans:
            self._plans[h] = plan_summary(plan)
            while len(self._plans) > self._max:
                self._plans.popitem(last=False)

    def report(self, records: Iterable[Any], status: Any, machine: m.MachineState, *, now_s: float,
               now_wall: float, speed: float = 1.0) -> dict[str, Any]:
        self.observe(status)
        recs = _recs(records)
        phase = machine.phase.value
        cur_hash = str(_get(status, "plan_hash", "") or "")
        approved = None
        for r in reversed(recs):
            if r.kind == "approval" and r.data.get("plan_hash") in self._plans:
                approved = self._plans[str(r.data["plan_hash"])]
                break
        review = plan_review(status, machine.suture, approved) if cur_hash else None
        return {
            "phase": phase, "phase_name": phase_name(phase),
            "suture": machine.suture, "n_sutures": machine.n_sutures,
            "subtasks": subtasks_of(recs, machine, now_s),
            "sutures": sutures_of(recs, machine),
            "clock": clock_of(recs, machine, now_s, now_wall, speed),
            "failures": failures_of(recs),
            "review": review,
            "phase_names": {p.value: name for p, name in PHASE_NAMES.items()},
        }


router = APIRouter(prefix="/api", tags=["progress"])


@router.get("/progress", summary="subtasks, per-suture results, clock, failures and the plan review")
async def progress(request: Request) -> dict[str, Any]:
    session = request.app.state.session
    tracker: ProgressTracker = request.app.state.progress

    def build() -> dict[str, Any]:
        records = session.store.records(session.run_id, 0, 100000)
        status = session.run.status()
        st = session.status()
        wall = getattr(session, "wall_clock", time.time)  # a replay's: the playback's time
        return tracker.report(records, status, session.run.state, now_s=float(st["t_s"]),
                              now_wall=wall(), speed=float(st.get("speed", 1.0) or 1.0))

    return _jsonable(await asyncio.to_thread(build))


async def watch(tracker: ProgressTracker, status: Any, period_s: float = 0.5) -> None:
    """Remember every plan the run shows (a loop in the app's lifespan)."""
    while True:
        try:
            tracker.observe(await asyncio.to_thread(status))
        except asyncio.CancelledError:
            raise
        except Exception:  # noqa: BLE001 - a view must not stop the console
            log.debug("progress: cannot read the run's status", exc_info=True)
        await asyncio.sleep(period_s)


def _jsonable(obj: Any) -> Any:
    from console.session import jsonable

    return jsonable(obj)
