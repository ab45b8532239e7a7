"""The console across a process boundary: `stitch sim-dvrk --dds` in another process, the
console on `--robot dds --camera dds` (arms and stereo images over real DDS on loopback)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from console.app import ConsoleConfig, create_app
from console.backends.dds_robot import DdsRobotConfig, connect
from console.dds_run import DdsOptions, build_dds_run
from core.robot import OperatingState
from tests.test_api import AUTH, TOKEN, approval, wait_for
from tests.test_dds_robot import _domain, _stop, start_stand_in

pytestmark = pytest.mark.slow

MOVING = ("HANDOVER", "PRE_INSERTION", "INSERTION", "THREAD_SWEEP", "EXTRACTION")


def _poses(watch) -> np.ndarray:
    return np.stack([watch.arms[a].measured_cp().T for a in ("g1", "g2")])


def test_console_drives_the_stand_in_over_dds_pauses_it_and_holds_when_it_dies(tmp_path):
    domain = _domain()
    reg = tmp_path / "registration.json"
    reach = tmp_path / "workspace.json"  # the reach a real dVRK is given by file (here the stand-in's own)
    proc = start_stand_in(domain, "--camera-hz", "5", "--registration-out", str(reg), "--workspace-out", str(reach))
    watch = None
    try:
        watch = connect(DdsRobotConfig(domain_id=domain, connect_timeout_s=60.0))  # the other process's arms
        opts = DdsOptions(domain_id=domain, registration=reg, workspace=reach, corrections=True)
        cfg = ConsoleConfig(db_path=tmp_path / "log.db", token=TOKEN, viser_port=None, presence_timeout_s=600.0,
                            allow_hosts=("testserver",),
                            record_dir=tmp_path / "rec", build_run=lambda c: build_dds_run(c, opts))
        with TestClient(create_app(cfg)) as c:
            s = wait_for(c, lambda s: s["phase"] == "AWAITING_APPROVAL", timeout=90)
            start = next(e for e in c.get("/api/events").json()["events"] if e["kind"] == "trial_start")
            assert start["data"]["workspace"] == str(reach)  # planned against the file's reach
            before = _poses(watch)
            r = c.post("/api/approve", json=approval(s, operator="dr-a"), headers=AUTH)
            assert r.status_code == 200, r.text
            end = time.monotonic() + 60
            while np.abs(_poses(watch) - before).max() < 1e-3 and time.monotonic() < end:
                if c.get("/api/status").json()["phase"] == "REVIEW":  # a doubtful estimate: go ahead
                    c.post("/api/accept", json={"operator": "dr-a"}, headers=AUTH)
                time.sleep(0.05)
            assert np.abs(_poses(watch) - before).max() >= 1e-3, "the stand-in's arms did not move"

            r = c.post("/api/pause")
            assert r.status_code == 200 and r.json()["held"], r.text
            end = time.monotonic() + 2.0  # the hold reaches the other process
            while time.monotonic() < end and not all(
                    watch.arms[a].operating_state() is OperatingState.PAUSED for a in ("g1", "g2")):
                time.sleep(0.005)
            assert all(watch.arms[a].operating_state() is OperatingState.PAUSED for a in ("g1", "g2"))
            held = _poses(watch)
            time.sleep(0.5)
            assert np.abs(_poses(watch) - held).max() < 1e-6  # nothing moves in the other process

            r = c.post("/api/resume", json={"operator": "dr-a"}, headers=AUTH)
            assert r.status_code == 200, r.text
            wait_for(c, lambda s: s["phase"] in MOVING and not s["paused"], timeout=20)
            end = time.monotonic() + 30
            while np.abs(_poses(watch) - held).max() < 1e-4 and time.monotonic() < end:
                time.sleep(0.02)
            _stop(proc)  # the robot disappears while it moves
            killed = time.monotonic()
            try:
                s = wait_for(c, lambda s: s["paused"] and "stale" in (s["hold_reason"] or ""), timeout=10)
            except AssertionError:
                evs = c.get("/api/events").json()["events"]
                raise AssertionError([(e["kind"], e["data"]) for e in evs[-8:]]) from None
            held_after = time.monotonic() - killed
            assert held_after < 1.5, f"held {held_after:.2f} s after the robot vanished"
            assert s["allowed"] and "approve" not in s["allowed"]
            stale = [e for e in c.get("/api/events").json()["events"] if e["kind"] == "console.stale_data"]
            assert stale and "hold_problem" in stale[-1]["data"]  # the lost arms could not confirm
        recs = sorted((tmp_path / "rec").glob("*/*.mcap"))  # one finished ROS 2 bag of the run
        assert len(recs) == 1
        from mcap.reader import make_reader

        with recs[0].open("rb") as f:
            summary = make_reader(f).get_summary()
        counts = {ch.topic: summary.statistics.channel_message_counts.get(cid, 0)
                  for cid, ch in summary.channels.items()}
        for topic in ("/PSM1/measured_cp", "/PSM2/jaw/measured_js", "/stereo/left/image_rect/compressed",
                      "/stitch/plan", "/stitch/events"):
            assert counts.get(topic, 0) > 0, (topic, counts)
    finally:
        if watch is not None:
            watch.close()
        _stop(proc)
