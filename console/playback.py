"""`stitch replay`: a console recording served by the console's own app, read-only.

The dashboard and its API run as for a live run (``console.app.create_app`` with
``ConsoleConfig.replay``), but what stands behind them is the recording at a playback time
(:class:`Playhead`: play, pause, speed, seek): the log is the recorded events up to that
time, the status is rebuilt from them (:func:`replay_machine`: phase, suture, plan, hold and
its reason) with the recorded plan, needle estimate and arm poses, the live camera shows the
recorded pair, and the metrics are ``core.metrics`` of the recorded events. There is no
robot: every command route, pause included, answers 409 ``read_only`` (``console.api``).
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import dataclasses
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, AsyncIterator, Callable, Sequence

import numpy as np
from fastapi import APIRouter, FastAPI, Request
from pydantic import BaseModel, ConfigDict, Field

from console.replay import LogRecord, Recording
from console.scene_view import needle_world, plan_world
from console.session import HOLD_KINDS, CommandRejected, Presence, jsonable
from core.control import machine as m
from core.control.machine import Phase
from core.frames import StereoFrame

log = logging.getLogger("stitch.playback")

_PUSH_MAX = 128  # events pushed in one tick at most (a subscriber's queue holds 256)
READ_ONLY = "replay: read-only (a recording plays back; there is no robot to command)"


class Playhead:
    """Where the playback is: seconds from the recording's start, playing at ``speed`` or
    paused; it stops at the end (play again starts over). Thread-safe; ``clock`` (monotonic
    seconds) is injected."""

    def __init__(self, duration_s: float, *, speed: float = 1.0, playing: bool = True,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.duration_s, self._clock = max(0.0, float(duration_s)), clock
        self._lock = threading.Lock()
        self._at, self._since, self._speed, self._playing = 0.0, clock(), float(speed), playing

    def _now(self) -> float:
        t = self._at + ((self._clock() - self._since) * self._speed if self._playing else 0.0)
        return min(max(t, 0.0), self.duration_s)

    def position(self) -> float:
        with self._lock:
            return self._now()

    def set(self, *, playing: bool | None = None, speed: float | None = None, t_s: float | None = None) -> dict[str, Any]:
        """Play or pause, change the speed, seek (clamped to the recording); the new state."""
        with self._lock:
            self._at, self._since = self._now(), self._clock()
            if self._at >= self.duration_s:  # it stopped at the end: a seek back stays paused
                self._playing = False
            if t_s is not None:
                self._at = min(max(float(t_s), 0.0), self.duration_s)
            if speed is not None:
                self._speed = float(speed)
            if playing is not None:
                self._playing = playing
                if playing and self._at >= self.duration_s:  # play again from the start
                    self._at = 0.0
            return self._state()

    def state(self) -> dict[str, Any]:
        with self._lock:
            return self._state()

    def _state(self) -> dict[str, Any]:
        t = self._now()
        ended = t >= self.duration_s
        return {"t_s": round(t, 3), "duration_s": round(self.duration_s, 3), "speed": self._speed,
                "playing": self._playing and not ended, "ended": ended}


@dataclass(frozen=True)
class ReplayedState:
    """The run as its log shows it at one time: the machine, whether the robot held (a hold
    logged and not yet reached by the machine counts) and why, the last transition's reason."""

    machine: m.MachineState
    held: bool
    hold_reason: str
    reason: str
    error: str = ""
    suture_hash: str = ""


def replay_machine(records: Sequence[LogRecord]) -> ReplayedState:
    """The machine state the console had after ``records`` (its own log, in order).

    Each ``transition`` sets the phase and the suture it names; entering approval after an
    extraction moves to the next suture, as ``core.control.machine.subtask_done`` does (it
    names the suture just done). Commands and holds fill in the rest."""
    s = m.MachineState()
    hold, held_since_transition, reason, error, suture_hash, choice = "", False, "", "", "", ""
    for r in records:
        d = r.data
        if r.kind == "trial_start" and isinstance(d.get("n_sutures"), int):
            s = dataclasses.replace(s, n_sutures=d["n_sutures"])
        elif r.kind == "approval":
            suture_hash = str(d.get("suture_hash", ""))
            s = dataclasses.replace(s, plan_hash=str(d.get("plan_hash", s.plan_hash)),
                                    approved=(suture_hash, int(d.get("suture", s.suture))))
        elif r.kind == "pause":
            s = dataclasses.replace(s, pause_source=str(d.get("source", "")))
        elif r.kind == "handback":
            choice = str(d.get("choice", ""))
        elif r.kind in HOLD_KINDS:
            held_since_transition = True
            hold = str(d.get("reason") or d.get("source") or r.kind.removeprefix("console."))
            if r.kind == "console.error" and "command" not in d:  # the run failed (a failed command only held)
                error = str(d.get("error", ""))
        elif r.kind == "transition":
            s, reason = _transition(s, d, choice), str(d.get("reason", ""))
            held_since_transition, choice = False, ""
            if s.phase is not Phase.PAUSED:
                hold = ""
    held = s.phase is Phase.PAUSED or (held_since_transition and not s.terminal) or bool(error)
    return ReplayedState(s, held, (hold or s.pause_source) if held else "", reason, error, suture_hash)


