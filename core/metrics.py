"""Table I of the paper from event streams: a pure function of the events of each trial.

Definitions (the paper's, made exact for an event log):

* sutures of a trial: its ``suture_done`` events with ``success``; average and sample
  standard deviation over the trials.
* single-suture success rate: successful sutures / suture attempts, where an attempt is a
  successful suture or an uncorrected failure (a failure the supervisor corrected, i.e. one
  followed by a ``handback`` whose choice is not 'end', is not a failed attempt: with 2
  corrections the paper reports 100 % and 0 errors).
* wound-gap closure rate: sutures that closed the gap (``closed``) / planned sutures.
* mean time per suture: mean ``duration_s`` of the successful sutures (simulated robot
  seconds, modelled perception time included).
* errors A/T/I/M: uncorrected failures by type.
* needle-estimate success rate: estimates that found the needle and, where the event carries
  the simulator's truth, put both endpoints within ``ESTIMATE_TOL_MM`` and the normal within
  ``ESTIMATE_TOL_DEG`` of it (the paper judged by eye that the overlaid endpoint circles
  contain the endpoints and the circle follows the wire; ``stitch bench needle`` uses the
  same numbers).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

from core.events import ERROR_TYPES, Event

ESTIMATE_TOL_MM = 2.0
ESTIMATE_TOL_DEG = 5.0


@dataclass(frozen=True)
class TrialSummary:
    sutures: int
    closed: int
    planned: int
    failures: tuple[str, ...]  # uncorrected failure types
    corrected: int
    durations_s: tuple[float, ...]
    estimates: int
    estimates_ok: int


def estimate_ok(e: Event, tol_mm: float = ESTIMATE_TOL_MM) -> bool:
    if not e.data.get("success"):
        return False
    truth = e.data.get("truth") or {}
    errs = [truth[k] for k in ("tip_err_mm", "swage_err_mm") if k in truth]
    return all(v <= tol_mm for v in errs) and truth.get("normal_err_deg", 0.0) <= ESTIMATE_TOL_DEG


def summarize_trial(events: Iterable[Event], tol_mm: float = ESTIMATE_TOL_MM) -> TrialSummary:
    planned, sutures, closed, corrected = 0, 0, 0, 0
    failures: list[str] = []
    durations: list[float] = []
    pending: str | None = None
    n_est = n_ok = 0
    for e in events:
        if e.kind == "trial_start":
            planned = int(e.data.get("n_sutures", 0))
        elif e.kind == "suture_done" and e.data.get("success"):
            sutures += 1
            closed += bool(e.data.get("closed"))
            durations.append(float(e.data.get("duration_s", 0.0)))
        elif e.kind == "failure":
            if pending is not None:
                failures.append(pending)
            pending = str(e.data["error_type"])
        elif e.kind == "handback" and pending is not None and e.data.get("choice") != "end":
            corrected += 1
            pending = None
        elif e.kind == "needle_estimate":
            n_est += 1
            n_ok += estimate_ok(e, tol_mm)
    if pending is not None:
        failures.append(pending)
    return TrialSummary(sutures, closed, planned, tuple(failures), corrected, tuple(durations),
                        n_est, n_ok)


def _mean(xs: Sequence[float]) -> float:
    return sum(xs) / len(xs) if xs else 0.0


def _std(xs: Sequence[float]) -> float:
    if len(xs) < 2:
        return 0.0
    m = _mean(xs)
    return math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1))


def table_row(trials: Sequence[Sequence[Event]], tol_mm: float = ESTIMATE_TOL_MM) -> dict:
    """Table I's columns for one method from the event lists of its trials (percent as %)."""
    s = [summarize_trial(t, tol_mm) for t in trials]
    counts = [float(x.sutures) for x in s]
    ok = sum(x.sutures for x in s)
    failed = sum(len(x.failures) for x in s)
    planned = sum(x.planned for x in s)
    errors = {k: sum(x.failures.count(k) for x in s) for k in ERROR_TYPES}
    errors["total"] = sum(errors[k] for k in ERROR_TYPES)
    n_est = sum(x.estimates for x in s)
    durations = [d for x in s for d in x.durations_s]
    return {
        "trials": len(s),
        "avg_sutures": _mean(counts),
        "std_sutures": _std(counts),
        "single_suture_success_rate": 100.0 * ok / (ok + failed) if ok + failed else 0.0,
        "closure_rate": 100.0 * sum(x.closed for x in s) / planned if planned else 0.0,
        "mean_time_per_suture_s": _mean(durations),
        "errors": errors,
        "needle_estimate_success_rate": 100.0 * sum(x.estimates_ok for x in s) / n_est if n_est else 0.0,
        "corrections": sum(x.corrected for x in s),
        "sutures_histogram": [counts.count(float(k)) for k in range(max([x.planned for x in s] + [0]) + 1)],
    }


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
