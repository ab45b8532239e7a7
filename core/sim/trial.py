"""One suturing trial in simulation: the controller on the simulated dVRK, camera and world.

:func:`build_sim` wires the simulator behind the controller's ports (a seeded scene, the
simulated dVRK with its kinematic error and, optionally, the learned correction; the task
world; the rendered camera). :class:`SimTrial` is the headless harness around that
controller: it approves each plan as the surgeon would and lets the scripted supervisor
(``core.sim.supervisor``) intervene where autonomy cannot go on: a failure, a stitch left
open (a T error, re-tensioned), an estimate still doubtful after ``REVIEW_REMEASURES`` re-measures (a
take-over). The policy does not depend on the corrections left: with one left the
intervention is a correction and the trial goes on, without, the trial ends at it (the
paper's autonomous row: up to the first failure or take-over). So the runs of one method
with 0, 1, 2 corrections agree up to their last correction, and the "+ k" rows can be read
from the largest-k run's log (``core.metrics.paper_rows``); :meth:`SimTrial.fork` continues a
run under more corrections. The console builds the same controller with :func:`build_sim`
and lets a person answer instead.

Modelled time: headless trials stay deterministic by letting modelled compute time pass with
the arms holding (:class:`ModelledPerception`); the console lets real compute time pass.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from core.suture_plan import SuturePlan
from core.control import machine as m
from core.control.controller import Controller
from core.control.workspace import Workspace
from core.control.machine import Phase
from core.control.ports import EstimateCancelled, NeedleReading, Perception, PlanCancelled, StereoFrame
from core.control.subtasks import SubtaskParams
from core.events import Event
from core.geometry import invert_T
from core.needle.endpoints import HeldEnd
from core.robot import Bimanual, TimeDriver
from core.scenario import Scenario
from core.sim.bench import TrialConfig
from core.camera import StereoRig
from core.sim.dvrk import SimArmConfig, SimDVRK
from core.sim.errors import ErrorDraw, draw_errors, perceived_rig, registration_through_stereo
from core.sim.supervisor import Supervisor
from core.sim.task_world import SimCamera, SimWorld
from core.sim.world import make_scene, rig_from_camera
from core.sim.world_state import initial_world

# Modelled compute time of one stereo measurement of the needle (s): the stitch2 pipeline
# measured 0.10-0.12 s per stereo pair on this 2-core CPU (one thread), rounded up.
PERCEPTION_S_PER_FRAME = 0.15
# Modelled compute time of the suture plan (stereo + segmentation + RANSAC), s.
PLANNING_S = 2.0
# A person's correction in a take-over (the scripted supervisor), s.
CORRECTION_S = 20.0
# At a review of a doubtful estimate the scripted surgeon asks for this many new estimates
# before it takes over (a correction while it has one left, else the trial ends there).
REVIEW_REMEASURES = 2
# Where g1 holds the needle at the start relative to the scene's start pose (world, m): beside
# the wound on g1's side, so the suture plan sees the wound whole.
START_ASIDE_WORLD = np.array([-0.025, 0.0, 0.0])

# The simulated arms in headless trials (the console's simulated arms use them too).
# Reach: the dVRK PSM's insertion stage travels 24 cm and its RCM yaw/pitch sweep about
# +-15 cm at the wound; a cinch pull D_i beyond it is finished by regrasps.
# Speed: the dVRK PSM's own trajectory limits for move_jp / move_cp (jhu-dvrk/
# sawIntuitiveResearchKit, core/components/code/mtsIntuitiveResearchKitPSM.cpp,
# mtsIntuitiveResearchKitPSM::Init, "initialize trajectory data": outer yaw and pitch 90 deg/s
# and 90 deg/s^2, insertion 0.2 m/s and 0.2 m/s^2, the four wrist joints (shaft roll, wrist
# pitch and yaw, jaw) 1080 deg/s and 720 deg/s^2; trajectory_j/set_ratio may only lower them).
# At the wound, 12-16 cm from the RCM, yaw and pitch alone would allow 0.19-0.25 m/s, so the
# insertion joint's 0.2 m/s and 0.2 m/s^2 bind the tool's speed; the tool's orientation turns
# with the wrist's limits. Nothing here is fitted to the paper's robot time per suture.
TRIAL_ARM_CONFIG = SimArmConfig(v_max=0.2, a_max=0.2, w_max=math.radians(1080.0), alpha_max=math.radians(720.0),
                                workspace_min=(-0.16, -0.16, -0.26), workspace_max=(0.16, 0.16, -0.03))


def trial_workspace() -> Workspace:
    """The simulated arms' reach as the controller is told it (the workspace box of each)."""
    lo, hi = TRIAL_ARM_CONFIG.workspace_min, TRIAL_ARM_CONFIG.workspace_max
    return Workspace({"g1": lo, "g2": lo}, {"g1": hi, "g2": hi})


PerceptionFactory = Callable[[StereoRig, float], Perception]