def _phase(name: Any) -> Phase | None:
    try:
        return Phase(str(name))
    except ValueError:
        return None


def _transition(s: m.MachineState, d: dict[str, Any], choice: str) -> m.MachineState:
    to, frm = _phase(d.get("to")), _phase(d.get("from"))
    if to is None:
        return s
    suture = int(d["suture"]) if isinstance(d.get("suture"), int) else s.suture
    reason = str(d.get("reason", ""))
    kw: dict[str, Any] = {"phase": to, "suture": suture}
    if to is Phase.AWAITING_APPROVAL:
        if frm is Phase.EXTRACTION:  # the event names the suture just done (a hand-back's, the next)
            kw["suture"] = suture + 1
        kw["resume_phase"] = _resume_phase(s, frm, choice, kw["suture"])
        if frm in (Phase.TAKEN_OVER, Phase.PAUSED):  # a hand-back or a watchdog's resume: approve again
            kw.update(approved=None, failed_phase=None if frm is Phase.TAKEN_OVER else s.failed_phase)
        if frm is Phase.PLANNING and reason.startswith("plan "):
            kw["plan_hash"] = reason.removeprefix("plan ")
    if to is Phase.PAUSED:
        kw["interrupted"] = frm
    elif frm is Phase.PAUSED:
        kw.update(interrupted=None, pause_source="")
    if to is Phase.TAKEN_OVER:
        kw.update(approved=None, interrupted=None, pause_source="")
    if to is Phase.FAILED or to is Phase.TAKEN_OVER:
        kw["failed_phase"] = s.failed_phase if frm in (Phase.FAILED, Phase.PAUSED) and s.failed_phase else (
            s.review_phase if frm is Phase.REVIEW else frm if frm in m.ACTIVE else s.resume_phase)
    if to is Phase.REVIEW:
        kw["review_phase"] = frm
    elif frm is Phase.REVIEW:
        kw["review_phase"] = None
    return dataclasses.replace(s, **kw)


def _resume_phase(s: m.MachineState, frm: Phase | None, choice: str, suture: int) -> Phase:
    """Where an approval of ``suture`` leads (``machine._hand_back`` and ``_resume``)."""
    failed = s.failed_phase
    if frm is Phase.TAKEN_OVER and failed is not None:
        if choice == "retry":
            return failed
        if choice == "done" and failed is not Phase.EXTRACTION:
            return m.SUBTASKS[m.SUBTASKS.index(failed) + 1]
        return Phase.PRE_INSERTION if choice == "skip" else m.first_phase(suture)
    if frm is Phase.PAUSED and s.interrupted in m.ACTIVE:
        return s.interrupted
    return m.first_phase(suture)


@dataclass(frozen=True)
class _Plan:
    """A recorded plan's points, left camera frame (K, 3) each (what the views draw)."""

    insertion: np.ndarray
    extraction: np.ndarray
    centreline: np.ndarray

    @property
    def n(self) -> int:
        return len(self.insertion)


@dataclass(frozen=True)
class _Needle:
    """A recorded needle estimate in the shape the views read (``NeedlePose``'s names):
    centre, normal, radius, tip and swage (left camera frame) and a 13x13 covariance whose
    centre block is the recorded one (the rest was not recorded: zero)."""

    center: np.ndarray
    normal: np.ndarray
    radius_m: float
    tip: np.ndarray
    swage: np.ndarray
    covariance: np.ndarray
    confidence: float = 0.0
    quality: str = "recorded (its confidence was not)"
    n_measurements: int = 0
    endpoint_std_m: float = 0.0


