"""One supervised suturing run: the single owner of the controller's state machine.

Every command reaches the run through one asyncio queue and one owner task, so the state
machine (``core.control.runner.SutureRun``) is never touched by two threads at once. The
blocking work (a controller tick: perception, rendering, waiting on simulated motion) runs in
a worker thread so the event loop stays free for the API, the WebSocket and the watchdog.

Safety rules enforced here, on top of the state machine's own gates:

* an approval is committed to the durable log *before* it is submitted to the run, and it
  must carry the hash of the plan currently shown; a changed plan needs a new approval;
* pause does not queue: ``request_pause`` (thread-safe, holds both arms at once) is called
  directly from the caller's thread, then the pause is logged and acknowledged;
* if no operator client has been seen for ``presence_timeout_s`` during autonomous motion
  the robot holds and needs a fresh approval: reconnecting never resumes by itself;
* a run found unfinished in the log at start-up (the server was killed) comes back paused
  and needs a fresh approval;
* a controller step that meets ``core.robot.StaleData`` (the robot's state feed stopped: in
  the simulator, its real-time stepping thread stalled or died) holds both arms, logs
  ``console.stale_data`` with the reason and pauses as the watchdog does: resuming goes
  back to AWAITING_APPROVAL, so only a fresh approval moves again.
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
from typing import Any, Callable, Protocol

import numpy as np

from console.store import EventStore, Record
from core.robot import StaleData

log = logging.getLogger("stitch.session")

COMMANDS = ("approve", "pause", "resume", "takeover", "handback", "abort", "speed")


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
    """What the session needs of ``core.control.runner.SutureRun``."""

    def step(self) -> list[Any]: ...
    def submit(self, cmd: Any) -> list[Any]: ...
    def request_pause(self, source: str) -> None: ...
    def status(self) -> Any: ...


def new_run_id() -> str:
    return time.strftime("%Y%m%d-%H%M%S", time.gmtime()) + "-" + uuid.uuid4().hex[:6]


@dataclasses.dataclass
class _Pending:
    name: str
    args: dict[str, Any]
    future: asyncio.Future


class Session:
    """Owns one ``SutureRun``: the only code that calls its ``step``/``submit``.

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
    ) -> None:
        self.store = store
        self.run = run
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
        self._live: Any = None  # refreshed during steps too: display
        self._version = 0
        self._accepting = True
        self.recovered_from: str | None = None
        self.hold_reason = ""
        self.last_reason = ""  # why the run is where it is (the last transition's reason)
        self.error = ""  # set once the controller failed: the robot holds for good
        self.last_seq = 0

    # -- life cycle ------------------------------------------------------------------------

    async def open(self) -> None:
        """Bind to the running loop, recover an interrupted run, take the first snapshot."""
        self._loop = asyncio.get_running_loop()
        self._snapshot = await asyncio.to_thread(self._locked, self.run.status)
        previous = await asyncio.to_thread(self._interrupted_run)
        await self._log("console.run_start", {"recovered_from": previous})
        if previous is not None:
            # The server died mid-trial: come back holding; only a fresh approval moves.
            self.recovered_from = previous
            await self._hold("recovery", log_kind="console.recovered",
                             extra={"previous_run": previous})

    def _interrupted_run(self) -> str | None:
        """The last run in the log if it had been approved to move and never ended."""
        last = self.store.last()
        if last is None:
            return None
        kinds = {r.kind for r in self.store.records(run_id=last.run_id)}
        if "trial_end" in kinds or "approval" not in kinds:
            return None
        return last.run_id

    async def owner(self) -> None:
        """The one task that drives the run: commands first, then a tick when motion is allowed."""
        while True:
            if self._may_step():
                while not self._queue.empty():
                    await self._handle(self._queue.get_nowait())
                if self._may_step():
                    try:
                        events = await asyncio.to_thread(self._locked, self.run.step)
                        await self._after(events)
                    except StaleData as exc:  # the feed stopped: hold, approve again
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
            await self._log("console.error", {"error": self.error, "phase": self.phase})
        except Exception:
            log.exception("cannot log the failure")

    async def _stale(self, exc: StaleData) -> None:
        """The robot's state is no longer current: hold, and pause as the watchdog does
        (``core.control.machine``: resuming a watchdog pause needs a fresh approval)."""
        log.warning("stale robot data: %s", exc)
        await self._hold("watchdog", log_kind="console.stale_data",
                         extra={"reason": f"stale robot data: {exc}"})
        self.hold_reason = f"stale robot data ({exc})"

    async def watchdog(self, period_s: float = 0.05) -> None:
        """Hold when no operator has been seen for the timeout during autonomous motion."""
        while True:
            await asyncio.sleep(period_s)
            if self._moving() and self.presence.seconds_without_operator() > self.presence.timeout_s:
                await self._hold("watchdog", log_kind="console.watchdog",
                                 extra={"reason": "no operator client connected for "
                                        f"{self.presence.timeout_s:g} s"})

    async def shutdown(self) -> None:
        """Stop taking commands and hold: the last thing the console does to the robot."""
        self._accepting = False
        if not self.terminal:
            try:
                await self._hold("shutdown", log_kind="console.shutdown")
            except Exception:  # noqa: BLE001 - the hold itself happened first; the log may be gone
                log.exception("shutdown: could not log the hold")
        while not self._queue.empty():
            p = self._queue.get_nowait()
            if not p.future.done():
                p.future.set_exception(CommandRejected("shutting_down", "the console is stopping", 503))

    # -- helpers ---------------------------------------------------------------------------

    def _locked(self, fn: Callable[..., Any], *args: Any) -> Any:
        with self._run_lock:
            out = fn(*args)
            self._snapshot = self._live = self.run.status()
            self._version += 1
            return out

    async def refresh(self, period_s: float = 0.1) -> None:
        """Keep a live snapshot for the views while a long step runs in its worker.

        ``SutureRun.status`` only reads immutable values and the simulator's guarded state,
        so it may run beside ``step``; the owner's own snapshot stays the one it decides on.
        """
        while True:
            await asyncio.sleep(period_s)
            v = self._version
            snap = await asyncio.to_thread(self.run.status)
            if v == self._version:  # not older than what the owner took meanwhile
                self._live = snap

    @property
    def phase(self) -> str:
        return _phase_name(self._snapshot)

    @property
    def terminal(self) -> bool:
        return self.phase in ("DONE", "ABORTED")

    def _may_step(self) -> bool:
        """Tick the run unless it waits for a person (approval, pause, failure, take-over);
        an ended run is ticked until it has closed its trial (``trial_end``)."""
        if self.error:
            return False
        if self.terminal:
            return not getattr(self.run, "finished", True)
        return self.phase not in _WAITING

    def _moving(self) -> bool:
        return self.phase in _MOTION

    async def _after(self, events: list[Any]) -> list[Record]:
        recs = []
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
        try:
            self.run.request_pause(source)
        except Exception:  # never let one arm's error keep the other moving
            log.exception("request_pause failed; holding each arm directly")
            if self._hold_fallback is None:
                raise
            self._hold_fallback()
        self.hold_reason = source
        return (time.perf_counter() - t0) * 1000.0

    async def _hold(
        self, source: str, log_kind: str, extra: dict[str, Any] | None = None,
        authenticated: bool | None = None,
    ) -> tuple[Record, float]:
        hold_ms = self.pause_now(source)
        data: dict[str, Any] = {"source": source, "hold_ms": round(hold_ms, 3), "phase": self.phase}
        if authenticated is not None:
            data["authenticated"] = authenticated
        rec = await self._log(log_kind, {**data, **(extra or {})})
        if self._accepting:
            self._queue.put_nowait(_Pending("pause", {"source": source}, self._loop.create_future()))
        return rec, hold_ms

    async def pause(self, source: str, authenticated: bool) -> dict[str, Any]:
        """Anyone may pause; the reply comes once the arms hold and the request is logged."""
        rec, hold_ms = await self._hold(source, "console.pause_request", authenticated=authenticated)
        return {"ok": True, "held": True, "hold_ms": hold_ms, "seq": rec.seq,
                "message": f"robot holding (logged #{rec.seq})"}

    def pause_from_thread(self, source: str, authenticated: bool) -> None:
        """For viser's threads: hold at once here, then log and queue on the session's loop."""
        self.pause_now(source)
        assert self._loop is not None
        asyncio.run_coroutine_threadsafe(self.pause(source, authenticated), self._loop)

    # -- operator commands (through the owner task) ----------------------------------------

    async def _command(self, name: str, **args: Any) -> dict[str, Any]:
        if not self._accepting:
            raise CommandRejected("shutting_down", "the console is stopping", 503)
        assert self._loop is not None
        fut = self._loop.create_future()
        self._queue.put_nowait(_Pending(name, args, fut))
        return await fut

    async def approve(self, plan_hash: str, operator: str) -> dict[str, Any]:
        return await self._command("approve", plan_hash=plan_hash, operator=operator)

    async def resume(self, operator: str) -> dict[str, Any]:
        return await self._command("resume", operator=operator)

    async def takeover(self, operator: str) -> dict[str, Any]:
        self.pause_now(f"takeover:{operator}")  # the robot holds before the queue is reached
        return await self._command("takeover", operator=operator)

    async def handback(self, operator: str, error_type: str, note: str, choice: str) -> dict[str, Any]:
        return await self._command(
            "handback", operator=operator, error_type=error_type, note=note, choice=choice
        )

    async def abort(self, operator: str) -> dict[str, Any]:
        self.pause_now(f"abort:{operator}")
        return await self._command("abort", operator=operator)

    async def set_speed(self, factor: float) -> dict[str, Any]:
        return await self._command("speed", factor=factor)

    def command_threadsafe(self, name: str, args: dict[str, Any]) -> concurrent.futures.Future:
        """For viser's threads: run one command on the session's loop."""
        coro = {
            "approve": lambda: self.approve(args["plan_hash"], args["operator"]),
            "resume": lambda: self.resume(args["operator"]),
            "takeover": lambda: self.takeover(args["operator"]),
            "handback": lambda: self.handback(
                args["operator"], args["error_type"], args["note"], args["choice"]
            ),
            "abort": lambda: self.abort(args["operator"]),
        }[name]()
        assert self._loop is not None
        return asyncio.run_coroutine_threadsafe(coro, self._loop)

    async def _handle(self, p: _Pending) -> None:
        try:
            result = await self._dispatch(p.name, p.args)
        except CommandRejected as exc:
            result = exc
        except StaleData as exc:  # the command met a lost feed: hold, as in a step
            await self._stale(exc)
            result = CommandRejected("stale_data", f"{p.name} refused: {self.hold_reason}; "
                                     "the robot holds", 409)
        except Exception as exc:  # an InvalidCommand from the machine, or a bug: hold
            if type(exc).__name__ == "InvalidCommand":
                result = CommandRejected("wrong_state", str(exc), 409, phase=self.phase)
            else:
                log.exception("command %s failed", p.name)
                self.pause_now("error")
                await self._log("console.error", {"command": p.name, "error": repr(exc)})
                result = CommandRejected("internal_error", f"{p.name} failed: {exc}; the robot holds", 500)
        if p.future.done():
            return
        if isinstance(result, BaseException):
            p.future.set_exception(result)
        else:
            p.future.set_result(result)

    async def _dispatch(self, name: str, args: dict[str, Any]) -> dict[str, Any]:
        from core.control import machine as m

        phase = self.phase
        if self.error and name not in ("pause",):
            raise CommandRejected("controller_failed", f"the controller failed ({self.error}); "
                                  "the robot holds: restart the console", 409)
        if name == "pause":  # the hold already happened; move the machine to PAUSED
            if phase in ("PAUSED", "DONE", "ABORTED"):
                return {"ok": True, "phase": phase}
            return await self._submit(m.Pause(args["source"]))
        if name == "speed":
            if self._set_speed is None:
                raise CommandRejected("unsupported", "this run has no adjustable pace", 409)
            self._set_speed(args["factor"])
            self._speed = args["factor"]
            await self._log("console.speed", {"factor": args["factor"]})
            return {"ok": True, "speed": args["factor"], "message": f"speed x{args['factor']:g}"}
        if name == "approve":
            if phase != "AWAITING_APPROVAL":
                raise CommandRejected("wrong_state", f"nothing awaits approval: the run is {phase}",
                                      409, phase=phase)
            await asyncio.to_thread(self._locked, lambda: None)  # a fresh snapshot to compare
            current = self.plan_hash()
            if args["plan_hash"] != current:
                raise CommandRejected(
                    "plan_changed", "the plan changed since it was shown: review the new plan "
                    "and approve that one", 409, current_plan_hash=current)
            # Committed (fsync'd) before the run may act on it.
            await self._log("console.approval", {"operator": args["operator"],
                                                 "plan_hash": current, "suture": self.suture()})
            return await self._submit(m.Approve(args["plan_hash"], args["operator"]))
        if name == "resume":
            return await self._submit(m.Resume(args["operator"]))
        if name == "takeover":
            return await self._submit(m.TakeOver(args["operator"]))
        if name == "handback":
            return await self._submit(m.HandBack(args["operator"], args["error_type"],
                                                 args["note"], args["choice"]))
        if name == "abort":
            return await self._submit(m.Abort(args["operator"]))
        raise CommandRejected("unknown_command", f"unknown command {name!r}", 404)

    async def _submit(self, cmd: Any) -> dict[str, Any]:
        events = await asyncio.to_thread(self._locked, self.run.submit, cmd)
        recs = await self._after(events)
        if self.phase not in ("PAUSED",):
            self.hold_reason = ""
        return {"ok": True, "phase": self.phase, "seq": recs[-1].seq if recs else self.last_seq,
                "message": f"{type(cmd).__name__.lower()}: now {self.phase}"}

    # -- what the API and the views show ---------------------------------------------------

    def plan_hash(self) -> str | None:
        return _get(self._snapshot, "plan_hash") or None

    def suture(self) -> int:
        return int(_get(self._snapshot, "suture", 0) or 0)

    def status(self) -> dict[str, Any]:
        """A JSON snapshot (cheap: built from the snapshot the owner keeps)."""
        s = self._live if self._live is not None else self._snapshot
        phase = _phase_name(s)
        return {
            "run_id": self.run_id,
            "phase": phase,
            "suture": int(_get(s, "suture", 0) or 0),
            "n_sutures": int(_get(s, "n_sutures", 0) or 0),
            "paused": phase == "PAUSED",
            "awaiting_approval": phase == "AWAITING_APPROVAL",
            "finished": phase in ("DONE", "ABORTED"),
            "hold_reason": self.hold_reason or _get(s, "pause_source", "") or "",
            "reason": self.last_reason,
            "error": self.error,
            "plan": jsonable(plan_world(s, self.T_world_left)),
            "needle": jsonable(needle_world(s, self.T_world_left)),
            "robot": jsonable(_get(s, "robot", {}) or {}),
            "operators": self.presence.operators(),
            "seconds_without_operator": round(self.presence.seconds_without_operator(), 2),
            "speed": self._speed,
            "t_s": float(self._sim_time()),
            "allowed": ["pause"] if self.error else list(_ALLOWED.get(phase, ("pause",))),
            "last_seq": self.last_seq,
            "recovered_from": self.recovered_from,
        }

    def metrics(self) -> dict[str, Any]:
        """Table I columns (``core.metrics``) from the durable log: this run and all runs."""
        try:
            from core import metrics as core_metrics
        except ImportError:  # the controller's metrics module is not installed
            return {"run_id": self.run_id, "this_run": {"trials": 0}, "all_runs": {"trials": 0},
                    "error": "core.metrics is not available"}

        def of(run_ids: list[str]) -> dict[str, Any]:
            trials = [_events_of(self.store.records(run_id=r)) for r in run_ids]
            trials = [t for t in trials if any(e.kind == "trial_start" for e in t)]
            return jsonable(core_metrics.table_row(trials)) if trials else {"trials": 0}

        return {"run_id": self.run_id, "this_run": of([self.run_id]),
                "all_runs": of(self.store.run_ids())}


