"""Table I's methods and the family runs that fork them (the paper's "+ k corrections" rows).

A method is a controller configuration (needle perception, thread management, handover
alignment) plus how many corrections the scripted supervisor may make. Runs of one seed whose
methods differ only in corrections are identical until the first intervention one may correct
and another may not (the supervisor's policy does not depend on its budget; without one left
the trial ends at that intervention), so :func:`run_family` runs the family once and forks
there, and the largest-k run's log holds the autonomous and "+ k" rows of every smaller k
(``core.metrics.paper_rows``; :func:`family_log` names it).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Sequence

from core.control.controller import ControllerConfig
from core.events import Event

if TYPE_CHECKING:
    from core.sim.trial import SimTrial


@dataclass(frozen=True)
class TrialConfig:
    """One row of Table I: the controller's method and the scripted corrections allowed."""

    name: str
    controller: ControllerConfig
    corrections: int


def _method(needle: str, thread: str, align: bool) -> ControllerConfig:
    # Doubtful EKF estimates go to the surgeon's review (re-measured: the paper's confidence-
    # dependent 10-15 measurements); single-measurement methods have no confidence to act on.
    return ControllerConfig(needle_config=needle, thread=thread, align=align,  # type: ignore[arg-type]
                            review_doubtful=needle == "stitch2")


_STITCH1 = _method("stitch1", "push", False)  # STITCH 1.0: g2-only thread push, no alignment
_STITCH2 = _method("stitch2", "stitch2", True)

CONFIGS: dict[str, TrialConfig] = {
    "stitch1": TrialConfig("stitch1", _STITCH1, 0),
    "stitch1+2": TrialConfig("stitch1+2", _STITCH1, 2),
    "no-thread": TrialConfig("no-thread", _method("stitch2", "none", True), 0),
    "no-ekf": TrialConfig("no-ekf", _method("no-ekf", "stitch2", True), 0),
    "stitch2": TrialConfig("stitch2", _STITCH2, 0),
    "stitch2+1": TrialConfig("stitch2+1", _STITCH2, 1),
    "stitch2+2": TrialConfig("stitch2+2", _STITCH2, 2),
}


def trial_config(name: str) -> TrialConfig:
    if name not in CONFIGS:
        raise ValueError(f"unknown trial configuration {name!r} (known: {', '.join(CONFIGS)})")
    return CONFIGS[name]


def family_log(name: str, configs: Sequence[str]) -> str:
    """The configuration among ``configs`` whose log gives ``name``'s row: the one of the same
    method with the most corrections (its "+ k" row, k = ``name``'s corrections, is
    ``name``'s own row: the runs agree up to their k-th correction)."""
    method = trial_config(name).controller
    return max((c for c in configs if trial_config(c).controller == method),
               key=lambda c: trial_config(c).corrections)


def run_family(configs: Sequence[TrialConfig], make_run: Callable[[TrialConfig], "SimTrial"],
               max_steps: int = 2000) -> dict[str, list[Event]]:
    """Trials of one seed under configurations that differ only in corrections, run once.

    The run with the fewest corrections goes first; where it meets a failure it may not
    correct but a later configuration may, a fork continues under that configuration.
    Returns each configuration's events (identical to running it alone)."""
    cfgs = sorted(configs, key=lambda c: c.corrections)
    out: dict[str, list[Event]] = {}
    pending = [(make_run(cfgs[0]), 0)]
    while pending:
        run, j = pending.pop()
        forked = False
        for _ in range(max_steps):
            if run.finished:
                break
            if (not forked and run.needs_correction() and not run.supervisor.may_correct()
                    and j + 1 < len(cfgs) and cfgs[j + 1].corrections > run.supervisor.used):
                pending.append((run.fork(cfgs[j + 1]), j + 1))
                forked = True
            run.step()
        out[cfgs[j].name] = list(run.events)
        if not forked:  # no failure it could not correct: the later configurations run the same
            for c in cfgs[j + 1:]:
                out[c.name] = [dataclasses.replace(e, data={**e.data, "config": c.name})
                               if e.kind == "trial_start" else e for e in run.events]
    return {c.name: out[c.name] for c in configs}
