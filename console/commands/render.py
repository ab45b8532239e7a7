"""`stitch render`: render one simulated stereo frame and its ground truth to a folder."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from console.errors import UserError
from console.files import load_scenario

LEGEND = {
    0: "background (nothing hit)",
    1: "phantom pad",
    2: "wound surface (ridge faces)",
    3: "wound centre (the slit)",
    4: "needle",
    5: "thread",
    6: "gripper (jaws, wrist, shaft)",
}

HELP = """\
Writes to DIR:
  left.png, right.png   rectified 8-bit RGB stereo pair (with sensor noise)
  depth.npy             (H, W) float32 depth Z in metres, left camera, NaN where empty
  labels.png            (H, W) uint8 class ids, left camera:
{legend}
  labels_right.png      the same for the right camera
  rig.yaml              the rectified calibration, OpenCV FileStorage YAML (K1 D1 K2 D2 R T,
                        R1 R2 P1 P2, image_width/height; T_world_left = left camera pose)
  truth.json            needle pose, wound geometry and the ground-truth suture plan,
                        left camera frame, metres
Without --scenario the default scenario is used (every key at its documented default).
"""


def register(add) -> None:
    p = add(None, "render", "render a simulated stereo frame and its ground truth")
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = HELP.format(legend="\n".join(f"                          {k} = {v}" for k, v in LEGEND.items()))
    p.add_argument("--scenario", default=None, help="scenario YAML file (default: built-in defaults)")
    p.add_argument("--out", required=True, help="output folder (created if missing)")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.set_defaults(func=run)


def truth_json(truth, rig) -> dict:
    """The frame's ground truth as plain JSON data (left camera frame, metres)."""

    def v(a) -> list:
        return [float(x) for x in a] if getattr(a, "ndim", 1) == 1 else [[float(x) for x in row] for row in a]

    needle = None
    if truth.needle is not None:
        n = truth.needle
        needle = {
            "center": v(n.center), "normal": v(n.normal), "radius": n.radius,
            "tip": v(n.tip), "swage": v(n.swage), "arc_rad": n.arc_rad,
            "T_left_needle": v(n.T_left_needle),
        }
    w, plan = truth.wound, truth.plan
    return {
        "frame": "left camera (OpenCV axes: x right, y down, z forward), metres",
        "needle": needle,
        "wound": {
            "centreline": v(w.centreline), "width": w.width, "height": w.height, "length": w.length,
            "top_plane": {"point": v(w.top_point), "normal": v(w.top_normal)},
            "pad_plane": {"point": v(w.pad_point), "normal": v(w.pad_normal)},
            "x_across": v(w.x_across),
        },
        "plan": {
            "positions": v(plan.positions), "insertion": v(plan.insertion),
            "extraction": v(plan.extraction), "spacing": plan.spacing,
            "thread_length_per_suture": plan.thread_length,
        },
        "rig": {"baseline_m": rig.baseline_m, "T_world_left": v(rig.T_world_left)},
    }


def rig_yaml(rig) -> str:
    """The rig's calibration as OpenCV FileStorage YAML, plus the left camera's world pose."""
    import cv2
    import numpy as np

    from core.calibration import calibration_from_rig, opencv_yaml

    text = opencv_yaml(calibration_from_rig(rig))
    fs = cv2.FileStorage("", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY | cv2.FILE_STORAGE_FORMAT_YAML)
    fs.write("T_world_left", np.asarray(rig.T_world_left, dtype=np.float64))
    extra = fs.releaseAndGetString().split("---", 1)[-1].lstrip("\n")
    return text.rstrip("\n") + "\n" + extra


def run(args: argparse.Namespace) -> int:
    import dataclasses

    import cv2
    import numpy as np

    from core.sim.render import render_stereo
    from core.sim.world import make_scene, rig_from_camera

    scenario = load_scenario(args.scenario)
    if args.seed is not None:
        if args.seed < 0:
            raise UserError(f"--seed: must be >= 0, got {args.seed}")
        scenario = dataclasses.replace(scenario, seed=args.seed)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{out}: cannot create the output folder ({exc})") from None
    rng = np.random.default_rng(scenario.seed)
    rig = rig_from_camera(scenario.camera)
    scene = make_scene(scenario, rng)
    pair = render_stereo(rig, scene, rng, n_sutures=scenario.wound.sutures)
    t = pair.truth
    files = {
        "left.png": lambda p: cv2.imwrite(str(p), cv2.cvtColor(pair.left, cv2.COLOR_RGB2BGR)),
        "right.png": lambda p: cv2.imwrite(str(p), cv2.cvtColor(pair.right, cv2.COLOR_RGB2BGR)),
        "labels.png": lambda p: cv2.imwrite(str(p), t.labels_left),
        "labels_right.png": lambda p: cv2.imwrite(str(p), t.labels_right),
        "depth.npy": lambda p: np.save(p, t.depth_left.astype(np.float32)) or True,
        "rig.yaml": lambda p: p.write_text(rig_yaml(rig)) > 0,
        "truth.json": lambda p: p.write_text(json.dumps(truth_json(t, rig), indent=2)) > 0,
    }
    for name, write in files.items():
        try:
            ok = write(out / name)
        except OSError as exc:
            raise UserError(f"{out / name}: cannot write ({exc})") from None
        if ok is False:
            raise UserError(f"{out / name}: cannot write")
    counts = np.bincount(t.labels_left.ravel(), minlength=len(LEGEND))
    print(f"wrote {', '.join(files)} to {out}/")
    print("left labels: " + ", ".join(f"{LEGEND[k].split(' (')[0]} {int(c)}" for k, c in enumerate(counts) if c))
    return 0
