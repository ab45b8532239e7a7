"""kill -9 in the middle of writing: the log verifies and no acknowledged event is lost."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from console.store import EventStore
from tests.test_api import approval

ROOT = Path(__file__).resolve().parents[1]

_WRITER = """
import sys
from console.store import EventStore
s = EventStore(sys.argv[1])
i = 0
while True:
    r = s.append("crash", "tick", {"i": i, "pad": "x" * 200}, t_s=float(i))
    print(r.seq, r.hash, flush=True)  # the acknowledgement: only after the commit returned
    i += 1
"""


def test_kill9_during_writes_loses_no_acknowledged_event(tmp_path):
    db = tmp_path / "crash.db"
    rng = np.random.default_rng(0)
    acked: dict[int, str] = {}
    for _cycle in range(4):
        proc = subprocess.Popen(
            [sys.executable, "-c", _WRITER, str(db)],
            cwd=ROOT, stdout=subprocess.PIPE, text=True,
        )
        assert proc.stdout is not None
        first = proc.stdout.readline()  # wait until it is writing
        acked[int(first.split()[0])] = first.split()[1]
        time.sleep(float(rng.uniform(0.05, 0.3)))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        for line in proc.stdout.read().splitlines():
            parts = line.split()
            if len(parts) == 2:
                acked[int(parts[0])] = parts[1]
    store = EventStore(db)
    v = store.verify()
    assert v.ok, v.reason
    have = {r.seq: r.hash for r in store.records()}
    assert len(acked) > 20
    assert all(have.get(seq) == h for seq, h in acked.items())
    store.close()


# --- the whole console killed mid-trial --------------------------------------------------

_SERVER = """
import sys
import uvicorn
from pathlib import Path
from console.app import ConsoleConfig, create_app
from tests.console_fakes import FakeRun, fake_bundle

run = FakeRun(step_delay_s=0.01, ticks_per_subtask=100000)
cfg = ConsoleConfig(db_path=Path(sys.argv[1]), token="crash-token", viser_port=None,
                    presence_timeout_s=3600.0, build_run=lambda _c: fake_bundle(run))
