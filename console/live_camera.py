"""The live camera: the newest frame of the run's own camera, kept fresh while the arms move,
and JPEG encoding with the overlays a surgeon supervises from.

A surgeon supervises from the camera first, so the image must show the site as it is now.
:class:`LiveCamera` grabs one pair from the run's :class:`~core.control.ports.FrameSource`
(the one perception uses; in the simulator it renders at the arms' true poses) at ``hz``
while the run may be moving, and not at all while it holds: a paused frame never changes.
Overlays are drawn in the image by projecting left-camera-frame points (plan, needle
estimate, the arms' measured tools) with the rig's intrinsics: what the robot believes,
drawn over what the camera sees, so a disagreement shows.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Awaitable, Callable, Literal

import cv2
import numpy as np

from console.snapshots import get as _get
from core.camera import StereoRig
from core.control import machine as m
from core.control.machine import Phase
from core.control.ports import FrameSource
from core.geometry import Array, circle_points

log = logging.getLogger("stitch.live_camera")

Eye = Literal["left", "right"]
Layer = Literal["plan", "centre", "needle", "tools"]
LAYERS: tuple[Layer, ...] = ("plan", "centre", "needle", "tools")
LIVE_HZ = 8.0  # above the 5 Hz the surgeon needs, with room for a slow render
STILL_PERIOD_S = 1.0  # while the arms stand still in a live phase, one grab a second
MOTION_HOLDOVER_S = 0.6  # full rate this long after the last motion (the short stops between steps)
# Phases in which the arms may move (autonomy, or a person teleoperating after a take-over).
LIVE_PHASES = m.ACTIVE | frozenset({Phase.TAKEN_OVER})

# Overlay colours, RGB.
_IN, _OUT, _NEXT = (255, 170, 0), (0, 200, 255), (255, 255, 0)
_CENTRE, _EKF, _TIP, _SWAGE = (40, 255, 90), (255, 60, 200), (255, 40, 40), (60, 140, 255)
_TOOLS = {"g1": (255, 140, 40), "g2": (90, 190, 255)}


@dataclass(frozen=True)
class Encoded:
    """One served image: JPEG bytes, the ``ETag`` that names them and the camera frame seq."""

    jpeg: bytes
    etag: str
    seq: int


def _phase(status: Any) -> Phase | None:
    p = _get(status, "phase")
    if isinstance(p, Phase):
        return p
    try:
        return Phase(str(p))
    except ValueError:
        return None


def arms_key(status: Any) -> tuple:
    """The arms' measured tool poses (0.05 mm, 1 mrad) and jaw angles (5 mrad): equal while
    they stand still."""
    out = []
    for name, a in sorted((_get(status, "robot", {}) or {}).items()):
        T, p, jaw = _get(a, "T_left_tool"), _get(a, "position_left_m"), _get(a, "jaw_rad")
        if T is not None:
            T = np.asarray(T, float)
            pose: Any = (tuple(np.round(T[:3, 3] / 5e-5).astype(int)), tuple(np.round(T[:3, :3] / 1e-3).astype(int).ravel()))
        else:
            pose = None if p is None else tuple(np.round(np.asarray(p, float) / 5e-5).astype(int))
        out.append((name, pose, None if jaw is None else int(round(float(jaw) / 5e-3))))
    return tuple(out)


def may_be_moving(status: Any, pause_pending: str | None) -> bool:
    """True while the arms may move: a live phase and no hold requested."""
    return pause_pending is None and _phase(status) in LIVE_PHASES


class LiveCamera:
    """Keeps ``camera.latest()`` fresh while the run may move; encodes it on request.

    ``status`` returns the run's snapshot (``core.control.controller.RunStatus``) and
    ``pause_pending`` the source of a hold requested but not yet reached (or None); both
    are called from a worker thread. The frame source must be thread-safe (the controller
    grabs from its own worker). ``clock`` and ``sleep`` pace the loop (a test passes a fake
    pair to check the published rate exactly, whatever the machine's load)."""

    def __init__(self, camera: FrameSource, status: Callable[[], Any],
                 pause_pending: Callable[[], str | None] = lambda: None, hz: float = LIVE_HZ,
                 still_period_s: float = STILL_PERIOD_S, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], Awaitable[None]] = asyncio.sleep) -> None:
        if not (math.isfinite(hz) and hz > 0):
            raise ValueError(f"hz must be positive, got {hz!r}")
        self.camera, self._status_fn, self._pause_pending, self.hz = camera, status, pause_pending, hz
        self.still_period_s, self._clock, self._sleep = still_period_s, clock, sleep
        self.status: Any = None  # the snapshot of the last tick (for the overlays)
        self.grabs = 0
        self._last_arms: Any = object()  # the arms' poses when they last moved
        self._moved_at = self._last_grab = -math.inf
        self._seq = -1
        self._changed: asyncio.Event | None = None
        self._cache: OrderedDict[str, Encoded] = OrderedDict()
        self._cache_lock = threading.Lock()  # requests encode on several worker threads

    @property
    def rig(self) -> StereoRig:
        return self.camera.rig

    @property
    def seq(self) -> int:
        """The newest frame's sequence number (-1 before the first)."""
        f = self.camera.latest()
        return -1 if f is None else f.seq

    def tick(self) -> None:
        """One refresh (blocking; a worker thread): read the run; grab a pair if it may move
        and the arms moved in the last ``MOTION_HOLDOVER_S`` (else every ``still_period_s``).
        While the arms stand still (a needle estimate under way) a grab would only take CPU
        from perception; the short stops between a subtask's steps keep the full rate."""
        self.status = self._status_fn()
        if not may_be_moving(self.status, self._pause_pending()):
            return
        arms, now = arms_key(self.status), self._clock()
        if arms != self._last_arms:
            self._last_arms, self._moved_at = arms, now
        if now - self._moved_at < MOTION_HOLDOVER_S or now - self._last_grab >= self.still_period_s:
            self.camera.grab(1)
            self.grabs += 1
            self._last_grab = now

    async def run(self) -> None:
        """The loop (started by the app's lifespan): tick at ``hz`` and wake frame waiters."""
        self._changed = asyncio.Event()
        period, failing = 1.0 / self.hz, False
        while True:
            t0 = self._clock()
            try:
                await asyncio.to_thread(self.tick)
                failing = False
            except asyncio.CancelledError:
                raise
            except Exception:  # a failed render must not stop the console; say it once
                if not failing:
                    log.exception("live camera refresh failed")
                failing = True
            seq = self.seq
            if seq != self._seq:
                self._seq = seq
                self._changed.set()
                self._changed = asyncio.Event()
            await self._sleep(max(0.0, period - (self._clock() - t0)))

    async def wait_newer(self, seq: int, timeout_s: float) -> int:
        """The newest seq once it differs from ``seq`` (or after ``timeout_s``)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while self.seq == seq and (left := deadline - loop.time()) > 0:
            if self._changed is None:  # the loop has not started: nothing will wake us
                await asyncio.sleep(left)
                break
            try:  # woken by the loop's publication (maybe of the seq we already have: look again)
                await asyncio.wait_for(self._changed.wait(), left)
            except asyncio.TimeoutError:
                break
        return self.seq

    def encode(self, eye: Eye = "left", layers: frozenset[str] = frozenset(), quality: int = 80,
               zoom: bool = False) -> Encoded | None:
        """The newest frame as JPEG with ``layers`` drawn (None before the first frame);
        ``zoom`` crops it to the work site around the plan (the whole image without a plan).

        The ``ETag`` names the frame, the eye, the crop and everything the overlays were drawn
        from, so it changes exactly when the picture does; recent encodings are cached by it."""
        frame = self.camera.latest()
        if frame is None:
            return None
        status = self.status if self.status is not None else self._status_fn()
        key = overlay_key(status, layers) if layers else ""
        box = site_box(self.rig, status, eye) if zoom else None
        etag = '"' + hashlib.sha1(f"{frame.seq}|{frame.t_s}|{eye}|{key}|{box}".encode()).hexdigest()[:20] + '"'
        with self._cache_lock:
            hit = self._cache.get(etag)
        if hit is not None:
            return hit
        rgb = frame.right if eye == "right" else frame.left
        if layers:
            rgb = draw_overlays(rgb, self.rig, status, layers, eye)
        if box is not None:
            x0, y0, x1, y1 = box
            rgb = rgb[y0:y1, x0:x1]
        out = Encoded(encode_jpeg(rgb, quality), etag, frame.seq)
        with self._cache_lock:
            self._cache[etag] = out
            while len(self._cache) > 16:
                self._cache.popitem(last=False)
        return out


def encode_jpeg(rgb: Array, quality: int = 80) -> bytes:
    """(H, W, 3) uint8 RGB -> JPEG bytes."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def overlay_key(status: Any, layers: frozenset[str]) -> str:
    """A short digest of what the overlays are drawn from (plan, needle, tools, suture)."""
    parts: list[str] = [",".join(sorted(layers)), str(_get(status, "plan_hash", "")), str(_get(status, "suture", ""))]
    n = _get(status, "needle")
    if n is not None and "needle" in layers:
        parts.append(np.asarray(_get(n, "center"), float).round(6).tobytes().hex())
        parts.append(str(_get(n, "n_measurements", "")))
    if "tools" in layers:
        for name, a in sorted((_get(status, "robot", {}) or {}).items()):
            p = _get(a, "position_left_m")
            parts.append(f"{name}:{None if p is None else tuple(round(float(v), 5) for v in p)}")
        parts.append(repr(sorted((_get(status, "targets_left", {}) or {}).items())))
    return hashlib.sha1("|".join(parts).encode()).hexdigest()[:16]