def _needle(n: Any, estimate: dict[str, Any] | None) -> _Needle:
    cov = np.zeros((13, 13))
    if n.covariance6 is not None:
        cov[:3, :3] = n.covariance6[:3, :3]
    normal = n.T_left_needle[:3, 2] if n.T_left_needle is not None else np.array([0.0, 0.0, -1.0])
    k = int((estimate or {}).get("n_measurements", 0) or 0)
    return _Needle(n.center, normal, n.radius_m, n.tip, n.swage, cov, n_measurements=k)


class ReplayRun:
    """The recorded run at the playhead, in the shape of the controller's status
    (``RunStatus``): what the status, progress and camera views read. It has no commands."""

    def __init__(self, rec: Recording, playhead: Playhead) -> None:
        self.rec, self.playhead = rec, playhead
        self.log = rec.records()
        self._t = [r.t_wall for r in self.log]

    def now_wall(self) -> float:
        return self.rec.t0_s + self.playhead.position()

    def records_until(self, t_wall: float) -> list[LogRecord]:
        return self.log[: bisect.bisect_right(self._t, t_wall)]

    def replayed(self, t_wall: float | None = None) -> tuple[ReplayedState, list[LogRecord]]:
        recs = self.records_until(self.now_wall() if t_wall is None else t_wall)
        return replay_machine(recs), recs

    @property
    def state(self) -> m.MachineState:
        return self.replayed()[0].machine

    def status(self) -> dict[str, Any]:
        t = self.now_wall()
        st, recs = self.replayed(t)
        s = st.machine
        plan = self.rec.latest(self.rec.plans, t)
        needle = self.rec.latest(self.rec.needles, t)
        estimate = next((r.data for r in reversed(recs) if r.kind == "needle_estimate"), None)
        robot: dict[str, Any] = {}
        for arm in ("g1", "g2"):
            T = self.rec.arm_pose(arm, t)
            reg = self.rec.registration.get(arm)
            T_left = None if T is None or reg is None else reg @ T
            robot[arm] = {"operating_state": "not recorded", "jaw_rad": self.rec.jaw(arm, t),
                          "position_left_m": None if T_left is None else tuple(T_left[:3, 3]),
                          "T_left_tool": T_left}
        return {
            "phase": Phase.PAUSED if st.held and not s.terminal and not st.error else s.phase,
            "suture": s.suture, "n_sutures": s.n_sutures,
            "plan": None if plan is None else _Plan(plan.get("plan/insertion", np.zeros((0, 3))),
                                                    plan.get("plan/extraction", np.zeros((0, 3))),
                                                    plan.get("plan/centreline", np.zeros((0, 3)))),
            "plan_hash": s.plan_hash or ("recorded" if plan is not None else ""),
            "suture_hash": st.suture_hash,
            "needle": None if needle is None else _needle(needle, estimate),
            "needle_found": None if estimate is None else bool(estimate.get("success")),
            "pause_source": s.pause_source, "robot": robot, "t_s": recs[-1].t_s if recs else 0.0,
        }


class ReplayCamera:
    """The recorded stereo pairs as a frame source: ``latest()`` is the pair recorded at or
    before the playhead (decoded by :meth:`refresh`, off the event loop; never blocks)."""

    def __init__(self, rec: Recording, playhead: Playhead) -> None:
        if rec.rig is None:
            raise ValueError(f"{rec.path}: no camera info recorded")
        self.rec, self.playhead, self._rig = rec, playhead, rec.rig
        self._frame: StereoFrame | None = None
        self._lock = threading.Lock()

    @property
    def rig(self) -> Any:
        return self._rig

    def refresh(self) -> StereoFrame | None:
        """Decode the pair of the playhead's time if it is not the one held (blocking)."""
        i = self.rec.image_index(self.rec.t0_s + self.playhead.position())
        with self._lock:
            if self._frame is not None and self._frame.seq == i:
                return self._frame
        pair = self.rec.image_pair_at(i) if i >= 0 else None
        frame = None if pair is None else StereoFrame(pair[0], pair[1], self.rec._image_t[i], i)
        with self._lock:
            self._frame = frame
        return frame

    def grab(self, k: int) -> list[StereoFrame]:
        f = self.latest()  # the playback's camera loop is the one decoder (refresh)
        return [] if f is None else [f] * k

    def latest(self) -> StereoFrame | None:
        with self._lock:
            return self._frame


