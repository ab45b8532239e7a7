"""The console process: FastAPI (under uvicorn) and viser in one asyncio program.

``create_app(config)`` returns the FastAPI app; its ``lifespan`` opens the durable log,
builds the run (the simulated dVRK, its real-time driver and the controller), starts every
loop under one list of tasks, and on the way out shuts them down in order, ending in a
hold of both arms:

1. the session stops taking commands and holds the robot (logged);
2. the loops (owner, watchdog, status broadcast, 3D view) are cancelled and awaited;
3. the real-time driver stops (no more simulated time), viser stops, the log closes;
4. a last ``hold`` of both arms, whatever happened before.
"""

from __future__ import annotations

import asyncio
import dataclasses
import concurrent.futures
import contextlib
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, AsyncIterator, Callable

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from console import api, frames_api, progress
from console.guard import SameOrigin, guard_viser
from console.live_camera import LiveCamera
from console.progress import ProgressTracker
from console.recording import RecordingFeed, record_loop
from console.session import RunPort, Session
from console.store import EventStore
from console.viewer import PanelStatus

log = logging.getLogger("stitch.app")

WEB_DIR = Path(__file__).resolve().parents[1] / "web"


@dataclass
class RunBundle:
    """What ``build_run`` returns: the run, and the pieces of the world around it."""

    run: RunPort
    hold: Callable[[], None]  # hold both arms, whatever the run's state (last action)
    sim_time: Callable[[], float] = lambda: 0.0
    driver: Any = None  # a console.realtime.RealTimeDriver, started and stopped here
    view: Callable[[], Any] | None = None  # -> console.viewer.ViewFrame, called off the loop
    set_speed: Callable[[float], None] | None = None
    T_world_left: Any = None  # (4, 4): plan and needle estimates are in the left camera frame
    camera: Any = None  # the run's frame source (core.control.ports.FrameSource, thread-safe): live, recorded
    close: Callable[[], None] | None = None  # release the backends (after the last hold)
    # raises core.robot.StaleData when a robot feed stopped (a remote robot's; None: cannot go
    # stale): watched while the arms move, so a lost robot holds even mid-computation
    check_feeds: Callable[[], None] | None = None


@dataclass(frozen=True)
class ConsoleConfig:
    db_path: Path
    token: str
    key_path: Path | None = None  # the event log's key file (None: console.store.default_key_path)
    host: str = "127.0.0.1"  # where the API is bound: an allowed Host (console.guard)
    allow_hosts: tuple[str, ...] = ()  # more host names the console may be reached by
    scenario: Any = None  # core.scenario.Scenario; None = defaults
    viser_host: str = "127.0.0.1"
    viser_port: int | None = 8080  # None: no 3D view (API tests)
    speed: float = 1.0
    presence_timeout_s: float = 1.0
    view_hz: float = 5.0
    record_dir: Path | None = None  # record every run as a ROS 2 bag (MCAP) here; None: no recording
    build_run: Callable[["ConsoleConfig"], RunBundle] | None = None
    replay: Any = None  # a console.replay.Recording: serve it read-only (no run, no log, no robot)
    announce: Callable[[dict[str, Any]], None] | None = None  # called once everything runs
    extra: dict[str, Any] = field(default_factory=dict)