uvicorn.run(create_app(cfg), host="127.0.0.1", port=int(sys.argv[2]), log_level="warning")
"""


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(db, port):
    import httpx

    proc = subprocess.Popen([sys.executable, "-c", _SERVER, str(db), str(port)], cwd=ROOT)
    base = f"http://127.0.0.1:{port}"
    end = time.monotonic() + 30
    while time.monotonic() < end:
        try:
            return proc, base, httpx.get(f"{base}/api/status", timeout=1.0).json()
        except httpx.HTTPError:
            time.sleep(0.1)
    proc.kill()
    raise AssertionError("the console did not start")


def _wait(base, pred, timeout=10.0):
    import httpx

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        s = httpx.get(f"{base}/api/status", timeout=2.0).json()
        if pred(s):
            return s
        time.sleep(0.05)
    raise AssertionError(f"timed out: {s}")


def test_console_killed_mid_trial_comes_back_paused(tmp_path):
    import httpx

    db, port = tmp_path / "console.db", _free_port()
    auth = {"Authorization": "Bearer crash-token"}
    proc, base, _ = _start(db, port)
    try:
        s = _wait(base, lambda s: s["phase"] == "AWAITING_APPROVAL")
        r = httpx.post(f"{base}/api/approve", json=approval(s), headers=auth)
        acked = {r.json()["seq"]}
        _wait(base, lambda s: s["phase"] == "PRE_INSERTION")
        for _ in range(3):  # acknowledged pauses and resumes, then killed while moving
            acked.add(httpx.post(f"{base}/api/pause").json()["seq"])
            _wait(base, lambda s: s["phase"] == "PAUSED")
            acked.add(httpx.post(f"{base}/api/resume", headers=auth).json()["seq"])
            _wait(base, lambda s: s["phase"] == "PRE_INSERTION")
        seen = {r["seq"]: r["hash"] for r in httpx.get(f"{base}/api/events").json()["events"]}
        first_run = s["run_id"]
        time.sleep(0.2)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()

    store = EventStore(db)
    assert store.verify().ok
    have = {r.seq: r.hash for r in store.records()}
    assert acked <= set(have) and all(have[q] == h for q, h in seen.items())
    store.close()

    proc, base, s = _start(db, _free_port())
    try:
        s = _wait(base, lambda s: s["phase"] == "PAUSED")
        assert s["recovered_from"] == first_run and s["hold_reason"] == "recovery"
        time.sleep(1.0)  # it stays where it is
        s = httpx.get(f"{base}/api/status").json()
        assert s["phase"] == "PAUSED"
        ev = httpx.get(f"{base}/api/events").json()["events"]
        assert [e["kind"] for e in ev][:2] == ["console.run_start", "console.recovered"]
        assert not any(e["kind"] in ("approval", "subtask") for e in ev)
        # resuming goes back to waiting for an approval, not to motion
        assert httpx.post(f"{base}/api/resume", headers=auth).status_code == 200
        s = _wait(base, lambda s: s["phase"] == "AWAITING_APPROVAL")
        assert httpx.get(f"{base}/api/log/verify").json()["ok"]
    finally:
        proc.terminate()
        proc.wait(10)


# --- the same with the real controller on the simulated dVRK (`stitch demo`) ---------------


class _Operator:
    """An operator page: authenticated WebSocket with heartbeats, in a thread."""

    def __init__(self, base: str, token: str) -> None:
        import threading

        self.url, self.token, self.stop = base.replace("http", "ws") + "/api/ws", token, False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        from websockets.sync.client import connect

        while not self.stop:  # reconnects, as the dashboard does, if the socket drops
            try:
                with connect(self.url) as ws:
                    ws.send('{"type": "auth", "token": "%s"}' % self.token)
                    while not self.stop:
                        ws.send('{"type": "heartbeat"}')
                        time.sleep(0.2)
            except Exception:  # noqa: BLE001 - a dropped or refused socket: try again
                time.sleep(0.2)

    def close(self) -> None:
        self.stop = True
        self.thread.join(5)


MOVING_PHASES = ("HANDOVER", "PRE_INSERTION", "INSERTION", "THREAD_SWEEP", "EXTRACTION")


def _positions(s):
    return [s["robot"][a]["position_left_m"] for a in ("g1", "g2")]


def _start_demo(db: Path, env: dict, speed: float = 5.0):
    import httpx

    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "console.cli", "demo", "--no-3d", "--no-record", "--speed", str(speed),
         "--port", str(port), "--db", str(db)], cwd=ROOT, env=env,
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    base = f"http://127.0.0.1:{port}"
    end = time.monotonic() + 120
    while time.monotonic() < end:
        try:
            httpx.get(f"{base}/api/status", timeout=1.0)
            return proc, base
        except httpx.HTTPError:
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.2)
    proc.kill()
    raise AssertionError("stitch demo did not start")


@pytest.mark.slow
def test_stitch_demo_killed_while_moving_comes_back_paused(tmp_path):
    import httpx

    from core.segmentation.unet import WEIGHTS_PATH

    # The weights ship with the repository: a missing file fails here, never skips.
    assert Path(WEIGHTS_PATH).is_file(), f"the shipped needle U-Net weights are missing: {WEIGHTS_PATH}"
    db, token = tmp_path / "demo.db", "crash-demo-token"
    env = {**os.environ, "STITCH_OPERATOR_TOKEN": token}
    auth = {"Authorization": f"Bearer {token}"}

    def start():
        return _start_demo(db, env)

    proc, base = start()
    op = _Operator(base, token)
    try:
        s = _wait(base, lambda s: s["phase"] == "AWAITING_APPROVAL", timeout=120)
        acked = {httpx.post(f"{base}/api/approve", json=approval(s),
                            headers=auth).json()["seq"]}
        p0 = _positions(s)
        _wait(base, lambda s: _positions(s) != p0, timeout=600)  # the arms are moving
        seen = {r["seq"]: r["hash"] for r in httpx.get(f"{base}/api/events").json()["events"]}
        first_run = s["run_id"]
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        op.close()
    store = EventStore(db)
    assert store.verify().ok
    have = {r.seq: r.hash for r in store.records()}
    assert acked <= set(have) and all(have[q] == h for q, h in seen.items())
    store.close()

    proc, base = start()
    op = _Operator(base, token)
    try:
        s = _wait(base, lambda s: s["phase"] == "PAUSED", timeout=60)
        assert s["recovered_from"] == first_run
        p1 = _positions(s)
        time.sleep(2.0)
        assert _positions(httpx.get(f"{base}/api/status").json()) == p1
        assert httpx.post(f"{base}/api/resume", headers=auth).status_code == 200
        s = _wait(base, lambda s: s["phase"] == "AWAITING_APPROVAL", timeout=120)
        time.sleep(1.0)
        assert _positions(httpx.get(f"{base}/api/status").json()) == p1  # never moves by itself
    finally:
        op.close()
        proc.terminate()
        proc.wait(20)


def _acknowledge_while_moving(base: str, auth: dict, rng, acked: dict[int, str], stop, pace_s: tuple[float, float],
                              run_s: tuple[float, float]) -> None:
    """Pauses and resumes acknowledged (their seq into ``acked``) from a thread while the arms
    move, for a random ``run_s`` time; then every record the console shows, with its hash. The
    thread stops when ``stop`` is set or the console is gone (the caller kills it)."""
    import threading

    import httpx

    def pause_resume() -> None:
        with httpx.Client(base_url=base, timeout=2.0) as http:
            while not stop.is_set():
                for path, h in (("/api/pause", {}), ("/api/resume", auth)):
                    try:
                        r = http.post(path, headers=h)
                    except httpx.HTTPError:
                        return  # killed
                    if r.status_code == 200:
                        acked[r.json()["seq"]] = ""
                    time.sleep(float(rng.uniform(*pace_s)))

    threading.Thread(target=pause_resume, daemon=True).start()
    time.sleep(float(rng.uniform(*run_s)))
    for e in httpx.get(f"{base}/api/events", params={"all_runs": True, "limit": 10000}).json()["events"]:
        acked[e["seq"]] = e["hash"]


def _assert_nothing_acknowledged_lost(db: Path, acked: dict[int, str]) -> None:
    """The killed console's log verifies and holds every acknowledged record (with the hash
    it was shown with)."""
    store = EventStore(db, writer=False)
    v = store.verify()
    have = {r.seq: r.hash for r in store.records()}
    store.close()
    assert v.ok, v.describe()
    lost = [q for q, h in acked.items() if q not in have or (h and have[q] != h)]
    assert not lost, f"acknowledged records lost: {lost}"


@pytest.mark.slow
def test_30_kill9_cycles_during_motion_lose_nothing_and_always_come_back_holding(tmp_path):
    """30 times: the console moves (pauses and resumes acknowledged meanwhile) and is killed
    at a random moment; every restart holds (also one killed again before a new approval),
    every acknowledged record is in the log with its hash, and the chain verifies."""
    import threading

    import httpx

    rng = np.random.default_rng(7)
    db, auth = tmp_path / "cycles.db", {"Authorization": "Bearer crash-token"}
    acked: dict[int, str] = {}  # seq -> hash, from replies and from events read back
    interrupted: str | None = None
    restarts_held = killed_holding = 0

    def pos(s):
        return s["robot"]["g1"]["position_left_m"][0]

    for _cycle in range(30):
        proc, base, s = _start(db, _free_port())
        stop = threading.Event()
        try:
            if interrupted is None:
                s = _wait(base, lambda s: s["phase"] == "AWAITING_APPROVAL")
            else:  # every restart holds, never moving by itself
                s = _wait(base, lambda s: s["phase"] == "PAUSED")
                assert s["recovered_from"] == interrupted and s["hold_reason"] == "recovery", s
                p = pos(s)
                time.sleep(0.2)
                s = httpx.get(f"{base}/api/status").json()
                assert s["phase"] == "PAUSED" and pos(s) == p
                restarts_held += 1
                if rng.random() < 0.2:  # killed again before anyone approved
                    interrupted = s["run_id"]
                    killed_holding += 1
                    continue
                r = httpx.post(f"{base}/api/resume", headers=auth)
                acked[r.json()["seq"]] = ""
                s = _wait(base, lambda s: s["phase"] == "AWAITING_APPROVAL")
            r = httpx.post(f"{base}/api/approve", json=approval(s), headers=auth)
            assert r.status_code == 200, r.text
            acked[r.json()["seq"]] = ""
            p0 = pos(s)
            s = _wait(base, lambda s: pos(s) != p0)  # moving
            interrupted = s["run_id"]

            _acknowledge_while_moving(base, auth, rng, acked, stop, pace_s=(0.0, 0.03), run_s=(0.05, 0.4))
        finally:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            stop.set()
        _assert_nothing_acknowledged_lost(db, acked)
    assert restarts_held == 29 and killed_holding >= 1 and len(acked) > 100


@pytest.mark.slow
def test_a_crash_at_suture_3_resumes_there_and_the_trial_counts_once(tmp_path):
    """Issue 11: killed during suture 3, the console comes back holding, shows what the trial
    did, continues at suture 3 after a new approval (the simulated world rebuilt from the
    log), and the metrics count one trial with the sutures of both parts."""
    import httpx

    db, token = tmp_path / "demo.db", "crash-resume-token"
    env = {**os.environ, "STITCH_OPERATOR_TOKEN": token}
    auth = {"Authorization": f"Bearer {token}"}

    def supervise(base, until, timeout=400):
        last = ""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            s = httpx.get(f"{base}/api/status", timeout=5.0).json()
            if until(s):
                return s
            if s["phase"] == "AWAITING_APPROVAL" and s["plan"]:
                last = httpx.post(f"{base}/api/approve", json=approval(s), headers=auth, timeout=10.0).text
            elif s["phase"] == "REVIEW":
                httpx.post(f"{base}/api/accept", headers=auth, timeout=10.0)
            elif s["phase"] == "PAUSED" and "watchdog" in s["reason"]:  # a loaded machine's lag
                httpx.post(f"{base}/api/resume", headers=auth, timeout=10.0)
            elif s["phase"] == "FAILED":  # a person fixes it by hand, as the scripted supervisor does
                httpx.post(f"{base}/api/takeover", headers=auth, timeout=10.0)
            elif s["phase"] == "TAKEN_OVER":
                httpx.post(f"{base}/api/handback", headers=auth, timeout=10.0,
                           json={"error_type": "I", "note": "fixed by hand", "choice": "done"})
            time.sleep(0.1)
        raise AssertionError(f"timed out; last status {s['phase']} suture {s['suture']}: {last}")

    proc, base = _start_demo(db, env, speed=20.0)
    op = _Operator(base, token)
    try:
        s = supervise(base, lambda s: s["suture"] == 3 and s["phase"] in MOVING_PHASES)
        first_run = s["run_id"]
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        op.close()

    proc, base = _start_demo(db, env, speed=20.0)
    op = _Operator(base, token)
    try:
        s = _wait(base, lambda s: s["paused"] and s["recovery"], timeout=60)
        rec = s["recovery"]
        assert s["recovered_from"] == first_run and rec["previous_runs"][-1] == first_run
        assert rec["sutures_finished"] == [1, 2] and rec["continues_at_suture"] == 3
        assert rec["stopped_at"]["suture"] == 3
        assert httpx.post(f"{base}/api/resume", headers=auth).status_code == 200
        s = supervise(base, lambda s: s["phase"] == "AWAITING_APPROVAL" and s["plan"], timeout=120)
        assert s["suture"] == 3  # goes on where it stopped, not at suture 1
        s = supervise(base, lambda s: s["suture"] == 4 or s["finished"])
        m = httpx.get(f"{base}/api/metrics").json()
        assert m["trial_runs"][0] == first_run and len(m["trial_runs"]) == 2
        assert m["this_run"]["trials"] == 1 and m["this_run"]["per_trial"][0]["sutures"] >= 3
    finally:
        op.close()
        proc.terminate()
        proc.wait(20)


@pytest.mark.slow
def test_kill9_cycles_of_the_real_console_during_motion_lose_nothing_and_come_back_holding(tmp_path):
    """The kill -9 cycles above with the real controller (`stitch demo`: perception, the
    simulated dVRK, real time): 10 times the console approves, moves (pauses and resumes
    acknowledged meanwhile) and is killed at a random moment of the motion; every restart
    holds without moving, every acknowledged record is in the log with its hash, the chain
    verifies."""
    import threading

    import httpx

    rng = np.random.default_rng(11)
    db, token = tmp_path / "real-cycles.db", "crash-real-token"
    env = {**os.environ, "STITCH_OPERATOR_TOKEN": token}
    auth = {"Authorization": f"Bearer {token}"}
    acked: dict[int, str] = {}
    interrupted: str | None = None
    restarts_held = 0

    def wait_moving(base, before):
        """Approve, accept a doubtful estimate, until the arms move."""
        end = time.monotonic() + 180
        while time.monotonic() < end:
            s = httpx.get(f"{base}/api/status", timeout=5.0).json()
            if s["phase"] in MOVING_PHASES and _positions(s) != before:
                return s
            if s["phase"] == "AWAITING_APPROVAL" and s["plan"]:
                r = httpx.post(f"{base}/api/approve", json=approval(s), headers=auth, timeout=10.0)
                if r.status_code == 200:
                    acked[r.json()["seq"]] = ""
            elif s["phase"] == "REVIEW":
                httpx.post(f"{base}/api/accept", headers=auth, timeout=10.0)
            elif s["phase"] == "FAILED":  # a person fixes it by hand and the trial goes on
                httpx.post(f"{base}/api/takeover", headers=auth, timeout=10.0)
            elif s["phase"] == "TAKEN_OVER":
                httpx.post(f"{base}/api/handback", headers=auth, timeout=10.0,
                           json={"error_type": "I", "note": "fixed by hand", "choice": "retry"})
            time.sleep(0.05)
        raise AssertionError(f"the arms did not move: {s['phase']}")

    for _cycle in range(10):
        proc, base = _start_demo(db, env)
        op = _Operator(base, token)
        stop = threading.Event()
        try:
            if interrupted is not None:  # every restart holds, never moving by itself
                s = _wait(base, lambda s: s["phase"] == "PAUSED", timeout=60)
                assert s["recovered_from"] == interrupted and s["hold_reason"] == "recovery", s
                p = _positions(s)
                time.sleep(0.3)
                assert _positions(httpx.get(f"{base}/api/status").json()) == p
                restarts_held += 1
                r = httpx.post(f"{base}/api/resume", headers=auth)
                assert r.status_code == 200, r.text
                acked[r.json()["seq"]] = ""
            s = _wait(base, lambda s: s["phase"] == "AWAITING_APPROVAL" and bool(s["plan"]), timeout=120)
            s = wait_moving(base, _positions(s))
            interrupted = s["run_id"]

            _acknowledge_while_moving(base, auth, rng, acked, stop, pace_s=(0.02, 0.1), run_s=(0.1, 0.6))
        finally:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            stop.set()
            op.close()
        _assert_nothing_acknowledged_lost(db, acked)
    assert restarts_held == 9 and len(acked) > 30
