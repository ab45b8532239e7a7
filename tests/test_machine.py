"""The suturing state machine driven by scripted command sequences."""

from dataclasses import replace

import pytest

from core.control import machine as m
from core.control.machine import (
    Abort,
    Accept,
    Approve,
    HandBack,
    InvalidCommand,
    MachineState,
    Pause,
    Phase,
    Remeasure,
    Resume,
    TakeOver,
)
from core.events import Event

H = "abc123"
HS = ("s1-hash", "s2-hash", "s3-hash")  # each suture's own plan hash


def ok(s: MachineState, operator: str = "ann") -> Approve:
    """The approval of what ``s`` shows: its suture and that suture's hash."""
    return Approve(s.suture_hash, operator, s.suture)


def awaiting(suture: int = 1) -> MachineState:
    s, _ = m.start(MachineState(n_sutures=3), 0.0)
    s, _ = m.plan_ready(s, H, HS, 1.0)
    return replace(s, suture=suture, resume_phase=m.first_phase(suture))


def at(phase: Phase, suture: int = 1) -> MachineState:
    s, _ = m.apply(awaiting(suture), ok(awaiting(suture)), 2.0)
    return replace(s, phase=phase)


def test_happy_path_visits_every_subtask_and_ends_done():
    s, evs = m.start(MachineState(n_sutures=2), 0.0)
    s, e = m.plan_ready(s, H, HS[:2], 1.0)
    evs += e
    seen = []
    for _ in range(2):
        assert s.phase is Phase.AWAITING_APPROVAL and not m.may_move(s)
        s, e = m.apply(s, ok(s), 2.0)
        evs += e
        while s.phase in m.ACTIVE:
            assert m.may_move(s)
            seen.append((s.suture, s.phase))
            s, e = m.subtask_done(s, 3.0)
            evs += e
    assert s.phase is Phase.DONE
    assert [p for i, p in seen if i == 1] == [Phase.PRE_INSERTION, Phase.INSERTION,
                                              Phase.THREAD_SWEEP, Phase.EXTRACTION]
    assert [p for i, p in seen if i == 2][0] is Phase.HANDOVER
    kinds = [e.kind for e in evs]
    assert kinds.count("approval") == 2
    assert all(isinstance(e, Event) for e in evs)
    # Every transition is in the table.
    for e in evs:
        if e.kind == "transition":
            assert Phase(e.data["to"]) in m.TRANSITIONS[Phase(e.data["from"])]


def test_approval_withheld_or_wrong_hash_means_no_motion():
    s = awaiting()
    assert not m.may_move(s)
    with pytest.raises(InvalidCommand, match="suture plan"):
        m.apply(s, Approve("other", "ann", 1), 2.0)
    with pytest.raises(InvalidCommand, match="suture plan"):
        m.apply(s, Approve(H, "ann", 1), 2.0)  # the whole plan's hash is not suture 1's
    with pytest.raises(InvalidCommand, match="suture 2 but suture 1"):
        m.apply(s, Approve(HS[1], "ann", 2), 2.0)  # a view of another suture
    with pytest.raises(InvalidCommand, match="operator"):
        m.apply(s, Approve(HS[0], "", 1), 2.0)
    assert s.phase is Phase.AWAITING_APPROVAL and not m.may_move(s)
    # An approval of suture 1 does not carry over to suture 2.
    s1, evs = m.apply(s, ok(s), 2.0)
    assert evs[0].data["suture_hash"] == HS[0] and evs[0].data["plan_hash"] == H
    s2 = replace(s1, phase=Phase.EXTRACTION)
    s3, _ = m.subtask_done(s2, 3.0)
    assert s3.phase is Phase.AWAITING_APPROVAL and s3.suture == 2 and not m.may_move(s3)
    with pytest.raises(InvalidCommand):
        m.apply(s3, Approve(HS[0], "ann", 1), 3.5)  # suture 1's approval, replayed
    # A new plan in which this suture changed voids the approval; an unchanged one keeps it.
    s4 = replace(s1, phase=Phase.PLANNING)
    s5, _ = m.plan_ready(s4, "newhash", ("changed", *HS[1:]), 4.0)
    assert s5.approved is None
    s6, _ = m.plan_ready(s4, "newhash", HS, 4.0)
    assert s6.approved == (HS[0], 1)