class ModelledPerception:
    """Perception whose compute time is modelled: the arms hold for ``PLANNING_S`` per plan
    and ``PERCEPTION_S_PER_FRAME`` per stereo pair of a needle estimate, in simulated time;
    a hold (``cancelled()``) cuts that time short as it would the computation."""

    def __init__(self, inner: Perception, driver: TimeDriver) -> None:
        self.inner, self.driver = inner, driver

    def plan(self, frame: StereoFrame, n: int, rng: np.random.Generator,
             cancelled: Callable[[], bool] = lambda: False) -> SuturePlan:
        if self.driver.wait_until(cancelled, PLANNING_S):  # the compute time, cut short by a hold
            raise PlanCancelled("planning cancelled during its compute time")
        return self.inner.plan(frame, n, rng, cancelled)

    def n_frames(self, config: str) -> int:
        return self.inner.n_frames(config)

    def needle(self, frames: Sequence[StereoFrame], config: str, rng: np.random.Generator,
               cancelled: Callable[[], bool] = lambda: False, held: HeldEnd | None = None,
               more: Callable[[int], Sequence[StereoFrame]] | None = None) -> NeedleReading:
        reading = self.inner.needle(frames, config, rng, cancelled, held, more)
        compute_s = reading.n_frames * PERCEPTION_S_PER_FRAME
        if self.driver.wait_until(cancelled, compute_s):  # the compute time, cut short by a hold
            raise EstimateCancelled("needle estimate cancelled during its compute time")
        return dataclasses.replace(reading, compute_s=compute_s)


@dataclass
class Sim:
    """The simulator behind the ports: the dVRK, the arms as the controller sees them
    (corrected where a calibration is given), the task world and the camera."""

    dvrk: SimDVRK
    robot: Bimanual
    world: SimWorld
    camera: SimCamera
    perception_rng: np.random.Generator
    errors: ErrorDraw  # this trial's errors (what the controller is not told)
    perceived_rig: StereoRig  # the rig as its calibration describes it: perception's
    nominal_radius_m: float  # the needle radius perception is told (the sim's differs by errors)


def build_sim(scenario: Scenario, seed: int, *, corrections: dict | None, arm_config: SimArmConfig | None = None,
              arm_errors: dict | None = None, sim_guard: Any = None) -> Sim:
    """The seeded simulated world of one trial, g1 holding the needle beside the wound.

    ``corrections``: the learned kinematic calibration of each arm (``KinematicCorrection``
    per arm: the paper's assumption 6, the arms are RNN-calibrated) or None for raw arms;
    ``arm_errors``: the simulated arms' error constants (default: the simulator's units)."""
    ss = np.random.SeedSequence(seed)
    r_scene, r_robot, r_noise, r_phys, r_perc, r_err = (np.random.default_rng(s) for s in ss.spawn(6))
    rig = rig_from_camera(scenario.camera)
    errors = draw_errors(scenario.errors, scenario.camera.focal_px, r_err)
    true_needle = dataclasses.replace(scenario.needle, radius_mm=scenario.needle.radius_mm
                                      + 1000.0 * errors.radius_offset_m)
    scene = make_scene(dataclasses.replace(scenario, needle=true_needle), r_scene)
    dvrk = SimDVRK(r_robot, config=arm_config or TRIAL_ARM_CONFIG, guard=sim_guard, error_params=arm_errors)
    dvrk.ready()
    robot = dvrk.robot(rig.T_left_world)
    if corrections is not None:
        from core.calibration_model import CorrectedPSM

        robot = dataclasses.replace(robot, g1=CorrectedPSM(robot.g1, corrections["g1"]),
                                    g2=CorrectedPSM(robot.g2, corrections["g2"]))
    g1_start = next(g.T_world_tool for g in scene.grippers if g.name == "g1").copy()
    g1_start[:3, 3] += START_ASIDE_WORLD
    robot.g1.move_cp(invert_T(robot.T_left_base("g1")) @ rig.T_left_world @ g1_start).wait()
    # The controller is given the registrations a hand-eye calibration gives: slightly off,
    # and made through the same stereo rig (``registration_through_stereo``).
    T_seen = registration_through_stereo(rig, errors)
    robot = dataclasses.replace(robot, T_left_base_g1=T_seen @ robot.T_left_base_g1 @ errors.T_err_base["g1"],
                                T_left_base_g2=T_seen @ robot.T_left_base_g2 @ errors.T_err_base["g2"])
    n = scenario.wound.sutures
    state = initial_world(scene, n, initial_gap_m=scene.wound.slit_width_m,
                          thread_seed=int(r_scene.integers(2**31 - 1)))
    world = SimWorld(dvrk, state, rig, r_phys, errors)
    return Sim(dvrk, robot, world, SimCamera(world, r_noise), r_perc, errors, perceived_rig(rig, errors),
               scenario.needle.radius_m)


