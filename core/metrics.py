"""Table I of the paper from event streams: a pure function of the events of each trial.

Interventions. A person intervenes where autonomy could not go on: after a detected
``failure`` (typed by what failed: *automatic*), or by taking over on their own (a
``takeover`` with no failure pending, typed by the error type the surgeon gives at the
hand-back: *surgeon*; a hand-back with no type is an intervention without an error). Every
take-over and hand-back in the log counts, whoever made it (the console's surgeon or the
benchmark's scripted supervisor go through the same commands). An intervention is corrected
when a ``handback`` that does not end the trial follows it. A ``trial_continue`` (the trial
goes on in a new run after a crash) closes what was pending: a failure nobody took over and a
take-over nobody handed back are uncorrected interventions there, not merged with the next
run's own.

Rows. The paper's "+ k corrections" row of a trial is the trial up to its (k + 1)-th
intervention, its first k interventions counted as corrections: that (k + 1)-th
intervention's error is an error of the row and nothing after it counts. The autonomous row
is k = 0 (up to the first failure or take-over). ``corrections=None`` counts the whole trial,
every corrected intervention a correction.

Columns (the paper's, made exact for an event log):

* sutures of a trial: its ``suture_done`` events with ``success`` inside the row; average
  and sample standard deviation over the trials. A skipped suture (``skipped``) is not one.
* single-suture success rate: successful sutures / suture attempts, an attempt being a
  successful suture or an uncorrected error (with 2 corrections the paper reports 100 % and
  0 errors).
* wound-gap closure rate: sutures that closed the gap (``closed``) / planned sutures.
* mean time per suture: mean ``duration_s`` of the successful sutures (simulated robot
  seconds, modelled perception time included).
* errors A/T/I/M: uncorrected errors by type, and by who typed them; corrections likewise
  (``corrections_by``, ``none`` for an intervention handed back without an error type).
* review decisions: what the surgeon chose at each review of a doubtful estimate
  (re-measure, accept, or take over).
* needle-estimate success rate: estimates that found the needle and, where the event carries
  the simulator's truth, put both endpoints within ``ESTIMATE_TOL_MM`` and the normal within
  ``ESTIMATE_TOL_DEG`` of it (the paper judged by eye that the overlaid endpoint circles
  contain the endpoints and the circle follows the wire; ``stitch bench needle`` uses the
  same numbers).
* needle-estimate success by grasp (the paper's definition): an estimate succeeds if the
  grasp it drove succeeded. The estimates that drive a grasp are the extraction's (g2 takes
  the tip) and the handover's (g1 takes the swage end): the last estimate before its subtask
  ran; it failed if that subtask failed with a missed grasp (M), or if the estimates found
  no needle (the grasp could not be tried). Estimates superseded by a re-measure, and
  subtasks cut short by a robot refusal, drove no grasp and do not count.
* refused: failures because the robot refused a motion or the plan check refused a suture
  (``cause`` in the failure event), counted within the error types too.
* intervals: :func:`bootstrap_intervals` resamples the trials (seeded) for 95 % intervals.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Iterable, Literal, Sequence

import numpy as np

from core.events import ERROR_TYPES, Event

ESTIMATE_TOL_MM = 2.0
ESTIMATE_TOL_DEG = 5.0

TypedBy = Literal["automatic", "surgeon"]


@dataclass(frozen=True)
class Intervention:
    """One failure or take-over: its error type ('' = none given), who typed it, the
    subtask and suture, and whether a hand-back that went on corrected it."""

    error_type: str
    typed_by: TypedBy
    subtask: str
    suture: int
    corrected: bool


@dataclass(frozen=True)
class TrialSummary:
    sutures: int
    closed: int
    planned: int
    skipped: int
    failures: tuple[str, ...]  # uncorrected error types (in the row)
    failures_by: tuple[TypedBy, ...]  # who typed each of them
    corrected: int  # interventions counted as corrections (in the row)
    durations_s: tuple[float, ...]
    estimates: int
    estimates_ok: int
    reviews: int
    interventions: tuple[Intervention, ...]  # every one in the trial
    grasp_estimates: int = 0  # estimates that drove a grasp (the paper's definition)
    grasp_estimates_ok: int = 0  # ... whose grasp succeeded
    refused: int = 0  # failures the robot or the plan check refused (in the row)
    # the row's interventions: its corrections, then the one that ends the row (uncorrected)
    in_row: tuple[Intervention, ...] = ()
    review_decisions: tuple[tuple[str, int], ...] = ()  # (remeasure | accept | takeover, count)


def estimate_ok(e: Event, tol_mm: float = ESTIMATE_TOL_MM) -> bool:
    if not e.data.get("success"):
        return False
    truth = e.data.get("truth") or {}
    errs = [truth[k] for k in ("tip_err_mm", "swage_err_mm") if k in truth]
    return all(v <= tol_mm for v in errs) and truth.get("normal_err_deg", 0.0) <= ESTIMATE_TOL_DEG


GRASP_SUBTASKS = ("EXTRACTION", "HANDOVER")


def grasp_estimates(events: Sequence[Event], upto: int | None = None) -> tuple[int, int]:
    """(estimates that drove a grasp, those whose grasp succeeded) among the subtasks that
    ended before ``events[upto]`` (a row's cut: the failure right after the cut is still
    read, to tell the grasp's outcome); see the module docstring."""
    last: dict[tuple[str, int], bool] = {}  # (subtask, suture) -> its latest estimate found
    n = ok = 0
    for j, e in enumerate(events[: None if upto is None else upto + 1]):  # the cut is the row's error
        if e.kind == "needle_estimate" and e.data.get("subtask") in GRASP_SUBTASKS:
            last[(str(e.data["subtask"]), int(e.data.get("suture", 0)))] = bool(e.data.get("success"))
        elif e.kind == "subtask" and e.data.get("name") in GRASP_SUBTASKS:
            key = (str(e.data["name"]), int(e.data.get("suture", 0)))
            if key not in last:
                continue
            found = last.pop(key)
            nxt = events[j + 1] if j + 1 < len(events) else None
            missed = (e.data.get("outcome") != "ok" and nxt is not None and nxt.kind == "failure"
                      and nxt.data.get("error_type") == "M")
            n += 1
            ok += found and not missed
        elif e.kind == "failure" and e.data.get("cause"):
            last.pop((str(e.data.get("subtask", "")), int(e.data.get("suture", 0))), None)
        elif (e.kind == "failure" and e.data.get("subtask") in GRASP_SUBTASKS
              and str(e.data.get("detail", "")).startswith("no needle estimate")):
            # the estimates found no needle: the grasp they were for never happened (a failure)
            last.pop((str(e.data["subtask"]), int(e.data.get("suture", 0))), None)
            n += 1
    return n, ok


def interventions(events: Sequence[Event]) -> list[tuple[int, Intervention]]:
    """Each intervention with the index of the event that began it."""
    out: list[tuple[int, Intervention]] = []
    pending: tuple[int, str, str, int] | None = None  # failure: (index, type, subtask, suture)
    opened: list[tuple[int, str, TypedBy, str, int]] = []  # awaiting their hand-back
    for i, e in enumerate(events):
        if e.kind == "trial_continue":  # a crash between runs: nothing pending carries over
            if pending is not None:
                out.append((pending[0], Intervention(pending[1], "automatic", pending[2], pending[3], False)))
                pending = None
            out += [(j, Intervention(kind, by, subtask, suture, False)) for j, kind, by, subtask, suture in opened]
            opened = []
        elif e.kind == "failure":
            if pending is not None:  # a failure nobody took over: the trial ended there
                out.append((pending[0], Intervention(pending[1], "automatic", pending[2], pending[3], False)))
            pending = (i, str(e.data["error_type"]), str(e.data.get("subtask", "")), int(e.data.get("suture", 0)))
        elif e.kind == "takeover":
            if pending is not None:
                opened.append((pending[0], pending[1], "automatic", pending[2], pending[3]))
                pending = None
            else:
                opened.append((i, "", "surgeon", str(e.data.get("phase", "")), int(e.data.get("suture", 0))))
        elif e.kind == "handback" and opened:
            j, kind, by, subtask, suture = opened.pop()
            typed = str(e.data.get("error_type", ""))
            if typed and typed != kind:
                kind, by = typed, "surgeon"
            out.append((j, Intervention(kind, by, subtask, suture, e.data.get("choice") != "end")))
    if pending is not None:
        out.append((pending[0], Intervention(pending[1], "automatic", pending[2], pending[3], False)))
    for j, kind, by, subtask, suture in opened:  # taken over when the log ends
        out.append((j, Intervention(kind, by, subtask, suture, False)))
    return sorted(out, key=lambda x: x[0])


def summarize_trial(events: Iterable[Event], tol_mm: float = ESTIMATE_TOL_MM,
                    corrections: int | None = None) -> TrialSummary:
    """One trial's row: the whole trial (``corrections=None``) or up to its
    (``corrections`` + 1)-th intervention."""
    evs = list(events)
    ivs = interventions(evs)
    cut = len(evs)
    counted = [iv for _, iv in ivs]
    in_row = list(counted)
    errors = [iv for iv in counted if not iv.corrected and iv.error_type]
    if corrections is not None and len(ivs) > corrections:
        cut = ivs[corrections][0]
        last = dataclasses.replace(ivs[corrections][1], corrected=False)  # nothing after it counts
        counted = [iv for _, iv in ivs[:corrections]]
        in_row = counted + [last]
        errors = [iv for iv in counted if not iv.corrected and iv.error_type]
        if last.error_type:
            errors.append(last)
    planned, sutures, closed, skipped, reviews = 0, 0, 0, 0, 0
    durations: list[float] = []
    n_est = n_ok = 0
    n_grasp, n_grasp_ok = grasp_estimates(evs, cut)
    failure_at = {i for i, e in enumerate(evs) if e.kind == "failure" and e.data.get("cause")}
    refused = sum(1 for j, iv in ivs if j in failure_at and iv in errors)
    for e in evs[:cut]:
        if e.kind == "trial_start":
            planned = int(e.data.get("n_sutures", 0))
        elif e.kind == "suture_done" and e.data.get("success"):
            sutures += 1
            closed += bool(e.data.get("closed"))
            durations.append(float(e.data.get("duration_s", 0.0)))
        elif e.kind == "suture_done" and e.data.get("skipped"):
            skipped += 1
        elif e.kind == "needle_estimate":
            n_est += 1
            n_ok += estimate_ok(e, tol_mm)
        elif e.kind == "review":
            reviews += 1
    if planned == 0:
        planned = next((int(e.data.get("n_sutures", 0)) for e in evs if e.kind == "trial_start"), 0)
    return TrialSummary(sutures, closed, planned, skipped, tuple(iv.error_type for iv in errors),
                        tuple(iv.typed_by for iv in errors), sum(iv.corrected for iv in counted),
                        tuple(durations), n_est, n_ok, reviews, tuple(iv for _, iv in ivs),
                        n_grasp, n_grasp_ok, refused, tuple(in_row),
                        tuple(review_decisions(evs[: cut + 1]).items()))


REVIEW_DECISIONS = ("remeasure", "accept", "takeover")


def review_decisions(events: Sequence[Event]) -> dict[str, int]:
    """What was decided at the reviews of doubtful estimates: re-measure, accept, or a take-over
    while a review waited (the row's cut is its own take-over: pass the events through it)."""
    out = dict.fromkeys(REVIEW_DECISIONS, 0)
    waiting = False
    for e in events:
        if e.kind == "review":
            waiting = True
        elif e.kind == "review_decision" and e.data.get("decision") in out:
            out[str(e.data["decision"])] += 1
            waiting = False
        elif e.kind == "takeover" and waiting:
            out["takeover"] += 1
            waiting = False
        elif e.kind in ("failure", "abort", "trial_end", "trial_continue"):
            waiting = False
    return out


def _mean(xs: Sequence[float]) -> float:
    return sum(xs) / len(xs) if xs else 0.0


def _std(xs: Sequence[float]) -> float:
    if len(xs) < 2:
        return 0.0
    m = _mean(xs)
    return math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1))


