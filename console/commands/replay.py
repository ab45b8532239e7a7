"""`stitch replay RUN.mcap`: a console recording in a read-only 3D view, or its summary.

The view (viser, bound to 127.0.0.1) has a time slider: the left image of the moment, both
tools in the left camera frame (through the recorded registration), the plan's insertion
and extraction points and the needle estimate. Nothing in it commands anything.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from console.errors import UserError


def register(add) -> None:
    p = add(None, "replay", "replay a console recording (ROS 2 bag, MCAP) read-only in a 3D view")
    p.add_argument("recording", type=Path, help="the run's .mcap file (or its folder)")
    p.add_argument("--summary", action="store_true", help="print topics, duration and events, then exit")
    p.add_argument("--host", default="127.0.0.1", help="address of the 3D view (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080, help="3D view port (default 8080)")
    p.set_defaults(func=run)


def summary(rec) -> str:
    lines = [f"{rec.path}: {rec.t1_s - rec.t0_s:.1f} s, {rec.n_images} stereo pairs, "
             f"{len(rec.plans)} plans, {len(rec.needles)} needle estimates, {len(rec.events)} events"]
    for topic, (typ, n) in sorted(rec.topics.items()):
        lines.append(f"  {topic:<40} {typ:<45} {n:>6}")
    for e in rec.events:
        rest = {k: v for k, v in e.items() if k not in ("t", "kind")}
        t = e.get("t")
        lines.append(f"  {'' if t is None else f'{t - rec.t0_s:8.2f} s'}  {e.get('kind')}  {rest if rest else ''}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from console.replay import RecordingError, open_recording

    try:
        rec = open_recording(args.recording)
    except RecordingError as exc:
        raise UserError(str(exc)) from None
    try:
        print(summary(rec))
        if not args.summary:
            _view(rec, args.host, args.port)
    finally:
        rec.close()
    return 0


def _view(rec, host: str, port: int) -> None:
    import numpy as np
    import viser

    from core.geometry import R_to_wxyz

    server = viser.ViserServer(host=host, port=port)
    gui, scene = server.gui, server.scene
    slider = gui.add_slider("time (s)", 0.0, max(rec.t1_s - rec.t0_s, 0.1), 0.05, 0.0)
    image = gui.add_image(np.zeros((48, 64, 3), np.uint8), label="left camera")
    events = gui.add_markdown("")
    scene.add_frame("/camera_left", axes_length=0.02, axes_radius=0.001)
    tools = {a: scene.add_frame(f"/camera_left/{a}", axes_length=0.01, axes_radius=0.0007, visible=False)
             for a in ("g1", "g2")}
    drawn: dict[str, object] = {}

    def show(t_rel: float) -> None:
        t = rec.t0_s + t_rel
        for arm, frame in tools.items():
            T = rec.arm_pose(arm, t)
            if T is not None and arm in rec.registration:
                T_left = rec.registration[arm] @ T
                frame.position, frame.wxyz, frame.visible = T_left[:3, 3], R_to_wxyz(T_left[:3, :3]), True
        plan = rec.latest(rec.plans, t)
        if plan is not None and drawn.get("plan") is not plan:
            drawn["plan"] = plan
            for ns, colour in (("plan/insertion", (40, 120, 255)), ("plan/extraction", (255, 140, 0))):
                if ns in plan:
                    scene.add_point_cloud(f"/camera_left/{ns}", plan[ns], colour, point_size=0.002,
                                          precision="float32")
        needle = rec.latest(rec.needles, t)
        if needle is not None and drawn.get("needle") is not needle:
            drawn["needle"] = needle
            segs = np.stack([needle[:-1], needle[1:]], axis=1)
            scene.add_line_segments("/camera_left/needle", segs, (220, 220, 230), thickness=0.0008)
        pair = rec.image_pair(t)
        if pair is not None:
            image.image = pair[0][::2, ::2]
        past = [e for e in rec.events if e.get("t", rec.t0_s) <= t][-8:]
        events.content = "\n".join(f"- {e.get('t', t) - rec.t0_s:.1f} s **{e.get('kind')}**" for e in past)

    slider.on_update(lambda _: show(float(slider.value)))
    show(0.0)
    print(f"replay: 3D view at http://{host}:{port} (read-only); Ctrl-C to stop", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
