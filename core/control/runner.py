"""One suturing trial in simulation: the state machine, the world, the robot and perception.

A :class:`SutureRun` is advanced by its caller, one unit of work at a time:

* ``run.step() -> list[Event]``: plan the sutures, run one subtask (a fresh needle estimate
  from rendered images first, except that the insertion carries the pre-insertion estimate
  along g1's measured motion, see ``_new_subtask``; then the motions, with the task physics answering every jaw
  closing, insertion and thread sweep), let the scripted supervisor correct a failure, or
  end the trial. Waiting states (approval, pause, take-over) do nothing unless the run
  auto-approves (headless trials), which it does through the same approval gate.
* ``run.submit(cmd) -> list[Event]``: apply an operator command (``core.control.machine``).
* ``run.request_pause(source)``: thread-safe; holds and pauses both arms at once. A subtask
  under way unwinds at its next motion (the paused arms refuse it with ``MotionRejected``, a
  cut-short wait reports STOPPED), the machine goes to PAUSED and ``Resume`` re-runs the
  interrupted step from its start: every step's moves are absolute goals, and the physical
  event of a step is applied only after all its moves completed, so nothing is half-applied.
* ``run.status() -> RunStatus``: a frozen snapshot for the console's views.

Perception sees only images: every estimate renders the current world once (the scene is
static while the needle is measured) and hands the pipeline fresh sensor noise per frame.
The simulated time of an estimate is modelled (``PERCEPTION_S_PER_FRAME`` per stereo pair,
let pass with the arms holding) so trials stay deterministic; the console's real-time driver
lets real compute time pass instead (``model_perception_time=False``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from core.alignment import SuturePlan
from core.camera import StereoRig
from core.control import machine as m
from core.control import subtasks as st
from core.control.machine import Command, MachineState, Phase
from core.control.supervisor import Supervisor, correct
from core.events import Event, event
from core.geometry import Array, angle_between, invert_T
from core.needle.pose import NeedleNotFound, NeedlePose, NeedleResult, Quality
from core.robot import Bimanual, MotionOutcome, MotionRejected, OperatingState, RobotError, RobotFault
from core.scenario import Scenario
from core.sim import physics as ph
from core.sim.dvrk import SimArmConfig, SimDVRK
from core.sim.render import add_sensor_noise, render_clean
from core.sim.truth import needle_truth
from core.sim.world import JAW_TIP_M, make_scene, rig_from_camera
from core.sim.world_state import WorldState, initial_world, with_grippers
from core.stereo import DisparityFactory

# Modelled compute time of one stereo measurement of the needle (s): the stitch2 pipeline
# measured 0.10-0.12 s per stereo pair on this 2-core CPU (one thread), rounded up.
PERCEPTION_S_PER_FRAME = 0.15
# Modelled compute time of the suture plan (stereo + segmentation + RANSAC), s.
PLANNING_S = 2.0
# A person's correction in a take-over (the scripted supervisor), s.
CORRECTION_S = 20.0
# Estimates tried before a subtask fails for want of a needle (or, with the EKF, settles for
# a weak one).
ESTIMATE_TRIES = 2
# Where g1 holds the needle at the start relative to the scene's start pose (world, m): beside
# the wound on g1's side, so the suture plan sees the wound whole.
START_ASIDE_WORLD = np.array([-0.025, 0.0, 0.0])
# Straight servo paths are streamed as waypoints this far apart (the arm faults on > 10 mm).
SERVO_STEP_M = 0.004

Frame = tuple[Array, Array]  # (left, right) uint8 RGB


class Perception(Protocol):
    """What the run needs from perception (images in, plan / needle pose out)."""

    def plan(self, left: Array, right: Array, n: int, rng: np.random.Generator) -> SuturePlan:
        """The suture plan; raises ``core.alignment.AlignmentError`` if the images do not allow one."""
        ...

    def needle(self, frames: Callable[[int], Sequence[Frame]], config: str,
               rng: np.random.Generator) -> tuple[NeedleResult, int]:
        """A needle estimate from ``frames(k)`` (k fresh stereo pairs of the static scene),
        with the number of pairs it used."""
        ...


class PipelinePerception:
    """The real perception: the 3D suture alignment and the 6D needle pose estimator, on
    images only (they never see the simulator's state).

    ``needle_segmenter`` is the needle U-Net (``core.segmentation.unet.UNetSegmenter``);
    the needle's radius is its known specification (the paper's assumption 1).
    """

    def __init__(self, rig: StereoRig, planner: Any, needle_segmenter: Any, needle_radius_m: float,
                 clock: Callable[[], float] | None = None,
                 backend_factory: DisparityFactory | None = None) -> None:
        self.rig, self.planner, self.segmenter = rig, planner, needle_segmenter
        self.radius_m = needle_radius_m
        self.clock = clock
        self.backend_factory = backend_factory  # None: each phase's tuned SGBM
        self.timings_ms: list[dict[str, float]] = []

    @classmethod
    def default(cls, rig: StereoRig, scenario: Scenario, needle_segmenter: Any,
                clock: Callable[[], float] | None = None,
                backend_factory: DisparityFactory | None = None) -> "PipelinePerception":
        """The default alignment (disparity over 0.7-1.4 x the scenario's camera distance, the
        geometric wound segmenter) with the given needle U-Net (the console passes
        ``console.weights.load_needle_segmenter()``: core reads no files). One
        ``backend_factory`` (``core.stereo.DisparityFactory``) serves both phases; None: each
        phase's tuned SGBM."""
        from core.alignment import SuturePlanner

        d = scenario.camera.distance_m
        planner = SuturePlanner.default(rig, 0.7 * d, 1.4 * d, backend_factory)
        return cls(rig, planner, needle_segmenter, scenario.needle.radius_m, clock, backend_factory)

    def plan(self, left: Array, right: Array, n: int, rng: np.random.Generator) -> SuturePlan:
        return self.planner.plan(left, right, self.rig, n, rng)

    def needle(self, frames: Callable[[int], Sequence[Frame]], config: str,
               rng: np.random.Generator) -> tuple[NeedleResult, int]:
        from core.needle.pipeline import estimate_needle, pipeline_config

        cfg = pipeline_config(config, radius_m=self.radius_m)
        k = cfg.n_measurements
        est = estimate_needle(frames(k), self.rig, self.segmenter, cfg, rng, self.clock, self.backend_factory)
        if self.clock is not None:
            self.timings_ms.append(dict(est.timings_ms))
        return est.result, k