def table_row(trials: Sequence[Sequence[Event]], tol_mm: float = ESTIMATE_TOL_MM,
              corrections: int | None = None) -> dict:
    """Table I's columns for one method from the event lists of its trials (percent as %),
    as the paper's "+ ``corrections``" row (None: each trial as it ran)."""
    s = [summarize_trial(t, tol_mm, corrections) for t in trials]
    counts = [float(x.sutures) for x in s]
    ok = sum(x.sutures for x in s)
    failed = sum(len(x.failures) for x in s)
    planned = sum(x.planned for x in s)
    errors = {k: sum(x.failures.count(k) for x in s) for k in ERROR_TYPES}
    errors["total"] = sum(errors[k] for k in ERROR_TYPES)
    by = {who: {k: sum(1 for x in s for t, b in zip(x.failures, x.failures_by) if t == k and b == who)
                for k in ERROR_TYPES} for who in ("automatic", "surgeon")}
    fixed = [iv for x in s for iv in x.in_row if iv.corrected]
    corrections_by = {who: {k: sum(1 for iv in fixed if iv.typed_by == who and (iv.error_type or "none") == k)
                            for k in ERROR_TYPES + ("none",)} for who in ("automatic", "surgeon")}
    decisions = {k: sum(dict(x.review_decisions).get(k, 0) for x in s) for k in REVIEW_DECISIONS}
    n_est = sum(x.estimates for x in s)
    durations = [d for x in s for d in x.durations_s]
    return {
        "trials": len(s),
        "corrections_allowed": corrections,
        "avg_sutures": _mean(counts),
        "std_sutures": _std(counts),
        "single_suture_success_rate": 100.0 * ok / (ok + failed) if ok + failed else 0.0,
        "closure_rate": 100.0 * sum(x.closed for x in s) / planned if planned else 0.0,
        "mean_time_per_suture_s": _mean(durations),
        "errors": errors,
        "errors_by": by,
        "needle_estimate_success_rate": 100.0 * sum(x.estimates_ok for x in s) / n_est if n_est else 0.0,
        "needle_estimate_success_rate_by_grasp": (100.0 * sum(x.grasp_estimates_ok for x in s) / n_grasp
                                                  if (n_grasp := sum(x.grasp_estimates for x in s)) else None),
        "refused": sum(x.refused for x in s),
        "corrections": sum(x.corrected for x in s),
        "corrections_by": corrections_by,
        "skipped": sum(x.skipped for x in s),
        "reviews": sum(x.reviews for x in s),
        "review_decisions": decisions,
        "sutures_histogram": [counts.count(float(k)) for k in range(max([x.planned for x in s] + [0]) + 1)],
        "per_trial": [{"sutures": x.sutures, "corrections": x.corrected, "skipped": x.skipped,
                       "errors": list(x.failures), "errors_by": list(x.failures_by),
                       "interventions": [dataclasses.asdict(iv) for iv in x.in_row]} for x in s],
    }


