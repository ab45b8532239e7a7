"""An approval names what it approves, on the console over the real controller
(``console.app.build_simulated_run``: perception, the simulated dVRK, real time): a view from
before a take-over, from the previous run (after a restart on the same log) or of the
previous suture is refused with 409 ``stale_view`` and changes nothing; the view shown now
approves. Slow: each console plans with the real perception."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from console.app import ConsoleConfig, create_app
from tests.test_api import AUTH, TOKEN, approval, wait_for

pytestmark = pytest.mark.slow


def _console(db: Path) -> TestClient:
    cfg = ConsoleConfig(db_path=db, token=TOKEN, viser_port=None, allow_hosts=("testserver",), speed=4.0,
                        presence_timeout_s=600.0)  # no operator client here: the watchdog has its own tests
    return TestClient(create_app(cfg))


def _awaiting(c: TestClient, suture: int = 1) -> dict:
    return wait_for(c, lambda s: s["phase"] == "AWAITING_APPROVAL" and s["suture"] == suture and bool(s["plan"]),
                    timeout=60)


def _approve(c: TestClient, view: dict, **override):
    return c.post("/api/approve", json=approval(view, operator="dr-a", **override), headers=AUTH)


def _take_over_and_hand_back(c: TestClient, choice: str) -> None:
    r = c.post("/api/takeover", json={"operator": "dr-a"}, headers=AUTH)
    assert r.status_code == 200 and r.json()["phase"] == "TAKEN_OVER", r.text
    r = c.post("/api/handback", headers=AUTH, json={"operator": "dr-a", "error_type": "I", "note": "test",
                                                     "choice": choice})
    assert r.status_code == 200, r.text


def _refused_as_stale(c: TestClient, view: dict, **override) -> None:
    """The approval of ``view`` is 409 stale_view and leaves the run as it was."""
    before = c.get("/api/status").json()
    approvals = _count(c, "approval")
    r = _approve(c, view, **override)
    assert r.status_code == 409 and r.json()["detail"]["error"] == "stale_view", r.text
    after = c.get("/api/status").json()
    assert (after["phase"], after["suture"], after["run_id"]) == (before["phase"], before["suture"], before["run_id"])
    assert _count(c, "approval") == approvals


def _count(c: TestClient, kind: str) -> int:
    return sum(r["kind"] == kind for r in c.get("/api/events").json()["events"])


def test_views_from_before_a_take_over_or_of_the_previous_suture_are_stale(tmp_path):
    with _console(tmp_path / "log.db") as c:
        first = _awaiting(c)
        assert _approve(c, first).status_code == 200
        _take_over_and_hand_back(c, "retry")
        again = _awaiting(c)
        # the same run, suture and plan: only the view is older than this approval wait
        assert (again["run_id"], again["plan"]["suture_hash"]) == (first["run_id"], first["plan"]["suture_hash"])
        _refused_as_stale(c, first)
        assert _approve(c, again).status_code == 200  # the view shown since the hand-back

        _take_over_and_hand_back(c, "skip")  # suture 1 not placed: suture 2 awaits its approval
        second = _awaiting(c, suture=2)
        assert second["plan"]["suture_hash"] != again["plan"]["suture_hash"]
        _refused_as_stale(c, again)  # suture 1's view approving suture 2
        r = _approve(c, second, suture=1, suture_hash=again["plan"]["suture_hash"])  # now, but of suture 1
        assert r.status_code == 409 and c.get("/api/status").json()["suture"] == 2, r.text
        r = _approve(c, second)
        assert r.status_code == 200 and r.json()["phase"] != "AWAITING_APPROVAL", r.text


def test_a_view_of_the_previous_run_is_stale_after_a_restart(tmp_path):
    db = tmp_path / "log.db"
    with _console(db) as c:
        old = _awaiting(c)
        assert _approve(c, old).status_code == 200
        wait_for(c, lambda s: s["phase"] != "AWAITING_APPROVAL")
    with _console(db) as c:  # the same log: the trial was interrupted
        s = c.get("/api/status").json()
        assert s["run_id"] != old["run_id"]
        assert s["paused"] and s["recovery"] is not None  # an interrupted trial: it comes back holding
        _refused_as_stale(c, old)
        wait_for(c, lambda s: "resume" in s["allowed"])
        r = c.post("/api/resume", json={"operator": "dr-a"}, headers=AUTH)
        assert r.status_code == 200, r.text
        new = _awaiting(c)
        _refused_as_stale(c, old)
        _refused_as_stale(c, new, run_id=old["run_id"])  # what is shown now, but named as the old run's
        r = _approve(c, new)
        assert r.status_code == 200, r.text


def test_refused_commands_change_nothing_on_the_real_controller(tmp_path):
    """Issue 11 on the real controller (the fake-run test covers every phase): waiting for
    an approval, taken over and paused, every command the machine does not accept there is
    409 before any effect: status (but its clocks), log and arms as before."""
    from core.control import machine as m
    from tests.test_api import _BODIES

    volatile = ("t_s", "seconds_without_operator", "operators", "last_seq", "robot", "live")

    def still(c):
        return {k: v for k, v in c.get("/api/status").json().items() if k not in volatile}

    def refuse_all_but_allowed(c) -> int:
        s = c.get("/api/status").json()
        allowed = set(s["allowed"])
        before, log_before = still(c), _count_all(c)
        run = c.app.state.session.run
        poses = run.world.sim.true_cp("g1").T.copy(), run.world.sim.true_cp("g2").T.copy()
        n = 0
        for cls in m.COMMANDS:
            if cls is m.Pause or cls.name in allowed:
                continue
            body = approval(s, operator="dr-a") if cls is m.Approve else _BODIES[cls.name]
            r = c.post(f"/api/{cls.name}", json=body, headers=AUTH)
            assert r.status_code == 409, (s["phase"], cls.name, r.text)
            n += 1
        assert still(c) == before and _count_all(c) == log_before, s["phase"]
        assert all((a == run.world.sim.true_cp(g).T).all() for a, g in zip(poses, ("g1", "g2")))
        return n

    with _console(tmp_path / "log.db") as c:
        view = _awaiting(c)
        checked = refuse_all_but_allowed(c)  # waiting for the approval
        assert _approve(c, view).status_code == 200
        r = c.post("/api/takeover", json={"operator": "dr-a"}, headers=AUTH)
        assert r.status_code == 200 and r.json()["phase"] == "TAKEN_OVER", r.text
        wait_for(c, lambda s: s["machine_phase"] == "TAKEN_OVER")
        checked += refuse_all_but_allowed(c)  # taken over
        r = c.post("/api/handback", headers=AUTH, json={"operator": "dr-a", "error_type": "A", "note": "t",
                                                         "choice": "retry"})
        assert r.status_code == 200, r.text
        view = _awaiting(c)
        assert _approve(c, view).status_code == 200
        assert c.post("/api/pause").status_code == 200
        wait_for(c, lambda s: s["machine_phase"] == "PAUSED")
        checked += refuse_all_but_allowed(c)  # paused
        assert checked >= 12


def _count_all(c: TestClient) -> int:
    return len(c.get("/api/events").json()["events"])
