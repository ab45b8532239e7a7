"""End-to-end trials on the simulator with a ground-truth perception double (tests only)."""

import dataclasses

import numpy as np
import pytest

from core.control import machine as m
from core.control.ports import NeedleReading
from core.metrics import table_row
from core.needle.pose import NeedlePose, Quality
from core.robot import OperatingState
from core.scenario import ErrorsConfig, Scenario, WoundConfig
from core.sim import kinematic_error as ke
from core.sim.bench import trial_config
from core.sim.trial import SimTrial
from core.sim.truth import needle_truth
from test_subtasks import make_plan

# The controller's mechanics on an exact world (the error sources have tests of their own).
SCENARIO = Scenario(wound=WoundConfig(sutures=2), errors=ErrorsConfig.off())


class TruthPerception:
    """Plan and needle from the simulator's truth plus noise: a stand-in for the pipeline."""

    def __init__(self, sigma_m: float = 0.0002, normal_bias_m: dict | None = None):
        self.run: SimTrial | None = None
        self.sigma = sigma_m
        self.bias = normal_bias_m or {}
        self.calls = 0

    def plan(self, frame, n, rng, cancelled=lambda: False):
        assert frame.left.dtype == np.uint8 and frame.left.ndim == 3  # it was handed an image
        return make_plan(self.run.sim.camera.rig.T_left_world, n)

    def n_frames(self, config):
        return 1

    def needle(self, frames, config, rng, cancelled=lambda: False, held=None, more=None):
        self.calls += 1
        assert frames[0].left.dtype == np.uint8
        # the world as the camera sees it now (a motion without a world event moves it too)
        t = needle_truth(self.run.sim.world.synced().needle, self.run.sim.camera.rig.T_left_world)
        e = lambda: rng.normal(0, self.sigma, 3)  # noqa: E731
        b = self.bias.get(self.run.state.phase.value, 0.0) * t.normal  # the whole circle shifted
        pose = NeedlePose(center=t.center + e() + b, normal=t.normal, radius_m=t.radius,
                          tip=t.tip + e() + b, swage=t.swage + e() + b, covariance=np.eye(13) * 1e-8,
                          n_measurements=10, confidence=1.0, quality=Quality.GOOD)
        return NeedleReading(pose, 10, 0.0)


def ideal_arms() -> dict:
    z = np.zeros(3)
    p = ke.KinematicErrorParams(z, z, np.zeros((1, 3)), np.zeros(1), np.zeros((1, 3)), z,
                                np.zeros((3, 3)), np.zeros((1, 3)), np.zeros(1), noise_sigma_m=0.0)
    return {"g1": p, "g2": p}


def step_paused_mid_motion(run, at_wait: int = 3) -> list:
    """``run.step()`` with the console's pause requested at the ``at_wait``-th wait for a
    motion (while the arms move); the step's events."""
    driver = run.robot.driver
    real_wait, calls = driver.wait_until, {"n": 0}

    def wait_until(done, timeout_s=None):
        calls["n"] += 1
        if calls["n"] == at_wait:
            run.request_pause("console")
        return real_wait(done, timeout_s)

    driver.wait_until = wait_until
    try:
        return run.step()
    finally:
        driver.wait_until = real_wait


def new_run(config="stitch2", seed=0, perception=None, scenario=SCENARIO) -> SimTrial:
    perc = perception or TruthPerception()
    run = SimTrial(scenario, trial_config(config), seed, perc, arm_errors=ideal_arms(), corrections=None)
    perc.run = run
    return run


@pytest.mark.slow
def test_short_trial_end_to_end_and_same_seed_same_events():
    a = new_run(seed=4).run_to_end()
    kinds = [e.kind for e in a]
    assert kinds[0] == "trial_start" and kinds[-1] == "trial_end"
    assert kinds.count("approval") == 2 and kinds.count("suture_done") == 2
    assert a[-1].data["sutures"] == 2
    row = table_row([a])
    assert row["avg_sutures"] == 2 and row["single_suture_success_rate"] == 100.0
    assert row["errors"]["total"] == 0 and row["needle_estimate_success_rate"] == 100.0
    # Per suture: pre-insertion and extraction (+ handover from suture 2, measured again once
    # g2 aligned it) estimates; the insertion carries the pre-insertion estimate along g1's motion.
    assert kinds.count("needle_estimate") == 2 + 4
    assert [e.data["decision"] for e in a if e.kind == "handover_check"] == [
        "the views agree: g1's grasp planned from the aligned view"]
    # Every motion happened inside an approved subtask: times between approval and done.
    b = new_run(seed=4).run_to_end()
    assert [e.to_dict() for e in a] == [e.to_dict() for e in b]


