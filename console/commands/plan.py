"""`stitch plan`: render a scenario's stereo pair, plan the sutures, print (and save) the plan."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from console.errors import UserError

# The stereo search covers depths from 0.7x to 1.4x the scenario's working distance: the
# pad seen at up to 45 deg tilt across the image, with room for the wound and instruments.
DEPTH_RANGE = (0.7, 1.4)


def register(add) -> None:
    p = add(None, "plan", "render a scenario, plan the sutures from its stereo pair, print the plan")
    p.add_argument("--scenario", help="scenario YAML (default: all defaults)")
    p.add_argument("--out", type=Path, help="write plan.json and overlay.png into this folder")
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument("--clear-view", action="store_true",
                   help="withdraw the needle and instruments from the view before imaging")
    p.set_defaults(func=run)


def planner_for(scenario, rig):
    from core.alignment import SuturePlanner

    d = scenario.camera.distance_m
    return SuturePlanner.default(rig, DEPTH_RANGE[0] * d, DEPTH_RANGE[1] * d)


def render_scenario(scenario, seed: int, clear_view: bool = False):
    """(rig, scene, RenderedPair) of the scenario's default suturing start (without needle,
    thread and grippers when ``clear_view``), deterministic by seed."""
    import dataclasses

    import numpy as np

    from core.sim.render import render_stereo
    from core.sim.world import make_scene, rig_from_camera

    rng = np.random.default_rng(seed)
    rig = rig_from_camera(scenario.camera)
    scene = make_scene(scenario, rng)
    if clear_view:
        scene = dataclasses.replace(scene, needle=None, thread=None, grippers=())
    return rig, scene, render_stereo(rig, scene, rng, scenario.wound.sutures)


def format_plan(plan) -> str:
    """The plan for people: millimetres, left camera frame."""
    mm = lambda v: "(" + ", ".join(f"{1000 * x:7.2f}" for x in v) + ")"  # noqa: E731
    d = plan.diagnostics
    lines = [
        f"suture plan {plan.plan_hash[:12]}  ({plan.n} sutures, left camera frame, mm)",
        f"  wound  width {plan.width_m * 1000:.2f}  height {plan.height_m * 1000:.2f}  "
        f"length {plan.length_m * 1000:.2f}  spacing {plan.spacing_m * 1000:.2f}",
        f"  thread per suture d {plan.thread_length_m * 1000:.2f}",
        f"  {'#':>2}  {'insertion':>27}  {'extraction':>27}  {'cinch D_i':>9}",
    ]
    for i in range(plan.n):
        lines.append(
            f"  {i + 1:>2}  {mm(plan.insertion[i])}  {mm(plan.extraction[i])}  {plan.cinch_m[i] * 1000:9.2f}"
        )
    lines.append(
        f"  planes: top {d.top_inliers} inliers rms {d.top_rms_m * 1000:.2f}, pad {d.pad_inliers} "
        f"inliers rms {d.pad_rms_m * 1000:.2f}, angle {d.plane_angle_deg:.2f} deg; centre line "
        f"{d.centre_inliers}/{d.centre_points} inliers rms {d.centre_rms_m * 1000:.2f}"
    )
    return "\n".join(lines)


def overlay(image_rgb, plan, rig):
    """The left image with the centre line, suture positions, insertion (blue) and
    extraction (orange) points drawn on it; RGB uint8."""
    import cv2
    import numpy as np

    img = np.ascontiguousarray(image_rgb.copy())
    K = rig.intrinsics

    def px(P):
        return [tuple(int(round(c)) for c in uv) for uv in K.project(np.atleast_2d(P))]

    a, b = px(plan.centreline)
    cv2.line(img, a, b, (255, 255, 0), 1, cv2.LINE_AA)
    for i, (p, q, c) in enumerate(zip(px(plan.insertion), px(plan.extraction), px(plan.positions))):
        cv2.line(img, p, q, (255, 255, 255), 1, cv2.LINE_AA)
        cv2.circle(img, p, 4, (40, 120, 255), -1, cv2.LINE_AA)
        cv2.circle(img, q, 4, (255, 140, 0), -1, cv2.LINE_AA)
        cv2.putText(img, str(i + 1), (q[0] + 6, q[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return img


def run(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from core.alignment import AlignmentError

    from console.commands.render import load_scenario

    scenario = load_scenario(args.scenario)
    seed = scenario.seed if args.seed is None else args.seed
    rig, _, pair = render_scenario(scenario, seed, args.clear_view)
    planner = planner_for(scenario, rig)
    t0 = time.perf_counter()
    try:
        plan = planner.plan(pair.left, pair.right, rig, scenario.wound.sutures, np.random.default_rng(seed))
    except AlignmentError as exc:
        raise UserError(f"cannot plan: {exc}") from exc
    dt = time.perf_counter() - t0
    print(format_plan(plan))
    print(f"  planned in {dt:.2f} s")
    if args.out is not None:
        try:
            args.out.mkdir(parents=True, exist_ok=True)
            (args.out / "plan.json").write_text(plan.to_json() + "\n")
            cv2.imwrite(str(args.out / "overlay.png"), overlay(pair.left, plan, rig)[:, :, ::-1])
        except OSError as exc:
            raise UserError(f"cannot write to {args.out}: {exc.strerror}") from exc
        print(f"wrote {args.out / 'plan.json'} and {args.out / 'overlay.png'}")
    return 0
