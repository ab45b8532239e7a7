"""The console's safety behaviours, each tested: approval gate, pause, watchdog, viser roles."""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager

import pytest

from console.store import EventStore
from core.control import machine as m
from tests.console_fakes import FakeRun
from tests.test_api import AUTH, TOKEN, approval, make_client, wait_for

MOVING = ("PRE_INSERTION", "INSERTION", "THREAD_SWEEP", "EXTRACTION", "HANDOVER")


@contextmanager
def started(tmp_path, **kw):
    run = kw.pop("run", None) or FakeRun(step_delay_s=0.01, ticks_per_subtask=kw.pop("ticks", 3))
    c, run = make_client(tmp_path, run, **kw)
    with c:
        yield c, run


def approve(c):
    s = wait_for(c, lambda s: s["phase"] == "AWAITING_APPROVAL")
    r = c.post("/api/approve", json=approval(s, operator="dr-a"), headers=AUTH)
    assert r.status_code == 200, r.text
    return r


def test_no_motion_without_an_approval_of_that_plan(tmp_path):
    with started(tmp_path, ticks=4) as (c, run):
        wait_for(c, lambda s: s["phase"] == "AWAITING_APPROVAL")
        time.sleep(0.3)
        assert run.motions == []
        s = c.get("/api/status").json()
        r = c.post("/api/approve", json=approval(s, suture_hash="cd" * 32), headers=AUTH)
        assert r.status_code == 409 and r.json()["detail"]["error"] == "plan_changed"
        time.sleep(0.2)
        assert run.motions == []
        approve(c)
        # suture 1 runs, then suture 2 waits for its own approval: no motion meanwhile
        wait_for(c, lambda s: s["phase"] == "AWAITING_APPROVAL" and s["suture"] == 2)
        n = len(run.motions)
        assert n > 0 and all(ok for _, ok in run.motions)
        time.sleep(0.3)
        assert len(run.motions) == n
        # the executed plan is the one shown: the approval carries the shown suture's hash
        apps = [r for r in c.get("/api/events").json()["events"] if r["kind"] == "approval"]
        assert [(a["data"]["suture_hash"], a["data"]["suture"]) for a in apps] == [(run.hash_for(1), 1)]


def test_approval_is_committed_before_the_motion_it_allows(tmp_path):
    run = FakeRun(step_delay_s=0.01)
    seen: list[bool] = []

    def check(state):
        store = EventStore(tmp_path / "log.db")  # a separate reader: only committed rows
        ok = any(r.kind == "console.approval" and r.data["suture_hash"] == state.suture_hash
                 and r.data["suture"] == state.suture for r in store.records())
        store.close()
        seen.append(ok)

    run.on_move = check
    with started(tmp_path, run=run) as (c, _):
        approve(c)
        wait_for(c, lambda s: s["suture"] == 2)
    assert seen and all(seen)


def test_handback_needs_a_new_approval(tmp_path):
    with started(tmp_path, ticks=1000) as (c, run):
        approve(c)
        wait_for(c, lambda s: s["phase"] in MOVING)
        assert c.post("/api/takeover", headers=AUTH).status_code == 200
        c.post("/api/handback", json={"error_type": "I", "choice": "retry"}, headers=AUTH)
        wait_for(c, lambda s: s["phase"] == "AWAITING_APPROVAL")
        n = len(run.motions)
        time.sleep(0.3)
        assert len(run.motions) == n


def test_pause_holds_at_once_and_nothing_moves_after(tmp_path):
    with started(tmp_path, ticks=1000) as (c, run):
        approve(c)
        for _ in range(5):
            wait_for(c, lambda s: s["phase"] in MOVING)
            time.sleep(0.05)
            r = c.post("/api/pause", json={"source": "test"})
            t_ack = time.monotonic()
            assert r.status_code == 200 and r.json()["held"]
            assert r.json()["hold_ms"] < 100.0  # the end-to-end budget; `stitch bench console` times it
            wait_for(c, lambda s: s["phase"] == "PAUSED")
            time.sleep(0.2)
            assert run.moved_since(t_ack) == 0
            assert c.post("/api/resume", headers=AUTH).status_code == 200


