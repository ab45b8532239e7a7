"""The suturing state machine: explicit phases, an explicit transition table, commands.

One suture ``i`` of ``n`` is the paper's cycle of subtasks, each a phase::

    [HANDOVER (i > 1)] -> PRE_INSERTION -> INSERTION -> THREAD_SWEEP -> EXTRACTION

(suture 1 starts with the needle already in g1; after suture i's extraction and cinch the
needle is handed back for suture i + 1). Around the cycle::

    IDLE -> PLANNING -> AWAITING_APPROVAL --Approve(suture i's hash)--> first phase of suture i
    EXTRACTION -> AWAITING_APPROVAL (suture i + 1) | DONE (after suture n)
    any non-terminal --Pause--> PAUSED --Resume--> the interrupted phase (restarted from a
        safe point), or AWAITING_APPROVAL after a watchdog pause
    active phase --failure--> FAILED (robot holds) --TakeOver--> TAKEN_OVER
    active phase --doubtful needle estimate--> REVIEW --Remeasure | Accept--> that phase
    TAKEN_OVER --HandBack(retry|done|skip)--> AWAITING_APPROVAL (new approval needed) | end
    any non-terminal --Abort--> ABORTED

The machine is pure: :func:`apply` maps (state, command, time) to (new state, events) and
raises :class:`InvalidCommand` (changing nothing) for a command the state does not accept.
:func:`allowed` is the one place that says which commands a state accepts: ``apply`` refuses
exactly the others (and a command whose arguments are wrong), and the console shows it.
No motion is allowed unless :func:`may_move` holds: an active phase whose suture was approved
against the current plan hash.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import Enum
from typing import ClassVar, Literal, get_args

from core.events import ERROR_TYPES, ErrorType, Event, event


class Phase(Enum):
    IDLE = "IDLE"
    PLANNING = "PLANNING"
    AWAITING_APPROVAL = "AWAITING_APPROVAL"
    HANDOVER = "HANDOVER"
    PRE_INSERTION = "PRE_INSERTION"
    INSERTION = "INSERTION"
    THREAD_SWEEP = "THREAD_SWEEP"
    EXTRACTION = "EXTRACTION"
    REVIEW = "REVIEW"  # a doubtful needle estimate waits for the surgeon
    PAUSED = "PAUSED"
    FAILED = "FAILED"
    TAKEN_OVER = "TAKEN_OVER"
    DONE = "DONE"
    ABORTED = "ABORTED"


# The subtasks of one suture, in order (HANDOVER only from suture 2 on).
SUBTASKS: tuple[Phase, ...] = (
    Phase.HANDOVER,
    Phase.PRE_INSERTION,
    Phase.INSERTION,
    Phase.THREAD_SWEEP,
    Phase.EXTRACTION,
)
ACTIVE = frozenset(SUBTASKS)
TERMINAL = frozenset({Phase.DONE, Phase.ABORTED})
# Where the robot holds and waits for a person.
WAITING = frozenset({Phase.AWAITING_APPROVAL, Phase.REVIEW, Phase.PAUSED, Phase.FAILED, Phase.TAKEN_OVER})
_STOPS = frozenset({Phase.PAUSED, Phase.ABORTED})
_TO_REVIEW = frozenset({Phase.REVIEW})

TRANSITIONS: dict[Phase, frozenset[Phase]] = {
    Phase.IDLE: frozenset({Phase.PLANNING}) | _STOPS,
    Phase.PLANNING: frozenset({Phase.AWAITING_APPROVAL, Phase.PLANNING}) | _STOPS,
    Phase.AWAITING_APPROVAL: ACTIVE | frozenset({Phase.PLANNING, Phase.TAKEN_OVER}) | _STOPS,
    Phase.HANDOVER: frozenset({Phase.PRE_INSERTION, Phase.FAILED, Phase.TAKEN_OVER}) | _STOPS | _TO_REVIEW,
    Phase.PRE_INSERTION: frozenset({Phase.INSERTION, Phase.FAILED, Phase.TAKEN_OVER}) | _STOPS | _TO_REVIEW,
    Phase.INSERTION: frozenset({Phase.THREAD_SWEEP, Phase.FAILED, Phase.TAKEN_OVER}) | _STOPS | _TO_REVIEW,
    Phase.THREAD_SWEEP: frozenset({Phase.EXTRACTION, Phase.FAILED, Phase.TAKEN_OVER}) | _STOPS,
    Phase.EXTRACTION: frozenset(
        {Phase.AWAITING_APPROVAL, Phase.DONE, Phase.FAILED, Phase.TAKEN_OVER}
    )
    | _STOPS | _TO_REVIEW,
    Phase.REVIEW: ACTIVE | frozenset({Phase.TAKEN_OVER}) | _STOPS,
    Phase.PAUSED: ACTIVE
    | frozenset(
        {
            Phase.IDLE,
            Phase.PLANNING,
            Phase.AWAITING_APPROVAL,
            Phase.REVIEW,
            Phase.FAILED,
            Phase.TAKEN_OVER,
            Phase.ABORTED,
        }
    ),
    Phase.FAILED: frozenset({Phase.TAKEN_OVER}) | _STOPS,
    Phase.TAKEN_OVER: frozenset({Phase.AWAITING_APPROVAL, Phase.DONE}) | _STOPS,
    Phase.DONE: frozenset(),
    Phase.ABORTED: frozenset(),
}

# How a person hands back after a take-over: redo the subtask, it was done by hand (go on with
# the next), skip this suture (not placed; the needle recovered for the next), end the trial.
HandBackChoice = Literal["retry", "done", "skip", "end"]
HANDBACK_CHOICES: tuple[HandBackChoice, ...] = get_args(HandBackChoice)


class InvalidCommand(Exception):
    """A command the current state does not accept; the state is unchanged."""


# --- commands (what the operator, the console or the headless driver sends) -------------


@dataclass(frozen=True)
class Approve:
    """The surgeon's approval of suture ``suture``, naming that suture's own plan hash
    (``SuturePlan.suture_hash``): an approval of what was shown, nothing else."""

    name: ClassVar[str] = "approve"
    suture_hash: str
    operator: str
    suture: int


@dataclass(frozen=True)
class Pause:
    name: ClassVar[str] = "pause"
    source: str  # 'console', 'watchdog', an operator name ...


@dataclass(frozen=True)
class Resume:
    name: ClassVar[str] = "resume"
    operator: str


@dataclass(frozen=True)
class TakeOver:
    name: ClassVar[str] = "takeover"
    holds_first: ClassVar[bool] = True  # see HOLDS_FIRST
    operator: str


@dataclass(frozen=True)
class HandBack:
    name: ClassVar[str] = "handback"
    operator: str
    error_type: ErrorType | Literal[""]  # '' : none
    note: str
    choice: HandBackChoice


@dataclass(frozen=True)
class Abort:
    name: ClassVar[str] = "abort"
    holds_first: ClassVar[bool] = True  # see HOLDS_FIRST
    operator: str


@dataclass(frozen=True)
class Remeasure:
    """At a review: estimate the needle again."""

    name: ClassVar[str] = "remeasure"
    operator: str


@dataclass(frozen=True)
class Accept:
    """At a review: go ahead with the estimate shown."""

    name: ClassVar[str] = "accept"
    operator: str


Command = Approve | Pause | Resume | TakeOver | HandBack | Abort | Remeasure | Accept
COMMANDS: tuple[type[Command], ...] = (Approve, Pause, Resume, TakeOver, HandBack, Abort, Remeasure, Accept)
# Commands that stop autonomy (a class with ``holds_first = True``): whoever takes one while
# the arms may be moving holds them at once, before it is queued for the machine.
HOLDS_FIRST: tuple[type[Command], ...] = tuple(c for c in COMMANDS if getattr(c, "holds_first", False))


@dataclass(frozen=True)
class MachineState:
    """Where the run is. ``resume_phase`` is the subtask an approval or resume leads to."""

    phase: Phase = Phase.IDLE
    n_sutures: int = 6
    suture: int = 1  # 1-based index of the suture being worked on
    plan_hash: str = ""  # the whole plan's
    suture_hashes: tuple[str, ...] = ()  # each suture's own (what an approval names)
    approved: tuple[str, int] | None = None  # (suture hash, suture) of the last approval
    resume_phase: Phase = Phase.PRE_INSERTION
    interrupted: Phase | None = None  # the phase a pause interrupted
    pause_source: str = ""
    failed_phase: Phase | None = None  # the subtask that failed or was taken over
    review_phase: Phase | None = None  # the subtask whose estimate is under review

    @property
    def terminal(self) -> bool:
        return self.phase in TERMINAL

    @property
    def suture_hash(self) -> str:
        """The current suture's own plan hash ('' before a plan)."""
        return self.suture_hashes[self.suture - 1] if 1 <= self.suture <= len(self.suture_hashes) else ""


