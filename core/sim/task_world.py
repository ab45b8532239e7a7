"""The simulator behind the controller's ports: the task world and the stereo camera.

:class:`SimWorld` holds the simulated suturing world (``WorldState``) beside the simulated
dVRK and answers the controller's :class:`~core.control.ports.TaskWorld` calls with the task
physics (``core.sim.physics``), always from TRUE poses (the arms' kinematic error included),
never from estimates. :class:`SimCamera` renders that world at the arms' true poses: each
``grab`` renders it once (the scene is static while the arms hold) and hands out fresh sensor
noise per pair.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from dataclasses import dataclass, field

import numpy as np

from core.camera import StereoRig
from core.control import subtasks as st
from core.control.machine import Phase
from core.control.ports import ErrorType, HandBackChoice, SubtaskReport
from core.frames import StereoFrame
from core.geometry import Array, angle_between, make_T
from core.needle.pose import NeedleResult
from core.sim import physics as ph
from core.sim import thread_draw as td
from core.sim.dvrk import SimDVRK
from core.sim.errors import ErrorDraw, shift_image, tissue_shift
from core.sim.scene import Scene
from core.sim.render import CleanPair, add_sensor_noise, render_clean, render_inputs
from core.sim.supervisor import continue_trial, correct
from core.sim.truth import needle_truth
from core.sim.world import JAW_TIP_M
from core.sim.world_state import WorldState, with_grippers

ARMS = ("g1", "g2")


@dataclass(frozen=True)
class WorldView:
    """What the simulated world shows beyond the arms (world frame, metres)."""

    gripper_poses_world: dict[str, Array]  # true T_world_tool
    jaw_rad: dict[str, float]
    needle_points_world: Array  # (64, 3)
    thread_points_world: Array  # (N, 3)
    stitches_world: tuple[Array, ...]
    needle_holder: str


@dataclass
class _Record:
    """What the physics recorded during one subtask (true values)."""

    phase: Phase
    suture: int
    sub: st.SubtaskPlan
    insert_path: list[Array] = field(default_factory=list)
    pivot_world: Array | None = None
    twist_index: int = 1
    grasp: ph.GraspResult | None = None
    insertion: ph.InsertionResult | None = None
    extracted: bool | None = None
    extract_failure: str = ""
    extract_pivot_err: float = 0.0
    pull_m: float = 0.0
    regrasps: int = 0
    regrasp_miss: str = ""
    cinch_reason: str = ""
    stitch_closed: bool | None = None
    released_in_tissue: bool | None = None


class SimWorld:
    """The simulated task world (implements ``core.control.ports.TaskWorld``)."""

    def __init__(self, sim: SimDVRK, world: WorldState, rig: StereoRig, rng: np.random.Generator,
                 errors: ErrorDraw | None = None) -> None:
        self.sim, self.rig, self._rng = sim, rig, rng
        self.errors = errors
        self.state = world
        self.state = self.synced()
        self._rec: _Record | None = None
        self.shift_world_m = np.zeros(3)  # the pad's total shift so far (tissue deformation)

    def _slip(self, arm: str, T_world_tool: Array, sigma_rad: float) -> None:
        if sigma_rad > 0.0:
            self.state = ph.slip_in_jaw(self.state, arm, T_world_tool, float(self._rng.normal(0.0, sigma_rad)))

    def _shift_tissue(self) -> None:
        """After a cinch the pad moves (``core.sim.errors.tissue_shift``): relative to the pad,
        the arms and the camera move the other way; later sites are elsewhere in the images."""
        if self.errors is None:
            return
        d = tissue_shift(self.errors, self._rng)
        if not np.any(d):
            return
        self.sim.move_world(d)
        self.rig = dataclasses.replace(self.rig, T_world_left=make_T(np.eye(3), -d) @ self.rig.T_world_left)
        self.shift_world_m = self.shift_world_m + d
        self.state = self.synced()

    # -- the truth ---------------------------------------------------------------------------
    def true_tools(self) -> tuple[dict[str, Array], dict[str, float]]:
        return ({n: self.sim.true_T_world_tool(n) for n in ARMS}, {n: self.sim.jaw_angle(n) for n in ARMS})

    def synced(self) -> WorldState:
        """The world with the grippers (and a held needle) where they truly are now."""
        T, J = self.true_tools()
        return with_grippers(self.state, T, J)

    # -- TaskWorld ---------------------------------------------------------------------------
    def begin(self, phase: Phase, suture: int, sub: st.SubtaskPlan) -> None:
        self._rec = _Record(phase, suture, sub)
        if self.state.draw is not None:  # a cinch left unfinished was finished by a person
            self.state = dataclasses.replace(self.state, draw=None)

    def after_step(self, step: st.Step) -> None:
        rec = self._rec
        assert rec is not None, "after_step before begin"
        self.state = self.synced()
        T, _ = self.true_tools()
        ev, arm = step.event, step.arm
        if ev == "grasp":
            free = self.state.holder not in ("g1", "g2", "tissue")
            self.state, rec.grasp = ph.close_jaw(self.state, arm, T[arm])
            if rec.grasp.caught and free and self.errors is not None:
                self._slip(arm, T[arm], self.errors.slip_grasp_rad)
            if rec.phase is Phase.EXTRACTION and rec.grasp.caught:
                self.state = ph.catch_thread_on_grasp(self.state, arm)
                # The twist-out pivot rides with g2 from here: where it truly is.
                pivot = (T[arm] @ rec.sub.info["pivot_tool"])[:3]
                rec.extract_pivot_err = float(np.linalg.norm(
                    np.cross(pivot - self.state.needle.center, self.state.needle.normal)))
        elif ev == "release":
            before = self.state.holder
            self.state = ph.open_jaw(self.state, arm, T[arm])
            other = self.state.holder
            if before == arm and other in ARMS and other != arm and self.errors is not None:
                self._slip(other, T[other], self.errors.slip_grasp_rad)  # seated in the other jaw
            if rec.phase is Phase.INSERTION:
                rec.released_in_tissue = self.state.holder == "tissue"
                if rec.released_in_tissue:
                    self.state = ph.thread_falls(self.state, self._rng)
        elif ev == "insert_start":
            if self.errors is not None:  # the tissue's load on the tip turns the needle in the jaw
                self._slip("g1", T["g1"], self.errors.slip_load_rad)
            rec.insert_path = [T["g1"]]
        elif rec.phase is Phase.INSERTION and rec.insert_path and rec.insertion is None:
            rec.insert_path.append(T["g1"])
            if step.name == st.TRANSLATE_STEP:
                # The commanded twist pivot rides with the tool from here: where it truly is.
                rec.pivot_world = (T["g1"] @ rec.sub.info["pivot_tool"])[:3]
                rec.twist_index = len(rec.insert_path) - 1
            if ev == "insert_end":
                self.state, rec.insertion = ph.insert(self.state, rec.suture, rec.insert_path,
                                                      rec.pivot_world, twist_index=rec.twist_index)
        elif ev in ("sweep", "sweep_hold"):
            tip_z = T[arm][2, 3] + JAW_TIP_M * T[arm][2, 2]  # finger tips, world z
            self.state, _ = ph.sweep_thread(self.state, arm, np.array([tip_z]), hold=ev == "sweep_hold")
        elif ev == "let_go_thread":
            self.state = ph.let_go_thread(self.state, arm)
        elif ev == "extract":
            self.state, rec.extract_failure = ph.extract(self.state, arm, rec.extract_pivot_err)
            if not rec.extract_failure and self.errors is not None:  # the tissue drags as it leaves
                self._slip(arm, T[arm], self.errors.slip_load_rad)
                self.state = self.synced()
            rec.extracted = not rec.extract_failure
            if rec.extracted:
                self.state = td.start_draw(self.state, T[arm][:3, 3])
        if self.state.draw is not None and ev != "extract":
            # the arms moved with the thread out of the tissue: what they drew through
            self.state, why = td.pull(self.state, T)
            rec.cinch_reason = rec.cinch_reason or why
            if ev == "grasp_thread":
                self.state, miss = td.grasp_thread(self.state, arm, T[arm])
                rec.regrasp_miss = rec.regrasp_miss or miss
            elif ev == "release_thread":
                self.state = td.release_thread(self.state, arm)
            elif ev == "cinch":
                self.state, rec.pull_m, rec.regrasps = td.finish_draw(self.state)
                if not rec.cinch_reason:  # (a pull that went wrong on the way forms no stitch)
                    self.state, stitch, why = ph.cinch(self.state, rec.suture, rec.pull_m, rec.sub.pull_m)
                    if why == "short pull" and rec.regrasp_miss:
                        why = f"short pull (a regrasp missed: {rec.regrasp_miss})"
                    rec.cinch_reason = why
                    rec.stitch_closed = None if stitch is None else stitch.closed
                    if stitch is not None:
                        self._shift_tissue()

    def finish(self) -> SubtaskReport:
        rec = self._rec
        assert rec is not None, "finish before begin"
        self._rec = None
        return SubtaskReport(failure=self._failure(rec), measured=self._measured(rec),
                             stitch_closed=rec.stitch_closed if rec.phase is Phase.EXTRACTION else None)

    def take_over(self, phase: Phase, suture: int) -> None:
        return None  # the simulated person needs nothing until the hand-back

    def correct(self, phase: Phase, suture: int, choice: HandBackChoice) -> None:
        T, _ = self.true_tools()
        self.state = correct(self.state, phase, suture, T, self._rng, choice)

    def continue_trial(self, placed: dict[int, bool]) -> None:
        """Rebuild an interrupted trial's world: its placed sutures (index -> closed)."""
        T, _ = self.true_tools()
        self.state = continue_trial(self.state, T, placed)

    def estimate_truth(self, est: NeedleResult) -> dict[str, float]:
        """Errors of an estimate against the simulator (for the bench; never for control)."""
        if not est.found:
            return {}
        # where the needle is now: the arms may have moved it since the last step's event
        t = needle_truth(self.synced().needle, self.rig.T_left_world)
        return {
            "center_err_mm": 1000 * float(np.linalg.norm(est.center - t.center)),
            "tip_err_mm": 1000 * float(np.linalg.norm(est.tip - t.tip)),
            "swage_err_mm": 1000 * float(np.linalg.norm(est.swage - t.swage)),
            # Signed: with the endpoints, the normal's sign says which half circle is the wire.
            "normal_err_deg": math.degrees(angle_between(est.normal, t.normal)),
        }

    def view(self) -> WorldView:
        w = self.synced()
        return WorldView(
            gripper_poses_world={g.name: g.T_world_tool.copy() for g in w.scene.grippers},
            jaw_rad={g.name: float(g.jaw_angle_rad) for g in w.scene.grippers},
            needle_points_world=w.needle.points_world(64),
            thread_points_world=ph.thread_points(w),
            stitches_world=ph.stitch_polylines(w),
            needle_holder=w.holder,
        )

    # -- what happened -----------------------------------------------------------------------
    @staticmethod
    def _measured(rec: _Record) -> dict[str, float]:
        """What the physics measured in the subtask (mm, degrees), for the log."""
        out: dict[str, float] = {}
        if rec.insertion is not None:
            r = rec.insertion
            out |= {"height_err_mm": 1000 * r.height_err_m, "plane_err_deg": math.degrees(r.plane_err_rad),
                    "tilt_err_deg": math.degrees(r.tilt_err_rad), "pivot_err_mm": 1000 * r.pivot_err_m,
                    "entry_z_mm": 1000 * float(r.entry[2]), "exit_z_mm": 1000 * float(r.exit[2])}
        if rec.grasp is not None and math.isfinite(rec.grasp.offset_m):
            out |= {"grasp_offset_mm": 1000 * rec.grasp.offset_m, "grasp_depth_mm": 1000 * rec.grasp.depth_m}
        if rec.phase is Phase.EXTRACTION:
            out |= {"pull_mm": 1000 * rec.pull_m, "twist_pivot_err_mm": 1000 * rec.extract_pivot_err,
                    "regrasps": float(rec.regrasps)}
        return out

    def _failure(self, rec: _Record) -> tuple[ErrorType, str] | None:
        """The paper's error type and a detail, from what the physics measured (never from
        the method); None = ok."""
        if rec.phase is Phase.INSERTION:
            r = rec.insertion
            if r is None or not r.stable:
                cause = "no insertion" if r is None else r.cause
                kind: ErrorType = "A" if (r is not None and r.alignment) else "I"
                return kind, f"insertion: {cause}"
            if not rec.released_in_tissue:
                return "I", "insertion: the needle fell out of the tissue"
        if rec.phase is Phase.EXTRACTION:
            if rec.grasp is None or not rec.grasp.caught:
                return "M", f"extraction grasp missed ({rec.grasp.reason if rec.grasp else 'no grasp'})"
            if self.state.thread.caught_on:
                return "T", f"thread caught on {self.state.thread.caught_on} with the needle"
            if not rec.extracted:
                # The grasp held but the twist-out, planned from the estimate, failed: the
                # paper counts pose-estimate failures at extraction as missed grasps.
                return "M", f"extraction: {rec.extract_failure or 'not done'}"
            if rec.cinch_reason:
                return "T", f"cinch failed: {rec.cinch_reason}"
        if rec.phase is Phase.HANDOVER:
            if self.state.holder == "pad":
                why = rec.grasp.reason if rec.grasp else "no grasp"
                return "M", f"handover grasp missed ({why}); the needle dropped"
            if self.state.holder != "g1":
                return "M", f"handover: the needle is with {self.state.holder}, not g1"
        return None