def test_watchdog_holds_without_operator_and_reconnect_never_resumes(tmp_path):
    with started(tmp_path, ticks=100000, presence_timeout_s=1.0) as (c, run):
        with c.websocket_connect("/api/ws") as ws:
            ws.send_json({"type": "auth", "token": TOKEN})
            approve(c)
            for _ in range(8):  # an operator is present: the run moves
                ws.send_json({"type": "heartbeat"})
                time.sleep(0.2)
            assert c.get("/api/status").json()["phase"] in MOVING
        t_gone = time.monotonic()
        s = wait_for(c, lambda s: s["phase"] == "PAUSED", timeout=3.0)
        held_after = time.monotonic() - t_gone
        assert 0.9 <= held_after <= 3.0, held_after
        assert s["hold_reason"] == "watchdog"
        t_held = time.monotonic()
        with c.websocket_connect("/api/ws") as ws:  # reconnecting does not resume
            ws.send_json({"type": "auth", "token": TOKEN})
            for _ in range(6):
                ws.send_json({"type": "heartbeat"})
                time.sleep(0.2)
            assert c.get("/api/status").json()["phase"] == "PAUSED"
            assert run.moved_since(t_held + 0.05) == 0
            # resuming after a watchdog hold leads to a fresh approval, not to motion
            assert c.post("/api/resume", headers=AUTH).status_code == 200
            s = wait_for(c, lambda s: s["phase"] == "AWAITING_APPROVAL")
            time.sleep(0.2)
            assert run.moved_since(t_held + 0.05) == 0
        kinds = [r["kind"] for r in c.get("/api/events").json()["events"]]
        assert "console.watchdog" in kinds


def test_a_frozen_dashboard_counts_as_gone(tmp_path):
    with started(tmp_path, ticks=100000, presence_timeout_s=0.5) as (c, run):
        with c.websocket_connect("/api/ws") as ws:
            ws.send_json({"type": "auth", "token": TOKEN})  # then no heartbeats
            approve(c)
            s = wait_for(c, lambda s: s["phase"] == "PAUSED", timeout=3.0)
            assert s["hold_reason"] == "watchdog"


# --- the viser panel: every click re-checked against the client's role ---------------------


class _Handle:
    def __init__(self, value=None):
        self.value, self.content, self.clicks, self.updates = value, "", [], []

    def on_click(self, f):
        self.clicks.append(f)
        return f

    def on_update(self, f):
        self.updates.append(f)
        return f

    def on_hold(self, f, callback_hz=10.0):
        self.holds = [*getattr(self, "holds", []), f]
        return f


class _Gui:
    def __init__(self):
        self.handles: dict[str, _Handle] = {}

    def _add(self, label, value=None):
        h = _Handle(value)
        self.handles[label] = h
        return h

    def add_markdown(self, content):
        return self._add(f"md{len(self.handles)}")

    def add_html(self, content):
        return self._add(f"html{len(self.handles)}")

    def add_button(self, label, **_):
        return self._add(label)

    def add_text(self, label, initial, **_):
        return self._add(label, initial)

    def add_dropdown(self, label, options, initial_value=None, **_):
        return self._add(label, initial_value)

    @contextmanager
    def add_folder(self, _label):
        yield


class _Client:
    client_id = 7

    def __init__(self):
        self.gui, self.notes = _Gui(), []

    def add_notification(self, title, body, **_):
        self.notes.append((title, body))


class _Hooks:
    def __init__(self):
        self.calls: list[tuple] = []

    def check_token(self, token):
        return token == TOKEN

    def pause_now(self, source, authenticated):
        self.calls.append(("pause", authenticated))

    def submit(self, cmd):
        import concurrent.futures

        self.calls.append(cmd)
        f = concurrent.futures.Future()
        f.set_result({"ok": True})
        return f

    def open_presence(self):
        from console.session import Presence

        return Presence().open_client("viser", sticky=True)

    allowed = frozenset(c.name for c in m.COMMANDS)  # the fake run accepts every command
    n_sutures = 2

    def panel_status(self):
        from console.viewer import PanelStatus

        return PanelStatus("status", self.allowed, self.n_sutures)

    def approval(self, operator, suture_hash, suture):
        from console.session import SeenApproval

        return SeenApproval(m.Approve(suture_hash, operator, suture), "run", 5)

    def held(self):
        return False


