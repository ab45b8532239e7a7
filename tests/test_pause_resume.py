"""A pause while already paused must not linger: Resume is never followed by a pause nobody
asked for (the panel's press + click, a second dashboard press, the viser thread's early hold)."""

from __future__ import annotations

import threading
import time

from tests.test_api import AUTH, approval, make_client, wait_for

MOVING = ("HANDOVER", "PRE_INSERTION", "INSERTION", "THREAD_SWEEP", "EXTRACTION")


def _pauses_after_last_resume(c) -> list[dict]:
    evs = c.get("/api/events?limit=10000").json()["events"]
    last = max(e["seq"] for e in evs if e["kind"] == "resume")
    return [e for e in evs if e["seq"] > last and e["kind"] == "pause"]


def _moving(c) -> None:
    from tests.console_fakes import FakeRun  # noqa: F401 - the run is the fake's

    s = wait_for(c, lambda s: s["phase"] == "AWAITING_APPROVAL")
    assert c.post("/api/approve", json=approval(s), headers=AUTH).status_code == 200
    wait_for(c, lambda s: s["phase"] in MOVING)


def test_second_pause_while_paused_does_not_fire_after_resume(tmp_path):
    from tests.console_fakes import FakeRun

    c, run = make_client(tmp_path, FakeRun(step_delay_s=0.01, ticks_per_subtask=100000))
    with c:
        _moving(c)
        for _ in range(3):
            assert c.post("/api/pause").status_code == 200
            wait_for(c, lambda s: s["paused"])
            assert c.post("/api/pause").status_code == 200  # again: the robot holds, logged
            assert c.get("/api/status").json()["paused"]
            r = c.post("/api/resume", json={"operator": "dr-a"}, headers=AUTH)
            assert r.status_code == 200, r.text
            time.sleep(0.5)
            assert not _pauses_after_last_resume(c)
            assert c.get("/api/status").json()["phase"] in MOVING


def test_viser_thread_pause_on_a_paused_run_does_not_fire_after_resume(tmp_path):
    from tests.console_fakes import FakeRun

    c, run = make_client(tmp_path, FakeRun(step_delay_s=0.01, ticks_per_subtask=100000))
    with c:
        _moving(c)
        session = c.app.state.session
        assert c.post("/api/pause").status_code == 200
        wait_for(c, lambda s: s["paused"])
        held = run.held
        # the panel's press and its click, on viser's threads, while the run is paused
        ts = [threading.Thread(target=session.pause_from_thread, args=("viser:1", True)) for _ in range(2)]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
        time.sleep(0.2)
        assert held and run.held  # the arms hold throughout
        assert c.post("/api/resume", json={"operator": "dr-a"}, headers=AUTH).status_code == 200
        time.sleep(0.5)
        assert not _pauses_after_last_resume(c)


def test_panel_press_and_click_are_one_pause_but_a_new_press_after_resume_is_not_dropped():
    from console.viewer import Viewer
    from tests.test_console_safety import _Client, _Hooks

    class Hooks(_Hooks):
        is_held = False

        def held(self):
            return self.is_held

    hooks, client = Hooks(), _Client()
    v = Viewer(hooks)
    v._on_connect(client)
    button = client.gui.handles["PAUSE (robot holds)"]
    button.holds[0](None)  # pointer down
    hooks.is_held = True
    button.clicks[0](None)  # its click on release
    button.holds[0](None)  # a repeat while still held down
    assert hooks.calls == [("pause", False)]
    hooks.is_held = False  # resumed: the next press, however soon, pauses again
    button.holds[0](None)
    assert hooks.calls == [("pause", False), ("pause", False)]
