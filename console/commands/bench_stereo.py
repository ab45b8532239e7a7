"""`stitch bench stereo`: the disparity backend against ground truth.

Two sets:

* the real Middlebury 2003 "Cones" pair (``shared/data/middlebury-cones``, beside the repo
  or inside it): bad-2 = share of the ground-truth pixels that get a disparity whose error
  exceeds 2 px, and valid_frac = share of the ground-truth pixels that get one; the
  backend is the default SGBM searching 0-63 px (the pair's range);
* rendered scenes drawn like ``stitch bench alignment``'s, against the renderer's depth:
  the same measures (1 px threshold as well), and the depth error on the wound's top in mm.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

DATA = Path("data") / "middlebury-cones"


def register(add) -> None:
    p = add("bench", "stereo", "disparity accuracy on Middlebury cones and on rendered scenes")
    p.add_argument("--scenario", default=None, help="scenario YAML the rendered scenes are drawn around")
    p.add_argument("--scenarios", type=int, default=10, help="rendered scenes (default 10, 0 = none)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scene draws (default 0)")
    p.add_argument("--data", type=Path, help="folder of the Middlebury pair (default: shared/data/...)")
    p.add_argument("--json", dest="json_out", type=Path, help="write the results as JSON")
    p.set_defaults(func=run)


def middlebury_dir(override: Path | None) -> Path:
    """The Middlebury folder: --data, else shared/ inside the repo or beside it (CI)."""
    from console.errors import UserError

    if override is not None:
        candidates = [override]
    else:
        repo = Path(__file__).resolve().parents[2]
        candidates = [repo / "shared" / DATA, repo.parent / "shared" / DATA]
    for c in candidates:
        if all((c / f).is_file() for f in ("left.png", "right.png", "disp_left.tif")):
            return c
    raise UserError(
        "Middlebury cones pair not found (need left.png, right.png, disp_left.tif) in "
        + " or ".join(str(c) for c in candidates) + "; pass --data DIR"
    )


def score(disparity, truth, thresholds=(1.0, 2.0)) -> dict:
    """valid_frac, bad-t rates and median |error| over the pixels with truth (finite, > 0)."""
    import numpy as np

    has_truth = np.isfinite(truth) & (truth > 0)
    got = has_truth & np.isfinite(disparity)
    err = np.abs(disparity[got] - truth[got])
    out = {"valid_frac": float(got.sum() / max(has_truth.sum(), 1))}
    for t in thresholds:
        out[f"bad{t:g}"] = float((err > t).mean()) if err.size else None
    out["median_abs_px"] = float(np.median(err)) if err.size else None
    return out


def bench_middlebury(folder: Path) -> dict:
    import cv2

    from core.stereo import SgbmBackend, SgbmParams

    try:  # the pair's TIFF carries a private tag OpenCV warns about on every read
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    except AttributeError:
        pass
    left = cv2.imread(str(folder / "left.png"), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(folder / "right.png"), cv2.IMREAD_GRAYSCALE)
    truth = cv2.imread(str(folder / "disp_left.tif"), cv2.IMREAD_UNCHANGED)
    backend = SgbmBackend(SgbmParams(min_disparity=0, num_disparities=64))
    t0 = time.perf_counter()
    disparity = backend.compute(left, right)
    ms = (time.perf_counter() - t0) * 1000.0
    return {**score(disparity, truth.astype("float32")), "ms": ms, "params": vars(backend.params)}


def bench_rendered(base, n: int, seed: int) -> dict:
    import numpy as np
    from tqdm import tqdm

    from console.commands.bench_alignment import draw_scenario
    from console.commands.plan import DEPTH_RANGE
    from core.sim.render import render_stereo
    from core.sim.scene import Label
    from core.sim.world import make_scene, rig_from_camera
    from core.stereo import SgbmBackend, to_gray

    draws = np.random.default_rng(seed)
    rows = []
    for _ in tqdm(range(n), desc="stereo", unit="scene"):
        sc = draw_scenario(base, draws)
        rng = np.random.default_rng(sc.seed)
        rig = rig_from_camera(sc.camera)
        pair = render_stereo(rig, make_scene(sc, rng), rng, sc.wound.sutures)
        d = sc.camera.distance_m
        backend = SgbmBackend.for_rig(rig, DEPTH_RANGE[0] * d, DEPTH_RANGE[1] * d)
        t0 = time.perf_counter()
        disparity = backend.compute(to_gray(pair.left), to_gray(pair.right))
        ms = (time.perf_counter() - t0) * 1000.0
        truth = rig.disparity_from_depth(pair.truth.depth_left)
        # The phantom only: the untextured instruments are not what the matcher is for.
        phantom = np.isin(pair.truth.labels_left, [Label.PAD, Label.WOUND_SURFACE, Label.WOUND_CENTER])
        s = score(np.where(phantom, disparity, np.nan), np.where(phantom, truth, np.nan))
        top = (pair.truth.labels_left == Label.WOUND_CENTER) | (pair.truth.labels_left == Label.WOUND_SURFACE)
        z = rig.depth_from_disparity(disparity)
        ok = top & np.isfinite(z)
        s["wound_depth_error_mm"] = float(np.median(np.abs(z[ok] - pair.truth.depth_left[ok])) * 1000.0)
        rows.append({**s, "ms": ms, "num_disparities": backend.params.num_disparities})

    def med(key):
        vals = [r[key] for r in rows if r[key] is not None]
        return float(np.median(vals)) if vals else None

    keys = ("valid_frac", "bad1", "bad2", "median_abs_px", "wound_depth_error_mm", "ms")
    return {"scenes": n, **{k: med(k) for k in keys}, "per_scene": rows}


def run(args: argparse.Namespace) -> int:
    from console.files import load_scenario, write_json
    from console.errors import UserError

    if args.scenarios < 0:
        raise UserError(f"--scenarios: must be >= 0, got {args.scenarios}")
    mb = bench_middlebury(middlebury_dir(args.data))
    result = {"bad2": mb["bad2"], "valid_frac": mb["valid_frac"], "middlebury": mb}
    print("stereo backend: OpenCV SGBM 3-way")
    print(f"  {'set':<22} {'valid':>7} {'bad-1':>7} {'bad-2':>7} {'med px':>7} {'ms':>7}")

    def row(name, r):
        f = lambda v, pct=True: f"{'-':>7}" if v is None else (f"{100 * v:6.1f}%" if pct else f"{v:7.2f}")  # noqa: E731
        print(f"  {name:<22} {f(r['valid_frac'])} {f(r['bad1'])} {f(r['bad2'])} "
              f"{f(r['median_abs_px'], False)} {f(r['ms'], False)}")

    row("middlebury cones", mb)
    if args.scenarios:
        rendered = bench_rendered(load_scenario(args.scenario), args.scenarios, args.seed)
        result["rendered"] = rendered
        row(f"rendered x{args.scenarios} (median)", rendered)
        print(f"  wound top depth error, median of scene medians: {rendered['wound_depth_error_mm']:.3f} mm")
    if args.json_out is not None:
        write_json(args.json_out, result)
    return 0
