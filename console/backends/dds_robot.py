"""The dVRK over DDS: ``core.robot.PSM`` on the CRTK topics of the dVRK 2.x ROS 2 bridge.

Per arm (``PSM1`` = g1, ``PSM2`` = g2, under an optional ROS namespace):

==========================  ==============================  ==========================
ROS 2 topic                 type                            direction
==========================  ==============================  ==========================
``PSM1/measured_cp``        geometry_msgs/PoseStamped       robot -> console (100 Hz)
``PSM1/setpoint_cp``        geometry_msgs/PoseStamped       robot -> console
``PSM1/operating_state``    crtk_msgs/OperatingState        robot -> console (events)
``PSM1/error``              std_msgs/String                 robot -> console
``PSM1/jaw/measured_js``    sensor_msgs/JointState          robot -> console
``PSM1/jaw/setpoint_js``    sensor_msgs/JointState          robot -> console
``PSM1/state_command``      crtk_msgs/StringStamped         console -> robot
``PSM1/move_cp``            geometry_msgs/PoseStamped       console -> robot
``PSM1/servo_cp``           geometry_msgs/PoseStamped       console -> robot
``PSM1/hold``               std_msgs/Empty                  console -> robot
``PSM1/jaw/move_jp``        sensor_msgs/JointState          console -> robot
==========================  ==============================  ==========================

What the contracts of :mod:`core.robot` become over a network:

* Reads raise :class:`StaleData` once no ``measured_cp`` arrived for ``stale_after_s``
  (0.5 s) on our own clock: a robot that died, a cable pulled, a stopped bridge; so do
  motion commands and waits on handles. ``hold()`` is still published, and state queries
  answer with the last state the robot reported.
* Motion is refused locally (:class:`MotionRejected`) unless the last ``operating_state``
  says ENABLED and homed; a FAULT raises :class:`RobotFault` with the robot's last error;
  a goal that is not a finite rigid transform raises :class:`GoalRejected` (and holds).
  Limits the robot checks itself (workspace, tracking) end the motion there: its handle
  reports STOPPED or FAULTED and :meth:`DdsPSM.last_error` says why.
* A move handle follows ``is_busy``: it ends when the robot reported busy and then not
  busy, or reported not busy with a stamp ``settle_s`` after the command (a goal already
  reached never goes busy); REACHED if the setpoint is at the goal, else STOPPED. CRTK's
  ``is_busy`` is the arm's (arm and jaw together), so a jaw handle also waits for an arm
  motion under way; a new arm motion stops only the arm's handle, a jaw motion the jaw's.
* ``state_command`` publishes and waits (``confirm_timeout_s``) until ``operating_state``
  shows the result, so the next motion command sees it; an error from the robot or no
  confirmation raises :class:`CommandRejected`, a feed that goes stale while it waits
  :class:`StaleData` at once (a dead robot cannot confirm).
* Time: :class:`WallClock` is the TimeDriver (wall seconds, the stamps' clock).
"""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from console.backends import ros_msgs as msg
from console.backends.dds import EVENT_READER_QOS, DdsLink, ros_topic
from core.control.workspace import Workspace
from core.geometry import Array, R_to_axis_angle
from core.robot import (
    ARM_NAMES,
    STATE_COMMANDS,
    Bimanual,
    CommandRejected,
    GoalRejected,
    JointState,
    MotionOutcome,
    MotionRejected,
    OperatingState,
    PoseStamped,
    RobotError,
    RobotFault,
    StaleData,
    check_pose,
)

DVRK_ARMS: tuple[tuple[str, str], ...] = (("g1", "PSM1"), ("g2", "PSM2"))


class NoRobot(RobotError):
    """Nothing on the DDS domain answers as the dVRK (no ``measured_cp`` in time)."""