def site_box(rig: StereoRig, status: Any, eye: Eye = "left", margin: float = 1.8,
             min_w: int = 320) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) pixels of a 4:3 crop around the plan's points, ``margin`` times their
    extent (room for the grippers and the needle); None without a plan."""
    plan = _get(status, "plan")
    if plan is None:
        return None
    pts = np.concatenate([np.asarray(_get(plan, k), float).reshape(-1, 3)
                          for k in ("insertion", "extraction", "centreline")])
    uv = _Projector(rig, eye)(pts)
    uv = uv[np.all(np.isfinite(uv), axis=1)]
    if not len(uv):
        return None
    K = rig.intrinsics
    (u0, v0), (u1, v1) = uv.min(axis=0), uv.max(axis=0)
    w = max(min_w, margin * max(u1 - u0, (v1 - v0) * 4 / 3))
    w = min(w, K.width, K.height * 4 / 3)
    h = w * 3 / 4
    cu = float(np.clip((u0 + u1) / 2, w / 2, K.width - w / 2))
    cv_ = float(np.clip((v0 + v1) / 2, h / 2, K.height - h / 2))
    x0, y0 = int(round(cu - w / 2)), int(round(cv_ - h / 2))
    return x0, y0, x0 + int(round(w)), y0 + int(round(h))


class _Projector:
    """Left-camera-frame points (N, 3) -> integer pixels of the chosen eye; None if behind."""

    def __init__(self, rig: StereoRig, eye: Eye) -> None:
        self.K = rig.intrinsics
        self.offset = np.array([rig.baseline_m, 0.0, 0.0]) if eye == "right" else np.zeros(3)

    def __call__(self, P_left: Array) -> np.ndarray:
        uv = self.K.project(np.atleast_2d(np.asarray(P_left, float)) - self.offset)
        return uv

    def px(self, P_left: Array) -> tuple[int, int] | None:
        uv = self(P_left)[0]
        return None if not np.all(np.isfinite(uv)) else (int(round(uv[0])), int(round(uv[1])))

    def radius_px(self, P_left: Array, r_m: float) -> int:
        z = float(np.asarray(P_left, float)[2])
        return max(2, int(round(self.K.fx * r_m / z))) if z > 0 else 2


def _poly(img: np.ndarray, uv: np.ndarray, colour: tuple[int, int, int], thick: int, closed: bool = False) -> None:
    ok = np.all(np.isfinite(uv), axis=1)
    if ok.sum() >= 2:
        cv2.polylines(img, [np.round(uv[ok]).astype(np.int32)], closed, colour, thick, cv2.LINE_AA)


def _label(img: np.ndarray, text: str, at: tuple[int, int], colour: tuple[int, int, int]) -> None:
    x, y = at
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 4, cv2.LINE_AA)
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.7, colour, 2, cv2.LINE_AA)


def draw_overlays(rgb: Array, rig: StereoRig, status: Any, layers: frozenset[str], eye: Eye = "left") -> np.ndarray:
    """A copy of ``rgb`` with the chosen layers drawn: ``plan`` (insertion and extraction
    points, the next suture highlighted and numbered), ``centre`` (the wound centre line),
    ``needle`` (the EKF circle, tip and swage, and the 3-sigma band of the centre and tips),
    ``tools`` (each arm's measured tool position, and a ring where it is going in the step under way).
    Everything comes in the left camera frame."""
    img = np.ascontiguousarray(rgb).copy()
    proj = _Projector(rig, eye)
    plan = _get(status, "plan")
    suture = int(_get(status, "suture", 0) or 0)
    if plan is not None and "centre" in layers:
        _poly(img, proj(_get(plan, "centreline")), _CENTRE, 2)
    if plan is not None and "plan" in layers:
        ins, ext = np.asarray(_get(plan, "insertion"), float), np.asarray(_get(plan, "extraction"), float)
        for i, (a, b) in enumerate(zip(ins, ext)):
            nxt = i == suture - 1
            pa, pb = proj.px(a), proj.px(b)
            if pa is None or pb is None:
                continue
            r = 11 if nxt else 7
            if nxt:
                cv2.line(img, pa, pb, _NEXT, 2, cv2.LINE_AA)
            cv2.circle(img, pa, r, _NEXT if nxt else _IN, 3 if nxt else 2, cv2.LINE_AA)
            cv2.circle(img, pb, r, _NEXT if nxt else _OUT, 3 if nxt else 2, cv2.LINE_AA)
            _label(img, str(i + 1), (pa[0] - 34, pa[1] + 7), _NEXT if nxt else _IN)
    needle = _get(status, "needle")
    if needle is not None and "needle" in layers:
        _draw_needle(img, proj, needle)
    if "tools" in layers:
        targets = _get(status, "targets_left", {}) or {}
        for name, arm in (_get(status, "robot", {}) or {}).items():
            p = _get(arm, "position_left_m")
            q = None if p is None else proj.px(np.asarray(p, float))
            c = _TOOLS.get(name, (255, 255, 255))
            g = targets.get(name)
            t = None if g is None else proj.px(np.asarray(g, float))
            if t is not None:  # where the arm is going in this step: a ring, joined to the tool
                cv2.circle(img, t, 12, c, 2, cv2.LINE_AA)
                if q is not None:
                    cv2.line(img, q, t, c, 1, cv2.LINE_AA)
            if q is None:
                continue
            cv2.drawMarker(img, q, c, cv2.MARKER_CROSS, 28, 2, cv2.LINE_AA)
            _label(img, name, (q[0] + 10, q[1] - 10), c)
    return img


def _draw_needle(img: np.ndarray, proj: _Projector, n: Any) -> None:
    c, normal, r = np.asarray(_get(n, "center"), float), np.asarray(_get(n, "normal"), float), float(_get(n, "radius_m"))
    cov = np.asarray(_get(n, "covariance"), float)
    s_c = float(np.sqrt(max(np.trace(cov[:3, :3]), 0.0) / 3.0)) if cov.shape == (13, 13) else 0.0
    s_end = float(_get(n, "endpoint_std_m", s_c) or 0.0)
    band = 3.0 * s_c
    if band > 0:  # the ring the circle lies in with 3-sigma confidence, shaded
        outer, inner = proj(circle_points(c, normal, r + band)), proj(circle_points(c, normal, max(r - band, 0.0)))
        ring = np.concatenate([outer, inner[::-1]])
        if np.all(np.isfinite(ring)):
            shade = img.copy()
            cv2.fillPoly(shade, [np.round(ring).astype(np.int32)], _EKF, cv2.LINE_AA)
            cv2.addWeighted(shade, 0.28, img, 0.72, 0, dst=img)
    _poly(img, proj(circle_points(c, normal, r)), _EKF, 2, closed=True)
    for name, colour in (("tip", _TIP), ("swage", _SWAGE)):
        P = np.asarray(_get(n, name), float)
        q = proj.px(P)
        if q is None:
            continue
        cv2.circle(img, q, 5, colour, -1, cv2.LINE_AA)
        cv2.circle(img, q, proj.radius_px(P, 3.0 * s_end), colour, 1, cv2.LINE_AA)  # 3-sigma
        _label(img, name, (q[0] + 8, q[1] + 22), colour)

