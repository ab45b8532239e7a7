"""Random operator command sequences against the real controller on the simulator.

Every hand-back choice from every phase, approvals (right and stale), pauses, resumes,
reviews and aborts in any order: no command raises anything but ``InvalidCommand`` (which
changes nothing), nothing moves without a current approval, and a pause always holds.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from core.control import machine as m
from core.robot import OperatingState
from core.sim.bench import trial_config
from core.sim.trial import SimTrial
from test_trial import SCENARIO, TruthPerception, ideal_arms

pytestmark = pytest.mark.slow


class ControllerMachine(RuleBasedStateMachine):
    def __init__(self) -> None:
        super().__init__()
        perc = TruthPerception()
        self.trial = SimTrial(SCENARIO, trial_config("stitch2"), 11, perc, arm_errors=ideal_arms(), corrections=None)
        perc.run = self.trial
        self.c = self.trial.controller
        self.dvrk = self.trial.sim.dvrk

    def _poses(self) -> np.ndarray:
        return np.stack([self.dvrk.true_T_world_tool(a) for a in ("g1", "g2")])

    def _submit(self, cmd: m.Command) -> None:
        before = self.c.state
        ok = type(cmd) in m.allowed(before)
        try:
            self.c.submit(cmd)
        except m.InvalidCommand:
            assert self.c.state == before, "a refused command changed the machine"
            return
        assert ok, f"{cmd} accepted outside allowed()"

    @rule(n=st.integers(1, 3))
    def step(self, n: int) -> None:
        for _ in range(n):
            moving_allowed = m.may_move(self.c.state) or self.c.state.phase in (m.Phase.IDLE, m.Phase.PLANNING)
            before = self._poses()
            self.c.step()
            if not moving_allowed:
                assert np.array_equal(before, self._poses()), f"motion in {self.c.state.phase}"

    @rule()
    def approve(self) -> None:
        s = self.c.state
        self._submit(m.Approve(s.suture_hash, "dr-a", s.suture))

    @rule(wrong=st.sampled_from(["suture", "hash"]))
    def stale_approve(self, wrong: str) -> None:
        s = self.c.state
        cmd = m.Approve(s.suture_hash, "dr-a", s.suture + 1) if wrong == "suture" else \
            m.Approve("0" * 64, "dr-a", s.suture)
        before = s
        with pytest.raises(m.InvalidCommand):
            self.c.submit(cmd)
        assert self.c.state == before

    @rule()
    def pause(self) -> None:
        self.c.request_pause("console")
        assert all(self.c.robot.arm(a).operating_state() is OperatingState.PAUSED for a in ("g1", "g2"))

    @rule()
    def pause_command(self) -> None:
        self._submit(m.Pause("console"))

    @rule()
    def resume(self) -> None:
        self._submit(m.Resume("dr-a"))

    @rule()
    def take_over(self) -> None:
        self._submit(m.TakeOver("dr-a"))

    @rule(choice=st.sampled_from(m.HANDBACK_CHOICES), error=st.sampled_from(["", "A", "T", "I", "M"]))
    def hand_back(self, choice: str, error: str) -> None:
        self._submit(m.HandBack("dr-a", error, "random", choice))

    @rule(decision=st.sampled_from([m.Remeasure, m.Accept]))
    def review(self, decision) -> None:
        self._submit(decision("dr-a"))

    @precondition(lambda self: self.c.state.suture > 1 or len(self.c.events) > 40)
    @rule()
    def abort(self) -> None:
        self._submit(m.Abort("dr-a"))

    @invariant()
    def consistent(self) -> None:
        s = self.c.state
        if s.phase in m.ACTIVE:
            assert m.may_move(s), f"{s.phase} without an approval of suture {s.suture}"
        assert 1 <= s.suture <= s.n_sutures
        st_ = self.c.status()
        assert st_.phase is s.phase
        if s.phase is m.Phase.PAUSED:
            assert all(a.operating_state == "PAUSED" for a in st_.robot.values())


ControllerMachine.TestCase.settings = settings(
    max_examples=8, stateful_step_count=25, deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
test_random_commands_on_the_real_controller = ControllerMachine.TestCase


def test_skip_means_skip_and_take_over_in_pre_insertion_then_skip_goes_on():
    """The issue's crash: take over during PRE_INSERTION, hand back "skip": the suture is not
    placed, counted as skipped, and the trial moves on to the next suture."""
    from core.metrics import table_row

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


@pytest.mark.parametrize("phase", [m.Phase.PRE_INSERTION, m.Phase.INSERTION, m.Phase.THREAD_SWEEP,
                                   m.Phase.EXTRACTION])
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