INTERVAL_KEYS = ("avg_sutures", "single_suture_success_rate", "closure_rate", "mean_time_per_suture_s",
                 "needle_estimate_success_rate", "needle_estimate_success_rate_by_grasp")


def bootstrap_intervals(trials: Sequence[Sequence[Event]], corrections: int | None = None, *, seed: int = 0,
                        n_boot: int = 2000, level: float = 0.95,
                        tol_mm: float = ESTIMATE_TOL_MM) -> dict[str, list[float] | None]:
    """Percentile-bootstrap intervals of :func:`table_row`'s figures: the trials are resampled
    with replacement ``n_boot`` times (``seed``); each figure is recomputed as ``table_row``
    does (pooled rates). None where a figure is undefined in the data."""
    s = [summarize_trial(t, tol_mm, corrections) for t in trials]
    if not s:
        return {k: None for k in INTERVAL_KEYS}
    cols = {
        "sut": [x.sutures for x in s], "fail": [len(x.failures) for x in s], "closed": [x.closed for x in s],
        "planned": [x.planned for x in s], "dur": [sum(x.durations_s) for x in s],
        "dur_n": [len(x.durations_s) for x in s], "est": [x.estimates for x in s],
        "est_ok": [x.estimates_ok for x in s], "g": [x.grasp_estimates for x in s],
        "g_ok": [x.grasp_estimates_ok for x in s],
    }
    idx = np.random.default_rng(seed).integers(0, len(s), size=(n_boot, len(s)))
    tot = {k: np.asarray(v, float)[idx].sum(axis=1) for k, v in cols.items()}

    def ratio(a: np.ndarray, b: np.ndarray, scale: float) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(b > 0, scale * a / np.maximum(b, 1e-12), np.nan)

    figures = {
        "avg_sutures": tot["sut"] / len(s),
        "single_suture_success_rate": ratio(tot["sut"], tot["sut"] + tot["fail"], 100.0),
        "closure_rate": ratio(tot["closed"], tot["planned"], 100.0),
        "mean_time_per_suture_s": ratio(tot["dur"], tot["dur_n"], 1.0),
        "needle_estimate_success_rate": ratio(tot["est_ok"], tot["est"], 100.0),
        "needle_estimate_success_rate_by_grasp": ratio(tot["g_ok"], tot["g"], 100.0),
    }
    q = [50.0 * (1.0 - level), 100.0 - 50.0 * (1.0 - level)]
    out: dict[str, list[float] | None] = {}
    for k, v in figures.items():
        v = v[np.isfinite(v)]
        out[k] = None if len(v) == 0 else [round(float(x), 4) for x in np.percentile(v, q)]
    return out


