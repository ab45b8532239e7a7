"""`stitch replay`: a real console run's recording served by the console's own app, read-only.

One real run (controller, perception, simulated dVRK) is recorded once for the module: approve,
move, pause, resume, take over, hand back. Its durable SQLite log is the reference: the replay's
status follows the phases the log went through, its event log is the log's, its metrics are
``core.metrics`` of the log's events, its camera is the recorded images, and every command
route is refused. Bad recordings give one clear error each.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from console.app import ConsoleConfig, create_app
from console.replay import RecordingError, open_recording
from tests.test_api import AUTH, TOKEN, approval, wait_for

MOVING = ("HANDOVER", "PRE_INSERTION", "INSERTION", "THREAD_SWEEP", "EXTRACTION")


def _moving(c, timeout=60.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        s = c.get("/api/status").json()
        if s["phase"] == "REVIEW":  # a doubtful estimate: go ahead
            c.post("/api/accept", json={"operator": "dr-a"}, headers=AUTH)
        elif s["phase"] in MOVING and not s["paused"]:
            return s
        time.sleep(0.05)
    raise AssertionError(f"the run did not move; last status {s}")


@pytest.fixture(scope="module")
def real_run(tmp_path_factory):
    """A short real console run, recorded: (the .mcap, its log's records of the run)."""
    from console.store import EventStore

    tmp = tmp_path_factory.mktemp("real")
    cfg = ConsoleConfig(db_path=tmp / "log.db", key_path=tmp / "log.key", token=TOKEN, viser_port=None,
                        allow_hosts=("testserver",), speed=4.0, presence_timeout_s=600.0,
                        record_dir=tmp / "rec")
    with TestClient(create_app(cfg)) as c:
        s = wait_for(c, lambda s: s["phase"] == "AWAITING_APPROVAL", timeout=90)
        assert c.post("/api/approve", json=approval(s, operator="dr-a"), headers=AUTH).status_code == 200
        _moving(c)
        time.sleep(0.6)
        assert c.post("/api/pause").status_code == 200
        wait_for(c, lambda s: s["machine_phase"] == "PAUSED", timeout=20)
        time.sleep(0.6)
        assert c.post("/api/resume", json={"operator": "dr-a"}, headers=AUTH).status_code == 200
        _moving(c)
        time.sleep(0.6)
        assert c.post("/api/takeover", json={"operator": "dr-a"}, headers=AUTH).status_code == 200
        wait_for(c, lambda s: s["phase"] == "TAKEN_OVER", timeout=20)
        time.sleep(0.6)
        r = c.post("/api/handback", headers=AUTH, json={"operator": "dr-a", "error_type": "A", "note": "",
                                                          "choice": "retry"})
        assert r.status_code == 200, r.text
        run_id = c.app.state.session.run_id
        wait_for(c, lambda s: s["phase"] == "AWAITING_APPROVAL", timeout=20)
        time.sleep(0.6)
    store = EventStore(tmp / "log.db", key_path=tmp / "log.key")
    records = store.records(run_id=run_id)
    store.close()
    (mcap,) = sorted((tmp / "rec").glob("*/*.mcap"))
    return mcap, records


def _client(rec, **kw):
    cfg = ConsoleConfig(db_path=rec.path, token=TOKEN, viser_port=None, allow_hosts=("testserver",),
                        replay=rec, extra={"play": False}, **kw)
    return TestClient(create_app(cfg))


def _seek(c, t_rel):
    r = c.post("/api/replay", json={"t_s": t_rel})
    assert r.status_code == 200, r.text
    return r.json()


@pytest.mark.slow
def test_the_replay_has_every_record_of_the_log_and_follows_its_phases(real_run):
    mcap, log = real_run
    rec = open_recording(mcap)
    try:
        with _client(rec) as c:
            end = _seek(c, 1e9)
            assert end["t_s"] == pytest.approx(rec.t1_s - rec.t0_s, abs=1e-3) and end["ended"]
            events = c.get("/api/events?limit=10000").json()["events"]
            assert [(e["kind"], e["data"], e["log_seq"], e["t_s"]) for e in events] == \
                [(r.kind, json.loads(json.dumps(r.data)), r.seq, r.t_s) for r in log]  # nothing lost
            transitions = [r for r in log if r.kind == "transition"]
            seen = [t.data["to"] for t in transitions]
            assert {"AWAITING_APPROVAL", "PAUSED", "TAKEN_OVER"} <= set(seen) and set(MOVING) & set(seen)
            for t, nxt in zip(transitions, [*transitions[1:], None]):
                # between this transition and the next record of the log, the status shows it
                later = [r.t_wall for r in log if r.seq > t.seq] or [rec.t1_s]
                _seek(c, (t.t_wall + min(later)) / 2 - rec.t0_s)
                s = c.get("/api/status").json()
                assert s["machine_phase"] == t.data["to"], (t.data, s["machine_phase"])
                assert s["suture"] == t.data["suture"] and s["n_sutures"] >= 1
                if t.data["to"] == "PAUSED":
                    assert s["paused"] and s["phase"] == "PAUSED" and s["hold_reason"]
                assert s["replay"]["read_only"].startswith("replay: read-only") and s["allowed"] == []
            first = transitions[0]
            assert rec.t0_s == log[0].t_wall < first.t_wall  # the playback starts with the run's first record
            _seek(c, 0.0)  # before the first transition: IDLE
            assert c.get("/api/status").json()["machine_phase"] == "IDLE"
            _seek(c, rec.t1_s - rec.t0_s)
            s = c.get("/api/status").json()
            assert s["plan"] is not None and len(s["plan"]["insertion"]) == s["plan"]["n"] >= 1
            assert all(s["robot"][a]["position_left_m"] is not None for a in ("g1", "g2"))
            prog = c.get("/api/progress").json()
            assert prog["sutures"][0]["state"] != "pending"
            assert prog["clock"]["elapsed_wall_s"] <= rec.t1_s - rec.t0_s + 0.1  # the playback's clock
    finally:
        rec.close()


@pytest.mark.slow
def test_metrics_are_core_metrics_of_the_logs_events(real_run):
    from console.session import _events_of, jsonable
    from core import metrics as core_metrics

    mcap, log = real_run
    evs = _events_of(log)
    want = {**jsonable(core_metrics.table_row([evs])), "paper_rows": jsonable(core_metrics.paper_rows([evs]))}
    rec = open_recording(mcap)
    try:
        with _client(rec) as c:
            _seek(c, 1e9)
            got = c.get("/api/metrics").json()
            assert got["this_run"] == want and got["this_run"]["trials"] == 1
            assert got["this_run"]["corrections"] >= 1  # the hand-back that retried
            start = next(r for r in log if r.kind == "trial_start")
            _seek(c, 0.0)  # before the trial started: nothing yet
            assert c.get("/api/metrics").json()["this_run"] == {"trials": 0}
    finally:
        rec.close()


@pytest.mark.slow
def test_the_camera_serves_the_recorded_images(real_run):
    mcap, _ = real_run
    rec = open_recording(mcap)
    try:
        assert rec.n_images >= 4
        with _client(rec) as c:
            for i in (1, rec.n_images - 1):
                _seek(c, rec._image_t[i] - rec.t0_s + 1e-4)
                end = time.monotonic() + 10
                while (r := c.get("/api/frames/left.jpg")).headers.get("x-frame-seq") != str(i):
                    assert time.monotonic() < end, r.headers
                    time.sleep(0.05)
                img = cv2.cvtColor(cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
                left, _ = rec.image_pair_at(i)
                assert img.shape == left.shape and np.abs(img.astype(int) - left).mean() < 4.0
                over = c.get("/api/frames/left.jpg?overlay=1&eye=right")
                assert over.status_code == 200 and over.content != r.content
    finally:
        rec.close()


@pytest.mark.slow
def test_every_command_is_refused_and_changes_nothing(real_run):
    from console.api import COMMAND_ROUTES

    mcap, _ = real_run
    rec = open_recording(mcap)
    try:
        with _client(rec) as c:
            _seek(c, (rec.t1_s - rec.t0_s) / 2)
            before = c.get("/api/status").json()
            n = len(c.get("/api/events").json()["events"])
            for name in [r.command.name for r in COMMAND_ROUTES] + ["pause"]:
                # no token, no body; the token and a plausible body; the token and a body that is not JSON
                for headers, kw in (({}, {}), (AUTH, {"json": {"operator": "x"}}), (AUTH, {"content": b"{nan"})):
                    r = c.post(f"/api/{name}", headers=headers, **kw)
                    assert r.status_code == 409, (name, r.status_code, r.text)
                    assert r.json()["detail"]["error"] == "read_only"
                    assert r.json()["detail"]["message"].startswith("replay: read-only")
            after = c.get("/api/status").json()
            assert {k: v for k, v in after.items() if k != "operators"} == \
                {k: v for k, v in before.items() if k != "operators"}
            assert len(c.get("/api/events").json()["events"]) == n
            assert c.get("/api/log/verify").json()["ok"] is None  # a recording has no signed chain
    finally:
        rec.close()


# --- fast: playback, the state rebuilt from machine events, bad recordings -------------------


def _recording(tmp_path: Path, run_events: list, with_images: bool = True) -> Path:
    """A recording written by the recorder from ``run_events`` (core events), 0.1 s apart."""
    from console.recorder import RunRecorder
    from core.camera import Intrinsics, StereoRig

    rig = StereoRig(Intrinsics(400.0, 400.0, 159.5, 119.5, 320, 240), 0.006)
    t0 = 1_766_000_000.0
    with RunRecorder(tmp_path, rig, name="run-fast", clock=lambda: t0) as rec:
        for i, e in enumerate(run_events, start=1):
            rec.record_event(e.kind, {**e.data, "seq": i, "run_id": "fast", "t_s": e.t_s, "hash": f"{i:04x}"},
                             t0 + 0.1 * i)
        if with_images:
            for i in range(3):
                img = np.full((240, 320, 3), 50 * i, np.uint8)
                rec.record_frame(img, img, t0 + 0.5 * i)
    return rec.close()


def _fake_trial():
    """Events of the real state machine (tests.console_fakes.FakeRun) through approve, pause,
    resume, take-overs handed back with skip, retry and done, to the trial's end, with the
    machine state after each batch."""
    from core.control import machine as m
    from tests.console_fakes import FakeRun

    run = FakeRun(n_sutures=3, ticks_per_subtask=1)
    events, states = [], []

    def do(evs):
        events.extend(evs)
        states.append((len(events), run.state))

    for _ in range(2):
        do(run.step())
    do(run.submit(m.Approve(run.hash_for(1), "dr", 1)))
    do(run.step())
    run.request_pause("api")
    do(run.step())
    do(run.submit(m.Resume("dr")))
    for _ in range(4):
        do(run.step())
    do(run.submit(m.Approve(run.hash_for(2), "dr", 2)))
    do(run.submit(m.TakeOver("dr")))
    do(run.submit(m.HandBack("dr", "I", "", "skip")))
    do(run.submit(m.Approve(run.hash_for(3), "dr", 3)))
    for _ in range(2):
        do(run.step())
    do(run.submit(m.TakeOver("dr")))
    do(run.submit(m.HandBack("dr", "T", "freed the thread", "retry")))
    do(run.submit(m.Approve(run.hash_for(3), "dr", 3)))
    do(run.submit(m.TakeOver("dr")))
    do(run.submit(m.HandBack("dr", "", "swept by hand", "done")))
    do(run.submit(m.Approve(run.hash_for(3), "dr", 3)))
    do(run.step())
    assert run.state.phase is m.Phase.DONE
    return events, states


def test_the_machine_state_is_rebuilt_from_its_events():
    from console.playback import replay_machine

    events, states = _fake_trial()
    for n, want in states:
        got = replay_machine(events[:n]).machine
        for f in ("phase", "suture", "n_sutures", "plan_hash", "resume_phase", "interrupted", "failed_phase",
                  "review_phase", "pause_source", "approved"):
            assert getattr(got, f) == getattr(want, f), (f, events[n - 1])


def test_playhead_plays_pauses_seeks_and_stops_at_the_end():
    from console.playback import Playhead

    now = [0.0]
    p = Playhead(10.0, speed=2.0, clock=lambda: now[0])
    now[0] = 1.0
    assert p.position() == 2.0
    p.set(playing=False)
    now[0] = 5.0
    assert p.position() == 2.0 and not p.state()["playing"]
    assert p.set(t_s=7.5, playing=True)["t_s"] == 7.5
    now[0] = 10.0
    assert p.state() == {"t_s": 10.0, "duration_s": 10.0, "speed": 2.0, "playing": False, "ended": True}
    assert p.set(t_s=4.0) == {"t_s": 4.0, "duration_s": 10.0, "speed": 2.0, "playing": False, "ended": False}
    p.set(t_s=10.0)
    assert p.set(playing=True)["t_s"] == 0.0  # play again from the start
    assert p.set(t_s=-3.0)["t_s"] == 0.0 and p.state()["playing"]


def test_playback_controls_through_the_api(tmp_path):
    events, states = _fake_trial()
    last = states[-1][1]
    rec = open_recording(_recording(tmp_path, events))
    try:
        with _client(rec) as c:
            cfg = c.get("/api/config").json()
            assert cfg["replay"]["read_only"].startswith("replay: read-only") and not cfg["replay"]["playing"]
            assert c.get("/api/status").json()["machine_phase"] == "IDLE"
            r = c.post("/api/replay", json={"playing": True, "speed": 20.0})
            assert r.status_code == 200 and r.json()["playing"]
            s = wait_for(c, lambda s: s["replay"]["ended"], timeout=10)
            assert (s["machine_phase"], s["suture"], s["finished"]) == (last.phase.value, last.suture, True)
            m = c.get("/api/metrics").json()  # the trial ended: it counts in all runs too
            assert m["all_runs"] == m["this_run"] and m["this_run"]["trials"] == 1
            for bad in ({"speed": 0.0}, {"speed": 100.0}, {"t_s": -1.0}, {"playing": "yes"}, {"seek": 1.0}):
                assert c.post("/api/replay", json=bad).status_code == 422, bad
            with c.websocket_connect("/api/ws") as ws:
                assert json.loads(ws.receive_text())["type"] == "status"
                pushed = [m["record"]["seq"] for m in (json.loads(ws.receive_text()) for _ in range(len(events)))]
                assert pushed == list(range(1, len(events) + 1))  # the log so far, pushed in order
                c.post("/api/replay", json={"playing": False, "t_s": 0.0})  # back to the start
                kinds = [json.loads(ws.receive_text())["type"] for _ in range(5)]
                assert "replay_seek" in kinds, kinds  # the page is told to reload the log
    finally:
        rec.close()


def test_bad_recordings_each_get_one_clear_error(tmp_path, capsys):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from console.cli import main

    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(RecordingError, match="not a ROS 2 bag"):
        open_recording(tmp_path / "notes.txt")
    ts = get_typestore(Stores.ROS2_HUMBLE)
    with Writer(tmp_path / "other", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
        w.write(conn, 1, ts.serialize_cdr(ts.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))
    with pytest.raises(RecordingError, match="not a stitch recording \\(no /stitch/events topic\\)"):
        open_recording(tmp_path / "other")
    events, _ = _fake_trial()
    good = _recording(tmp_path / "rec", events).read_bytes()
    (tmp_path / "cut.mcap").write_bytes(good[: len(good) * 2 // 3])
    with pytest.raises(RecordingError, match="truncated or damaged"):
        open_recording(tmp_path / "cut.mcap")
    assert main(["replay", str(tmp_path / "cut.mcap")]) == 2
    assert "truncated or damaged" in capsys.readouterr().err


@pytest.mark.slow
def test_the_3d_view_follows_the_playhead(real_run):
    import socket

    import httpx

    mcap, log = real_run
    rec = open_recording(mcap)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    try:
        cfg = ConsoleConfig(db_path=rec.path, token=TOKEN, viser_port=port, allow_hosts=("testserver",),
                            replay=rec, extra={"play": False})
        with TestClient(create_app(cfg)) as c:
            assert c.get("/api/config").json()["viser_port"] == port
            assert httpx.get(f"http://127.0.0.1:{port}/").status_code == 200
            view = c.app.state.replay_view
            _seek(c, rec.t1_s - rec.t0_s)
            view.show(c.app.state.playhead.position())
            assert view.slider.value == pytest.approx(rec.t1_s - rec.t0_s, abs=0.05)
            assert all(view.tools[a].visible for a in ("g1", "g2"))
            assert "handback" in view.events.content and "plan/insertion" in view._drawn["plan"]
    finally:
        rec.close()