def test_no_motion_without_approval():
    trial = new_run()
    run, sim = trial.controller, trial.sim.dvrk  # the controller alone: nobody approves
    run.step(), run.step(), run.step()  # start, plan
    assert run.state.phase is m.Phase.AWAITING_APPROVAL
    before = {n: sim.true_T_world_tool(n) for n in ("g1", "g2")}
    t0 = run.t_s
    for _ in range(5):
        assert run.step() == []
    assert run.t_s == t0
    assert all(np.array_equal(before[n], sim.true_T_world_tool(n)) for n in before)
    with pytest.raises(m.InvalidCommand):
        run.submit(m.Approve("not-the-plan", "ann", 1))
    assert run.state.phase is m.Phase.AWAITING_APPROVAL
    evs = run.submit(m.Approve(run.state.suture_hash, "ann", 1))
    assert evs[0].kind == "approval" and run.state.phase is m.Phase.PRE_INSERTION


def test_pause_during_motion_holds_and_resume_finishes_the_subtask():
    trial = new_run()
    while trial.state.phase is not m.Phase.INSERTION:
        trial.step()
    run, sim, world = trial.controller, trial.sim.dvrk, trial.sim.world
    holder_before = world.state.holder
    evs = step_paused_mid_motion(run)  # the console's pause arrives mid-insertion
    assert run.state.phase is m.Phase.PAUSED and run.state.interrupted is m.Phase.INSERTION
    assert [e.kind for e in evs][-2:] == ["pause", "transition"]
    assert all(run.robot.arm(n).operating_state() is OperatingState.PAUSED for n in ("g1", "g2"))
    assert world.state.holder == holder_before and world.state.bite is None  # nothing half-applied
    still = {n: sim.true_T_world_tool(n) for n in ("g1", "g2")}
    sim.step(0.5)
    assert all(np.allclose(still[n], sim.true_T_world_tool(n)) for n in still)
    assert run.step() == []  # waiting for a person
    with pytest.raises(m.InvalidCommand):
        run.submit(m.Pause("console"))
    run.submit(m.Resume("ann"))
    assert run.state.phase is m.Phase.INSERTION
    run.step()
    assert run.state.phase is m.Phase.THREAD_SWEEP and world.state.holder == "tissue"


def test_missed_grasp_ends_the_trial_or_is_corrected_by_the_supervisor():
    bias = {"EXTRACTION": 0.005}  # the needle estimated 5 mm off its plane: g2 closes beside it
    plain = new_run("stitch2", perception=TruthPerception(normal_bias_m=bias)).run_to_end()
    failures = [e for e in plain if e.kind == "failure"]
    assert len(failures) == 1 and failures[0].data["error_type"] == "M"
    assert plain[-1].data["sutures"] == 0 and table_row([plain])["errors"]["M"] == 1
    helped = new_run("stitch2+2", perception=TruthPerception(normal_bias_m=bias)).run_to_end()
    kinds = [e.kind for e in helped]
    assert kinds.count("takeover") == 2 and kinds.count("handback") == 2
    row = table_row([helped])
    assert row["avg_sutures"] == 2 and row["errors"]["total"] == 0 and row["closure_rate"] == 100.0


def test_status_snapshot_is_frozen_and_complete():
    run = new_run().controller
    run.step(), run.step()
    s = run.status()
    assert s.phase is m.Phase.AWAITING_APPROVAL and s.plan_hash == run.plan.plan_hash
    assert s.world.needle_points_world.shape == (64, 3) and s.robot["g1"].operating_state == "ENABLED"
    assert s.left_image is not None and s.left_image.dtype == np.uint8  # the frame the plan used
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.phase = m.Phase.DONE