def may_move(s: MachineState) -> bool:
    """Motion is allowed only in a subtask of a suture approved against its current plan."""
    return s.phase in ACTIVE and bool(s.suture_hash) and s.approved == (s.suture_hash, s.suture)


def allowed(s: MachineState) -> frozenset[type[Command]]:
    """The commands ``s`` accepts (with valid arguments); :func:`apply` refuses all others."""
    if s.terminal:
        return frozenset()
    here = s.interrupted if s.phase is Phase.PAUSED else s.phase
    ok: set[type[Command]] = {Abort}
    if s.phase is not Phase.PAUSED:
        ok.add(Pause)
    if s.phase is Phase.AWAITING_APPROVAL:
        ok.add(Approve)
    if s.phase is Phase.PAUSED and s.interrupted is not None:
        ok.add(Resume)
    if Phase.TAKEN_OVER in TRANSITIONS[s.phase] and here is not Phase.TAKEN_OVER:
        ok.add(TakeOver)
    if s.phase is Phase.TAKEN_OVER and s.failed_phase is not None:
        ok.add(HandBack)
    if s.phase is Phase.REVIEW and s.review_phase is not None:
        ok |= {Remeasure, Accept}
    return frozenset(ok)


def allowed_names(s: MachineState) -> tuple[str, ...]:
    """:func:`allowed` as command names, in :data:`COMMANDS` order (for people and the API)."""
    ok = allowed(s)
    return tuple(c.name for c in COMMANDS if c in ok)


