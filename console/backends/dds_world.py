"""The simulator's task world across a process boundary, over DDS (a lab's rehearsal).

On a real dVRK the tissue answers by itself (``console.dds_run.TeleopWorld``). The dVRK
stand-in (``stitch sim-dvrk --dds``) runs the simulator's task physics
(``core.sim.task_world.SimWorld``) in its own process; :class:`WorldServer` serves it there
and :class:`RemoteWorld` is the console's ``TaskWorld`` that forwards every call to it, on
the simulator-only topics of :mod:`console.backends.world_wire`, so suture outcomes (the
grasp, the bite, the thread, the cinch) are decided by the other process's physics.

The rules, like those of the arms over DDS:

* every call is a request with an id, answered within ``timeout_s`` or :class:`StaleWorld`
  is raised (the run holds with the reason, as on stale robot data);
* a call repeated after an unanswered one (the same operation with the same arguments: the
  controller retries the step it was at) reuses the request id, and the server answers a
  request id it has seen from its record, so nothing happens twice in the world;
* the server answers one request at a time on a worker thread of its own, never on the DDS
  dispatch thread that obeys the arms' commands (a hold never waits for physics);
* take-over and hand-back stay the dVRK console's teleoperation (``DvrkTeleop``): in the
  stand-in "the surgeon's teleoperation" is the scripted correction
  (``core.sim.supervisor.correct``), applied to the served world when teleoperation ends,
  before the stand-in confirms it; :meth:`RemoteWorld.correct` then checks it was applied;
* ``view()`` never waits: it is the newest world view the server published (5 Hz and after
  each change), in the left camera frame; perception never sees it (it is for the 3D view).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import queue
import threading
import time
import uuid
from dataclasses import dataclass
from typing import Any, Callable

from cyclonedds.qos import Policy, Qos
from cyclonedds.util import duration

from console.backends import ros_msgs as msg
from console.backends import world_wire as wire
from console.backends.dds import EVENT_READER_QOS, DdsLink, ros_topic
from console.backends.dds_robot import CORRECTION, TELEOP_ENABLE, TELEOP_ENABLED
from console.dds_run import TeleopView, TeleopWorld
from core.control.machine import HandBackChoice, Phase
from core.control.ports import StaleWorld, SubtaskReport
from core.control.subtasks import Step, SubtaskPlan
from core.needle.pose import NeedleResult
from core.sim.task_world import WorldView

log = logging.getLogger("stitch.dds_world")

VIEW_READER_QOS = Qos(  # a view is tens of kB (several fragments): reliable, newest only
    Policy.Reliability.Reliable(duration(milliseconds=100)),
    Policy.Durability.Volatile,
    Policy.History.KeepLast(1),
)


def world_topic(namespace: str, *parts: str) -> str:
    """A simulator-only topic (``/stitch_sim/...`` under the ROS namespace)."""
    return ros_topic(namespace, "stitch_sim", *parts)


class RemoteWorldError(RuntimeError):
    """The simulator's world answered, but with an error (a bug or a protocol mismatch)."""


@dataclass(frozen=True)
class RemoteView(WorldView):
    """The stand-in's world as the console shows it (left camera frame) and whether the
    dVRK console teleoperates (the dashboard's ``teleop``)."""

    teleop_enabled: bool | None = None


