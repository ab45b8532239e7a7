"""A simulated bimanual dVRK (PSM1 = g1, PSM2 = g2) behind the ``core.robot.PSM`` protocol.

Time advances only through :meth:`SimDVRK.step` (default tick 10 ms, the dVRK's 100 Hz ROS
state rate); a :class:`~core.robot.TimeDriver` decides when that happens: :class:`FastForward`
steps the simulation as fast as it can (headless trials, benchmarks), the console runs a
real-time driver in a thread. All mutable state lives in ``SimDVRK`` (``_arms``, ``_t_s``),
and every public entry point runs under ``guard`` (a context manager, e.g. a
``threading.RLock`` the console passes in; ``core`` itself has no threads).

Motion model. The default limits are those of supervised autonomous motion on a dVRK
(scripted moves run at about 1-3 cm/s): at 20 mm/s a 1 mm overshoot budget leaves 50 ms
from a pause to standstill, and the simulator stops within one 10 ms tick. Headless trials
pass the dVRK PSM's own trajectory limits (``core.sim.trial.TRIAL_ARM_CONFIG``, its source
there).

* ``move_cp``: a joint-space trajectory, as on the dVRK: the RCM joints (yaw, pitch,
  insertion) are interpolated linearly, orientation by slerp, along one trapezoidal profile
  scaled so that the Cartesian speed stays <= ``v_max`` (20 mm/s), acceleration <= ``a_max``
  (50 mm/s^2), angular speed <= ``w_max`` (0.5 rad/s, about 29 deg/s), angular acceleration
  <= ``alpha_max`` (1.5 rad/s^2). The path bows slightly away from the straight line.
* ``servo_cp``: the setpoint chases the latest streamed goal in a straight line under the
  same limits, braking so it stops on the goal (a goal moved behind the moving arm is
  overshot and re-approached, never braked beyond ``a_max``); a goal more than
  ``servo_max_jump`` (10 mm) away is a FAULT, like a dVRK tracking error. A ``move_cp``
  issued while moving replans from standstill at the current setpoint.
* ``jaw.move_jp``: constant speed ``jaw_speed`` (1 rad/s) within ``jaw_range``.
* ``hold`` / ``pause`` / ``disable``: the setpoint stops where it is, at once.
* Invalid goals (non-finite or non-rigid, outside the workspace box in the base frame, jaw
  angles out of range) raise ``GoalRejected``: the arm holds and stays ENABLED.
* FAULT only on a servo jump beyond ``servo_max_jump``. No automatic recovery.

``measured_cp`` = ``setpoint_cp`` = the kinematic pose (perfect joint tracking); the tool's
true pose differs by the cable error of ``core.sim.kinematic_error`` and is available to the
task physics only, through :meth:`SimDVRK.true_cp` (not part of the protocol).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field
from typing import Callable, ContextManager

import numpy as np

from core.geometry import (
    Array,
    R_to_axis_angle,
    axis_angle_to_R,
    invert_T,
    make_T,
    normalize,
    skew,
)
from core.robot import (
    ARM_NAMES,
    Bimanual,
    CommandRejected,
    GoalRejected,
    JointState,
    MotionOutcome,
    MotionRejected,
    OperatingState,
    PoseStamped,
    RobotFault,
    StaleData,
    StepWatch,
    TimeDriver,
    check_pose,
)
from core.sim import kinematic_error as ke

# Each simulated arm is one physical unit: its error constants come from a fixed seed, so the
# shipped calibration weights match it (retrain with `stitch train kinematics` if changed).
ARM_UNIT_SEEDS = {"g1": 1001, "g2": 1002}
_MIN_ANGLE = 1e-7  # rad; smaller rotations are treated as none


@dataclass(frozen=True)
class SimArmConfig:
    """Limits of one simulated arm (SI units; see the module docstring for why)."""

    v_max: float = 0.020  # m/s
    a_max: float = 0.050  # m/s^2
    w_max: float = 0.5  # rad/s
    alpha_max: float = 1.5  # rad/s^2
    jaw_speed: float = 1.0  # rad/s
    jaw_range: tuple[float, float] = (-0.35, 1.4)  # rad (closed-squeezed .. 80 deg)
    servo_max_jump: float = 0.010  # m
    workspace_min: tuple[float, float, float] = (-0.08, -0.08, -0.24)  # base frame, m
    workspace_max: tuple[float, float, float] = (0.08, 0.08, -0.06)


def default_T_world_base(name: str) -> Array:
    """Base (RCM) frames of the two arms in the simulator's world frame.

    g1 stands on the -x side of the wound (it inserts into the -x wall), g2 on the +x side;
    each RCM is about 15 cm from the wound centre, its -z axis (the shaft at zero yaw and
    pitch) pointing at the wound.
    """
    side = -1.0 if name == "g1" else 1.0
    rcm = np.array([0.10 * side, 0.0, 0.12])
    z = normalize(rcm - np.array([0.0, 0.0, 0.01]))
    hint = np.array([0.0, -side, 0.0])
    x = normalize(hint - hint @ z * z)
    return make_T(np.column_stack([x, np.cross(z, x), z]), rcm)


def default_T_world_home(name: str) -> Array:
    """Home tool pose in the world: 3 cm to the arm's side of the wound, 4 cm up, jaws down."""
    side = -1.0 if name == "g1" else 1.0
    R = np.column_stack([[0.0, 1.0, 0.0], [side, 0.0, 0.0], [0.0, 0.0, -1.0]])
    if np.linalg.det(R) < 0:
        R[:, 0] = -R[:, 0]
    return make_T(R, [0.03 * side, 0.0, 0.04])