def _refusal(s: MachineState, cmd: Command) -> str:
    """Why ``s`` does not accept ``cmd`` (a command not in :func:`allowed`)."""
    if s.terminal:
        return f"the run has ended ({s.phase.value}); {cmd.name} refused"
    if isinstance(cmd, Pause):
        return f"already paused (by {s.pause_source})"
    if isinstance(cmd, Approve):
        return f"nothing awaits approval: the run is {s.phase.value}"
    if isinstance(cmd, Resume):
        return f"resume needs PAUSED, the run is {s.phase.value}"
    if isinstance(cmd, HandBack):
        return f"hand-back needs TAKEN_OVER, the run is {s.phase.value}"
    if isinstance(cmd, (Remeasure, Accept)):
        return f"no needle estimate awaits review: the run is {s.phase.value}"
    return f"{cmd.name} is not possible from {s.phase.value}"


def first_phase(suture: int) -> Phase:
    return Phase.PRE_INSERTION if suture == 1 else Phase.HANDOVER


def next_phase(s: MachineState) -> Phase:
    """The phase after the current subtask completes."""
    if s.phase is Phase.EXTRACTION:
        return Phase.DONE if s.suture >= s.n_sutures else Phase.AWAITING_APPROVAL
    if s.phase not in ACTIVE:
        raise InvalidCommand(f"{s.phase.value} is not a subtask")
    return SUBTASKS[SUBTASKS.index(s.phase) + 1]


def transition(s: MachineState, to: Phase, t_s: float, reason: str) -> tuple[MachineState, Event]:
    """Move to ``to`` if the table allows it; the transition is returned as an event."""
    if to not in TRANSITIONS[s.phase]:
        raise InvalidCommand(f"no transition {s.phase.value} -> {to.value} ({reason})")
    ev = event(t_s, "transition", **{"from": s.phase.value, "to": to.value, "reason": reason,
                                     "suture": s.suture})
    return replace(s, phase=to), ev


def start(s: MachineState, t_s: float) -> tuple[MachineState, list[Event]]:
    s2, ev = transition(s, Phase.PLANNING, t_s, "start")
    return s2, [ev]


def plan_ready(s: MachineState, plan_hash: str, suture_hashes: tuple[str, ...],
               t_s: float) -> tuple[MachineState, list[Event]]:
    """PLANNING -> AWAITING_APPROVAL with a new plan (a changed suture voids its approval)."""
    if s.phase is not Phase.PLANNING:
        raise InvalidCommand(f"a plan can only arrive in PLANNING, not {s.phase.value}")
    if len(suture_hashes) != s.n_sutures:
        raise ValueError(f"a plan of {s.n_sutures} sutures needs as many hashes, got {len(suture_hashes)}")
    s2 = replace(s, plan_hash=plan_hash, suture_hashes=tuple(suture_hashes))
    if s2.suture_hash != s.suture_hash:
        s2 = replace(s2, approved=None)
    s3, ev = transition(s2, Phase.AWAITING_APPROVAL, t_s, f"plan {plan_hash}")
    return s3, [ev]


