"""The controller on a dVRK over DDS (the ROS 2 wire protocol): ``stitch demo --robot dds``.

The arms are the dVRK's CRTK topics (:mod:`console.backends.dds_robot`), the camera its
stereo image topics (:class:`console.backends.cameras.DdsCamera`, on a DDS participant of
its own so images never delay arm state), perception is the paper's pipeline and the task
world is the real one: :class:`TeleopWorld` hands the arms to the surgeon console's
teleoperation in a take-over and takes them back at the hand-back. The same code runs
against ``stitch sim-dvrk --dds`` (the stand-in) and, untested here, a real dVRK.

Against the stand-in the task world is the simulator's, in the stand-in's process
(:class:`console.backends.dds_world.RemoteWorld`: the same teleoperation, and the task
physics there decides each subtask's outcome). ``task_world`` chooses: ``auto`` uses it when
a simulator answers on its topics at start-up, ``sim`` requires it, ``real`` never asks (a
real dVRK has none).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from console.errors import UserError
from core.control.machine import Phase
from core.control.ports import HandBackChoice, NullWorld


TASK_WORLDS = ("auto", "sim", "real")


@dataclass(frozen=True)
class DdsOptions:
    """Where the robot and the camera are on DDS."""

    domain_id: int = 0
    namespace: str = ""
    registration: Path | None = None  # JSON {"g1": 4x4, "g2": 4x4}: T_left_base (hand-eye)
    workspace: Path | None = None  # JSON {"g1": {"lo", "hi"}, "g2": ...}: each arm's reach (base frame, m)
    left_topic: str = "/stereo/left/image_rect"
    right_topic: str = "/stereo/right/image_rect"
    corrections: bool = False  # wrap the arms in the shipped kinematic correction (the stand-in's arms)
    connect_timeout_s: float = 15.0
    camera_timeout_s: float = 15.0
    task_world: str = "auto"  # auto | sim (the stand-in's, required) | real (TeleopWorld only)
    world_timeout_s: float = 5.0  # a task-world call not answered in this time holds the run
    world_probe_s: float = 3.0  # auto: how long to wait for a simulator's task world to answer

    def __post_init__(self) -> None:
        if self.task_world not in TASK_WORLDS:
            raise ValueError(f"task_world must be one of {', '.join(TASK_WORLDS)}, got {self.task_world!r}")


@dataclass(frozen=True)
class TeleopView:
    """What the dashboard shows of the real world: whether the surgeon console teleoperates."""

    teleop_enabled: bool | None


class TeleopWorld(NullWorld):
    """A real dVRK's task world: the tissue answers by itself; a take-over is teleoperation.

    ``take_over`` enables the dVRK console's teleoperation of both PSMs (they hold first);
    ``correct`` (the hand-back) disables it and returns once both PSMs are ENABLED and still,
    so the controller re-reads their poses and re-estimates the needle before moving again.
    """

    def __init__(self, teleop: Any) -> None:
        self.teleop = teleop

    def take_over(self, phase: Phase, suture: int) -> None:
        self.teleop.take_over(phase.value, suture)

    def correct(self, phase: Phase, suture: int, choice: HandBackChoice) -> None:
        self.teleop.hand_back(choice)

    def view(self) -> TeleopView:
        return TeleopView(self.teleop.enabled)


def build_dds_run(config: Any, options: DdsOptions) -> Any:
    """A :class:`console.app.RunBundle` of the controller on the dVRK's DDS topics; a robot
    or camera that is not there is a :class:`UserError` naming what is missing."""
    from console.app import RunBundle
    from console.backends.cameras import CameraError, DdsCamera
    from console.backends.dds import DdsLink
    from console.backends.dds_robot import DdsRobotConfig, NoRobot, connect, load_registration, load_workspace
    from console.scene_view import SceneView
    from console.options import with_grasp_tol
    from console.weights import load_needle_segmenter, shipped_corrections
    from core.control.controller import Controller
    from core.perception import PipelinePerception
    from core.scenario import scenario_from_dict
    from core.sim.bench import trial_config

    import numpy as np

    if options.registration is None:
        raise UserError("--robot dds needs --registration FILE: each arm's base in the left camera frame "
                        "(JSON {\"g1\": 4x4, \"g2\": 4x4}, metres; `stitch sim-dvrk --registration-out` writes "
                        "the stand-in's)")
    try:
        T_left_base = load_registration(options.registration)
    except ValueError as exc:
        raise UserError(f"--registration: {exc}") from None
    try:
        reach_file = None if options.workspace is None else load_workspace(options.workspace)
    except ValueError as exc:
        raise UserError(f"--workspace: {exc}") from None
    scenario = config.scenario or scenario_from_dict(None)
    try:
        dvrk = connect(DdsRobotConfig(domain_id=options.domain_id, namespace=options.namespace,
                                      connect_timeout_s=options.connect_timeout_s))
    except NoRobot as exc:
        raise UserError(str(exc)) from None
    cam_link = DdsLink(options.domain_id)
    try:
        camera = DdsCamera(cam_link, options.left_topic, options.right_topic)
        rig = camera.wait_ready(options.camera_timeout_s)
    except CameraError as exc:
        cam_link.close()
        dvrk.link.close()
        raise UserError(f"--camera dds: {exc}") from None
    robot = dvrk.bimanual(T_left_base)
    if options.corrections:
        from core.calibration_model import CorrectedPSM

        cal = shipped_corrections()
        robot = dataclasses.replace(robot, g1=CorrectedPSM(robot.g1, cal["g1"]), g2=CorrectedPSM(robot.g2, cal["g2"]))
    method = trial_config(config.extra.get("trial_config", "stitch2"))
    from console.app import _perception_pool

    perception = PipelinePerception.default(rig, scenario.camera.distance_m, load_needle_segmenter(),
                                            scenario.needle.radius_m, clock=time.perf_counter,
                                            mapper=_perception_pool().map)
    try:
        world, world_info, workspace = _task_world(dvrk, robot, options, scenario.wound.sutures)
    except UserError:
        cam_link.close()
        dvrk.link.close()
        raise
    if reach_file is not None:  # the user's reach wins over what a stand-in tells
        workspace, world_info = reach_file, {**world_info, "workspace": str(options.workspace)}
    elif workspace is None:
        print("stitch: no --workspace: the plan check cannot see the arms' reach; a goal the dVRK "
              "refuses ends that suture as a typed failure", file=sys.stderr, flush=True)
    run = Controller(robot, camera, perception, world, n_sutures=scenario.wound.sutures,
                     rng=np.random.default_rng(scenario.seed),
                     config=with_grasp_tol(method.controller, config.extra.get("grasp_tol_m")),
                     trial={"config": method.name, "seed": scenario.seed, "robot": "dds", **world_info},
                     workspace=workspace, needle_radius_m=scenario.needle.radius_m)
    view = SceneView(run.status, camera, np.eye(4), scenario.camera.distance_m, perception.backend_factory)

    def close() -> None:
        try:
            robot.hold()
        finally:
            cam_link.close()
            dvrk.link.close()

    return RunBundle(run=run, hold=robot.hold, sim_time=robot.driver.now_s, view=view.frame, check_feeds=dvrk.check_fresh,
                     T_world_left=np.eye(4), close=close, camera=camera)


def _task_world(dvrk: Any, robot: Any, options: DdsOptions, n_sutures: int) -> tuple[Any, dict, Any]:
    """The run's task world, what the trial records of it and the arms' reach: the stand-in's
    simulator where one answers (``options.task_world``; it tells its arms' workspace), else
    the real one (teleoperation only; its reach is unknown unless ``options.workspace`` gives
    it, so a goal the dVRK refuses is a typed failure of that suture)."""
    teleop = dvrk.teleop(robot)
    if options.task_world == "real":
        return TeleopWorld(teleop), {"world": "real"}, None
    from console.backends.dds_world import RemoteWorld

    remote = RemoteWorld(dvrk.link, teleop, options.namespace, options.world_timeout_s)
    wait_s = options.connect_timeout_s if options.task_world == "sim" else options.world_probe_s
    info = remote.hello(wait_s)
    if info is None:
        if options.task_world == "sim":
            raise UserError(f"--task-world sim: no simulator's task world answered on /stitch_sim/world/request "
                            f"(DDS domain {options.domain_id}) within {wait_s:.0f} s: is `stitch sim-dvrk --dds` "
                            "running there?")
        return TeleopWorld(teleop), {"world": "real"}, None
    if info.get("n_sutures") != n_sutures:
        raise UserError(f"the stand-in simulates {info.get('n_sutures')} sutures, this console's scenario "
                        f"{n_sutures}: give both the same --scenario")
    from console.backends.world_wire import WireError, decode_workspace

    try:
        workspace = decode_workspace(info.get("workspace"))
    except WireError as exc:
        raise UserError(f"the stand-in's hello: {exc}") from None
    return remote, {"world": "sim-dvrk", "world_seed": info.get("seed")}, workspace