@dataclass(frozen=True)
class DdsRobotConfig:
    """Where the robot is and how patient to be with it (seconds, metres, radians)."""

    domain_id: int = 0
    namespace: str = ""
    arms: tuple[tuple[str, str], ...] = DVRK_ARMS  # (g1, ROS arm name), (g2, ...)
    stale_after_s: float = 0.5
    connect_timeout_s: float = 5.0
    confirm_timeout_s: float = 2.0
    settle_s: float = 0.25  # a not-busy state this long after a move is sent means it ended (a loaded bridge can lag)
    reach_tol_m: float = 0.001
    reach_tol_rad: float = 0.02

    def arm_name(self, name: str) -> str:
        for g, ros in self.arms:
            if g == name:
                return ros
        raise KeyError(f"unknown arm {name!r} (known: {', '.join(g for g, _ in self.arms)})")


class WallClock:
    """``core.robot.TimeDriver`` in wall seconds; ``watch()`` runs at every poll of a wait
    and may raise (a stale arm ends a wait with :class:`StaleData`)."""

    def __init__(self, watch: Callable[[], None] | None = None, poll_s: float = 0.005) -> None:
        self._watch = watch
        self.poll_s = poll_s

    def now_s(self) -> float:
        return time.time()

    def sleep(self, duration_s: float) -> None:
        if not (math.isfinite(duration_s) and duration_s >= 0):
            raise ValueError(f"sleep duration must be finite and >= 0, got {duration_s}")
        time.sleep(duration_s)

    def wait_until(self, done: Callable[[], bool], timeout_s: float | None = None) -> bool:
        end = None if timeout_s is None else time.monotonic() + timeout_s
        while not done():
            if self._watch is not None:
                self._watch()
            if end is not None and time.monotonic() >= end:
                return False
            time.sleep(self.poll_s)
        return True


class DdsHandle:
    """A ``move_cp`` / ``jaw.move_jp`` under way on a remote arm (``core.robot.MotionHandle``)."""

    def __init__(self, psm: "DdsPSM", reached: Callable[[], bool], sent_wall_s: float, kind: str) -> None:
        self._psm = psm
        self.kind = kind
        self._reached = reached
        self._sent_wall_s = sent_wall_s
        self._sent_mono = time.monotonic()
        self._seen_busy = False
        self._outcome = MotionOutcome.RUNNING

    def _end(self, outcome: MotionOutcome) -> None:
        if self._outcome is MotionOutcome.RUNNING:
            self._outcome = outcome

    def _on_state(self, s: msg.OperatingState, t_mono: float) -> None:
        """Called by the arm (under its lock) for every operating_state that arrives."""
        if self._outcome is not MotionOutcome.RUNNING or t_mono < self._sent_mono:
            return
        if s.state == "FAULT":
            self._end(MotionOutcome.FAULTED)
        elif s.state != "ENABLED":
            self._end(MotionOutcome.STOPPED)
        elif s.is_busy:
            self._seen_busy = True
        elif self._seen_busy or msg.time_s(s.header.stamp) >= self._sent_wall_s + self._psm.config.settle_s:
            try:
                reached = self._reached()
            except ValueError:  # the robot's setpoint is not a valid pose: not reached
                reached = False
            self._end(MotionOutcome.REACHED if reached else MotionOutcome.STOPPED)

    def is_busy(self) -> bool:
        return self._outcome is MotionOutcome.RUNNING

    def outcome(self) -> MotionOutcome:
        return self._outcome

    def wait(self, timeout_s: float | None = None) -> bool:
        self._psm.driver.wait_until(lambda: not self.is_busy(), timeout_s)
        return self._outcome is MotionOutcome.REACHED


@dataclass
class _Latest:
    value: object = None
    t_mono: float = -math.inf


class DdsJaw:
    """The jaw of a :class:`DdsPSM` (``core.robot.Jaw``)."""

    def __init__(self, psm: "DdsPSM") -> None:
        self._psm = psm

    def measured_js(self) -> JointState:
        return self._psm._joint(self._psm._jaw_measured, "jaw/measured_js")

    def setpoint_js(self) -> JointState:
        return self._psm._joint(self._psm._jaw_setpoint, "jaw/setpoint_js", fallback=self._psm._jaw_measured)

    def move_jp(self, angle_rad: float) -> DdsHandle:
        return self._psm._jaw_move(angle_rad)


