"""`stitch sim-dvrk --dds`: the simulated dVRK and stereo endoscope as a separate process on DDS.

It publishes and obeys the same ROS 2 topics as the dVRK 2.x bridge (see
``console.backends.dds_robot``): both PSMs (``core.sim.dvrk.SimDVRK`` stepped in real time
at 100 Hz), the console's teleop switch, and the rectified stereo camera (rendered from the
scenario with the grippers at the arms' true poses). A lab uses it to rehearse before the
real robot; tests use it to run the console across a process boundary over real DDS.

Task physics: the simulator's task world (``core.sim.task_world.SimWorld``: grasps, the bite,
the thread, the cinch) runs here and is served to the console on simulator-only topics
(``/stitch_sim/...``, :mod:`console.backends.dds_world`), so a trial across the process
boundary has the simulator's suture outcomes; each subtask's report is printed.

Teleoperation: ``console/teleop/enable`` true hands the arms to "the surgeon" (nothing moves
here); when it goes false the scripted correction of the take-over (``stitch_sim/correction``:
phase, suture, choice) is applied to the served world, as a person's would have been, before
``console/teleop/enabled`` confirms it.
"""

from __future__ import annotations

import argparse
import signal
import threading
import time
from pathlib import Path

from console.errors import UserError

DEFAULT_CAMERA = "stereo"  # topics stereo/left/image_rect, stereo/left/camera_info, ... right