class RemoteWorld(TeleopWorld):
    """The controller's ``TaskWorld`` served by a simulator in another process over DDS."""

    def __init__(self, link: DdsLink, teleop: Any, namespace: str = "", timeout_s: float = 5.0,
                 resend_s: float = 1.0) -> None:
        super().__init__(teleop)
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s must be positive, got {timeout_s!r}")
        self.timeout_s, self.resend_s = float(timeout_s), float(resend_s)
        self.domain_id = link.domain_id
        self._nonce = uuid.uuid4().hex[:12]
        self._n = 0
        self._cv = threading.Condition()
        self._replies: dict[str, dict] = {}
        self._unanswered: tuple[str, str, str] | None = None  # (op, arguments, id)
        self._view: WorldView | None = None
        self._view_t = -math.inf
        self._w_request = link.writer(world_topic(namespace, "world", "request"), msg.String)
        link.reader(world_topic(namespace, "world", "reply"), msg.String, self._on_reply, EVENT_READER_QOS)
        link.reader(world_topic(namespace, "world", "view"), msg.String, self._on_view, VIEW_READER_QOS)

    # ------------------------------------------------------------------ the wire
    def _on_reply(self, sample: msg.String, _t: float) -> None:
        try:
            reply = wire.loads(sample.data, "world reply")
            rid = wire._get(reply, "id", "world reply")
        except wire.WireError as exc:
            log.warning("a world reply that is not the protocol's: %s", exc)
            return
        if not (isinstance(rid, str) and rid.startswith(self._nonce + "-")):
            return  # another console's
        with self._cv:
            self._replies[rid] = reply
            self._cv.notify_all()

    def _on_view(self, sample: msg.String, t_mono: float) -> None:
        try:
            view = wire.decode_view(wire.loads(sample.data, "world view"))
        except wire.WireError as exc:
            log.warning("a world view that is not the protocol's: %s", exc)
            return
        self._view, self._view_t = view, t_mono

    def call(self, op: str, timeout_s: float | None = None, **args: Any) -> Any:
        """``op`` in the served world; its result (:class:`StaleWorld` if no answer in time,
        :class:`RemoteWorldError` if it answers with an error)."""
        body = wire.dumps(args)
        with self._cv:
            if self._unanswered is not None and self._unanswered[:2] == (op, body):
                rid = self._unanswered[2]  # the same call again: the same request
            else:
                self._n += 1
                rid = f"{self._nonce}-{self._n}"
            self._unanswered = (op, body, rid)
        request = msg.String(wire.dumps({"id": rid, "op": op, **args}))
        limit = self.timeout_s if timeout_s is None else timeout_s
        end = time.monotonic() + limit
        with self._cv:
            while rid not in self._replies:
                now = time.monotonic()
                if now >= end:
                    raise StaleWorld(
                        f"the simulator's task world did not answer {op!r} within {limit:.1f} s "
                        f"(`stitch sim-dvrk --dds` on DDS domain {self.domain_id} stopped, stalled or "
                        "is out of reach)")
                self._w_request.write(request)  # again after resend_s: a reader matched late
                self._cv.wait(min(self.resend_s, end - now))
            reply = self._replies.pop(rid)
            self._unanswered = None
        if reply.get("ok") is not True:
            raise RemoteWorldError(f"the simulator's task world refused {op!r}: {reply.get('error', reply)}")
        return reply.get("result")

    def hello(self, timeout_s: float) -> dict | None:
        """What the served world says about itself, or None if none answers in time."""
        try:
            info = self.call("hello", timeout_s=timeout_s)
        except StaleWorld:
            return None
        return info if isinstance(info, dict) else None

    # ------------------------------------------------------------------ TaskWorld
    def begin(self, phase: Phase, suture: int, sub: SubtaskPlan) -> None:
        self.call("begin", phase=phase.value, suture=int(suture), sub=wire.encode_subtask(sub))

    def after_step(self, step: Step) -> None:
        self.call("after_step", step=wire.encode_step(step))

    def finish(self) -> SubtaskReport:
        result = self.call("finish")
        try:
            return wire.decode_report(result)
        except wire.WireError as exc:
            raise RemoteWorldError(f"the simulator's report: {exc}") from None

    def correct(self, phase: Phase, suture: int, choice: HandBackChoice) -> None:
        """Teleoperation ends (the stand-in's "surgeon" corrects as it does), then check that
        the served world applied exactly this correction."""
        before = self._corrections()
        super().correct(phase, suture, choice)
        want = {"phase": phase.value, "suture": int(suture), "choice": choice}
        end = time.monotonic() + self.timeout_s
        while True:
            now = self._corrections()
            if now["n"] > before["n"]:
                if now["n"] == before["n"] + 1 and now["last"] == want:
                    return
                raise RemoteWorldError(f"hand-back: the simulator applied {now['last']} "
                                       f"({now['n'] - before['n']} corrections), not {want}")
            if time.monotonic() >= end:
                raise StaleWorld(f"hand-back: the simulator did not apply the correction {want} within "
                                 f"{self.timeout_s:.1f} s of the end of teleoperation")
            time.sleep(0.05)

    def _corrections(self) -> dict:
        r = self.call("corrections")
        if not (isinstance(r, dict) and isinstance(r.get("n"), int)):
            raise RemoteWorldError(f"the simulator's corrections: unexpected answer {r!r}")
        return r

    def estimate_truth(self, est: NeedleResult) -> dict[str, float]:
        if not est.found:
            return {}
        r = self.call("estimate_truth", estimate=wire.encode_estimate(est))  # type: ignore[arg-type]
        if not isinstance(r, dict):
            raise RemoteWorldError(f"the simulator's estimate errors: unexpected answer {r!r}")
        return {str(k): float(v) for k, v in r.items()}

    def view(self) -> RemoteView | TeleopView:  # type: ignore[override]
        """The newest view; the teleop flag alone when none came for ``timeout_s``."""
        v = self._view
        teleop = self.teleop.enabled
        if v is None or time.monotonic() - self._view_t > self.timeout_s:
            return super().view()  # no current world to show: the teleop flag only
        return RemoteView(**{f.name: getattr(v, f.name) for f in dataclasses.fields(WorldView)},
                          teleop_enabled=teleop)


