"""The live camera: overlays land where the geometry says, the JPEG route's ETag/304
contract, the loop publishing >= 5 new frames a second during motion (on a fake clock, so
exactly), and on the real run (simulated dVRK) the frame changing while the arms move and
not at all while paused."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from console import frames_api
from console.live_camera import LiveCamera, draw_overlays, may_be_moving
from core.camera import Intrinsics, StereoRig
from core.control.machine import Phase
from core.frames import StereoFrame

K = Intrinsics(400.0, 400.0, 159.5, 119.5, 320, 240)
RIG = StereoRig(K, 0.005)


class _Camera:
    """A frame source that counts grabs (unit tests only)."""

    def __init__(self) -> None:
        self.rig, self.n, self._lock = RIG, 0, threading.Lock()
        self._latest: StereoFrame | None = None

    def grab(self, k: int) -> list[StereoFrame]:
        with self._lock:
            out = []
            for _ in range(k):
                self.n += 1
                img = np.full((240, 320, 3), self.n % 250, np.uint8)
                out.append(StereoFrame(img, img, float(self.n), self.n))
            self._latest = out[-1]
            return out

    def latest(self) -> StereoFrame | None:
        return self._latest


def _plan():
    ins = np.array([[-0.005, 0.0, 0.1], [-0.005, 0.01, 0.1]])
    return SimpleNamespace(insertion=ins, extraction=ins + [0.01, 0, 0],
                           centreline=np.array([[0.0, -0.02, 0.1], [0.0, 0.02, 0.1]]))


def test_overlays_are_drawn_at_the_projected_points():
    img = np.zeros((240, 320, 3), np.uint8)
    status = SimpleNamespace(plan=_plan(), suture=2, needle=None, robot={})
    out = draw_overlays(img, RIG, status, frozenset({"plan"}))
    u, v = K.project(_plan().insertion[1:])[0]
    ring = out[int(round(v)) - 13:int(round(v)) + 14, int(round(u)) - 13:int(round(u)) + 14]
    assert (ring == (255, 255, 0)).all(axis=2).any()  # the next suture's ring, highlighted
    u0, v0 = K.project(_plan().insertion[:1])[0]
    assert out[int(round(v0)), int(round(u0))].tolist() == [0, 0, 0]  # a ring, hollow
    centre = draw_overlays(img, RIG, status, frozenset({"centre"}))
    uc, vc = K.project(np.array([[0.0, 0.0, 0.1]]))[0]
    assert centre[int(round(vc)), int(round(uc)) - 2:int(round(uc)) + 3, 1].max() > 200  # the centre line
    right = draw_overlays(img, RIG, status, frozenset({"centre"}), eye="right")
    shift = K.fx * RIG.baseline_m / 0.1  # 20 px of disparity at 10 cm
    assert right[int(round(vc)), int(round(uc - shift)) - 2:int(round(uc - shift)) + 3, 1].max() > 200
    assert not img.any()  # the camera's image itself is never drawn on


def test_the_tools_layer_marks_each_arm_and_where_it_is_going():
    img = np.zeros((240, 320, 3), np.uint8)
    tool, goal = (0.0, 0.0, 0.1), (0.01, 0.005, 0.1)
    status = SimpleNamespace(plan=None, suture=1, needle=None, targets_left={"g1": goal},
                             robot={"g1": SimpleNamespace(position_left_m=tool, jaw_rad=0.0)})
    out = draw_overlays(img, RIG, status, frozenset({"tools"}))
    (ut, vt), (ug, vg) = K.project(np.array([tool, goal]))
    assert out[int(round(vt)), int(round(ut))].any()  # the cross on the tool
    x, y = int(round(ug)), int(round(vg))  # the goal lies to the right of the tool: its line comes from the left
    assert out[y, x + 12].any() and out[y - 12, x].any()  # a ring of 12 px around the goal
    assert not out[y, x + 6].any()  # hollow
    bare = draw_overlays(img, RIG, SimpleNamespace(**{**vars(status), "targets_left": {}}), frozenset({"tools"}))
    assert not bare[int(round(vg)) - 13:int(round(vg)) + 14, int(round(ug)) - 13:int(round(ug)) + 14].any()


def test_grabs_only_while_the_arms_may_move():
    cam = _Camera()
    phase = {"p": Phase.INSERTION}
    pending: dict[str, str | None] = {"s": None}
    live = LiveCamera(cam, lambda: SimpleNamespace(phase=phase["p"]), lambda: pending["s"])
    live.tick()
    assert cam.n == 1
    pending["s"] = "dashboard"  # a hold requested: no more frames, even before PAUSED
    live.tick()
    phase["p"], pending["s"] = Phase.PAUSED, None
    live.tick()
    phase["p"] = Phase.AWAITING_APPROVAL
    live.tick()
    assert cam.n == 1
    assert may_be_moving({"phase": "TAKEN_OVER"}, None)  # a person may be moving the arms


def test_grabs_follow_the_arms_and_idle_slowly_when_they_stand_still():
    cam, now = _Camera(), [0.0]
    pos = [0.0]
    status = lambda: SimpleNamespace(phase=Phase.INSERTION,  # noqa: E731
                                     robot={"g1": SimpleNamespace(position_left_m=(pos[0], 0.0, 0.1), jaw_rad=0.0)})
    live = LiveCamera(cam, status, clock=lambda: now[0], still_period_s=1.0)
    for k in range(5):  # moving 1 mm per tick: a frame per tick
        pos[0], now[0] = 0.001 * k, 0.125 * k
        live.tick()
    assert cam.n == 5
    for k in range(5, 30):  # standing still (a needle estimate): after the hold-over, one a second
        now[0] = 0.125 * k
        live.tick()
    assert cam.n == 5 + 4 + 2  # 0.5-1.0 s at the full rate, then at 2.0 s and 3.0 s


def _published_per_second(hz: float, render_s: float, seconds: float = 3.0) -> float:
    """New frames :meth:`LiveCamera.run` publishes (what the frame push and ``wait_newer``
    see) per second of a fake clock, the arms moving every tick and each render taking
    ``render_s``: exact, however loaded the machine running the test is."""
    import asyncio

    now = [0.0]

    class SlowCamera(_Camera):
        def grab(self, k):
            now[0] += render_s  # the render's time, on the loop's clock
            return super().grab(k)

    async def sleep(dt: float) -> None:  # the loop's pause: the page's waiters are served in it
        now[0] += dt
        for _ in range(20):
            await asyncio.sleep(0)

    moving = lambda: SimpleNamespace(phase=Phase.INSERTION, robot={  # noqa: E731 - 1 cm/s
        "g1": SimpleNamespace(position_left_m=(0.01 * now[0], 0.0, 0.1), jaw_rad=0.0)})
    live = LiveCamera(SlowCamera(), moving, hz=hz, clock=lambda: now[0], sleep=sleep)

    async def go() -> list[float]:
        loop = asyncio.create_task(live.run())
        while live._changed is None:  # the loop has started: waiters are woken from now on
            await asyncio.sleep(0)
        published, seq = [], -1
        while now[0] < seconds:
            seq = await live.wait_newer(seq, timeout_s=10.0)
            published.append(now[0])
        loop.cancel()
        return published

    published = asyncio.run(go())
    return sum(t <= seconds for t in published) / seconds


def test_the_live_camera_publishes_at_least_5_hz_during_motion():
    """At the default rate, with renders as slow as a loaded machine's (up to 190 ms; about
    75 ms idle), at least 5 new frames a second reach the page while the arms move; the same
    measurement reads below 5 Hz for a loop that publishes slower."""
    from console.live_camera import LIVE_HZ

    for render_s in (0.0, 0.075, 0.19):
        rate = _published_per_second(LIVE_HZ, render_s)
        assert rate >= 5.0, f"{rate:.2f} Hz with a {1000 * render_s:.0f} ms render"
    assert _published_per_second(LIVE_HZ, 0.075) == LIVE_HZ  # one frame per period
    assert _published_per_second(4.0, 0.075) < 5.0  # the measurement tells a slow loop


def test_jpeg_route_etag_304_and_layers():
    cam = _Camera()
    app = FastAPI()
    app.include_router(frames_api.router)
    status = SimpleNamespace(phase=Phase.INSERTION, plan=_plan(), plan_hash="ab", suture=1, needle=None, robot={})
    app.state.live_camera = LiveCamera(cam, lambda: status, still_period_s=0.0)
    with TestClient(app) as c:
        assert c.get("/api/frames/left.jpg").status_code == 503  # no frame yet
        app.state.live_camera.tick()
        r = c.get("/api/frames/left.jpg?overlay=1")
        assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
        assert r.content[:2] == b"\xff\xd8" and r.headers["x-frame-seq"] == "1"
        img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (240, 320, 3)
        tag = r.headers["etag"]
        assert c.get("/api/frames/left.jpg?overlay=1", headers={"If-None-Match": tag}).status_code == 304
        plain = c.get("/api/frames/left.jpg")
        assert plain.headers["etag"] != tag  # overlays are part of the picture's name
        assert c.get("/api/frames/left.jpg?eye=right&layers=plan").status_code == 200
        assert c.get("/api/frames/left.jpg?layers=plan,x-ray").status_code == 422
        app.state.live_camera.tick()
        r2 = c.get("/api/frames/left.jpg?overlay=1", headers={"If-None-Match": tag})
        assert r2.status_code == 200 and r2.headers["etag"] != tag and r2.headers["x-frame-seq"] == "2"
    app.state.live_camera = None
    with TestClient(app) as c:
        assert c.get("/api/frames/left.jpg").status_code == 404


def _small(jpeg: bytes) -> np.ndarray:
    """Downsampled grey frame: 16 x 16 px blocks average the sensor noise away."""
    g = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE).astype(float)
    h, w = g.shape[0] // 16, g.shape[1] // 16
    return g[: h * 16, : w * 16].reshape(h, 16, w, 16).mean(axis=(1, 3))


def _poll(c: TestClient, seconds: float) -> list[tuple[float, str, int, bytes]]:
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        r = c.get("/api/frames/left.jpg")
        assert r.status_code == 200, r.text
        out.append((time.monotonic(), r.headers["etag"], int(r.headers["x-frame-seq"]), r.content))
        time.sleep(0.02)
    return out


@pytest.mark.slow
def test_real_run_frame_is_live_while_moving_and_still_while_paused(tmp_path):
    from console.app import ConsoleConfig, create_app
    from tests.test_api import AUTH, TOKEN, approval, wait_for

    cfg = ConsoleConfig(db_path=tmp_path / "log.db", token=TOKEN, viser_port=None, speed=2.0,
                        presence_timeout_s=600.0, allow_hosts=("testserver",))
    with TestClient(create_app(cfg)) as c:
        s = wait_for(c, lambda s: s["phase"] == "AWAITING_APPROVAL", timeout=60)
        review = c.get("/api/progress").json()["review"]  # what the surgeon approves on
        assert review["suture"] == 1 and review["plan_hash"] == s["plan"]["hash"]
        for k in ("width_mm", "height_mm", "insertion_depth_mm", "thread_length_mm", "cinch_mm"):
            assert review[k] is not None and review[k] > 0, (k, review)
        assert set(review["arm_travel_mm"]) == {"g1", "g2"} and review["uncertainty"]["valid_depth_pct"] > 0
        r = c.post("/api/approve", json=approval(s, operator="dr-a"), headers=AUTH)
        assert r.status_code == 200, r.text
        run = c.app.state.session.run
        before = np.stack([run.world.sim.true_cp(a).T for a in ("g1", "g2")])
        end = time.monotonic() + 40  # the pre-insertion estimate first, then motion
        while time.monotonic() < end:
            now = np.stack([run.world.sim.true_cp(a).T for a in ("g1", "g2")])
            if np.abs(now - before).max() > 1e-3:
                break
            if c.get("/api/status").json()["phase"] == "REVIEW":  # a doubtful estimate: go ahead
                c.post("/api/accept", json={"operator": "dr-a"}, headers=AUTH)
            time.sleep(0.05)
        else:
            pytest.fail("the arms did not move")
        moving = _poll(c, 2.0)
        assert c.get("/api/status").json()["phase"] in ("PRE_INSERTION", "INSERTION")
        seqs = sorted({q for _, _, q, _ in moving})
        rate = (len({e for _, e, _, _ in moving}) - 1) / (moving[-1][0] - moving[0][0])
        print(f"frame ETag rate during motion: {rate:.1f} Hz over {len(moving)} requests")
        # >= 5 Hz on a quiet machine (README: 5.6-7.9 Hz measured); a loaded one renders slower.
        # The 5 Hz itself is checked exactly, on a fake clock: the test above.
        assert rate >= 2.0, f"only {rate:.1f} new frames per second during motion"
        assert len(seqs) >= 4, seqs  # the camera's sequence advances: the 2 Hz floor over 2 s
        diffs = [np.abs(_small(a[3]) - _small(b[3])).max() for a, b in zip(moving[::5], moving[5::5])]
        assert max(diffs) > 8.0, f"the picture does not change while the arms move ({diffs})"

        assert c.post("/api/pause").status_code == 200
        wait_for(c, lambda s: s["paused"], timeout=10)
        time.sleep(0.3)
        paused = _poll(c, 1.5)
        assert len({e for _, e, _, _ in paused}) == 1, "the frame changed while paused"
        base = _small(paused[0][3])
        assert max(np.abs(_small(p[3]) - base).max() for p in paused) < 1.0
        tag = paused[-1][1]
        assert c.get("/api/frames/left.jpg", headers={"If-None-Match": tag}).status_code == 304
        r = c.post("/api/resume", json={"operator": "dr-a"}, headers=AUTH)
        assert r.status_code == 200, r.text
        again = _poll(c, 1.5)
        assert len({e for _, e, _, _ in again}) > 3, "no new frames after resume"


def test_zoom_crops_a_4_3_box_around_the_plan():
    from console.live_camera import site_box

    status = SimpleNamespace(plan=_plan())
    x0, y0, x1, y1 = site_box(RIG, status, min_w=64)
    assert abs((x1 - x0) / (y1 - y0) - 4 / 3) < 0.03
    uv = K.project(np.concatenate([_plan().insertion, _plan().extraction, _plan().centreline]))
    assert (uv[:, 0] >= x0).all() and (uv[:, 0] <= x1).all() and (uv[:, 1] >= y0).all() and (uv[:, 1] <= y1).all()
    assert 0 <= x0 and x1 <= K.width and 0 <= y0 and y1 <= K.height
    assert site_box(RIG, SimpleNamespace(plan=None)) is None
    assert site_box(RIG, status) == (0, 0, 320, 240)  # never smaller than 320 px: here the whole image


def test_frame_push_websocket_sends_each_new_seq():
    import asyncio

    import contextlib

    live = LiveCamera(_Camera(), lambda: SimpleNamespace(phase=Phase.INSERTION), hz=50.0, still_period_s=0.0)

    @contextlib.asynccontextmanager
    async def lifespan(_app: FastAPI):
        task = asyncio.create_task(live.run())
        yield
        task.cancel()

    app = FastAPI(lifespan=lifespan)
    app.include_router(frames_api.router)
    app.state.live_camera = live
    with TestClient(app) as c, c.websocket_connect("/api/frames/ws") as ws:
        seqs = [ws.receive_json()["seq"] for _ in range(6)]
        assert seqs == sorted(seqs) and len(set(seqs)) == 6 and seqs[-1] >= 1  # one message per new frame