def _click(client, label):
    for f in client.gui.handles[label].clicks:
        f(None)


def test_viser_clicks_without_the_token_only_pause():
    from console.viewer import Viewer

    hooks, client = _Hooks(), _Client()
    v = Viewer(hooks)
    v.shown_suture = ("ab" * 32, 1)  # as if the 3D view had drawn suture 1 of that plan
    v._on_connect(client)
    for label in ("Approve plan", "Resume", "Take over", "Abort trial", "Hand back"):
        _click(client, label)  # fires even if the button were shown disabled
    assert hooks.calls == []
    _click(client, "PAUSE (robot holds)")
    assert hooks.calls == [("pause", False)]
    token = client.gui.handles["Operator token"]
    token.value = "wrong"
    for f in token.updates:
        f(None)
    _click(client, "Approve plan")
    assert len(hooks.calls) == 1
    token.value = TOKEN
    for f in token.updates:
        f(None)
    _click(client, "Approve plan")
    assert hooks.calls[-1].approve == m.Approve("ab" * 32, "viser:7", 1)
    choice = client.gui.handles["Then"]
    choice.value = "skip"
    _click(client, "Hand back")  # what failed is still unchosen: nothing is sent
    assert not isinstance(hooks.calls[-1], m.HandBack)
    client.gui.handles["Error type"].value = "A"
    _click(client, "Hand back")
    assert hooks.calls[-1] == m.HandBack("viser:7", "A", "", "skip")
    _click(client, "PAUSE (robot holds)")
    assert hooks.calls[-1] == ("pause", True)
    v._on_disconnect(client)


def _type_token(client, text):
    token = client.gui.handles["Operator token"]
    token.value = text
    for f in token.updates:
        f(None)


def _buttons(client):
    labels = ("Approve plan", "Re-measure", "Accept estimate", "Resume", "Take over", "Abort trial", "Hand back")
    return {k: client.gui.handles[k] for k in labels}


def test_viser_buttons_follow_the_runs_allowed_commands_and_name_the_suture():
    """Each refresh enables exactly the commands the status allows (and only for the
    operator); Approve names the suture the 3D view shows; a REVIEW is answered from the panel."""
    from console.viewer import Viewer

    hooks, client = _Hooks(), _Client()
    hooks.n_sutures = 6
    v = Viewer(hooks)
    v.shown_suture = ("ab" * 32, 3)
    v._on_connect(client)
    buttons = _buttons(client)
    assert all(b.disabled for b in buttons.values())  # an observer: every command disabled
    assert "operator token" in buttons["Resume"].hint
    _type_token(client, TOKEN)
    hooks.allowed = frozenset({"approve", "pause", "takeover", "abort"})  # AWAITING_APPROVAL
    v.refresh_panels()
    assert buttons["Approve plan"].label == "Approve suture 3 of 6"
    enabled = {k for k, b in buttons.items() if not b.disabled}
    assert enabled == {"Approve plan", "Take over", "Abort trial"}
    assert buttons["Resume"].hint == "not possible now"
    hooks.allowed = frozenset({"takeover", "abort", "remeasure", "accept"})  # REVIEW
    v.refresh_panels()
    enabled = {k for k, b in buttons.items() if not b.disabled}
    assert enabled == {"Re-measure", "Accept estimate", "Take over", "Abort trial"}
    _click(client, "Re-measure")
    _click(client, "Accept estimate")
    assert hooks.calls[-2:] == [m.Remeasure("viser:7"), m.Accept("viser:7")]
    v.shown_suture = ("", 0)  # nothing drawn in the 3D view: nothing to approve
    hooks.allowed = frozenset({"approve", "abort"})
    v.refresh_panels()
    assert buttons["Approve plan"].disabled and buttons["Approve plan"].label == "Approve plan"
    v._on_disconnect(client)