class DdsPSM:
    """One dVRK PSM over DDS (``core.robot.PSM``); see the module docstring for the rules."""

    def __init__(self, link: DdsLink, name: str, config: DdsRobotConfig, driver: WallClock | None = None) -> None:
        self._name = name
        self.config = config
        self.ros_name = config.arm_name(name)
        self.driver = driver or WallClock(self.check_fresh)
        self._lock = threading.Condition()
        self._measured, self._setpoint = _Latest(), _Latest()
        self._jaw_measured, self._jaw_setpoint = _Latest(), _Latest()
        self._state = _Latest()
        self._error = _Latest()
        self._handles: list[DdsHandle] = []
        self._jaw = DdsJaw(self)
        topic = lambda *p: ros_topic(config.namespace, self.ros_name, *p)  # noqa: E731
        keep = lambda slot: lambda s, t: self._store(slot, s, t)  # noqa: E731
        link.reader(topic("measured_cp"), msg.PoseStamped, keep(self._measured))
        link.reader(topic("setpoint_cp"), msg.PoseStamped, keep(self._setpoint))
        link.reader(topic("jaw", "measured_js"), msg.JointState, keep(self._jaw_measured))
        link.reader(topic("jaw", "setpoint_js"), msg.JointState, keep(self._jaw_setpoint))
        link.reader(topic("operating_state"), msg.OperatingState, self._on_state, EVENT_READER_QOS)
        link.reader(topic("error"), msg.String, keep(self._error), EVENT_READER_QOS)
        self._w_state = link.writer(topic("state_command"), msg.StringStamped)
        self._w_move = link.writer(topic("move_cp"), msg.PoseStamped)
        self._w_servo = link.writer(topic("servo_cp"), msg.PoseStamped)
        self._w_hold = link.writer(topic("hold"), msg.Empty)
        self._w_jaw = link.writer(topic("jaw", "move_jp"), msg.JointState)

    # ------------------------------------------------------------------ feeds
    def _store(self, slot: _Latest, sample: object, t_mono: float) -> None:
        with self._lock:
            slot.value, slot.t_mono = sample, t_mono
            self._lock.notify_all()

    def _on_state(self, s: msg.OperatingState, t_mono: float) -> None:
        with self._lock:
            self._state.value, self._state.t_mono = s, t_mono
            for h in self._handles:
                h._on_state(s, t_mono)
            self._handles = [h for h in self._handles if h.is_busy()]
            self._lock.notify_all()

    def wait_connected(self, timeout_s: float) -> bool:
        """True once measured_cp and operating_state have both arrived and the robot
        subscribes to ``state_command`` and ``move_cp`` (so a first command is not lost)."""
        end = time.monotonic() + timeout_s

        def ready() -> bool:
            return (self._measured.value is not None and self._state.value is not None
                    and all(w.get_matched_subscriptions() for w in (self._w_state, self._w_move)))

        with self._lock:
            while not ready():
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._lock.wait(min(left, 0.02))
        return True

    def check_fresh(self) -> None:
        """Raise :class:`StaleData` if measured_cp is older than ``stale_after_s``."""
        age = time.monotonic() - self._measured.t_mono
        if not age <= self.config.stale_after_s:
            seen = "never received" if self._measured.value is None else f"none for {age:.2f} s"
            raise StaleData(
                f"{self._name} ({self.ros_name}): measured_cp {seen} (limit "
                f"{self.config.stale_after_s:.2f} s): the robot or its ROS bridge stopped publishing"
            )

    def _pose(self, slot: _Latest, what: str) -> PoseStamped:
        self.check_fresh()
        with self._lock:
            s = slot.value if slot.value is not None else self._measured.value
        try:
            return PoseStamped(msg.pose_T(s.pose), msg.time_s(s.header.stamp))
        except ValueError as exc:
            raise StaleData(f"{self._name}: {what} is not a valid pose ({exc})") from None

    def _joint(self, slot: _Latest, what: str, fallback: _Latest | None = None) -> JointState:
        self.check_fresh()
        with self._lock:
            s = slot.value if slot.value is not None else (fallback.value if fallback else None)
        if s is None or not s.position:
            raise StaleData(f"{self._name} ({self.ros_name}): no {what} received")
        vel = s.velocity if len(s.velocity) == len(s.position) else [0.0] * len(s.position)
        return JointState(np.array(s.position, float), np.array(vel, float), msg.time_s(s.header.stamp))

    # ------------------------------------------------------------------ PSM protocol
    @property
    def name(self) -> str:
        return self._name

    @property
    def jaw(self) -> DdsJaw:
        return self._jaw

    def measured_cp(self) -> PoseStamped:
        return self._pose(self._measured, "measured_cp")

    def setpoint_cp(self) -> PoseStamped:
        return self._pose(self._setpoint, "setpoint_cp")

    def operating_state(self) -> OperatingState:
        s = self._state.value
        try:
            return OperatingState(s.state) if s is not None else OperatingState.DISABLED
        except ValueError:
            return OperatingState.FAULT  # a state CRTK does not know: do not move

    def is_homed(self) -> bool:
        s = self._state.value
        return bool(s is not None and s.is_homed)

    def is_busy(self) -> bool:
        s = self._state.value
        return bool(s is not None and s.state == "ENABLED" and s.is_busy)

    def fault_reason(self) -> str | None:
        if self.operating_state() is not OperatingState.FAULT:
            return None
        return self.last_error() or f"{self.ros_name} reports FAULT"

    def last_error(self) -> str | None:
        """The robot's last message on its ``error`` topic (None if it sent none)."""
        e = self._error.value
        return None if e is None else e.data

    def _accepting(self, what: str) -> None:
        state = self.operating_state()
        if state is OperatingState.FAULT:
            raise RobotFault(f"{self._name}: {what} refused: {self.fault_reason()}; the arm is in FAULT "
                             "(disable, enable, home)")
        if state is not OperatingState.ENABLED:
            extra = " until 'resume'" if state is OperatingState.PAUSED else ""
            raise MotionRejected(f"{self._name}: {what} refused: arm is {state.value}{extra}")
        if not self.is_homed():
            raise MotionRejected(f"{self._name}: {what} refused: arm is not homed")
        self.check_fresh()

    def _goal(self, goal: Array, what: str) -> Array:
        try:
            return check_pose(goal, what)
        except ValueError as exc:
            self.hold()
            raise GoalRejected(f"{self._name}: {exc}; command refused, the arm holds (still ENABLED)") from None

    def _stamped(self, T: Array) -> msg.PoseStamped:
        return msg.PoseStamped(msg.header(time.time(), f"{self.ros_name}_base"), msg.pose_msg(T))

    def _start(self, kind: str, reached: Callable[[], bool], write: Callable[[float], None]) -> DdsHandle:
        """A new motion of ``kind`` ('arm' or 'jaw') replaces the one of that kind under way."""
        with self._lock:
            for h in self._handles:
                if h.kind == kind:
                    h._end(MotionOutcome.STOPPED)
            sent = time.time()
            handle = DdsHandle(self, reached, sent, kind)
            self._handles = [h for h in self._handles if h.is_busy()] + [handle]
            write(sent)
        return handle

    def move_cp(self, goal: Array) -> DdsHandle:
        self._accepting("move_cp")
        T = self._goal(goal, "move_cp goal")

        def reached() -> bool:
            s = self._setpoint.value or self._measured.value
            P = msg.pose_T(s.pose)
            _, angle = R_to_axis_angle(P[:3, :3].T @ T[:3, :3])
            return bool(np.linalg.norm(P[:3, 3] - T[:3, 3]) <= self.config.reach_tol_m
                        and angle <= self.config.reach_tol_rad)

        return self._start("arm", reached, lambda _: self._w_move.write(self._stamped(T)))

    def servo_cp(self, goal: Array) -> None:
        self._accepting("servo_cp")
        self._w_servo.write(self._stamped(self._goal(goal, "servo_cp goal")))

    def hold(self) -> None:
        with self._lock:
            for h in self._handles:
                h._end(MotionOutcome.STOPPED)
            self._handles = []
            self._w_hold.write(msg.Empty())

    def _jaw_move(self, angle_rad: float) -> DdsHandle:
        self._accepting("jaw move_jp")
        try:
            a = float(np.asarray(angle_rad, dtype=float).reshape(-1)[0])
        except (TypeError, ValueError, IndexError):
            a = float("nan")
        if not math.isfinite(a):
            self.hold()
            raise GoalRejected(f"{self._name}: jaw goal {angle_rad!r} is not finite; command refused, the arm holds")

        def reached() -> bool:
            s = self._jaw_setpoint.value or self._jaw_measured.value
            return bool(s is not None and s.position and abs(s.position[0] - a) <= self.config.reach_tol_rad)

        js = lambda sent: msg.JointState(msg.header(sent), ["jaw"], [a], [], [])  # noqa: E731
        return self._start("jaw", reached, lambda sent: self._w_jaw.write(js(sent)))

    def state_command(self, cmd: str) -> None:
        if cmd not in STATE_COMMANDS:
            raise CommandRejected(f"{self._name}: unknown state command {cmd!r}")
        s = self.operating_state()
        if cmd == "enable" and s in (OperatingState.PAUSED, OperatingState.FAULT):
            how = "'resume'" if s is OperatingState.PAUSED else "'disable' first"
            raise CommandRejected(f"{self._name}: enable refused in {s.value}; use {how}")
        if cmd == "resume" and s not in (OperatingState.PAUSED, OperatingState.ENABLED):
            raise CommandRejected(f"{self._name}: resume refused in {s.value}")
        if cmd == "home" and s is not OperatingState.ENABLED:
            raise CommandRejected(f"{self._name}: home refused: arm is {s.value}")
        done = {
            "enable": lambda st: st.state == "ENABLED",
            "disable": lambda st: st.state == "DISABLED",
            "pause": lambda st: st.state != "ENABLED",
            "resume": lambda st: st.state == "ENABLED",
            "home": lambda st: st.is_homed,
            "unhome": lambda st: not st.is_homed,
        }[cmd]
        with self._lock:
            if cmd in ("pause", "disable"):
                for h in self._handles:
                    h._end(MotionOutcome.STOPPED)
                self._handles = []
            sent_mono = time.monotonic()
            self._w_state.write(msg.StringStamped(msg.header(time.time()), cmd))
            self.check_fresh()  # sent; but a robot that stopped publishing cannot confirm it
            end = sent_mono + self.config.confirm_timeout_s
            while True:
                st = self._state
                if st.value is not None and st.t_mono > sent_mono and done(st.value):
                    return
                if self._error.t_mono > sent_mono:
                    raise CommandRejected(f"{self._name}: {cmd!r} refused by the robot: {self._error.value.data}")
                self.check_fresh()  # a robot that dies while it confirms: known at once, not at the timeout
                t = time.monotonic()
                left = end - t
                if left <= 0:
                    now = st.value.state if st.value is not None else "unknown"
                    raise CommandRejected(
                        f"{self._name} ({self.ros_name}): {cmd!r} sent but not confirmed within "
                        f"{self.config.confirm_timeout_s:.1f} s (operating_state {now})"
                    )
                stale_in = self._measured.t_mono + self.config.stale_after_s - t
                self._lock.wait(max(0.001, min(left, stale_in + 0.001)))


