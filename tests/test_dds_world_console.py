"""A whole suture across a process boundary with the simulator's task physics in the other
process: `stitch sim-dvrk --dds` runs SimWorld, the console (`--robot dds --camera dds`) gets
a RemoteWorld, and the suture's outcomes in the console's log are the ones the stand-in's
physics printed. And a stand-in whose task world stops answering holds the run with a reason."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import pytest
from fastapi.testclient import TestClient

from console.app import ConsoleConfig, create_app
from console.backends.dds_robot import DdsRobotConfig, connect
from console.dds_run import DdsOptions, build_dds_run
from core.robot import OperatingState
from tests.test_api import AUTH, TOKEN, approval, wait_for
from tests.test_dds_robot import ROOT, _domain, _stop, start_stand_in

pytestmark = pytest.mark.slow


class _Output:
    """The stand-in's stdout, read on a thread (so its pipe never fills)."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def json_after(self, prefix: str) -> list[dict]:
        return [json.loads(s[len(prefix):]) for s in self.lines if s.startswith(prefix)]

    def wait_for(self, text: str, timeout: float) -> None:
        end = time.monotonic() + timeout
        while not any(text in s for s in self.lines):
            assert time.monotonic() < end, f"the stand-in never said {text!r}: {self.lines[-5:]}"
            time.sleep(0.05)


def _config(tmp_path, opts: DdsOptions) -> ConsoleConfig:
    return ConsoleConfig(db_path=tmp_path / "log.db", token=TOKEN, viser_port=None, presence_timeout_s=900.0,
                         allow_hosts=("testserver",), build_run=lambda c: build_dds_run(c, opts))


def _events(c) -> list[dict]:
    return c.get("/api/events", params={"limit": 10000}).json()["events"]


def _resumed_after_a_stale_hold(c, stale: list[str]) -> bool:
    """Two processes share this machine's cores with the console's perception: a starved
    stand-in can miss its feed deadline, and the console then holds as it must
    (``console.stale_data`` / ``console.stale_world``). The surgeon resumes (and approves
    again): True, at most twice per test; any other pause is left to fail the test."""
    if len(stale) >= 2:
        return False
    s = wait_for(c, lambda s: s["machine_phase"] == "PAUSED", timeout=20)
    if not any(e["kind"] in ("console.stale_data", "console.stale_world") for e in _events(c)[-4:]):
        return False
    stale.append(s["hold_reason"])
    r = c.post("/api/resume", json={"operator": "dr-a"}, headers=AUTH)
    assert r.status_code == 200, r.text
    return True


def test_a_whole_suture_across_processes_has_the_stand_ins_physics(tmp_path):
    domain = _domain()
    reg = tmp_path / "registration.json"
    proc = start_stand_in(domain, "--camera-hz", "5", "--registration-out", str(reg))
    out = _Output(proc)
    try:
        out.wait_for("on DDS domain", 120)
        opts = DdsOptions(domain_id=domain, registration=reg, corrections=True, task_world="sim",
                          connect_timeout_s=60.0)
        with TestClient(create_app(_config(tmp_path, opts))) as c:
            t0 = time.monotonic()
            handbacks, stale = [], []
            while True:
                evs = _events(c)
                if any(e["kind"] == "suture_done" and e["data"]["index"] == 1 for e in evs):
                    break
                assert time.monotonic() - t0 < 900, [(e["kind"], e["data"]) for e in evs[-10:]]
                s = c.get("/api/status").json()
                if s["paused"] and _resumed_after_a_stale_hold(c, stale):
                    continue
                assert not s["paused"], (s["hold_reason"], [(e["kind"], e["data"]) for e in _events(c)[-6:]])
                if s["phase"] == "AWAITING_APPROVAL":
                    r = c.post("/api/approve", json=approval(s, operator="dr-a"), headers=AUTH)
                    assert r.status_code in (200, 409), r.text  # 409: the status moved on meanwhile
                elif s["phase"] == "REVIEW":  # a doubtful estimate: go ahead
                    c.post("/api/accept", json={"operator": "dr-a"}, headers=AUTH)
                elif s["phase"] == "FAILED":  # the surgeon takes over and does the step by hand
                    evs = _events(c)  # (the failure is logged with the transition to FAILED)
                    failures = [e["data"] for e in evs if e["kind"] == "failure"]
                    assert failures, [(e["kind"], e["data"]) for e in evs[-10:]]
                    failure = failures[-1]
                    assert c.post("/api/takeover", json={"operator": "dr-a"}, headers=AUTH).status_code == 200
                    wait_for(c, lambda s: s["phase"] == "TAKEN_OVER", timeout=20)
                    r = c.post("/api/handback", json={"operator": "dr-a", "error_type": failure["error_type"],
                                                      "choice": "done"}, headers=AUTH)
                    assert r.status_code == 200, r.text
                    handbacks.append({"phase": failure["subtask"], "suture": 1, "choice": "done"})
                time.sleep(0.2)
            print(f"suture 1 across processes in {time.monotonic() - t0:.0f} s, take-overs {handbacks}, "
                  f"stale holds {stale}")
            evs = _events(c)
        start = next(e for e in evs if e["kind"] == "trial_start")["data"]
        assert start["robot"] == "dds" and start["world"] == "sim-dvrk"
        # Every subtask outcome the console logged is a report the other process's physics
        # made and printed, in the same order, with the same measured values.
        ours = [(e["data"]["name"], e["data"]["outcome"], e["data"]["measured"]) for e in evs if e["kind"] == "subtask"]
        theirs = [(r["phase"], r["failure"][1] if r["failure"] else "ok", r["measured"])
                  for r in out.json_after("sim-dvrk: world report ")]
        print("\n".join(f"  {name}: {outcome} {measured}" for name, outcome, measured in ours))
        assert ours and ours == theirs[:len(ours)]
        assert any(m for _, _, m in ours), "no subtask measured anything: not the simulator's physics"
        assert out.json_after("sim-dvrk: world correction ") == handbacks  # each take-over, corrected there
        truths = [e["data"]["truth"] for e in evs if e["kind"] == "needle_estimate" and e["data"]["success"]]
        assert truths and all("tip_err_mm" in t for t in truths)  # scored by the stand-in's ground truth
        done = next(e for e in evs if e["kind"] == "suture_done" and e["data"]["index"] == 1)["data"]
        assert done["success"] is True
    finally:
        _stop(proc)


