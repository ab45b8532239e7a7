"""Random operator command sequences against the real controller on the simulator.

Every hand-back choice from every phase, approvals (right and stale), pauses (between steps
and mid-motion), resumes, reviews and aborts in any order: no command raises anything but
``InvalidCommand`` (which changes nothing), nothing moves without a current approval, and a
pause always holds. Each parametrized run starts its examples in one phase (IDLE, the first
approval wait, each subtask, REVIEW, FAILED: ``build`` asserts it got there); ``advance``
drives a run on (approving, accepting reviews, resuming) to a target phase, and the
perception double can be made to doubt (REVIEW) or lose the needle (FAILED).
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import Phase as HPhase
from hypothesis import strategies as st
from hypothesis.stateful import (RuleBasedStateMachine, initialize, invariant, precondition, rule,
                                 run_state_machine_as_test)

from core.control import machine as m
from core.control.machine import Phase
from core.metrics import table_row
from core.robot import OperatingState
from core.sim.bench import trial_config
from core.sim.trial import SimTrial
from perception_doubles import FaultyPerception
from test_trial import SCENARIO, TruthPerception, ideal_arms, step_paused_mid_motion

pytestmark = pytest.mark.slow

# Where ``advance`` may be asked to go: every subtask, the doubt gate, a failure.
TARGETS = (*m.SUBTASKS, Phase.REVIEW, Phase.FAILED)
# Estimates lost before the subtask fails (g1 may first present the needle to the cameras).
LOST_UNTIL_FAILED = 8
ADVANCE_STEPS = 30  # ticks and approvals; one suture takes about 20
# Hand-back choices, "end" rarer (it ends the example's trial).
HANDBACK_WEIGHTED = tuple(c for c in m.HANDBACK_CHOICES if c != "end") * 3 + ("end",)
# What the random runs met (printed with -s): phases seen between rules, where each take-over
# was made, and the subtask each hand-back was applied for.
REACHED: collections.Counter = collections.Counter()
TAKEN_FROM: collections.Counter = collections.Counter()
HANDED_BACK: collections.Counter = collections.Counter()


class ControllerMachine(RuleBasedStateMachine):
    start: Phase = Phase.IDLE  # where every example begins (advanced to it as a surgeon would)

    @initialize(seed=st.integers(0, 7), doubt=st.sampled_from(["weak", "sigma"]))
    def build(self, seed: int, doubt: str) -> None:
        """A fresh trial, driven on to ``start``."""
        self.perc = FaultyPerception()
        self.trial = SimTrial(SCENARIO, trial_config("stitch2"), seed, self.perc, arm_errors=ideal_arms(),
                              corrections=None)
        self.perc.run = self.trial
        self.c = self.trial.controller
        self.dvrk = self.trial.sim.dvrk
        if self.start is not Phase.IDLE:
            self._advance(self.start, doubt, 1, steps=3 * ADVANCE_STEPS)
            assert self.c.state.phase is self.start, f"{self.start} not reached: {self.c.state}"

    def _poses(self) -> np.ndarray:
        return np.stack([self.dvrk.true_T_world_tool(a) for a in ("g1", "g2")])

    def _arms_paused(self) -> bool:
        return all(self.c.robot.arm(a).operating_state() is OperatingState.PAUSED for a in ("g1", "g2"))

    def _submit(self, cmd: m.Command) -> None:
        before = self.c.state
        ok = type(cmd) in m.allowed(before)
        try:
            self.c.submit(cmd)
        except m.InvalidCommand:
            assert self.c.state == before, "a refused command changed the machine"
            return
        assert ok, f"{cmd} accepted outside allowed()"
        if isinstance(cmd, m.TakeOver):
            where = before.phase.value
            TAKEN_FROM[where if before.interrupted is None else f"{where}({before.interrupted.value})"] += 1
        if isinstance(cmd, m.HandBack):
            assert before.failed_phase is not None
            HANDED_BACK[before.failed_phase.value] += 1

    def _tick(self) -> None:
        """One controller step; nothing moves unless the suture's approval is current."""
        s = self.c.state
        moving_allowed = m.may_move(s) or s.phase in (Phase.IDLE, Phase.PLANNING)
        before = self._poses()
        self.c.step()
        if not moving_allowed:
            assert np.array_equal(before, self._poses()), f"motion in {s.phase}"

    @rule(n=st.integers(1, 3))
    def step(self, n: int) -> None:
        for _ in range(n):
            self._tick()

    @rule(goal=st.sampled_from(TARGETS), doubt=st.sampled_from(["weak", "sigma"]), n=st.integers(1, 3))
    def advance(self, goal: Phase, doubt: str, n: int) -> None:
        self._advance(goal, doubt, n)

    go_on = advance  # twice as likely as any other rule: most commands come while a suture goes on

    def _advance(self, goal: Phase, doubt: str, n: int, steps: int = ADVANCE_STEPS) -> None:
        """Go on as a surgeon who approves, accepts and resumes, until ``goal`` (bounded);
        a person's decision (FAILED, TAKEN_OVER) or the trial's end stops it first. For
        REVIEW the next ``n`` estimates doubt, for FAILED the needle is lost."""
        if goal is Phase.REVIEW and not self.perc.faults:
            self.perc.arm(doubt, n)
        elif goal is Phase.FAILED and not self.perc.faults:
            self.perc.arm("lost", LOST_UNTIL_FAILED)
        for _ in range(steps):
            s = self.c.state
            if s.phase is goal or s.terminal or s.phase in (Phase.FAILED, Phase.TAKEN_OVER):
                break
            if s.phase is Phase.AWAITING_APPROVAL:
                self._submit(m.Approve(s.suture_hash, "dr-a", s.suture))
            elif s.phase is Phase.REVIEW:
                self._submit(m.Accept("dr-a"))
            elif s.phase is Phase.PAUSED:
                self._submit(m.Resume("dr-a"))
            else:
                self._tick()
        if goal is Phase.FAILED:
            self.perc.faults.clear()  # found again once the failure happened

    @rule(fault=st.sampled_from(["weak", "sigma", "lost"]), n=st.integers(1, 3))
    def doubt(self, fault: str, n: int) -> None:
        self.perc.arm(fault, n)  # type: ignore[arg-type]

    @rule(view=st.sampled_from(["current", "current", "other suture", "other hash"]))
    def approve(self, view: str) -> None:
        """Approve what the run shows, or a stale view of it (always refused, changing nothing)."""
        s = self.c.state
        if view == "current":
            self._submit(m.Approve(s.suture_hash, "dr-a", s.suture))
            return
        cmd = m.Approve(s.suture_hash, "dr-a", s.suture + 1) if view == "other suture" else \
            m.Approve("0" * 64, "dr-a", s.suture)
        with pytest.raises(m.InvalidCommand):
            self.c.submit(cmd)
        assert self.c.state == s

    @rule(how=st.sampled_from(["request", "command"]))
    def pause(self, how: str) -> None:
        """The console's hold (any thread, any state) or the machine's Pause command."""
        if how == "command":
            self._submit(m.Pause("console"))
            return
        self.c.request_pause("console")
        assert self._arms_paused()

    @precondition(lambda self: m.may_move(self.c.state))
    @rule(at_wait=st.integers(1, 4))
    def pause_mid_motion(self, at_wait: int) -> None:
        """The console's pause arrives while the arms move: the step ends in PAUSED (or, when
        it came as the subtask finished, the next one does) and nothing moves after."""
        step_paused_mid_motion(self.c, at_wait)
        if not self._arms_paused():
            return  # the step made fewer waits: no pause came
        if self.c.state.phase is not Phase.PAUSED and not self.c.state.terminal:
            assert self.c.pause_pending is not None, "a pause was dropped"
            self.c.step()
            assert self.c.state.phase is Phase.PAUSED or self.c.state.terminal
        held = self._poses()
        self.dvrk.step(0.5)
        assert np.allclose(held, self._poses(), atol=1e-9), "motion after a pause"

    @rule()
    def resume(self) -> None:
        self._submit(m.Resume("dr-a"))

    @rule()
    def take_over(self) -> None:
        self._submit(m.TakeOver("dr-a"))

    @rule(choice=st.sampled_from(HANDBACK_WEIGHTED), error=st.sampled_from(["", "A", "T", "I", "M"]))
    def hand_back(self, choice: str, error: str) -> None:
        self._submit(m.HandBack("dr-a", error, "random", choice))  # type: ignore[arg-type]

    @rule(choice=st.sampled_from(HANDBACK_WEIGHTED), error=st.sampled_from(["", "A", "T", "I", "M"]))
    def intervene(self, choice: str, error: str) -> None:
        """Take over wherever the run is and hand back at once."""
        self.take_over()
        self.hand_back(choice, error)

    @rule(decision=st.sampled_from([m.Remeasure, m.Accept]))
    def review(self, decision) -> None:
        self._submit(decision("dr-a"))

    @precondition(lambda self: len(self.c.events) > 120)  # late: an aborted trial ends the example
    @rule()
    def abort(self) -> None:
        self._submit(m.Abort("dr-a"))

    @invariant()
    def consistent(self) -> None:
        s = self.c.state
        REACHED[s.phase.value] += 1
        if s.phase in m.ACTIVE:
            assert m.may_move(s), f"{s.phase} without an approval of suture {s.suture}"
        assert 1 <= s.suture <= s.n_sutures
        st_ = self.c.status()
        assert st_.phase is s.phase
        if s.phase is Phase.PAUSED:
            assert all(a.operating_state == "PAUSED" for a in st_.robot.values())