def _norm(v: Array) -> float:
    """``np.linalg.norm`` of a vector by its own formula (sqrt of the dot product), without its
    overhead: the same bits, on the per-tick path."""
    return math.sqrt(v.dot(v))


def _braking_speed(d: float, a: float, dt: float) -> float:
    """Fastest speed from which steps of ``dt``, slowing by ``a dt`` each, stop within ``d``
    (the discrete-time form of sqrt(2 a d): v^2 / 2a + v dt / 2 = d)."""
    return a * (np.sqrt(0.25 * dt * dt + 2.0 * d / a) - 0.5 * dt)


def _track(e: Array, v: Array, v_max: float, a_max: float, dt: float) -> tuple[Array, Array, bool]:
    """One tick of a speed- and acceleration-limited chase of the error vector ``e``.

    Returns the new velocity, the step to take and whether this step lands on the goal. A goal that cannot be reached without braking harder than
    ``a_max`` (one that moved behind a moving arm) is overshot and approached again.
    """
    d = _norm(e)
    v_des = e * (min(v_max, _braking_speed(d, a_max, dt)) / d) if d > 0 else np.zeros(3)
    dv = v_des - v
    n = _norm(dv)
    if n > a_max * dt:
        dv = dv * (a_max * dt / n)
    # Snap when stepping exactly onto the goal and stopping there both stay within a_max;
    # the snap step's velocity is kept, so the next tick (stop, or a new goal) is limited
    # relative to it.
    tol = a_max * dt * (1 + 1e-9)
    if d <= tol * dt and _norm(e / dt - v) <= tol:
        return e / dt, e, True
    v = v + dv
    return v, v * dt, False


def _trapezoid(v: float, a: float) -> tuple[float, float, float]:
    """(t_acc, v_peak, T) of a rest-to-rest trapezoid over distance 1."""
    if v * v / a >= 1.0:
        t_acc = float(np.sqrt(1.0 / a))
        return t_acc, a * t_acc, 2 * t_acc
    t_acc = v / a
    return t_acc, v, 2 * t_acc + (1.0 - v * t_acc) / v


