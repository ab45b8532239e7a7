"""The event stream of a suturing run: every transition, command and outcome, timestamped.

Events are the single record of a run: the console logs them, the metrics of Table I are a
pure function of them (:mod:`core.metrics`), and the same seed must give the same list.
Times are simulated robot seconds passed in by the caller; ``core`` has no clock.

Kinds and their ``data`` (all JSON-able):

* ``trial_start``  config, seed, n_sutures
* ``trial_continue``  config, seed, n_sutures, suture: an interrupted trial goes on in a new
  run (after a crash) at that suture; what was pending when the last run stopped ends there
* ``transition``   from, to, reason (phase names of :class:`core.control.machine.Phase`)
* ``approval``     operator, plan_hash (the whole plan's), suture_hash (the approved suture's
  own, ``SuturePlan.suture_hash``), suture (1-based)
* ``pause``        source, phase (the interrupted phase)
* ``resume``       operator, phase (where the run goes on)
* ``takeover``     operator, phase, suture
* ``handback``     operator, error_type (A/T/I/M or ''), note, choice (retry|done|skip|end)
* ``review``       subtask, suture, reason, quality, confidence, tip_3sigma_mm: a doubtful
  needle estimate waits for the surgeon
* ``review_decision``  operator, decision (remeasure|accept), subtask, suture
* ``abort``        operator, reason
* ``failure``      error_type (A/T/I/M), detail, suture, subtask (a later ``handback`` that
  does not end the run marks it corrected)
* ``needle_estimate``  config, subtask, suture, success (the pipeline found a needle),
  n_measurements, compute_s (modelled perception time), held (what holds which end, known from
  the robot's own actions: "g1 swage", "g2 tip", "tissue tip"; '' when not known), and ``truth`` (bench only: errors against the
  simulator's ground truth, never read by the controller)
* ``subtask``      name, suture, outcome (ok or the failure's detail), duration_s, measured
  (what the task physics measured: bite heights and angles, grasp offsets, pull; mm / deg)
* ``suture_done``  index (1-based), success, closed, duration_s; ``skipped`` when a person
  skipped the suture (not placed, not a success)
* ``trial_end``    sutures (successful sutures), reason
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping, cast, get_args

EventKind = Literal[
    "trial_start",
    "trial_continue",
    "transition",
    "approval",
    "pause",
    "resume",
    "takeover",
    "handback",
    "review",
    "review_decision",
    "abort",
    "failure",
    "needle_estimate",
    "subtask",
    "suture_done",
    "trial_end",
    "replan",  # a plan made again before a suture, and what moved
    "plan_check",  # sutures the arms cannot carry out, refused at planning with the reason
    "handover_check",  # a handover view checked against another (the prediction, the carried extraction estimate): what was done
    "present",  # g1 carries the needle where both cameras see it before it is measured
]
KINDS: frozenset[str] = frozenset(get_args(EventKind))

# The paper's error types: alignment, thread, insertion, missed grasp.
ErrorType = Literal["A", "T", "I", "M"]
ERROR_TYPES: tuple[ErrorType, ...] = get_args(ErrorType)


def _check_json(value: Any, path: str) -> Any:
    """Return a plain-JSON copy of value (tuples become lists); reject NaN and objects."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"event data {path}: non-finite number {value!r}")
        return float(value)
    if isinstance(value, Mapping):
        return {str(k): _check_json(v, f"{path}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_check_json(v, f"{path}[{i}]") for i, v in enumerate(value)]
    if hasattr(value, "item") and callable(value.item):  # numpy scalar
        return _check_json(value.item(), path)
    raise ValueError(f"event data {path}: {type(value).__name__} is not JSON-able")


@dataclass(frozen=True)
class Event:
    """One timestamped record; ``data`` is validated JSON-able and copied on creation."""

    t_s: float
    kind: EventKind
    data: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown event kind {self.kind!r} (known: {', '.join(sorted(KINDS))})")
        if not math.isfinite(self.t_s):
            raise ValueError(f"event time must be finite, got {self.t_s!r}")
        object.__setattr__(self, "t_s", float(self.t_s))
        object.__setattr__(self, "data", _check_json(dict(self.data), self.kind))

    def to_dict(self) -> dict[str, Any]:
        return {"t_s": self.t_s, "kind": self.kind, "data": json.loads(json.dumps(self.data))}

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> "Event":
        missing = {"t_s", "kind"} - set(d)
        if missing:
            raise ValueError(f"event dict lacks {', '.join(sorted(missing))}")
        return Event(float(d["t_s"]), cast(EventKind, str(d["kind"])), dict(d.get("data", {})))  # checked on creation


def event(t_s: float, kind: EventKind, **data: Any) -> Event:
    """Shorthand: ``event(3.2, 'pause', source='console', phase='INSERTION')``."""
    return Event(t_s, kind, data)