@pytest.mark.parametrize("phase", [p for p in Phase if p not in m.TERMINAL and p is not Phase.PAUSED])
def test_pause_accepted_from_every_non_terminal_state_and_resume_returns(phase):
    s = replace(at(Phase.INSERTION), phase=phase)
    p, evs = m.apply(s, Pause("console"), 5.0)
    assert p.phase is Phase.PAUSED and not m.may_move(p)
    assert evs[0].kind == "pause" and evs[0].data["phase"] == phase.value
    with pytest.raises(InvalidCommand, match="already paused"):
        m.apply(p, Pause("console"), 5.5)
    r, evs = m.apply(p, Resume("ann"), 6.0)
    assert r.phase is phase
    assert evs[0].kind == "resume"


def test_watchdog_pause_needs_a_new_approval():
    s = at(Phase.EXTRACTION)
    p, _ = m.apply(s, Pause("watchdog"), 5.0)
    r, _ = m.apply(p, Resume("ann"), 6.0)
    assert r.phase is Phase.AWAITING_APPROVAL and not m.may_move(r)
    a, _ = m.apply(r, ok(r), 7.0)
    assert a.phase is Phase.EXTRACTION and m.may_move(a)


def test_terminal_states_refuse_everything():
    s = replace(at(Phase.INSERTION), phase=Phase.DONE)
    for cmd in (Pause("console"), Resume("a"), ok(s, "a"), Abort("a"), TakeOver("a")):
        with pytest.raises(InvalidCommand, match="ended"):
            m.apply(s, cmd, 1.0)


def test_failure_takeover_handback_retry_and_skip():
    s = at(Phase.INSERTION)
    f, evs = m.fail(s, 4.0, "I", "tip too high")
    assert f.phase is Phase.FAILED and not m.may_move(f)
    t, evs = m.apply(f, TakeOver("bob"), 5.0)
    assert t.phase is Phase.TAKEN_OVER and evs[0].data["phase"] == "INSERTION"
    with pytest.raises(InvalidCommand, match="choice"):
        m.apply(t, HandBack("bob", "I", "", "later"), 6.0)
    with pytest.raises(InvalidCommand, match="error type"):
        m.apply(t, HandBack("bob", "X", "", "retry"), 6.0)
    retry, evs = m.apply(t, HandBack("bob", "I", "re-seated needle", "retry"), 6.0)
    assert retry.phase is Phase.AWAITING_APPROVAL and retry.resume_phase is Phase.INSERTION
    assert evs[0].kind == "handback" and not m.may_move(retry)
    done, _ = m.apply(t, HandBack("bob", "I", "inserted by hand", "done"), 6.0)
    assert done.resume_phase is Phase.THREAD_SWEEP and done.suture == 1
    # Skip means skip: this suture is not placed, the next begins with the needle back in g1.
    skip, _ = m.apply(t, HandBack("bob", "I", "not this one", "skip"), 6.0)
    assert skip.suture == 2 and skip.resume_phase is Phase.PRE_INSERTION and not m.may_move(skip)
    # Doing by hand or skipping the extraction of the last suture finishes the run.
    last = replace(t, failed_phase=Phase.EXTRACTION, suture=3)
    for choice in ("done", "skip"):
        d, _ = m.apply(last, HandBack("bob", "", "", choice), 6.0)
        assert d.phase is Phase.DONE
    mid = replace(t, failed_phase=Phase.EXTRACTION, suture=1)
    n, _ = m.apply(mid, HandBack("bob", "", "", "done"), 6.0)
    assert n.suture == 2 and n.resume_phase is Phase.HANDOVER
    e, _ = m.apply(t, HandBack("bob", "T", "", "end"), 6.0)
    assert e.phase is Phase.ABORTED


def test_wrong_state_commands_raise_and_change_nothing():
    s = at(Phase.THREAD_SWEEP)
    for cmd in (ok(s, "a"), Resume("a"), HandBack("a", "", "", "retry"), Accept("a"), Remeasure("a")):
        with pytest.raises(InvalidCommand):
            m.apply(s, cmd, 1.0)
    with pytest.raises(InvalidCommand):
        m.transition(s, Phase.HANDOVER, 1.0, "skip ahead")
    with pytest.raises(InvalidCommand):
        m.plan_ready(s, H, HS, 1.0)
    assert s.phase is Phase.THREAD_SWEEP


def test_abort_from_an_active_phase():
    s, evs = m.apply(at(Phase.HANDOVER, 2), Abort("ann"), 3.0)
    assert s.phase is Phase.ABORTED and evs[0].kind == "abort"


def test_take_over_while_paused_and_hand_back():
    s = at(Phase.EXTRACTION)
    p, _ = m.apply(s, Pause("console"), 1.0)
    t, _ = m.apply(p, TakeOver("bob"), 2.0)
    assert t.phase is Phase.TAKEN_OVER and t.failed_phase is Phase.EXTRACTION
    with pytest.raises(InvalidCommand):
        m.apply(t, TakeOver("bob"), 2.5)
    p2, _ = m.apply(t, Pause("console"), 3.0)
    back, _ = m.apply(p2, Resume("bob"), 4.0)
    assert back.phase is Phase.TAKEN_OVER


