"""The dashboard and the 3D view in real headless Chromium (Playwright, Debian's chromium).

A console on a fast fake run (the real state machine) is served by uvicorn in a thread; the
test approves a suture, pauses, takes over, records an error type, hands back, checks the
state and the log, pauses once from the viser panel, and saves a screenshot.
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tests.console_fakes import FakeRun

pytestmark = [pytest.mark.browser, pytest.mark.slow]

CHROMIUM = "/usr/bin/chromium"
TOKEN = "browser-token-1234"
MOVING = re.compile("HANDOVER|PRE_INSERTION|INSERTION|THREAD_SWEEP|EXTRACTION")
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run",
        "--disable-dev-shm-usage"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _fake_view(run: FakeRun):
    from console.viewer import NeedleCircle, ViewFrame

    def view() -> ViewFrame:
        T = np.eye(4)
        T[:3, 3] = [-0.01 + run.position % 0.01, 0.0, 0.02]
        return ViewFrame(
            grippers=(("g1", T, 0.3), ("g2", np.eye(4), 0.0)),
            plan_hash=run.state.plan_hash,
            insertion=run.plan.insertion, extraction=run.plan.extraction,
            next_index=run.state.suture - 1, centreline=run.plan.centreline,
            needle=NeedleCircle(np.array([0, 0, 0.02]), np.array([0, 1.0, 0]), 0.0127,
                                np.array([0.0127, 0, 0.02]), np.array([-0.0127, 0, 0.02]), 0.0005),
            scene_points=np.random.default_rng(0).uniform(-0.03, 0.03, (2000, 3)) * [1, 1, 0.05],
            scene_version=1,
        )

    return view


@pytest.fixture
def served(tmp_path):
    import uvicorn

    from console.app import ConsoleConfig, RunBundle, create_app

    run = FakeRun(step_delay_s=0.02, ticks_per_subtask=1000)
    port, vport = _free_port(), _free_port()
    cfg = ConsoleConfig(
        db_path=tmp_path / "log.db", token=TOKEN, viser_port=vport,
        build_run=lambda _c: RunBundle(run=run, hold=lambda: run.request_pause("shutdown"),
                                       sim_time=lambda: run.t, view=_fake_view(run)),
    )
    server = uvicorn.Server(uvicorn.Config(create_app(cfg), host="127.0.0.1", port=port,
                                           log_level="warning"))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    end = time.monotonic() + 20
    while not server.started:
        assert time.monotonic() < end and th.is_alive(), "console did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}", run
    server.should_exit = True
    th.join(10)


@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="needs Debian's chromium")
def test_supervise_from_the_browser(served, tmp_path):
    from playwright.sync_api import expect, sync_playwright

    base, run = served
    expect.set_options(timeout=20000)  # two shared cores: be patient, not flaky
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        page = browser.new_page(viewport={"width": 1400, "height": 1500})
        page.set_default_timeout(20000)
        page.on("console", lambda m: print("console:", m.type, m.text))
        page.on("pageerror", lambda e: print("pageerror:", e))
        page.goto(f"{base}/#token={TOKEN}")
        expect(page.locator("#conn")).to_have_text("live")
        expect(page.locator("#role")).to_have_text("operator")
        assert "token=" not in page.url  # the token left the address bar
        expect(page.locator("#phase")).to_have_text("AWAITING_APPROVAL")
        expect(page.locator("#suture")).to_have_text("1 of 2")

        page.fill("#operator", "dr-b")
        page.click("#approve")
        expect(page.locator("#message")).to_contain_text("approve: ")
        expect(page.locator("#message")).not_to_contain_text("refused")
        expect(page.locator("#phase")).to_have_text("PRE_INSERTION")
        page.click("#pause")
        expect(page.locator("#pause-ack")).to_contain_text("PAUSED")
        expect(page.locator("#phase")).to_have_text("PAUSED")
        page.click("#takeover")
        expect(page.locator("#phase")).to_have_text("TAKEN_OVER")
        page.check("input[name=error_type][value=T]")
        page.fill("#note", "thread caught on g2")
        page.select_option("#choice", "retry")
        page.click("#handback")
        expect(page.locator("#phase")).to_have_text("AWAITING_APPROVAL")
        expect(page.locator("#hold")).to_contain_text("waiting for approval")

        log = page.locator("#events tbody tr[data-kind=handback]")
        expect(log).to_have_count(1)
        expect(log).to_contain_text('"error_type":"T"')
        expect(log).to_contain_text("thread caught on g2")
        approval = page.locator("#events tbody tr[data-kind='console.approval']")
        expect(approval).to_have_count(1)
        expect(approval).to_contain_text('"operator":"dr-b"')  # who approved, in the log
        expect(page.locator("#verify")).to_contain_text("chain ok")
        # the dashboard kept the operator present all along: no watchdog hold
        expect(page.locator("#events tbody tr[data-kind='console.watchdog']")).to_have_count(0)

        # The 3D view (viser, in the iframe): it loads and its panel's Pause reaches the robot.
        frame = page.frame_locator("#viser")
        expect(frame.locator("canvas").first).to_be_visible(timeout=60000)
        page.click("#approve")
        expect(page.locator("#phase")).to_have_text(MOVING)
        frame.get_by_role("button", name="PAUSE (robot holds)").click(timeout=60000)
        expect(page.locator("#phase")).to_have_text("PAUSED", timeout=30000)
        expect(page.locator("#events tbody tr[data-kind='console.pause_request']").first
               ).to_contain_text("viser:")
        time.sleep(1.0)  # let the scene draw before the picture
        shot = tmp_path / "dashboard.png"
        page.screenshot(path=str(shot), full_page=True)
        assert shot.stat().st_size > 20000
        keep = Path(os.environ.get("STITCH_SCREENSHOT_DIR", "out"))
        keep.mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, keep / "console-dashboard.png")
        browser.close()
    assert run.motions and all(ok for _, ok in run.motions)