class _ViewerHooks:
    """The panel's bridge to the session (called on viser's threads)."""

    def __init__(self, session: Session, token: str) -> None:
        self.session, self.token = session, token
        self._shown: tuple[str, int] = ("", -1)  # (run id, status seq) the panel last showed

    def approval(self, operator: str, suture_hash: str, suture: int) -> Any:
        """The approval of the suture the 3D view shows, naming the status the panel showed."""
        from console.session import SeenApproval
        from core.control import machine as m

        run_id, seq = self._shown
        return SeenApproval(m.Approve(suture_hash, operator, suture), run_id, seq)

    def check_token(self, token: str) -> bool:
        import hmac

        return bool(token) and hmac.compare_digest(token.encode(), self.token.encode())

    def pause_now(self, source: str, authenticated: bool) -> None:
        self.session.pause_from_thread(source, authenticated)

    def held(self) -> bool:
        """The run is paused, or a hold was requested and not yet reached."""
        return bool(self.session.status()["paused"] or getattr(self.session.run, "pause_pending", None))

    def submit(self, cmd: Any) -> concurrent.futures.Future:
        return self.session.submit_threadsafe(cmd)

    def open_presence(self) -> Any:
        return self.session.presence.open_client("viser", sticky=True)

    def panel_status(self) -> PanelStatus:
        s = self.session.status()
        self._shown = (s["run_id"], int(s["last_seq"]))
        hold = "**HOLDING**" if s["paused"] else ("waiting for approval" if s["awaiting_approval"] else "")
        lines = [
            f"**Suture {s['suture']} of {s['n_sutures']}** · {progress.phase_name(s['phase'])} {hold}",
            f"Robot: {robot_text(s['robot'])}",
        ]
        n = s.get("needle")
        if n and n.get("found"):
            lines.append(f"Needle: {n.get('quality', '')}, conf {n.get('confidence', 0):.2f}")
        if s["plan"]:
            lines.append(f"Plan `{s['plan']['hash'][:12]}`")
        return PanelStatus("  \n".join(lines), frozenset(s["allowed"]), int(s["n_sutures"]))


def robot_text(robot: dict[str, Any]) -> str:
    """'g1 ENABLED (jaw 12°) · g2 PAUSED' for people."""
    import math

    parts = []
    for name, v in robot.items():
        if isinstance(v, dict):
            jaw = v.get("jaw_rad")
            extra = f" (jaw {math.degrees(jaw):.0f}°)" if isinstance(jaw, (int, float)) else ""
            parts.append(f"{name} {v.get('operating_state', '?')}{extra}")
        else:
            parts.append(f"{name} {v}")
    return " · ".join(parts) or "–"


def _default_build_run(config: ConsoleConfig) -> RunBundle:
    return build_simulated_run(config)


def build_simulated_run(config: ConsoleConfig) -> RunBundle:
    """The controller on the simulated dVRK, camera and world, time passing in real time
    (x ``speed``).

    The simulator is built with the driver's lock as its guard, so the 100 Hz stepping
    thread, the controller's worker thread and a pause from any thread never interleave
    inside it; then the arms' time driver is swapped for the real-time one (headless trials
    fast-forward instead). Perception's compute time passes for real (measured per estimate).
    """
    import dataclasses as dc
    import time

    from console.options import with_grasp_tol
    from console.realtime import RealTimeDriver
    from console.scene_view import SceneView
    from console.weights import load_needle_segmenter, shipped_corrections
    from core.control.controller import Controller
    from core.perception import PipelinePerception
    from core.scenario import scenario_from_dict
    from core.sim.bench import trial_config
    from core.sim.trial import build_sim, trial_workspace

    scenario = config.scenario or scenario_from_dict(None)
    resume = config.extra.get("resume")
    continues = resume is not None and resume.next_suture is not None
    method = trial_config(resume.config if continues and resume.config else config.extra.get("trial_config", "stitch2"))
    driver = RealTimeDriver(speed=config.speed)
    sim = build_sim(scenario, scenario.seed, corrections=shipped_corrections(), sim_guard=driver.lock)
    if continues:  # the interrupted trial's world, rebuilt from its log
        sim.world.continue_trial(resume.placed)
    sim.dvrk.driver = driver
    robot = dc.replace(sim.robot, driver=driver)
    driver.attach(sim.dvrk.step, clock=lambda: sim.dvrk.time_s)
    rig = sim.camera.rig  # where the simulated camera is (the 3D view's frame)
    # perception and the controller work with the rig as its calibration describes it, as in
    # the trials (``build_sim``'s error draw; the registration was made through it)
    perception = PipelinePerception.default(sim.perceived_rig, scenario.camera.distance_m, load_needle_segmenter(),
                                            scenario.needle.radius_m, clock=time.perf_counter,
                                            mapper=_perception_pool().map)
    n = resume.n_sutures if continues else scenario.wound.sutures
    run = Controller(robot, sim.camera, perception, sim.world, n_sutures=n,
                     rng=sim.perception_rng,
                     config=with_grasp_tol(method.controller, config.extra.get("grasp_tol_m")),
                     trial={"config": method.name, "seed": scenario.seed},
                     start_suture=resume.next_suture if continues else 1, continued=continues,
                     workspace=trial_workspace(), needle_radius_m=sim.nominal_radius_m, rig=sim.perceived_rig)

    def set_speed(factor: float) -> None:
        driver.speed = factor

    view = SceneView(run.status, sim.camera, rig.T_world_left, scenario.camera.distance_m,
                     perception.backend_factory)
    return RunBundle(
        run=run, hold=robot.hold, sim_time=lambda: sim.dvrk.time_s, driver=driver,
        view=view.frame, set_speed=set_speed, T_world_left=rig.T_world_left, camera=sim.camera,
    )


