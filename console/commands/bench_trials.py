"""`stitch bench trials`: the paper's Table I experiment in simulation.

Every configuration runs the same ``--trials`` scenes (trial k uses seed S + k, so the
methods are compared on identical starts), each a full headless suturing trial: the real
perception on rendered images, the calibrated simulated dVRK, the task physics, the
scripted supervisor for the "+ k corrections" rows. Prints Table I beside the paper's
figures, writes a histogram of sutures per method (the paper's figure) as PNG and, with
``--json OUT``, the metrics per configuration (exactly the issue's keys) plus ``_meta``
(seed, scenario, histograms, wall times).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from console.errors import UserError

DEFAULT_CONFIGS = "stitch1,stitch1+2,no-thread,no-ekf,stitch2,stitch2+1,stitch2+2"
JSON_KEYS = ("avg_sutures", "std_sutures", "single_suture_success_rate", "closure_rate",
             "mean_time_per_suture_s", "errors", "needle_estimate_success_rate")


def register(add) -> None:
    p = add("bench", "trials", "Table I: suturing trials per method, with error types and a histogram")
    p.add_argument("--scenario", type=Path, default=None, metavar="FILE", help="scenario YAML (default: defaults)")
    p.add_argument("--trials", type=int, default=15, help="trials per configuration")
    p.add_argument("--seed", type=int, default=0, help="trial k uses seed S + k")
    p.add_argument("--configs", default=DEFAULT_CONFIGS, help="comma-separated configurations")
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    p.add_argument("--weights", type=Path, default=None, help="needle U-Net weights (default: shipped)")
    p.add_argument("--json", type=Path, default=None, metavar="OUT", help="write the metrics here")
    p.add_argument("--png", type=Path, default=None, metavar="OUT",
                   help="histogram PNG (default: next to --json, else trials_histogram.png)")
    p.add_argument("--events", type=Path, default=None, metavar="OUT",
                   help="write every trial's events as JSON lines")
    p.set_defaults(func=run)


# --- worker side (one process: perception and calibration loaded once) ---------------------

_WORKER: dict = {}


def _init_worker(scenario_dict: dict, weights: str | None) -> None:
    import cv2

    from console.weights import load_needle_segmenter, shipped_corrections
    from core.perception import PipelinePerception
    from core.scenario import scenario_from_dict
    from core.sim.world import rig_from_camera

    cv2.setNumThreads(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    scenario = scenario_from_dict(scenario_dict)
    rig = rig_from_camera(scenario.camera)
    segmenter = load_needle_segmenter(None if weights is None else Path(weights))
    perception = PipelinePerception.default(rig, scenario.camera.distance_m, segmenter, scenario.needle.radius_m)
    _WORKER.update(scenario=scenario, perception=perception, corrections=shipped_corrections())


def _run_family(job: tuple[tuple[str, ...], int]) -> tuple[int, dict[str, list[dict]], float]:
    """One seed's trials of one method under every requested number of corrections; the
    run forks where a correction is first needed (identical events, a fraction of the work)."""
    from core.sim.bench import run_family, trial_config
    from core.sim.trial import SimTrial

    names, seed = job
    t0 = time.perf_counter()

    def make(cfg):
        return SimTrial(_WORKER["scenario"], cfg, seed, _WORKER["perception"], corrections=_WORKER["corrections"])

    fam = run_family([trial_config(n) for n in names], make)
    return seed, {n: [e.to_dict() for e in evs] for n, evs in fam.items()}, time.perf_counter() - t0


# --- the table and the figure ------------------------------------------------------------------


def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def format_table(rows: dict[str, dict], paper: dict[str, dict]) -> str:
    head = (f"{'method':<11} {'sutures':>13} {'succ %':>13} {'closure %':>13} {'s/suture':>15} "
            f"{'A':>5} {'T':>5} {'I':>5} {'M':>5} {'total':>7} {'estimate %':>13}")
    lines = [head, "  (ours | paper)", "-" * len(head)]
    for name, r in rows.items():
        p = paper.get(name, {})
        pe = p.get("errors", {})

        def pair(key, spec, r=r, p=p):
            return f"{_fmt(r[key], spec)}|{_fmt(p.get(key), spec)}"

        lines.append(
            f"{name:<11} {_fmt(r['avg_sutures'], '.2f') + '±' + _fmt(r['std_sutures'], '.2f'):>8}"
            f"|{_fmt(p.get('avg_sutures'), '.2f'):<4} {pair('single_suture_success_rate', '.1f'):>13} "
            f"{pair('closure_rate', '.1f'):>13} {pair('mean_time_per_suture_s', '.1f'):>15} "
            + " ".join(f"{str(r['errors'][k]) + '|' + _fmt(pe.get(k), 'd'):>5}" for k in "ATIM")
            + f" {str(r['errors']['total']) + '|' + _fmt(pe.get('total'), 'd'):>7}"
            f" {pair('needle_estimate_success_rate', '.1f'):>13}"
        )
    return "\n".join(lines)


def draw_histogram(rows: dict[str, dict], n_sutures: int):
    """Grouped bars: trials reaching k sutures, per method (uint8 BGR image)."""
    import cv2
    import numpy as np

    W, H, left, bottom, top = 1000, 520, 70, 60, 40
    img = np.full((H, W, 3), 255, np.uint8)
    palette = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148),
               (75, 86, 140), (194, 119, 227), (127, 127, 127)]
    names = list(rows)
    most = max([max(r["sutures_histogram"] or [0]) for r in rows.values()] + [1])
    plot_w, plot_h = W - left - 20, H - bottom - top
    group = plot_w / (n_sutures + 1)
    bar = group * 0.8 / max(len(names), 1)
    for k in range(n_sutures + 1):
        x0 = left + k * group + group * 0.1
        for j, name in enumerate(names):
            hist = rows[name]["sutures_histogram"]
            c = hist[k] if k < len(hist) else 0
            h = int(round(plot_h * c / most))
            xa = int(x0 + j * bar)
            cv2.rectangle(img, (xa, H - bottom - h), (int(xa + bar) - 1, H - bottom), palette[j % len(palette)], -1)
        cv2.putText(img, str(k), (int(x0 + group * 0.35), H - bottom + 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1,
                    cv2.LINE_AA)
    cv2.line(img, (left, H - bottom), (W - 20, H - bottom), (0, 0, 0), 1)
    cv2.line(img, (left, H - bottom), (left, top), (0, 0, 0), 1)
    for t in range(most + 1):
        y = int(H - bottom - plot_h * t / most)
        cv2.putText(img, str(t), (left - 30, y + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "number of sutures per trial", (W // 2 - 130, H - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "trials", (8, top - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    for j, name in enumerate(names):
        y = top + 18 * j
        cv2.rectangle(img, (left + 15, y), (left + 30, y + 12), palette[j % len(palette)], -1)
        cv2.putText(img, name, (left + 36, y + 11), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return img


# --- the command --------------------------------------------------------------------------------


def run(args: argparse.Namespace) -> int:
    import cv2
    from tqdm import tqdm

    from core.sim.bench import CONFIGS
    from core.events import Event
    from core.metrics import PAPER_TABLE, paper_rows, table_row
    from console.files import load_scenario, write_json
    from console.weights import load_needle_segmenter
    from core.scenario import scenario_to_dict

    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    unknown = [c for c in configs if c not in CONFIGS]
    if unknown or not configs:
        raise UserError(f"--configs: unknown {', '.join(unknown) or '(none given)'} (known: {', '.join(CONFIGS)})")
    if args.trials < 1 or args.workers < 1:
        raise UserError("--trials and --workers must be >= 1")
    scenario = load_scenario(args.scenario)
    sdict = json.loads(json.dumps(scenario_to_dict(scenario)))  # plain data for the workers
    load_needle_segmenter(args.weights)  # a bad --weights file is a UserError here, not in a worker
    weights = None if args.weights is None else str(args.weights)
    families: dict[tuple, list[str]] = {}
    for c in configs:
        cfg = CONFIGS[c]
        families.setdefault(cfg.controller, []).append(c)
    jobs = [(tuple(names), args.seed + k) for k in range(args.trials) for names in families.values()]
    results: dict[tuple[str, int], list[dict]] = {}
    walls: list[float] = []  # per job: a method's trials of one seed (forks included)
    bar = tqdm(total=len(jobs) and len(configs) * args.trials, desc="trials", unit="trial", file=sys.stderr)

    def collect(seed: int, fam: dict, wall: float) -> None:
        for n, evs in fam.items():
            results[(n, seed)] = evs
        walls.append(wall)
        bar.update(len(fam))

    if args.workers == 1:
        _init_worker(sdict, weights)
        for job in jobs:
            collect(*_run_family(job))
    else:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        with ctx.Pool(args.workers, initializer=_init_worker, initargs=(sdict, weights)) as pool:
            for out in pool.imap_unordered(_run_family, jobs):
                collect(*out)
    bar.close()
    rows, logs = {}, {}
    for c in configs:
        trials = [[Event.from_dict(d) for d in results[(c, args.seed + k)]] for k in range(args.trials)]
        rows[c] = table_row(trials, corrections=CONFIGS[c].corrections)  # the row of its own runs
        logs[c] = trials
    print(format_table(rows, PAPER_TABLE))
    walls.sort()
    print(f"\n{len(configs) * args.trials} trials in {len(jobs)} runs (a method's correction "
          f"variants fork from one run); wall time per run: median {walls[len(walls) // 2]:.1f} s, "
          f"max {walls[-1]:.1f} s ({args.workers} worker{'s' if args.workers > 1 else ''})")
    png = args.png or (args.json.with_suffix(".png") if args.json else Path("trials_histogram.png"))
    png.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(png), draw_histogram(rows, scenario.wound.sutures)):
        raise UserError(f"cannot write {png}")
    print(f"histogram: {png}")
    if args.json is not None:
        out: dict = {c: {**{k: rows[c][k] for k in JSON_KEYS},
                         # the paper's autonomous and "+k" rows from this method's own log records
                         "paper_rows": {name: {k: r[k] for k in JSON_KEYS + ("corrections",)}
                                        for name, r in paper_rows(logs[c], CONFIGS[c].corrections).items()}}
                     for c in configs}
        out["_meta"] = {"seed": args.seed, "trials": args.trials, "scenario": sdict,
                        "sutures_histogram": {c: rows[c]["sutures_histogram"] for c in configs},
                        "wall_s_median": walls[len(walls) // 2], "wall_s_max": walls[-1]}
        write_json(args.json, out)
        print(f"json: {args.json}")
    if args.events is not None:
        with args.events.open("w") as f:
            for (c, seed), evs in sorted(results.items()):
                for e in evs:
                    f.write(json.dumps({"config": c, "seed": seed, **e}) + "\n")
    return 0
