"""The augmented-dexterity controller: the state machine driving the five subtasks through ports.

A :class:`Controller` knows the arms (``core.robot.Bimanual``), a camera
(:class:`~core.control.ports.FrameSource`), perception and a task world
(:mod:`core.control.ports`); it never knows whether they are simulated. Its caller advances it:

* ``step() -> list[Event]``: plan the sutures, or run the current subtask (a fresh needle
  estimate first, except that the insertion carries the pre-insertion estimate along g1's
  measured motion; then the subtask's steps, the world answering each step's event), or close
  the trial. Waiting states (approval, pause, failure, take-over) do nothing: a person, or
  the simulator's scripted supervisor (its trial harness), answers them with commands.
* ``submit(cmd) -> list[Event]``: an operator command (``core.control.machine``);
  ``InvalidCommand`` changes nothing.
* ``request_pause(source)``: thread-safe; holds and pauses both arms at once. A subtask under
  way unwinds at its next motion (the paused arms refuse it, a cut-short wait reports
  STOPPED) or, in perception, before its next measurement; the machine goes to PAUSED and
  ``Resume`` re-runs the interrupted step from its start: every step's moves are absolute
  goals and the world answers a step only after all its moves completed, so nothing is
  half-applied.
* ``status() -> RunStatus``: a frozen snapshot for views.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from core.alignment import AlignmentError
from core.suture_plan import SuturePlan
from core.camera import StereoRig
from core.control import machine as m
from core.control import subtasks as st
from core.control.subtasks import ThreadMode
from core.control.machine import Command, MachineState, Phase
from core.control.presentation import PresentParams, Presentation, arc_points, present_target
from core.control.ports import EstimateCancelled, FrameSource, Perception, PlanCancelled, TaskWorld
from core.control.reach import Refusal, predict, refusal_type
from core.control.workspace import Reach, Workspace
from core.events import ErrorType, Event, event
from core.geometry import Array, angle_between, invert_T
from core.needle.endpoints import HeldEnd
from core.needle.pose import NeedleNotFound, NeedlePose, NeedleResult, Quality
from core.robot import Bimanual, GoalRejected, MotionOutcome, MotionRejected, OperatingState, RobotError, RobotFault

NeedleConfig = Literal["stitch1", "no-ekf", "stitch2"]


@dataclass(frozen=True)
class ControllerConfig:
    """The method: needle perception, thread management and handover alignment.

    ``estimate_tries``: estimates before a subtask fails for want of a needle;
    ``review_doubtful``: doubt asks the surgeon: an estimate that is weak, or whose 3-sigma tip
    uncertainty exceeds ``grasp_tol_m`` (the jaw captures the wire within about 2 mm), stops
    in REVIEW (re-measure, accept or take over) instead of driving a grasp;
    ``servo_step_m``: straight paths are streamed as waypoints this far apart (a dVRK faults
    on setpoint jumps over 10 mm); ``replan``: before each suture after the first, plan again
    from fresh images (the tissue moves as stitches cinch; a plan made at the start is stale)
    and log what moved; the machine's per-suture hashes make the surgeon approve the new one.
    ``handover_remeasure``: at the handover (with ``align``) g2 aligns the needle, the aligned
    needle is measured again and g1's grasp is planned from that view; a view that puts the
    grasp more than ``grasp_tol_m`` (or ``handover_agree_rad``) from where the alignment should
    have brought it means one of the two views was wrong (at some poses a needle's image fits a
    mirrored circle): g2 aligns again from the new view and it is measured once more, up to
    ``handover_realigns`` times, unless the extraction's estimate carried along g2's motion
    (a third view: it adds that estimate's error, the needle's slip under the extraction's load
    and g2's kinematic error, a few mm; a mirrored circle is off by about a diameter) sides
    within ``handover_prior_tol_m`` with the first view: then the new view is the wrong one.
    ``handover_agree_rad`` (the wires' angle at the grasp) is well inside the jaw's tolerance of
    an oblique wire; two good views of one needle differ by a few degrees.
    ``present``: after an estimate of the needle in g1 that finds none or a doubtful one near
    an image edge, g1 carries it where both cameras see it well and it is measured again
    (:mod:`core.control.presentation`; None: never)."""

    needle_config: NeedleConfig = "stitch2"
    thread: ThreadMode = "stitch2"
    align: bool = True
    estimate_tries: int = 2
    review_doubtful: bool = True
    grasp_tol_m: float = 0.002
    servo_step_m: float = 0.004
    replan: bool = True
    handover_remeasure: bool = True
    handover_agree_rad: float = math.radians(20.0)
    handover_prior_tol_m: float = 0.005
    handover_realigns: int = 2
    present: PresentParams | None = PresentParams()


@dataclass(frozen=True)
class ArmStatus:
    """One arm as the controller reads it: CRTK state, tool pose and position (left camera
    frame, m; None while its feed is stale) and jaw angle (rad)."""

    operating_state: str
    position_left_m: tuple[float, float, float] | None
    jaw_rad: float | None
    T_left_tool: Array | None = None


@dataclass(frozen=True)
class RunStatus:
    """A snapshot for views; plan and needle in the left camera frame."""

    phase: Phase
    suture: int
    n_sutures: int
    plan: SuturePlan | None
    plan_hash: str
    suture_hash: str  # the current suture's own plan hash (what an approval names)
    needle: NeedlePose | None  # the last estimate
    needle_found: bool | None
    pause_source: str
    robot: dict[str, ArmStatus]
    world: Any  # the task world's view (the simulator's grippers, thread, stitches), or None
    left_image: Array | None  # the newest left camera image (uint8 RGB)
    t_s: float
    targets_left: dict[str, tuple[float, float, float]] = dataclasses.field(default_factory=dict)
    # where each arm is going in the step under way (tool position, left camera frame, m)


@dataclass
class _Progress:
    """A subtask under way: its plan, the next step to run, when it started."""

    sub: st.SubtaskPlan
    next_step: int = 0
    t0_s: float = 0.0
    realigns: int = 0  # handover: alignments made again after a view disagreed


class _Interrupted(Exception):
    """A motion was cut short (a hold): the robot holds, the subtask unwinds."""


class _Refused(Exception):
    """The robot refused a goal itself (``GoalRejected``: outside its workspace...)."""

    def __init__(self, step: str, why: str) -> None:
        super().__init__(why)
        self.step, self.why = step, why


class _Present(Exception):
    """g1 should first present the needle to the cameras (the events of an estimate made
    before, if any, kept for the log)."""

    def __init__(self, target: Presentation, why: str, events: list[Event]) -> None:
        super().__init__(why)
        self.target, self.why, self.events = target, why, events


# Where the needle is in g1's jaw when it is measured: a presentation can move it.
_IN_G1 = (Phase.PRE_INSERTION, Phase.INSERTION)
# The end each subtask's grasp takes (``core.control.subtasks``): g2 grasps 2 mm from the
# tip at the extraction (``plan_extraction``), g1 2 mm below the swage end at the handover
# (``plan_handover_grasp``).
_GRASPED_END: dict[Phase, Literal["tip", "swage"]] = {Phase.EXTRACTION: "tip", Phase.HANDOVER: "swage"}


class _Unplannable(Exception):
    """The subtask planned from a fresh estimate lies beyond the arms' reach (the estimate's
    events kept for the log)."""

    def __init__(self, why: str, events: list[Event]) -> None:
        super().__init__(why)
        self.why, self.events = why, events


def _released(ins: st.SubtaskPlan, est: NeedlePose, T_left_g1: Array) -> NeedlePose:
    """The insertion's estimate (``est``, with g1 at ``T_left_g1``) carried to where g1 lets
    go of the needle in the tissue (the end of the insertion's last push)."""
    T_end = next(s.moves[0].T_left_tool for s in ins.steps if s.event == "insert_end")
    return st.carried_estimate(est, T_left_g1, T_end)


def tip_sigma_m(est: NeedlePose) -> float:
    """1-sigma of the tip along its least certain direction (m), from the 13-D covariance
    (state ``[c, l, r, n, radius]``: the tip is ``l``)."""
    cov = np.asarray(est.covariance, dtype=float)[3:6, 3:6]
    return float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (cov + cov.T)).max(), 0.0)))


