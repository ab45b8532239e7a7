"""`stitch demo`: the supervisory console on the simulated dVRK (the README's first command)."""

from __future__ import annotations

import argparse
import ipaddress
import os
import secrets
import socket
import sys
from pathlib import Path

from console.errors import UserError
from console.files import load_scenario
from console.options import GRASP_TOL_HELP, grasp_tol_mm

DEFAULT_DB = "runs/stitch.db"
DEFAULT_RECORDINGS = "runs/recordings"


def register(add) -> None:
    p = add(None, "demo", "start the supervisory console on the simulator (dashboard + 3D view)")
    p.add_argument("--scenario", default=None, help="scenario YAML (default: built-in defaults)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="dashboard/API port (default 8000)")
    p.add_argument("--viser-port", type=int, default=8080, help="3D view port (default 8080)")
    p.add_argument("--db", default=DEFAULT_DB, help=f"durable event log (default {DEFAULT_DB})")
    p.add_argument("--speed", type=float, default=1.0,
                   help="simulated seconds per wall second, 0.1-20 (default 1 = real time)")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--no-3d", action="store_true", help="do not start the 3D view (viser)")
    p.add_argument("--grasp-tol-mm", type=grasp_tol_mm, default=None, metavar="MM", help=GRASP_TOL_HELP)
    p.add_argument("--robot", choices=("sim", "dds"), default="sim",
                   help="sim: the embedded simulator; dds: a dVRK (or `stitch sim-dvrk --dds`) on ROS 2 topics")
    p.add_argument("--camera", choices=("sim", "dds"), default=None,
                   help="stereo source (default: the robot's: sim, or dds image topics)")
    p.add_argument("--domain", type=int, default=0, help="DDS domain id = ROS_DOMAIN_ID (--robot dds)")
    p.add_argument("--namespace", default="", help="ROS namespace of the dVRK topics (--robot dds)")
    p.add_argument("--registration", type=Path, default=None,
                   help="JSON {g1, g2: 4x4 T_left_base}: each arm's base in the left camera frame (--robot dds)")
    p.add_argument("--workspace", type=Path, default=None, metavar="FILE",
                   help="each arm's reach for the plan check (--robot dds; JSON {\"g1\": {\"lo\": [x,y,z], "
                        "\"hi\": [x,y,z]}, \"g2\": ...}, metres in the arm's base frame; default: what a "
                        "stand-in tells, none on a real dVRK)")
    p.add_argument("--left-topic", default="/stereo/left/image_rect", help="left image topic (--camera dds)")
    p.add_argument("--right-topic", default="/stereo/right/image_rect", help="right image topic (--camera dds)")
    p.add_argument("--task-world", choices=("auto", "sim", "real"), default="auto",
                   help="--robot dds: the stand-in's simulated task physics (sim), the real world's "
                        "(real: no simulator topics), or sim where a stand-in answers (auto, default)")
    p.add_argument("--kinematic-correction", action="store_true",
                   help="wrap DDS arms in the shipped learned correction (the stand-in's simulated arms)")
    p.add_argument("--record", type=Path, default=Path(DEFAULT_RECORDINGS), metavar="DIR",
                   help=f"record each run as a ROS 2 bag (MCAP) here (default {DEFAULT_RECORDINGS})")
    p.add_argument("--no-record", action="store_true", help="do not record the run")
    p.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                   help="another host name the dashboard may be reached by (repeatable); "
                        "the bound address, localhost and 127.0.0.1 always are")
    p.add_argument("--log-key", default=None,
                   help="the event log's key file (default $STITCH_LOG_KEY or ~/.config/stitch/log.key)")
    p.set_defaults(func=run)


def check_ports(host: str, port: int, viser_port: int | None) -> int | None:
    """The API's and the 3D view's ports, each free to listen on (``viser_port`` None: no 3D view)."""
    _check_port(host, port, "port")
    if viser_port is not None:
        if viser_port == port:
            raise UserError("--viser-port must differ from --port")
        _check_port(host, viser_port, "viser-port")
    return viser_port


