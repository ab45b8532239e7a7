"""One supervised suturing run: the single owner of the controller's state machine.

Every command reaches the run through one asyncio queue and one owner task, so the state
machine (``core.control.controller.Controller``) is never touched by two threads at once. The
blocking work (a controller tick: perception, rendering, waiting on simulated motion) runs in
a worker thread so the event loop stays free for the API, the WebSocket and the watchdog.

Safety rules enforced here, on top of the state machine's own gates:

* an approval is committed to the durable log *before* it is submitted to the run, and it
  must carry the hash of the plan currently shown; a changed plan needs a new approval;
* every operator command goes through :meth:`Session.submit` (a typed
  ``core.control.machine.Command``): it is refused (409) *before any effect* unless
  ``machine.allowed`` accepts it on the run's current state, so a refused take-over neither
  holds the arms nor leaves a pause request behind;
* pause does not queue: ``request_pause`` (thread-safe, holds both arms at once) is called
  directly from the caller's thread, then the pause is logged and acknowledged;
* if no operator client has been seen for ``presence_timeout_s`` during autonomous motion
  the robot holds and needs a fresh approval: reconnecting never resumes by itself;
* a run found unfinished in the log at start-up (the server was killed) comes back paused
  and needs a fresh approval;
* a controller step that meets ``core.robot.StaleData`` (the robot's state feed stopped: in
  the simulator, its real-time stepping thread stalled or died) holds both arms, logs
  ``console.stale_data`` with the reason and pauses as the watchdog does: resuming goes
  back to AWAITING_APPROVAL, so only a fresh approval moves again; a remote simulator's task
  world that stops answering (``core.control.ports.StaleWorld``) does the same and logs
  ``console.stale_world``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import enum
import itertools
import logging
import math
import threading
import time
import uuid
from typing import Any, Callable, ClassVar, Protocol

import numpy as np

from console.scene_view import needle_world, plan_world
from console.snapshots import get as _get
from console.store import EventStore, Record, StoreError
from core.control import machine as m
from core.control.machine import Phase
from core.control.ports import StaleWorld
from core.robot import StaleData

log = logging.getLogger("stitch.session")

# Phases in which the owner ticks the run (a subtask, or start-up and planning); in the
# others it waits for a person, or (DONE, ABORTED) only closes the trial.
_TICKING = m.ACTIVE | frozenset({Phase.IDLE, Phase.PLANNING})


@dataclasses.dataclass(frozen=True)
class SetSpeed:
    """Console-only: the simulation's pace (simulated seconds per wall second)."""

    name: ClassVar[str] = "speed"
    factor: float


@dataclasses.dataclass(frozen=True)
class SeenApproval:
    """An approval with what the surgeon saw: the run, and the status sequence number
    (``last_seq`` of the status shown). A view from another run, or taken before the
    current approval wait began (the previous suture, before a take-over), is stale."""

    name: ClassVar[str] = "approve"
    approve: m.Approve
    run_id: str
    status_seq: int


Request = m.Command | SetSpeed | SeenApproval


class CommandRejected(Exception):
    """A command the run cannot take now; nothing was changed."""

    def __init__(self, error: str, message: str, status: int = 409, **extra: Any) -> None:
        super().__init__(message)
        self.error, self.message, self.status, self.extra = error, message, status, extra

    def detail(self) -> dict[str, Any]:
        return {"error": self.error, "message": self.message, **jsonable(self.extra)}


def jsonable(obj: Any) -> Any:
    """Plain JSON for snapshots: dataclasses, enums, numpy; non-finite floats become None."""
    if obj is None or isinstance(obj, (bool, str, int)):
        return obj.name if isinstance(obj, enum.Enum) else obj
    if isinstance(obj, enum.Enum):
        return obj.name
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [jsonable(v) for v in obj]
    return str(obj)


# --- who is watching -----------------------------------------------------------------------


class ClientPresence:
    """One connected client. A ``sticky`` client (viser) is alive while its socket is open;
    a dashboard must keep sending heartbeats."""

    def __init__(self, owner: "Presence", kind: str, cid: int, sticky: bool) -> None:
        self._owner, self.kind, self.cid, self.sticky = owner, kind, cid, sticky
        self.authenticated = False
        self.last_beat = owner.clock()

    def authenticate(self) -> None:
        self.last_beat = self._owner.clock()
        self.authenticated = True

    def revoke(self) -> None:
        """Back to observer (the token was changed to a wrong one): no longer an operator;
        the watchdog counts the time without one from now."""
        self._owner._revoke(self)

    def beat(self) -> None:
        self.last_beat = self._owner.clock()

    def alive(self, now: float) -> bool:
        return self.sticky or now - self.last_beat <= self._owner.timeout_s

    def close(self) -> None:
        self._owner._close(self)


