"""The dashboard on a replay, in real headless Chromium: it says REPLAY, every control is
disabled, PAUSE holds nothing, and the playback bar plays, pauses and seeks the recording."""

from __future__ import annotations

import httpx

from console.app import ConsoleConfig
from console.replay import open_recording
from tests.test_browser import _browser, _page, _serve, pytestmark  # noqa: F401 - pytestmark: its markers
from tests.test_replay import _fake_trial, _recording


def test_dashboard_in_replay_mode_is_read_only_with_playback(tmp_path):
    from playwright.sync_api import expect

    events, states = _fake_trial()
    rec = open_recording(_recording(tmp_path, events))
    cfg = ConsoleConfig(db_path=rec.path, token="browser-token-1234", viser_port=None, replay=rec,
                        extra={"play": False})
    try:
        with _serve(cfg) as (base, _server, _th), _browser() as browser:
            page = _page(browser, f"{base}/")
            banner = page.locator("#banner-state")
            expect(banner).to_have_text("REPLAY · AUTONOMOUS")  # at the start: IDLE, before planning
            expect(page.locator("#banner")).to_have_class("banner b-replay")
            expect(page.locator("#playback")).to_be_visible()
            expect(page.locator("#token-form")).to_be_hidden()
            for sel in ("#pause", "#approve", "#resume", "#takeover", "#abort", "#handback", "#speed-set",
                        "#remeasure", "#accept"):
                expect(page.locator(sel)).to_be_disabled()
            assert page.locator("#approve").get_attribute("title").startswith("replay: read-only")
            expect(page.locator("#verify")).to_contain_text("no signed chain")

            page.click("#pb-play")  # play to the end at x16
            page.select_option("#pb-speed", "16")
            expect(page.locator("#pb-time")).to_contain_text("(end)")
            last = states[-1][1]
            expect(page.locator("#phase")).to_have_attribute("data-phase", last.phase.value)
            expect(banner).to_have_text("REPLAY · FINISHED")
            expect(page.locator("#suture")).to_have_text(f"{last.suture} of {last.n_sutures}")
            expect(page.locator("#events tbody tr")).to_have_count(len(events))
            assert httpx.get(f"{base}/api/replay").json()["ended"]

            # seek to the approval wait of suture 1 (its transition; the next event is 0.1 s later)
            i = next(k for k, e in enumerate(events, start=1)
                     if e.kind == "transition" and e.data["to"] == "AWAITING_APPROVAL")
            page.eval_on_selector("#pb-seek", "(e, v) => { e.value = v; e.dispatchEvent(new Event('change')); }",
                                  str(round(rec.records()[i - 1].t_wall - rec.t0_s + 0.05, 3)))
            expect(banner).to_have_text("REPLAY · WAITING FOR YOU")
            expect(page.locator("#events tbody tr")).to_have_count(i)  # the log as it was then
            expect(page.locator("#approve")).to_be_disabled()
            page.keyboard.press("Space")  # pauses the playback; never reaches a robot
            assert httpx.post(f"{base}/api/pause").status_code == 409
    finally:
        rec.close()