def _trapezoid_u(tau: float, a: float, t_acc: float, v_peak: float, T: float) -> float:
    if tau <= 0.0:
        return 0.0
    if tau >= T:
        return 1.0
    if tau < t_acc:
        return 0.5 * a * tau * tau
    if tau > T - t_acc:
        r = T - tau
        return 1.0 - 0.5 * a * r * r
    return 0.5 * a * t_acc * t_acc + v_peak * (tau - t_acc)


class _Handle:
    """A motion started on a simulated arm; its outcome is written by the simulator."""

    def __init__(self, sim: "SimDVRK") -> None:
        self._sim = sim
        self._outcome = MotionOutcome.RUNNING

    def outcome(self) -> MotionOutcome:
        return self._outcome

    def is_busy(self) -> bool:
        return self._outcome is MotionOutcome.RUNNING

    def wait(self, timeout_s: float | None = None) -> bool:
        self._sim.driver.wait_until(lambda: not self.is_busy(), timeout_s)
        return self._outcome is MotionOutcome.REACHED


@dataclass
class _Move:
    q0: Array
    dq: Array
    R0: Array
    angle: float
    t0: float
    a: float  # profile in the path parameter u in [0, 1]
    t_acc: float
    v_peak: float
    T: float
    goal: Array
    handle: _Handle
    K: Array  # the axis' cross-product matrix and its square: Rodrigues' terms, made once
    KK: Array

    def R_at(self, u: float) -> Array:
        """``R0 @ axis_angle_to_R(axis, u * angle)``, with the axis' terms made once."""
        a = u * self.angle
        return self.R0 @ (np.eye(3) + np.sin(a) * self.K + (1.0 - np.cos(a)) * self.KK)


@dataclass
class _Servo:
    goal: Array
    v: Array = field(default_factory=lambda: np.zeros(3))  # m/s
    w: Array = field(default_factory=lambda: np.zeros(3))  # rad/s, angular velocity


@dataclass
class _Arm:
    """Everything that changes about one arm (guarded by the simulator's ``guard``)."""

    name: str
    T_sp: Array  # kinematic setpoint = measured pose, base frame
    err: ke.KinematicErrorState
    state: OperatingState = OperatingState.DISABLED
    homed: bool = False
    fault: str | None = None
    motion: _Move | _Servo | None = None
    jaw: float = 0.0
    jaw_v: float = 0.0
    jaw_goal: float | None = None
    jaw_handle: _Handle | None = None