def create_app(config: ConsoleConfig) -> FastAPI:
    """The console app; nothing starts until its lifespan runs (uvicorn or ``TestClient``)."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if config.replay is not None:  # the same app on a recording: console.playback
            from console.playback import replay_lifespan

            async with replay_lifespan(app, config):
                yield
            return
        # Worker threads for the controller's step, the views and the log: never starve
        # the log writes that acknowledge a pause behind a long step.
        asyncio.get_running_loop().set_default_executor(
            concurrent.futures.ThreadPoolExecutor(16, thread_name_prefix="stitch-worker"))
        store = EventStore(config.db_path, key_path=config.key_path)
        resume = await asyncio.to_thread(resume_point_of, store)  # a trial the last console left
        run_config = dataclasses.replace(config, extra={**config.extra, "resume": resume})
        bundle = await asyncio.to_thread(config.build_run or _default_build_run, run_config)
        session = Session(
            store, bundle.run, presence_timeout_s=config.presence_timeout_s, resume=resume,
            sim_time=bundle.sim_time, set_speed=bundle.set_speed, speed=config.speed,
            T_world_left=bundle.T_world_left, hold_fallback=bundle.hold,
        )
        app.state.session, app.state.token, app.state.config = session, config.token, config
        app.state.viser_port = None
        app.state.recording = None
        app.state.live_camera = None
        viewer = None
        recorder = None
        tasks: list[asyncio.Task] = []
        try:
            await session.open()
            if bundle.driver is not None:
                bundle.driver.start()
            if config.viser_port is not None:
                from console.viewer import Viewer

                viewer = Viewer(_ViewerHooks(session, config.token), config.viser_host, config.viser_port)
                with guard_viser((config.viser_host, *config.allow_hosts)):  # Host/Origin, as the API
                    await asyncio.to_thread(viewer.start)
                app.state.viser_port = viewer.port
            tasks = [
                asyncio.create_task(session.owner(), name="owner"),
                asyncio.create_task(session.watchdog(), name="watchdog"),
                asyncio.create_task(session.broadcast_status(), name="broadcast"),
                asyncio.create_task(session.refresh(), name="refresh"),
            ]
            if bundle.check_feeds is not None:
                tasks.append(asyncio.create_task(session.watch_feeds(bundle.check_feeds), name="feeds"))
            app.state.progress = ProgressTracker()
            tasks.append(asyncio.create_task(progress.watch(app.state.progress, bundle.run.status), name="progress"))
            if bundle.camera is not None:
                app.state.live_camera = LiveCamera(bundle.camera, bundle.run.status,
                                                   lambda: getattr(bundle.run, "pause_pending", None))
                tasks.append(asyncio.create_task(app.state.live_camera.run(), name="live-camera"))
            if viewer is not None and bundle.view is not None:
                tasks.append(asyncio.create_task(_view_loop(viewer, bundle.view, config.view_hz), name="view"))
            if config.record_dir is not None and bundle.camera is not None:
                recorder = await asyncio.to_thread(_start_recording, config.record_dir, bundle, session.run_id)
                app.state.recording = str(recorder.path)  # a ROS 2 bag folder (MCAP inside)
                tasks.append(asyncio.create_task(
                    record_loop(session, RecordingFeed(recorder, bundle.run, bundle.camera), config.view_hz),
                    name="record"))
            if config.announce is not None:
                config.announce({"viser_port": app.state.viser_port, "run_id": session.run_id,
                                 "recording": app.state.recording})
            yield
        finally:
            try:
                await asyncio.wait_for(session.shutdown(), timeout=5.0)
            except Exception:
                log.exception("shutdown: session")
            for t in reversed(tasks):
                t.cancel()
            if bundle.driver is not None:
                bundle.driver.stop()  # unblocks a worker waiting on simulated time
            if tasks:
                await asyncio.wait(tasks, timeout=5.0)
            if viewer is not None:
                await asyncio.to_thread(viewer.stop)
            store.close()
            bundle.hold()  # the last word to the robot
            if recorder is not None:
                try:
                    await asyncio.to_thread(recorder.close)
                except Exception:
                    log.exception("shutdown: recording")
            if bundle.close is not None:
                bundle.close()

    app = FastAPI(
        title="stitch console",
        version="0.1.0",
        description=(
            "Supervise STITCH 2.0 augmented-dexterity suturing. Reads are open; control "
            "calls need `Authorization: Bearer <operator token>`; **pause** is accepted "
            "from anyone and logged. Live state on the WebSocket `/api/ws`."
        ),
        lifespan=lifespan,
        docs_url=None,  # Swagger UI and ReDoc load from a CDN: served offline by api.install
        redoc_url=None,
    )
    api.install(app)
    app.add_middleware(SameOrigin, hosts=(config.host, *config.allow_hosts))
    app.include_router(frames_api.router)
    app.include_router(progress.router)
    if config.replay is not None:
        from console.playback import router as playback_router

        app.include_router(playback_router)

    @app.get("/api/config", summary="where the 3D view is; whether this is a replay (read-only)")
    async def ui_config() -> dict[str, Any]:
        replay = None
        if config.replay is not None:
            replay = {**app.state.playhead.state(), "read_only": app.state.read_only,
                      "recording": str(app.state.recording)}
        return {"viser_port": app.state.viser_port, "run_id": app.state.session.run_id, "replay": replay}

    @app.get("/", include_in_schema=False)
    async def index() -> FileResponse:
        return FileResponse(WEB_DIR / "index.html")

    app.mount("/static", StaticFiles(directory=WEB_DIR), name="static")
    return app


def _perception_pool() -> concurrent.futures.ThreadPoolExecutor:
    """Two threads for perception: both images of a pair are segmented side by side (OpenCV
    and torch release the GIL). torch then gets one thread per call: its default (a thread
    per core) in each of the two would oversubscribe the cores, as ``bench needle
    --threads`` notes."""
    import torch

    torch.set_num_threads(1)
    return concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="stitch-perception")


def resume_point_of(store: EventStore) -> Any:
    """Where the trial of an interrupted run goes on, if the log verifies and has one."""
    from console.recovery import interrupted_run, resume_point
    from console.store import StoreError

    try:
        if not store.verify().ok:
            return None  # the session holds on this log and says why
        prev = interrupted_run(store)
        return None if prev is None else resume_point(store, prev)
    except StoreError:
        return None


def _start_recording(folder: Path, bundle: RunBundle, run_id: str) -> Any:
    from console.recorder import RunRecorder

    rec = RunRecorder(folder, bundle.camera.rig, name=f"run-{run_id}")
    robot = getattr(bundle.run, "robot", None)
    if robot is not None:
        rec.record_registration({n: robot.T_left_base(n) for n in ("g1", "g2")})
    return rec


async def _view_loop(viewer: Any, view: Callable[[], Any], hz: float) -> None:
    """Build and push the 3D frame off the event loop; the panel text at the same rate."""
    period = 1.0 / hz
    while True:
        try:
            frame = await asyncio.to_thread(view)
            await asyncio.to_thread(viewer.update, frame)
            await asyncio.to_thread(viewer.refresh_panels)
        except asyncio.CancelledError:
            raise
        except Exception:  # a broken frame must not stop the console
            log.exception("3D view update failed")
        await asyncio.sleep(period)