def test_viser_hand_back_needs_a_choice_and_is_blank_again_after():
    from console.viewer import Viewer

    hooks, client = _Hooks(), _Client()
    v = Viewer(hooks)
    v._on_connect(client)
    _type_token(client, TOKEN)
    hooks.allowed = frozenset({"handback", "abort"})  # TAKEN_OVER
    handback, g = client.gui.handles["Hand back"], client.gui.handles
    v.refresh_panels()
    assert handback.disabled and "choose" in handback.hint
    g["Error type"].value, g["Note"].value, g["Then"].value = "T", "thread caught on g2", "retry"
    v.refresh_panels()
    assert not handback.disabled
    _click(client, "Hand back")
    assert hooks.calls[-1] == m.HandBack("viser:7", "T", "thread caught on g2", "retry")
    assert g["Note"].value == "" and g["Error type"].value not in ("A", "T", "I", "M")
    assert g["Then"].value not in m.HANDBACK_CHOICES  # the next hand-back starts blank
    v.refresh_panels()
    assert handback.disabled


def test_viser_presence_follows_the_role():
    """A correct token then a wrong one: no longer authorized, and no longer an operator
    the watchdog would count as watching."""
    from console.session import Presence
    from console.viewer import Viewer

    now = [0.0]
    presence = Presence(timeout_s=1.0, clock=lambda: now[0])
    hooks, client = _Hooks(), _Client()
    hooks.open_presence = lambda: presence.open_client("viser", sticky=True)
    v = Viewer(hooks)
    v.shown_suture = ("ab" * 32, 1)
    v._on_connect(client)
    token = client.gui.handles["Operator token"]

    def type_token(text):
        token.value = text
        for f in token.updates:
            f(None)

    type_token(TOKEN)
    assert presence.operators() == 1
    now[0] = 5.0
    assert presence.seconds_without_operator() == 0.0
    type_token("wrong")
    assert presence.operators() == 0
    now[0] = 6.5
    assert presence.seconds_without_operator() == 1.5  # counted from the revocation
    _click(client, "Approve plan")
    assert hooks.calls == []
    type_token(TOKEN)
    assert presence.operators() == 1 and presence.seconds_without_operator() == 0.0
    v._on_disconnect(client)
    assert presence.operators() == 0


# --- the real-time driver on the real simulated dVRK ----------------------------------------


def test_realtime_driver_hold_stops_the_simulated_arm_for_good():
    import numpy as np

    from console.realtime import RealTimeDriver
    from core.sim.dvrk import SimDVRK

    driver = RealTimeDriver(speed=1.0)
    sim = SimDVRK(np.random.default_rng(0), guard=driver.lock)
    sim.ready()  # fast-forward while nobody else steps
    sim.driver = driver
    driver.attach(sim.step, clock=lambda: sim.time_s)
    driver.start()
    try:
        psm = sim.psms["g1"]
        goal = psm.measured_cp().T.copy()
        goal[:3, 3] += [0.0, 0.02, -0.005]  # 2 cm: about a second of motion
        handle = psm.move_cp(goal)
        t0 = sim.time_s
        driver.sleep(0.2)
        assert 0.15 <= sim.time_s - t0 < 0.5 and handle.is_busy()
        psm.hold()
        psm.state_command("pause")
        at_hold = (psm.measured_cp().T.copy(), sim.true_cp("g1").T.copy())
        driver.sleep(0.3)
        assert not handle.is_busy() and handle.outcome().value == "STOPPED"
        assert np.array_equal(psm.measured_cp().T, at_hold[0])
        assert np.array_equal(sim.true_cp("g1").T, at_hold[1])
        assert driver.wait_until(lambda: False, timeout_s=0.05) is False
        assert driver.overruns <= driver.ticks  # it kept stepping
    finally:
        driver.stop()
    assert driver.error is None


def test_a_controller_error_holds_for_good(tmp_path):
    class Broken(FakeRun):
        def step(self):
            if self.state.phase.value in MOVING:
                raise RuntimeError("simulated controller bug")
            return super().step()

    with started(tmp_path, run=Broken(step_delay_s=0.01)) as (c, run):
        approve(c)
        s = wait_for(c, lambda s: s["error"])
        assert "simulated controller bug" in s["error"] and s["allowed"] == ["pause"]
        assert run.held and run.motions == []
        r = c.post("/api/resume", headers=AUTH)
        assert r.status_code == 409 and r.json()["detail"]["error"] == "controller_failed"
        assert c.post("/api/pause").status_code == 200
        assert "console.error" in [r["kind"] for r in c.get("/api/events").json()["events"]]


