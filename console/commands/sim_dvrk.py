"""`stitch sim-dvrk --dds`: the simulated dVRK and stereo endoscope as a separate process on DDS.

It publishes and obeys the same ROS 2 topics as the dVRK 2.x bridge (see
``console.backends.dds_robot``): both PSMs (``core.sim.dvrk.SimDVRK`` stepped in real time
at 100 Hz), the console's teleop switch, and the rectified stereo camera (rendered from the
scenario with the grippers at the arms' true poses). A lab uses it to rehearse before the
real robot; tests use it to run the console across a process boundary over real DDS.

Teleoperation: ``console/teleop/enable`` true hands the arms to "the surgeon" (nothing moves
here); when it goes false the scripted correction of the take-over (``sim/correction``:
phase, suture, choice) is applied to the simulated world, as a person's would have been.
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
import time
from pathlib import Path

from console.errors import UserError

DEFAULT_CAMERA = "stereo"  # topics stereo/left/image_rect, stereo/left/camera_info, ... right


def register(add) -> None:
    p = add(None, "sim-dvrk", "run the simulated dVRK + stereo camera as a DDS (ROS 2) stand-in")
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
    """The simulator behind the dVRK's topics; :meth:`start` its threads, :meth:`close` them."""

    def __init__(self, scenario, domain_id: int, namespace: str, camera: str, camera_hz: float,
                 state_hz: float = 100.0) -> None:
        import numpy as np

        from console.backends import ros_msgs as msg
        from console.backends.dds import EVENT_READER_QOS, DdsLink, ros_topic
        from console.realtime import RealTimeDriver
        from core.geometry import invert_T
        from core.sim.dvrk import SimArmConfig, SimDVRK
        from core.sim.world import make_scene, rig_from_camera
        from core.sim.world_state import initial_world

        self._msg = msg
        self._np = np
        rng = np.random.default_rng(scenario.seed)
        self.rig = rig_from_camera(scenario.camera)
        scene = make_scene(scenario, np.random.default_rng(rng.integers(2**31 - 1)))
        self._render_rng = np.random.default_rng(rng.integers(2**31 - 1))
        self._fix_rng = np.random.default_rng(rng.integers(2**31 - 1))
        self.driver = RealTimeDriver()
        # The trial limits of headless runs (faster than the console default), as the console's sim.
        cfg = SimArmConfig(v_max=0.05, a_max=0.2, w_max=1.2, alpha_max=4.0,
                           workspace_min=(-0.16, -0.16, -0.26), workspace_max=(0.16, 0.16, -0.03))
        self.sim = SimDVRK(np.random.default_rng(rng.integers(2**31 - 1)), config=cfg,
                           guard=self.driver.lock, driver=self.driver)
        self.driver.attach(self.sim.step)
        self._T_left_world = self.rig.T_left_world
        n = scenario.wound.sutures
        self._n = n
        self._world = initial_world(scene, n, initial_gap_m=scene.wound.slit_width_m,
                                    thread_seed=int(rng.integers(2**31 - 1)))
        # The trial starts as headless ones do: g1 holds the needle, 25 mm aside towards -x so
        # the planning image sees the whole wound.
        T_world_g1 = next(g.T_world_tool for g in scene.grippers if g.name == "g1").copy()
        T_world_g1[:3, 3] += (-0.025, 0.0, 0.0)
        self._start_g1 = invert_T(self.sim.T_world_base("g1")) @ T_world_g1
        self._camera_hz, self._state_hz = camera_hz, state_hz
        self._teleop = False
        self._context: dict = {}
        self._world_lock = threading.Lock()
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
        self._w_teleop = self.link.writer(ros_topic(namespace, "console", "teleop", "enabled"), msg.Bool)
        self.link.reader(ros_topic(namespace, "console", "teleop", "enable"), msg.Bool, self._on_teleop,
                         EVENT_READER_QOS)
        self.link.reader(ros_topic(namespace, "sim", "correction"), msg.String, self._on_context, EVENT_READER_QOS)
        self._cam: dict[str, object] = {}
        if camera_hz > 0:
            for side in ("left", "right"):
                self._cam[f"{side}/image"] = self.link.writer(ros_topic(namespace, camera, side, "image_rect"), msg.Image)
                self._cam[f"{side}/info"] = self.link.writer(ros_topic(namespace, camera, side, "camera_info"),
                                                             msg.CameraInfo)

    def T_left_base(self) -> dict:
        """Each arm's base in the left camera frame (what a hand-eye calibration gives)."""
        return {g: self._T_left_world @ self.sim.T_world_base(g) for g in ("g1", "g2")}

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

    def _on_context(self, sample, _t: float) -> None:
        try:
            ctx = json.loads(sample.data)
        except json.JSONDecodeError:
            return
        if isinstance(ctx, dict):
            self._context.update(ctx)

    def _on_teleop(self, sample, _t: float) -> None:
        was, self._teleop = self._teleop, bool(sample.data)
        if was and not self._teleop:
            self._apply_correction()
        self._w_teleop.write(self._msg.Bool(self._teleop))

    def _apply_correction(self) -> None:
        """The person's correction at the end of a take-over (the simulator's script)."""
        from core.sim.supervisor import correct  # the one place the script is imported

        ctx = self._context
        if "phase" not in ctx or "suture" not in ctx:
            return
        with self._world_lock:
            T = {g: self.sim.true_T_world_tool(g) for g in ("g1", "g2")}
            self._world = correct(self._world, str(ctx["phase"]), int(ctx["suture"]), T, self._fix_rng,
                                  str(ctx.get("choice", "done")))

    # ------------------------------------------------------------------ publishing
    def _publish_state(self, arm: str) -> None:
        msg = self._msg
        psm = self.sim.psms[arm]
        with self.driver.lock:
            T = self.sim.read(arm, lambda a: a.T_sp.copy())
            jaw = self.sim.jaw_angle(arm)
            state, homed, busy = psm.operating_state(), psm.is_homed(), psm.is_busy()
            jaw_sp = self.sim.read(arm, lambda a: a.jaw if a.jaw_goal is None else a.jaw_goal)
        now = time.time()
        ros = self._arm_names[arm]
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
        from core.sim.physics import with_rendered_thread
        from core.sim.render import render_stereo
        from core.sim.world_state import with_grippers

        msg = self._msg
        cal = calibration_from_rig(self.rig)
        size = cal.image_size
        period = 1.0 / self._camera_hz
        next_t = time.perf_counter()
        while self._running:
            T = {g: self.sim.true_T_world_tool(g) for g in ("g1", "g2")}
            J = {g: self.sim.jaw_angle(g) for g in ("g1", "g2")}
            with self._world_lock:
                self._world = with_grippers(self._world, T, J)
                scene = with_rendered_thread(self._world).scene
            pair = render_stereo(self.rig, scene, self._render_rng, self._n)
            now = time.time()
            for side, img, P in (("left", pair.left, cal.P1), ("right", pair.right, cal.P2)):
                frame = f"camera_{side}"
                self._cam[f"{side}/info"].write(msg.camera_info_msg(cal.K1, P, size, now, frame))
                self._cam[f"{side}/image"].write(msg.image_msg(img, now, frame))
            next_t += period
            time.sleep(max(0.0, next_t - time.perf_counter()))

    def start(self) -> None:
        """Start time, enable and home both arms, move g1 to the trial's start, publish."""
        self.driver.start()
        self.sim.ready()
        self.sim.psms["g1"].move_cp(self._start_g1).wait(10.0)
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
        self.driver.stop()
        self.link.close()
