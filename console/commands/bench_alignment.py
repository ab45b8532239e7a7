"""`stitch bench alignment`: suture plans from rendered stereo pairs vs the simulator's truth.

Scenes are drawn at random around the scenario across the ranges users try (camera distance
250-450 mm, baseline 40-80 mm, wound width 6-12 mm, height 6-14 mm, 3-10 sutures, lighting
0.6-1.4), each with a new texture. By default the view of the wound is clear, as when the
plan is made (instruments withdrawn); ``--instruments`` keeps the needle in g1's jaw above
the wound and g2 parked, where the planner must follow the wound under the needle or refuse
when an instrument hides an end.

Errors are against ``FrameTruth.plan``: point error = distance of each planned insertion and
extraction point to its true one; width / height error = |estimate - truth|; plan_s = wall
time of the planner alone (rendering excluded).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

RANGES = {
    "camera.distance_mm": (250.0, 450.0),
    "camera.baseline_mm": (40.0, 80.0),
    "wound.width_mm": (6.0, 12.0),
    "wound.height_mm": (6.0, 14.0),
    "wound.sutures": (3, 10),
    "lighting.intensity": (0.6, 1.4),
}


def register(add) -> None:
    p = add("bench", "alignment", "plan vs ground truth on random rendered scenes (mm, s)")
    p.add_argument("--scenario", default=None, help="scenario YAML the scenes are drawn around")
    p.add_argument("--scenarios", type=int, default=50, help="number of scenes (default 50)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scene draws (default 0)")
    p.add_argument("--instruments", action="store_true", help="keep needle and grippers in view")
    p.add_argument("--json", dest="json_out", type=Path, help="write the results as JSON")
    p.set_defaults(func=run)


def draw_scenario(base, rng):
    """A scenario like ``base`` with the ranged values drawn uniformly (sutures: integers)."""
    import dataclasses

    cam = dataclasses.replace(
        base.camera,
        distance_mm=float(rng.uniform(*RANGES["camera.distance_mm"])),
        baseline_mm=float(rng.uniform(*RANGES["camera.baseline_mm"])),
    )
    lo, hi = RANGES["wound.sutures"]
    wound = dataclasses.replace(
        base.wound,
        width_mm=float(rng.uniform(*RANGES["wound.width_mm"])),
        height_mm=float(rng.uniform(*RANGES["wound.height_mm"])),
        sutures=int(rng.integers(lo, hi + 1)),
    )
    light = dataclasses.replace(base.lighting, intensity=float(rng.uniform(*RANGES["lighting.intensity"])))
    return dataclasses.replace(base, camera=cam, wound=wound, lighting=light, seed=int(rng.integers(0, 2**31 - 1)))


def _stats(values) -> dict:
    import numpy as np

    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {"median": None, "p95": None, "max": None}
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def run(args: argparse.Namespace) -> int:
    import numpy as np
    from tqdm import tqdm

    from console.commands.plan import planner_for, render_scenario
    from console.files import load_scenario, write_json
    from console.errors import UserError
    from core.alignment import AlignmentError

    if args.scenarios < 1:
        raise UserError(f"--scenarios: must be >= 1, got {args.scenarios}")
    base = load_scenario(args.scenario)
    draws = np.random.default_rng(args.seed)
    point_err, width_err, height_err, plan_s, scenes, refused = [], [], [], [], [], []
    for k in tqdm(range(args.scenarios), desc="alignment", unit="scene"):
        sc = draw_scenario(base, draws)
        rig, _, pair = render_scenario(sc, sc.seed, clear_view=not args.instruments)
        planner = planner_for(sc, rig)
        record = {
            "seed": sc.seed,
            "distance_mm": sc.camera.distance_mm,
            "baseline_mm": sc.camera.baseline_mm,
            "width_mm": sc.wound.width_mm,
            "height_mm": sc.wound.height_mm,
            "sutures": sc.wound.sutures,
            "lighting": sc.lighting.intensity,
        }
        t0 = time.perf_counter()
        try:
            plan = planner.plan(pair.left, pair.right, rig, sc.wound.sutures, np.random.default_rng(sc.seed))
        except AlignmentError as exc:
            refused.append({**record, "reason": str(exc)})
            continue
        plan_s.append(time.perf_counter() - t0)
        truth = pair.truth.plan
        e = np.concatenate(
            [np.linalg.norm(plan.insertion - truth.insertion, axis=1),
             np.linalg.norm(plan.extraction - truth.extraction, axis=1)]
        ) * 1000.0
        point_err.extend(e.tolist())
        width_err.append(abs(plan.width_m - pair.truth.wound.width) * 1000.0)
        height_err.append(abs(plan.height_m - pair.truth.wound.height) * 1000.0)
        scenes.append({**record, "point_error_mm_max": float(e.max()), "width_error_mm": width_err[-1],
                       "height_error_mm": height_err[-1], "plan_s": plan_s[-1]})

    result = {
        "scenarios": args.scenarios,
        "seed": args.seed,
        "instruments_in_view": bool(args.instruments),
        "planned": len(scenes),
        "refused": len(refused),
        "point_error_mm": _stats(point_err),
        "width_error_mm": _stats(width_err),
        "height_error_mm": _stats(height_err),
        "plan_s": _stats(plan_s),
        "ranges": {k: list(v) for k, v in RANGES.items()},
        "scenes": scenes,
        "refusals": refused,
    }
    print(f"alignment on {args.scenarios} scenes ({'instruments in view' if args.instruments else 'clear view'}):"
          f" {len(scenes)} planned, {len(refused)} refused")
    print(f"  {'metric':<16} {'median':>8} {'p95':>8} {'max':>8}")
    for key in ("point_error_mm", "width_error_mm", "height_error_mm", "plan_s"):
        st = result[key]
        cells = " ".join(f"{v:8.3f}" if v is not None else f"{'-':>8}" for v in st.values())
        print(f"  {key:<16} {cells}")
    for r in refused[:5]:
        print(f"  refused seed {r['seed']}: {r['reason']}")
    if args.json_out is not None:
        write_json(args.json_out, result)
    return 0