def test_viser_refuses_share_tunnel_requests():
    from viser import _messages

    from console.viewer import Viewer

    v = Viewer(_Hooks(), port=0)
    v.start()
    try:  # any client could otherwise open a public tunnel to this console
        assert _messages.ShareUrlRequest not in v._server._websock_server._incoming_handlers
        assert v.host == "127.0.0.1"
    finally:
        v.stop()


def test_a_stalled_simulator_holds_and_needs_a_fresh_approval(tmp_path):
    """The 100 Hz thread stops stepping mid-suture: the SimDVRK's reads go stale, the run
    holds with the reason on the dashboard, and only resume + a new approval move again."""
    import threading

    import numpy as np
    from fastapi.testclient import TestClient

    from console.app import ConsoleConfig, RunBundle, create_app
    from console.realtime import RealTimeDriver
    from core.sim.dvrk import SimDVRK
    from tests.test_api import TOKEN

    driver = RealTimeDriver(speed=1.0)
    sim = SimDVRK(np.random.default_rng(0), guard=driver.lock)
    sim.ready()
    sim.driver = driver
    stalled, stall_began = threading.Event(), threading.Event()

    def step(dt_s: float) -> None:
        if stalled.is_set():  # the thread is not scheduled: it holds no lock meanwhile
            driver.lock.release()
            try:
                stall_began.set()
                while stalled.is_set():
                    time.sleep(0.01)
            finally:
                driver.lock.acquire()
        sim.step(dt_s)

    driver.attach(step, clock=lambda: sim.time_s)
    run = FakeRun(step_delay_s=0.01, ticks_per_subtask=40)
    run.on_move = lambda _s: sim.psms["g1"].measured_cp()  # raises StaleData when stale
    bundle = RunBundle(run=run, hold=lambda: run.request_pause("shutdown"), sim_time=lambda: run.t,
                       driver=driver)
    cfg = ConsoleConfig(db_path=tmp_path / "log.db", token=TOKEN, viser_port=None,
                        allow_hosts=("testserver",),
                        presence_timeout_s=60.0, build_run=lambda _c: bundle)
    with TestClient(create_app(cfg)) as c:
        approve(c)
        wait_for(c, lambda s: s["phase"] in MOVING and len(run.motions) > 2)
        stalled.set()
        assert stall_began.wait(2.0)
        t_stall = time.monotonic()
        s = wait_for(c, lambda s: s["paused"])
        assert "stale robot data" in s["hold_reason"] and "no state update" in s["hold_reason"]
        assert s["allowed"] == ["resume", "takeover", "abort", "pause"] and not s["error"]
        assert time.monotonic() - t_stall < 2.0 and run.held
        recs = [r for r in c.get("/api/events").json()["events"] if r["kind"] == "console.stale_data"]
        assert len(recs) == 1 and "stale robot data" in recs[0]["data"]["reason"]
        n = len(run.motions)
        stalled.clear()  # the thread steps again: still no motion without a person
        time.sleep(0.3)
        assert len(run.motions) == n and driver.seconds_since_step() < 0.25
        r = c.post("/api/resume", json={"operator": "dr-a"}, headers=AUTH)
        assert r.status_code == 200 and r.json()["phase"] == "AWAITING_APPROVAL", r.text
        time.sleep(0.2)
        assert len(run.motions) == n
        approve(c)
        wait_for(c, lambda s: len(run.motions) > n)
    assert driver.error is None and not driver.running


def test_realtime_driver_reports_and_raises_a_stall():
    import threading

    from console.realtime import RealTimeDriver
    from core.robot import StaleData, StepWatch

    gate = threading.Event()
    driver = RealTimeDriver(step=lambda _dt: gate.wait(), stale_after_s=0.3)
    assert isinstance(driver, StepWatch) and driver.seconds_since_step() == 0.0
    gate.set()
    driver.start()
    try:
        time.sleep(0.1)
        assert driver.seconds_since_step() < 0.25 and driver.ticks > 0  # a loaded machine
        gate.clear()  # the next tick blocks
        time.sleep(0.5)
        assert driver.seconds_since_step() > 0.3
        t0 = time.monotonic()
        try:
            driver.sleep(10.0)
        except StaleData as exc:
            assert "stalled" in str(exc)
        else:
            raise AssertionError("a waiter on a stalled driver must get StaleData")
        assert time.monotonic() - t0 < 0.5
        gate.set()
        time.sleep(0.1)
        assert driver.seconds_since_step() < 0.25
    finally:
        gate.set()
        driver.stop()
    time.sleep(0.1)
    assert driver.seconds_since_step() >= 0.1  # a stopped driver no longer steps: data ages


