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
import concurrent.futures
import contextlib
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, AsyncIterator, Callable

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from console import api
from console.guard import SameOrigin, guard_viser
from console.session import RunPort, Session
from console.store import EventStore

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
    build_run: Callable[["ConsoleConfig"], RunBundle] | None = None
    announce: Callable[[dict[str, Any]], None] | None = None  # called once everything runs
    extra: dict[str, Any] = field(default_factory=dict)


class _ViewerHooks:
    """The panel's bridge to the session (called on viser's threads)."""

    def __init__(self, session: Session, token: str) -> None:
        self.session, self.token = session, token

    def check_token(self, token: str) -> bool:
        import hmac

        return bool(token) and hmac.compare_digest(token.encode(), self.token.encode())

    def pause_now(self, source: str, authenticated: bool) -> None:
        self.session.pause_from_thread(source, authenticated)

    def submit(self, cmd: Any) -> concurrent.futures.Future:
        return self.session.submit_threadsafe(cmd)

    def open_presence(self) -> Any:
        return self.session.presence.open_client("viser", sticky=True)

    def status_text(self) -> str:
        s = self.session.status()
        hold = "**HOLDING**" if s["paused"] else ("waiting for approval" if s["awaiting_approval"] else "")
        lines = [
            f"**Suture {s['suture']} of {s['n_sutures']}** · phase `{s['phase']}` {hold}",
            f"Robot: {robot_text(s['robot'])}",
        ]
        n = s.get("needle")
        if n and n.get("found"):
            lines.append(f"Needle: {n.get('quality', '')}, conf {n.get('confidence', 0):.2f}")
        if s["plan"]:
            lines.append(f"Plan `{s['plan']['hash'][:12]}`")
        return "  \n".join(lines)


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
    """The controller on the simulated dVRK, with time passing in real time (x ``speed``).

    The run builds its simulator with the driver's lock as the simulator's guard, so the
    100 Hz stepping thread, the controller's worker thread and a pause from any thread
    never interleave inside the simulator; then the run's time driver is swapped for the
    real-time one (headless trials fast-forward instead).
    """
    import dataclasses as dc

    from console.realtime import RealTimeDriver
    from console.weights import shipped_corrections
    from core.control.runner import SutureRun, trial_config
    from core.scenario import scenario_from_dict

    scenario = config.scenario or scenario_from_dict(None)
    driver = RealTimeDriver(speed=config.speed)
    run = SutureRun(
        scenario, trial_config(config.extra.get("trial_config", "stitch2")), scenario.seed,
        _perception(scenario), corrections=shipped_corrections(), model_perception_time=False,
        sim_guard=driver.lock,
    )
    run.sim.driver = driver
    run.robot = dc.replace(run.robot, driver=driver)
    driver.attach(run.sim.step, clock=lambda: run.sim.time_s)

    def set_speed(factor: float) -> None:
        driver.speed = factor

    return RunBundle(
        run=run, hold=lambda: run.robot.hold(), sim_time=lambda: run.t_s, driver=driver,
        view=SimView(run).frame, set_speed=set_speed, T_world_left=run.rig.T_world_left,
    )