def paper_rows(trials: Sequence[Sequence[Event]], max_corrections: int = 2,
               tol_mm: float = ESTIMATE_TOL_MM) -> dict[str, dict]:
    """The autonomous row and the "+1 / +2 corrections" rows of the same trials."""
    return {("autonomous" if k == 0 else f"+{k}"): table_row(trials, tol_mm, k) for k in range(max_corrections + 1)}


# Table I of the paper (15 trials x 6 sutures per method), for side-by-side printing.
PAPER_TABLE: dict[str, dict] = {
    "stitch1": {"avg_sutures": 2.93, "std_sutures": 0.70, "single_suture_success_rate": 69.4,
                "closure_rate": 22.3, "mean_time_per_suture_s": 159.3,
                "errors": {"A": 0, "T": 2, "I": 8, "M": 5, "total": 15}, "needle_estimate_success_rate": 42.0},
    "stitch1+2": {"avg_sutures": 4.47, "std_sutures": 0.99, "single_suture_success_rate": 83.3,
                  "closure_rate": 35.3, "mean_time_per_suture_s": 141.9,
                  "errors": {"A": 0, "T": 0, "I": 8, "M": 5, "total": 13}, "needle_estimate_success_rate": 42.0},
    "no-thread": {"avg_sutures": 2.87, "std_sutures": 0.83, "single_suture_success_rate": 74.1,
                  "closure_rate": 39.4, "mean_time_per_suture_s": 81.02,
                  "errors": {"A": 2, "T": 7, "I": 2, "M": 4, "total": 15}, "needle_estimate_success_rate": None},
    "no-ekf": {"avg_sutures": 3.20, "std_sutures": 0.68, "single_suture_success_rate": 76.2,
               "closure_rate": 44.5, "mean_time_per_suture_s": 61.60,
               "errors": {"A": 2, "T": 4, "I": 3, "M": 6, "total": 15}, "needle_estimate_success_rate": 85.98},
    "stitch2": {"avg_sutures": 4.87, "std_sutures": 0.83, "single_suture_success_rate": 86.9,
                "closure_rate": 74.4, "mean_time_per_suture_s": 98.74,
                "errors": {"A": 3, "T": 3, "I": 5, "M": 0, "total": 11}, "needle_estimate_success_rate": 97.56},
    "stitch2+1": {"avg_sutures": 5.53, "std_sutures": 0.52, "single_suture_success_rate": 92.2,
                  "closure_rate": 87.8, "mean_time_per_suture_s": 103.40,
                  "errors": {"A": 2, "T": 2, "I": 1, "M": 0, "total": 5}, "needle_estimate_success_rate": 97.56},
    "stitch2+2": {"avg_sutures": 6.00, "std_sutures": 0.00, "single_suture_success_rate": 100.0,
                  "closure_rate": 100.0, "mean_time_per_suture_s": 101.60,
                  "errors": {"A": 0, "T": 0, "I": 0, "M": 0, "total": 0}, "needle_estimate_success_rate": 97.56},
}