class SimDVRK:
    """Two simulated PSMs sharing one simulated clock.

    ``rng`` drives the repeatability noise; the arms' error constants are fixed per unit
    (``ARM_UNIT_SEEDS``) unless ``error_params`` is given. Arms start DISABLED at home;
    :meth:`ready` enables and homes both. ``driver`` defaults to :class:`FastForward`; a
    real-time driver steps :meth:`step` from its thread while holding the same lock that
    is passed here as ``guard`` (``SimDVRK(rng, guard=rt.lock, driver=rt)``).

    A driver that is also a :class:`~core.robot.StepWatch` is watched: pose and jaw reads
    raise :class:`~core.robot.StaleData` once it has not stepped for ``stale_after_s``
    (default 0.5 s: 50 missed 100 Hz ticks, beyond the scheduling hiccups of a loaded
    machine, well before an operator would act on a frozen view). ``FastForward`` steps
    on demand, so it never goes stale.
    """

    def __init__(
        self,
        rng: np.random.Generator,
        config: SimArmConfig = SimArmConfig(),
        tick_s: float = 0.01,
        T_world_base: dict[str, Array] | None = None,
        T_world_home: dict[str, Array] | None = None,
        error_params: dict[str, ke.KinematicErrorParams] | None = None,
        guard: ContextManager | None = None,
        driver: TimeDriver | None = None,
        stale_after_s: float = 0.5,
    ) -> None:
        if not tick_s > 0:
            raise ValueError(f"tick_s must be positive, got {tick_s}")
        if not stale_after_s > 0:
            raise ValueError(f"stale_after_s must be positive, got {stale_after_s}")
        self.stale_after_s = float(stale_after_s)
        self.config = config
        self.tick_s = float(tick_s)
        self._rng = rng
        self._guard = guard if guard is not None else contextlib.nullcontext()
        self._t_s = 0.0
        self._lo = np.array(config.workspace_min)
        self._hi = np.array(config.workspace_max)
        self._T_world_base = {
            n: (T_world_base or {}).get(n, default_T_world_base(n)).copy() for n in ARM_NAMES
        }
        self._T_base_home = {
            n: invert_T(self._T_world_base[n]) @ (T_world_home or {}).get(n, default_T_world_home(n))
            for n in ARM_NAMES
        }
        self.error_params = {
            n: (error_params or {}).get(n)
            or ke.sample_params(np.random.default_rng(ARM_UNIT_SEEDS[n]), self.workspace_centre(n))
            for n in ARM_NAMES
        }
        self._arms = {}
        for n in ARM_NAMES:
            T = check_pose(self._T_base_home[n], f"{n} home pose")
            self._check_workspace(T[:3, 3], f"{n} home pose")
            self._arms[n] = _Arm(n, T.copy(), ke.initial_state(self.error_params[n], T[:3, 3]))
        self.driver = driver if driver is not None else FastForward(self)
        self.psms = {n: SimPSM(self, n) for n in ARM_NAMES}

    # ----------------------------------------------------------------- frames and truth
    @property
    def driver(self) -> TimeDriver:
        return self._driver

    @driver.setter
    def driver(self, driver: TimeDriver) -> None:
        self._driver = driver
        self._watch = driver if isinstance(driver, StepWatch) else None

    def check_fresh(self, name: str) -> None:
        """Raise :class:`StaleData` if a watched driver has stopped stepping (see class doc)."""
        if self._watch is None:
            return
        age = self._watch.seconds_since_step()
        if not age <= self.stale_after_s:  # also a NaN age
            raise StaleData(
                f"{name}: no state update for {age:.2f} s (limit {self.stale_after_s:.2f} s): "
                "the time driver has stopped stepping"
            )

    @property
    def time_s(self) -> float:
        return self._t_s

    def workspace_centre(self, name: str) -> Array:
        """The wound centre (world origin, 1 cm up) in the arm's base frame."""
        return (invert_T(self._T_world_base[name]) @ np.array([0.0, 0.0, 0.01, 1.0]))[:3]

    def T_world_base(self, name: str) -> Array:
        return self._T_world_base[self._arm(name).name].copy()

    def move_world(self, delta_world_m: Array) -> None:
        """The world (the pad and all on it) moved by ``delta_world_m`` relative to the arms'
        bases (a tissue shift): the bases move by the opposite in world coordinates; the
        arms' base-frame setpoints and the camera-to-base registrations are unchanged."""
        with self._guard:
            for n in ARM_NAMES:
                self._T_world_base[n] = make_T(np.eye(3), -np.asarray(delta_world_m, float)) @ self._T_world_base[n]

    def T_base_home(self, name: str) -> Array:
        return self._T_base_home[self._arm(name).name].copy()

    def true_cp(self, name: str) -> PoseStamped:
        """The tool's TRUE pose in its base frame (for task physics; never for the controller)."""
        with self._guard:
            arm = self._arm(name)
            return PoseStamped(ke.true_pose(self.error_params[name], arm.err, arm.T_sp), self._t_s)

    def true_T_world_tool(self, name: str) -> Array:
        """The tool's TRUE pose in the world frame."""
        return self._T_world_base[name] @ self.true_cp(name).T

    def jaw_angle(self, name: str) -> float:
        with self._guard:
            return self._arm(name).jaw

    def robot(self, T_left_world: Array) -> Bimanual:
        """The two raw (uncalibrated) arms, registered in the left camera frame."""
        return Bimanual(
            self.psms["g1"],
            self.psms["g2"],
            T_left_world @ self._T_world_base["g1"],
            T_left_world @ self._T_world_base["g2"],
            self.driver,
        )

    def ready(self) -> None:
        """Enable and home both arms (they start at home, so this takes no time)."""
        for psm in self.psms.values():
            psm.state_command("enable")
            psm.state_command("home")
        self.driver.wait_until(lambda: not any(p.is_busy() for p in self.psms.values()))

    # ----------------------------------------------------------------- time
    def step(self, dt_s: float | None = None) -> None:
        """Advance both arms by ``dt_s`` (default one tick) of simulated time."""
        dt = self.tick_s if dt_s is None else float(dt_s)
        if not dt > 0:
            raise ValueError(f"dt_s must be positive, got {dt_s}")
        with self._guard:
            self._t_s += dt
            for arm in self._arms.values():
                if arm.state is OperatingState.ENABLED:
                    self._advance(arm, dt)

    def _advance(self, arm: _Arm, dt: float) -> None:
        moved = False
        m = arm.motion
        if isinstance(m, _Move):
            tau = self._t_s - m.t0
            if tau >= m.T:
                arm.T_sp = m.goal.copy()
                arm.motion = None
                m.handle._outcome = MotionOutcome.REACHED
            else:
                u = _trapezoid_u(tau, m.a, m.t_acc, m.v_peak, m.T)
                T = np.eye(4)
                T[:3, 3] = ke.rcm_position(m.q0 + u * m.dq)
                T[:3, :3] = m.R_at(u) if m.angle > 0 else m.R0
                arm.T_sp = T
            moved = True
        elif isinstance(m, _Servo):
            moved = self._advance_servo(arm, m, dt)
        if arm.jaw_goal is not None:
            self._advance_jaw(arm, dt)
        if moved:
            arm.err = ke.update(self.error_params[arm.name], arm.err, arm.T_sp[:3, 3], self._rng)

    def _advance_servo(self, arm: _Arm, m: _Servo, dt: float) -> bool:
        """Chase the streamed goal: position and orientation each by :func:`_track`."""
        c = self.config
        p, R = arm.T_sp[:3, 3], arm.T_sp[:3, :3]
        axis, ang = R_to_axis_angle(m.goal[:3, :3] @ R.T)
        if ang < _MIN_ANGLE:
            ang = 0.0
        e_p, e_r = m.goal[:3, 3] - p, axis * ang
        if not (e_p.any() or ang or m.v.any() or m.w.any()):
            arm.T_sp = m.goal.copy()  # at most a rotation below arccos' resolution left
            return False
        m.v, step_p, snap_p = _track(e_p, m.v, c.v_max, c.a_max, dt)
        m.w, step_r, snap_r = _track(e_r, m.w, c.w_max, c.alpha_max, dt)
        T = np.eye(4)
        T[:3, 3] = m.goal[:3, 3] if snap_p else p + step_p
        if snap_r:
            T[:3, :3] = m.goal[:3, :3]
        else:
            t = float(np.linalg.norm(step_r))
            T[:3, :3] = axis_angle_to_R(step_r, t) @ R if t > 1e-12 else R
        arm.T_sp = T
        return True

    def _advance_jaw(self, arm: _Arm, dt: float) -> None:
        step = self.config.jaw_speed * dt
        delta = arm.jaw_goal - arm.jaw
        if abs(delta) <= step:
            arm.jaw = arm.jaw_goal
            arm.jaw_goal = None
            arm.jaw_v = 0.0
            arm.jaw_handle._outcome = MotionOutcome.REACHED
            arm.jaw_handle = None
        else:
            arm.jaw_v = float(np.sign(delta)) * self.config.jaw_speed
            arm.jaw += arm.jaw_v * dt

    # ----------------------------------------------------------------- commands (PSM calls)
    def _arm(self, name: str) -> _Arm:
        try:
            return self._arms[name]
        except KeyError:
            raise KeyError(f"unknown arm {name!r} (known: {', '.join(ARM_NAMES)})") from None

    def _check_workspace(self, p: Array, what: str) -> None:
        if np.any(p < self._lo) or np.any(p > self._hi):
            raise ValueError(
                f"{what} at {np.round(p * 1000, 1).tolist()} mm is outside the workspace box "
                f"{np.round(self._lo * 1000).tolist()}..{np.round(self._hi * 1000).tolist()} mm"
            )

    def _stop(self, arm: _Arm, outcome: MotionOutcome) -> None:
        if isinstance(arm.motion, _Move):
            arm.motion.handle._outcome = outcome
        arm.motion = None
        if arm.jaw_handle is not None:
            arm.jaw_handle._outcome = outcome
        arm.jaw_goal, arm.jaw_handle, arm.jaw_v = None, None, 0.0

    def _reject(self, arm: _Arm, reason: str) -> GoalRejected:
        """Refuse a command for its goal: the arm holds where it is and stays ENABLED."""
        self._stop(arm, MotionOutcome.STOPPED)
        return GoalRejected(f"{arm.name}: {reason}; command refused, the arm holds (still ENABLED)")

    def _enter_fault(self, arm: _Arm, reason: str) -> RobotFault:
        self._stop(arm, MotionOutcome.FAULTED)
        arm.state, arm.fault = OperatingState.FAULT, reason
        return RobotFault(f"{arm.name}: {reason}; the arm is in FAULT (disable, enable, home)")

    def _accepting(self, arm: _Arm, what: str) -> None:
        if arm.state is not OperatingState.ENABLED:
            extra = " until 'resume'" if arm.state is OperatingState.PAUSED else ""
            raise MotionRejected(f"{arm.name}: {what} refused: arm is {arm.state.value}{extra}")
        if not arm.homed:
            raise MotionRejected(f"{arm.name}: {what} refused: arm is not homed")

    def _valid_goal(self, arm: _Arm, goal: Array, what: str) -> Array:
        try:
            T = check_pose(goal, what)
            self._check_workspace(T[:3, 3], what)
        except ValueError as exc:
            raise self._reject(arm, str(exc)) from None
        return T.copy()

    def move_cp(self, name: str, goal: Array) -> _Handle:
        with self._guard:
            arm = self._arm(name)
            self._accepting(arm, "move_cp")
            return self._start_move(arm, self._valid_goal(arm, goal, "move_cp goal"))

    def _start_move(self, arm: _Arm, goal: Array) -> _Handle:
        c = self.config
        self._stop_arm_motion(arm)
        handle = _Handle(self)
        q0, q1 = ke.rcm_joints(arm.T_sp[:3, 3]), ke.rcm_joints(goal[:3, 3])
        u = np.linspace(0.0, 1.0, 17)
        path = ke.rcm_position(q0 + u[:, None] * (q1 - q0))
        s_lin = float(np.linalg.norm(np.diff(path, axis=0), axis=1).max()) * (len(u) - 1)
        axis, angle = R_to_axis_angle(arm.T_sp[:3, :3].T @ goal[:3, :3])
        # Below arccos' resolution the axis is meaningless; a goal whose rotation is the
        # setpoint's up to rounding can give an angle above it with a zero axis (exact arms).
        if angle < _MIN_ANGLE or np.linalg.norm(axis) < 0.5:
            angle = 0.0
        if s_lin < 1e-9 and angle == 0.0:
            arm.T_sp = goal
            handle._outcome = MotionOutcome.REACHED
            return handle
        v = min(c.v_max / max(s_lin, 1e-12), c.w_max / max(angle, 1e-12))
        a = min(c.a_max / max(s_lin, 1e-12), c.alpha_max / max(angle, 1e-12))
        t_acc, v_peak, T = _trapezoid(v, a)
        K = np.zeros((3, 3))
        if angle > 0:  # as axis_angle_to_R makes its terms (no axis to a rotation of none)
            K = skew(normalize(axis))
        arm.motion = _Move(
            q0, q1 - q0, arm.T_sp[:3, :3].copy(), angle, self._t_s, a, t_acc, v_peak, T,
            goal, handle, K, K @ K,
        )
        return handle

    def _stop_arm_motion(self, arm: _Arm) -> None:
        if isinstance(arm.motion, _Move):
            arm.motion.handle._outcome = MotionOutcome.STOPPED
        arm.motion = None

    def servo_cp(self, name: str, goal: Array) -> None:
        with self._guard:
            arm = self._arm(name)
            self._accepting(arm, "servo_cp")
            T = self._valid_goal(arm, goal, "servo_cp goal")
            jump = float(np.linalg.norm(T[:3, 3] - arm.T_sp[:3, 3]))
            if jump > self.config.servo_max_jump:
                raise self._enter_fault(
                    arm, f"servo_cp goal {jump * 1000:.1f} mm from the setpoint "
                    f"(max {self.config.servo_max_jump * 1000:.0f} mm): tracking error"
                )
            if isinstance(arm.motion, _Servo):
                arm.motion.goal = T
            else:
                self._stop_arm_motion(arm)
                arm.motion = _Servo(T)

    def hold(self, name: str) -> None:
        with self._guard:
            self._stop(self._arm(name), MotionOutcome.STOPPED)

    def jaw_move_jp(self, name: str, angle_rad: float) -> _Handle:
        with self._guard:
            arm = self._arm(name)
            self._accepting(arm, "jaw move_jp")
            lo, hi = self.config.jaw_range
            try:
                a = float(np.asarray(angle_rad, dtype=float).reshape(-1)[0])
            except (TypeError, ValueError, IndexError):
                a = float("nan")
            if not (np.isfinite(a) and lo <= a <= hi):
                raise self._reject(
                    arm, f"jaw goal {angle_rad!r} rad is outside {lo}..{hi} rad or not finite"
                )
            if arm.jaw_handle is not None:
                arm.jaw_handle._outcome = MotionOutcome.STOPPED
            handle = _Handle(self)
            if a == arm.jaw:
                handle._outcome = MotionOutcome.REACHED
                arm.jaw_goal, arm.jaw_handle = None, None
            else:
                arm.jaw_goal, arm.jaw_handle = a, handle
            return handle

    def state_command(self, name: str, cmd: str) -> None:
        with self._guard:
            arm = self._arm(name)
            s = arm.state
            if cmd == "enable":
                if s in (OperatingState.PAUSED, OperatingState.FAULT):
                    how = "'resume'" if s is OperatingState.PAUSED else "'disable' first"
                    raise CommandRejected(f"{name}: enable refused in {s.value}; use {how}")
                arm.state = OperatingState.ENABLED
            elif cmd == "disable":
                self._stop(arm, MotionOutcome.STOPPED)
                arm.state, arm.fault = OperatingState.DISABLED, None
            elif cmd == "pause":  # always accepted: a safety action never fails
                self._stop(arm, MotionOutcome.STOPPED)
                if s is OperatingState.ENABLED:
                    arm.state = OperatingState.PAUSED
            elif cmd == "resume":
                if s is OperatingState.PAUSED:
                    arm.state = OperatingState.ENABLED
                elif s is not OperatingState.ENABLED:
                    raise CommandRejected(f"{name}: resume refused in {s.value}")
            elif cmd == "home":
                if s is not OperatingState.ENABLED:
                    raise CommandRejected(f"{name}: home refused: arm is {s.value}")
                arm.homed = True  # at once; the move home then runs like a move_cp
                self._start_move(arm, self._T_base_home[name].copy())
            elif cmd == "unhome":
                if s in (OperatingState.ENABLED, OperatingState.PAUSED) and arm.motion is not None:
                    raise CommandRejected(f"{name}: unhome refused while moving")
                arm.homed = False
            else:
                raise CommandRejected(f"{name}: unknown state command {cmd!r}")

    # ----------------------------------------------------------------- reads
    def read(self, name: str, fn: Callable[[_Arm], object]) -> object:
        with self._guard:
            return fn(self._arm(name))