class SimView:
    """Builds the 3D view's frames from the run's snapshots (world frame), off the loop.

    The scene pointcloud is what the stereo camera measures (SGBM on a half-size pair of
    the current scene, voxel-downsampled), recomputed only when the scene changed: a new
    plan or a finished stitch. Plan and needle estimate come in the left camera frame.
    """

    SCENE_VOXEL_M = 0.0015  # ~15k points over the 18 cm work site: light for the browser

    def __init__(self, run: Any) -> None:
        self.run = run
        self.T_world_left = run.rig.T_world_left
        self._scene_key: tuple | None = None
        self._scene: tuple[Any, Any] | None = None
        self._scene_version = 0
        self._image_id: int | None = None
        self._image_version = 0

    def _scene_cloud(self) -> tuple[Any, Any]:
        import numpy as np

        from core.sim import physics as ph
        from core.sim.render import render_stereo
        from core.stereo import SgbmBackend, pointcloud, resize_image, scaled_rig, voxel_downsample

        run = self.run
        world = ph.with_rendered_thread(run.world)
        pair = render_stereo(run.rig, world.scene, np.random.default_rng(0), world.n_sutures)
        rig2 = scaled_rig(run.rig, 0.5)
        L, R = resize_image(pair.left, rig2), resize_image(pair.right, rig2)
        d = run.scenario.camera.distance_m
        disp = SgbmBackend.for_rig(rig2, 0.6 * d, 1.5 * d).compute(L, R)
        cloud = pointcloud(disp, rig2, L)  # left camera frame
        Pw = cloud.points @ self.T_world_left[:3, :3].T + self.T_world_left[:3, 3]
        keep = (np.abs(Pw[:, 0]) < 0.09) & (np.abs(Pw[:, 1]) < 0.09) & (Pw[:, 2] > -0.01) & (Pw[:, 2] < 0.08)
        # the work site, not stereo outliers far off; one point per voxel: even density
        down = voxel_downsample(cloud.select(keep), self.SCENE_VOXEL_M)
        Pw = down.points @ self.T_world_left[:3, :3].T + self.T_world_left[:3, 3]
        return Pw.astype(np.float32), np.asarray(down.colours, dtype=np.uint8)

    def frame(self) -> Any:
        import numpy as np

        from console.session import needle_world, plan_world
        from console.viewer import NeedleCircle, ViewFrame

        s = self.run.status()
        plan = plan_world(s, self.T_world_left)
        key = (s.plan_hash, len(s.stitches_world))
        if plan is not None and key != self._scene_key:
            self._scene_key = key
            self._scene = self._scene_cloud()
            self._scene_version += 1
        if s.left_image is not None and id(s.left_image) != self._image_id:
            self._image_id = id(s.left_image)
            self._image_version += 1
        n = needle_world(s, self.T_world_left)
        needle = None
        if n is not None and n.get("found"):
            needle = NeedleCircle(np.array(n["center_world"]), np.array(n["normal_world"]), n["radius_m"],
                                  np.array(n["tip_world"]), np.array(n["swage_world"]), n["sigma_m"],
                                  str(n["quality"]))
        K = self.run.rig.intrinsics
        img = s.left_image
        return ViewFrame(
            grippers=tuple((g, T, float(s.robot.get(g, {}).get("jaw_rad", 0.0)))
                           for g, T in s.gripper_poses_world.items()),
            thread=s.thread_points_world,
            stitches=tuple(s.stitches_world),
            needle_points=s.needle_points_world,
            needle=needle,
            plan_hash="" if plan is None else plan["hash"],
            insertion=None if plan is None else plan["insertion"],
            extraction=None if plan is None else plan["extraction"],
            next_index=s.suture - 1,
            centreline=None if plan is None else plan["centreline"],
            scene_points=None if self._scene is None else self._scene[0],
            scene_colors=None if self._scene is None else self._scene[1],
            scene_version=self._scene_version,
            image=None if img is None else img[::4, ::4].copy(),
            image_version=self._image_version,
            T_world_left=self.T_world_left,
            fov_y_rad=float(2 * np.arctan(K.height / (2 * K.fy))),
            aspect=K.width / K.height,
        )


def _perception(scenario: Any) -> Any:
    """The paper's perception pipeline (stereo alignment + needle EKF) behind the run's port."""
    from console.weights import load_needle_segmenter
    from core.control.runner import PipelinePerception
    from core.sim.world import rig_from_camera

    return PipelinePerception.default(rig_from_camera(scenario.camera), scenario, load_needle_segmenter())


def create_app(config: ConsoleConfig) -> FastAPI:
    """The console app; nothing starts until its lifespan runs (uvicorn or ``TestClient``)."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # Worker threads for the controller's step, the views and the log: never starve
        # the log writes that acknowledge a pause behind a long step.
        asyncio.get_running_loop().set_default_executor(
            concurrent.futures.ThreadPoolExecutor(16, thread_name_prefix="stitch-worker"))
        store = EventStore(config.db_path, key_path=config.key_path)
        bundle = await asyncio.to_thread(config.build_run or _default_build_run, config)
        session = Session(
            store, bundle.run, presence_timeout_s=config.presence_timeout_s,
            sim_time=bundle.sim_time, set_speed=bundle.set_speed, speed=config.speed,
            T_world_left=bundle.T_world_left, hold_fallback=bundle.hold,
        )
        app.state.session, app.state.token, app.state.config = session, config.token, config
        app.state.viser_port = None
        viewer = None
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
            if viewer is not None and bundle.view is not None:
                tasks.append(asyncio.create_task(_view_loop(viewer, bundle.view, config.view_hz), name="view"))
            if config.announce is not None:
                config.announce({"viser_port": app.state.viser_port, "run_id": session.run_id})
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

    @app.get("/api/config", summary="where the 3D view is")
    async def ui_config() -> dict[str, Any]:
        return {"viser_port": app.state.viser_port, "run_id": app.state.session.run_id}

    @app.get("/", include_in_schema=False)
    async def index() -> FileResponse:
        return FileResponse(WEB_DIR / "index.html")

    app.mount("/static", StaticFiles(directory=WEB_DIR), name="static")
    return app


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
