"""The robot boundary: two dVRK PSMs in CRTK terms, as the controller and console see them.

Everything that moves a gripper goes through the :class:`PSM` protocol below; the simulator
(``core.sim.dvrk``), the learned calibration wrapper (``core.calibration_model.CorrectedPSM``)
and, later, a real dVRK backend implement it. Names follow CRTK (``measured_cp``,
``setpoint_cp``, ``move_cp``, ``servo_cp``, ``hold``, ``jaw.move_jp``, ``operating_state``,
``state_command``); units are metres and radians; poses are 4x4 ``T_base_tool`` in the arm's
own base frame (``Bimanual.T_left_base`` registers each base in the left camera frame).

Contracts a controller may rely on:

* Motion commands are accepted only when the arm is ENABLED and homed; otherwise they raise
  :class:`MotionRejected` and nothing moves. A PAUSED arm refuses motion until
  ``state_command('resume')``: that is how a console pause guarantees zero motion after hold.
* An invalid goal (non-finite pose, not a rotation, outside the workspace, jaw angle out of
  range) raises :class:`GoalRejected` naming the problem: the arm holds where it is (as
  ``hold()``) and stays ENABLED. Safety first: with a needle in tissue the arm must stay
  put and commandable, not need a disable/enable/home.
* FAULT is for what the arm really cannot go on from, as a real arm's tracking error (a
  ``servo_cp`` setpoint beyond the tracking limit): it raises :class:`RobotFault`, and
  FAULT has no automatic recovery (``disable`` then ``enable`` and ``home``).
* ``move_cp`` is a joint-space trajectory, as on the dVRK: its path is not a straight line.
  Stream straight Cartesian paths (the insertion twist) with ``servo_cp``.
* ``hold()`` ends every motion of the arm (and its jaw) at once; a cut-short handle reports
  :attr:`MotionOutcome.STOPPED`.
* Reads raise :class:`StaleData` instead of returning old values when the backend has lost
  its feed (a real arm whose state stream stopped, a simulator whose real-time driver
  stopped stepping: see :class:`StepWatch`). ``hold()`` and state queries still answer.
* Time is not read from a clock: a :class:`TimeDriver` decides what ``MotionHandle.wait()``
  does (simulated fast-forward in headless runs, real time in the console, the real arm's
  own clock on hardware).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from core.geometry import Array, R_to_wxyz

ARM_NAMES: tuple[str, str] = ("g1", "g2")
"""Gripper names as the paper uses them: g1 = PSM1, g2 = PSM2."""

STATE_COMMANDS: tuple[str, ...] = ("enable", "disable", "home", "unhome", "pause", "resume")


class RobotError(Exception):
    """Base class of every error raised across the robot boundary."""


class CommandRejected(RobotError):
    """The arm refused a command in its current state; nothing changed."""


class MotionRejected(CommandRejected):
    """A motion command refused: the arm is not ENABLED (or not homed), or see
    :class:`GoalRejected`; nothing new moved."""


class GoalRejected(MotionRejected):
    """A motion command refused for its goal (non-finite, not rigid, outside the workspace,
    jaw angle out of range): the arm holds where it is and stays ENABLED."""


class RobotFault(RobotError):
    """The arm went to FAULT (a tracking error): it needs disable, enable and home."""


class StaleData(RobotError):
    """The arm's state feed is older than allowed: the value would be a lie, so none is given."""


class OperatingState(Enum):
    """CRTK operating states."""

    DISABLED = "DISABLED"
    ENABLED = "ENABLED"
    PAUSED = "PAUSED"
    FAULT = "FAULT"


class MotionOutcome(Enum):
    """How a motion started by ``move_cp`` / ``jaw.move_jp`` ended (or that it has not)."""

    RUNNING = "RUNNING"
    REACHED = "REACHED"  # arrived at the goal
    STOPPED = "STOPPED"  # cut short: hold, pause, disable or a newer command
    FAULTED = "FAULTED"  # the arm went to FAULT while moving


@dataclass(frozen=True)
class PoseStamped:
    """A tool pose ``T`` (4x4, ``T_base_tool``, metres) at time ``t_s`` (the backend's seconds)."""

    T: Array
    t_s: float

    @property
    def position(self) -> Array:
        """(3,) tool origin in the base frame, metres."""
        return self.T[:3, 3].copy()

    @property
    def R(self) -> Array:
        """(3, 3) tool orientation in the base frame."""
        return self.T[:3, :3].copy()

    @property
    def wxyz(self) -> Array:
        """(4,) unit quaternion (w, x, y, z) of ``R``, w >= 0."""
        return R_to_wxyz(self.T[:3, :3])


@dataclass(frozen=True)
class JointState:
    """Joint positions (radians or metres), velocities and the time they were read."""

    position: Array
    velocity: Array
    t_s: float


@runtime_checkable
class MotionHandle(Protocol):
    """A motion under way (CRTK's wait-move handle)."""

    def is_busy(self) -> bool:
        """True while this motion is still running."""
        ...

    def wait(self, timeout_s: float | None = None) -> bool:
        """Let time pass (through the arm's :class:`TimeDriver`) until the motion ends.

        Returns True only if the goal was reached; False if it timed out (the motion goes on)
        or was cut short (see :meth:`outcome`).
        """
        ...

    def outcome(self) -> MotionOutcome:
        ...


