"""`stitch replay RUN.mcap`: a console recording in the dashboard and the 3D view, read-only.

The console's own dashboard and API serve the recording (``console.playback``): status,
progress, camera, event log and metrics as they were at the playback time, with play /
pause, speed and seek. Every command is refused (409 ``read_only``): there is no robot.
``--summary`` prints the topics, the duration and the events instead.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from console.errors import UserError


def register(add) -> None:
    p = add(None, "replay", "replay a console recording (ROS 2 bag, MCAP) read-only in the dashboard and 3D view")
    p.add_argument("recording", type=Path, help="the run's .mcap file (or its folder)")
    p.add_argument("--summary", action="store_true", help="print topics, duration and events, then exit")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="dashboard port (default 8000)")
    p.add_argument("--viser-port", type=int, default=8080, help="3D view port (default 8080)")
    p.add_argument("--no-3d", action="store_true", help="do not start the 3D view (viser)")
    p.add_argument("--speed", type=float, default=1.0, help="playback speed, 0.1-20 (default 1)")
    p.add_argument("--paused", action="store_true", help="start paused at the beginning")
    p.set_defaults(func=run)


def summary(rec) -> str:
    lines = [f"{rec.path}: {rec.t1_s - rec.t0_s:.1f} s, {rec.n_images} stereo pairs, "
             f"{len(rec.plans)} plans, {len(rec.needles)} needle estimates, {len(rec.events)} events"]
    for topic, (typ, n) in sorted(rec.topics.items()):
        lines.append(f"  {topic:<40} {typ:<45} {n:>6}")
    for r in rec.records():
        lines.append(f"  {r.t_wall - rec.t0_s:8.2f} s  {r.kind}  {r.data if r.data else ''}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import secrets

    import uvicorn

    from console.app import ConsoleConfig, create_app
    from console.commands.demo import check_ports
    from console.replay import RecordingError, open_recording

    if not (math.isfinite(args.speed) and 0.1 <= args.speed <= 20.0):
        raise UserError(f"--speed: must be between 0.1 and 20, got {args.speed}")
    try:
        rec = open_recording(args.recording)
    except RecordingError as exc:
        raise UserError(str(exc)) from None
    try:
        print(summary(rec) if args.summary else summary(rec).splitlines()[0])
        if args.summary:
            return 0
        viser_port = check_ports(args.host, args.port, None if args.no_3d else args.viser_port)
        shown = "127.0.0.1" if args.host in ("0.0.0.0", "::") else args.host

        def announce(info: dict) -> None:
            print("\n".join([
                "", f"stitch REPLAY of run {info['run_id']} (read-only: nothing reaches a robot)",
                f"  dashboard : http://{shown}:{args.port}/",
                f"  3D view   : http://{shown}:{info['viser_port']}/" if info.get("viser_port") else "  3D view   : off",
                f"  recording : {info['recording']}", "  Ctrl-C stops the replay.", ""]), flush=True)

        config = ConsoleConfig(db_path=rec.path, token=secrets.token_urlsafe(12),  # neither is used
                               host=args.host, viser_host=args.host, viser_port=viser_port,
                               speed=args.speed, replay=rec, announce=announce,
                               extra={"play": not args.paused})
        uvicorn.Server(uvicorn.Config(create_app(config), host=args.host, port=args.port, log_level="warning",
                                      lifespan="on", timeout_graceful_shutdown=3)).run()
    finally:
        rec.close()
    return 0
