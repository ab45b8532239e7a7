"""Doubt asks the surgeon, on the real controller and simulator: an estimate that is weak, or
whose 3-sigma tip uncertainty exceeds the grasp tolerance, stops in REVIEW with its reason;
re-measure, accept and take over each do what they say and are logged; a take-over from a
review is an intervention the metrics count. The scripted supervisor of the benchmark meets
the same gate."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from core.control import machine as m
from core.control.machine import Phase
from core.metrics import interventions, paper_rows, table_row
from core.needle.pose import Quality
from core.sim.bench import trial_config
from core.sim.trial import SimTrial
from perception_doubles import FaultyPerception
from test_trial import SCENARIO, ideal_arms


def _trial(perc: FaultyPerception, config: str = "stitch2", grasp_tol_m: float | None = None) -> SimTrial:
    cfg = trial_config(config)
    if grasp_tol_m is not None:
        cfg = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, grasp_tol_m=grasp_tol_m))
    trial = SimTrial(SCENARIO, cfg, 5, perc, arm_errors=ideal_arms(), corrections=None)
    perc.run = trial
    return trial


def _step_until(trial: SimTrial, *phases: Phase, n: int = 40) -> None:
    """The scripted surgeon approves; stop (before it answers) once the run is in ``phases``."""
    for _ in range(n):
        if trial.state.phase in phases:
            return
        trial.step()
    raise AssertionError(f"never reached {phases}: {trial.state}")


def _at_review(fault: str, n: int = 1, **kw) -> tuple[SimTrial, FaultyPerception]:
    """Suture 1's first ``n`` estimates (pre-insertion) carry ``fault``: the run in REVIEW."""
    perc = FaultyPerception()
    perc.arm(fault, n)  # type: ignore[arg-type]
    trial = _trial(perc, **kw)
    _step_until(trial, Phase.REVIEW)
    return trial, perc


def _poses(trial: SimTrial) -> np.ndarray:
    return np.stack([trial.sim.dvrk.true_T_world_tool(a) for a in ("g1", "g2")])


@pytest.mark.parametrize("fault,reason", [
    ("weak", "weak estimate (test: weak)"),
    ("sigma", "tip uncertainty 3.0 mm (3 sigma) exceeds the grasp tolerance 2.0 mm"),
])
def test_a_doubtful_estimate_stops_at_review_with_its_reason(fault, reason):
    trial, _ = _at_review(fault)
    c = trial.controller
    assert c.state.review_phase is Phase.PRE_INSERTION and c.state.suture == 1
    assert {m.Remeasure, m.Accept, m.TakeOver} <= m.allowed(c.state) and m.Approve not in m.allowed(c.state)
    rev = [e for e in c.events if e.kind == "review"]
    assert len(rev) == 1 and rev[0].data["reason"] == reason and rev[0].data["subtask"] == "PRE_INSERTION"
    if fault == "weak":
        assert rev[0].data["quality"] == Quality.WEAK.value and rev[0].data["confidence"] == pytest.approx(0.1)
    else:
        assert rev[0].data["tip_3sigma_mm"] == pytest.approx(3.0)
    assert not any(e.kind == "subtask" for e in c.events)  # no grasp driven by it
    held, t0 = _poses(trial), c.t_s
    assert c.step() == [] and c.step() == []  # it waits for the surgeon, the arms still
    assert c.t_s == t0 and np.array_equal(held, _poses(trial))


@pytest.mark.parametrize("sigma_mm,tol_mm,reviewed", [
    (0.6, 2.0, False),  # 3-sigma 1.8 mm: inside the default 2 mm
    (1.0, 2.0, True),  # 3.0 mm
    (1.0, 4.0, False),  # a wider tolerance, configured
    (0.6, 1.5, True),  # a tighter one
])
def test_the_gate_is_the_configured_grasp_tolerance(sigma_mm, tol_mm, reviewed):
    perc = FaultyPerception(sigma_m=sigma_mm / 1000.0)
    perc.arm("sigma")
    trial = _trial(perc, grasp_tol_m=tol_mm / 1000.0)
    _step_until(trial, Phase.REVIEW, Phase.INSERTION)
    assert (trial.state.phase is Phase.REVIEW) is reviewed
    assert any(e.kind == "review" for e in trial.events) is reviewed