@dataclass(frozen=True)
class _Verification:
    ok: bool | None
    records: int
    head_hash: str
    first_bad_seq: int | None
    reason: str
    checkpoints: int = 0


class ReplayLog:
    """The recorded events up to the playhead, read as the console's log (``EventStore``'s
    read side). A recording holds no signed chain: it cannot be verified here."""

    def __init__(self, run: ReplayRun) -> None:
        self.run = run

    def records(self, run_id: str | None = None, after_seq: int = 0, limit: int | None = None) -> list[LogRecord]:
        out = [r for r in self.run.records_until(self.run.now_wall())
               if r.seq > after_seq and (run_id is None or r.run_id == run_id)]
        return out if limit is None else out[:limit]

    def run_ids(self) -> list[str]:
        return list(dict.fromkeys(r.run_id for r in self.run.log))

    def verify(self) -> _Verification:
        return _Verification(None, len(self.records()), "", None, "replay: a recording carries no signed "
                             "hash chain; verify the run's own log with `stitch log verify`")


class ReplaySession:
    """What the API reads of a :class:`console.session.Session`, from a recording; every
    command is refused (:data:`READ_ONLY`)."""

    def __init__(self, rec: Recording, playhead: Playhead) -> None:
        self.rec, self.playhead = rec, playhead
        self.run = ReplayRun(rec, playhead)
        self.store = ReplayLog(self.run)
        self.run_id = rec.run_id
        self.presence = Presence(1.0)
        self._subscribers: set[asyncio.Queue] = set()

    def status(self) -> dict[str, Any]:
        st, recs = self.run.replayed()
        snap = self.run.status()
        s = st.machine
        p = self.playhead.state()
        return {
            "run_id": self.run_id, "phase": getattr(snap["phase"], "value", snap["phase"]),
            "machine_phase": s.phase.value, "suture": s.suture, "n_sutures": s.n_sutures,
            "paused": st.held, "awaiting_approval": s.phase is Phase.AWAITING_APPROVAL,
            "finished": s.terminal, "hold_reason": st.hold_reason, "reason": st.reason,
            "error": st.error, "log_problem": "",
            "plan": jsonable(plan_world(snap, None)), "needle": jsonable(needle_world(snap, None)),
            "robot": jsonable(snap["robot"]), "operators": self.presence.operators(),
            "seconds_without_operator": 0.0, "speed": p["speed"], "t_s": float(snap["t_s"]),
            "allowed": [], "last_seq": recs[-1].seq if recs else 0, "teleop": None,
            "recovered_from": None, "recovery": None,
            "replay": {**p, "read_only": READ_ONLY, "recording": str(self.rec.path)},
        }

    def wall_clock(self) -> float:
        """The wall time of the playback (the recording's clock at the playhead)."""
        return self.run.now_wall()

    def metrics(self) -> dict[str, Any]:
        """``core.metrics`` of the recorded events up to the playhead (as the console's
        ``Session.metrics``: ``all_runs`` counts the trial once it has ended)."""
        from console.session import _events_of
        from core import metrics as core_metrics

        st, recs = self.run.replayed()
        evs = _events_of(recs)  # type: ignore[arg-type]
        if not any(e.kind == "trial_start" for e in evs):
            mine: dict[str, Any] = {"trials": 0}
        else:
            mine = {**jsonable(core_metrics.table_row([evs])), "paper_rows": jsonable(core_metrics.paper_rows([evs]))}
        return {"run_id": self.run_id, "trial_runs": [self.run_id], "this_run": mine,
                "all_runs": mine if st.machine.terminal else {"trials": 0}}

    def pause_now(self, source: str) -> float:
        raise CommandRejected("read_only", READ_ONLY)

    async def submit(self, cmd: Any) -> dict[str, Any]:
        raise CommandRejected("read_only", READ_ONLY)

    def subscribe(self) -> asyncio.Queue:
        q: asyncio.Queue = asyncio.Queue(maxsize=256)
        self._subscribers.add(q)
        return q

    def unsubscribe(self, q: asyncio.Queue) -> None:
        self._subscribers.discard(q)

    def _publish(self, msg: dict[str, Any]) -> None:
        for q in list(self._subscribers):
            if q.full():
                with contextlib.suppress(asyncio.QueueEmpty):
                    q.get_nowait()
            q.put_nowait(msg)

    async def broadcast(self, period_s: float = 0.1) -> None:
        """Push the status at 10 Hz and each recorded event as the playhead passes it; a seek
        back, or a jump past more events than a subscriber's queue should take at once, says
        ``{"type": "replay_seek"}`` instead (the page reloads the log from ``/api/events``;
        pushed one by one, the oldest would be dropped and never fetched)."""
        shown = 0
        while True:
            await asyncio.sleep(period_s)
            if not self._subscribers:
                continue
            recs = self.run.records_until(self.run.now_wall())
            if len(recs) < shown or len(recs) - shown > _PUSH_MAX:
                self._publish({"type": "replay_seek", "t_s": self.playhead.position()})
            else:
                for r in recs[shown:]:
                    self._publish({"type": "event", "record": jsonable(r.to_dict())})
            shown = len(recs)
            self._publish({"type": "status", "status": self.status()})