def test_a_command_meeting_stale_data_holds_and_is_refused(tmp_path):
    from core.robot import StaleData

    class StaleOnApprove(FakeRun):
        def submit(self, cmd):
            if type(cmd).__name__ == "Approve":
                raise StaleData("g1 measured_cp: no state update for 0.70 s (limit 0.50 s)")
            return super().submit(cmd)

    with started(tmp_path, run=StaleOnApprove(step_delay_s=0.01)) as (c, run):
        s = wait_for(c, lambda s: s["phase"] == "AWAITING_APPROVAL")
        r = c.post("/api/approve", json=approval(s), headers=AUTH)
        assert r.status_code == 409 and r.json()["detail"]["error"] == "stale_data", r.text
        assert "no state update" in r.json()["detail"]["message"]
        s = wait_for(c, lambda s: s["paused"])
        assert "stale robot data" in s["hold_reason"] and not s["error"]
        assert run.held and run.motions == []


def test_the_console_holds_on_a_log_that_does_not_verify(tmp_path):
    """A tampered log (or a damaged row): the console starts, says why, holds, takes pauses
    only; nothing moves and nothing plans."""
    import sqlite3

    for tamper in ("UPDATE events SET kind='forged' WHERE seq=1",
                   "UPDATE events SET data='{broken' WHERE seq=2",
                   "DELETE FROM events WHERE seq=(SELECT MAX(seq) FROM events)"):
        db = tmp_path / "log.db"
        for f in tmp_path.glob("log.db*"):
            f.unlink()
        s = EventStore(db)
        for i in range(3):
            s.append("old-run", "console.run_start", {"i": i}, 0.0)
        s.close()
        con = sqlite3.connect(db)
        con.executescript("DROP TRIGGER events_no_update; DROP TRIGGER events_no_delete; " + tamper)
        con.close()
        with started(tmp_path) as (c, run):
            s = wait_for(c, lambda s: s["phase"] == "PAUSED")
            assert "does not verify" in s["log_problem"] and s["allowed"] == ["pause"], s
            assert s["hold_reason"] == "event log does not verify" and run.held
            r = c.post("/api/resume", headers=AUTH)
            assert r.status_code == 409 and r.json()["detail"]["error"] == "log_unverified"
            assert c.post("/api/pause").status_code == 200
            time.sleep(0.3)
            assert c.get("/api/status").json()["phase"] == "PAUSED" and run.motions == []
            assert not c.get("/api/log/verify").json()["ok"]


def test_viser_checks_host_and_origin_like_the_api():
    """The 3D view's own server: a foreign Host (DNS rebinding) or a foreign Origin on its
    WebSocket is refused (403); its own page and same-origin WebSocket work."""
    import httpx
    import websockets.asyncio.server as ws_server
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    from console.guard import guard_viser
    from console.viewer import Viewer

    real = ws_server.serve
    v = Viewer(_Hooks(), port=0)
    with guard_viser(("127.0.0.1",)):
        v.start()
    assert ws_server.serve is real  # the wrapper was only there while viser bound
    try:
        base = f"127.0.0.1:{v.port}"
        assert httpx.get(f"http://{base}/").status_code == 200
        r = httpx.get(f"http://{base}/", headers={"Host": "evil.com"})
        assert r.status_code == 403 and "not this console" in r.text
        for origin in ("http://evil.com", f"http://evil.com:{v.port}", "null"):
            with pytest.raises(InvalidStatus) as exc:
                connect(f"ws://{base}/", origin=origin, open_timeout=5).close()
            assert exc.value.response.status_code == 403
        ws = connect(f"ws://{base}/", origin=f"http://{base}", open_timeout=5,
                     subprotocols=["viser-v1"])  # the page's own origin: the handshake passes
        ws.close()
    finally:
        v.stop()