def _events_of(records: list[Record]) -> list[Any]:
    from core.events import KINDS, Event

    return [Event(r.t_s, r.kind, r.data) for r in records if r.kind in KINDS]


_MOTION = frozenset({"HANDOVER", "PRE_INSERTION", "INSERTION", "THREAD_SWEEP", "EXTRACTION"})
_WAITING = frozenset({"AWAITING_APPROVAL", "PAUSED", "FAILED", "TAKEN_OVER", "DONE", "ABORTED"})
_ALLOWED: dict[str, tuple[str, ...]] = {
    "IDLE": ("pause", "abort"),
    "PLANNING": ("pause", "abort"),
    "AWAITING_APPROVAL": ("approve", "pause", "takeover", "abort"),
    **{p: ("pause", "takeover", "abort") for p in _MOTION},
    "PAUSED": ("resume", "takeover", "abort", "pause"),
    "FAILED": ("takeover", "abort", "pause"),
    "TAKEN_OVER": ("handback", "abort", "pause"),
    "DONE": ("pause",),
    "ABORTED": ("pause",),
}


def _get(obj: Any, name: str, default: Any = None) -> Any:
    if obj is None:
        return default
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)


def _phase_name(snapshot: Any) -> str:
    p = _get(snapshot, "phase", "IDLE")
    return p.value if isinstance(p, enum.Enum) else str(p)