class SimJaw:
    """The jaw of a simulated PSM (``core.robot.Jaw``)."""

    def __init__(self, sim: SimDVRK, name: str) -> None:
        self._sim, self._name = sim, name

    def measured_js(self) -> JointState:
        self._sim.check_fresh(self._name)
        return self._sim.read(
            self._name,
            lambda a: JointState(np.array([a.jaw]), np.array([a.jaw_v]), self._sim.time_s),
        )

    def setpoint_js(self) -> JointState:
        self._sim.check_fresh(self._name)
        return self._sim.read(
            self._name,
            lambda a: JointState(
                np.array([a.jaw if a.jaw_goal is None else a.jaw_goal]), np.zeros(1),
                self._sim.time_s,
            ),
        )

    def move_jp(self, angle_rad: float) -> _Handle:
        return self._sim.jaw_move_jp(self._name, angle_rad)


class SimPSM:
    """One simulated arm (``core.robot.PSM``): a view onto ``SimDVRK``'s state."""

    def __init__(self, sim: SimDVRK, name: str) -> None:
        self._sim, self._name = sim, name
        self._jaw = SimJaw(sim, name)

    @property
    def name(self) -> str:
        return self._name

    @property
    def jaw(self) -> SimJaw:
        return self._jaw

    def measured_cp(self) -> PoseStamped:
        self._sim.check_fresh(self._name)
        return self._sim.read(self._name, lambda a: PoseStamped(a.T_sp.copy(), self._sim.time_s))

    def setpoint_cp(self) -> PoseStamped:
        return self.measured_cp()

    def move_cp(self, goal: Array) -> _Handle:
        return self._sim.move_cp(self._name, goal)

    def servo_cp(self, goal: Array) -> None:
        self._sim.servo_cp(self._name, goal)

    def hold(self) -> None:
        self._sim.hold(self._name)

    def operating_state(self) -> OperatingState:
        return self._sim.read(self._name, lambda a: a.state)

    def is_homed(self) -> bool:
        return self._sim.read(self._name, lambda a: a.homed)

    def is_busy(self) -> bool:
        return self._sim.read(
            self._name,
            lambda a: a.state is OperatingState.ENABLED
            and (
                isinstance(a.motion, _Move)
                or (isinstance(a.motion, _Servo) and _servo_pending(a))
                or a.jaw_goal is not None
            ),
        )

    def fault_reason(self) -> str | None:
        return self._sim.read(self._name, lambda a: a.fault)

    def state_command(self, cmd: str) -> None:
        self._sim.state_command(self._name, cmd)