def test_the_3d_view_takes_full_and_empty_frames():
    """Every scene node is updated through its handle: a frame with everything (plan, needle,
    grippers, thread, scene cloud, camera image) and then an empty one."""
    import numpy as np

    from console.viewer import NeedleCircle, ViewFrame, Viewer

    v = Viewer(_Hooks(), port=0)
    v.start()
    try:
        T = np.eye(4)
        T[:3, 3] = [0.0, -0.3, 0.3]
        ins = np.array([[-0.0045, 0.0, 0.005], [-0.0045, 0.01, 0.005]])
        full = ViewFrame(
            grippers=(("g1", np.eye(4), 0.3), ("g2", np.eye(4), 0.0)),
            thread=np.array([[0.0, 0.0, 0.0], [0.0, 0.01, 0.0]]), stitches=(np.zeros((3, 3)),),
            needle_points=np.zeros((64, 3)),
            needle=NeedleCircle(np.zeros(3), np.array([0.0, 1.0, 0.0]), 0.0127, np.array([0.0127, 0, 0]),
                                np.array([-0.0127, 0, 0]), 0.0005, "GOOD"),
            plan_hash="ab" * 32, suture_hash="cd" * 32, insertion=ins, extraction=ins + [0.009, 0, 0],
            next_index=1, centreline=np.array([[0, -0.03, 0.01], [0, 0.03, 0.01]]),
            pins=np.stack([np.vstack([ins, ins + [0.009, 0, 0]])] * 2, axis=1) + [[0, 0, 0], [0, 0, 0.008]],
            scene_points=np.zeros((100, 3), np.float32), scene_colors=np.zeros((100, 3), np.uint8),
            scene_version=1, image=np.zeros((24, 32, 3), np.uint8), image_version=1, T_world_left=T)
        v.update(full)
        assert v.shown_suture == ("cd" * 32, 2)  # what an Approve click approves: the next suture
        h = v._h
        assert h.plan_pins.visible and np.asarray(h.plan_pins.points).shape == (4, 2, 3)
        np.testing.assert_allclose(h.labels[0].position, ins[0] + [-0.002, 0, 0.010], atol=1e-6)  # at its pin's head
        v.update(ViewFrame())
        assert v.shown_suture == ("", 0)
    finally:
        v.stop()


def test_shutdown_holds_and_refuses_what_is_still_queued(tmp_path):
    """Queued at shutdown: the machine's side of a hold (nobody waits on it) and a caller's
    command; the caller gets ``shutting_down``, the robot holds, nothing raises."""
    import asyncio

    from console.session import CommandRejected, Session, _Pending

    async def go():
        store = EventStore(tmp_path / "log.db")
        run = FakeRun(step_delay_s=0.01)
        session = Session(store, run)
        await session.open()
        session._queue_pause("test")  # the owner is not running: both stay queued
        waiting = asyncio.get_running_loop().create_future()
        session._queue.put_nowait(_Pending(m.Resume("dr-a"), waiting))
        await session.shutdown()
        assert isinstance(waiting.exception(), CommandRejected)
        assert waiting.exception().error == "shutting_down"
        kinds = [r.kind for r in store.records()]
        store.close()
        return run, kinds

    run, kinds = asyncio.run(go())
    assert "console.shutdown" in kinds and run.pauses >= 1


def test_a_robot_lost_during_a_long_computation_holds_at_once_and_is_logged_once(tmp_path):
    """The feed watch holds while a step is busy (a needle estimate reads no robot state);
    the step that then meets the lost feed itself adds no second record."""
    import threading

    from console.app import ConsoleConfig, RunBundle, create_app
    from core.robot import StaleData
    from fastapi.testclient import TestClient

    lost = threading.Event()

    class BusyWhenLost(FakeRun):
        def step(self):
            if lost.is_set() and self.state.phase in m.ACTIVE:
                time.sleep(1.5)  # computing, then the next robot read finds the feed gone
                raise StaleData("g1 (PSM1): measured_cp none for 2.00 s (limit 0.50 s)")
            return super().step()

    def check_feeds():
        if lost.is_set():
            raise StaleData("g1 (PSM1): measured_cp none for 0.55 s (limit 0.50 s)")

    run = BusyWhenLost(step_delay_s=0.01, ticks_per_subtask=1000)
    cfg = ConsoleConfig(db_path=tmp_path / "log.db", token=TOKEN, viser_port=None, presence_timeout_s=60.0,
                        allow_hosts=("testserver",),
                        build_run=lambda _c: RunBundle(run=run, hold=run.hold, sim_time=lambda: run.t,
                                                       check_feeds=check_feeds))
    with TestClient(create_app(cfg)) as c:
        approve(c)
        wait_for(c, lambda s: s["phase"] in MOVING)
        lost.set()
        t0 = time.monotonic()
        while not run.held and time.monotonic() - t0 < 5.0:
            time.sleep(0.01)
        assert run.held and time.monotonic() - t0 < 1.0  # before the busy step ended (1.5 s)
        s = wait_for(c, lambda s: s["phase"] == "PAUSED", timeout=10)  # the step ended, stale too
        assert "stale robot data" in s["hold_reason"]
        time.sleep(0.3)
        kinds = [r["kind"] for r in c.get("/api/events").json()["events"]]
        assert kinds.count("console.stale_data") == 1, kinds