class PlaybackRequest(BaseModel):
    """Any of: play or pause, a speed, a time to seek to (seconds from the start)."""

    model_config = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False)
    playing: bool | None = None
    speed: float | None = Field(None, ge=0.1, le=20.0, description="recording seconds per wall second")
    t_s: float | None = Field(None, ge=0.0, description="seek: seconds from the recording's start")


router = APIRouter(prefix="/api/replay", tags=["replay"])


@router.get("", summary="the playback: time, duration, speed, playing")
async def playback(request: Request) -> dict[str, Any]:
    return {**request.app.state.playhead.state(), "read_only": READ_ONLY,
            "recording": str(request.app.state.recording), "run_id": request.app.state.session.run_id}


@router.post("", summary="play, pause, change speed or seek (the recording only; nothing reaches a robot)")
async def set_playback(body: PlaybackRequest, request: Request) -> dict[str, Any]:
    return request.app.state.playhead.set(playing=body.playing, speed=body.speed, t_s=body.t_s)


async def _camera_loop(camera: ReplayCamera, hz: float = 8.0) -> None:
    while True:
        try:
            await asyncio.to_thread(camera.refresh)
        except asyncio.CancelledError:
            raise
        except Exception:  # noqa: BLE001 - a damaged image must not stop the replay
            log.exception("replay: cannot decode the recorded pair")
        await asyncio.sleep(1.0 / hz)


@contextlib.asynccontextmanager
async def replay_lifespan(app: FastAPI, config: Any) -> AsyncIterator[None]:
    """The console's lifespan for a replay: no log, no run, no robot; the playback loops."""
    from console import progress
    from console.live_camera import LiveCamera
    from console.progress import ProgressTracker

    rec: Recording = config.replay
    playhead = Playhead(rec.t1_s - rec.t0_s, speed=config.speed, playing=config.extra.get("play", True))
    session = ReplaySession(rec, playhead)
    app.state.session, app.state.token, app.state.config = session, config.token, config
    app.state.playhead, app.state.recording, app.state.read_only = playhead, rec.path, READ_ONLY
    app.state.viser_port, app.state.live_camera = None, None
    app.state.progress = ProgressTracker()
    tasks = [asyncio.create_task(session.broadcast(), name="replay-broadcast"),
             asyncio.create_task(progress.watch(app.state.progress, session.run.status), name="progress")]
    view = None
    if rec.rig is not None and rec.n_images:
        camera = ReplayCamera(rec, playhead)
        await asyncio.to_thread(camera.refresh)
        app.state.live_camera = LiveCamera(camera, session.run.status)
        tasks += [asyncio.create_task(_camera_loop(camera), name="replay-camera"),
                  asyncio.create_task(app.state.live_camera.run(), name="live-camera")]
    try:
        if config.viser_port is not None:
            from console.guard import guard_viser
            from console.replay_view import ReplayView

            with guard_viser((config.viser_host, *config.allow_hosts)):  # Host/Origin, as the API
                view = await asyncio.to_thread(ReplayView, rec, playhead, config.viser_host, config.viser_port)
            app.state.viser_port, app.state.replay_view = view.port, view
            tasks.append(asyncio.create_task(view.run(config.view_hz), name="replay-view"))
        if config.announce is not None:
            config.announce({"viser_port": app.state.viser_port, "run_id": session.run_id,
                             "recording": str(rec.path), "replay": True})
        yield
    finally:
        for t in reversed(tasks):
            t.cancel()
        await asyncio.wait(tasks, timeout=5.0)
        if view is not None:
            await asyncio.to_thread(view.stop)