@dataclass(frozen=True)
class TrialConfig:
    """One row of Table I: perception configuration, thread management, alignment, corrections."""

    name: str
    needle_config: str  # 'stitch1', 'no-ekf', 'stitch2' (core.needle.pipeline)
    thread: str  # 'stitch2', 'push' (STITCH 1.0), 'none'
    align: bool  # STITCH 2.0's handover alignment (normal along the wound, endpoints level)
    corrections: int  # scripted human corrections allowed


CONFIGS: dict[str, TrialConfig] = {
    "stitch1": TrialConfig("stitch1", "stitch1", "push", False, 0),
    "stitch1+2": TrialConfig("stitch1+2", "stitch1", "push", False, 2),
    "no-thread": TrialConfig("no-thread", "stitch2", "none", True, 0),
    "no-ekf": TrialConfig("no-ekf", "no-ekf", "stitch2", True, 0),
    "stitch2": TrialConfig("stitch2", "stitch2", "stitch2", True, 0),
    "stitch2+1": TrialConfig("stitch2+1", "stitch2", "stitch2", True, 1),
    "stitch2+2": TrialConfig("stitch2+2", "stitch2", "stitch2", True, 2),
}


def run_family(configs: Sequence[TrialConfig], make_run: Callable[[TrialConfig], "SutureRun"],
               max_steps: int = 2000) -> dict[str, list[Event]]:
    """Trials of one seed under configurations that differ only in corrections, run once.

    The run with the fewest corrections goes first; where it meets a failure it may not
    correct but a later configuration may, a fork continues under that configuration.
    Returns each configuration's events (identical to running it alone)."""
    cfgs = sorted(configs, key=lambda c: c.corrections)
    out: dict[str, list[Event]] = {}
    pending = [(make_run(cfgs[0]), 0)]
    while pending:
        run, j = pending.pop()
        forked = False
        for _ in range(max_steps):
            if run.finished:
                break
            if (not forked and run.state.phase is Phase.FAILED and not run.supervisor.may_correct()
                    and j + 1 < len(cfgs) and cfgs[j + 1].corrections > run.supervisor.used):
                pending.append((run.fork(cfgs[j + 1]), j + 1))
                forked = True
            run.step()
        out[cfgs[j].name] = list(run.events)
        if not forked:  # no failure it could not correct: the later configurations run the same
            for c in cfgs[j + 1:]:
                out[c.name] = [dataclasses.replace(e, data={**e.data, "config": c.name})
                               if e.kind == "trial_start" else e for e in run.events]
    return {c.name: out[c.name] for c in configs}


def trial_config(name: str) -> TrialConfig:
    if name not in CONFIGS:
        raise ValueError(f"unknown trial configuration {name!r} (known: {', '.join(CONFIGS)})")
    return CONFIGS[name]


# The simulated arms in headless trials. Reach: the dVRK PSM's insertion stage travels 24 cm
# and its RCM yaw/pitch sweep about +-15 cm at the wound, which the D_i pull (up to n d, 20 cm
# here) needs. Speed: the paper's robot time per suture is 35.8 s (98.74 s less the 63.76 %
# spent estimating the needle); these scripted-motion limits give our subtasks about that.
# The console keeps the simulator's slower, safety-budgeted defaults.
TRIAL_ARM_CONFIG = SimArmConfig(v_max=0.05, a_max=0.2, w_max=1.2, alpha_max=4.0,
                                workspace_min=(-0.16, -0.16, -0.26), workspace_max=(0.16, 0.16, -0.03))