# The dVRK console's teleoperation topics (the real one publishes ``enabled``), and the
# stand-in's simulator-only topic naming a take-over's scripted correction.
TELEOP_ENABLE = ("console", "teleop", "enable")
TELEOP_ENABLED = ("console", "teleop", "enabled")
CORRECTION = ("stitch_sim", "correction")


class DvrkTeleop:
    """Take-over and hand-back on a real dVRK: the surgeon console's PSM teleoperation.

    ``take_over`` holds both arms, then publishes ``console/teleop/enable`` true (the dVRK
    2.x console topic, ``std_msgs/Bool``); ``hand_back`` publishes false and waits until
    both PSMs report ENABLED and not busy, so the controller can re-read the poses and
    re-estimate the needle. ``stitch_sim/correction`` (``std_msgs/String`` JSON: phase,
    suture, and at the hand-back the choice; each message whole) tells the stand-in
    (``stitch sim-dvrk``) which scripted correction the "surgeon" makes; a real dVRK has no
    such topic and ignores it.
    """

    def __init__(self, link: DdsLink, robot: Bimanual, namespace: str = "", timeout_s: float = 10.0) -> None:
        self._robot = robot
        self.timeout_s = timeout_s
        self._enable = link.writer(ros_topic(namespace, *TELEOP_ENABLE), msg.Bool)
        self._correction = link.writer(ros_topic(namespace, *CORRECTION), msg.String)
        self._enabled = _Latest()
        self._cv = threading.Condition()
        link.reader(ros_topic(namespace, *TELEOP_ENABLED), msg.Bool, self._on_enabled,
                    EVENT_READER_QOS)
        self._context: dict[str, object] = {}

    def _on_enabled(self, s: msg.Bool, t_mono: float) -> None:
        with self._cv:
            self._enabled.value, self._enabled.t_mono = s.data, t_mono
            self._cv.notify_all()

    @property
    def enabled(self) -> bool | None:
        """What the dVRK console last said about teleoperation (None: it said nothing yet)."""
        return self._enabled.value

    def take_over(self, phase: str, suture: int) -> bool:
        """Hold the arms and hand them to the surgeon console; True once it confirms.

        Teleoperation moves ENABLED arms only, so a PAUSED arm is resumed after the hold
        (it has no motion left to resume: it stays where it is, now the surgeon's)."""
        self._robot.hold()
        for arm in (self._robot.g1, self._robot.g2):
            if arm.operating_state() is OperatingState.PAUSED:
                arm.state_command("resume")
        self._context = {"phase": phase, "suture": int(suture)}
        return self._set(True)

    def hand_back(self, choice: str = "retry") -> None:
        """End teleoperation; return once both PSMs are ENABLED and still (else raise)."""
        self._correction.write(msg.String(json.dumps({**self._context, "choice": choice})))
        self._set(False)
        arms = (self._robot.g1, self._robot.g2)
        ready = lambda: all(a.operating_state() is OperatingState.ENABLED and not a.is_busy() for a in arms)  # noqa: E731
        if not self._robot.driver.wait_until(ready, self.timeout_s):
            states = ", ".join(f"{a.name} {a.operating_state().value}{' busy' if a.is_busy() else ''}" for a in arms)
            raise CommandRejected(f"hand-back: the arms are not ENABLED and still after "
                                  f"{self.timeout_s:.0f} s ({states})")

    def _set(self, on: bool) -> bool:
        with self._cv:
            sent = time.monotonic()
            if on:
                self._correction.write(msg.String(json.dumps(self._context)))
            self._enable.write(msg.Bool(on))
            end = sent + 2.0
            while not (self._enabled.t_mono > sent and self._enabled.value == on):
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True