def _servo_pending(a: _Arm) -> bool:
    m = a.motion
    return bool(np.abs(m.goal - a.T_sp).max() > 1e-12 or m.v.any() or m.w.any())


class FastForward:
    """A :class:`~core.robot.TimeDriver` that steps the simulation until the wait is over.

    Deterministic and much faster than real time; ``max_wait_s`` (simulated) bounds a wait
    whose condition never comes true.
    """

    def __init__(self, sim: SimDVRK, max_wait_s: float = 600.0) -> None:
        self._sim = sim
        self.max_wait_s = max_wait_s

    def now_s(self) -> float:
        return self._sim.time_s

    def sleep(self, duration_s: float) -> None:
        if not np.isfinite(duration_s) or duration_s < 0:
            raise ValueError(f"sleep duration must be finite and >= 0, got {duration_s}")
        end = self._sim.time_s + duration_s - 0.5 * self._sim.tick_s
        while self._sim.time_s < end:
            self._sim.step()

    def wait_until(self, done: Callable[[], bool], timeout_s: float | None = None) -> bool:
        limit = self.max_wait_s if timeout_s is None else min(timeout_s, self.max_wait_s)
        end = self._sim.time_s + limit - 0.5 * self._sim.tick_s
        while not done():
            if self._sim.time_s >= end:
                return False
            self._sim.step()
        return True