def _states_of_every_phase() -> list[MachineState]:
    """One state per phase, PAUSED once per phase it can interrupt, TAKEN_OVER and FAILED
    with the subtask they interrupted."""
    base = at(Phase.INSERTION)
    out = []
    for p in Phase:
        if p is Phase.PAUSED:
            out += [replace(base, phase=p, interrupted=q, pause_source="console")
                    for q in Phase if q is not Phase.PAUSED and q not in m.TERMINAL]
        elif p in (Phase.TAKEN_OVER, Phase.FAILED):
            out.append(replace(base, phase=p, failed_phase=Phase.INSERTION))
        elif p is Phase.REVIEW:
            out.append(replace(base, phase=p, review_phase=Phase.INSERTION))
        else:
            out.append(replace(base, phase=p))
    return out


def _valid(cls, s: MachineState) -> list:
    """Well-formed commands of one class (every hand-back choice)."""
    if cls is Approve:
        return [ok(s)]
    if cls is Pause:
        return [Pause("console")]
    if cls is HandBack:
        return [HandBack("ann", "I", "", c) for c in m.HANDBACK_CHOICES]
    return [cls("ann")]


@pytest.mark.parametrize("s", _states_of_every_phase(),
                         ids=lambda s: f"{s.phase.value}-{s.interrupted.value if s.interrupted else ''}")
def test_apply_refuses_exactly_the_commands_allowed_leaves_out(s):
    ok = m.allowed(s)
    assert m.allowed_names(s) == tuple(c.name for c in m.COMMANDS if c in ok)
    for cls in m.COMMANDS:
        for cmd in _valid(cls, s):
            if cls in ok:
                s2, evs = m.apply(s, cmd, 9.0)
                assert evs and all(e.kind != "transition" or Phase(e.data["to"]) in m.TRANSITIONS[s.phase]
                                   for e in evs)
            else:
                with pytest.raises(InvalidCommand):
                    m.apply(s, cmd, 9.0)


def test_allowed_by_phase():
    names = {(s.phase, s.interrupted): set(m.allowed_names(s)) for s in _states_of_every_phase()}
    assert names[(Phase.AWAITING_APPROVAL, None)] == {"approve", "pause", "takeover", "abort"}
    assert names[(Phase.INSERTION, None)] == {"pause", "takeover", "abort"}
    assert names[(Phase.TAKEN_OVER, None)] == {"handback", "pause", "abort"}
    assert names[(Phase.PAUSED, Phase.INSERTION)] == {"resume", "takeover", "abort"}
    assert names[(Phase.PAUSED, Phase.TAKEN_OVER)] == {"resume", "abort"}  # no second take-over
    assert names[(Phase.REVIEW, None)] == {"remeasure", "accept", "takeover", "pause", "abort"}
    assert names[(Phase.DONE, None)] == names[(Phase.ABORTED, None)] == set()
    with pytest.raises(InvalidCommand, match="unknown"):
        m.apply(at(Phase.INSERTION), "pause", 1.0)


def test_review_of_a_doubtful_estimate():
    s = at(Phase.PRE_INSERTION)
    r, evs = m.review(s, 3.0, "weak estimate")
    assert r.phase is Phase.REVIEW and r.review_phase is Phase.PRE_INSERTION and not m.may_move(r)
    for cmd in (Remeasure("ann"), Accept("ann")):
        back, evs = m.apply(r, cmd, 4.0)
        assert back.phase is Phase.PRE_INSERTION and m.may_move(back)  # the approval stands
        assert evs[0].kind == "review_decision" and evs[0].data["decision"] == cmd.name
    t, evs = m.apply(r, TakeOver("ann"), 4.0)
    assert t.failed_phase is Phase.PRE_INSERTION and t.review_phase is None
    p, _ = m.apply(r, Pause("console"), 4.0)
    assert m.apply(p, Resume("ann"), 5.0)[0].phase is Phase.REVIEW
    with pytest.raises(InvalidCommand):
        m.review(r, 5.0, "again")


def test_the_commands_that_stop_autonomy_say_so_themselves():
    """The console holds the arms before queueing these (no table of its own to keep)."""
    assert m.HOLDS_FIRST == (m.TakeOver, m.Abort)
    assert all(not getattr(c, "holds_first", False) for c in m.COMMANDS if c not in m.HOLDS_FIRST)