class WorldServer:
    """Serves a ``SimWorld`` on the simulator-only topics, and is the stand-in's "surgeon".

    ``lock`` guards the world against the camera's exposure; ``log`` gets one line per
    subtask report and correction (the stand-in prints them)."""

    def __init__(self, link: DdsLink, world: Any, lock: threading.Lock, T_left_world: Callable[[], Any],
                 namespace: str = "", view_hz: float = 5.0, log: Callable[[str], None] = lambda _s: None,
                 info: dict | None = None) -> None:
        self.world, self._lock = world, lock
        self._T_left_world = T_left_world
        self._log = log
        self._info = dict(info or {})
        self._period = 1.0 / view_hz
        self._jobs: queue.Queue = queue.Queue()
        self._answered: collections.OrderedDict[str, str] = collections.OrderedDict()
        self.handled = 0  # requests done in the world (a repeated one is answered, not redone)
        self.corrections = 0
        self.last_correction: dict | None = None
        self._teleop = False
        self._taken = False  # a take-over whose correction is still to come
        self._context: dict = {}
        self._subtask = ("", 0)  # the phase and suture begun (for the log)
        self._w_reply = link.writer(world_topic(namespace, "world", "reply"), msg.String)
        self._w_view = link.writer(world_topic(namespace, "world", "view"), msg.String)
        self._w_teleop = link.writer(ros_topic(namespace, *TELEOP_ENABLED), msg.Bool)
        put = lambda kind: lambda s, _t: self._jobs.put((kind, s.data))  # noqa: E731
        link.reader(world_topic(namespace, "world", "request"), msg.String, put("request"), EVENT_READER_QOS)
        link.reader(ros_topic(namespace, *CORRECTION), msg.String, put("context"), EVENT_READER_QOS)
        link.reader(ros_topic(namespace, *TELEOP_ENABLE), msg.Bool, put("teleop"), EVENT_READER_QOS)
        self._running = False
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._running = True
        self._thread = threading.Thread(target=self._loop, name="sim-dvrk-world", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop answering (requests that come later go unanswered)."""
        self._running = False
        if self._thread is not None:
            self._thread.join(5.0)

    # ------------------------------------------------------------------ the worker
    def _loop(self) -> None:
        next_view = time.monotonic()
        while self._running:
            try:
                kind, data = self._jobs.get(timeout=max(0.0, next_view - time.monotonic()))
            except queue.Empty:
                kind = None
            if not self._running:
                return
            try:
                if kind == "request":
                    self._request(data)
                elif kind == "context":
                    self._on_context(data)
                elif kind == "teleop":
                    self._on_teleop(bool(data))
            except Exception as exc:  # noqa: BLE001 - keep serving; the caller hears of it
                self._log(f"error in {kind}: {type(exc).__name__}: {exc}")
            if kind != "request" or time.monotonic() >= next_view:
                self._publish_view()
                next_view = time.monotonic() + self._period

    def _request(self, data: str) -> None:
        try:
            req = wire.loads(data, "world request")
            rid, op = wire._get(req, "id", "world request"), wire._get(req, "op", "world request")
        except wire.WireError as exc:
            self._log(f"error: {exc}")
            return  # no id to answer to
        if rid in self._answered:  # a repeated request: the same answer, nothing done twice
            self._w_reply.write(msg.String(self._answered[rid]))
            return
        self.handled += 1
        try:
            result = self._do(str(op), req)
            reply = {"id": rid, "ok": True, "result": result}
        except Exception as exc:  # noqa: BLE001 - the console is told, and holds
            reply = {"id": rid, "ok": False, "error": f"{type(exc).__name__}: {exc}"}
        text = wire.dumps(reply)
        self._answered[rid] = text
        while len(self._answered) > 64:
            self._answered.popitem(last=False)
        self._w_reply.write(msg.String(text))
        if op in ("after_step", "finish"):
            self._publish_view()  # the world changed: show it now

    def _do(self, op: str, req: dict) -> Any:
        w = self.world
        if op == "hello":
            return {**self._info, "world": type(w).__name__}
        if op == "corrections":
            return {"n": self.corrections, "last": self.last_correction}
        if op == "begin":
            sub = wire.decode_subtask(wire._get(req, "sub", "begin"))
            self._subtask = (str(wire._get(req, "phase", "begin")), int(wire._get(req, "suture", "begin")))
            with self._lock:
                w.begin(Phase(self._subtask[0]), self._subtask[1], sub)
            return None
        if op == "after_step":
            step = wire.decode_step(wire._get(req, "step", "after_step"))
            with self._lock:
                w.after_step(step)
            return None
        if op == "finish":
            with self._lock:
                report = wire.encode_report(w.finish())
            phase, suture = self._subtask
            self._log(f"world report {wire.dumps({'phase': phase, 'suture': suture, **report})}")
            return report
        if op == "estimate_truth":
            est = wire.decode_estimate(wire._get(req, "estimate", "estimate_truth"))
            with self._lock:
                return w.estimate_truth(est)
        raise wire.WireError(f"unknown operation {op!r} (known: {', '.join(wire.OPS)})")

    # ------------------------------------------------------------------ teleoperation
    def _on_context(self, data: str) -> None:
        ctx = wire.loads(data, "correction")
        self._context = ctx  # each message is whole: {phase, suture} at take-over, + choice at hand-back
        self._maybe_correct()

    def _on_teleop(self, on: bool) -> None:
        self._teleop = on
        if on:
            # a new take-over: an older hand-back's choice must not be applied to it (the
            # hand-back's own message carries phase, suture and choice together)
            self._taken, self._context = True, {}
            self._w_teleop.write(msg.Bool(True))
        elif self._taken:
            self._maybe_correct()  # confirmed once the correction is applied (now, or in _on_context)
        else:
            self._w_teleop.write(msg.Bool(False))

    def _maybe_correct(self) -> bool:
        """Apply the take-over's correction once teleoperation ended and the choice is known."""
        ctx = self._context
        if self._teleop or not self._taken or "choice" not in ctx:
            return False
        self._taken = False
        phase, suture, choice = str(ctx.get("phase", "")), int(ctx.get("suture", 0)), str(ctx["choice"])
        done: dict = {"phase": phase, "suture": suture, "choice": choice}
        try:
            with self._lock:
                self.world.correct(Phase(phase), suture, choice)
        except Exception as exc:  # noqa: BLE001 - the hand-back's check reports it
            done["error"] = f"{type(exc).__name__}: {exc}"
        self.corrections += 1
        self.last_correction = done
        self._w_teleop.write(msg.Bool(False))
        self._log(f"world correction {wire.dumps(done)}")
        self._publish_view()
        return True

    def _publish_view(self) -> None:
        try:
            with self._lock:
                view, T = self.world.view(), self._T_left_world()
            self._w_view.write(msg.String(wire.dumps(wire.encode_view(view, T))))
        except Exception as exc:  # noqa: BLE001 - a view is for people; the world goes on
            self._log(f"error in the view: {type(exc).__name__}: {exc}")