# Derandomised and without a database: a clean clone runs the same sequences as this machine.
# No shrinking: it re-runs the simulator for minutes; a failure shows its (<= 30 step) sequence.
SETTINGS = settings(max_examples=6, stateful_step_count=30, deadline=None, derandomize=True, database=None,
                    phases=[HPhase.explicit, HPhase.reuse, HPhase.generate],
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@pytest.mark.parametrize("start", (Phase.IDLE, Phase.AWAITING_APPROVAL, *TARGETS), ids=lambda p: p.value)
def test_random_commands_on_the_real_controller(start):
    """Random commands from each phase: every example begins there (``build`` asserts it)."""
    for counter in (REACHED, TAKEN_FROM, HANDED_BACK):
        counter.clear()
    run_state_machine_as_test(type(f"From{start.value}", (ControllerMachine,), {"start": start}), settings=SETTINGS)
    print(f"from {start.value}: phases reached {dict(REACHED)}; take-overs from {dict(TAKEN_FROM)}; "
          f"hand-backs for {dict(HANDED_BACK)}")


def test_skip_means_skip_and_take_over_in_pre_insertion_then_skip_goes_on():
    """The issue's crash: take over during PRE_INSERTION, hand back "skip": the suture is not
    placed, counted as skipped, and the trial moves on to the next suture."""
    perc = TruthPerception()
    trial = SimTrial(SCENARIO, trial_config("stitch2"), 4, perc, arm_errors=ideal_arms(), corrections=None)
    perc.run = trial
    c = trial.controller
    while c.state.phase is not m.Phase.PRE_INSERTION:
        trial.step()
    c.submit(m.TakeOver("dr-a"))
    c.submit(m.HandBack("dr-a", "", "not this one", "skip"))
    assert c.state.phase is m.Phase.AWAITING_APPROVAL and c.state.suture == 2
    assert trial.sim.world.state.holder == "g1"  # the needle recovered for the next suture
    evs = trial.run_to_end()
    done = [e for e in evs if e.kind == "suture_done"]
    assert [(e.data["index"], e.data["success"], e.data.get("skipped", False)) for e in done] == \
        [(1, False, True), (2, True, False)]
    row = table_row([evs])
    assert row["avg_sutures"] == 1 and row["skipped"] == 1 and row["corrections"] == 1


@pytest.mark.parametrize("phase", m.SUBTASKS, ids=lambda p: p.value)
@pytest.mark.parametrize("choice", ["retry", "done", "skip", "end"])
def test_take_over_in_each_phase_with_each_hand_back_choice(phase, choice):
    perc = TruthPerception()
    trial = SimTrial(SCENARIO, trial_config("stitch2"), 5, perc, arm_errors=ideal_arms(), corrections=None)
    perc.run = trial
    c = trial.controller
    for _ in range(60):
        if c.state.phase is phase:
            break
        trial.step()
    assert c.state.phase is phase
    c.submit(m.TakeOver("dr-a"))
    c.submit(m.HandBack("dr-a", "I", "by hand", choice))
    evs = trial.run_to_end()  # goes on (or ends) without raising
    assert evs[-1].kind == "trial_end"
    if choice == "end":
        assert c.state.phase is m.Phase.ABORTED
    else:
        assert c.state.phase is m.Phase.DONE, [e.data for e in evs if e.kind in ("failure", "transition")][-3:]
    kinds = [e.kind for e in evs]
    assert kinds.count("takeover") >= 1 and dataclasses.is_dataclass(c.status())


# Where a person takes over while the robot waits or holds: (how to get there, the subtask the
# hand-back returns to, its suture).
WAITING_PLACES = {
    "REVIEW": (Phase.PRE_INSERTION, 1),  # suture 1's first estimate is weak
    "FAILED": (Phase.HANDOVER, 2),  # the needle is lost at suture 2's handover
    "AWAITING_APPROVAL": (Phase.HANDOVER, 2),  # suture 2's plan shown, not yet approved
    "PAUSED(HANDOVER)": (Phase.HANDOVER, 2),  # paused between steps
    "PAUSED(INSERTION)": (Phase.INSERTION, 1),  # paused while the arms move
}


def _trial_at(place: str, seed: int = 5) -> SimTrial:
    """A trial (truth perception but for the faults needed) stopped at ``place``."""
    perc = FaultyPerception()
    trial = SimTrial(SCENARIO, trial_config("stitch2"), seed, perc, arm_errors=ideal_arms(), corrections=None)
    perc.run = trial
    c = trial.controller
    subtask, suture = WAITING_PLACES[place]
    if place == "REVIEW":
        perc.arm("weak")
        until = lambda s: s.phase is Phase.REVIEW  # noqa: E731
    elif place == "AWAITING_APPROVAL":
        until = lambda s: s.phase is Phase.AWAITING_APPROVAL and s.suture == 2 and bool(s.suture_hash)  # noqa: E731
    else:
        until = lambda s: s.phase is subtask and s.suture == suture  # noqa: E731
    for _ in range(80):
        if until(c.state):
            break
        trial.step()  # the scripted surgeon approves; it never meets a failure or review here
    assert until(c.state), c.state
    if place == "FAILED":
        perc.arm("lost", c.config.estimate_tries)
        c.step()
        assert c.state.phase is Phase.FAILED and c.state.failed_phase is Phase.HANDOVER, c.state
    elif place == "PAUSED(HANDOVER)":
        c.submit(m.Pause("console"))
    elif place == "PAUSED(INSERTION)":
        step_paused_mid_motion(c)
        assert c.state.phase is Phase.PAUSED and c.state.interrupted is Phase.INSERTION, c.state
    return trial


@pytest.mark.parametrize("place", WAITING_PLACES)
@pytest.mark.parametrize("choice", m.HANDBACK_CHOICES)
def test_take_over_while_waiting_or_holding_with_each_hand_back_choice(place, choice):
    """A take-over from a review, a failure, an approval wait or a pause, each hand-back choice:
    nothing raises, the hand-back leads where the choice says, the trial goes on to its end,
    a skip is logged as skipped (not a success) and the take-over is one intervention."""
    from core.metrics import interventions

    trial = _trial_at(place)
    c = trial.controller
    subtask, suture = WAITING_PLACES[place]
    c.submit(m.TakeOver("dr-a"))
    assert c.state.phase is Phase.TAKEN_OVER and c.state.failed_phase is subtask
    c.submit(m.HandBack("dr-a", "I", "by hand", choice))
    s = c.state
    last = suture == s.n_sutures
    if choice == "end":
        assert s.phase is Phase.ABORTED
    elif choice == "skip" and last:
        assert s.phase is Phase.DONE
    else:
        assert s.phase is Phase.AWAITING_APPROVAL and s.approved is None  # a new approval is needed
        want = {"retry": (subtask, suture), "done": (m.next_phase(dataclasses.replace(s, phase=subtask)), suture),
                "skip": (Phase.PRE_INSERTION, suture + 1)}[choice]
        assert (s.resume_phase, s.suture) == want
    evs = trial.run_to_end()
    assert evs[-1].kind == "trial_end"
    assert c.state.phase is (Phase.ABORTED if choice == "end" else Phase.DONE), \
        [e.data for e in evs if e.kind in ("failure", "transition")][-3:]
    done = {e.data["index"]: e.data for e in evs if e.kind == "suture_done"}
    if choice == "skip":
        assert done[suture]["skipped"] and not done[suture]["success"]
    ivs = [iv for _, iv in interventions(evs)]
    assert len(ivs) == 1 and (ivs[0].subtask, ivs[0].suture, ivs[0].error_type) == (subtask.value, suture, "I")
    assert ivs[0].corrected is (choice != "end")
    row = table_row([evs])
    assert row["corrections"] == (choice != "end") and row["skipped"] == (choice == "skip")
    assert row["avg_sutures"] == sum(d["success"] for d in done.values())