class Presence:
    """Thread-safe registry of connected clients (viser callbacks run on viser's threads)."""

    def __init__(self, timeout_s: float = 1.0, clock: Callable[[], float] = time.monotonic):
        self.timeout_s, self.clock = timeout_s, clock
        self._lock = threading.Lock()
        self._clients: dict[int, ClientPresence] = {}
        self._ids = itertools.count(1)
        self._last_operator = clock()

    def open_client(self, kind: str, sticky: bool = False) -> ClientPresence:
        with self._lock:
            c = ClientPresence(self, kind, next(self._ids), sticky)
            self._clients[c.cid] = c
            return c

    def _close(self, c: ClientPresence) -> None:
        with self._lock:
            if self._clients.pop(c.cid, None) is not None and c.authenticated:
                now = self.clock()
                seen = now if c.alive(now) else c.last_beat
                self._last_operator = max(self._last_operator, seen)

    def _revoke(self, c: ClientPresence) -> None:
        with self._lock:
            if c.authenticated:
                now = self.clock()
                self._last_operator = max(self._last_operator, now if c.alive(now) else c.last_beat)
                c.authenticated = False

    def operators(self) -> int:
        now = self.clock()
        with self._lock:
            return sum(1 for c in self._clients.values() if c.authenticated and c.alive(now))

    def seconds_without_operator(self) -> float:
        """0 while an operator is present, else the time since one was last seen."""
        now = self.clock()
        with self._lock:
            ops = [c for c in self._clients.values() if c.authenticated]
            if any(c.alive(now) for c in ops):
                self._last_operator = now
                return 0.0
            self._last_operator = max([self._last_operator, *(c.last_beat for c in ops)])
            return max(0.0, now - self._last_operator)


# --- the run ------------------------------------------------------------------------------


class RunPort(Protocol):
    """What the session needs of ``core.control.controller.Controller``: ``status().phase`` is a
    ``Phase``; ``state`` is the machine's state, which ``machine.allowed`` reads."""

    state: m.MachineState

    def step(self) -> list[Any]: ...
    def submit(self, cmd: m.Command) -> list[Any]: ...
    def request_pause(self, source: str) -> None: ...
    def status(self) -> Any: ...


def new_run_id() -> str:
    return time.strftime("%Y%m%d-%H%M%S", time.gmtime()) + "-" + uuid.uuid4().hex[:6]


# The records the console writes when it holds the robot (a replay shows the robot held
# from each): pauses, the watchdog, a lost feed, recovery, shutdown, a failure.
HOLD_KINDS = ("console.pause_request", "console.watchdog", "console.stale_data", "console.stale_world",
              "console.recovered", "console.shutdown", "console.error")

# Pause requests from one caller closer than this while the robot holds are one burst
# (one record, then its count); a burst is closed after PAUSE_BURST_MAX_S in any case.
PAUSE_BURST_S = 1.0
PAUSE_BURST_MAX_S = 10.0


@dataclasses.dataclass
class _Burst:
    seq: int  # the record of its first request
    first: float
    last: float
    count: int = 0  # repeats not written
    timer: asyncio.TimerHandle | None = None


@dataclasses.dataclass
class _Pending:
    cmd: Request
    future: asyncio.Future | None  # None: the machine's side of a hold (nobody waits)