def review(s: MachineState, t_s: float, reason: str) -> tuple[MachineState, list[Event]]:
    """A subtask's needle estimate is doubtful: hold in REVIEW until the surgeon decides."""
    if s.phase not in ACTIVE:
        raise InvalidCommand(f"only a subtask's estimate can be reviewed, not in {s.phase.value}")
    s2, ev = transition(replace(s, review_phase=s.phase), Phase.REVIEW, t_s, f"review: {reason}")
    return s2, [ev]


def subtask_done(s: MachineState, t_s: float) -> tuple[MachineState, list[Event]]:
    """The current subtask finished: go to the next one, to approval of the next suture, or DONE."""
    to = next_phase(s)
    s2, ev = transition(s, to, t_s, f"{s.phase.value.lower()} done")
    if to is Phase.AWAITING_APPROVAL:
        s2 = replace(s2, suture=s.suture + 1, resume_phase=first_phase(s.suture + 1))
    return s2, [ev]


def fail(s: MachineState, t_s: float, error_type: ErrorType, detail: str) -> tuple[MachineState, list[Event]]:
    """A failure detected in the current subtask: the robot holds in FAILED."""
    if error_type not in ERROR_TYPES:
        raise ValueError(f"error type must be one of {ERROR_TYPES}, got {error_type!r}")
    if s.phase not in ACTIVE:
        raise InvalidCommand(f"a failure can only happen in a subtask, not {s.phase.value}")
    s2, ev = transition(replace(s, failed_phase=s.phase), Phase.FAILED, t_s,
                        f"failure {error_type}: {detail}")
    return s2, [ev]


def end(s: MachineState, t_s: float, reason: str) -> tuple[MachineState, list[Event]]:
    """End the run early (unrecoverable failure, operator's choice)."""
    if s.terminal:
        raise InvalidCommand(f"the run already ended ({s.phase.value})")
    s2, ev = transition(s, Phase.ABORTED, t_s, reason)
    return s2, [ev]


def apply(s: MachineState, cmd: Command, t_s: float) -> tuple[MachineState, list[Event]]:
    """Apply an operator command; raises :class:`InvalidCommand` and changes nothing if refused."""
    if not isinstance(cmd, COMMANDS):
        raise InvalidCommand(f"unknown command {cmd!r}")
    if type(cmd) not in allowed(s):
        raise InvalidCommand(_refusal(s, cmd))
    if isinstance(cmd, Pause):
        return _pause(s, cmd, t_s)
    if isinstance(cmd, Abort):
        s2, ev = transition(s, Phase.ABORTED, t_s, f"abort by {cmd.operator}")
        return s2, [event(t_s, "abort", operator=cmd.operator, reason="operator"), ev]
    if isinstance(cmd, Approve):
        return _approve(s, cmd, t_s)
    if isinstance(cmd, Resume):
        return _resume(s, cmd, t_s)
    if isinstance(cmd, TakeOver):
        return _take_over(s, cmd, t_s)
    if isinstance(cmd, (Remeasure, Accept)):
        return _decide(s, cmd, t_s)
    return _hand_back(s, cmd, t_s)


def _pause(s: MachineState, cmd: Pause, t_s: float) -> tuple[MachineState, list[Event]]:
    interrupted = s.phase
    s2, ev = transition(replace(s, interrupted=interrupted, pause_source=cmd.source),
                        Phase.PAUSED, t_s, f"pause by {cmd.source}")
    return s2, [event(t_s, "pause", source=cmd.source, phase=interrupted.value), ev]


def _resume(s: MachineState, cmd: Resume, t_s: float) -> tuple[MachineState, list[Event]]:
    assert s.interrupted is not None  # allowed() admits Resume only then
    to = s.interrupted
    if s.pause_source == "watchdog" and to in ACTIVE:
        # A watchdog hold means the operator lost sight of the robot: approve again.
        s = replace(s, resume_phase=to, approved=None)
        to = Phase.AWAITING_APPROVAL
    s2, ev = transition(s, to, t_s, f"resume by {cmd.operator}")
    s2 = replace(s2, interrupted=None, pause_source="")
    return s2, [event(t_s, "resume", operator=cmd.operator, phase=to.value), ev]