@runtime_checkable
class TimeDriver(Protocol):
    """Who makes time pass: fast-forward simulation, a real-time thread, or the real arm.

    ``core`` has no clock; ``MotionHandle.wait`` and streamed ``servo_cp`` paths use this.
    Times are the backend's seconds (simulated seconds in the simulator).
    """

    def now_s(self) -> float:
        ...

    def sleep(self, duration_s: float) -> None:
        """Let ``duration_s`` pass (stream the next ``servo_cp`` setpoint after this)."""
        ...

    def wait_until(self, done: Callable[[], bool], timeout_s: float | None = None) -> bool:
        """Let time pass until ``done()``; False if ``timeout_s`` passed first."""
        ...


@runtime_checkable
class StepWatch(Protocol):
    """A :class:`TimeDriver` that can tell how long it has not advanced the backend.

    A real-time driver's thread can die or stall; the arm's state then stops changing and
    reads would return old values as if current. A backend given such a driver raises
    :class:`StaleData` from its reads once this passes its limit. The seconds are the
    driver's own (wall) clock: ``core`` has none.
    """

    def seconds_since_step(self) -> float:
        """Seconds since the driver last advanced the backend (0 while it steps on time)."""
        ...


@runtime_checkable
class Jaw(Protocol):
    """A PSM's jaw: one joint, the opening angle in radians (0 = closed)."""

    def measured_js(self) -> JointState:
        ...

    def setpoint_js(self) -> JointState:
        ...

    def move_jp(self, angle_rad: float) -> MotionHandle:
        """Open/close to ``angle_rad`` at the jaw's speed limit."""
        ...


@runtime_checkable
class PSM(Protocol):
    """One patient-side manipulator (g1 = PSM1, g2 = PSM2) in CRTK terms."""

    @property
    def name(self) -> str:
        ...

    @property
    def jaw(self) -> Jaw:
        ...

    def measured_cp(self) -> PoseStamped:
        """The measured tool pose (encoders + forward kinematics) in the base frame."""
        ...

    def setpoint_cp(self) -> PoseStamped:
        """The pose the arm's controller is currently commanding."""
        ...

    def move_cp(self, goal: Array) -> MotionHandle:
        """Move to the 4x4 ``goal`` (``T_base_tool``) along a joint-space trajectory."""
        ...

    def servo_cp(self, goal: Array) -> None:
        """Stream one setpoint of a Cartesian path; followed within the arm's limits."""
        ...

    def hold(self) -> None:
        """Stop every motion of the arm and its jaw now, keeping the current setpoint."""
        ...

    def operating_state(self) -> OperatingState:
        ...

    def is_homed(self) -> bool:
        ...

    def is_busy(self) -> bool:
        """True while the arm or its jaw is moving."""
        ...

    def fault_reason(self) -> str | None:
        """Why the arm is in FAULT (None otherwise)."""
        ...

    def state_command(self, cmd: str) -> None:
        """One of ``STATE_COMMANDS``; raises :class:`CommandRejected` if not allowed now."""
        ...


@dataclass(frozen=True)
class Bimanual:
    """The two arms, their registrations in the left camera frame and the time driver.

    ``T_left_base_g1`` / ``T_left_base_g2`` map points of each arm's base frame into the left
    camera frame, as a hand-eye calibration gives them; perception works in the left camera
    frame, so a target ``T_left_tool`` is commanded as ``inv(T_left_base) @ T_left_tool``.
    """

    g1: PSM
    g2: PSM
    T_left_base_g1: Array
    T_left_base_g2: Array
    driver: TimeDriver

    def arm(self, name: str) -> PSM:
        if name not in ARM_NAMES:
            raise KeyError(f"unknown arm {name!r} (known: {', '.join(ARM_NAMES)})")
        return self.g1 if name == "g1" else self.g2

    def T_left_base(self, name: str) -> Array:
        if name not in ARM_NAMES:
            raise KeyError(f"unknown arm {name!r} (known: {', '.join(ARM_NAMES)})")
        return (self.T_left_base_g1 if name == "g1" else self.T_left_base_g2).copy()

    def hold(self) -> None:
        """Hold both arms (the safety action: never raises for one arm before the other).

        Whatever the first arm raises (a robot error, a real backend's ``OSError``, a bug),
        the second is still held; then the first error is re-raised.
        """
        errors: list[BaseException] = []
        for arm in (self.g1, self.g2):
            try:
                arm.hold()
            except Exception as exc:  # noqa: BLE001 - still hold the other arm
                errors.append(exc)
        if errors:
            raise errors[0]

    def state_command(self, cmd: str) -> None:
        """Send a state command to both arms (g1 first)."""
        for arm in (self.g1, self.g2):
            arm.state_command(cmd)


def check_pose(T: Array, what: str = "goal") -> Array:
    """A finite 4x4 rigid transform as float array, or ValueError saying what is wrong."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"{what} must be a 4x4 transform, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{what} is not finite")
    R = T[:3, :3]
    if (
        np.abs(R.T @ R - np.eye(3)).max() > 1e-6
        or np.linalg.det(R) < 0
        or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9
    ):
        raise ValueError(f"{what} is not a rigid transform (rotation not orthonormal)")
    return T