@dataclass(frozen=True)
class RunStatus:
    """A snapshot for the console (world frame for display geometry, left frame for plan/needle)."""

    phase: Phase
    suture: int
    n_sutures: int
    plan: SuturePlan | None
    plan_hash: str
    needle: NeedlePose | None  # the last estimate (left camera frame)
    needle_found: bool | None
    pause_source: str
    robot: dict[str, Any]  # per arm: operating_state, measured position (left frame, m), jaw
    gripper_poses_world: dict[str, Array]  # true T_world_tool for the 3D view
    needle_points_world: Array  # (64, 3)
    thread_points_world: Array  # (N, 3)
    stitches_world: tuple[Array, ...]
    needle_holder: str
    left_image: Array | None  # the last rendered left image (uint8 RGB)
    t_s: float
    corrections_left: int
    config: str


@dataclass
class _Progress:
    """A subtask under way: its plan, the next step to run and what the physics recorded."""

    sub: st.SubtaskPlan
    next_step: int = 0
    t0_s: float = 0.0
    insert_path: list[Array] = field(default_factory=list)
    pivot_world: Array | None = None
    twist_index: int = 1
    grasp: ph.GraspResult | None = None
    insertion: ph.InsertionResult | None = None
    extracted: bool | None = None
    extract_failure: str = ""
    extract_pivot_err: float = 0.0
    pull_start: Array | None = None
    pull_m: float = 0.0
    cinch_reason: str = ""
    stitch_closed: bool | None = None
    released_in_tissue: bool | None = None


class _Interrupted(Exception):
    """A motion was refused or cut short: the robot holds, the subtask unwinds."""