class SimTrial:
    """A headless trial: the controller, the simulator and the scripted surgeon."""

    def __init__(self, scenario: Scenario, config: TrialConfig, seed: int,
                 perception: Perception | PerceptionFactory, *,
                 corrections: dict | None, params: SubtaskParams = SubtaskParams(),
                 arm_errors: dict | None = None, operator: str = "auto") -> None:
        """``perception``: a perception, or a factory given the rig perception believes in and
        the nominal needle radius (with the scenario's stereo and radius errors, those
        differ from the simulator's: pass a factory to have them applied)."""
        self.scenario, self.config, self.seed, self.operator = scenario, config, seed, operator
        self.sim = build_sim(scenario, seed, corrections=corrections, arm_errors=arm_errors)
        if not hasattr(perception, "needle"):
            perception = perception(self.sim.perceived_rig, self.sim.nominal_radius_m)
        self.perception = perception
        self.controller = Controller(
            self.sim.robot, self.sim.camera, ModelledPerception(perception, self.sim.robot.driver), self.sim.world,
            n_sutures=scenario.wound.sutures, rng=self.sim.perception_rng, config=config.controller,
            params=params, trial={"config": config.name, "seed": seed},
            workspace=trial_workspace(), needle_radius_m=self.sim.nominal_radius_m, rig=self.sim.perceived_rig,
        )
        self.supervisor = Supervisor(config.corrections)

    @property
    def events(self) -> list[Event]:
        return self.controller.events

    @property
    def finished(self) -> bool:
        return self.controller.finished

    @property
    def state(self) -> m.MachineState:
        return self.controller.state

    def needs_correction(self) -> bool:
        """Where the scripted surgeon intervenes (a correction while it has one left, else the
        trial ends there): a failure, a stitch left open, an estimate still doubtful after its
        re-measures."""
        c = self.controller
        return (c.state.phase is Phase.FAILED or c.open_stitch
                or (c.state.phase is Phase.REVIEW and c.reviews > REVIEW_REMEASURES))

    def step(self) -> list[Event]:
        """One unit of work: the surgeon's approval or review decision, the supervisor's
        correction, or the controller's next step."""
        c = self.controller
        if c.finished:
            return []
        if c.state.phase is Phase.AWAITING_APPROVAL and c.state.suture_hash:
            return c.submit(m.Approve(c.state.suture_hash, self.operator, c.state.suture))
        if c.state.phase is Phase.FAILED:
            return self._after_failure()
        if c.state.phase is Phase.REVIEW:
            return self._review()
        if c.open_stitch:
            # The stitch formed but does not close the gap: the paper's T error (the thread
            # "improperly cinched over the wound"), re-tensioned by hand (with two corrections
            # the paper closes every gap).
            return self._intervene("T", "stitch re-tensioned to close the gap", "done")
        return c.step()

    def run_to_end(self, max_steps: int = 1000) -> list[Event]:
        """Step until the trial ends; returns all events."""
        for _ in range(max_steps):
            if self.finished:
                break
            self.step()
        return list(self.events)

    def fork(self, config: TrialConfig) -> "SimTrial":
        """An independent copy of this trial that goes on under ``config`` (perception shared).

        The fork's events are exactly those of a trial started under ``config`` (its
        ``trial_start`` names ``config``)."""
        if config.controller != self.config.controller:
            raise ValueError(f"cannot fork {self.config.name} into {config.name}: not the same method")
        # A perception that belongs to its trial (a test double reading the simulator sets
        # ``copy_with_run``) is copied with it; the real one only looks at images: shared.
        shared = not getattr(self.perception, "copy_with_run", False)
        new = copy.deepcopy(self, memo={id(self.perception): self.perception} if shared else {})
        new.config = config
        new.supervisor.k = config.corrections
        new.controller._trial["config"] = config.name
        new.controller.events[:] = [dataclasses.replace(e, data={**e.data, "config": config.name})
                                    if e.kind == "trial_start" else e for e in new.controller.events]
        return new

    def _after_failure(self) -> list[Event]:
        last = next(e for e in reversed(self.events) if e.kind == "failure")
        kind, detail = last.data["error_type"], last.data["detail"]
        if not self.supervisor.may_correct():
            return self.controller.end(f"unrecoverable {kind} failure: {detail}")
        return self._correct(kind, f"corrected: {detail}", "done")

    def _review(self) -> list[Event]:
        """A doubtful estimate: measure again up to ``REVIEW_REMEASURES`` times, then take over."""
        c = self.controller
        if c.reviews <= REVIEW_REMEASURES:
            return c.submit(m.Remeasure(self.operator))
        return self._intervene("", "needle re-seated after a doubtful estimate", "retry")

    def _intervene(self, error_type: str, note: str, choice: m.HandBackChoice) -> list[Event]:
        """The scripted supervisor takes over: it corrects while it has a correction left, else
        it ends the trial at this take-over (an intervention either way)."""
        if self.supervisor.may_correct():
            return self._correct(error_type, note, choice)
        c = self.controller
        return c.submit(m.TakeOver("supervisor")) + c.submit(
            m.HandBack("supervisor", error_type, f"no correction left ({note}): the trial ends", "end"))

    def _correct(self, error_type: str, note: str, choice: m.HandBackChoice) -> list[Event]:
        """The scripted supervisor's correction: hold, correct by hand, hand back."""
        c = self.controller
        out = c.submit(m.TakeOver("supervisor"))
        self.supervisor.used += 1
        c.robot.driver.sleep(CORRECTION_S)
        return out + c.submit(m.HandBack("supervisor", error_type, note, choice))
