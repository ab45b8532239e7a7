"""Table I sweeps: Ray gives the local pool's results; a killed sweep resumes to the same JSON."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from console.trial_sweep import Job, JobResult, run_sweep, sweep_header
from core.events import Event
from core.metrics import table_row
from core.scenario import Scenario, WoundConfig, scenario_to_dict
from core.sim.streams import DEVELOPMENT
from core.sim.trial_scenarios import TrialRanges, draw_trial_scenario

ROOT = Path(__file__).resolve().parents[1]


def _jobs(n: int) -> list[Job]:
    """n one-suture trials of stitch2 on drawn setups (short: a whole trial in seconds)."""
    out = []
    for s in DEVELOPMENT.seeds(500, n):
        sc = draw_trial_scenario(Scenario(wound=WoundConfig(sutures=1)), TrialRanges(sutures=(1, 1)), s)
        out.append(Job(("stitch2",), s, json.loads(json.dumps(scenario_to_dict(sc)))))
    return out


def _rows(results: dict[str, JobResult]) -> dict:
    trials = [[Event.from_dict(d) for d in results[k].events["stitch2"]] for k in sorted(results)]
    row = table_row(trials)
    row.pop("per_trial")
    return row


@pytest.mark.slow
def test_ray_local_gives_the_process_pools_results(tmp_path):
    import ray  # noqa: F401 - installed by .ci/setup (the [cluster] extra): this test never skips
    jobs = _jobs(4)
    header = sweep_header(test="ray")
    pool = run_sweep(jobs, weights=None, workers=2, partial=tmp_path / "pool.jsonl", header=header)
    ray = run_sweep(jobs, weights=None, workers=2, partial=tmp_path / "ray.jsonl", header=header, ray_address=None)
    assert sorted(pool) == sorted(ray) == sorted(j.key for j in jobs)
    for k in pool:
        assert pool[k].events == ray[k].events  # every event of every trial
    assert _rows(pool) == _rows(ray)
    assert len((tmp_path / "ray.jsonl").read_text().splitlines()) == 1 + len(jobs)  # header + one per job


def _bench(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "console.cli", "bench", "trials", "--trials", "3", "--configs", "stitch2",
            "--seed", "700", "--json", str(out), *extra]


@pytest.mark.slow
def test_a_killed_sweep_resumed_gives_the_uninterrupted_json(tmp_path):
    scen = tmp_path / "one.yaml"
    scen.write_text("wound:\n  sutures: 1\n")
    whole = tmp_path / "whole.json"
    subprocess.run(_bench(whole, "--scenario", str(scen)), cwd=ROOT, check=True, capture_output=True)

    cut = tmp_path / "cut.json"
    partial = cut.with_suffix(".partial.jsonl")
    proc = subprocess.Popen(_bench(cut, "--scenario", str(scen)), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:  # kill it once the first family is written
            if partial.exists() and len(partial.read_text().splitlines()) >= 2:
                break
            assert proc.poll() is None, "the sweep ended before it could be killed"
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    lines = partial.read_text().splitlines()
    assert 2 <= len(lines) < 4 and not cut.exists()  # it kept what it had, and had not finished
    done = subprocess.run(_bench(cut, "--scenario", str(scen), "--resume"), cwd=ROOT, check=True,
                          capture_output=True, text=True)
    assert "trials" in done.stdout
    a, b = json.loads(whole.read_text()), json.loads(cut.read_text())
    a["_meta"].pop("timing"), b["_meta"].pop("timing")  # wall times differ run to run
    assert a == b
    # a partial file from another sweep is refused, not mixed in
    other = subprocess.run(_bench(cut, "--scenario", str(scen), "--resume", "--seed", "701"), cwd=ROOT,
                           capture_output=True, text=True)
    assert other.returncode == 2 and "another sweep" in other.stderr


def test_a_run_reports_its_wall_and_cpu_time_per_simulated_second():
    from console.commands.bench_trials import format_timing, run_timing
    from console.trial_sweep import init_worker, run_job

    job = _jobs(1)[0]
    init_worker(None)
    r = run_job(job)
    assert r.wall_s > 0 and r.cpu_s is not None and r.cpu_s > 0 and r.sim_s > 0
    old = JobResult.from_line({k: v for k, v in json.loads(r.to_line()).items() if k != "cpu_s"})
    assert old.cpu_s is None  # a partial file from before CPU time was kept still reads
    events = {("stitch2", r.seed): r.events["stitch2"]}
    t = run_timing([r], events)
    (row,) = t["per_run"]
    assert row["wall_per_simulated_s"] == pytest.approx(r.wall_s / r.sim_s)
    assert row["cpu_per_simulated_s"] == pytest.approx(r.cpu_s / r.sim_s) == t["cpu_per_simulated_s"]
    assert row["sutures"] == {"stitch2": sum(e["kind"] == "suture_done" for e in r.events["stitch2"])}
    text = format_timing(t)
    assert "per simulated second" in text and r.key in text
    t_old = run_timing([old], events)
    assert t_old["cpu_s_total"] is None and t_old["cpu_per_simulated_s"] is None
    assert "-" in format_timing(t_old).splitlines()[-1]


@pytest.mark.slow
def test_bench_rows_of_a_method_come_from_one_log_with_the_grasp_tolerance_given(tmp_path):
    """``--grasp-tol-mm 0.1``: every estimate is doubtful, so the supervisor re-measures twice
    and takes over; stitch2's row is the autonomous row of stitch2+1's log, as its own runs'."""
    from console.cli import main

    scen = tmp_path / "one.yaml"
    scen.write_text("wound:\n  sutures: 1\n")
    out, evs = tmp_path / "t.json", tmp_path / "ev.jsonl"
    assert main(["bench", "trials", "--trials", "1", "--configs", "stitch2,stitch2+1", "--seed", "700",
                 "--scenario", str(scen), "--grasp-tol-mm", "0.1", "--json", str(out), "--events", str(evs)]) == 0
    d = json.loads(out.read_text())
    assert d["_meta"]["grasp_tol_m"] == pytest.approx(1e-4)
    reviews = [json.loads(ln) for ln in evs.read_text().splitlines() if '"review"' in ln]
    assert reviews and all("grasp tolerance 0.1 mm" in r["data"]["reason"] for r in reviews if r["kind"] == "review")
    auto, plus1 = d["stitch2"], d["stitch2+1"]
    assert auto["log"] == plus1["log"] == "stitch2+1" and auto["same_as_own_runs"] and plus1["same_as_own_runs"]
    assert auto["review_decisions"] == {"remeasure": 2, "accept": 0, "takeover": 1}
    assert plus1["corrections"] == 1 and plus1["corrections_by"]["surgeon"]["none"] == 1
    for k in ("errors_by", "per_trial", "corrections_by", "paper_rows"):
        assert k in auto
    assert list(auto["paper_rows"]) == ["autonomous", "+1"]
    assert auto["paper_rows"]["autonomous"]["avg_sutures"] == auto["avg_sutures"]
    assert auto["paper_rows"]["+1"] == plus1["paper_rows"]["+1"]
    assert [iv["corrected"] for iv in plus1["per_trial"][0]["interventions"]] == [True, False]


@pytest.mark.parametrize("bad", ["0", "-1", "nan", "inf", "two"])
def test_grasp_tolerance_must_be_a_positive_finite_number(bad, capsys):
    from console.cli import main

    for cmd in (["bench", "trials"], ["demo"]):
        with pytest.raises(SystemExit) as exc:
            main(cmd + ["--grasp-tol-mm", bad])
        assert exc.value.code == 2 and "--grasp-tol-mm" in capsys.readouterr().err