class SutureRun:
    """Owns one trial: machine, simulated world and dVRK, camera and perception.

    ``corrections``: the learned kinematic calibration of each arm (a dict of
    ``KinematicCorrection``, e.g. ``console.weights.shipped_corrections()``: the paper's
    assumption 6, the arms are RNN-calibrated), or None for raw arms;
    ``arm_errors``: the simulated arms' error constants (default: the simulator's units).
    """

    def __init__(
        self,
        scenario: Scenario,
        config: TrialConfig,
        seed: int,
        perception: Perception,
        *,
        corrections: dict | None,
        auto_approve: bool = False,
        operator: str = "auto",
        model_perception_time: bool = True,
        params: st.SubtaskParams = st.SubtaskParams(),
        sim_guard: Any = None,
        arm_errors: dict | None = None,
    ) -> None:
        ss = np.random.SeedSequence(seed)
        r_scene, r_robot, r_noise, r_phys, r_perc = (np.random.default_rng(s) for s in ss.spawn(5))
        self.scenario, self.config, self.seed = scenario, config, seed
        self.perception, self.params = perception, params
        self.auto_approve, self.operator = auto_approve, operator
        self.model_perception_time = model_perception_time
        self._noise_rng, self._phys_rng, self._perc_rng = r_noise, r_phys, r_perc
        self.rig: StereoRig = rig_from_camera(scenario.camera)
        scene = make_scene(scenario, r_scene)
        self.sim = SimDVRK(r_robot, config=TRIAL_ARM_CONFIG, guard=sim_guard, error_params=arm_errors)
        self.sim.ready()
        raw = self.sim.robot(self.rig.T_left_world)
        if corrections is not None:
            from core.calibration_model import CorrectedPSM

            raw = dataclasses.replace(raw, g1=CorrectedPSM(raw.g1, corrections["g1"]),
                                      g2=CorrectedPSM(raw.g2, corrections["g2"]))
        self.robot: Bimanual = raw
        # The trial starts from the scene's start, g1 holding the needle, moved aside to g1's
        # side of the wound so the planning image sees the whole wound.
        g1_start = next(g.T_world_tool for g in scene.grippers if g.name == "g1").copy()
        g1_start[:3, 3] += START_ASIDE_WORLD
        self.robot.g1.move_cp(invert_T(self.robot.T_left_base("g1")) @ self.rig.T_left_world @ g1_start).wait()
        n = scenario.wound.sutures
        self.world: WorldState = initial_world(scene, n, initial_gap_m=scene.wound.slit_width_m,
                                               thread_seed=int(r_scene.integers(2**31 - 1)))
        self.world = self._synced()
        self.state = MachineState(n_sutures=n, suture=1, resume_phase=m.first_phase(1))
        self.plan: SuturePlan | None = None
        self.needle_est: NeedlePose | None = None
        self.needle_found: bool | None = None
        self.supervisor = Supervisor(config.corrections)
        self.events: list[Event] = []
        self._progress: _Progress | None = None
        self._carried: tuple[NeedlePose, Array] | None = None  # pre-insertion estimate, g1 then
        self._pause_request: str | None = None
        self._g2_home_left = self._tool_left("g2")
        self._last_left: Array | None = None
        self._suture_t0: float | None = None
        self._ended = False

    # ----------------------------------------------------------------- public API
    @property
    def t_s(self) -> float:
        return self.sim.time_s

    @property
    def finished(self) -> bool:
        return self._ended

    def request_pause(self, source: str) -> None:
        """Hold both arms now and refuse further motion until resumed (any thread)."""
        self._pause_request = source or "console"
        for arm in (self.robot.g1, self.robot.g2):
            try:
                arm.hold()
            finally:
                arm.state_command("pause")

    def submit(self, cmd: Command) -> list[Event]:
        """Apply an operator command; ``InvalidCommand`` leaves everything unchanged."""
        prev = self.state
        new, evs = m.apply(self.state, cmd, self.t_s)
        if isinstance(cmd, m.Pause):
            self.request_pause(cmd.source)
        self.state = new
        if isinstance(cmd, (m.Pause, m.TakeOver, m.Abort)):
            # the machine now holds by itself: a hold requested just before is served
            # (the console holds at once before it queues a take-over or an abort)
            self._pause_request = None
        if isinstance(cmd, (m.Resume, m.Approve)) and new.phase in m.ACTIVE:
            self._resume_arms()
        if isinstance(cmd, m.TakeOver):
            self._progress = None  # the person changes the world: the subtask starts afresh
            self._carried = None
            self._resume_arms()  # the person drives the arms (teleoperation)
        if isinstance(cmd, m.HandBack):
            self._progress = None
            evs = self._after_handback(prev, cmd, evs)
        return self._emit(evs)

    def step(self) -> list[Event]:
        """Do the next unit of work; returns the events it produced (maybe none)."""
        if self._ended:
            return []
        out: list[Event] = []
        if not self.events:
            out += self._emit([event(self.t_s, "trial_start", config=self.config.name, seed=self.seed,
                                     n_sutures=self.state.n_sutures)])
        if self._pause_request is not None and not self.state.terminal and self.state.phase is not Phase.PAUSED:
            return out + self._pause_now()
        phase = self.state.phase
        if phase is Phase.IDLE:
            s, evs = m.start(self.state, self.t_s)
            self.state = s
            return out + self._emit(evs)
        if phase is Phase.PLANNING:
            return out + self._do_planning()
        if phase is Phase.AWAITING_APPROVAL:
            if self.auto_approve and self.state.plan_hash:
                return out + self.submit(m.Approve(self.state.plan_hash, self.operator))
            return out
        if phase in m.ACTIVE:
            return out + self._do_subtask()
        if phase is Phase.FAILED:
            return out + self._after_failure()
        if phase in m.TERMINAL:
            return out + self._end_trial()
        return out  # PAUSED, TAKEN_OVER: waiting for a person

    def run_to_end(self, max_steps: int = 1000) -> list[Event]:
        """Step until the trial ends (headless); returns all events."""
        for _ in range(max_steps):
            if self._ended:
                break
            self.step()
        return list(self.events)

    def fork(self, config: TrialConfig) -> "SutureRun":
        """An independent copy of this run that goes on under ``config`` (perception shared).

        Runs of one seed whose configurations differ only in the corrections allowed are
        identical until a failure the supervisor may correct in one and not the other, so a
        bench can run the family once and fork at that point; the fork's events are exactly
        those of a run started under ``config`` (its ``trial_start`` names ``config``)."""
        import copy

        same = (config.needle_config, config.thread, config.align)
        if same != (self.config.needle_config, self.config.thread, self.config.align):
            raise ValueError(f"cannot fork {self.config.name} into {config.name}: not the same method")
        # A perception that belongs to its run (a test double reading the simulator sets
        # ``copy_with_run``) is copied with it; the real one only looks at images: shared.
        shared = not getattr(self.perception, "copy_with_run", False)
        new = copy.deepcopy(self, memo={id(self.perception): self.perception} if shared else {})
        new.config = config
        new.supervisor.k = config.corrections
        new.events = [dataclasses.replace(e, data={**e.data, "config": config.name})
                      if e.kind == "trial_start" else e for e in new.events]
        return new

    def status(self) -> RunStatus:
        w = self._synced()  # the grippers (and a held needle) where they are right now
        robot = {}
        for name in ("g1", "g2"):
            psm = self.robot.arm(name)
            try:
                p = self._tool_left(name)[:3, 3].tolist()
            except RobotError:
                p = None
            robot[name] = {"operating_state": psm.operating_state().value, "position_left_m": p,
                           "jaw_rad": float(self.sim.jaw_angle(name))}
        return RunStatus(
            phase=self.state.phase, suture=self.state.suture, n_sutures=self.state.n_sutures,
            plan=self.plan, plan_hash=self.state.plan_hash, needle=self.needle_est,
            needle_found=self.needle_found, pause_source=self.state.pause_source or (self._pause_request or ""),
            robot=robot,
            gripper_poses_world={g.name: g.T_world_tool.copy() for g in w.scene.grippers},
            needle_points_world=w.needle.points_world(64),
            thread_points_world=ph.thread_points(w),
            stitches_world=ph.stitch_polylines(w),
            needle_holder=w.holder, left_image=self._last_left, t_s=self.t_s,
            corrections_left=self.supervisor.left, config=self.config.name,
        )

    # ----------------------------------------------------------------- plumbing
    def _emit(self, evs: list[Event]) -> list[Event]:
        self.events.extend(evs)
        return evs

    def _resume_arms(self) -> None:
        for arm in (self.robot.g1, self.robot.g2):
            if arm.operating_state() is OperatingState.PAUSED:
                arm.state_command("resume")

    def _pause_now(self) -> list[Event]:
        src = self._pause_request or "console"
        self._pause_request = None
        s, evs = m.apply(self.state, m.Pause(src), self.t_s)
        self.state = s
        return self._emit(evs)

    def _tool_left(self, name: str) -> Array:
        return self.robot.T_left_base(name) @ self.robot.arm(name).measured_cp().T

    def _true_tools(self) -> tuple[dict[str, Array], dict[str, float]]:
        T = {n: self.sim.true_T_world_tool(n) for n in ("g1", "g2")}
        J = {n: self.sim.jaw_angle(n) for n in ("g1", "g2")}
        return T, J

    def _synced(self) -> WorldState:
        T, J = self._true_tools()
        return with_grippers(self.world, T, J)

    def _wait_s(self, seconds: float) -> None:
        if seconds > 0:
            self.robot.driver.sleep(seconds)

    # ----------------------------------------------------------------- perception
    def _frames(self) -> Callable[[int], list[Frame]]:
        """Render the (static) world once; each call returns k fresh noisy stereo pairs."""
        world = ph.with_rendered_thread(self._synced())
        clean = render_clean(self.rig, world.scene, self.world.n_sutures)

        def frames(k: int) -> list[Frame]:
            out = []
            for _ in range(k):
                pair = add_sensor_noise(clean, clean.sensor_sigma, self._noise_rng)
                out.append((pair.left, pair.right))
            self._last_left = out[-1][0] if out else self._last_left
            return out

        return frames

    def _do_planning(self) -> list[Event]:
        from core.alignment import AlignmentError

        frames = self._frames()
        left, right = frames(1)[0]
        self._wait_s(PLANNING_S if self.model_perception_time else 0.0)
        try:
            plan = self.perception.plan(left, right, self.state.n_sutures, self._perc_rng)
        except AlignmentError as exc:
            s, evs = m.end(self.state, self.t_s, f"no suture plan: {exc}")
            self.state = s
            return self._emit(evs) + self._end_trial()
        self.plan = plan
        s, evs = m.plan_ready(self.state, plan.plan_hash, self.t_s)
        self.state = s
        return self._emit(evs)

    def _estimate(self, subtask: str) -> tuple[NeedleResult, list[Event]]:
        evs = []
        result: NeedleResult = NeedleNotFound("not measured")
        for _ in range(ESTIMATE_TRIES):
            frames = self._frames()
            result, used = self.perception.needle(frames, self.config.needle_config, self._perc_rng)
            compute_s = used * PERCEPTION_S_PER_FRAME
            self._wait_s(compute_s if self.model_perception_time else 0.0)
            evs.append(event(self.t_s, "needle_estimate", config=self.config.needle_config,
                             subtask=subtask, suture=self.state.suture, success=result.found,
                             n_measurements=used, compute_s=compute_s,
                             quality=result.quality.value if result.found else "",
                             confidence=float(result.confidence) if result.found else 0.0,
                             truth=self._estimate_truth(result)))
            self.needle_found = result.found
            if result.found:
                self.needle_est = result
                # With the EKF the pipeline knows when its estimate is weak (updates gated
                # out, swage end unclear): measure again, as the paper takes 10-15
                # measurements depending on the EKF's confidence.
                if not (self.config.needle_config == "stitch2" and result.quality is Quality.WEAK):
                    break
        return result, evs

    def _estimate_truth(self, est: NeedleResult) -> dict[str, float]:
        """Errors of an estimate against the simulator (for the bench; never for control)."""
        if not est.found:
            return {}
        t = needle_truth(self.world.needle, self.rig.T_left_world)
        return {
            "center_err_mm": 1000 * float(np.linalg.norm(est.center - t.center)),
            "tip_err_mm": 1000 * float(np.linalg.norm(est.tip - t.tip)),
            "swage_err_mm": 1000 * float(np.linalg.norm(est.swage - t.swage)),
            # Signed: with the endpoints, the normal's sign says which half circle is the wire.
            "normal_err_deg": math.degrees(angle_between(est.normal, t.normal)),
        }

    # ----------------------------------------------------------------- subtasks
    def _tools(self) -> dict[str, Array]:
        return {"g1": self._tool_left("g1"), "g2": self._tool_left("g2"), "g2_home": self._g2_home_left}

    def _new_subtask(self, phase: Phase) -> tuple[st.SubtaskPlan | None, list[Event], str]:
        i, plan, p, cfg = self.state.suture, self.plan, self.params, self.config
        assert plan is not None
        if phase is Phase.THREAD_SWEEP:
            return st.plan_thread_sweep(plan, i, self._tools(), p, cfg.thread), [], ""
        carried, self._carried = self._carried, None
        if phase is Phase.INSERTION and carried is not None:
            # The needle has not left g1's jaw since the pre-insertion estimate: that estimate
            # carried along g1's measured motion is used. Measured here, a fresh one with the
            # tip at the wall is worse (the thread of the last stitch runs past the tip and
            # swaps tip and swage; the wire against the tissue biases the depth by 2-5 mm).
            est0, T_then = carried
            est = st.carried_estimate(est0, T_then, self._tool_left("g1"))
            self.needle_est = est
            return st.plan_insertion(plan, i, est, self._tools(), p), [], ""
        est, evs = self._estimate(phase.value)
        if not est.found:
            return None, evs, f"no needle estimate ({est.reason})"
        tools = self._tools()
        if phase is Phase.PRE_INSERTION:
            sub = st.plan_pre_insertion(plan, i, est, tools, p)
            self._carried = (est, tools["g1"])
        elif phase is Phase.INSERTION:
            sub = st.plan_insertion(plan, i, est, tools, p)
        elif phase is Phase.EXTRACTION:
            sub = st.plan_extraction(plan, i, est, tools, p)
        else:
            sub = st.plan_handover(plan, i, est, tools, p, align=cfg.align)
        return sub, evs, ""

    def _do_subtask(self) -> list[Event]:
        if not m.may_move(self.state):  # the gate: never move without this suture's approval
            raise m.InvalidCommand(f"{self.state.phase.value} without an approval of the current plan")
        phase = self.state.phase
        out: list[Event] = []
        if self._suture_t0 is None:
            self._suture_t0 = self.t_s
        if self._progress is None or self._progress.sub.phase != phase.value:
            sub, evs, why = self._new_subtask(phase)
            out += self._emit(evs)
            if sub is None:
                kind = "M" if phase in (Phase.EXTRACTION, Phase.HANDOVER) else "A"
                return out + self._fail(kind, why)
            self._progress = _Progress(sub, t0_s=self.t_s)
        prog = self._progress
        try:
            while prog.next_step < len(prog.sub.steps):
                if self._pause_request is not None:
                    raise _Interrupted()
                stp = prog.sub.steps[prog.next_step]
                self._execute(stp)
                self._physics(stp, prog)
                prog.next_step += 1
        except _Interrupted:
            return out + self._pause_now()
        except RobotFault as exc:
            self.request_pause(f"fault: {exc}")
            return out + self._pause_now()
        return out + self._finish_subtask(prog)

    def _execute(self, stp: st.Step) -> None:
        """Run a step's moves together; raise _Interrupted if any is refused or cut short."""
        try:
            handles = []
            streams = []
            for mv in stp.moves:
                psm = self.robot.arm(mv.arm)
                if mv.jaw_rad is not None:
                    handles.append(psm.jaw.move_jp(mv.jaw_rad))
                if mv.T_left_tool is None:
                    continue
                goal_left = mv.T_left_tool
                if mv.path:
                    streams.append((mv.arm, self._waypoints(self._tool_left(mv.arm), goal_left)))
                else:
                    handles.append(psm.move_cp(invert_T(self.robot.T_left_base(mv.arm)) @ goal_left))
            for name, wps in streams:
                self._stream(name, wps)
            for h in handles:
                if not h.wait() and h.outcome() is not MotionOutcome.REACHED:
                    raise _Interrupted()
        except MotionRejected as exc:
            raise _Interrupted() from exc

    def _waypoints(self, T_from: Array, T_to: Array) -> list[Array]:
        d = float(np.linalg.norm(T_to[:3, 3] - T_from[:3, 3]))
        k = max(1, int(math.ceil(d / SERVO_STEP_M)))
        out = []
        for j in range(1, k + 1):
            T = T_to.copy()
            T[:3, 3] = T_from[:3, 3] + (T_to[:3, 3] - T_from[:3, 3]) * j / k
            out.append(T)
        return out

    def _stream(self, name: str, wps: list[Array]) -> None:
        psm = self.robot.arm(name)
        base = invert_T(self.robot.T_left_base(name))
        for k, T in enumerate(wps):
            psm.servo_cp(base @ T)
            last = k == len(wps) - 1
            target = T[:3, 3]

            def near(target=target, last=last) -> bool:
                if psm.operating_state() is not OperatingState.ENABLED:
                    return True
                if last:
                    return not psm.is_busy()
                p = (self.robot.T_left_base(name) @ psm.setpoint_cp().T)[:3, 3]
                return float(np.linalg.norm(p - target)) < 0.5 * SERVO_STEP_M

            self.robot.driver.wait_until(near, timeout_s=60.0)
            if psm.operating_state() is not OperatingState.ENABLED:
                raise _Interrupted()

    def _physics(self, stp: st.Step, prog: _Progress) -> None:
        """The world answers the step's physical event (true poses, never estimates)."""
        self.world = self._synced()
        T, _ = self._true_tools()
        ev, arm = stp.event, stp.arm
        if ev == "grasp":
            self.world, prog.grasp = ph.close_jaw(self.world, arm, T[arm])
            if prog.sub.phase == "EXTRACTION" and prog.grasp.caught:
                self.world = ph.catch_thread_on_grasp(self.world, arm)
                # The twist-out pivot rides with g2 from here: where it truly is.
                pivot = (T[arm] @ prog.sub.info["pivot_tool"])[:3]
                prog.extract_pivot_err = float(np.linalg.norm(
                    np.cross(pivot - self.world.needle.center, self.world.needle.normal)))
        elif ev == "release":
            self.world = ph.open_jaw(self.world, arm, T[arm])
            if prog.sub.phase == "INSERTION":
                prog.released_in_tissue = self.world.holder == "tissue"
                if prog.released_in_tissue:
                    self.world = ph.thread_falls(self.world, self._phys_rng)
        elif ev == "insert_start":
            prog.insert_path = [T["g1"]]
        elif prog.sub.phase == "INSERTION" and prog.insert_path and prog.insertion is None:
            prog.insert_path.append(T["g1"])
            if stp.name == st.TRANSLATE_STEP:
                # The commanded twist pivot rides with the tool from here: where it truly is.
                prog.pivot_world = (T["g1"] @ prog.sub.info["pivot_tool"])[:3]
                prog.twist_index = len(prog.insert_path) - 1
            if ev == "insert_end":
                self.world, prog.insertion = ph.insert(self.world, self.state.suture, prog.insert_path,
                                                       prog.pivot_world, twist_index=prog.twist_index)
        elif ev in ("sweep", "sweep_hold"):
            tip_z = T[arm][2, 3] + JAW_TIP_M * T[arm][2, 2]  # finger tips, world z
            self.world, _ = ph.sweep_thread(self.world, arm, np.array([tip_z]), hold=ev == "sweep_hold")
        elif ev == "let_go_thread":
            self.world = ph.let_go_thread(self.world, arm)
        elif ev == "extract":
            self.world, prog.extract_failure = ph.extract(self.world, arm, prog.extract_pivot_err)
            prog.extracted = not prog.extract_failure
            prog.pull_start = T[arm][:3, 3].copy()
        elif ev == "cinch":
            prog.pull_m = float(np.linalg.norm(T[arm][:3, 3] - prog.pull_start)) if prog.pull_start is not None else 0.0
            self.world, stitch, prog.cinch_reason = ph.cinch(self.world, self.state.suture, prog.pull_m, prog.sub.pull_m)
            prog.stitch_closed = None if stitch is None else stitch.closed

    def _finish_subtask(self, prog: _Progress) -> list[Event]:
        phase = self.state.phase
        failure = self._outcome(phase, prog)
        dur = self.t_s - prog.t0_s
        out = self._emit([event(self.t_s, "subtask", name=phase.value, suture=self.state.suture,
                                outcome=failure[1] if failure else "ok", duration_s=dur,
                                measured=self._measured(prog))])
        self._progress = None
        if failure:
            return out + self._fail(*failure)
        if phase is Phase.EXTRACTION and not prog.stitch_closed and self.supervisor.may_correct():
            # The stitch formed but does not close the gap: the supervisor re-tensions it by
            # hand (with two corrections the paper closes every gap).
            out += self.submit(m.TakeOver("supervisor"))
            self.supervisor.used += 1
            self._wait_s(CORRECTION_S)
            return out + self.submit(m.HandBack("supervisor", "", "stitch re-tensioned to close the gap", "skip"))
        if phase is Phase.EXTRACTION:
            out += self._suture_done(bool(prog.stitch_closed))
        s, evs = m.subtask_done(self.state, self.t_s)
        self.state = s
        return out + self._emit(evs)

    def _measured(self, prog: _Progress) -> dict[str, float]:
        """What the physics measured in the subtask (mm, degrees), for the log."""
        out: dict[str, float] = {}
        if prog.insertion is not None:
            r = prog.insertion
            out |= {"height_err_mm": 1000 * r.height_err_m, "plane_err_deg": math.degrees(r.plane_err_rad),
                    "tilt_err_deg": math.degrees(r.tilt_err_rad), "pivot_err_mm": 1000 * r.pivot_err_m,
                    "entry_z_mm": 1000 * float(r.entry[2]), "exit_z_mm": 1000 * float(r.exit[2])}
        if prog.grasp is not None and math.isfinite(prog.grasp.offset_m):
            out |= {"grasp_offset_mm": 1000 * prog.grasp.offset_m, "grasp_depth_mm": 1000 * prog.grasp.depth_m}
        if prog.sub.phase == "EXTRACTION":
            out |= {"pull_mm": 1000 * prog.pull_m, "twist_pivot_err_mm": 1000 * prog.extract_pivot_err}
        return out

    def _outcome(self, phase: Phase, prog: _Progress) -> tuple[str, str] | None:
        """The paper's error type and a detail, from what the physics measured; None = ok."""
        if phase is Phase.INSERTION:
            r = prog.insertion
            if r is None or not r.stable:
                cause = "no insertion" if r is None else r.cause
                kind = "A" if (r is not None and r.alignment and self.config.align) else "I"
                return kind, f"insertion: {cause}"
            if not prog.released_in_tissue:
                return "I", "insertion: the needle fell out of the tissue"
        if phase is Phase.EXTRACTION:
            if prog.grasp is None or not prog.grasp.caught:
                return "M", f"extraction grasp missed ({prog.grasp.reason if prog.grasp else 'no grasp'})"
            if self.world.thread.caught_on:
                return "T", f"thread caught on {self.world.thread.caught_on} with the needle"
            if not prog.extracted:
                # The grasp held but the twist-out, planned from the estimate, failed: the
                # paper counts pose-estimate failures at extraction as missed grasps.
                return "M", f"extraction: {prog.extract_failure or 'not done'}"
            if prog.cinch_reason:
                return "T", f"cinch failed: {prog.cinch_reason}"
        if phase is Phase.HANDOVER:
            if self.world.holder == "pad":
                why = prog.grasp.reason if prog.grasp else "no grasp"
                return "M", f"handover grasp missed ({why}); the needle dropped"
            if self.world.holder != "g1":
                return "M", f"handover: the needle is with {self.world.holder}, not g1"
        return None

    def _suture_done(self, closed: bool) -> list[Event]:
        t0 = self._suture_t0 if self._suture_t0 is not None else self.t_s
        self._suture_t0 = None
        return self._emit([event(self.t_s, "suture_done", index=self.state.suture, success=True,
                                 closed=closed, duration_s=self.t_s - t0)])

    def _fail(self, kind: str, detail: str) -> list[Event]:
        self.robot.hold()
        evs = [event(self.t_s, "failure", error_type=kind, detail=detail, suture=self.state.suture,
                     subtask=self.state.phase.value)]
        s, tev = m.fail(self.state, self.t_s, kind, detail)
        self.state = s
        return self._emit(evs + tev)

    def _after_failure(self) -> list[Event]:
        """Headless: the scripted supervisor corrects it (if allowed) or the trial ends."""
        last = next(e for e in reversed(self.events) if e.kind == "failure")
        kind, detail = last.data["error_type"], last.data["detail"]
        if not self.supervisor.may_correct():
            s, evs = m.end(self.state, self.t_s, f"unrecoverable {kind} failure: {detail}")
            self.state = s
            return self._emit(evs) + self._end_trial()
        out = self.submit(m.TakeOver("supervisor"))
        self.supervisor.used += 1
        self._wait_s(CORRECTION_S)
        return out + self.submit(m.HandBack("supervisor", kind, f"corrected: {detail}", "skip"))

    def _after_handback(self, prev: MachineState, cmd: m.HandBack, evs: list[Event]) -> list[Event]:
        """Apply the person's correction to the simulated world (the take-over's effect)."""
        if cmd.choice == "end":
            return evs
        failed = prev.failed_phase
        assert failed is not None
        T, _ = self._true_tools()
        self.world = correct(self.world, failed.value, prev.suture, T, self._phys_rng, cmd.choice)
        if cmd.choice == "skip" and failed is Phase.EXTRACTION:
            evs = evs[:1] + self._suture_done_at(prev.suture, closed=True) + evs[1:]
        return evs

    def _suture_done_at(self, index: int, closed: bool) -> list[Event]:
        t0 = self._suture_t0 if self._suture_t0 is not None else self.t_s
        self._suture_t0 = None
        return [event(self.t_s, "suture_done", index=index, success=True, closed=closed, duration_s=self.t_s - t0)]

    def _end_trial(self) -> list[Event]:
        if self._ended:
            return []
        self._ended = True
        done = sum(1 for e in self.events if e.kind == "suture_done" and e.data["success"])
        reason = "all sutures done" if self.state.phase is Phase.DONE else "ended early"
        return self._emit([event(self.t_s, "trial_end", sutures=done, reason=reason)])