def _approve(s: MachineState, cmd: Approve, t_s: float) -> tuple[MachineState, list[Event]]:
    if cmd.suture != s.suture:
        raise InvalidCommand(f"approval for suture {cmd.suture} but suture {s.suture} awaits approval")
    if not s.suture_hash or cmd.suture_hash != s.suture_hash:
        raise InvalidCommand(f"approval for suture plan {cmd.suture_hash!r} but suture {s.suture}'s "
                             f"plan is {s.suture_hash!r}")
    if not cmd.operator:
        raise InvalidCommand("an approval must name its operator")
    s1 = replace(s, approved=(s.suture_hash, s.suture))
    s2, ev = transition(s1, s.resume_phase, t_s, f"approved by {cmd.operator}")
    ap = event(t_s, "approval", operator=cmd.operator, plan_hash=s.plan_hash, suture_hash=cmd.suture_hash,
               suture=s.suture)
    return s2, [ap, ev]


def _decide(s: MachineState, cmd: Remeasure | Accept, t_s: float) -> tuple[MachineState, list[Event]]:
    to = s.review_phase
    assert to is not None  # allowed() admits a decision only then
    s2, ev = transition(replace(s, review_phase=None), to, t_s, f"{cmd.name} by {cmd.operator}")
    return s2, [event(t_s, "review_decision", operator=cmd.operator, decision=cmd.name, subtask=to.value,
                      suture=s.suture), ev]


def _take_over(s: MachineState, cmd: TakeOver, t_s: float) -> tuple[MachineState, list[Event]]:
    here = s.interrupted if s.phase is Phase.PAUSED else s.phase
    failed = {Phase.FAILED: s.failed_phase, Phase.REVIEW: s.review_phase}.get(here, here)
    if failed not in ACTIVE:  # taken over while waiting: hand back into the pending subtask
        failed = s.resume_phase
    s1 = replace(s, failed_phase=failed, interrupted=None, pause_source="", approved=None, review_phase=None)
    s2, ev = transition(s1, Phase.TAKEN_OVER, t_s, f"take-over by {cmd.operator}")
    return s2, [event(t_s, "takeover", operator=cmd.operator, phase=failed.value,
                      suture=s.suture), ev]


def _hand_back(s: MachineState, cmd: HandBack, t_s: float) -> tuple[MachineState, list[Event]]:
    if cmd.choice not in HANDBACK_CHOICES:
        raise InvalidCommand(f"choice must be one of {HANDBACK_CHOICES}, got {cmd.choice!r}")
    if cmd.error_type not in ERROR_TYPES + ("",):
        raise InvalidCommand(f"error type must be A, T, I, M or empty, got {cmd.error_type!r}")
    hb = event(t_s, "handback", operator=cmd.operator, error_type=cmd.error_type,
               note=cmd.note, choice=cmd.choice)
    if cmd.choice == "end":
        s2, ev = transition(s, Phase.ABORTED, t_s, f"ended by {cmd.operator} after take-over")
        return s2, [hb, ev]
    failed = s.failed_phase
    assert failed is not None  # allowed() admits HandBack only then
    s1 = s
    if cmd.choice == "retry":
        resume_to = failed
    elif cmd.choice == "skip":  # this suture is not placed: the next one, the needle back in g1
        if s.suture >= s.n_sutures:
            s2, ev = transition(s, Phase.DONE, t_s, f"last suture skipped by {cmd.operator}")
            return s2, [hb, ev]
        s1 = replace(s, suture=s.suture + 1)
        resume_to = Phase.PRE_INSERTION
    else:  # done: the person completed the subtask by hand
        done_state = replace(s, phase=failed)
        after = next_phase(done_state)
        if after is Phase.DONE:
            s2, ev = transition(s, Phase.DONE, t_s, f"last subtask done by {cmd.operator}")
            return s2, [hb, ev]
        if after is Phase.AWAITING_APPROVAL:
            s1 = replace(s, suture=s.suture + 1)
            resume_to = first_phase(s.suture + 1)
        else:
            resume_to = after
    s2, ev = transition(replace(s1, resume_phase=resume_to, failed_phase=None, approved=None),
                        Phase.AWAITING_APPROVAL, t_s, f"handed back by {cmd.operator} ({cmd.choice})")
    return s2, [hb, ev]
