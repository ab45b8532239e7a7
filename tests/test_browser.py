"""The dashboard and the 3D panel in real headless Chromium (Playwright, Debian's chromium).

Consoles are served by uvicorn in a thread: on a fast fake run (the real state machine) for
the states, the controls and the 3D panel, and on the real run (controller, perception,
simulated dVRK) for the live camera. Screenshots of every state are kept as artefacts
(``STITCH_SCREENSHOT_DIR``, else the test's tmp dir); the README's picture of the dashboard
mid-suture is written to ``docs/dashboard.png`` when ``STITCH_UPDATE_DOCS=1``.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import socket
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import cv2
import numpy as np
import pytest

from tests.console_fakes import FakeRun
from tests.test_api import approval

pytestmark = [pytest.mark.browser, pytest.mark.slow,
              pytest.mark.skipif(not Path("/usr/bin/chromium").exists(), reason="needs Debian's chromium")]

CHROMIUM = "/usr/bin/chromium"
TOKEN = "browser-token-1234"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run",
        "--disable-dev-shm-usage"]
MOVING = ("HANDOVER", "PRE_INSERTION", "INSERTION", "THREAD_SWEEP", "EXTRACTION")
REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def _serve(cfg: Any, port: int | None = None) -> Iterator[tuple[str, Any, threading.Thread]]:
    import uvicorn

    from console.app import create_app

    port = port or _free_port()
    app = create_app(cfg)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    end = time.monotonic() + 60
    while not server.started:
        assert time.monotonic() < end and th.is_alive(), "console did not start"
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}", server, th
    finally:
        server.should_exit = True
        th.join(10)


def _fake_cfg(tmp_path: Path, run: FakeRun, viser: bool = False, **kw: Any) -> Any:
    from console.app import ConsoleConfig, RunBundle

    view = _fake_view(run) if viser else None
    return ConsoleConfig(
        db_path=tmp_path / "log.db", token=TOKEN, viser_port=_free_port() if viser else None,
        build_run=lambda _c: RunBundle(run=run, hold=run.hold,
                                       sim_time=lambda: run.t, view=view), **kw)


def _fake_view(run: FakeRun) -> Callable[[], Any]:
    from console.viewer import NeedleCircle, ViewFrame

    def view() -> ViewFrame:
        T = np.eye(4)
        T[:3, 3] = [-0.01 + run.position % 0.01, 0.0, 0.02]
        return ViewFrame(
            grippers=(("g1", T, 0.3), ("g2", np.eye(4), 0.0)),
            plan_hash=run.state.plan_hash, suture_hash=run.hash_for(run.state.suture),
            insertion=run.plan.insertion, extraction=run.plan.extraction,
            next_index=run.state.suture - 1, centreline=run.plan.centreline,
            needle=NeedleCircle(np.array([0, 0, 0.02]), np.array([0, 1.0, 0]), 0.0127,
                                np.array([0.0127, 0, 0.02]), np.array([-0.0127, 0, 0.02]), 0.0005),
            scene_points=np.random.default_rng(0).uniform(-0.03, 0.03, (2000, 3)) * [1, 1, 0.05],
            scene_version=1,
        )

    return view


@pytest.fixture
def shots(tmp_path: Path) -> Callable[[Any, str], Path]:
    keep = Path(os.environ.get("STITCH_SCREENSHOT_DIR", tmp_path / "screens"))
    keep.mkdir(parents=True, exist_ok=True)

    def shot(page: Any, name: str) -> Path:
        p = keep / f"{name}.png"
        page.screenshot(path=str(p))
        assert p.stat().st_size > 10000
        return p

    return shot


@contextlib.contextmanager
def _browser() -> Iterator[Any]:
    from playwright.sync_api import expect, sync_playwright

    expect.set_options(timeout=20000)  # two shared cores: be patient, not flaky
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        try:
            yield browser
        finally:
            browser.close()


def _page(browser: Any, url: str, w: int = 1366, h: int = 768) -> Any:
    page = browser.new_page(viewport={"width": w, "height": h})
    page.set_default_timeout(20000)
    page.on("pageerror", lambda e: print("pageerror:", e))
    page.goto(url)
    return page


def _events(base: str) -> list[dict[str, Any]]:
    import httpx

    return httpx.get(f"{base}/api/events?limit=10000").json()["events"]


def _above_the_fold(page: Any, h: int) -> None:
    for sel in ("#banner", "#pause", "#cam-box", "#review", "#approve"):
        box = page.locator(sel).bounding_box()
        assert box is not None and box["y"] >= 0 and box["y"] + box["height"] <= h + 1, (sel, box, h)


def _small(png: bytes) -> np.ndarray:
    """A downsampled grey picture: 16 x 16 px blocks average the sensor noise away."""
    g = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE).astype(float)
    h, w = g.shape[0] // 16, g.shape[1] // 16
    return g[: h * 16, : w * 16].reshape(h, 16, w, 16).mean(axis=(1, 3))


def _panel_input(page: Any, label: str) -> Any:
    return page.locator(f"xpath=//label[normalize-space()='{label}']/ancestor::div[2]//input")


def _since_pause(base: str) -> list[tuple]:
    evs = _events(base)
    last = max((e["seq"] for e in evs if e["kind"] == "pause"), default=0)
    return [(e["seq"], e["kind"], {k: v for k, v in e["data"].items() if k in ("source", "to", "reason", "error")})
            for e in evs if e["seq"] >= last]


def test_panel_pause_is_fast_and_resume_is_never_followed_by_a_pause(tmp_path):
    """The 3D panel: masked token; PAUSE held within 200 ms of the press; Resume from the panel
    is never followed by a pause nobody asked for (five cycles)."""
    from playwright.sync_api import expect

    run = FakeRun(step_delay_s=0.02, ticks_per_subtask=100000)
    holds: list[tuple[float, str]] = []
    request_pause = run.request_pause
    run.request_pause = lambda src: (holds.append((time.time(), src)), request_pause(src))[1]  # type: ignore[method-assign]
    cfg = _fake_cfg(tmp_path, run, viser=True)
    import httpx

    with _serve(cfg) as (base, _server, _th), _browser() as browser:
        auth = {"Authorization": f"Bearer {TOKEN}"}
        end = time.monotonic() + 20
        while httpx.get(f"{base}/api/status").json()["phase"] != "AWAITING_APPROVAL":
            assert time.monotonic() < end
            time.sleep(0.05)
        vport = httpx.get(f"{base}/api/config").json()["viser_port"]
        # The panel as a surgeon meets it: in the dashboard's iframe, the dashboard live beside it.
        dash = _page(browser, f"{base}/#token={TOKEN}", 1366, 768)
        dash.locator("#viser").scroll_into_view_if_needed()
        end = time.monotonic() + 20
        while not any(f.url.startswith(f"http://127.0.0.1:{vport}") for f in dash.frames):
            assert time.monotonic() < end, "the 3D view's iframe did not load"
            time.sleep(0.1)
        page = next(f for f in dash.frames if f.url.startswith(f"http://127.0.0.1:{vport}"))
        pause_btn = page.get_by_role("button", name="PAUSE (robot holds)")
        expect(pause_btn).to_be_visible(timeout=60000)
        token = _panel_input(page, "Operator token").element_handle(timeout=60000)
        token.fill(TOKEN)
        assert token.evaluate("e => getComputedStyle(e).webkitTextSecurity") == "disc"  # masked
        expect(page.get_by_text("Role: operator")).to_be_visible()  # the panel is the operator now
        # its buttons follow the run: Approve names the suture shown, Resume waits for a pause
        expect(page.get_by_role("button", name="Approve suture 1 of 2")).to_be_enabled()
        expect(page.get_by_role("button", name="Resume")).to_be_disabled()
        expect(page.get_by_role("button", name="Accept estimate")).to_be_disabled()
        s = httpx.get(f"{base}/api/status").json()
        assert httpx.post(f"{base}/api/approve", json=approval(s), headers=auth).status_code == 200
        page.evaluate("""() => { window.__down = [];
            document.addEventListener('pointerdown', () => window.__down.push(Date.now()), true); }""")
        latencies = []
        for cycle in range(5):
            end = time.monotonic() + 20
            while httpx.get(f"{base}/api/status").json()["phase"] not in MOVING:
                assert time.monotonic() < end, "not moving"
                time.sleep(0.05)
            n0 = len(holds)
            pause_btn.click()
            end = time.monotonic() + 10
            while not any(src.startswith("viser:") for _, src in holds[n0:]):
                assert time.monotonic() < end, "the panel's pause never reached the robot"
                time.sleep(0.002)
            t_held = next(t for t, src in holds[n0:] if src.startswith("viser:"))
            t_down = page.evaluate("() => window.__down[window.__down.length - 1]") / 1000.0
            latencies.append(t_held - t_down)
            end = time.monotonic() + 10
            while not httpx.get(f"{base}/api/status").json()["paused"]:
                assert time.monotonic() < end
                time.sleep(0.02)
            page.get_by_role("button", name="Resume").click()
            end = time.monotonic() + 10
            while httpx.get(f"{base}/api/status").json()["phase"] not in MOVING:
                # (seen once in CI: say what the log holds since this cycle's pause, to tell a
                # dropped panel click from a refused or re-paused resume)
                assert time.monotonic() < end, f"cycle {cycle}: resume did not move: {_since_pause(base)}"
                time.sleep(0.02)
            time.sleep(0.5)  # a replayed or lingering pause lands at the first step after resume
            evs = _events(base)
            last_resume = max(e["seq"] for e in evs if e["kind"] == "resume")
            late = [e for e in evs if e["seq"] > last_resume and e["kind"] in ("pause", "console.pause_request")]
            assert not late, f"cycle {cycle}: a pause followed the resume: {late}"
            assert httpx.get(f"{base}/api/status").json()["phase"] in MOVING
        print("panel PAUSE press-to-hold (ms):", [round(1000 * x) for x in latencies])
        assert max(latencies) < 0.2, latencies


def test_dashboard_states_controls_and_offline(tmp_path, shots):
    """The banner in every state (WAITING FOR YOU, AUTONOMOUS, PAUSED and clear again on
    resume, TAKEN OVER, FINISHED, OFFLINE after the server dies); approve from the plan review;
    a wrong-token tab never has Approve enabled; hand-back clears its form; one message per
    result; banner, camera, plan review and PAUSE above the fold at 1366x768 and 1920x1080."""
    from playwright.sync_api import expect

    run = FakeRun(step_delay_s=0.02, ticks_per_subtask=1000)
    with _serve(_fake_cfg(tmp_path, run)) as (base, server, th), _browser() as browser:
        page = _page(browser, f"{base}/#token={TOKEN}")
        banner = page.locator("#banner-state")
        expect(page.locator("#role")).to_have_text("operator")
        assert "token=" not in page.url  # the token left the address bar
        expect(banner).to_have_text("WAITING FOR YOU")
        expect(page.locator("#approve")).to_have_text("Approve suture 1 of 2")
        expect(page.locator("#approve")).to_be_enabled()
        expect(page.locator("#review-title")).to_have_text("Plan review: suture 1 of 2")
        expect(page.locator("#subtasks li[data-phase=PRE_INSERTION]")).to_have_attribute("data-state", "next")
        _above_the_fold(page, 768)
        shots(page, "waiting-1366x768")
        page.set_viewport_size({"width": 1920, "height": 1080})
        _above_the_fold(page, 1080)
        shots(page, "waiting-1920x1080")
        page.set_viewport_size({"width": 1366, "height": 768})
        page.focus("#approve")  # Space pauses, even with the focus on Approve, and never approves
        page.keyboard.press("Space")
        expect(banner).to_have_text("PAUSED")
        assert not any(e["kind"] == "approval" for e in _events(base))
        page.click("#resume")
        expect(banner).to_have_text("WAITING FOR YOU")

        # Other tabs: no token, and a wrong one. Neither ever shows Approve enabled.
        observer = _page(browser, f"{base}/")
        wrong = _page(browser, f"{base}/#token=not-the-token")
        expect(wrong.locator("#role")).to_have_text("observer (wrong token)")
        for tab, why in ((observer, "type the operator token"), (wrong, "not accepted")):
            expect(tab.locator("#banner-state")).to_have_text("WAITING FOR YOU")
            expect(tab.locator("#approve")).to_be_disabled()
            assert why in tab.locator("#approve").get_attribute("title")
            expect(tab.locator("#pause")).to_be_enabled()
        shots(wrong, "wrong-token")

        page.fill("#operator", "dr-b")
        page.click("#approve")
        expect(banner).to_have_text("AUTONOMOUS")
        expect(page.locator("#message")).to_contain_text("Approve suture 1 of 2: done, now Pre-insertion alignment")
        expect(page.locator("#phase")).to_have_text("Pre-insertion alignment")
        expect(page.locator("#subtasks li[data-phase=PRE_INSERTION]")).to_have_attribute("data-state", "current")
        expect(wrong.locator("#banner-state")).to_have_text("AUTONOMOUS")  # every tab tells the truth
        shots(page, "autonomous")
        page.click("#pause")
        expect(banner).to_have_text("PAUSED")
        expect(page.locator("#pause-ack")).to_contain_text("Robot holding")
        expect(page.locator("#resume")).to_be_enabled()
        shots(page, "paused")
        page.click("#resume")
        expect(banner).to_have_text("AUTONOMOUS")  # the red banner clears on resume
        expect(page.locator("#pause-ack")).to_have_text("")  # and so does the acknowledgement
        expect(page.locator("#banner")).not_to_have_class("banner b-paused")
        page.click("#takeover")
        expect(banner).to_have_text("TAKEN OVER")
        # a voluntary take-over: the subtask is taken over, not failed, and everything names it
        expect(page.locator("#subtasks li[data-phase=PRE_INSERTION]")).to_have_attribute("data-state", "taken over")
        expect(page.locator("#banner-detail")).to_contain_text("Pre-insertion alignment taken over by a person")
        expect(page.locator("#choice-retry")).to_have_text("retry pre-insertion alignment")
        expect(page.locator("#handback")).to_be_disabled()  # what failed? then what?
        assert "choose what failed" in page.locator("#handback").get_attribute("title")
        page.check("input[name=error_type][value=T]")
        page.fill("#note", "thread caught on g2")
        page.select_option("#choice", "retry")
        expect(page.locator("#handback")).to_be_enabled()
        shots(page, "taken-over")
        page.click("#handback")
        expect(banner).to_have_text("WAITING FOR YOU")
        expect(page.locator("#message")).to_have_text(
            re.compile(r"^\d\d:\d\d:\d\d Hand back: done, now Waiting for your approval$"))
        assert page.locator("input[name=error_type]:checked").count() == 0  # the form is blank again
        assert page.input_value("#note") == "" and page.input_value("#choice") in ("", None)
        expect(page.locator("#strip span").first).to_contain_text("corrected")
        log = page.locator("#events tbody tr[data-kind=handback]")
        expect(log).to_have_count(1)
        expect(log).to_contain_text('"error_type":"T"')
        expect(page.locator("#events tbody tr[data-kind='console.approval']")).to_contain_text('"operator":"dr-b"')
        expect(page.locator("#verify")).to_have_text(
            re.compile(r"^chain ok · \d+ records · [1-9]\d* signed heads · head [0-9a-f]{12}$"))
        expect(page.locator("#events tbody tr[data-kind='console.watchdog']")).to_have_count(0)

        # A second take-over, typed A: both reach the metrics, as corrections and in the rows
        expect(page.locator("#approve")).to_be_enabled()
        page.click("#approve")
        expect(banner).to_have_text("AUTONOMOUS")
        page.click("#takeover")
        expect(banner).to_have_text("TAKEN OVER")
        page.check("input[name=error_type][value=A]")
        page.select_option("#choice", "retry")
        page.click("#handback")
        expect(banner).to_have_text("WAITING FOR YOU")
        metric = lambda key, col: page.locator(f"#metrics-table tr[data-metric='{key}'] td").nth(col)  # noqa: E731
        expect(metric("corrections", 1)).to_have_text("2")  # this trial: two corrections
        expect(metric("errors.total", 1)).to_have_text("0")  # both corrected
        expect(metric("errors.T", 2)).to_have_text("1")  # autonomous: the first take-over's T
        expect(metric("errors.A", 3)).to_have_text("1")  # +1: the second's A
        expect(metric("corrections", 3)).to_have_text("1")
        expect(metric("errors.total", 4)).to_have_text("0")  # +2: both corrected
        expect(metric("errors_by.surgeon", 2)).to_have_text("1")
        expect(metric("corrections_by.surgeon.T", 1)).to_have_text("1")  # this trial: each type named
        expect(metric("corrections_by.surgeon.A", 1)).to_have_text("1")
        shots(page, "metrics-after-two-take-overs")

        page.once("dialog", lambda d: d.accept())
        page.click("#abort")
        expect(banner).to_have_text("FINISHED")
        expect(page.locator("#review-title")).to_have_text("Plan review: the trial has ended")  # no plan lingers
        expect(page.locator("#approve")).to_have_text("Approve")
        shots(page, "finished")

        server.should_exit = True  # the console dies
        th.join(10)
        expect(banner).to_have_text("OFFLINE - USE THE HARDWARE E-STOP", timeout=5000)
        for b in page.locator("button[data-cmd]").all():
            expect(b).to_be_disabled()
        expect(page.locator("#pause")).to_be_enabled()
        page.click("#pause")
        expect(page.locator("#pause-ack")).to_contain_text("NOT ACKNOWLEDGED")
        expect(page.locator("#pause-ack")).to_contain_text("retrying")
        expect(page.locator("#pause-ack")).to_contain_text("HARDWARE E-STOP")
        for card in ("#review", "#progress", "#controls", "#state", "#failures", "#metrics", "#log"):
            expect(page.locator(card)).to_have_class(re.compile(r"\bstale\b"))  # not what is now
        shots(page, "offline")
        for tab in (observer, wrong):
            expect(tab.locator("#banner-state")).to_have_text("OFFLINE - USE THE HARDWARE E-STOP")
    assert run.motions and all(ok for _, ok in run.motions)


def _cam(page: Any) -> tuple[int, np.ndarray]:
    seq = int(page.locator("#cam").get_attribute("data-seq"))
    return seq, _small(page.locator("#cam").screenshot())


def _wait_seq_change(page: Any, seq: int, timeout_s: float) -> int:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        now = int(page.locator("#cam").get_attribute("data-seq"))
        if now != seq:
            return now
        time.sleep(0.05)
    raise AssertionError(f"the camera stayed at frame {seq}")


def test_live_camera_on_the_real_run(tmp_path, shots):
    """On the real run: the plan review's numbers, approval from it, the live frame changing
    while the arms move and frozen while paused, the banner clearing on resume; the README's
    picture of the dashboard mid-suture."""
    from playwright.sync_api import expect

    from console.app import ConsoleConfig

    from core.scenario import ErrorsConfig, Scenario

    # an exact world: this test is about what the page shows, not about the physics' failures
    cfg = ConsoleConfig(db_path=tmp_path / "log.db", token=TOKEN, viser_port=None, speed=2.0,
                        scenario=Scenario(errors=ErrorsConfig.off()))
    with _serve(cfg) as (base, _server, _th), _browser() as browser:
        page = _page(browser, f"{base}/#token={TOKEN}")
        banner = page.locator("#banner-state")
        expect(banner).to_have_text("WAITING FOR YOU", timeout=60000)
        expect(page.locator("#review-body")).to_contain_text("Thread length d")
        for row in ("Wound width W", "Insertion depth", "Tool to bite point", "Plan fit"):
            cell = page.locator("#review-body tr", has_text=row).locator("td").nth(1)
            expect(cell).to_contain_text("mm")
        expect(page.locator("#cam")).not_to_have_attribute("data-seq", "-1")  # the planning frame
        shots(page, "real-waiting")
        import httpx

        def arms() -> np.ndarray:
            robot = httpx.get(f"{base}/api/status").json()["robot"]
            p = [robot[a]["position_left_m"] for a in ("g1", "g2")]
            return np.full((2, 3), np.nan) if None in p else np.array(p, float)

        before = arms()
        page.click("#approve")  # from the plan review
        expect(banner).not_to_have_text("WAITING FOR YOU")  # the approval took (a review may follow)
        end = time.monotonic() + 60  # the needle estimate first, then the arms move
        while not np.nanmax(np.abs(arms() - before), initial=0.0) >= 1e-3:
            assert time.monotonic() < end, "the arms did not move"
            if page.locator("#accept").is_enabled():  # a doubtful estimate: the surgeon accepts it
                page.click("#accept")
            time.sleep(0.1)
        _, first = _cam(page)
        seqs, t0 = [], time.monotonic()
        while time.monotonic() - t0 < 3.0:
            seqs.append(int(page.locator("#cam").get_attribute("data-seq")))
            time.sleep(0.1)
        _, last = _cam(page)
        rate = (len(set(seqs)) - 1) / 3.0
        print(f"dashboard frames during motion: {rate:.1f} per second, seqs {seqs}")
        assert rate >= 2.0, seqs  # a new picture every few hundred ms (the live camera test's floor on a loaded machine)
        diff = np.abs(last - first).max()
        assert diff > 8.0, f"the picture does not change while the arms move (max {diff:.1f})"
        expect(banner).to_have_text("AUTONOMOUS")
        pic = shots(page, "real-mid-suture")
        if os.environ.get("STITCH_UPDATE_DOCS") == "1":
            (REPO / "docs").mkdir(exist_ok=True)
            shutil.copy(pic, REPO / "docs" / "dashboard.png")

        page.click("#pause")
        expect(banner).to_have_text("PAUSED")
        time.sleep(0.6)  # a frame already on its way may still land
        seq_p, pic_p = _cam(page)
        time.sleep(1.5)
        seq_q, pic_q = _cam(page)
        assert seq_q == seq_p, "new frames while paused"
        assert np.abs(pic_q - pic_p).max() < 2.0
        shots(page, "real-paused")
        page.click("#resume")
        end = time.monotonic() + 30  # the red banner clears; a re-measured estimate may ask for review
        while (text := banner.text_content()) != "AUTONOMOUS":  # read once: it may change between reads
            assert time.monotonic() < end, (text, {
                k: v for k, v in httpx.get(f"{base}/api/status").json().items() if k in ("phase", "reason", "allowed")})
            assert text in ("PAUSED", "WAITING FOR YOU"), text
            if page.locator("#accept").is_enabled():
                page.click("#accept")
            time.sleep(0.1)
        _wait_seq_change(page, seq_q, 10)


class _FailingRun(FakeRun):
    """The fake run whose first insertion fails as the task world would report it."""

    failed = False

    def step(self):
        s = self.state
        if s.phase.value == "INSERTION" and not self.failed and not self.held:
            from core.control import machine as m
            from core.events import event

            self.failed = True
            self.t += self.tick_s
            measured = {"bite_depth_mm": 0.8, "entry_offset_mm": 2.4}
            self.state, ev = m.fail(s, self.t, "I", "bite too shallow (0.8 mm < 2.0 mm)")
            return [event(self.t, "subtask", name="INSERTION", suture=s.suture, outcome="bite too shallow",
                          duration_s=1.0, measured=measured),
                    event(self.t, "failure", error_type="I", detail="bite too shallow (0.8 mm < 2.0 mm)",
                          suture=s.suture, subtask="INSERTION"), *ev]
        return super().step()


def test_a_detected_failure_asks_for_you_with_what_was_measured(tmp_path, shots):
    """A failure: WAITING FOR YOU with the reason, the failure card names the measured values
    and what to check; take over, hand back "skip": the strip shows suture 1 skipped."""
    from playwright.sync_api import expect

    run = _FailingRun(step_delay_s=0.02, ticks_per_subtask=5)
    with _serve(_fake_cfg(tmp_path, run)) as (base, _server, _th), _browser() as browser:
        page = _page(browser, f"{base}/#token={TOKEN}")
        banner = page.locator("#banner-state")
        expect(banner).to_have_text("WAITING FOR YOU")
        page.click("#approve")
        expect(page.locator("#banner-detail")).to_contain_text("failure detected", timeout=30000)
        expect(banner).to_have_text("WAITING FOR YOU")
        expect(page.locator("#resume")).to_be_disabled()
        card = page.locator("#failure-list")
        expect(card).to_contain_text("Suture 1, Needle insertion: I (insertion)")
        expect(card).to_contain_text("bite_depth_mm = 0.80")
        expect(card).to_contain_text("depth below the wound top")
        expect(page.locator("#subtasks li[data-phase=INSERTION]")).to_have_attribute("data-state", "failed")
        expect(page.locator("#strip span").first).to_contain_text("failed I")
        page.locator("#failures").scroll_into_view_if_needed()
        shots(page, "failure")
        page.click("#takeover")
        expect(banner).to_have_text("TAKEN OVER")
        page.check("input[name=error_type][value=I]")
        page.select_option("#choice", "skip")
        page.click("#handback")
        expect(banner).to_have_text("WAITING FOR YOU")
        expect(page.locator("#strip span").first).to_contain_text("skipped")
        expect(card).to_contain_text("Handed back: skip")


def test_the_banner_across_a_console_restart(tmp_path, shots):
    """The console stops mid-suture and a new one starts on the same log and port: the page,
    never reloaded, says OFFLINE, then the recovered PAUSED (what was finished, where it goes
    on), and clears on resume (a recovered trial waits for a new approval)."""
    from playwright.sync_api import expect

    port = _free_port()
    run = FakeRun(step_delay_s=0.02, ticks_per_subtask=100000)
    with _browser() as browser:
        with _serve(_fake_cfg(tmp_path, run), port) as (base, server, th):
            page = _page(browser, f"{base}/#token={TOKEN}")
            banner = page.locator("#banner-state")
            expect(page.locator("#role")).to_have_text("operator")
            expect(page.locator("#approve")).to_be_enabled()
            page.click("#approve")
            expect(banner).to_have_text("AUTONOMOUS")
        expect(banner).to_have_text("OFFLINE - USE THE HARDWARE E-STOP", timeout=5000)
        expect(page.locator("#review")).to_have_class(re.compile(r"\bstale\b"))
        with _serve(_fake_cfg(tmp_path, FakeRun(step_delay_s=0.02, ticks_per_subtask=100000)), port):
            expect(banner).to_have_text("PAUSED", timeout=20000)
            expect(page.locator("#banner-detail")).to_contain_text("recovered after a restart")
            expect(page.locator("#banner-detail")).to_contain_text("stopped in Pre-insertion alignment of suture 1")
            expect(page.locator("#review")).not_to_have_class(re.compile(r"\bstale\b"))
            shots(page, "recovered-after-restart")
            expect(page.locator("#role")).to_have_text("operator")
            expect(page.locator("#resume")).to_be_enabled()
            page.click("#resume")
            expect(banner).to_have_text("WAITING FOR YOU")
            expect(page.locator("#banner")).not_to_have_class("banner b-paused")
            expect(page.locator("#banner-detail")).not_to_contain_text("recovered")


class _ReviewRun(FakeRun):
    """The fake run whose first pre-insertion asks for a review of a doubtful estimate."""

    reviewed = False

    def step(self):
        s = self.state
        if s.phase.value == "PRE_INSERTION" and not self.reviewed and not self.held:
            from core.control import machine as m

            self.reviewed = True
            self.t += self.tick_s
            self.state, ev = m.review(s, self.t, "needle confidence 0.41 below 0.60")
            return ev
        return super().step()


def test_a_doubtful_estimate_is_reviewed_from_the_dashboard(tmp_path, shots):
    """REVIEW: WAITING FOR YOU with the reason; Re-measure and Accept enabled, Approve not;
    Accept goes on with the subtask."""
    from playwright.sync_api import expect

    run = _ReviewRun(step_delay_s=0.02, ticks_per_subtask=1000)
    with _serve(_fake_cfg(tmp_path, run)) as (base, _server, _th), _browser() as browser:
        page = _page(browser, f"{base}/#token={TOKEN}")
        banner = page.locator("#banner-state")
        expect(page.locator("#approve")).to_be_enabled()
        page.click("#approve")
        expect(page.locator("#banner-detail")).to_contain_text("doubtful needle estimate")
        expect(banner).to_have_text("WAITING FOR YOU")
        expect(page.locator("#banner-detail")).to_contain_text("needle confidence 0.41")
        expect(page.locator("#accept")).to_be_enabled()
        expect(page.locator("#remeasure")).to_be_enabled()
        expect(page.locator("#approve")).to_be_disabled()
        expect(page.locator("#subtasks li[data-phase=PRE_INSERTION]")).to_have_attribute("data-state", "review")
        shots(page, "review-doubtful-estimate")
        page.click("#accept")
        expect(banner).to_have_text("AUTONOMOUS")
        expect(page.locator("#message")).to_contain_text("Accept estimate: done, now Pre-insertion alignment")
        assert any(e["kind"] == "review_decision" and e["data"]["decision"] == "accept" for e in _events(base))


def test_a_log_that_does_not_verify_is_named_on_the_badge(tmp_path, shots):
    """A tampered log: the console holds, and the chain badge says where and why."""
    import sqlite3

    from playwright.sync_api import expect

    from console.store import EventStore

    store = EventStore(tmp_path / "log.db")
    for i in range(3):
        store.append("old-run", "console.run_start", {"i": i}, 0.0)
    store.close()
    con = sqlite3.connect(tmp_path / "log.db")
    con.executescript("DROP TRIGGER events_no_update; UPDATE events SET kind='forged' WHERE seq=2")
    con.close()
    with _serve(_fake_cfg(tmp_path, FakeRun(step_delay_s=0.02))) as (base, _server, _th), _browser() as browser:
        page = _page(browser, f"{base}/#token={TOKEN}")
        expect(page.locator("#banner-state")).to_have_text("PAUSED")
        badge = page.locator("#verify")
        expect(badge).to_have_text(re.compile(r"^LOG DOES NOT VERIFY at #2: .+"))
        assert badge.get_attribute("title") and badge.get_attribute("title") in badge.text_content()
        expect(badge).to_have_class("badge bad")
        page.locator("#log").scroll_into_view_if_needed()
        shots(page, "log-does-not-verify")