@pytest.mark.slow
def test_family_run_with_forks_equals_separate_runs():
    from core.sim.bench import run_family

    bias = {"EXTRACTION": 0.005}

    def make(cfg):
        perc = TruthPerception(normal_bias_m=bias)
        perc.copy_with_run = True
        run = SimTrial(SCENARIO, cfg, 7, perc, arm_errors=ideal_arms(), corrections=None)
        perc.run = run
        return run

    names = ["stitch2", "stitch2+1", "stitch2+2"]
    fam = run_family([trial_config(n) for n in names], make)
    for n in names:
        alone = make(trial_config(n)).run_to_end()
        assert [e.to_dict() for e in fam[n]] == [e.to_dict() for e in alone], n
    assert fam["stitch2"][-1].data["sutures"] == 0 and fam["stitch2+2"][-1].data["sutures"] == 2


def test_bench_table_and_histogram_render():
    from console.commands.bench_trials import JSON_KEYS, draw_histogram, format_table
    from core.metrics import PAPER_TABLE

    rows = {"stitch2": table_row([new_run().run_to_end()])}
    text = format_table(rows, PAPER_TABLE)
    assert "stitch2" in text and "4.87" in text  # ours beside the paper's
    assert set(JSON_KEYS) <= set(rows["stitch2"])
    img = draw_histogram(rows, 2)
    assert img.shape == (520, 1000, 3) and img.dtype == np.uint8 and (img < 255).any()


def test_a_stitch_left_open_is_retensioned_by_the_supervisor_or_ends_the_trial_without_a_correction():
    bias = {"PRE_INSERTION": 0.010}  # the needle put 10 mm (> spacing / 4) along the wound
    plain = new_run("stitch2", perception=TruthPerception(normal_bias_m=bias)).run_to_end()
    # no correction left: the supervisor's take-over (an intervention) ends the trial there
    # an open stitch is the paper's T error (the thread improperly cinched over the wound)
    assert [(e.data["choice"], e.data["error_type"]) for e in plain if e.kind == "handback"] == [("end", "T")]
    row = table_row([plain])
    assert row["avg_sutures"] == 0 and row["closure_rate"] == 0.0
    assert row["errors"]["T"] == 1 and row["errors"]["total"] == 1 and row["single_suture_success_rate"] == 0.0
    assert row["per_trial"][0]["interventions"] == [
        {"error_type": "T", "typed_by": "surgeon", "subtask": "EXTRACTION", "suture": 1, "corrected": False}]
    helped = new_run("stitch2+2", perception=TruthPerception(normal_bias_m=bias)).run_to_end()
    # suture 1 is re-tensioned; from suture 2 on the biased pre-insertion view disagrees with
    # the handover's estimate carried along g1, which is used instead: those stitches close
    assert [e.data["note"] for e in helped if e.kind == "handback"] == ["stitch re-tensioned to close the gap"]
    checks = [e.data for e in helped if e.kind == "handover_check" and e.data.get("subtask") == "PRE_INSERTION"]
    assert checks and all(c["gap_mm"] > 5.0 and "that estimate is used" in c["decision"] for c in checks)
    row = table_row([helped])
    assert row["closure_rate"] == 100.0 and row["corrections_by"]["surgeon"]["T"] == 1


class WeakAtFirst(TruthPerception):
    """The stand-in perception, whose first ``n`` estimates are weak (the doubt gate asks)."""

    def __init__(self, n: int, **kw):
        super().__init__(**kw)
        self.weak_left = n

    def needle(self, frames, config, rng, cancelled=lambda: False, held=None, more=None):
        reading = super().needle(frames, config, rng, cancelled, held)
        if self.weak_left <= 0:
            return reading
        self.weak_left -= 1
        return dataclasses.replace(reading, result=dataclasses.replace(reading.result, quality=Quality.WEAK,
                                                                     note="test: weak"))


