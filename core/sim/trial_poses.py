"""Needle poses as a trial makes them: the scene at each needle estimate of a suturing trial.

The hand-drawn kinds of :mod:`core.sim.needle_poses` are guesses at where a needle is seen.
A trial sees it elsewhere: first in g1's jaw at the start pose beside the wound (half behind
the jaw, the estimate the whole trial rests on), then with its tip out of the tissue before
g2's extraction grasp, then in g2's jaw at the handover. :func:`trial_poses` runs the trial's
own controller and kinematics (``core.sim.trial``) on a scenario and records the world at
each estimate, so those poses come from the trial, not from a guess.

The harvest trial is moved by :class:`_Oracle`, a perception that reads the simulator (the
plan and the needle without error) and the arms are exact, with the scenario's error
sources off: the poses are the ones the controller aims for, a few millimetres from those of
a trial with errors. The oracle only drives the harvest; what is scored is the pipeline's
estimate on the rendered images of a recorded scene.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from core.control.machine import Phase
from core.control.ports import NeedleReading, StereoFrame
from core.needle.endpoints import HeldEnd
from core.needle.pose import NeedlePose, Quality
from core.camera import StereoRig
from core.scenario import ErrorsConfig, Scenario
from core.sim import kinematic_error as ke
from core.sim import physics as ph
from core.sim.bench import trial_config
from core.sim.needle_poses import POSE_KINDS, sample_needle_scene
from core.sim.scene import Scene
from core.sim.truth import ground_truth_plan, needle_truth, wound_truth
from core.sim.world import make_scene
from core.suture_plan import PlanDiagnostics, PlaneEstimate, SuturePlan
from core.suture_rule import cinch_distance

# pose kind -> the controller phase whose estimate it records
TRIAL_POSE_PHASES: dict[str, Phase] = {"trial_pre_insertion": Phase.PRE_INSERTION,
                                       "trial_extraction": Phase.EXTRACTION, "trial_handover": Phase.HANDOVER}
ALL_POSE_KINDS = POSE_KINDS + tuple(TRIAL_POSE_PHASES)
_MAX_STEPS = 400


@dataclass(frozen=True)
class PosedScene:
    """A scene with the needle posed. From a trial: the world at one needle estimate
    (``suture`` 1-based), its thread and stitches laid for the renderer, who holds the
    needle (``core.sim.world_state.WorldState.holder``) and the cue the controller gave that
    estimate (``held``: the end its own grasp or the tissue holds, left frame; None if it
    had none); hand-drawn: ``suture`` 0, holder '', no cue."""

    kind: str
    suture: int
    scene: Scene
    holder: str = ""
    held: HeldEnd | None = None


def _exact_arms() -> dict[str, ke.KinematicErrorParams]:
    z = np.zeros(3)
    p = ke.KinematicErrorParams(z, z, np.zeros((1, 3)), np.zeros(1), np.zeros((1, 3)), z,
                                np.zeros((3, 3)), np.zeros((1, 3)), np.zeros(1), noise_sigma_m=0.0)
    return {"g1": p, "g2": p}


def truth_plan(scene: Scene, n: int, T_left_world: np.ndarray) -> SuturePlan:
    """The paper's plan for ``scene``'s wound, without error, in the left camera frame."""
    w, t = scene.wound, ground_truth_plan(scene.wound, n, T_left_world)
    wt = wound_truth(w, T_left_world)
    along = wt.centreline[1] - wt.centreline[0]
    up = wt.top_normal if float(wt.top_normal @ wt.top_point) < 0 else -wt.top_normal  # towards the camera
    top = PlaneEstimate(tuple(map(float, wt.top_point)), tuple(map(float, up)), 1, 0.0)
    pad = PlaneEstimate(tuple(map(float, wt.pad_point)), top.normal, 1, 0.0)
    return SuturePlan(
        n=n, positions=t.positions, insertion=t.insertion, extraction=t.extraction,
        centreline=wt.centreline, direction=along / np.linalg.norm(along), width_direction=wt.x_across,
        top_plane=top, pad_plane=pad, width_m=w.width_m, height_m=w.height_m, length_m=w.length_m,
        spacing_m=t.spacing, thread_length_m=t.thread_length,
        cinch_m=np.array([cinch_distance(n, i, t.thread_length) for i in range(1, n + 1)]),
        diagnostics=PlanDiagnostics(1, 1, 1, 1, 1, 1, 0.0, 0.0, 0.0, 0.0, 1.0),
    )


class _Oracle:
    """The harvest trial's perception (``core.control.ports.Perception``): the simulator's
    plan and needle, exact; records the scene at every needle estimate."""

    def __init__(self, wanted: Callable[[str, int], bool]) -> None:
        self.trial = None  # the SimTrial, set once built
        self.wanted = wanted
        self.poses: list[PosedScene] = []

    def plan(self, frame: StereoFrame, n: int, rng: np.random.Generator,
             cancelled: Callable[[], bool] = lambda: False) -> SuturePlan:
        w = self.trial.sim.world
        return truth_plan(w.state.scene, n, w.rig.T_left_world)

    def n_frames(self, config: str) -> int:
        return 1

    def needle(self, frames: Sequence[StereoFrame], config: str, rng: np.random.Generator,
               cancelled: Callable[[], bool] = lambda: False, held: HeldEnd | None = None,
               more: Callable[[int], Sequence[StereoFrame]] | None = None) -> NeedleReading:
        trial, w = self.trial, self.trial.sim.world
        phase, suture = trial.state.phase, trial.state.suture
        kind = next((k for k, p in TRIAL_POSE_PHASES.items() if p is phase), None)
        if kind is not None and self.wanted(kind, suture):
            scene = ph.with_rendered_thread(w.synced()).scene
            self.poses.append(PosedScene(kind, suture, scene, w.state.holder, held))
        t = needle_truth(w.synced().needle, w.rig.T_left_world)  # where it is now (after any motion)
        pose = NeedlePose(center=t.center, normal=t.normal, radius_m=t.radius, tip=t.tip, swage=t.swage,
                          covariance=np.eye(13) * 1e-8, n_measurements=1, confidence=1.0, quality=Quality.GOOD)
        return NeedleReading(pose, 1, 0.0)


def trial_poses(scenario: Scenario, seed: int, wanted: Callable[[str, int], bool],
                stop: Callable[[list[PosedScene]], bool], max_steps: int = _MAX_STEPS) -> list[PosedScene]:
    """The scenes at the estimates ``wanted(kind, suture)`` picks of the trial of ``seed`` on
    ``scenario`` (errors off, exact arms, the oracle perception), until ``stop(poses)`` or the
    trial ends (a harvest trial that fails early yields fewer poses)."""
    from core.sim.trial import SimTrial  # trial imports the controller: only when harvesting

    oracle = _Oracle(wanted)
    exact = dataclasses.replace(scenario, errors=ErrorsConfig.off())
    trial = SimTrial(exact, trial_config("stitch2"), seed, oracle, corrections=None, arm_errors=_exact_arms())
    oracle.trial = trial
    for _ in range(max_steps):
        if trial.finished or stop(oracle.poses):
            break
        trial.step()
    return oracle.poses


def sample_trial_pose(scenario: Scenario, kind: str, rng: np.random.Generator, tries: int = 3) -> PosedScene:
    """One pose of ``kind`` (a key of :data:`TRIAL_POSE_PHASES`) from a trial of ``scenario``.

    Pre-insertion: the trial's first estimate, or (one time in three) suture 2's, after the
    handover; extraction: suture 1's or 2's; handover: the first (it opens suture 2). Where the
    harvest trial ends before suture 2 (a setup the arms cannot work, e.g. a goal outside
    their workspace) suture 1's estimate of the kind is taken; where it ends before any, it
    runs again with another seed, up to ``tries`` times (then ValueError)."""
    if kind not in TRIAL_POSE_PHASES:
        raise ValueError(f"unknown trial pose kind {kind!r} (known: {', '.join(TRIAL_POSE_PHASES)})")
    n = scenario.wound.sutures
    if kind == "trial_handover" and n < 2:
        raise ValueError("a trial of one suture has no handover")
    later = {"trial_pre_insertion": 1.0 / 3.0, "trial_extraction": 0.5, "trial_handover": 1.0}[kind]
    suture = 2 if (n >= 2 and rng.random() < later) else 1
    for _ in range(tries):
        seed = int(rng.integers(0, 2**31 - 1))
        poses = trial_poses(scenario, seed, lambda k, i: k == kind and i <= suture,
                            lambda ps: any(p.suture == suture for p in ps))
        if poses:
            return next((p for p in poses if p.suture == suture), poses[0])
    raise ValueError(f"{tries} harvest trials ended before a {kind} estimate")


def posed_scene(scenario: Scenario, rig: StereoRig, kind: str, rng: np.random.Generator) -> PosedScene:
    """A scene of ``scenario`` with the needle in a pose of ``kind`` (one of :data:`ALL_POSE_KINDS`):
    a hand-drawn kind of :mod:`core.sim.needle_poses` or one a trial makes."""
    if kind in TRIAL_POSE_PHASES:
        return sample_trial_pose(scenario, kind, rng)
    if kind not in POSE_KINDS:
        raise ValueError(f"unknown needle pose kind {kind!r} (known: {', '.join(ALL_POSE_KINDS)})")
    scene = sample_needle_scene(make_scene(scenario, rng), rig, kind, rng)
    return PosedScene(kind, 0, scene)