def _check_port(host: str, port: int, what: str) -> None:
    if not 1 <= port <= 65535:
        raise UserError(f"--{what}: must be a port number 1-65535, got {port}")
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            raise UserError(
                f"--{what} {port}: cannot listen on {host}:{port} ({exc.strerror}); "
                f"is another console running? choose another with --{what}"
            ) from exc


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import math
    from urllib.parse import quote

    import uvicorn

    from console.app import ConsoleConfig, build_simulated_run, create_app

    scenario = load_scenario(args.scenario)
    if args.seed is not None:
        if not 0 <= args.seed <= 2**31 - 1:
            raise UserError(f"--seed: must be between 0 and {2**31 - 1}, got {args.seed}")
        scenario = dataclasses.replace(scenario, seed=args.seed)
    if not (math.isfinite(args.speed) and 0.1 <= args.speed <= 20.0):
        raise UserError(f"--speed: must be between 0.1 and 20, got {args.speed}")
    try:
        loopback = ipaddress.ip_address(args.host).is_loopback
    except ValueError as exc:
        raise UserError(f"--host: not an IP address: {args.host!r}") from exc
    viser_port = check_ports(args.host, args.port, None if args.no_3d else args.viser_port)
    token = os.environ.get("STITCH_OPERATOR_TOKEN") or secrets.token_urlsafe(12)
    if len(token) < 8:
        raise UserError("STITCH_OPERATOR_TOKEN: use at least 8 characters")

    shown = "127.0.0.1" if args.host in ("0.0.0.0", "::") else args.host

    def announce(info: dict) -> None:
        lines = [
            "",
            "stitch console is running on " + ("the dVRK over DDS (domain "
                                                f"{args.domain})" if args.robot == "dds" else "the simulated dVRK"),
            f"  dashboard : http://{shown}:{args.port}/#token={quote(token, safe='')}",
            f"  3D view   : http://{shown}:{info['viser_port']}/" if info.get("viser_port")
            else "  3D view   : off (--no-3d)",
            f"  API docs  : http://{shown}:{args.port}/docs",
            f"  operator token: {token}"
            + ("  (from STITCH_OPERATOR_TOKEN)" if os.environ.get("STITCH_OPERATOR_TOKEN") else ""),
            f"  event log : {args.db}   (check it: stitch log verify --db {args.db})",
            f"  recording : {info['recording']}" if info.get("recording") else "  recording : off",
            f"  pace      : x{args.speed:g} (change it in the dashboard)",
            "  The robot moves only after you approve each suture's plan; PAUSE (or Space) holds it.",
            "  Ctrl-C stops the console; the robot holds.",
        ]
        if not loopback:
            lines.append(
                f"  WARNING: bound to {args.host}: anyone on the network can watch and pause; "
                "the 3D view has no authentication."
            )
        print("\n".join(lines) + "\n", flush=True)

    from console.store import EventStore, StoreError

    for name in args.allow_host:
        if not name or any(c in name for c in "/ :@"):
            raise UserError(f"--allow-host: a host name without port or scheme, got {name!r}")
    from console.app import resume_point_of

    try:  # a bad key file or a database that is not one: a clear error before anything starts
        store = EventStore(Path(args.db), key_path=args.log_key)
        resume = resume_point_of(store)  # a trial the last console left unfinished goes on
        store.close()
    except StoreError as exc:
        raise UserError(str(exc)) from exc
    config = ConsoleConfig(
        db_path=Path(args.db),
        token=token,
        key_path=None if args.log_key is None else Path(args.log_key),
        host=args.host,
        allow_hosts=tuple(args.allow_host),
        scenario=scenario,
        viser_host=args.host,
        viser_port=viser_port,
        speed=args.speed,
        announce=announce,
        record_dir=None if args.no_record else args.record,
        extra={"resume": resume,
               **({} if args.grasp_tol_mm is None else {"grasp_tol_m": args.grasp_tol_mm / 1000.0})},
    )
    camera = args.camera or args.robot
    if camera != args.robot:
        raise UserError(f"--camera {camera} with --robot {args.robot}: the camera must watch the robot's "
                        "world (sim with sim, dds with dds)")
    if args.robot == "dds":
        from console.dds_run import DdsOptions, build_dds_run

        opts = DdsOptions(domain_id=args.domain, namespace=args.namespace, registration=args.registration,
                          workspace=args.workspace,
                          left_topic=args.left_topic, right_topic=args.right_topic,
                          corrections=args.kinematic_correction, task_world=args.task_world)
        print(f"stitch: connecting to the dVRK on DDS domain {args.domain}...", file=sys.stderr, flush=True)
        bundle = build_dds_run(config, opts)  # UserError naming what is missing
    else:
        print("stitch: starting the console (building the simulated scene)...", file=sys.stderr, flush=True)
        try:  # build before serving, so a missing model or a bad scene is a clear error
            bundle = build_simulated_run(config)
        except (OSError, ValueError, RuntimeError) as exc:
            raise UserError(f"cannot start the simulated robot: {exc}") from exc
    config = dataclasses.replace(config, build_run=lambda _c: bundle)
    app = create_app(config)

    class Server(uvicorn.Server):
        def handle_exit(self, sig: int, frame) -> None:
            # Hold first (thread-safe), then let uvicorn close connections and run the
            # lifespan's ordered shutdown, which logs the hold and stops every loop.
            session = getattr(app.state, "session", None)
            if session is not None:
                try:
                    session.pause_now("shutdown")
                except Exception as exc:  # the lifespan's final hold still follows
                    print(f"stitch: hold on exit failed: {exc}", file=sys.stderr)
            super().handle_exit(sig, frame)

    server = Server(
        uvicorn.Config(app, host=args.host, port=args.port, log_level="warning", lifespan="on",
                       ws_ping_interval=5.0, ws_ping_timeout=5.0, timeout_graceful_shutdown=3)
    )
    server.run()
    return 0