def register(add) -> None:
    p = add(None, "sim-dvrk", "run the simulated dVRK, stereo camera and task physics as a DDS (ROS 2) stand-in")
    p.add_argument("--dds", action="store_true", required=True,
                   help="publish on DDS with ROS 2 topic names and types (the only transport)")
    p.add_argument("--domain", type=int, default=0, help="DDS domain id = ROS_DOMAIN_ID (default 0)")
    p.add_argument("--namespace", default="", help="ROS namespace of the topics (default none)")
    p.add_argument("--scenario", default=None, help="scenario YAML (default: built-in defaults)")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--camera", default=DEFAULT_CAMERA, help=f"camera topic prefix (default {DEFAULT_CAMERA})")
    p.add_argument("--camera-hz", type=float, default=5.0, help="stereo pairs per second (default 5; 0 = none)")
    p.add_argument("--registration-out", type=Path, default=None,
                   help="write each arm's T_left_base (JSON) for `--registration` of the console")
    p.add_argument("--workspace-out", type=Path, default=None,
                   help="write the simulated arms' reach (JSON) for `--workspace` of the console")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from console.files import load_scenario

    if not 0.0 <= args.camera_hz <= 30.0:
        raise UserError(f"--camera-hz: must be 0-30, got {args.camera_hz:g}")
    scenario = load_scenario(args.scenario)
    if args.seed is not None:
        scenario = dataclasses.replace(scenario, seed=args.seed)
    try:
        stand_in = StandIn(scenario, args.domain, args.namespace, args.camera, args.camera_hz)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    if args.registration_out is not None:
        from console.files import write_json

        write_json(args.registration_out, {n: T.tolist() for n, T in stand_in.T_left_base().items()})
    if args.workspace_out is not None:
        from console.backends.world_wire import encode_workspace
        from console.files import write_json
        from core.sim.trial import trial_workspace

        write_json(args.workspace_out, encode_workspace(trial_workspace()))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(f"sim-dvrk: PSM1, PSM2 and camera '{args.camera}' on DDS domain {args.domain}"
          f"{' namespace ' + args.namespace if args.namespace else ''}; Ctrl-C to stop", flush=True)
    try:
        stand_in.start()
        stop.wait(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        stand_in.close()
    return 0


class StandIn:
    """The simulator behind the dVRK's topics; :meth:`start` its threads, :meth:`close` them.

    The simulated world is the console's own (``core.sim.trial.build_sim``: the scenario's
    scene, errors and task physics, g1 holding the needle beside the wound), stepped in real
    time; its task world is served on the simulator-only topics (``WorldServer``)."""

    def __init__(self, scenario, domain_id: int, namespace: str, camera: str, camera_hz: float,
                 state_hz: float = 100.0, log=lambda line: print(f"sim-dvrk: {line}", flush=True)) -> None:
        from console.backends import ros_msgs as msg
        from console.backends.dds import EVENT_READER_QOS, DdsLink, ros_topic
        from console.backends import world_wire as wire
        from console.backends.dds_world import WorldServer
        from console.realtime import RealTimeDriver
        from core.sim.trial import build_sim, trial_workspace

        self._msg = msg
        self.driver = RealTimeDriver()
        # built (enabled, homed, g1 at the trial's start) in fast-forward, then stepped in real time
        built = build_sim(scenario, scenario.seed, corrections=None, sim_guard=self.driver.lock)
        self.sim, self.world, self.camera = built.dvrk, built.world, built.camera
        self.sim.driver = self.driver
        self.driver.attach(self.sim.step, clock=lambda: self.sim.time_s)
        # what a hand-eye calibration gives (with the scenario's error, as the simulated console's)
        self._T_left_base = {g: built.robot.T_left_base(g) for g in ("g1", "g2")}
        self._camera_hz, self._state_hz = camera_hz, state_hz
        self._world_lock = threading.Lock()  # the task world's physics vs the camera's exposure
        self._publish_lock = threading.Lock()  # the 100 Hz state loop vs the state sent after a command
        self._published = {g: (-1.0, 0.0) for g in ("g1", "g2")}  # (sim time, wall) of the last state sent
        self._running = False
        self._threads: list[threading.Thread] = []
        self.link = DdsLink(domain_id)
        self._arm_names = {"g1": "PSM1", "g2": "PSM2"}
        self._w: dict[str, object] = {}
        for g, ros in self._arm_names.items():
            t = lambda *p, ros=ros: ros_topic(namespace, ros, *p)  # noqa: E731
            for key, name, typ in (("measured_cp", "measured_cp", msg.PoseStamped),
                                   ("setpoint_cp", "setpoint_cp", msg.PoseStamped),
                                   ("operating_state", "operating_state", msg.OperatingState),
                                   ("error", "error", msg.String),
                                   ("jaw_measured", "jaw/measured_js", msg.JointState),
                                   ("jaw_setpoint", "jaw/setpoint_js", msg.JointState)):
                self._w[f"{g}/{key}"] = self.link.writer(t(*name.split("/")), typ)
            psm = self.sim.psms[g]
            self.link.reader(t("move_cp"), msg.PoseStamped,
                             self._obey(g, lambda s, psm=psm: psm.move_cp(msg.pose_T(s.pose))), EVENT_READER_QOS)
            self.link.reader(t("servo_cp"), msg.PoseStamped,
                             self._obey(g, lambda s, psm=psm: psm.servo_cp(msg.pose_T(s.pose))), EVENT_READER_QOS)
            self.link.reader(t("hold"), msg.Empty, self._obey(g, lambda s, psm=psm: psm.hold()), EVENT_READER_QOS)
            self.link.reader(t("jaw", "move_jp"), msg.JointState,
                             self._obey(g, lambda s, psm=psm: psm.jaw.move_jp(s.position[0] if s.position
                                                                                else float("nan"))),
                             EVENT_READER_QOS)
            self.link.reader(t("state_command"), msg.StringStamped,
                             self._obey(g, lambda s, psm=psm: psm.state_command(s.string)), EVENT_READER_QOS)
        self.world_server = WorldServer(self.link, self.world, self._world_lock, lambda: self.world.rig.T_left_world,
                                        namespace, log=log,
                                        info={"seed": scenario.seed, "n_sutures": scenario.wound.sutures,
                                              "workspace": wire.encode_workspace(trial_workspace())})
        self._cam: dict[str, object] = {}
        if camera_hz > 0:
            for side in ("left", "right"):
                self._cam[f"{side}/image"] = self.link.writer(ros_topic(namespace, camera, side, "image_rect"), msg.Image)
                self._cam[f"{side}/info"] = self.link.writer(ros_topic(namespace, camera, side, "camera_info"),
                                                             msg.CameraInfo)

    def T_left_base(self) -> dict:
        """Each arm's base in the left camera frame (what a hand-eye calibration gives)."""
        return {g: T.copy() for g, T in self._T_left_base.items()}

    # ------------------------------------------------------------------ commands
    def _obey(self, arm: str, act):
        """A command callback: do it; a refusal goes to the arm's ``error`` topic."""
        from core.robot import RobotError

        def callback(sample, _t_mono: float) -> None:
            try:
                act(sample)
            except (RobotError, ValueError, IndexError) as exc:
                self._w[f"{arm}/error"].write(self._msg.String(str(exc)))
            self._publish_state(arm)  # a state change is an event: publish it now

        return callback

    # ------------------------------------------------------------------ publishing
    def _publish_state(self, arm: str) -> None:
        msg = self._msg
        psm = self.sim.psms[arm]
        with self.driver.lock:
            T = self.sim.read(arm, lambda a: a.T_sp.copy())
            jaw = self.sim.jaw_angle(arm)
            state, homed, busy = psm.operating_state(), psm.is_homed(), psm.is_busy()
            jaw_sp = self.sim.read(arm, lambda a: a.jaw if a.jaw_goal is None else a.jaw_goal)
            tick, now = self.sim.time_s, time.time()  # stamped in the order the states were read
        ros = self._arm_names[arm]
        with self._publish_lock:  # the 100 Hz loop and a command's reply: an older state never goes out last
            if (tick, now) < self._published[arm]:
                return
            self._published[arm] = (tick, now)
            pose = msg.PoseStamped(msg.header(now, f"{ros}_base"), msg.pose_msg(T))
            self._w[f"{arm}/measured_cp"].write(pose)
            self._w[f"{arm}/setpoint_cp"].write(pose)
            self._w[f"{arm}/jaw_measured"].write(msg.JointState(msg.header(now), ["jaw"], [jaw], [0.0], []))
            self._w[f"{arm}/jaw_setpoint"].write(msg.JointState(msg.header(now), ["jaw"], [jaw_sp], [], []))
            self._w[f"{arm}/operating_state"].write(
                msg.OperatingState(msg.header(now), state.value, homed, busy))

    def _state_loop(self) -> None:
        period = 1.0 / self._state_hz
        next_t = time.perf_counter()
        while self._running:
            for arm in ("g1", "g2"):
                self._publish_state(arm)
            next_t += period
            time.sleep(max(0.0, next_t - time.perf_counter()))

    def _camera_loop(self) -> None:
        from core.calibration import calibration_from_rig

        msg = self._msg
        cal = calibration_from_rig(self.world.rig)  # the rectified rig: intrinsics and baseline never change
        size = cal.image_size
        period = 1.0 / self._camera_hz
        next_t = time.perf_counter()
        while self._running:
            with self._world_lock:  # the world as it is between two physics events
                shot = self.camera.expose()
                now = time.time()  # the stamp is the exposure's, as a camera's (rendering takes a while)
            frame = self.camera.develop(shot, 1)[0]
            for side, img, P in (("left", frame.left, cal.P1), ("right", frame.right, cal.P2)):
                cam = f"camera_{side}"
                self._cam[f"{side}/info"].write(msg.camera_info_msg(cal.K1, P, size, now, cam))
                self._cam[f"{side}/image"].write(msg.image_msg(img, now, cam))
            next_t += period
            time.sleep(max(0.0, next_t - time.perf_counter()))

    def start(self) -> None:
        """Start real time (the arms are ready, g1 at the trial's start), publish, serve."""
        self.driver.start()
        self.world_server.start()
        self._running = True
        loops = [self._state_loop] + ([self._camera_loop] if self._camera_hz > 0 else [])
        for loop in loops:
            th = threading.Thread(target=loop, name=f"sim-dvrk-{loop.__name__}", daemon=True)
            th.start()
            self._threads.append(th)

    def close(self) -> None:
        self._running = False
        for th in self._threads:
            th.join(2.0)
        self.world_server.close()
        self.driver.stop()
        self.link.close()