def _to_world(T_world_left: np.ndarray | None, p: Any) -> np.ndarray:
    a = np.asarray(p, dtype=float)
    if T_world_left is None:
        return a
    return a @ T_world_left[:3, :3].T + T_world_left[:3, 3]


def plan_world(snapshot: Any, T_world_left: np.ndarray | None) -> dict[str, Any] | None:
    """The current plan (``core.alignment.SuturePlan``, left camera frame) in the world frame."""
    plan, h = _get(snapshot, "plan"), _get(snapshot, "plan_hash")
    if plan is None or not h:
        return None
    return {
        "hash": h,
        "n": int(_get(plan, "n", len(_get(plan, "insertion")))),
        "insertion": _to_world(T_world_left, _get(plan, "insertion")),
        "extraction": _to_world(T_world_left, _get(plan, "extraction")),
        "centreline": _to_world(T_world_left, _get(plan, "centreline")),
        "frame": "world" if T_world_left is not None else "left_camera",
    }


def needle_world(snapshot: Any, T_world_left: np.ndarray | None) -> dict[str, Any] | None:
    """The last needle estimate (``core.needle.pose.NeedlePose``) in the world frame."""
    pose = _get(snapshot, "needle")
    if pose is None:
        return None if _get(snapshot, "needle_found") is None else {"found": False}
    R = np.eye(3) if T_world_left is None else T_world_left[:3, :3]
    cov = np.asarray(_get(pose, "covariance"), dtype=float)
    sigma = float(np.sqrt(max(np.trace(cov[:3, :3]), 0.0) / 3.0)) if cov.shape == (13, 13) else 0.0
    return {
        "found": True,
        "center_world": _to_world(T_world_left, _get(pose, "center")),
        "normal_world": R @ np.asarray(_get(pose, "normal"), dtype=float),
        "tip_world": _to_world(T_world_left, _get(pose, "tip")),
        "swage_world": _to_world(T_world_left, _get(pose, "swage")),
        "radius_m": float(_get(pose, "radius_m")),
        "sigma_m": sigma,
        "confidence": float(_get(pose, "confidence", 0.0)),
        "quality": jsonable(_get(pose, "quality", "")),
        "n_measurements": int(_get(pose, "n_measurements", 0)),
    }