class Controller:
    """One suturing run over ``n_sutures`` planned sutures, driven through its ports.

    ``rng`` seeds perception (RANSAC, restarts), so a run is reproducible from its seeds;
    ``trial`` is copied into the ``trial_start`` event (e.g. the method's name and seed); a
    ``continued`` run goes on with an interrupted trial from ``start_suture`` (its earlier
    sutures done, the needle in g1) and logs ``trial_continue`` instead of a second
    ``trial_start``: the trial counts once, and its metrics see where the crash was.
    """

    def __init__(
        self,
        robot: Bimanual,
        camera: FrameSource,
        perception: Perception,
        world: TaskWorld,
        *,
        n_sutures: int,
        rng: np.random.Generator,
        config: ControllerConfig = ControllerConfig(),
        params: st.SubtaskParams = st.SubtaskParams(),
        trial: dict[str, Any] | None = None,
        start_suture: int = 1,
        continued: bool = False,
        workspace: Workspace | None = None,
        needle_radius_m: float = 0.012,
        rig: StereoRig | None = None,
    ) -> None:
        self.robot, self.camera, self.perception, self.world = robot, camera, perception, world
        self.config, self.params = config, params
        self._rng = rng
        if not 1 <= start_suture <= n_sutures:
            raise ValueError(f"start_suture must be 1..{n_sutures}, got {start_suture}")
        self._trial = dict(trial or {})
        self._continued = continued
        # a continued trial starts its next suture with the needle in g1, as after a skip
        first = m.first_phase(1) if start_suture == 1 else Phase.PRE_INSERTION
        self.state = MachineState(n_sutures=n_sutures, suture=start_suture, resume_phase=first)
        self.plan: SuturePlan | None = None
        self.needle_est: NeedlePose | None = None
        self.needle_found: bool | None = None
        self.events: list[Event] = []
        self.open_stitch = False  # an extraction left its stitch open: a person may re-tension it
        self.reviews = 0  # reviews of the current subtask's estimate so far
        self._accepted: tuple[Phase, NeedlePose] | None = None  # an estimate the surgeon accepted
        self._progress: _Progress | None = None
        self._carried: tuple[NeedlePose, Array] | None = None  # pre-insertion estimate, g1 then
        # the insertion's estimate carried to where g1 let go of the needle in the tissue (suture,
        # estimate): planned, then kept once the insertion succeeded, until the extraction
        self._in_tissue_planned: tuple[int, NeedlePose] | None = None
        self._in_tissue: tuple[int, NeedlePose] | None = None
        # the extraction's estimate and g2's measured pose as g2 closed on the needle in the
        # tissue: carried along g2's motion it predicts the needle at the handover, a view of
        # its own (kept until the handover is done or a person takes over)
        self._in_g2: tuple[NeedlePose, Array] | None = None
        # the arm whose own grasp holds the needle and the end it took (``_GRASPED_END``): a
        # cue for the next estimates besides the thread (None: not known, e.g. at the start
        # or after a person took over)
        self._held: tuple[str, Literal["tip", "swage"]] | None = None
        # the estimate g1's handover grasp was planned from and g1's pose once it held the
        # needle: carried along g1, a second view for the pre-insertion's estimate
        self._handed: tuple[NeedlePose, Array] | None = None
        self._pause_request: str | None = None
        self._pauses = 0  # pause requests so far (a resume tells old ones from new ones)
        self.hold_problem = ""  # why the last pause could not be confirmed by an arm ('' = it was)
        self._g2_home_left = self._tool_left("g2")
        self._suture_t0: float | None = None
        self._ended = False
        self.workspace = workspace  # the arms' reach, checked at planning (None: not known)
        self.needle_radius_m = needle_radius_m  # the needle's nominal radius (its spec), for the plan check
        self.refused: dict[int, Refusal] = {}  # sutures the plan check refused
        self._rig = rig  # the stereo rig as calibrated (None: the camera's own)
        self._presented: dict[tuple[int, Phase], int] = {}  # presentations so far, per subtask

    @property
    def rig(self) -> StereoRig:
        """The stereo rig as calibrated (what the controller predicts views with)."""
        return self._rig if self._rig is not None else self.camera.rig

    @property
    def reach(self) -> Reach | None:
        """The arms' reach through the registrations the controller was given (None: unknown)."""
        if self.workspace is None:
            return None
        return Reach({n: self.robot.T_left_base(n) for n in ("g1", "g2")}, self.workspace)

    @property
    def t_s(self) -> float:
        return self.robot.driver.now_s()

    @property
    def finished(self) -> bool:
        return self._ended

    @property
    def pause_pending(self) -> str | None:
        """The source of a hold requested but not yet reached by the machine (the arms hold)."""
        return self._pause_request

    # ----------------------------------------------------------------- commands
    def request_pause(self, source: str) -> None:
        """Hold both arms now and refuse further motion until resumed (any thread).

        Both arms are held first, then paused (a paused arm refuses motion until resumed);
        a pause an arm cannot confirm (its feed is stale, it refuses) is remembered in
        ``hold_problem`` and the machine still goes to PAUSED; a hold that cannot be sent
        raises (after the other arm was held)."""
        self._pause_request = source or "console"
        self._pauses += 1
        self.robot.hold()
        problems = []
        for arm in (self.robot.g1, self.robot.g2):
            try:
                arm.state_command("pause")
            except RobotError as exc:
                problems.append(f"{arm.name}: {exc}")
        self.hold_problem = "; ".join(problems)

    def submit(self, cmd: Command) -> list[Event]:
        """Apply an operator command; ``InvalidCommand`` leaves everything unchanged."""
        prev, pauses = self.state, self._pauses
        new, evs = m.apply(self.state, cmd, self.t_s)
        if isinstance(cmd, m.Pause):
            self.request_pause(cmd.source)
        self.state = new
        if isinstance(cmd, (m.Pause, m.TakeOver, m.Abort)):
            # the machine now holds by itself: a hold requested just before is served
            # (the console holds at once before it queues a take-over or an abort)
            self._pause_request = None
        if isinstance(cmd, (m.Resume, m.Approve)) and new.phase in m.ACTIVE:
            if self._pauses == pauses:
                self._pause_request = None  # asked for while the machine held: served by that hold
            self._resume_arms()
            if self._pauses != pauses:  # a pause came while resuming: it holds, whatever came first
                self.request_pause(self._pause_request or "console")
        if isinstance(cmd, m.Accept):
            assert self.needle_est is not None and prev.review_phase is not None
            self._accepted = (prev.review_phase, self.needle_est)
        if isinstance(cmd, m.TakeOver):
            self._progress = None  # the person changes the world: the subtask starts afresh
            self._carried = None
            self._in_tissue = None
            self._in_g2 = None
            self._held = None  # the person may have re-seated the needle
            self._handed = None
            self._accepted = None
            self._presented.clear()  # the person may have re-seated the needle: its view is new
            self.open_stitch = False
            self.reviews = 0
            self._resume_arms()  # the person drives the arms (teleoperation)
            assert new.failed_phase is not None
            self.world.take_over(new.failed_phase, new.suture)
        if isinstance(cmd, m.HandBack):
            self._progress = None
            evs = self._after_handback(prev, cmd, evs)
        return self._emit(evs)

    def end(self, reason: str) -> list[Event]:
        """End the run early (an unrecoverable failure, no plan): the machine aborts."""
        s, evs = m.end(self.state, self.t_s, reason)
        self.state = s
        return self._emit(evs) + self._end_trial()

    def step(self) -> list[Event]:
        """Do the next unit of work; returns the events it produced (maybe none)."""
        if self._ended:
            return []
        out: list[Event] = []
        if not self.events:  # a continued trial marks where its new run begins (the metrics close there)
            out += self._emit([event(self.t_s, "trial_continue" if self._continued else "trial_start",
                                     **self._trial, n_sutures=self.state.n_sutures,
                                     **({"suture": self.state.suture} if self._continued else {}))])
        if self._pause_request is not None and not self.state.terminal and self.state.phase is not Phase.PAUSED:
            return out + self._pause_now()
        phase = self.state.phase
        if phase is Phase.IDLE:
            s, evs = m.start(self.state, self.t_s)
            self.state = s
            return out + self._emit(evs)
        if phase is Phase.PLANNING:
            return out + self._do_planning()
        if phase in m.ACTIVE:
            return out + self._do_subtask()
        if phase in m.TERMINAL:
            return out + self._end_trial()
        return out  # AWAITING_APPROVAL, PAUSED, FAILED, TAKEN_OVER: waiting for a person

    def arm_states(self) -> dict[str, str]:
        """Each arm's CRTK operating state read now (cheap, any thread: a view right after a
        hold shows the arms' own report, not the last snapshot's)."""
        return {name: self.robot.arm(name).operating_state().value for name in ("g1", "g2")}

    def status(self) -> RunStatus:
        robot = {}
        for name in ("g1", "g2"):
            psm = self.robot.arm(name)
            try:
                T: Array | None = self._tool_left(name)
                jaw: float | None = float(psm.jaw.measured_js().position[0])
            except RobotError:
                T, jaw = None, None
            p = None if T is None else (float(T[0, 3]), float(T[1, 3]), float(T[2, 3]))
            robot[name] = ArmStatus(psm.operating_state().value, p, jaw, T)
        latest = self.camera.latest()
        return RunStatus(
            phase=self.state.phase, suture=self.state.suture, n_sutures=self.state.n_sutures,
            plan=self.plan, plan_hash=self.state.plan_hash, suture_hash=self.state.suture_hash,
            needle=self.needle_est,
            needle_found=self.needle_found, pause_source=self.state.pause_source or (self._pause_request or ""),
            robot=robot, world=self.world.view(), left_image=None if latest is None else latest.left,
            t_s=self.t_s, targets_left=self._targets(),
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

    def _tools(self) -> dict[str, Array]:
        return {"g1": self._tool_left("g1"), "g2": self._tool_left("g2"), "g2_home": self._g2_home_left}

    # ----------------------------------------------------------------- perception
    def _do_planning(self) -> list[Event]:
        frame = self.camera.grab(1)[0]
        old, i = self.plan, self.state.suture
        try:
            plan = self.perception.plan(frame, self.state.n_sutures, self._rng,
                                        cancelled=lambda: self._pause_request is not None)
        except PlanCancelled:  # a hold while planning: PAUSED now, planned again on resume
            return self._pause_now()
        except AlignmentError as exc:
            if old is None:
                return self.end(f"no suture plan: {exc}")
            plan, kept = old, f"kept the previous plan: {exc}"  # a re-plan may fail (thread in view)
        else:
            kept = ""
        out: list[Event] = []
        if old is not None:
            moved = [1000.0 * float(np.linalg.norm(plan.insertion[j] - old.insertion[j])) for j in range(i - 1, plan.n)]
            out += self._emit([event(self.t_s, "replan", suture=i, kept=kept,
                                     insertion_moved_mm=[round(v, 2) for v in moved],
                                     max_moved_mm=round(max(moved, default=0.0), 2),
                                     suture_hash_before=old.suture_hash(i), suture_hash=plan.suture_hash(i))])
        self.plan = plan
        reach = self.reach
        if reach is not None:
            # a dry run of the subtasks still to come, as the arms will be asked to make them
            radius = self.needle_est.radius_m if self.needle_est is not None else self.needle_radius_m
            preds = [predict(plan, k, reach, radius, self._tools(), self.params) for k in range(i, plan.n + 1)]
            self.refused = {pr.suture: pr.refusal for pr in preds if pr.refusal is not None}
            regrasps = {str(pr.suture): pr.regrasps for pr in preds if pr.refusal is None and pr.regrasps}
            if self.refused or regrasps:
                out += self._emit([event(self.t_s, "plan_check", refused=[
                    {"suture": r.suture, "subtask": r.phase.value, "error_type": r.error_type, "reason": r.reason}
                    for r in self.refused.values()], regrasps=regrasps)])
        hashes = tuple(plan.suture_hash(j) for j in range(1, plan.n + 1))
        s, evs = m.plan_ready(self.state, plan.plan_hash, hashes, self.t_s)
        self.state = s
        return out + self._emit(evs)

    def _estimate(self, subtask: str) -> tuple[NeedleResult, list[Event]]:
        """A needle estimate (measured again if none is found, up to ``estimate_tries``);
        raises ``EstimateCancelled`` if a hold is requested meanwhile."""
        cfg = self.config
        evs = []
        result: NeedleResult = NeedleNotFound("not measured")
        for _ in range(cfg.estimate_tries):
            frames = self.camera.grab(self.perception.n_frames(cfg.needle_config))
            held, held_by = self._held_cue(subtask)
            reading = self.perception.needle(frames, cfg.needle_config, self._rng,
                                             cancelled=lambda: self._pause_request is not None, held=held,
                                             more=self.camera.grab)
            result = reading.result
            evs.append(event(self.t_s, "needle_estimate", config=cfg.needle_config,
                             subtask=subtask, suture=self.state.suture, success=result.found,
                             n_measurements=reading.n_frames, compute_s=reading.compute_s,
                             held=held_by,
                             quality=result.quality.value if result.found else "",
                             confidence=float(result.confidence) if result.found else 0.0,
                             truth=self.world.estimate_truth(result)))
            self.needle_found = result.found
            if result.found:
                self.needle_est = result
                break
        return result, evs

    def _held_cue(self, subtask: str) -> tuple[HeldEnd | None, str]:
        """Where one end of the needle is known to be, from the robot's own actions, and what
        holds it (for the log): a jaw's own grasp (``_held``), or at the extraction the tissue,
        where the insertion left the needle (its estimate carried to g1's release: the tip
        came out there). None when neither is known."""
        if self._held is not None:
            arm, end = self._held
            return HeldEnd(self._tool_left(arm)[:3, 3], end), f"{arm} {end}"
        left = self._in_tissue
        if subtask == Phase.EXTRACTION.value and left is not None and left[0] == self.state.suture:
            return HeldEnd(left[1].tip, "tip"), "tissue tip"
        return None, ""

    def doubt(self, est: NeedlePose) -> str:
        """Why an estimate should not drive a grasp unasked ('' when it may)."""
        tip_3sigma = 3.0 * tip_sigma_m(est)
        if est.quality is Quality.WEAK:
            return f"weak estimate ({est.note or 'low confidence'})"
        if tip_3sigma > self.config.grasp_tol_m:
            return (f"tip uncertainty {1000 * tip_3sigma:.1f} mm (3 sigma) exceeds the grasp tolerance "
                    f"{1000 * self.config.grasp_tol_m:.1f} mm")
        return ""

    # ----------------------------------------------------------------- subtasks
    def _new_subtask(self, phase: Phase) -> tuple[st.SubtaskPlan | None, list[Event], str, str]:
        """The subtask's plan, the events of its estimate, and either why it cannot be
        planned (no needle) or why its estimate needs the surgeon's review ('' for neither)."""
        i, plan, p, cfg = self.state.suture, self.plan, self.params, self.config
        assert plan is not None
        if phase is Phase.THREAD_SWEEP:
            return st.plan_thread_sweep(plan, i, self._tools(), p, cfg.thread), [], "", ""
        carried, self._carried = self._carried, None
        if phase is Phase.INSERTION and carried is not None:
            # The needle has not left g1's jaw since the pre-insertion estimate: that estimate
            # carried along g1's measured motion is used. Measured in simulation, a fresh one
            # with the tip at the wall is worse (the thread of the last stitch runs past the
            # tip and swaps tip and swage; the wire against the tissue biases the depth).
            est0, T_then = carried
            est = st.carried_estimate(est0, T_then, self._tool_left("g1"))
            self.needle_est = est
            sub = st.plan_insertion(plan, i, est, self._tools(), p)
            self._in_tissue_planned = (i, _released(sub, est, self._tool_left("g1")))
            return sub, [], "", ""
        accepted, self._accepted = self._accepted, None
        fresh = not (accepted is not None and accepted[0] is phase)
        if not fresh:
            est, evs = accepted[1], []
        else:
            est, evs = self._estimate(phase.value)
            left = self._in_tissue
            if not est.found and phase is Phase.EXTRACTION and left is not None and left[0] == i \
                    and self.config.review_doubtful:
                # Not seen (most of the needle is in the tissue, the tip small in the image):
                # it has not moved since g1 let go of it there, so the insertion's estimate
                # carried to the release is where it is. Weak: the surgeon confirms it first.
                est = dataclasses.replace(left[1], quality=Quality.WEAK,
                                          note=f"not seen at the extraction ({est.reason}): where the insertion "
                                               "left it")
                self.needle_est = est
            why = (self.doubt(est) if self.config.review_doubtful else "") if est.found else ""
            if phase in _IN_G1 and (not est.found or why):
                self._check_view(phase, evs, why or f"no needle estimate ({est.reason})", est if est.found else None)
            if not est.found:
                return None, evs, f"no needle estimate ({est.reason})", ""
            if why:
                return None, evs, "", why
        self.reviews = 0
        tools = self._tools()
        if phase is Phase.PRE_INSERTION:
            handed, self._handed = self._handed, None
            if handed is not None and fresh:
                est = self._against_handover(est, st.carried_estimate(*handed, tools["g1"]), evs)
            sub = st.plan_pre_insertion(plan, i, est, tools, p)
            self._carried = (est, tools["g1"])
        elif phase is Phase.INSERTION:
            # Not carried from the pre-insertion (a person moved the needle): align it again
            # first, then insert with the estimate carried along the planned alignment.
            align = st.plan_pre_insertion(plan, i, est, tools, p)
            T_g1 = align.steps[0].moves[0].T_left_tool
            assert T_g1 is not None
            est_aligned = st.carried_estimate(est, tools["g1"], T_g1)
            ins = st.plan_insertion(plan, i, est_aligned, {**tools, "g1": T_g1}, p)
            sub = dataclasses.replace(ins, steps=align.steps + ins.steps)
            self._in_tissue_planned = (i, _released(ins, est_aligned, T_g1))
        elif phase is Phase.EXTRACTION:
            try:
                sub = st.plan_extraction(plan, i, est, tools, p, reach=self.reach)
            except st.Unreachable as exc:
                raise _Unplannable(str(exc), evs) from exc
        else:
            remeasure = cfg.align and cfg.handover_remeasure
            prior = None if self._in_g2 is None else st.carried_estimate(*self._in_g2, tools["g2"])
            from_prior = remeasure and prior is not None and not self._near(est, prior, cfg.handover_prior_tol_m)
            if from_prior:
                # A single view can fit a mirrored circle; aligned about it, g2 swings the real
                # needle elsewhere (dev setup: into the pad, then seen nowhere). The extraction's
                # estimate carried along g2 is a second view: g2 aligns from it, and the aligned
                # needle's re-measure checks that alignment (the carried estimate is then no
                # third view: ``info['aligned_from_prior']``).
                gap_m, angle = st.handover_disagreement(est, prior, p)
                evs.append(event(self.t_s, "handover_check", suture=i, realigns=0, gap_mm=round(1000 * gap_m, 2),
                                 angle_deg=round(math.degrees(angle), 1),
                                 decision="the first view disagrees with the extraction's estimate carried along "
                                          "g2: g2 aligns from that estimate"))
                est = prior
                self.needle_est = prior
            sub = st.plan_handover(plan, i, est, tools, p, align=cfg.align, remeasure=remeasure)
            sub = dataclasses.replace(sub, info={**sub.info, "aligned_from_prior": from_prior})
        return sub, evs, "", ""

    def _against_handover(self, est: NeedlePose, handed: NeedlePose, evs: list[Event]) -> NeedlePose:
        """The pre-insertion estimate checked against the handover's estimate carried along g1
        (two views agreed on it, or the carried extraction estimate did): a view whose circle
        lies more than ``handover_prior_tol_m`` or ``handover_agree_rad`` from it is a mirrored
        circle (dev trials: centre 8-11 mm, normal 107-119 deg off, marked good), and the carried
        estimate is used instead (a ``handover_check`` event with ``subtask``)."""
        cfg = self.config
        gap = float(np.linalg.norm(est.center - handed.center))
        # the normals signed by each estimate's labels: tip and swage swapped also disagree
        angle = angle_between(est.normal, handed.normal)
        if gap <= cfg.handover_prior_tol_m and angle <= cfg.handover_agree_rad:
            return est
        evs.append(event(self.t_s, "handover_check", suture=self.state.suture, subtask=Phase.PRE_INSERTION.value,
                         gap_mm=round(1000 * gap, 2), angle_deg=round(math.degrees(angle), 1),
                         decision="the pre-insertion view disagrees with the handover's estimate carried along g1: "
                                  "that estimate is used"))
        self.needle_est = handed
        return handed

    def _near(self, a: NeedlePose, b: NeedlePose | None, tol_m: float) -> bool:
        """Two estimates put g1's handover grasp within ``tol_m`` and ``handover_agree_rad``."""
        if b is None:
            return False
        gap, ang = st.handover_disagreement(a, b, self.params)
        return gap <= tol_m and ang <= self.config.handover_agree_rad

    def _check_view(self, phase: Phase, evs: list[Event], reason: str, est: NeedlePose | None = None) -> None:
        """Raise ``_Present`` if g1 should present the needle and measure it again
        (``core.control.presentation``) after an estimate that found none (``reason`` says why;
        the model: the needle's 2 r ball about g1's jaw) or a doubtful one ``est`` (its own
        arc), when that model is short of the wanted margin, twice as central per presentation
        made. At most ``tries`` presentations per subtask."""
        p, reach, plan = self.config.present, self.reach, self.plan
        if p is None or reach is None or plan is None:
            return
        k = self._presented.get((self.state.suture, phase), 0)
        if k >= p.tries:
            return
        T_g1 = self._tool_left("g1")
        model = arc_points(est) if est is not None else T_g1[None, :3, 3]
        want = p.margin_px * 2.0 ** k
        target = present_target(self.rig, plan, self.state.suture, T_g1, model, reach, p, want,
                                T_left_other=self._tool_left("g2"),
                                reach_m=0.0 if est is not None else 2.0 * self.needle_radius_m)
        if target is None:
            return
        why = f"{reason}; the {'estimate' if est is not None else 'needle reach'} " \
            f"{target.margin_before_px:.0f} px from an image edge"
        raise _Present(target, why, evs)

    def _present(self, phase: Phase, pr: _Present) -> list[Event]:
        """g1 carries the needle to the presentation pose (one streamed, reach-checked step);
        the next tick measures it there."""
        key = (self.state.suture, phase)
        self._presented[key] = self._presented.get(key, 0) + 1
        stp = st.Step("present the needle to the cameras", (st.Move("g1", pr.target.T_left_tool, path=True),))
        t = pr.target
        out = self._emit([event(self.t_s, "present", subtask=phase.value, suture=self.state.suture,
                                attempt=self._presented[key], reason=pr.why,
                                # (-inf: a point behind a camera; the log keeps finite numbers)
                                margin_before_px=round(max(t.margin_before_px, -1e4), 1),
                                margin_after_px=round(t.margin_after_px, 1), moved_mm=round(1000.0 * t.moved_m, 1),
                                target_left_mm=[round(1000.0 * float(v), 1) for v in t.T_left_tool[:3, 3]])])
        if self._pause_request is not None:
            return out + self._pause_now()
        try:
            self._execute(stp)
        except _Interrupted:
            return out + self._pause_now()
        except _Refused as exc:
            kind = refusal_type(st.SubtaskPlan(phase, self.state.suture, (stp,)), 0)
            return out + self._fail(kind, f"the robot refused {exc.step!r}: {exc.why}", cause="robot_refused")
        except RobotFault as exc:
            self.request_pause(f"fault: {exc}")
            return out + self._pause_now()
        return out

    def _do_subtask(self) -> list[Event]:
        if not m.may_move(self.state):  # the gate: never move without this suture's approval
            raise m.InvalidCommand(f"{self.state.phase.value} without an approval of the current plan")
        if self.open_stitch:
            return self._close_suture(closed=False)
        phase = self.state.phase
        out: list[Event] = []
        if self._suture_t0 is None:
            self._suture_t0 = self.t_s
        if self._progress is None or self._progress.sub.phase is not phase:
            refusal = self.refused.get(self.state.suture)
            if refusal is not None and refusal.phase is phase:  # refused at planning:
                del self.refused[self.state.suture]  # fail before the motion it cannot make
                return out + self._fail(refusal.error_type, f"refused at planning: {refusal.reason}",
                                        cause="unreachable")
            try:
                sub, evs, why_not, doubt = self._new_subtask(phase)
            except EstimateCancelled:
                return self._pause_now()
            except _Present as pr:  # the needle first where both cameras see it well
                out += self._emit(pr.events)
                return out + self._present(phase, pr)
            except _Unplannable as exc:  # planned from this estimate, beyond the arms' reach
                out += self._emit(exc.events)
                return out + self._fail("T", f"cannot be carried out: {exc.why}", cause="unreachable")
            out += self._emit(evs)
            if doubt:
                return out + self._review(doubt)
            if sub is None:
                kind: ErrorType = "M" if phase in (Phase.EXTRACTION, Phase.HANDOVER) else "A"
                return out + self._fail(kind, why_not)
            # the world first: a world that did not take the begin (it stopped answering)
            # leaves no subtask under way, so the next tick plans it afresh
            self.world.begin(phase, self.state.suture, sub)
            self._progress = _Progress(sub, t0_s=self.t_s)
        prog = self._progress
        try:
            while prog.next_step < len(prog.sub.steps):
                if self._pause_request is not None:
                    raise _Interrupted()
                if prog.next_step == prog.sub.info.get("remeasure_at"):
                    out += self._remeasure_handover(prog)
                    continue
                stp = prog.sub.steps[prog.next_step]
                self._execute(stp)
                self.world.after_step(stp)
                prog.next_step += 1
                self._track_grasp(phase, stp)
                if phase is Phase.EXTRACTION and stp.event == "grasp" and self.needle_est is not None:
                    self._in_g2 = (self.needle_est, self._tool_left("g2"))
        except (_Interrupted, EstimateCancelled):
            return out + self._pause_now()
        except _Refused as exc:  # a typed failure that says what was refused and why
            self._progress = None
            return out + self._fail(refusal_type(prog.sub, prog.next_step),
                                    f"the robot refused {exc.step!r}: {exc.why}", cause="robot_refused")
        except RobotFault as exc:
            self.request_pause(f"fault: {exc}")
            return out + self._pause_now()
        return out + self._finish_subtask(prog)

    def _track_grasp(self, phase: Phase, stp: st.Step) -> None:
        """Which end the robot's own grasp holds, after a grasp or a release step."""
        if stp.event == "grasp" and phase in _GRASPED_END:
            self._held = (stp.arm, _GRASPED_END[phase])
        elif stp.event == "release" and self._held is not None and self._held[0] == stp.arm:
            self._held = None

    def _remeasure_handover(self, prog: _Progress) -> list[Event]:
        """The handover's needle measured again where g2 aligned it; the rest of the subtask
        re-planned from that view (``ControllerConfig.handover_remeasure``).

        The estimate the alignment was planned from, carried along g2's measured motion since,
        is where the needle should be. The new view agrees with it: g1's grasp is planned from
        the new view. It disagrees: g2 aligns the needle again from the new view and it is
        measured once more (up to ``handover_realigns`` times; then of the two the one nearer
        the extraction's estimate carried along g2's motion is used, else the newest), unless
        that carried extraction estimate sides with the first view and not the new one: then
        the prediction is used. Not seen once aligned: g2 aligns again from the carried
        extraction estimate if the prediction is not near it (else the prediction is used).
        Where g2 aligned from that carried estimate itself (the first view disagreed with it,
        ``_new_subtask``), it is no third view: a new view that disagrees is aligned again from.
        Raises ``EstimateCancelled`` on a hold (the re-measure runs again on resume)."""
        sub, k, cfg, p = prog.sub, prog.next_step, self.config, self.params
        before = self.needle_est
        assert before is not None and self.plan is not None
        predicted = st.carried_estimate(before, sub.info["T_g2_est"], self._tool_left("g2"))
        est, evs = self._estimate(Phase.HANDOVER.value)
        out = self._emit(evs)
        tools = self._tools()
        i = self.state.suture
        check: dict[str, Any] = {"suture": i, "realigns": prog.realigns}
        # the extraction's estimate carried along g2: a third view, unless g2 aligned from it
        prior = None if self._in_g2 is None or sub.info.get("aligned_from_prior") else \
            st.carried_estimate(*self._in_g2, self._tool_left("g2"))
        left = prog.realigns < cfg.handover_realigns

        tol, prior_tol = cfg.grasp_tol_m, cfg.handover_prior_tol_m
        if not est.found:
            if left and prior is not None and not self._near(predicted, prior, prior_tol):
                # Not seen where the alignment should have put it, and not where the extraction
                # left it either: align from the extraction's estimate carried along g2.
                self.needle_est = prior
                return out + self._realign(prog, prior, check | {
                    "decision": f"not seen once aligned ({est.reason}): g2 aligns again from the extraction's "
                                "estimate carried along g2's motion"})
            use, decision = predicted, f"not seen once aligned ({est.reason}): the alignment's prediction is used"
            self.needle_est = predicted
        else:
            gap_m, angle = st.handover_disagreement(est, predicted, p)
            check |= {"gap_mm": round(1000 * gap_m, 2), "angle_deg": round(math.degrees(angle), 1)}
            use, decision = est, "the views agree: g1's grasp planned from the aligned view"
            if not self._near(est, predicted, tol):
                if self._near(predicted, prior, prior_tol) and not self._near(est, prior, prior_tol):
                    # the extraction's estimate sides with the first view: the new one is wrong
                    use, decision = predicted, ("the views disagree; the extraction's estimate carried along g2 "
                                                "sides with the first: the alignment's prediction is used")
                    self.needle_est = predicted
                elif left:
                    return out + self._realign(prog, est, check | {
                        "decision": "the views disagree: g2 aligns again from the new one"})
                elif self._near(predicted, prior, prior_tol) or (
                        prior is not None and st.handover_disagreement(predicted, prior, p)[0]
                        < st.handover_disagreement(est, prior, p)[0]):
                    use, decision = predicted, "the views still disagree: the one nearer the extraction's estimate is used"
                    self.needle_est = predicted
                else:
                    decision = "the views still disagree: the newest is used"
        grasp = st.plan_handover_grasp(self.plan, i, use, tools, p, align=True)
        info = {key: v for key, v in sub.info.items() if key != "remeasure_at"}
        prog.sub = dataclasses.replace(sub, steps=sub.steps[:k] + grasp.steps, info=info)
        return out + self._emit([event(self.t_s, "handover_check", **check, decision=decision)])

    def _realign(self, prog: _Progress, est: NeedlePose, check: dict[str, Any]) -> list[Event]:
        """The rest of the handover planned again from ``est`` (g2 aligns, then a re-measure)."""
        assert self.plan is not None
        prog.realigns += 1
        sub, k = prog.sub, prog.next_step
        again = st.plan_handover(self.plan, self.state.suture, est, self._tools(), self.params, align=True,
                                 remeasure=True)
        prog.sub = dataclasses.replace(sub, steps=sub.steps[:k] + again.steps,
                                       info={**sub.info, **again.info, "remeasure_at": k + 1,
                                             "aligned_from_prior": False})
        return self._emit([event(self.t_s, "handover_check", **check)])

    def _targets(self) -> dict[str, tuple[float, float, float]]:
        """Where each arm is going in the step under way (left frame, m; none between steps)."""
        prog = self._progress
        if prog is None or prog.next_step >= len(prog.sub.steps):
            return {}
        return {mv.arm: tuple(float(v) for v in mv.T_left_tool[:3, 3])
                for mv in prog.sub.steps[prog.next_step].moves if mv.T_left_tool is not None}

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
                if mv.path:
                    streams.append((mv.arm, self._waypoints(self._tool_left(mv.arm), mv.T_left_tool)))
                else:
                    handles.append(psm.move_cp(invert_T(self.robot.T_left_base(mv.arm)) @ mv.T_left_tool))
            for name, wps in streams:
                self._stream(name, wps)
            for h in handles:
                if not h.wait() and h.outcome() is not MotionOutcome.REACHED:
                    raise _Interrupted()
        except GoalRejected as exc:
            # The arm refused the goal itself (outside its workspace...): a failure of this
            # subtask that says what was refused and why, never a plain pause.
            raise _Refused(stp.name, str(exc)) from exc
        except MotionRejected as exc:
            raise _Interrupted() from exc

    def _waypoints(self, T_from: Array, T_to: Array) -> list[Array]:
        d = float(np.linalg.norm(T_to[:3, 3] - T_from[:3, 3]))
        step_m = self.config.servo_step_m
        k = max(1, int(math.ceil(d / step_m)))
        out = []
        for j in range(1, k + 1):
            T = T_to.copy()
            T[:3, 3] = T_from[:3, 3] + (T_to[:3, 3] - T_from[:3, 3]) * j / k
            out.append(T)
        return out

    def _stream(self, name: str, wps: list[Array]) -> None:
        psm = self.robot.arm(name)
        base = invert_T(self.robot.T_left_base(name))
        half_step = 0.5 * self.config.servo_step_m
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
                return float(np.linalg.norm(p - target)) < half_step

            self.robot.driver.wait_until(near, timeout_s=60.0)
            if psm.operating_state() is not OperatingState.ENABLED:
                raise _Interrupted()

    def _review(self, why: str) -> list[Event]:
        """Hold in REVIEW: the surgeon sees the estimate and re-measures, accepts or takes over."""
        est = self.needle_est
        assert est is not None
        self.robot.hold()
        self.reviews += 1
        ev = event(self.t_s, "review", subtask=self.state.phase.value, suture=self.state.suture, reason=why,
                   quality=est.quality.value, confidence=float(est.confidence),
                   tip_3sigma_mm=3000.0 * tip_sigma_m(est))
        s, evs = m.review(self.state, self.t_s, why)
        self.state = s
        return self._emit([ev, *evs])

    def _finish_subtask(self, prog: _Progress) -> list[Event]:
        phase = self.state.phase
        report = self.world.finish()
        out = self._emit([event(self.t_s, "subtask", name=phase.value, suture=self.state.suture,
                                outcome=report.failure[1] if report.failure else "ok",
                                duration_s=self.t_s - prog.t0_s, measured=dict(report.measured))])
        self._progress = None
        if phase is Phase.INSERTION:
            self._in_tissue = None if report.failure else self._in_tissue_planned
        elif phase is Phase.EXTRACTION:
            self._in_tissue = None
        elif phase is Phase.HANDOVER:
            self._in_g2 = None
            # the estimate g1's grasp was planned from says where the needle was as g1 took it,
            # unless g2 aligned the needle after it with no re-measure
            seen_as_taken = not self.config.align or self.config.handover_remeasure
            self._handed = None if report.failure or self.needle_est is None or not seen_as_taken else (
                self.needle_est, self._tool_left("g1"))
        if report.failure:
            return out + self._fail(*report.failure)
        if phase is Phase.EXTRACTION:
            if report.stitch_closed is False:
                # The stitch formed but leaves the gap open: one tick for a person (or the
                # scripted supervisor) to re-tension it before the suture closes as it is.
                self.open_stitch = True
                return out
            return out + self._close_suture(bool(report.stitch_closed))
        s, evs = m.subtask_done(self.state, self.t_s)
        self.state = s
        return out + self._emit(evs)

    def _close_suture(self, closed: bool) -> list[Event]:
        self.open_stitch = False
        out = self._emit(self._suture_done(self.state.suture, closed))
        s, evs = m.subtask_done(self.state, self.t_s)
        self.state = s
        out += self._emit(evs)
        if self.config.replan and s.phase is Phase.AWAITING_APPROVAL:
            s, ev = m.transition(s, Phase.PLANNING, self.t_s,
                                 f"re-plan before suture {s.suture} from fresh images (the tissue may have moved)")
            self.state = s
            out += self._emit([ev])
        return out

    def _suture_done(self, index: int, closed: bool) -> list[Event]:
        t0 = self._suture_t0 if self._suture_t0 is not None else self.t_s
        self._suture_t0 = None
        return [event(self.t_s, "suture_done", index=index, success=True, closed=closed,
                      duration_s=self.t_s - t0)]

    def _fail(self, kind: ErrorType, detail: str, cause: str = "") -> list[Event]:
        """A typed failure; ``cause`` names a robot refusal ('robot_refused' mid-motion,
        'unreachable' from the plan check) beside the world's own failures ('')."""
        self.robot.hold()
        extra = {"cause": cause} if cause else {}
        evs = [event(self.t_s, "failure", error_type=kind, detail=detail, suture=self.state.suture,
                     subtask=self.state.phase.value, **extra)]
        s, tev = m.fail(self.state, self.t_s, kind, detail)
        self.state = s
        return self._emit(evs + tev)

    def _after_handback(self, prev: MachineState, cmd: m.HandBack, evs: list[Event]) -> list[Event]:
        """The person's correction (in a simulator, applied to its world) and its record."""
        if cmd.choice == "end":
            return evs
        failed = prev.failed_phase
        assert failed is not None
        self.world.correct(failed, prev.suture, cmd.choice)
        if cmd.choice == "done" and failed is Phase.EXTRACTION:
            evs = evs[:1] + self._suture_done(prev.suture, closed=True) + evs[1:]
        elif cmd.choice == "skip":
            self._suture_t0 = None
            evs = evs[:1] + [event(self.t_s, "suture_done", index=prev.suture, success=False, closed=False,
                                   skipped=True, duration_s=0.0)] + evs[1:]
        return evs

    def _end_trial(self) -> list[Event]:
        if self._ended:
            return []
        self._ended = True
        done = sum(1 for e in self.events if e.kind == "suture_done" and e.data["success"])
        reason = "all sutures done" if self.state.phase is Phase.DONE else "ended early"
        if self._continued:
            reason += " (a continued trial: sutures counts this part)"
        return self._emit([event(self.t_s, "trial_end", sutures=done, reason=reason)])