class Session:
    """Owns one run (a ``Controller``): the only code that calls its ``step``/``submit``.

    ``run`` is built by the caller (the app wires the simulator and its real-time driver);
    ``store`` is the durable log every event goes to. Console-side records (the approval as
    committed before it is submitted, pause requests, the watchdog, recovery, shutdown) have
    kinds prefixed ``console.``; the run's own events keep their ``core.events`` kinds, so
    ``core.metrics`` reads the log directly.
    """

    def __init__(
        self,
        store: EventStore,
        run: RunPort,
        *,
        run_id: str | None = None,
        presence_timeout_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        sim_time: Callable[[], float] = lambda: 0.0,
        set_speed: Callable[[float], None] | None = None,
        speed: float = 1.0,
        T_world_left: np.ndarray | None = None,
        hold_fallback: Callable[[], None] | None = None,
        resume: Any = None,
    ) -> None:
        self.store = store
        self.run = run
        self.resume = resume  # console.recovery.ResumePoint: the interrupted trial this run continues
        self.run_id = run_id or new_run_id()
        self.presence = Presence(presence_timeout_s, clock)
        self._sim_time = sim_time
        self._set_speed = set_speed
        self._speed = speed
        self.T_world_left = T_world_left
        self._hold_fallback = hold_fallback
        self._run_lock = threading.Lock()  # step/submit/status never overlap
        self._queue: asyncio.Queue[_Pending] = asyncio.Queue()
        self._subscribers: set[asyncio.Queue] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._snapshot: Any = None  # taken by the owner after each step/submit: decisions
        self._machine = m.MachineState()  # the run's machine state with that snapshot
        self._awaiting_seq = 0  # log seq of the transition into the current approval wait
        self._live: Any = None  # refreshed during steps too: display
        self._live_machine = m.MachineState()
        self._live_t = 0.0  # (monotonic) when the live snapshot was started
        self._arms_read: tuple[float, dict[str, str]] | None = None  # (when, states) read at a hold
        self._version = 0
        self._accepting = True
        self.recovered_from: str | None = None
        self.hold_reason = ""
        self.last_reason = ""  # why the run is where it is (the last transition's reason)
        self.error = ""  # set once the controller failed: the robot holds for good
        self.log_problem = ""  # set at start if the event log does not verify: it holds
        self._bursts: dict[tuple[str, bool], _Burst] = {}  # pause requests, per caller
        self._pause_queued = False
        self._stale_logged = ""  # the kind of the last stale-feed hold logged (one per hold)
        self.last_seq = 0

    # -- life cycle ------------------------------------------------------------------------

    async def open(self) -> None:
        """Bind to the running loop, recover an interrupted run, take the first snapshot."""
        self._loop = asyncio.get_running_loop()
        self._snapshot = await asyncio.to_thread(self._locked, self.run.status)
        previous = None
        try:
            v = await asyncio.to_thread(self.store.verify)
            if not v.ok:
                self.log_problem = f"the event log does not verify: {v.describe()}"
            else:
                previous = await asyncio.to_thread(self._interrupted_run)
        except StoreError as exc:
            self.log_problem = f"the event log cannot be read: {exc}"
        if self.log_problem:
            # Nothing moves on a log that cannot be trusted: hold, say why, take only pauses.
            log.error("%s; the robot holds", self.log_problem)
            self.pause_now("log")
            self.hold_reason = "event log does not verify"
            self._queue_pause("log")
            try:
                await self._log("console.run_start", {"recovered_from": None, "log_problem": self.log_problem})
            except StoreError:
                log.exception("cannot log the start")
            return
        resume = self.resume
        continues = resume.runs[-1] if resume is not None and resume.next_suture is not None else None
        await self._log("console.run_start", {"recovered_from": previous, "continues": continues,
                                              "resume": None if resume is None else resume.to_dict()})
        if previous is not None:
            # The server died mid-trial: come back holding; only a fresh approval moves.
            self.recovered_from = previous
            await self._hold("recovery", log_kind="console.recovered",
                             extra={"previous_run": previous,
                                    "resume": None if resume is None else resume.to_dict()})

    def _interrupted_run(self) -> str | None:
        from console.recovery import interrupted_run

        return interrupted_run(self.store)

    async def owner(self) -> None:
        """The one task that drives the run: commands first, then a tick when motion is allowed."""
        while True:
            if self._may_step():
                while not self._queue.empty():
                    await self._handle(self._queue.get_nowait())
                if self._may_step():
                    try:
                        events = await asyncio.to_thread(self._locked, self.run.step)
                        self._stale_logged = ""
                        await self._after(events)
                    except (StaleData, StaleWorld) as exc:  # a feed stopped: hold, approve again
                        await self._stale(exc)
                    except Exception as exc:  # a controller or log error: hold for good
                        await self._broke(exc)
                    continue
            try:
                item = await asyncio.wait_for(self._queue.get(), timeout=0.1)
            except asyncio.TimeoutError:
                continue
            await self._handle(item)

    async def _broke(self, exc: Exception) -> None:
        """The controller (or the log) failed: the robot holds and the run steps no more."""
        log.exception("the run failed")
        self.pause_now("error")
        self.error = f"{type(exc).__name__}: {exc}"
        try:
            await self._log("console.error", {"error": self.error, "phase": self.phase.value})
        except Exception:
            log.exception("cannot log the failure")

    async def _stale(self, exc: StaleData | StaleWorld) -> None:
        """The robot's state (or a remote simulator's task world) is no longer current: hold,
        and pause as the watchdog does (``core.control.machine``: resuming a watchdog pause
        needs a fresh approval)."""
        what, kind = (("the task world does not answer", "console.stale_world") if isinstance(exc, StaleWorld)
                      else ("stale robot data", "console.stale_data"))
        if self._stale_logged == kind and (self._still_held()
                                           or self._pause_pending()):
            # the feed watch held for this already (the step met the same lost feed after it)
            reason = self.hold_reason
            self.pause_now("watchdog")
            self.hold_reason = reason
            return
        log.warning("%s: %s", what, exc)
        await self._hold("watchdog", log_kind=kind, extra={"reason": f"{what}: {exc}"})
        self._stale_logged = kind
        self.hold_reason = f"{what} ({exc})"

    async def watch_feeds(self, check: Callable[[], None], period_s: float = 0.05) -> None:
        """Hold when a robot feed stops during autonomous motion, whatever the step is doing.

        The step meets :class:`StaleData` itself at its next robot read, but a step busy
        computing (a needle estimate) reads none for a while; this watch does not wait for it.
        The step's own stale error then finds the hold already logged (see :meth:`_stale`)."""
        while True:
            await asyncio.sleep(period_s)
            if not self._moving() or self._still_held() or self._pause_pending():
                continue
            self._stale_logged = ""  # running again: a new loss is a new hold
            try:
                check()
            except StaleData as exc:
                await self._stale(exc)

    async def watchdog(self, period_s: float = 0.05) -> None:
        """Hold when no operator has been seen for the timeout during autonomous motion."""
        while True:
            await asyncio.sleep(period_s)
            if (self._moving() and not self._pause_pending()
                    and self.presence.seconds_without_operator() > self.presence.timeout_s):
                # (a hold already requested is on its way to the machine: not logged again)
                await self._hold("watchdog", log_kind="console.watchdog",
                                 extra={"reason": "no operator client connected for "
                                        f"{self.presence.timeout_s:g} s"})

    async def shutdown(self) -> None:
        """Stop taking commands and hold: the last thing the console does to the robot."""
        self._accepting = False
        for key in list(self._bursts):
            try:
                await self._close_burst(key)
            except Exception:  # noqa: BLE001 - the counts are a courtesy; the hold matters
                log.exception("shutdown: could not log a pause burst")
        if not self.terminal:
            try:
                await self._hold("shutdown", log_kind="console.shutdown")
            except Exception:  # noqa: BLE001 - the hold itself happened first; the log may be gone
                log.exception("shutdown: could not log the hold")
        while not self._queue.empty():
            p = self._queue.get_nowait()
            if p.future is not None and not p.future.done():
                p.future.set_exception(CommandRejected("shutting_down", "the console is stopping", 503))

    # -- helpers ---------------------------------------------------------------------------

    def _locked(self, fn: Callable[..., Any], *args: Any) -> Any:
        with self._run_lock:
            out = fn(*args)
            t = time.monotonic()
            self._snapshot = self._live = self.run.status()
            self._live_t = t
            self._machine = self._live_machine = self.run.state
            self._version += 1
            return out

    async def refresh(self, period_s: float = 0.1) -> None:
        """Keep a live snapshot for the views while a long step runs in its worker.

        ``Controller.status`` only reads immutable values and the simulator's guarded state,
        so it may run beside ``step``; the owner's own snapshot stays the one it decides on.
        """
        while True:
            await asyncio.sleep(period_s)
            v, t = self._version, time.monotonic()
            snap, state = await asyncio.to_thread(lambda: (self.run.status(), self.run.state))
            if v == self._version:  # not older than what the owner took meanwhile
                self._live, self._live_machine, self._live_t = snap, state, t

    @property
    def phase(self) -> Phase:
        return self._machine.phase

    @property
    def terminal(self) -> bool:
        return self._machine.terminal

    def _may_step(self) -> bool:
        """Tick the run unless it waits for a person (approval, pause, failure, take-over);
        an ended run is ticked until it has closed its trial (``trial_end``)."""
        if self.error or self.log_problem:
            return False
        if self.terminal:
            return not getattr(self.run, "finished", True)
        return self.phase in _TICKING

    def _pause_pending(self) -> bool:
        """A hold the run has made and its machine has not reached PAUSED for yet."""
        return getattr(self.run, "pause_pending", None) is not None

    def _moving(self) -> bool:
        return self.phase in m.ACTIVE

    def _as_held(self, state: m.MachineState) -> m.MachineState:
        """The state commands are judged on (and the status's ``allowed`` read from): while a
        hold is on its way to the machine (the run holds, its Pause is queued), the PAUSED
        state it lands in (``machine.apply`` of that Pause). A command accepted then queues
        behind that Pause, so the owner applies it once the machine is PAUSED, checked again
        on the state it then has."""
        source = getattr(self.run, "pause_pending", None)
        if source is None or not self._pause_queued or m.Pause not in m.allowed(state):
            return state
        return m.apply(state, m.Pause(source), 0.0)[0]

    async def _after(self, events: list[Any]) -> list[Record]:
        recs = []
        if any(ev.kind == "transition" and ev.data.get("to") == Phase.AWAITING_APPROVAL.value for ev in events):
            # an approval must come from a view of this wait: the status shows the new phase
            # (the run's snapshot) from before these records are logged, so from this seq on
            self._awaiting_seq = self.last_seq
        for ev in events:
            if ev.kind == "transition":
                self.last_reason = str(ev.data.get("reason", ""))
            recs.append(await self._log(ev.kind, dict(ev.data), t_s=ev.t_s))
        return recs

    async def _log(self, kind: str, data: dict[str, Any], t_s: float | None = None) -> Record:
        t = self._sim_time() if t_s is None else t_s
        rec = await asyncio.to_thread(self.store.append, self.run_id, kind, jsonable(data), t)
        self.last_seq = rec.seq
        self._publish({"type": "event", "record": rec.to_dict()})
        return rec

    def _publish(self, msg: dict[str, Any]) -> None:
        for q in list(self._subscribers):
            if q.full():
                try:
                    q.get_nowait()
                except asyncio.QueueEmpty:
                    pass
            q.put_nowait(msg)

    def subscribe(self) -> asyncio.Queue:
        q: asyncio.Queue = asyncio.Queue(maxsize=256)
        self._subscribers.add(q)
        return q

    def unsubscribe(self, q: asyncio.Queue) -> None:
        self._subscribers.discard(q)

    async def broadcast_status(self, period_s: float = 0.1) -> None:
        while True:
            await asyncio.sleep(period_s)
            if self._subscribers:
                self._publish({"type": "status", "status": self.status()})

    # -- safety: hold now, from any thread -------------------------------------------------

    def pause_now(self, source: str) -> float:
        """Hold both arms at once (thread-safe, no queue); returns the hold time in ms."""
        t0 = time.perf_counter()
        try:  # a request made while already paused is served by that hold (the run's rule)
            self.run.request_pause(source)
        except Exception:  # never let one arm's error keep the other moving
            log.exception("request_pause failed; holding each arm directly")
            if self._hold_fallback is None:
                raise
            self._hold_fallback()
        self.hold_reason = source
        ms = (time.perf_counter() - t0) * 1000.0
        self._read_arms()
        return ms

    def _read_arms(self) -> None:
        """The arms' operating states right after a hold, for the status until a newer
        snapshot comes (a run that cannot read them cheaply: nothing)."""
        read = getattr(self.run, "arm_states", None)
        if read is None:
            return
        t = time.monotonic()
        try:
            self._arms_read = (t, dict(read()))
        except Exception:  # noqa: BLE001 - a view's detail; the hold itself happened
            log.exception("cannot read the arms' states after a hold")

    async def _hold(
        self, source: str, log_kind: str, extra: dict[str, Any] | None = None,
        authenticated: bool | None = None, hold_ms: float | None = None,
    ) -> tuple[Record, float]:
        if hold_ms is None:
            hold_ms = self.pause_now(source)
        data: dict[str, Any] = {"source": source, "hold_ms": round(hold_ms, 3), "phase": self.phase.value}
        if getattr(self.run, "hold_problem", ""):  # an arm could not confirm its pause (e.g. it is gone)
            data["hold_problem"] = self.run.hold_problem
        if authenticated is not None:
            data["authenticated"] = authenticated
        rec = await self._log(log_kind, {**data, **(extra or {})})
        if self._accepting:
            self._queue_pause(source)
        return rec, hold_ms

    def _queue_pause(self, source: str) -> None:
        """The machine's side of a hold: the owner moves it to PAUSED."""
        self._pause_queued = True
        self._queue.put_nowait(_Pending(m.Pause(source), None))

    async def pause(
        self, source: str, authenticated: bool, *, caller: str = "", hold_ms: float | None = None,
        extra: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        """Anyone may pause; the reply comes once the arms hold and the request is logged.

        ``caller`` is the server's own description of who asked (its address); ``hold_ms``
        is given when the caller already held (:meth:`pause_now`) before this call. Requests
        are coalesced per caller: a repeat within :data:`PAUSE_BURST_S` of the last one while
        the robot still holds from it holds again but writes nothing; the burst's count is
        logged (``console.pause_burst``) once it ends, so a flood cannot fill the disk."""
        if hold_ms is None:
            hold_ms = self.pause_now(source)
        key = (caller or source, authenticated)
        now = time.monotonic()
        burst = self._bursts.get(key)
        if burst is not None and now - burst.last <= PAUSE_BURST_S \
                and now - burst.first <= PAUSE_BURST_MAX_S and self._still_held():
            burst.count += 1
            burst.last = now
            self._watch_burst(key)
            return {"ok": True, "held": True, "hold_ms": hold_ms, "seq": burst.seq,
                    "coalesced": burst.count,
                    "message": f"robot holding (repeat {burst.count} of #{burst.seq}, counted)"}
        await self._close_burst(key)
        data = {"caller": caller, **(extra or {})} if caller else dict(extra or {})
        rec, _ = await self._hold(source, "console.pause_request", extra=data,
                                  authenticated=authenticated, hold_ms=hold_ms)
        self._bursts[key] = _Burst(rec.seq, now, now)
        return {"ok": True, "held": True, "hold_ms": hold_ms, "seq": rec.seq, "coalesced": 0,
                "message": f"robot holding (logged #{rec.seq})"}

    def _still_held(self) -> bool:
        """The last logged pause still holds: the machine is PAUSED (or ended, or held for good
        after a failure), or its Pause is still queued for the owner."""
        return (self._pause_queued or self.terminal or self.phase is Phase.PAUSED
                or bool(self.error or self.log_problem))

    def _watch_burst(self, key: tuple[str, bool]) -> None:
        """Log the burst's count once the caller has been quiet for PAUSE_BURST_S."""
        burst = self._bursts[key]
        if burst.timer is None and self._loop is not None:
            burst.timer = self._loop.call_later(PAUSE_BURST_S, self._burst_timer, key)

    def _burst_timer(self, key: tuple[str, bool]) -> None:
        burst = self._bursts.get(key)
        if burst is None:
            return
        burst.timer = None
        quiet = time.monotonic() - burst.last
        if quiet >= PAUSE_BURST_S or time.monotonic() - burst.first > PAUSE_BURST_MAX_S:
            asyncio.ensure_future(self._close_burst(key))
        else:
            burst.timer = self._loop.call_later(PAUSE_BURST_S - quiet, self._burst_timer, key)

    async def _close_burst(self, key: tuple[str, bool]) -> None:
        burst = self._bursts.pop(key, None)
        if burst is None:
            return
        if burst.timer is not None:
            burst.timer.cancel()
        if burst.count:
            await self._log("console.pause_burst", {"caller": key[0], "authenticated": key[1],
                                                    "first_seq": burst.seq, "repeats": burst.count})

    def pause_from_thread(self, source: str, authenticated: bool) -> None:
        """For viser's threads: hold at once here, then log and queue on the session's loop."""
        hold_ms = self.pause_now(source)
        assert self._loop is not None
        asyncio.run_coroutine_threadsafe(
            self.pause(source, authenticated, caller=source, hold_ms=hold_ms), self._loop)

    # -- operator commands (through the owner task) ----------------------------------------

    async def submit(self, cmd: Request) -> dict[str, Any]:
        """The one path for operator commands (REST, dashboard, 3D panel).

        Refused with the reason (409) before any effect unless the machine accepts ``cmd`` on
        the run's current state; a command that holds first (``machine.HOLDS_FIRST``: a
        take-over, an abort) while the arms may be moving holds them here, before the owner
        reaches the queue. A pause goes to :meth:`pause`.

        The owner checks again on the state it then has: from a subtask (where both are
        always accepted) only the trial's end can come in between, where a hold changes
        nothing.
        """
        if isinstance(cmd, m.Pause):
            return await self.pause(cmd.source, authenticated=True)
        if isinstance(cmd, SeenApproval):
            self._refuse_stale_view(cmd)
            cmd = cmd.approve
        elif isinstance(cmd, m.Approve):
            raise CommandRejected("stale_view", "an approval must name the run and the status "
                                  "sequence number it approves", 409)
        self._refuse_unless_accepted(cmd, self._as_held(self._machine))
        if isinstance(cmd, m.HOLDS_FIRST) and self._machine.phase in m.ACTIVE:  # the arms may be moving
            self.pause_now(f"{cmd.name}:{cmd.operator}")
        assert self._loop is not None
        fut = self._loop.create_future()
        self._queue.put_nowait(_Pending(cmd, fut))
        return await fut

    def submit_threadsafe(self, cmd: Request) -> concurrent.futures.Future:
        """:meth:`submit` from another thread (viser's callbacks)."""
        assert self._loop is not None
        return asyncio.run_coroutine_threadsafe(self.submit(cmd), self._loop)

    def _refuse_stale_view(self, seen: SeenApproval) -> None:
        if seen.run_id != self.run_id:
            raise CommandRejected("stale_view", f"that view is of run {seen.run_id}, this is run "
                                  f"{self.run_id}: review the current plan", 409, run_id=self.run_id)
        if not self._awaiting_seq <= seen.status_seq <= self.last_seq:
            raise CommandRejected("stale_view", f"that view (#{seen.status_seq}) is older than this "
                                  f"approval wait (#{self._awaiting_seq}): review the current plan", 409,
                                  awaiting_since_seq=self._awaiting_seq)

    def _refuse_unless_accepted(self, cmd: Request, state: m.MachineState) -> None:
        """Raise :class:`CommandRejected` unless ``cmd`` may be applied to ``state`` now."""
        if not self._accepting:
            raise CommandRejected("shutting_down", "the console is stopping", 503)
        if self.error:
            raise CommandRejected("controller_failed", f"the controller failed ({self.error}); "
                                  "the robot holds: restart the console", 409)
        if self.log_problem:
            raise CommandRejected("log_unverified", f"{self.log_problem}; the robot holds: "
                                  "start the console on a log that verifies", 409)
        if isinstance(cmd, SetSpeed):
            if self._set_speed is None:
                raise CommandRejected("unsupported", "this run has no adjustable pace", 409)
            return
        if isinstance(cmd, m.Approve) and state.phase is Phase.AWAITING_APPROVAL \
                and (cmd.suture_hash, cmd.suture) != (state.suture_hash, state.suture):
            raise CommandRejected(
                "plan_changed", f"suture {state.suture}'s plan is not the one shown: review it and "
                "approve that one", 409, suture=state.suture, suture_hash=state.suture_hash)
        try:
            m.apply(state, cmd, 0.0)  # pure: would the machine take it? (nothing changes)
        except m.InvalidCommand as exc:
            raise CommandRejected("wrong_state", str(exc), 409, phase=state.phase.value,
                                  allowed=list(m.allowed_names(state))) from exc

    async def _handle(self, p: _Pending) -> None:
        name = p.cmd.name
        try:
            result = await self._dispatch(p.cmd)
        except CommandRejected as exc:
            result = exc
        except (StaleData, StaleWorld) as exc:  # the command met a lost feed: hold, as in a step
            await self._stale(exc)
            result = CommandRejected("stale_data", f"{name} refused: {self.hold_reason}; "
                                     "the robot holds", 409)
        except m.InvalidCommand as exc:  # the run refused it (nothing changed)
            result = CommandRejected("wrong_state", str(exc), 409, phase=self.phase.value)
        except Exception as exc:  # a bug: hold
            log.exception("command %s failed", name)
            self.pause_now("error")
            await self._log("console.error", {"command": name, "error": repr(exc)})
            result = CommandRejected("internal_error", f"{name} failed: {exc}; the robot holds", 500)
        if p.future is None or p.future.done():
            return
        if isinstance(result, BaseException):
            p.future.set_exception(result)
        else:
            p.future.set_result(result)

    async def _dispatch(self, cmd: Request) -> dict[str, Any]:
        """In the owner task, on the run's state as it is now."""
        if isinstance(cmd, m.Pause):  # the hold already happened; move the machine to PAUSED
            try:
                if self.error or m.Pause not in m.allowed(self._machine):
                    return {"ok": True, "phase": self.phase.value}
                return await self._submit(cmd)
            finally:
                self._pause_queued = False
        self._refuse_unless_accepted(cmd, self._machine)
        if isinstance(cmd, SetSpeed):
            assert self._set_speed is not None
            self._set_speed(cmd.factor)
            self._speed = cmd.factor
            await self._log("console.speed", {"factor": cmd.factor})
            return {"ok": True, "speed": cmd.factor, "message": f"speed x{cmd.factor:g}"}
        if isinstance(cmd, m.Approve):  # committed (fsync'd) before the run may act on it
            await self._log("console.approval", {"operator": cmd.operator, "plan_hash": self._machine.plan_hash,
                                                 "suture_hash": cmd.suture_hash, "suture": cmd.suture})
        return await self._submit(cmd)

    async def _submit(self, cmd: m.Command) -> dict[str, Any]:
        events = await asyncio.to_thread(self._locked, self.run.submit, cmd)
        recs = await self._after(events)
        if self.phase is not Phase.PAUSED:
            self.hold_reason = ""
        return {"ok": True, "phase": self.phase.value, "seq": recs[-1].seq if recs else self.last_seq,
                "message": f"{cmd.name}: now {self.phase.value}"}

    # -- what the API and the views show ---------------------------------------------------

    def plan_hash(self) -> str | None:
        return self._machine.plan_hash or None

    def suture(self) -> int:
        return self._machine.suture

    def status(self) -> dict[str, Any]:
        """A JSON snapshot (cheap: built from the snapshot the owner keeps)."""
        s = self._live if self._live is not None else self._snapshot
        state = self._live_machine
        # The arms hold as soon as a pause is requested; the machine reaches PAUSED at its
        # next safe point (a motion's end, the next measurement). The robot is held now:
        # the status says PAUSED now (``machine_phase`` is where the machine still is).
        # What it accepts is what PAUSED accepts (:meth:`_as_held`): Resume is not refused
        # while the banner says PAUSED.
        pending = self._pause_pending() and not state.terminal
        held = state.phase is Phase.PAUSED or pending
        phase = Phase.PAUSED.value if pending else state.phase.value
        allowed = [] if self.error or self.log_problem else list(m.allowed_names(self._as_held(state)))
        if "pause" not in allowed:
            allowed.append("pause")  # the console holds at any time (not a machine command then)
        return {
            "run_id": self.run_id,
            "phase": phase,
            "machine_phase": state.phase.value,
            "suture": state.suture,
            "n_sutures": state.n_sutures,
            "paused": held,
            "awaiting_approval": state.phase is Phase.AWAITING_APPROVAL,
            "finished": state.terminal,
            "hold_reason": self.hold_reason or _get(s, "pause_source", "") or "",
            "reason": self.last_reason,
            "error": self.error,
            "log_problem": self.log_problem,
            "plan": jsonable(plan_world(s, self.T_world_left)),
            "needle": jsonable(needle_world(s, self.T_world_left)),
            "robot": self._robot_view(s, held),
            "operators": self.presence.operators(),
            "seconds_without_operator": round(self.presence.seconds_without_operator(), 2),
            "speed": self._speed,
            "t_s": float(self._sim_time()),
            "allowed": allowed,
            "last_seq": self.last_seq,
            # a real dVRK's take-over: whether the surgeon console teleoperates the PSMs now
            "teleop": getattr(_get(s, "world"), "teleop_enabled", None),
            "recovered_from": self.recovered_from,
            "recovery": None if self.resume is None else jsonable(self.resume.to_dict()),
        }

    def _robot_view(self, snapshot: Any, held: bool) -> dict[str, Any]:
        """The arms as the snapshot has them; while held, each arm's operating state as read
        at the hold if that read is newer than the snapshot (it may be up to a refresh
        period old: the status must not show a held arm ENABLED)."""
        robot = jsonable(_get(snapshot, "robot", {}) or {})
        arms = self._arms_read
        if held and arms is not None and arms[0] >= self._live_t:
            for name, state in arms[1].items():
                if isinstance(robot.get(name), dict):
                    robot[name]["operating_state"] = state
        return robot

    def metrics(self) -> dict[str, Any]:
        """Table I columns (``core.metrics``) from the durable log: this run and all runs."""
        try:
            from core import metrics as core_metrics
        except ImportError:  # the controller's metrics module is not installed
            return {"run_id": self.run_id, "this_run": {"trials": 0}, "all_runs": {"trials": 0},
                    "error": "core.metrics is not available"}

        from console.recovery import trial_runs, trials

        def events(runs: list[str]) -> list[Any]:  # one trial: the runs it spans, in order
            return _events_of([r for rid in runs for r in self.store.records(run_id=rid)])

        def of(chains: list[list[str]]) -> dict[str, Any]:
            evs = [events(c) for c in chains]
            evs = [t for t in evs if any(e.kind == "trial_start" for e in t)]
            if not evs:
                return {"trials": 0}
            return {**jsonable(core_metrics.table_row(evs)),
                    "paper_rows": jsonable(core_metrics.paper_rows(evs))}

        mine = trial_runs(self.store, self.run_id)
        ended = [c for c in trials(self.store) if c != mine or self.terminal]
        return {"run_id": self.run_id, "trial_runs": mine, "this_run": of([mine]),
                # the trials that ended (or were interrupted), without the one in progress
                "all_runs": of(ended)}


def _events_of(records: list[Record]) -> list[Any]:
    from core.events import KINDS, Event

    return [Event(r.t_s, r.kind, r.data) for r in records if r.kind in KINDS]
