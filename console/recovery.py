"""Trials across console restarts: what an interrupted trial did, where it goes on, and which
runs of the log make up one trial.

A console killed mid-trial comes back holding (``console.session``). The trial it was running
is read back from the durable log: the sutures it finished (done or skipped), the phase and
suture where it stopped. The new run continues that trial from its next unfinished suture
after a new approval (in the simulator, the world is rebuilt with those sutures placed); its
``console.run_start`` names the run it continues, so the runs of one trial chain together and
the trial is counted once, with the sutures of all its parts.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from console.store import EventStore, Record


@dataclass(frozen=True)
class ResumePoint:
    """Where an interrupted trial stopped and goes on.

    ``runs``: the runs of the trial so far (oldest first); ``sutures``: each finished suture's
    index -> closed (a skipped suture is absent from ``placed`` but in ``finished``);
    ``next_suture``: the first unfinished one (None: all were finished)."""

    runs: tuple[str, ...]
    n_sutures: int
    config: str
    finished: tuple[int, ...]
    placed: dict[int, bool] = field(default_factory=dict)  # suture -> closed
    stopped_phase: str = ""
    stopped_suture: int = 0
    next_suture: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"previous_runs": list(self.runs), "n_sutures": self.n_sutures, "config": self.config,
                "sutures_finished": list(self.finished), "sutures_placed": sorted(self.placed),
                "stopped_at": {"phase": self.stopped_phase, "suture": self.stopped_suture},
                "continues_at_suture": self.next_suture}


def _continued_from(records: list[Record]) -> str | None:
    for r in records:
        if r.kind == "console.run_start":
            return r.data.get("continues") or None
    return None


def trial_runs(store: EventStore, run_id: str) -> list[str]:
    """The runs of the trial that ``run_id`` belongs to, oldest first (following the
    ``continues`` links of each ``console.run_start``)."""
    chain = [run_id]
    seen = {run_id}
    while True:
        prev = _continued_from(store.records(run_id=chain[0]))
        if prev is None or prev in seen:
            return chain
        chain.insert(0, prev)
        seen.add(prev)


def trials(store: EventStore) -> list[list[str]]:
    """Every trial in the log as its chain of runs (a run continued later is not a trial
    of its own)."""
    ids = store.run_ids()
    continued = {p for r in ids if (p := _continued_from(store.records(run_id=r))) is not None}
    return [trial_runs(store, r) for r in ids if r not in continued]


def resume_point(store: EventStore, run_id: str) -> ResumePoint | None:
    """Where the interrupted trial of ``run_id`` goes on (None if it never started)."""
    runs = trial_runs(store, run_id)
    recs = [r for rid in runs for r in store.records(run_id=rid)]
    start = next((r for r in recs if r.kind == "trial_start"), None)
    if start is None:
        return None
    n = int(start.data.get("n_sutures", 0))
    finished: set[int] = set()
    placed: dict[int, bool] = {}
    phase, suture = "", 0
    for r in recs:
        if r.kind == "suture_done":
            i = int(r.data.get("index", 0))
            finished.add(i)
            if r.data.get("success"):
                placed[i] = bool(r.data.get("closed"))
        elif r.kind == "transition":
            phase, suture = str(r.data.get("to", "")), int(r.data.get("suture", suture))
    rest = [i for i in range(1, n + 1) if i not in finished]
    return ResumePoint(tuple(runs), n, str(start.data.get("config", "")), tuple(sorted(finished)), placed,
                       phase, suture, rest[0] if rest else None)


def interrupted_run(store: EventStore) -> str | None:
    """The last run in the log if it never ended and had been approved to move, or was
    itself a recovery (killed again before a new approval: it still holds)."""
    last = store.last()
    if last is None:
        return None
    kinds = {r.kind for r in store.records(run_id=last.run_id)}
    if "trial_end" in kinds or not kinds & {"approval", "console.recovered"}:
        return None
    return last.run_id