@dataclass
class DdsRobot:
    """The two PSMs over DDS, their teleop and the link they share; :meth:`close` at the end."""

    link: DdsLink
    config: DdsRobotConfig
    arms: dict[str, DdsPSM] = field(default_factory=dict)

    def bimanual(self, T_left_base: Mapping[str, Array]) -> Bimanual:
        """The arm port, each base registered in the left camera frame (hand-eye calibration)."""
        T = {n: check_pose(T_left_base[n], f"T_left_base[{n}]") for n in ARM_NAMES}
        clock = WallClock(self.check_fresh)
        return Bimanual(self.arms["g1"], self.arms["g2"], T["g1"], T["g2"], clock)

    def check_fresh(self) -> None:
        """:class:`StaleData` if either arm's feed is stale (the Bimanual clock's watch)."""
        for arm in self.arms.values():
            arm.check_fresh()

    def teleop(self, robot: Bimanual, timeout_s: float = 10.0) -> "DvrkTeleop":
        return DvrkTeleop(self.link, robot, self.config.namespace, timeout_s)

    def close(self) -> None:
        self.link.close()


def connect(config: DdsRobotConfig = DdsRobotConfig(), link: DdsLink | None = None) -> DdsRobot:
    """Subscribe to both arms and wait (``connect_timeout_s``) until each has sent
    ``measured_cp`` and ``operating_state``; :class:`NoRobot` naming what is missing if not."""
    own = link is None
    link = link or DdsLink(config.domain_id)
    try:
        arms = {g: DdsPSM(link, g, config) for g, _ in config.arms}
        end = time.monotonic() + config.connect_timeout_s
        missing = [a for a in arms.values() if not a.wait_connected(max(0.0, end - time.monotonic()))]
    except BaseException:
        if own:
            link.close()
        raise
    if missing:
        if own:
            link.close()
        topics = ", ".join("/" + ros_topic(config.namespace, a.ros_name, "measured_cp")[3:] for a in missing)
        raise NoRobot(
            f"no dVRK on DDS domain {config.domain_id}: nothing published {topics} and operating_state "
            f"(or subscribed to state_command and move_cp) within {config.connect_timeout_s:.1f} s. Is the dVRK ROS 2 bridge (or `stitch sim-dvrk --dds`) "
            "running on this domain (ROS_DOMAIN_ID) and namespace, with multicast on this network?"
        )
    return DdsRobot(link, config, arms)


