"""Interventions are metrics, on the console over the real controller: a surgeon takes over
twice while the arms move and types the errors A and T at the hand-backs; ``GET /api/metrics``
counts both as corrections of the trial and puts them in the paper's rows (the autonomous row
ends at the A, "+1" at the T, "+2" has both as corrections). Slow: real perception."""

from __future__ import annotations

import time

import pytest

from tests.test_api import AUTH, wait_for
from tests.test_console_approvals import _awaiting, _console
from tests.test_console_real_run import approve_and_wait_for_motion

pytestmark = pytest.mark.slow


def _approve_and_take_over_moving(c, suture: int, typed: str, choice: str) -> None:
    """Approve suture ``suture``, take over once the arms move, hand back typed ``typed``."""
    approve_and_wait_for_motion(c, c.app.state.session.run, _awaiting(c, suture))
    r = c.post("/api/takeover", json={"operator": "dr-a"}, headers=AUTH)
    assert r.status_code == 200 and r.json()["phase"] == "TAKEN_OVER", r.text
    r = c.post("/api/handback", headers=AUTH, json={"operator": "dr-a", "error_type": typed,
                                                     "note": "by hand", "choice": choice})
    assert r.status_code == 200, r.text


def test_metrics_after_a_real_console_trial_with_take_overs_typed_a_and_t(tmp_path):
    with _console(tmp_path / "log.db") as c:
        _approve_and_take_over_moving(c, 1, "A", "retry")
        _approve_and_take_over_moving(c, 1, "T", "skip")  # suture 1 left: suture 2 awaits
        _awaiting(c, 2)
        r = c.post("/api/abort", json={"operator": "dr-a"}, headers=AUTH)  # the surgeon ends the trial
        assert r.status_code == 200, r.text
        end = time.monotonic() + 10
        while not any(e["kind"] == "trial_end" for e in c.get("/api/events").json()["events"]):
            assert time.monotonic() < end, "no trial_end"
            time.sleep(0.05)
        wait_for(c, lambda s: s["phase"] == "ABORTED")
        metrics = c.get("/api/metrics").json()
    this = metrics["this_run"]
    assert this["trials"] == 1 and this["corrections"] == 2 and this["skipped"] == 1 and this["avg_sutures"] == 0
    assert this["per_trial"][0]["corrections"] == 2
    rows = this["paper_rows"]
    auto, one, two = rows["autonomous"], rows["+1"], rows["+2"]
    assert auto["errors"] == {"A": 1, "T": 0, "I": 0, "M": 0, "total": 1} and auto["corrections"] == 0
    assert auto["errors_by"]["surgeon"]["A"] == 1 and auto["errors_by"]["automatic"]["A"] == 0
    assert one["errors"] == {"A": 0, "T": 1, "I": 0, "M": 0, "total": 1} and one["corrections"] == 1
    assert one["errors_by"]["surgeon"]["T"] == 1
    assert two["errors"]["total"] == 0 and two["corrections"] == 2
    # the trial ended: it is among all runs' trials, counted the same way
    assert metrics["all_runs"]["trials"] == 1 and metrics["all_runs"]["corrections"] == 2
    assert metrics["all_runs"]["paper_rows"]["+1"]["errors"]["T"] == 1