@pytest.mark.slow
def test_the_autonomous_and_plus_k_rows_of_one_log_equal_the_separate_runs_rows():
    """The supervisor's policy does not depend on its budget, so the largest-k run's log gives
    the smaller-k runs' own rows: a doubtful estimate (re-measured twice, then taken over), a
    stitch left open (re-tensioned) and a missed grasp (a failure), one per seed."""
    from core.metrics import paper_rows

    perceptions = {0: lambda: WeakAtFirst(3), 1: lambda: TruthPerception(normal_bias_m={"PRE_INSERTION": 0.010}),
                   2: lambda: TruthPerception(normal_bias_m={"EXTRACTION": 0.005})}
    logs = {k: [new_run(f"stitch2{'+' + str(k) if k else ''}", seed=s, perception=p()).run_to_end()
                for s, p in perceptions.items()] for k in (0, 1, 2)}
    rows = paper_rows(logs[2])
    assert rows["autonomous"] == table_row(logs[0], corrections=0)
    assert rows["+1"] == table_row(logs[1], corrections=1)
    assert rows["+2"] == table_row(logs[2], corrections=2)
    assert rows["autonomous"]["avg_sutures"] < rows["+1"]["avg_sutures"] <= rows["+2"]["avg_sutures"]
    assert rows["autonomous"]["errors"]["M"] == 1 and rows["autonomous"]["corrections"] == 0
    # the doubtful estimate: two re-measures, then the take-over; the supervisor never accepts
    first = table_row(logs[0][:1], corrections=0)
    assert first["review_decisions"] == {"remeasure": 2, "accept": 0, "takeover": 1}
    assert first["avg_sutures"] == 0 and first["errors"]["total"] == 0
    assert table_row(logs[1][:1], corrections=1)["corrections_by"]["surgeon"]["none"] == 1


def test_a_continued_run_marks_where_it_begins_for_the_metrics():
    from core.control.controller import Controller

    c = new_run().controller
    run = Controller(c.robot, c.camera, c.perception, c.world, n_sutures=2, rng=np.random.default_rng(0),
                     trial={"config": "stitch2", "seed": 0}, start_suture=2, continued=True)
    first = run.step()[0]
    assert first.kind == "trial_continue" and first.data["suture"] == 2 and first.data["config"] == "stitch2"
    assert not any(e.kind == "trial_start" for e in run.events)


@pytest.mark.parametrize("config", ["stitch1", "stitch2"])
def test_a_failed_alignment_check_is_an_A_error_whatever_the_method(config):
    """The needle inserted 35 degrees off the wall's tilt (beyond the physics' 30 degree
    tolerance): the world types it A (needle alignment) from what it measured, with or without
    the method's handover alignment (STITCH 1.0's ``align`` off)."""
    import dataclasses
    import math

    from core.control.subtasks import SubtaskParams

    params = dataclasses.replace(SubtaskParams(), insert_tilt_rad=math.radians(55.0))
    perc = TruthPerception()
    trial = SimTrial(SCENARIO, trial_config(config), 0, perc, arm_errors=ideal_arms(), corrections=None,
                     params=params)
    perc.run = trial
    assert trial.controller.config.align is (config == "stitch2")
    evs = trial.run_to_end()
    fail = next(e for e in evs if e.kind == "failure")
    assert fail.data["subtask"] == "INSERTION" and fail.data["error_type"] == "A", fail.data
    assert fail.data["detail"] == "insertion: needle tilt wrong for the wall"


class _WantsMore(TruthPerception):
    """The truth, after asking the controller's camera for ``extra`` more pairs per estimate
    (as the pipeline does when its filter's updates fail the gate)."""

    def __init__(self, extra: int) -> None:
        super().__init__()
        self.extra, self.got = extra, []

    def needle(self, frames, config, rng, cancelled=lambda: False, held=None, more=None):
        reading = super().needle(frames, config, rng, cancelled, held)
        fresh = more(self.extra)
        assert all(f.left.dtype == np.uint8 for f in fresh)
        self.got.append(len(fresh))
        return dataclasses.replace(reading, n_frames=len(frames) + len(fresh))


def test_an_estimate_that_wants_more_pairs_gets_them_from_the_camera_and_they_are_counted():
    from core.sim.trial import PERCEPTION_S_PER_FRAME

    perception = _WantsMore(extra=4)
    run = new_run(seed=4, perception=perception)
    events = run.run_to_end()
    estimates = [e.data for e in events if e.kind == "needle_estimate"]
    assert estimates and perception.got == [4] * len(estimates)
    assert all(d["n_measurements"] == 5 for d in estimates)  # its 1 pair and the 4 more
    assert all(d["compute_s"] == pytest.approx(5 * PERCEPTION_S_PER_FRAME) for d in estimates)