def _read_json(p: Path, what: str) -> object:
    """The JSON content of ``p``; a missing or unreadable file is one ``ValueError`` naming it."""
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise ValueError(f"{p}: {what} file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{p}: cannot read the {what} ({exc})") from None


def load_registration(path: str | Path) -> dict[str, Array]:
    """``T_left_base`` of g1 and g2 from a JSON file ``{"g1": 4x4, "g2": 4x4}`` (metres,
    each arm's base in the left camera frame, as a hand-eye calibration gives it)."""
    p = Path(path)
    data = _read_json(p, "registration")
    if not isinstance(data, dict):
        raise ValueError(f"{p}: expected an object with keys g1 and g2")
    out = {}
    for n in ARM_NAMES:
        if n not in data:
            raise ValueError(f"{p}: {n}: missing (T_left_base of each arm, 4x4, metres)")
        try:
            out[n] = check_pose(np.array(data[n], dtype=float), f"{p}: {n}")
        except (TypeError, ValueError) as exc:
            raise ValueError(str(exc)) from None
    return out


def load_workspace(path: str | Path) -> Workspace:
    """Each arm's reach from a JSON file ``{"g1": {"lo": [x, y, z], "hi": [x, y, z]}, "g2": ...}``
    (metres, a box in that arm's base frame): what the plan check and the regrasps of long
    cinch pulls plan against on a real dVRK, which does not tell its reach itself
    (``stitch sim-dvrk --workspace-out`` writes the stand-in's)."""
    from console.backends.world_wire import WireError, decode_workspace

    p = Path(path)
    data = _read_json(p, "workspace")
    try:
        return decode_workspace(data, where=f"{p}: workspace")
    except WireError as exc:
        raise ValueError(str(exc)) from None
