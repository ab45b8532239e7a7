"""`stitch plan`: plan the sutures from a stereo pair (a rendered scenario's, or the user's own
images with their calibration), print (and save) the plan."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from console.errors import UserError

# The stereo search covers depths from 0.7x to 1.4x the scenario's working distance: the
# pad seen at up to 45 deg tilt across the image, with room for the wound and instruments.
DEPTH_RANGE = (0.7, 1.4)
# For the user's own images, without a scenario: the paper's working distances with room.
IMAGE_DEPTH_MM = (200.0, 500.0)
MAX_SUTURES = 20


def register(add) -> None:
    p = add(None, "plan", "plan the sutures from a stereo pair: a rendered scenario's or your own images")
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = """\
Sources:
  stitch plan [--scenario S.yaml] [--seed N] [--clear-view]      render a scenario, plan it
  stitch plan --left L.png --right R.png --calib rig.yaml        your own stereo pair
  stitch plan --bag RUN.mcap --left-topic /stereo/left/image_rect --right-topic /stereo/right/image_rect
                                                                 a ROS 2 bag (.mcap, .db3 or its folder)
  stitch plan --folder PAIRS/ --calib rig.yaml                   a folder of pairs (left/ + right/,
                                                                 or left*.png + right*.png)
A bag's camera info is read from the camera_info topics beside the image topics (or give
--calib for raw images); `--frame N` picks the N-th stereo pair (default 1).
With --calib alone it is an OpenCV FileStorage YAML (K1 D1 K2 D2 R T, image size; as
`stitch calib --out` or `stitch render` write it); with --ros-right it is the LEFT camera's
ROS camera_info YAML and --ros-right the right camera's. Raw images are rectified with the
calibration (already-rectified calibrations are used as they are). The plan is in the
(rectified) left camera frame, metres in plan.json, mm on screen."""
    p.add_argument("--scenario", help="scenario YAML (default: all defaults)")
    p.add_argument("--out", type=Path, help="write plan.json and overlay.png into this folder")
    p.add_argument("--seed", type=int, help="override the scenario's seed (images: RANSAC seed, default 0)")
    p.add_argument("--clear-view", action="store_true",
                   help="withdraw the needle and instruments from the view before imaging")
    own = p.add_argument_group("your own images")
    own.add_argument("--left", type=Path, help="left camera image (PNG, JPEG, ...)")
    own.add_argument("--right", type=Path, help="right camera image")
    own.add_argument("--calib", type=Path, help="stereo calibration YAML (see below)")
    own.add_argument("--ros-right", type=Path, metavar="RIGHT.yaml",
                     help="right camera's ROS camera_info YAML (then --calib is the left one's)")
    rec = p.add_argument_group("recorded images")
    rec.add_argument("--bag", type=Path, help="ROS 2 bag: its folder, .mcap or .db3 file")
    rec.add_argument("--left-topic", default="/stereo/left/image_rect", help="left image topic in the bag")
    rec.add_argument("--right-topic", default="/stereo/right/image_rect", help="right image topic in the bag")
    rec.add_argument("--folder", type=Path, help="folder of stereo pairs (needs --calib)")
    rec.add_argument("--frame", type=int, default=1, help="which stereo pair of the bag or folder (default 1)")
    own.add_argument("--sutures", type=int, help="number of sutures n (default: the scenario's, 6)")
    own.add_argument("--depth-range", type=float, nargs=2, metavar=("MIN_MM", "MAX_MM"),
                     help=f"depths the stereo search covers, mm (default {IMAGE_DEPTH_MM[0]:g} "
                          f"{IMAGE_DEPTH_MM[1]:g})")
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
    import numpy as np

    from core.alignment import SuturePlanner

    own = [args.left, args.right, args.calib]
    if args.bag is not None or args.folder is not None:
        if args.scenario is not None or args.clear_view or args.left is not None or args.right is not None:
            raise UserError("--bag/--folder plan recorded images: not with --scenario, --clear-view, --left or --right")
        if args.bag is not None and args.folder is not None:
            raise UserError("give one of --bag and --folder")
        rig, left, right = load_recorded_pair(args)
        z_min, z_max = _depth_range_m(args.depth_range)
        n = _sutures(args.sutures, 6)
        planner = SuturePlanner.default(rig, z_min, z_max)
        seed = 0 if args.seed is None else args.seed
    elif any(v is not None for v in own) or args.ros_right is not None:
        if args.scenario is not None or args.clear_view:
            raise UserError("--scenario and --clear-view are for rendered scenarios, not with --left/--right/--calib")
        if any(v is None for v in own):
            raise UserError("planning from your own images needs all of --left, --right and --calib")
        rig, left, right = load_stereo_pair(args.left, args.right, args.calib, args.ros_right)
        z_min, z_max = _depth_range_m(args.depth_range)
        n = _sutures(args.sutures, 6)
        planner = SuturePlanner.default(rig, z_min, z_max)
        seed = 0 if args.seed is None else args.seed
    else:
        if args.depth_range is not None:
            raise UserError("--depth-range is for your own images (a scenario sets its own)")
        from console.files import load_scenario

        scenario = load_scenario(args.scenario)
        seed = scenario.seed if args.seed is None else args.seed
        rig, _, pair = render_scenario(scenario, seed, args.clear_view)
        left, right = pair.left, pair.right
        n = _sutures(args.sutures, scenario.wound.sutures)
        planner = planner_for(scenario, rig)
    return _plan_and_report(planner, left, right, rig, n, np.random.default_rng(seed), args.out)


def _plan_and_report(planner, left, right, rig, n: int, rng, out: Path | None) -> int:
    import cv2

    from core.alignment import AlignmentError

    t0 = time.perf_counter()
    try:
        plan = planner.plan(left, right, rig, n, rng)
    except AlignmentError as exc:
        raise UserError(f"cannot plan: {exc}") from exc
    dt = time.perf_counter() - t0
    print(format_plan(plan))
    print(f"  planned in {dt:.2f} s")
    if out is not None:
        try:
            out.mkdir(parents=True, exist_ok=True)
            (out / "plan.json").write_text(plan.to_json() + "\n")
            cv2.imwrite(str(out / "overlay.png"), overlay(left, plan, rig)[:, :, ::-1])
        except OSError as exc:
            raise UserError(f"cannot write to {out}: {exc.strerror}") from exc
        print(f"wrote {out / 'plan.json'} and {out / 'overlay.png'}")
    return 0


def _sutures(n: int | None, default: int) -> int:
    n = default if n is None else n
    if not 1 <= n <= MAX_SUTURES:
        raise UserError(f"--sutures: must be between 1 and {MAX_SUTURES}, got {n}")
    return n


def _depth_range_m(mm: list[float] | None) -> tuple[float, float]:
    lo, hi = IMAGE_DEPTH_MM if mm is None else mm
    if not (0 < lo < hi < 10_000):
        raise UserError(f"--depth-range: need 0 < MIN_MM < MAX_MM (< 10 m), got {lo:g} {hi:g}")
    return lo / 1000.0, hi / 1000.0


def load_recorded_pair(args: argparse.Namespace):
    """(rectified rig, left RGB, right RGB): the ``--frame``-th pair of ``--bag`` or ``--folder``."""
    from console.backends.cameras import BagFrames, CameraError, FolderFrames
    from core.control.ports import StaleFrames

    from console.commands.calib import load_calibration

    if args.frame < 1:
        raise UserError(f"--frame: must be >= 1, got {args.frame}")
    cal = None
    if args.calib is not None:
        ros = (str(args.calib), str(args.ros_right)) if args.ros_right is not None else None
        cal = load_calibration(opencv=None if ros else str(args.calib), ros=ros)
    try:
        if args.bag is not None:
            source = BagFrames(args.bag, args.left_topic, args.right_topic, calibration=cal)
            frame = source.first() if args.frame == 1 else source.grab(args.frame - 1)[-1]
        else:
            if cal is None:
                raise UserError("--folder needs --calib (the stereo calibration of the images)")
            source = FolderFrames(args.folder, cal)
            frame = source.grab(args.frame)[-1]
    except CameraError as exc:
        raise UserError(str(exc)) from None
    except StaleFrames as exc:
        raise UserError(f"--frame {args.frame}: {exc}") from None
    return source.rig, frame.left, frame.right


def read_image(path: Path, which: str):
    """An image file as (H, W, 3) uint8 RGB; UserError naming the file if it cannot be read."""
    import cv2

    if not path.is_file():
        raise UserError(f"{path}: {which} image not found")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise UserError(f"{path}: cannot read the {which} image (not an image file OpenCV reads?)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def load_stereo_pair(left: Path, right: Path, calib: Path, ros_right: Path | None = None):
    """(rectified rig, left RGB, right RGB): the images read, checked against the
    calibration's image size and rectified with it."""
    from core.calibration import CalibrationError, rectify

    from console.commands.calib import load_calibration

    if ros_right is None:
        cal = load_calibration(opencv=str(calib))
    else:
        cal = load_calibration(ros=(str(calib), str(ros_right)))
    try:
        rect = rectify(cal)
    except (CalibrationError, ValueError) as exc:
        raise UserError(f"{calib}: cannot rectify this calibration: {exc}") from None
    L, R = read_image(left, "left"), read_image(right, "right")
    w, h = cal.image_size
    for path, img in ((left, L), (right, R)):
        if img.shape[:2] != (h, w):
            raise UserError(
                f"{path}: image is {img.shape[1]}x{img.shape[0]} but the calibration is for "
                f"{w}x{h} (images from another camera mode, or resized?)"
            )
    L, R = rect.apply(L, R)
    return rect.rig, L, R