def test_remeasure_reviews_again_while_in_doubt_then_goes_on():
    trial, perc = _at_review("weak", n=2)
    c = trial.controller
    calls = perc.calls
    c.submit(m.Remeasure("dr-a"))
    assert c.state.phase is Phase.PRE_INSERTION
    c.step()  # measured again: still weak
    assert perc.calls == calls + 1 and c.state.phase is Phase.REVIEW and c.reviews == 2
    c.submit(m.Remeasure("dr-a"))
    c.step()  # measured again: good, the pre-insertion runs
    assert perc.calls == calls + 2 and c.state.phase is Phase.INSERTION
    assert [e.data["decision"] for e in c.events if e.kind == "review_decision"] == ["remeasure", "remeasure"]
    assert sum(e.kind == "review" for e in c.events) == 2


@pytest.mark.parametrize("fault", ["weak", "sigma"])
def test_accept_goes_on_with_the_estimate_shown(fault):
    trial, perc = _at_review(fault)
    c = trial.controller
    shown, calls = c.needle_est, perc.calls
    c.submit(m.Accept("dr-a"))
    assert c.state.phase is Phase.PRE_INSERTION
    c.step()
    assert perc.calls == calls and c.needle_est is shown  # no new estimate: the one accepted
    assert c.state.phase is Phase.INSERTION
    dec = [e.data for e in c.events if e.kind == "review_decision"]
    assert [(d["decision"], d["operator"], d["subtask"]) for d in dec] == [("accept", "dr-a", "PRE_INSERTION")]


@pytest.mark.parametrize("typed", ["", "A"])
def test_a_take_over_from_review_is_counted_as_a_correction(typed):
    trial, _ = _at_review("weak")
    c = trial.controller
    c.submit(m.TakeOver("dr-a"))
    assert c.state.phase is Phase.TAKEN_OVER and c.state.failed_phase is Phase.PRE_INSERTION
    c.submit(m.HandBack("dr-a", typed, "needle re-seated", "retry"))
    evs = trial.run_to_end()
    assert c.state.phase is Phase.DONE
    ivs = [iv for _, iv in interventions(evs)]
    assert [(iv.subtask, iv.suture, iv.error_type, iv.typed_by, iv.corrected) for iv in ivs] == [
        ("PRE_INSERTION", 1, typed, "surgeon", True)]
    row = table_row([evs])
    assert row["corrections"] == 1 and row["reviews"] == 1 and row["avg_sutures"] == 2
    rows = paper_rows([evs], max_corrections=1)
    assert rows["autonomous"]["avg_sutures"] == 0 and rows["+1"]["avg_sutures"] == 2
    assert rows["autonomous"]["errors"]["total"] == (1 if typed else 0)


class DoubtfulUntilTakenOver(FaultyPerception):
    """Every estimate is weak until someone takes over (re-seats the needle)."""

    def needle(self, frames, config, rng, cancelled=lambda: False, held=None, more=None):
        if not any(e.kind == "takeover" for e in self.run.events):
            self.arm("weak")
        return super().needle(frames, config, rng, cancelled, held)


def test_the_scripted_supervisor_re_measures_then_takes_over_at_the_gate():
    """The benchmark's supervisor at a review that stays in doubt: it asks for new estimates,
    then takes over (from REVIEW), and that take-over is an intervention of the metrics.
    (How many re-measures, and what it does with no correction left, are its policy.)"""
    perc = DoubtfulUntilTakenOver()
    trial = _trial(perc, config="stitch2+1")
    evs = trial.run_to_end()
    assert evs[-1].kind == "trial_end"
    first = next(i for i, e in enumerate(evs) if e.kind == "takeover")
    before = evs[:first]
    assert any(e.kind == "review_decision" and e.data["decision"] == "remeasure" for e in before)
    assert sum(e.kind == "review" for e in before) >= 2  # re-measured, still in doubt
    assert not any(e.kind == "failure" for e in before)
    taken = next(e for e in evs[first:] if e.kind == "transition")
    assert (taken.data["from"], taken.data["to"]) == ("REVIEW", "TAKEN_OVER")
    assert evs[first].data["operator"] == "supervisor" and evs[first].data["phase"] == "PRE_INSERTION"
    ivs = dict(interventions(evs))
    assert first in ivs and ivs[first].subtask == "PRE_INSERTION" and ivs[first].corrected
    assert table_row([evs])["corrections"] >= 1