class _HoldsAtTheStepsEnd(FakeRun):
    """As the controller: a hold requested during a long step (a needle estimate) holds the
    arms at once, and its machine reaches PAUSED when that step ends (``pause_pending``
    until then). ``gate`` cleared: the next subtask step waits for it."""

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.gate, self.blocked = threading.Event(), threading.Event()
        self.gate.set()

    @property
    def pause_pending(self) -> str | None:
        return self.pending_pause

    def step(self):
        if self.state.phase in m.ACTIVE and not self.gate.is_set():
            self.blocked.set()
            self.gate.wait(10.0)
        return super().step()


def test_resume_is_offered_and_accepted_while_the_hold_reaches_the_machine(tmp_path):
    """While the banner says PAUSED and the machine is still in its step, ``allowed`` is what
    PAUSED accepts and a resume is taken (not 409): it is applied once the machine is PAUSED."""
    run = _HoldsAtTheStepsEnd(step_delay_s=0.01, ticks_per_subtask=1000)
    with started(tmp_path, run=run) as (c, _):
        approve(c)
        wait_for(c, lambda s: s["phase"] in MOVING)
        run.gate.clear()
        assert run.blocked.wait(5.0)
        assert c.post("/api/pause", headers=AUTH).status_code == 200
        s = wait_for(c, lambda s: s["phase"] == "PAUSED")
        interrupted = s["machine_phase"]
        assert interrupted in MOVING and run.state.phase.value == interrupted  # the machine is not there yet
        assert "resume" in s["allowed"] and "approve" not in s["allowed"] and "takeover" in s["allowed"]
        replies: list = []
        t = threading.Thread(target=lambda: replies.append(c.post("/api/resume", headers=AUTH)))
        t.start()
        time.sleep(0.3)
        assert t.is_alive() and not replies  # taken: it waits behind the hold for the machine
        run.gate.set()
        t.join(10.0)
        assert replies and replies[0].status_code == 200, replies[0].text
        assert replies[0].json()["phase"] == interrupted
        to = [r["data"]["to"] for r in c.get("/api/events").json()["events"] if r["kind"] == "transition"]
        assert to[-2:] == ["PAUSED", interrupted]
        wait_for(c, lambda s: s["phase"] == interrupted and s["machine_phase"] == interrupted)


def test_the_status_right_after_a_pause_shows_both_arms_paused(tmp_path):
    """The reply to a pause means the arms hold: the very next status says so for each arm,
    whatever the age of the last snapshot (slow steps, as the controller's: snapshots lag)."""
    with started(tmp_path, run=_HoldsAtTheStepsEnd(step_delay_s=0.25, ticks_per_subtask=1000)) as (c, run):
        approve(c)
        for _ in range(4):
            wait_for(c, lambda s: s["phase"] in MOVING and all(
                s["robot"][a]["operating_state"] == "ENABLED" for a in ("g1", "g2")))
            assert c.post("/api/pause", headers=AUTH).status_code == 200
            s = c.get("/api/status").json()
            assert s["paused"] and s["phase"] == "PAUSED", s
            assert [s["robot"][a]["operating_state"] for a in ("g1", "g2")] == ["PAUSED", "PAUSED"], s["robot"]
            wait_for(c, lambda s: s["machine_phase"] == "PAUSED")
            assert c.post("/api/resume", headers=AUTH).status_code == 200
