"""`stitch bench needle`: the paper's needle-estimate ablation on rendered suturing scenes.

Each scene draws a scenario (or uses ``--scenario FILE``'s values) and a needle pose of one
kind, the kinds taken in turn (``--poses``; default all): four drawn by hand (held and partly
hidden by a jaw, hovering at handover, facing the camera, turned away) and three a trial makes
(``core.sim.trial_poses``: the world at a trial's pre-insertion, extraction and handover
estimates, from the trial's own controller and kinematics; each estimated with the cue the
trial's controller gave it, the end its grasp or the tissue holds). It renders the scene once and
draws 10 noisy stereo pairs of the stationary needle; every configuration estimates the needle
from those pairs with the shipped U-Net. Success is defined in 3D: both endpoints within
2 mm and the normal within 5 degrees of the truth.

Redraws: a pose whose needle an instrument hides over half its arc in either image is drawn
again (a person would move the camera or the arm first). That choice reads the renderer's
ground-truth labels, so it selects the easier scenes; the bench therefore scores the first
draw of every scene as well, and reports both: ``no_redraw`` (every first draw counts, hidden
or not: the pose distribution as drawn) beside the figures with redraws (a hidden first draw
replaced by the redraw that was visible).

Timing: ``estimate_s`` is the whole estimate with every pair at hand (10 measurements, EKF,
tip refinement) and ``estimate_cpu_s`` the CPU seconds it took (all threads: on a shared
machine the steadier figure); ``measurement_ms`` sums each measurement's stages there (the
first's includes locating the needle). ``latency_after_last_frame_s`` feeds the same pairs at
``--camera-fps``, measuring each as it arrives, and times the estimate from the last pair's
arrival; ``measurement_paced_ms`` is each of those measurements from its pair's arrival to
its circle. Per-stage medians in ``stage_ms_median``: wall milliseconds, or with
``--stage-clock cpu --workers 1`` the CPU milliseconds of each stage (``measurement_ms`` then
counts CPU too).
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import numpy as np

from console.errors import UserError

SUCCESS_ENDPOINT_MM = 2.0
SUCCESS_NORMAL_DEG = 5.0
# A pose whose needle an instrument hides over half its arc in either image is drawn again
# (see the module docstring); each scene's share is in the JSON.
MIN_VISIBLE_SHARE = 0.5
_MAX_REDRAWS = 10
_BINS = {  # scenario value -> bin edges, for the "same accuracy across ranges" table
    "radius_mm": (8.0, 11.5, 14.5, 18.0),
    "distance_mm": (250.0, 317.0, 383.0, 450.0),
    "baseline_mm": (40.0, 53.0, 67.0, 80.0),
    "lighting": (0.6, 0.87, 1.13, 1.4),
    "specularity": (0.0, 0.33, 0.67, 1.0),
}


def register(add) -> None:
    p = add("bench", "needle", "needle pose estimation ablation: stitch1 / no-ekf / stitch2")
    p.add_argument("--scenario", type=Path, default=None,
                   help="scenario YAML; default: draw camera, needle and light per scene")
    p.add_argument("--scenarios", type=int, default=100, help="number of scenes (default 100)")
    p.add_argument("--setups", choices=("needle", "trial"), default="needle",
                   help="ranges each scene's scenario is drawn from: needle (camera distance and baseline, "
                        "needle size and shine, light; default) or trial (bench trials' ranges: also focal "
                        "length, camera tilt, sensor noise and the wound)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stream", choices=("dev", "report"), default="dev",
                   help="seed stream (core.sim.streams): dev to tune on (default), report for the README")
    p.add_argument("--configs", default="stitch1,no-ekf,stitch2",
                   help="comma-separated configurations (default: all three)")
    p.add_argument("--poses", default="all",
                   help="comma-separated needle pose kinds, taken in turn (default all: "
                        "held, handover, facing, turned_away, trial_pre_insertion, trial_extraction, "
                        "trial_handover)")
    p.add_argument("--weights", type=Path, default=None, help="U-Net weights (default: shipped)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (default 1: on a shared 2-core machine two threads "
                        "spin against the other processes and run ~10x slower)")
    p.add_argument("--workers", type=int, default=2,
                   help="threads that segment a pair's two images side by side (default 2: "
                        "both cores; 1: one after the other)")
    p.add_argument("--stage-clock", choices=("wall", "cpu"), default="wall",
                   help="what the stage timings of the estimate count: wall time (default) or the CPU "
                        "time of the thread running them (with --workers 1: steadier on a shared machine)")
    p.add_argument("--camera-fps", type=float, default=33.0,
                   help="also feed each scene's pairs at this frame rate, measuring as they arrive, "
                        "and report the latency from the last frame to the estimate (0: skip)")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    p.set_defaults(func=run)


def _stats(values: list[float]) -> dict:
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=float)
    if len(v) == 0:
        return {"median": None, "p95": None}
    return {"median": round(float(np.median(v)), 4), "p95": round(float(np.percentile(v, 95)), 4)}


def _bin_of(value: float, edges: tuple[float, ...]) -> str:
    k = int(np.clip(np.searchsorted(edges, value, side="right") - 1, 0, len(edges) - 2))
    return f"{edges[k]:g}-{edges[k + 1]:g}"


def run(args: argparse.Namespace) -> int:
    from console.files import load_scenario, write_json
    from concurrent.futures import ThreadPoolExecutor

    from core.needle.pipeline import CONFIGS, pipeline_config
    from core.scenario import Scenario
    from core.sim.needle_poses import SceneRanges, random_scenario, visible_share
    from core.sim.trial_poses import ALL_POSE_KINDS, posed_scene
    from core.sim.trial_scenarios import TrialRanges, draw_trial_scenario
    from core.sim.render import add_sensor_noise, render_clean
    from core.sim.world import rig_from_camera

    names = [c.strip() for c in args.configs.split(",") if c.strip()]
    unknown = [c for c in names if c not in CONFIGS]
    if unknown or not names:
        raise UserError(f"--configs: unknown {', '.join(unknown) or '(none)'}; known: {', '.join(CONFIGS)}")
    kinds = pose_kinds(args.poses, ALL_POSE_KINDS)
    if args.scenarios < 1:
        raise UserError("--scenarios must be at least 1")
    if args.workers < 1:
        raise UserError("--workers must be at least 1")
    if args.stage_clock == "cpu" and args.workers > 1:
        raise UserError("--stage-clock cpu times each stage on the thread that runs it: use --workers 1")
    stage_clock = time.thread_time if args.stage_clock == "cpu" else time.perf_counter
    if not (args.camera_fps >= 0 and np.isfinite(args.camera_fps)):
        raise UserError("--camera-fps must be 0 (off) or a positive frame rate")
    fixed: Scenario | None = None if args.scenario is None else load_scenario(args.scenario)
    segmenter = _load_segmenter(args.weights, args.threads)
    from tqdm import tqdm

    from core.sim.streams import stream

    pool = ThreadPoolExecutor(args.workers) if args.workers > 1 else None
    mapper = pool.map if pool is not None else map
    base_seed = stream(args.stream).seed(args.seed)  # never the training stream's scenes
    rng = np.random.default_rng(base_seed)
    n_frames = max(pipeline_config(c).n_measurements for c in names)
    rows: dict[str, list[dict]] = {c: [] for c in names}
    redrawn = 0
    for i in tqdm(range(args.scenarios), desc="needle scenes", file=sys.stderr):
        if fixed is not None:
            sc = fixed
        elif args.setups == "trial":
            sc = draw_trial_scenario(Scenario(), TrialRanges(), int(rng.integers(0, 2**31 - 1)))
        else:
            sc = random_scenario(Scenario(), SceneRanges(), rng)
        rig = rig_from_camera(sc.camera)
        kind = kinds[i % len(kinds)]
        draws = []
        for _ in range(_MAX_REDRAWS):
            posed = posed_scene(sc, rig, kind, rng)
            clean = render_clean(rig, posed.scene)
            share = visible_share(rig, posed.scene, clean.truth.labels_left, clean.truth.labels_right)
            draws.append((posed, clean, share))
            if share >= MIN_VISIBLE_SHARE:
                break
            redrawn += 1
        # the first draw always; the kept draw too where a hidden first draw was replaced
        scored = [(0, *draws[0])] + ([(len(draws) - 1, *draws[-1])] if len(draws) > 1 else [])
        for draw, posed, clean, share in scored:
            frames = [(p.left, p.right) for p in
                      (add_sensor_noise(clean, clean.sensor_sigma, rng) for _ in range(n_frames))]
            # pairs an estimate wants beyond those (the paper's 10-15), the same for every
            # configuration and from their own generator: the scenes after this one stay as drawn
            extra = _ExtraPairs(clean, np.random.default_rng([base_seed, i, draw]))
            truth = clean.truth.needle
            values = {"scene": i, "draw": draw, "first_draw": draw == 0, "kept": draw == len(draws) - 1,
                      "suture": posed.suture, "visible_share": round(share, 3),
                      "radius_mm": sc.needle.radius_mm, "distance_mm": sc.camera.distance_mm,
                      "baseline_mm": sc.camera.baseline_mm, "lighting": sc.lighting.intensity,
                      "specularity": sc.needle.specularity}
            for name in names:
                rows[name].append(_estimate_row(name, kind, values, frames, rig, segmenter, truth, sc,
                                                base_seed + i, args.camera_fps, mapper, stage_clock, extra,
                                                posed.held))
    report = {"scenes": args.scenarios, "stream": args.stream, "seed": args.seed, "base_seed": base_seed,
              "stage_clock": args.stage_clock, "workers": args.workers,
              "scenario": str(args.scenario) if args.scenario else f"random per scene ({args.setups} ranges)",
              "success_definition": f"both endpoints within {SUCCESS_ENDPOINT_MM} mm and the normal "
                                    f"within {SUCCESS_NORMAL_DEG} degrees of the truth",
              "min_visible_share": MIN_VISIBLE_SHARE,
              "poses": list(kinds),
              "poses_redrawn_as_hidden": redrawn,
              "redraw_rule": "a pose drawn again while an instrument hides over "
                             f"{100 * (1 - MIN_VISIBLE_SHARE):.0f} % of the needle in an image (read "
                             "from the renderer's labels); no_redraw: every first draw scored",
              "configs": {name: _summary(r) for name, r in rows.items()}}
    if pool is not None:
        pool.shutdown()
    _print_table(report)
    if args.json:
        write_json(args.json, report)
        print(f"wrote {args.json}")
    return 0


def pose_kinds(arg: str, known: tuple[str, ...]) -> tuple[str, ...]:
    """The ``--poses`` list (``all`` or comma-separated kinds of ``known``)."""
    if arg.strip() == "all":
        return known
    kinds = tuple(k.strip() for k in arg.split(",") if k.strip())
    unknown = [k for k in kinds if k not in known]
    if unknown or not kinds:
        raise UserError(f"--poses: unknown {', '.join(unknown) or '(none)'}; known: all, {', '.join(known)}")
    return kinds


class _ExtraPairs:
    """Noisy pairs of one rendered scene beyond the first ones, drawn once and shared: each
    :meth:`feed` hands them out from the first (``more`` of ``estimate_needle``)."""

    def __init__(self, clean, rng: np.random.Generator) -> None:
        self.clean, self.rng, self.pairs = clean, rng, []

    def pair(self, j: int):
        from core.sim.render import add_sensor_noise

        while len(self.pairs) <= j:
            p = add_sensor_noise(self.clean, self.clean.sensor_sigma, self.rng)
            self.pairs.append((p.left, p.right))
        return self.pairs[j]

    def feed(self):
        index = itertools.count()
        return lambda k: [self.pair(next(index)) for _ in range(k)]


def _estimate_row(name, kind, values, frames, rig, segmenter, truth, sc, seed, camera_fps, mapper,
                  stage_clock=time.perf_counter, extra: _ExtraPairs | None = None, held=None) -> dict:
    """One configuration's estimate of one scored scene, with its errors against the truth
    (``held``: the trial's cue for a trial pose, as its controller gives it)."""
    from core.geometry import angle_between
    from core.needle.pipeline import NeedleEstimator, estimate_needle, pipeline_config

    cfg = pipeline_config(name, radius_m=sc.needle.radius_m)
    t0, c0 = time.perf_counter(), time.process_time()
    est = estimate_needle(frames, rig, segmenter, cfg, np.random.default_rng(seed),
                          clock=stage_clock, mapper=mapper, held=held, more=extra.feed() if extra else None)
    estimate_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    latency_s, paced_ms = np.nan, []
    if camera_fps > 0 and values["kept"]:  # the summary reads the paced figures of kept draws only
        paced = NeedleEstimator(rig, segmenter, cfg, np.random.default_rng(seed), clock=time.perf_counter,
                                mapper=mapper, held=held)
        latency_s, paced_ms = _camera_paced_latency(paced, frames, camera_fps,
                                                    more=extra.feed() if extra else None)
    row = {"kind": kind, "held": "" if held is None else held.end,
           "estimate_s": estimate_s, "estimate_cpu_s": cpu_s, "latency_s": latency_s,
           "n_measurements": len(est.measurements), "n_first": cfg.n_measurements, **values,
           "measurements_ms": [sum(m.timings_ms.values()) for m in est.measurements],
           "paced_measurements_ms": paced_ms,
           "stages_ms": [m.timings_ms for m in est.measurements], "timings_ms": est.timings_ms}
    pose = est.result
    if pose.found:
        e_tip = 1000 * float(np.linalg.norm(pose.tip - truth.tip))
        e_swage = 1000 * float(np.linalg.norm(pose.swage - truth.swage))
        e_n = float(np.degrees(angle_between(pose.normal, truth.normal)))
        row.update(found=True, tip=e_tip, swage=e_swage, normal=e_n,
                   center=1000 * float(np.linalg.norm(pose.center - truth.center)),
                   quality=pose.quality.value,
                   success=bool(max(e_tip, e_swage) <= SUCCESS_ENDPOINT_MM and e_n <= SUCCESS_NORMAL_DEG))
    else:
        row.update(found=False, tip=np.nan, swage=np.nan, normal=np.nan, center=np.nan,
                   quality="not_found", success=False, reason=pose.reason)
    return row


def _camera_paced_latency(estimator, frames: list, fps: float, clock=time.perf_counter,
                          sleep=time.sleep, more=None) -> tuple[float, list[float]]:
    """Seconds from the arrival of the last pair to the estimate, pairs arriving at ``fps``
    and each measured as it arrives (a camera feeding the estimator, from ``frames`` and then
    ``more(1)`` while it wants pairs); and each measurement's milliseconds from its pair's
    arrival (or from the end of the one before, if that ran late) to its circle."""
    t0 = clock()
    each = []
    k = 0
    while estimator.remaining > 0:
        if k < len(frames):
            left, right = frames[k]
        elif more is not None:
            left, right = more(1)[0]
        else:
            break
        wait = t0 + k / fps - clock()
        if wait > 0:
            sleep(wait)
        t = clock()
        estimator.add(left, right)
        each.append(1000.0 * (clock() - t))
        k += 1
    estimator.finish()
    return clock() - (t0 + (k - 1) / fps), each


def _load_segmenter(path: Path | None, threads: int):
    import torch

    from console.weights import load_needle_segmenter

    if threads > 0:
        torch.set_num_threads(threads)
    return load_needle_segmenter(path)


def _rate(rows: list[dict]) -> float | None:
    return round(float(np.mean([r["success"] for r in rows])), 4) if rows else None


def _pose_figures(rows: list[dict]) -> dict:
    """Success and tip error of one pose kind (or all), with redraws and without."""
    kept = [r for r in rows if r["kept"]]
    first = [r for r in rows if r["first_draw"]]
    return {"n": len(kept), "success_rate": _rate(kept), "tip_error_mm": _stats([r["tip"] for r in kept]),
            "no_redraw": {"n": len(first), "success_rate": _rate(first),
                          "tip_error_mm": _stats([r["tip"] for r in first]),
                          "hidden_first_draws": int(sum(not r["kept"] for r in first))}}


def _summary(scored: list[dict]) -> dict:
    """One configuration's figures. ``scored`` holds every scored draw: the first of each scene
    (``first_draw``) and the one kept (``kept``; the same row unless the first was hidden).
    The top-level figures are on the kept draws; ``no_redraw`` on the first draws."""
    rows = [r for r in scored if r["kept"]]
    meas = [t for r in rows for t in r["measurements_ms"]]
    first = [r["measurements_ms"][0] for r in rows if r["measurements_ms"]]
    paced = [t for r in rows for t in r.get("paced_measurements_ms", [])]
    paced_first = [r["paced_measurements_ms"][0] for r in rows if r.get("paced_measurements_ms")]
    stages: dict[str, list[float]] = {}
    for r in rows:
        for st in r["stages_ms"]:
            for k, v in st.items():
                stages.setdefault(k, []).append(v)
        for k, v in r["timings_ms"].items():
            if k != "measurements":
                stages.setdefault(k, []).append(v)
    figures = _pose_figures(scored)
    out = {
        "n": figures["n"],
        "success_rate": figures["success_rate"],
        "no_redraw": figures["no_redraw"],
        "not_found": int(sum(not r["found"] for r in rows)),
        "weak": int(sum(r["quality"] == "weak" for r in rows)),
        "tip_error_mm": _stats([r["tip"] for r in rows]),
        "swage_error_mm": _stats([r["swage"] for r in rows]),
        "center_error_mm": _stats([r["center"] for r in rows]),
        "normal_error_deg": _stats([r["normal"] for r in rows]),
        # per measurement, the stage times summed (in the estimate with every pair at hand,
        # where the next pair's U-Net runs beside this one's geometry)
        "measurement_ms": {**_stats(meas), "first_with_locate_median": _stats(first)["median"]},
        # per measurement fed at camera rate: from its pair's arrival to its circle
        "measurement_paced_ms": {**_stats(paced), "first_with_locate_median": _stats(paced_first)["median"]},
        "estimate_s": _stats([r["estimate_s"] for r in rows]),
        # pairs per estimate: 10, up to 15 while the filter's update measurements fail its gate
        "measurements_per_estimate": {**_stats([r["n_measurements"] for r in rows]),
                                      "max": max((r["n_measurements"] for r in rows), default=None),
                                      "more_than_first": int(sum(r["n_measurements"] > r["n_first"]
                                                                 for r in rows))},
        "latency_after_last_frame_s": _stats([r["latency_s"] for r in rows]),
        # CPU seconds of this process (all its threads) per estimate: less sensitive than the
        # wall time to other processes sharing the machine
        "estimate_cpu_s": _stats([r["estimate_cpu_s"] for r in rows]),
        "stage_ms_median": {k: round(float(np.median(v)), 2) for k, v in stages.items()},
        "by_pose": {kind: _pose_figures([r for r in scored if r["kind"] == kind])
                    for kind in dict.fromkeys(r["kind"] for r in scored)},
        "by_range": {},
    }
    for key, edges in _BINS.items():
        groups: dict[str, list[dict]] = {}
        for r in rows:
            groups.setdefault(_bin_of(r[key], edges), []).append(r)
        out["by_range"][key] = {
            b: {"n": len(g), "success_rate": round(float(np.mean([r["success"] for r in g])), 3),
                "tip_error_mm_median": _stats([r["tip"] for r in g])["median"]}
            for b, g in sorted(groups.items(), key=lambda kv: float(kv[0].split("-")[0]))
        }
    out["scenes"] = [
        {k: ((round(v, 3) if np.isfinite(v) else None) if isinstance(v, float) else v)
         for k, v in r.items()
         if k not in ("measurements_ms", "paced_measurements_ms", "stages_ms", "timings_ms")}
        for r in scored
    ]
    reasons = [r.get("reason") for r in rows if not r["found"]]
    if reasons:
        out["not_found_reasons"] = {x: reasons.count(x) for x in set(reasons)}
    return out


def _print_table(report: dict) -> None:
    def f(x):
        return "-" if x is None else f"{x:.2f}"

    print(f"needle estimate on {report['scenes']} scenes ({report['scenario']}); success: "
          f"{report['success_definition']}")
    print(f"({report['poses_redrawn_as_hidden']} poses drawn again: an instrument hid over "
          f"{100 * (1 - report['min_visible_share']):.0f} % of the needle in an image)")
    head = (f"{'config':9s} {'success':>8s} {'tip mm med/p95':>15s} {'centre mm':>10s} "
            f"{'normal deg':>11s} {'meas ms':>8s} {'first ms':>9s} {'estimate s':>11s} {'latency s':>10s} "
            f"{'cpu s':>6s}")
    print(head)
    for name, s in report["configs"].items():
        print(f"{name:9s} {_pct(s['success_rate']):>8s} {f(s['tip_error_mm']['median']):>7s}/"
              f"{f(s['tip_error_mm']['p95']):<7s} {f(s['center_error_mm']['median']):>10s} "
              f"{f(s['normal_error_deg']['median']):>11s} {f(s['measurement_ms']['median']):>8s} "
              f"{f(s['measurement_ms']['first_with_locate_median']):>9s} {f(s['estimate_s']['median']):>11s} "
              f"{f(s['latency_after_last_frame_s']['median']):>10s} {f(s['estimate_cpu_s']['median']):>6s}")
    for name, s in report["configs"].items():
        stages = ", ".join(f"{k} {v:.1f}" for k, v in s["stage_ms_median"].items())
        print(f"  {name} stage medians (ms): {stages}")
        per = s["measurements_per_estimate"]
        if per["median"] is not None:
            print(f"  {name} pairs per estimate: median {per['median']:.0f}, most {per['max']}; "
                  f"{per['more_than_first']} estimates took more than the first ones")
        paced = s["measurement_paced_ms"]
        if paced["median"] is not None:
            print(f"  {name} fed at camera rate: measurement {f(paced['median'])} ms median, first "
                  f"{f(paced['first_with_locate_median'])} ms, estimate {f(s['latency_after_last_frame_s']['median'])} s "
                  f"after the last frame")
    print("by pose kind: success (tip mm median) with redraws | without redraws (every first draw)")
    for name, s in report["configs"].items():
        for kind, p in {"all": s, **s["by_pose"]}.items():
            nr = p["no_redraw"]
            print(f"  {name:9s} {kind:20s} n={p['n']:<3d} {_pct(p['success_rate'])} ({f(p['tip_error_mm']['median'])}) | "
                  f"{_pct(nr['success_rate'])} ({f(nr['tip_error_mm']['median'])})")


def _pct(x) -> str:
    return "     -" if x is None else f"{100 * x:5.1f}%"
