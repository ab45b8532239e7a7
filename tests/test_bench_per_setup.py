"""`stitch bench trials --per-setup K --trials-per-setup N`: the ablation's order per setup."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from console.commands.bench_trials import format_per_setup, per_setup
from core.ablation import ablation_order
from test_metrics import trial

ROOT = Path(__file__).resolve().parents[1]
VALUES = {"sutures": 6.0, "distance_mm": 300.0, "radius_mm": 12.0, "lighting": 1.0}


def _rows(**avg):
    return {c: {"avg_sutures": v} for c, v in avg.items()}


def test_the_papers_order_holds_only_when_every_claim_does():
    ok = ablation_order(_rows(stitch2=6.0, **{"no-ekf": 5.0, "no-thread": 4.0}, stitch1=3.0),
                        {"stitch2": {"avg_sutures": [5.5, 6.0]}, "stitch1": {"avg_sutures": [2.0, 4.0]}})
    assert ok.holds and len(ok.checks) == 4 and not ok.missing
    # no-ekf above stitch2: the first claim fails, so does the whole
    bad = ablation_order(_rows(stitch2=5.0, **{"no-ekf": 5.5, "no-thread": 4.0}, stitch1=3.0),
                         {"stitch2": {"avg_sutures": [4.5, 5.5]}, "stitch1": {"avg_sutures": [2.0, 4.0]}})
    assert not bad.holds and [c.holds for c in bad.checks] == [False, True, True, True]
    # a tie is not an order; overlapping intervals fail the separation claim
    tie = ablation_order(_rows(stitch2=6.0, **{"no-ekf": 6.0, "no-thread": 4.0}, stitch1=3.0),
                         {"stitch2": {"avg_sutures": [3.5, 6.0]}, "stitch1": {"avg_sutures": [2.0, 4.0]}})
    assert [c.holds for c in tie.checks] == [False, True, True, False]
    # a method not run is missing: never a pass
    part = ablation_order(_rows(stitch2=6.0, stitch1=3.0))
    assert not part.holds and part.checks == () and len(part.missing) == 4
    assert part.to_dict()["orders_as_paper"] is False


def test_per_setup_checks_each_setup_from_its_own_trials():
    # setup 0: the paper's order; setup 1: stitch1 beats stitch2 (4 trials per method each)
    good = {"stitch2": [6, 6, 6, 6], "no-ekf": [5, 4, 5, 5], "no-thread": [3, 3, 4, 3], "stitch1": [2, 1, 2, 2]}
    flip = {"stitch2": [1, 2, 1, 1], "no-ekf": [3, 3, 3, 3], "no-thread": [2, 2, 2, 2], "stitch1": [5, 6, 5, 6]}
    logs = {c: [trial(n, n, None if n == 6 else "M") for n in good[c] + flip[c]] for c in good}
    setups = per_setup(logs, 4, {c: 0 for c in logs}, [VALUES] * 8)
    assert [s["setup"] for s in setups] == [0, 1]
    assert setups[0]["methods"]["stitch2"]["avg_sutures"] == 6.0
    assert setups[1]["methods"]["stitch1"]["avg_sutures"] == 5.5
    assert setups[0]["ablation"]["orders_as_paper"] is True
    second = setups[1]["ablation"]
    assert second["orders_as_paper"] is False
    assert {c["claim"]: c["holds"] for c in second["checks"]} == {
        "stitch2 > no-ekf": False, "no-ekf > stitch1": False, "stitch2 > no-thread": False,
        "stitch2 > stitch1 (95 % intervals apart)": False}
    lo, hi = setups[0]["methods"]["stitch2"]["intervals_95"]["avg_sutures"]
    assert lo == hi == 6.0
    text = format_per_setup(setups)
    assert "ORDERS AS THE PAPER" in text and "does not order as the paper" in text
    assert "1 of 2 setups order as the paper's" in text
    with pytest.raises(ValueError, match="whole number of setups"):
        per_setup(logs, 3, {c: 0 for c in logs}, [VALUES] * 8)


@pytest.mark.slow
def test_a_tiny_per_setup_run_reports_each_setup(tmp_path):
    """Two one-suture setups, one trial of stitch1 and stitch2 on each (real perception)."""
    out = tmp_path / "t.json"
    cmd = [sys.executable, "-m", "console.cli", "bench", "trials", "--per-setup", "2", "--trials-per-setup", "1",
           "--sutures", "1", "--configs", "stitch1,stitch2", "--seed", "900", "--json", str(out)]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "of 2 setups order as the paper's" in r.stdout
    d = json.loads(out.read_text())
    assert d["_meta"]["per_setup"] == 2 and d["_meta"]["trials_per_setup"] == 1 and d["_meta"]["trials"] == 2
    setups = d["_per_setup"]["setups"]
    assert len(setups) == 2 and all(set(s["methods"]) == {"stitch1", "stitch2"} for s in setups)
    # each setup's trials share its drawn setup; the two setups differ
    per_trial = d["_meta"]["per_trial"]
    assert setups[0]["values"] == {k: v for k, v in per_trial[0].items() if k != "seed"}
    assert per_trial[0]["distance_mm"] != per_trial[1]["distance_mm"]
    for s in setups:
        a = s["ablation"]
        # no-ekf and no-thread were not run: their claims are missing and the setup cannot pass
        assert a["orders_as_paper"] is False and "stitch2 > no-ekf" in a["missing"]
        (sep,) = a["checks"]
        m = s["methods"]
        assert sep["better_value"] == m["stitch2"]["intervals_95"]["avg_sutures"][0]
        assert sep["worse_value"] == m["stitch1"]["intervals_95"]["avg_sutures"][1]
    assert d["_per_setup"]["setups_ordered_as_paper"] == 0


def test_per_setup_options_are_checked(capsys):
    from console.cli import main

    base = ["bench", "trials", "--configs", "stitch2"]
    for extra, msg in ((["--per-setup", "2"], "go together"),
                       (["--per-setup", "0", "--trials-per-setup", "1"], ">= 1"),
                       (["--per-setup", "1", "--trials-per-setup", "1", "--scenario", "x.yaml"], "not with --scenario")):
        assert main(base + extra) == 2
        assert msg in capsys.readouterr().err