@dataclass(frozen=True)
class Exposure:
    """What the camera sees at one instant: the rig, the scene with the thread drawn, the
    sutures' count, the right image's offset (px) and the simulated time (s)."""

    rig: StereoRig
    scene: Scene
    n_sutures: int
    right_shift_px: tuple[float, float]
    t_s: float


class SimCamera:
    """The simulated stereo camera (implements ``core.control.ports.FrameSource``).

    ``grab`` may be called from several threads (the controller's worker, the console's live
    view): a lock keeps the noise generator, the sequence numbers and ``latest`` consistent.
    ``grab`` is :meth:`expose` then :meth:`develop`; a process that guards the world with a
    lock of its own (the DDS stand-in) exposes under it and develops outside. The last clean
    render is kept with what it was made from (``render_inputs``): the renderer is
    deterministic, so reusing it gives the same images as rendering again."""

    def __init__(self, world: SimWorld, rng: np.random.Generator) -> None:
        self._world, self._rng = world, rng
        self._latest: StereoFrame | None = None
        self._seq = 0
        self._lock = threading.Lock()
        self._last_render: tuple[object, CleanPair] | None = None

    def __getstate__(self) -> dict:
        # A forked trial (deepcopy) gets a lock of its own, and renders afresh rather than
        # copying two clean images it may never use.
        return {k: (None if k == "_last_render" else v) for k, v in self.__dict__.items() if k != "_lock"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    @property
    def rig(self) -> StereoRig:
        return self._world.rig

    def grab(self, k: int) -> list[StereoFrame]:
        return self.develop(self.expose(), k)

    def expose(self) -> Exposure:
        """The world as the camera sees it now (cheap; a caller that owns the world's lock
        takes it under that lock and renders it with :meth:`develop` outside)."""
        w = self._world
        world = ph.with_rendered_thread(w.synced())
        shift = w.errors.right_shift_px if w.errors is not None else (0.0, 0.0)
        return Exposure(w.rig, world.scene, w.state.n_sutures, (float(shift[0]), float(shift[1])), w.sim.time_s)

    def _clean(self, shot: Exposure) -> CleanPair:
        """The noise-free pair of ``shot``, rendered only if it differs from the last one."""
        key = (render_inputs(shot.rig, shot.scene, shot.n_sutures), shot.right_shift_px)
        last = self._last_render
        if last is not None and last[0] == key:
            return last[1]
        clean = render_clean(shot.rig, shot.scene, shot.n_sutures)
        if any(shot.right_shift_px):  # a rig slightly off from the rectified one perception assumes
            clean = dataclasses.replace(clean, right=shift_image(clean.right, *shot.right_shift_px))
        for img in (clean.left, clean.right):
            img.flags.writeable = False
        self._last_render = (key, clean)
        return clean

    def develop(self, shot: Exposure, k: int) -> list[StereoFrame]:
        """``k`` noisy pairs of ``shot`` (rendered once; fresh sensor noise per pair)."""
        clean = self._clean(shot)
        with self._lock:
            out = []
            for _ in range(k):
                pair = add_sensor_noise(clean, clean.sensor_sigma, self._rng)
                self._seq += 1
                out.append(StereoFrame(pair.left, pair.right, shot.t_s, self._seq))
            if out:
                self._latest = out[-1]
            return out

    def latest(self) -> StereoFrame | None:
        return self._latest