# A stand-in whose task world can be stopped from its stdin (the arms and camera go on).
_STOPPABLE = """
import sys
from console.commands.sim_dvrk import StandIn
from console.files import load_scenario, write_json
s = StandIn(load_scenario(None), int(sys.argv[1]), "", "stereo", 5.0)
write_json(sys.argv[2], {n: T.tolist() for n, T in s.T_left_base().items()})
s.start()
print("ready", flush=True)
for line in sys.stdin:
    if line.strip() == "stop-world":
        s.world_server.close()
        print("world stopped", flush=True)
    elif line.strip() == "start-world":
        s.world_server.start()
        print("world started", flush=True)
"""


def test_a_task_world_that_stops_answering_holds_the_run_with_the_reason(tmp_path):
    domain = _domain()
    reg = tmp_path / "registration.json"
    proc = subprocess.Popen([sys.executable, "-c", _STOPPABLE, str(domain), str(reg)], cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out = _Output(proc)
    watch = None
    try:
        out.wait_for("ready", 120)
        watch = connect(DdsRobotConfig(domain_id=domain, connect_timeout_s=60.0))
        opts = DdsOptions(domain_id=domain, registration=reg, corrections=True, task_world="sim",
                          connect_timeout_s=60.0, world_timeout_s=2.0)
        with TestClient(create_app(_config(tmp_path, opts))) as c:
            s = wait_for(c, lambda s: s["phase"] == "AWAITING_APPROVAL", timeout=120)
            proc.stdin.write("stop-world\n")
            proc.stdin.flush()
            out.wait_for("world stopped", 10)
            r = c.post("/api/approve", json=approval(s, operator="dr-a"), headers=AUTH)
            assert r.status_code == 200, r.text
            s = wait_for(c, lambda s: s["paused"] or s["phase"] in ("REVIEW", "FAILED"), timeout=120)
            if s["phase"] == "REVIEW":  # the estimate needs a look first; going ahead asks the world
                c.post("/api/accept", json={"operator": "dr-a"}, headers=AUTH)
            elif s["phase"] == "FAILED":  # no needle found (nothing asked the world): the hand-back does
                c.post("/api/takeover", json={"operator": "dr-a"}, headers=AUTH)
                c.post("/api/handback", json={"operator": "dr-a", "error_type": "M", "choice": "retry"},
                       headers=AUTH)
            s = wait_for(c, lambda s: s["paused"] and "task world" in (s["hold_reason"] or ""), timeout=60)
            assert "the task world does not answer" in s["hold_reason"], s["hold_reason"]
            assert "did not answer" in s["hold_reason"]
            assert "approve" not in s["allowed"]  # a watchdog pause: resume, then a fresh approval
            evs = _events(c)
            stale = [e for e in evs if e["kind"] == "console.stale_world"]
            assert stale and "stitch sim-dvrk" in stale[-1]["data"]["reason"]
            assert not any(e["kind"] == "subtask" for e in evs)  # no outcome without the world
            assert not any(e["kind"] == "console.error" for e in evs)  # a hold, not a broken run
            end = time.monotonic() + 3.0  # the hold reached the other process's arms
            while time.monotonic() < end and not all(
                    watch.arms[a].operating_state() is OperatingState.PAUSED for a in ("g1", "g2")):
                time.sleep(0.01)
            assert all(watch.arms[a].operating_state() is OperatingState.PAUSED for a in ("g1", "g2"))

            proc.stdin.write("start-world\n")  # it answers again: resume and approve, the run goes on
            proc.stdin.flush()
            out.wait_for("world started", 10)
            assert c.post("/api/resume", json={"operator": "dr-a"}, headers=AUTH).status_code == 200
            s = wait_for(c, lambda s: s["phase"] == "AWAITING_APPROVAL", timeout=20)
            assert c.post("/api/approve", json=approval(s, operator="dr-a"), headers=AUTH).status_code == 200
            end, starved = time.monotonic() + 180, []
            while not any(e["kind"] == "needle_estimate" and e["data"]["truth"] for e in _events(c)[len(evs):]):
                s = c.get("/api/status").json()
                if s["paused"] and _resumed_after_a_stale_hold(c, starved):
                    continue
                assert not s["paused"], (s["hold_reason"], [(e["kind"], e["data"]) for e in _events(c)[-6:]])
                if s["phase"] == "REVIEW":
                    c.post("/api/accept", json={"operator": "dr-a"}, headers=AUTH)
                elif s["phase"] == "AWAITING_APPROVAL":  # (after a stale hold's resume)
                    c.post("/api/approve", json=approval(s, operator="dr-a"), headers=AUTH)
                assert time.monotonic() < end, "the world answered no estimate after it came back"
                time.sleep(0.2)
    finally:
        if watch is not None:
            watch.close()
        _stop(proc)
