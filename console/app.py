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
import contextlib
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, AsyncIterator, Callable

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from console import api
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


@dataclass(frozen=True)
class ConsoleConfig:
    db_path: Path
    token: str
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

    def command(self, name: str, args: dict[str, Any]):
        return self.session.command_threadsafe(name, args)

    def open_presence(self) -> Any:
        return self.session.presence.open_client("viser", sticky=True)

    def plan_hash(self) -> str | None:
        return self.session.plan_hash()

    def status_text(self) -> str:
        s = self.session.status()
        hold = "**HOLDING**" if s["paused"] else ("waiting for approval" if s["awaiting_approval"] else "")
        lines = [
            f"**Suture {s['suture']} of {s['n_sutures']}** · phase `{s['phase']}` {hold}",
            f"Robot: {', '.join(f'{k} {v}' for k, v in s['robot'].items()) or '–'}",
        ]
        n = s.get("needle")
        if n and n.get("found"):
            lines.append(f"Needle: {n.get('quality', '')}, conf {n.get('confidence', 0):.2f}")
        if s["plan"]:
            lines.append(f"Plan `{s['plan']['hash'][:12]}`")
        return "  \n".join(lines)


def _default_build_run(config: ConsoleConfig) -> RunBundle:
    from console.simrun import build_simulated_run

    return build_simulated_run(config)


def create_app(config: ConsoleConfig) -> FastAPI:
    """The console app; nothing starts until its lifespan runs (uvicorn or ``TestClient``)."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = EventStore(config.db_path)
        bundle = await asyncio.to_thread(config.build_run or _default_build_run, config)
        session = Session(
            store, bundle.run, presence_timeout_s=config.presence_timeout_s,
            sim_time=bundle.sim_time, set_speed=bundle.set_speed, speed=config.speed,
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
                await asyncio.to_thread(viewer.start)
                app.state.viser_port = viewer.port
            tasks = [
                asyncio.create_task(session.owner(), name="owner"),
                asyncio.create_task(session.watchdog(), name="watchdog"),
                asyncio.create_task(session.broadcast_status(), name="broadcast"),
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
    )
    api.install(app)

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
