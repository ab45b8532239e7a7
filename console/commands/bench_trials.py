"""`stitch bench trials`: the paper's Table I experiment in simulation.

Every configuration runs the same ``--trials`` trials; trial k of stream ``--stream`` uses
the stream's seed ``--seed + k`` (``core.sim.streams``: ``dev`` to tune on, ``report`` for
the README), so the methods are compared on identical starts. Each trial draws its setup
(camera, needle, wound, light, noise) from the documented ranges
(``core.sim.trial_scenarios.TrialRanges``) unless ``--scenario FILE`` fixes one, and carries
the scenario's error sources (``core.sim.errors``; ``--exact`` turns them off). Each is a
full headless suturing trial: the real perception on rendered images, the calibrated
simulated dVRK, the task physics, the scripted supervisor for the "+ k corrections" rows.

Prints Table I beside the paper's figures with bootstrap 95 % intervals, writes a histogram
of sutures per method as PNG and, with ``--json OUT``, the metrics per configuration, their
intervals, a per-range breakdown (``by_range``) and ``_meta`` (stream, seeds, each trial's
setup, timing). A method's rows all come from one log, the largest-k run of its family
(``core.sim.bench.family_log``): ``stitch2`` is the autonomous row, ``stitch2+1`` the "+1"
row of ``stitch2+2``'s trials (``core.metrics.paper_rows``); each configuration's own runs
are checked to give the same row (JSON ``same_as_own_runs``). ``--grasp-tol-mm`` sets every
method's grasp tolerance (``ControllerConfig.grasp_tol_m``). Finished trial families are
appended to a JSONL file as they finish (``--partial``, default next to ``--json``);
``--resume`` continues a killed sweep from it (one run under the same supervisor policy).
``--ray [ADDRESS]`` runs the families as Ray tasks (a local Ray without an address).

``--per-setup K --trials-per-setup N``: the paper's ablation claims checked on single setups.
K setups are drawn from the documented ranges (setup j is that of the stream's seed
``--seed + j N``); each method runs N trials on each (seeds ``--seed + j N .. + N - 1``: the
setup is shared, the noise, errors and arms differ). Per setup the table and the JSON
(``per_setup``) give each method's figures with bootstrap 95 % intervals and whether the
ablation orders as the paper's (``core.ablation``: stitch2 > no-ekf > stitch1 and stitch2 >
no-thread in average sutures, stitch2's interval above stitch1's); the pooled table covers
all K N trials.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from console.errors import UserError
from console.options import GRASP_TOL_HELP, grasp_tol_mm

DEFAULT_CONFIGS = "stitch1,stitch1+2,no-thread,no-ekf,stitch2,stitch2+1,stitch2+2"
JSON_KEYS = ("avg_sutures", "std_sutures", "single_suture_success_rate", "closure_rate",
             "mean_time_per_suture_s", "errors", "needle_estimate_success_rate")
EXTRA_KEYS = ("needle_estimate_success_rate_by_grasp", "refused", "corrections", "reviews", "skipped",
              "errors_by", "corrections_by", "review_decisions", "per_trial")
# each paper row in the JSON (``paper_rows``)
ROW_KEYS = JSON_KEYS + ("errors_by", "corrections", "corrections_by", "review_decisions")
# the scripted supervisor's policy, in the partial file's header: a sweep's trials all ran under one
SUPERVISOR = "re-measure twice then take over; open stitch a T error, re-tensioned; no correction left: ends there"
BOOTSTRAP_SEED = 0  # the intervals' resampling is seeded: the same trials give the same JSON


def register(add) -> None:
    p = add("bench", "trials", "Table I: suturing trials per method, with error types and a histogram")
    p.add_argument("--scenario", type=Path, default=None, metavar="FILE",
                   help="scenario YAML for every trial (default: each trial draws its setup)")
    p.add_argument("--exact", action="store_true", help="no error sources (the controller is told the truth)")
    p.add_argument("--stream", choices=("dev", "report"), default="dev",
                   help="seed stream: dev (tuning; default) or report (the README's figures)")
    p.add_argument("--trials", type=int, default=15, help="trials per configuration")
    p.add_argument("--per-setup", type=int, default=None, metavar="K",
                   help="draw K single setups and check the ablation's order on each (with --trials-per-setup)")
    p.add_argument("--trials-per-setup", type=int, default=None, metavar="N",
                   help="trials per method on each --per-setup setup (K N trials per method in all)")
    p.add_argument("--sutures", type=int, default=None, metavar="N",
                   help="every drawn setup has N sutures (default: drawn from the documented range)")
    p.add_argument("--seed", type=int, default=0, help="trial k uses the stream's seed S + k")
    p.add_argument("--configs", default=DEFAULT_CONFIGS, help="comma-separated configurations")
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes (or Ray CPUs)")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="run the trials as Ray tasks (no address: a local Ray for the run)")
    p.add_argument("--partial", type=Path, default=None, metavar="JSONL",
                   help="finished trial families, appended as they finish (default: next to --json)")
    p.add_argument("--resume", action="store_true", help="continue the sweep in --partial")
    p.add_argument("--weights", type=Path, default=None, help="needle U-Net weights (default: shipped)")
    p.add_argument("--grasp-tol-mm", type=grasp_tol_mm, default=None, metavar="MM", help=GRASP_TOL_HELP)
    p.add_argument("--json", type=Path, default=None, metavar="OUT", help="write the metrics here")
    p.add_argument("--png", type=Path, default=None, metavar="OUT",
                   help="histogram PNG (default: next to --json, else trials_histogram.png)")
    p.add_argument("--events", type=Path, default=None, metavar="OUT",
                   help="write every trial's events as JSON lines")
    p.set_defaults(func=run)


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


def format_intervals(rows: dict[str, dict], intervals: dict[str, dict]) -> str:
    """Each method's figures with their bootstrap 95 % intervals."""
    def iv(v, ci, spec):
        if v is None:
            return "-"
        return f"{format(v, spec)} [{format(ci[0], spec)}, {format(ci[1], spec)}]" if ci else format(v, spec)

    head = (f"{'method':<11} {'sutures':>20} {'succ %':>20} {'closure %':>20} {'s/suture':>22} "
            f"{'estimate % (3D)':>20} {'estimate % (grasp)':>20} {'refused':>8}")
    lines = ["bootstrap 95 % intervals", head, "-" * len(head)]
    for name, r in rows.items():
        c = intervals[name]
        lines.append(
            f"{name:<11} {iv(r['avg_sutures'], c['avg_sutures'], '.2f'):>20} "
            f"{iv(r['single_suture_success_rate'], c['single_suture_success_rate'], '.1f'):>20} "
            f"{iv(r['closure_rate'], c['closure_rate'], '.1f'):>20} "
            f"{iv(r['mean_time_per_suture_s'], c['mean_time_per_suture_s'], '.1f'):>22} "
            f"{iv(r['needle_estimate_success_rate'], c['needle_estimate_success_rate'], '.1f'):>20} "
            f"{iv(r['needle_estimate_success_rate_by_grasp'], c['needle_estimate_success_rate_by_grasp'], '.1f'):>20} "
            f"{r['refused']:>8}")
    return "\n".join(lines)


def by_range(trials: list, values: list[dict], ranges, corrections: int | None) -> dict:
    """Per drawn value, per bin of its range: trials, average sutures, single-suture success."""
    from core.metrics import table_row
    from core.sim.trial_scenarios import range_bin

    out: dict = {}
    for name in values[0] if values else ():
        bins: dict[str, list] = {}
        for evs, v in zip(trials, values):
            bins.setdefault(range_bin(ranges, name, v[name]), []).append(evs)
        out[name] = {b: {"trials": len(t), "avg_sutures": round(r["avg_sutures"], 3),
                         "single_suture_success_rate": round(r["single_suture_success_rate"], 2)}
                     for b, t in sorted(bins.items()) for r in [table_row(t, corrections=corrections)]}
    return out


def run_timing(results, events: dict[tuple[str, int], list[dict]]) -> dict:
    """What the runs cost: per run (one seed's family) wall and CPU seconds, simulated seconds,
    their ratios and the sutures done; the medians and totals over runs."""
    def ratio(a, b):
        return None if a is None or not b else a / b

    def median(xs):
        xs = sorted(x for x in xs if x is not None)
        return xs[len(xs) // 2] if xs else None

    runs = []
    for r in sorted(results, key=lambda r: (r.seed, r.key)):
        names = list(r.events)
        runs.append({"run": r.key, "seed": r.seed, "wall_s": r.wall_s, "cpu_s": r.cpu_s, "simulated_s": r.sim_s,
                     "wall_per_simulated_s": ratio(r.wall_s, r.sim_s), "cpu_per_simulated_s": ratio(r.cpu_s, r.sim_s),
                     "sutures": {n: sum(e["kind"] == "suture_done" for e in events[(n, r.seed)]) for n in names}})
    wall, sim = sum(x["wall_s"] for x in runs), sum(x["simulated_s"] for x in runs)
    cpus = [x["cpu_s"] for x in runs]
    cpu = None if None in cpus else sum(cpus)
    return {"wall_s_median": median(x["wall_s"] for x in runs), "wall_s_max": max(x["wall_s"] for x in runs),
            "cpu_s_median": median(cpus), "wall_s_total": wall, "cpu_s_total": cpu, "simulated_s_total": sim,
            "wall_per_simulated_s": ratio(wall, sim), "cpu_per_simulated_s": ratio(cpu, sim), "per_run": runs}


def format_timing(t: dict, max_rows: int = 20) -> str:
    """The timing summary line, and a row per run when there are few."""
    def f(v, spec):
        return "-" if v is None else format(v, spec)

    lines = [f"wall time per run: median {f(t['wall_s_median'], '.1f')} s, max {f(t['wall_s_max'], '.1f')} s "
             f"(CPU median {f(t['cpu_s_median'], '.1f')} s); {f(t['wall_per_simulated_s'], '.3f')} s of wall time "
             f"({f(t['cpu_per_simulated_s'], '.3f')} s CPU) per simulated second"]
    if len(t["per_run"]) <= max_rows:
        w = max(len(x["run"]) for x in t["per_run"])
        lines.append(f"{'run':<{w}} {'wall s':>7} {'CPU s':>7} {'sim s':>7} {'wall/sim':>9} {'CPU/sim':>8}  sutures")
        for x in t["per_run"]:
            lines.append(f"{x['run']:<{w}} {x['wall_s']:>7.1f} {f(x['cpu_s'], '.1f'):>7} {x['simulated_s']:>7.1f} "
                         f"{f(x['wall_per_simulated_s'], '.3f'):>9} {f(x['cpu_per_simulated_s'], '.3f'):>8}  "
                         + ", ".join(f"{n} {k}" for n, k in x["sutures"].items()))
    return "\n".join(lines)


SETUP_KEYS = ("avg_sutures", "std_sutures", "single_suture_success_rate", "closure_rate",
              "mean_time_per_suture_s", "needle_estimate_success_rate")


def per_setup(logs: dict[str, list], n_per: int, corrections: dict[str, int], values: list[dict]) -> list[dict]:
    """Each setup's figures and ablation check: setup j is trials ``j n_per .. (j + 1) n_per - 1``
    of every method's ``logs`` (event lists); ``values`` each trial's drawn setup values."""
    from core.ablation import ablation_order
    from core.metrics import bootstrap_intervals, table_row

    n_trials = {len(t) for t in logs.values()}
    if len(n_trials) != 1 or n_per < 1 or next(iter(n_trials)) % n_per:
        raise ValueError(f"every method needs the same whole number of setups of {n_per} trials")
    out = []
    for j in range(next(iter(n_trials)) // n_per):
        sl = slice(j * n_per, (j + 1) * n_per)
        rows = {c: table_row(t[sl], corrections=corrections[c]) for c, t in logs.items()}
        ivs = {c: bootstrap_intervals(t[sl], corrections[c], seed=BOOTSTRAP_SEED) for c, t in logs.items()}
        out.append({"setup": j, "values": values[j * n_per], "trials": n_per,
                    "methods": {c: {**{k: rows[c][k] for k in SETUP_KEYS}, "intervals_95": ivs[c]} for c in logs},
                    "ablation": ablation_order(rows, ivs).to_dict()})
    return out


def format_per_setup(setups: list[dict]) -> str:
    """One line per setup: its main values, each method's average sutures [95 % interval], and
    whether the ablation orders as the paper's (each claim ok / NO, missing ones named)."""
    lines = ["per setup: average sutures [95 % interval]; ablation as the paper's "
             "(stitch2 > no-ekf > stitch1, stitch2 > no-thread, stitch2's interval above stitch1's)"]
    for s in setups:
        v = s["values"]
        head = (f"setup {s['setup']} ({s['trials']} trials/method; {v['sutures']:.0f} sutures, camera "
                f"{v['distance_mm']:.0f} mm, needle r {v['radius_mm']:.1f} mm, light {v['lighting']:.2f})")
        meth = "  ".join(
            f"{c} {m['avg_sutures']:.2f} [{_fmt((m['intervals_95']['avg_sutures'] or [None])[0], '.2f')}, "
            f"{_fmt((m['intervals_95']['avg_sutures'] or [None, None])[-1], '.2f')}]"
            for c, m in s["methods"].items())
        a = s["ablation"]
        claims = ", ".join(f"{c['claim']} {'ok' if c['holds'] else 'NO'}" for c in a["checks"])
        if a["missing"]:
            claims += f"; not checked: {', '.join(a['missing'])}"
        lines += [head, f"  {meth}", f"  {'ORDERS AS THE PAPER' if a['orders_as_paper'] else 'does not order as the paper'}"
                  f": {claims}"]
    held = sum(s["ablation"]["orders_as_paper"] for s in setups)
    lines.append(f"{held} of {len(setups)} setups order as the paper's")
    return "\n".join(lines)


# --- the command --------------------------------------------------------------------------------


def run(args: argparse.Namespace) -> int:
    import dataclasses

    import cv2
    from tqdm import tqdm

    from console.files import load_scenario, write_json
    from console.trial_sweep import Job, run_sweep, sweep_header
    from console.weights import load_needle_segmenter
    from core.events import Event
    from core.ablation import ablation_order
    from core.metrics import PAPER_TABLE, bootstrap_intervals, paper_rows, table_row
    from core.scenario import ErrorsConfig, scenario_to_dict
    from core.sim.bench import CONFIGS, family_log
    from core.sim.streams import stream
    from core.sim.trial_scenarios import TrialRanges, draw_trial_scenario, trial_values

    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    unknown = [c for c in configs if c not in CONFIGS]
    if unknown or not configs:
        raise UserError(f"--configs: unknown {', '.join(unknown) or '(none given)'} (known: {', '.join(CONFIGS)})")
    if args.trials < 1 or args.workers < 1 or args.seed < 0:
        raise UserError("--trials and --workers must be >= 1, --seed >= 0")
    n_per = args.trials_per_setup
    if (args.per_setup is None) != (n_per is None):
        raise UserError("--per-setup K and --trials-per-setup N go together")
    if args.per_setup is not None:
        if args.per_setup < 1 or n_per < 1:
            raise UserError("--per-setup and --trials-per-setup must be >= 1")
        if args.scenario is not None:
            raise UserError("--per-setup draws its setups from the ranges: not with --scenario")
        args.trials = args.per_setup * n_per
    if args.sutures is not None and not 1 <= args.sutures <= 20:
        raise UserError("--sutures must be in 1..20")
    base = load_scenario(args.scenario)
    if args.exact:
        base = dataclasses.replace(base, errors=ErrorsConfig.off())
    load_needle_segmenter(args.weights)  # a bad --weights file is a UserError here, not in a worker
    weights = None if args.weights is None else str(args.weights)
    st = stream(args.stream)
    seeds = st.seeds(args.seed, args.trials)
    ranges = TrialRanges() if args.sutures is None else TrialRanges(sutures=(args.sutures, args.sutures))
    # per setup: the setup of its first trial's seed, shared by its trials
    setup_seed = {s: seeds[(k // n_per) * n_per] if n_per else s for k, s in enumerate(seeds)}
    scenarios = {s: (base if args.scenario is not None else draw_trial_scenario(base, ranges, setup_seed[s]))
                 for s in seeds}
    plain = {s: json.loads(json.dumps(scenario_to_dict(sc))) for s, sc in scenarios.items()}
    families: dict[tuple, list[str]] = {}
    for c in configs:
        families.setdefault(CONFIGS[c].controller, []).append(c)
    grasp_tol_m = None if args.grasp_tol_mm is None else args.grasp_tol_mm / 1000.0
    jobs = [Job(tuple(names), s, plain[s], grasp_tol_m) for s in seeds for names in families.values()]
    partial = args.partial or (args.json.with_suffix(".partial.jsonl") if args.json else Path("trials_partial.jsonl"))
    header = sweep_header(stream=st.name, seeds=seeds, configs=configs, scenarios=[plain[s] for s in seeds],
                          weights=weights, supervisor=SUPERVISOR,
                          **({} if grasp_tol_m is None else {"grasp_tol_m": grasp_tol_m}))
    bar = tqdm(total=len(configs) * args.trials, desc="trials", unit="trial", file=sys.stderr)
    results = run_sweep(jobs, weights=weights, workers=args.workers, partial=partial, header=header,
                        resume=args.resume, ray_address=False if args.ray is None else (args.ray or None),
                        on_result=lambda r: bar.update(len(r.events)))
    bar.close()
    events = {(n, r.seed): evs for r in results.values() for n, evs in r.events.items()}
    own = {c: [[Event.from_dict(d) for d in events[(c, s)]] for s in seeds] for c in configs}
    # A method's rows all come from one log, its family's largest-k run: "stitch2" is the
    # autonomous row of stitch2+2's trials, "stitch2+1" their "+1" row (the smaller-k runs agree
    # with it up to their last correction: checked here, tested in tests/test_trial.py).
    source = {c: family_log(c, configs) for c in configs}
    rows, logs, intervals, agrees = {}, {}, {}, {}
    for c in configs:
        logs[c] = own[source[c]]
        rows[c] = table_row(logs[c], corrections=CONFIGS[c].corrections)
        intervals[c] = bootstrap_intervals(logs[c], CONFIGS[c].corrections, seed=BOOTSTRAP_SEED)
        agrees[c] = rows[c] == table_row(own[c], corrections=CONFIGS[c].corrections)
    print(format_table(rows, PAPER_TABLE))
    from_family = [f"{c} = {'autonomous' if CONFIGS[c].corrections == 0 else f'+{CONFIGS[c].corrections}'} row"
                   f" of {source[c]}" for c in configs if source[c] != c]
    if from_family:
        print("  (one log per method: " + "; ".join(from_family) + ")")
    for c in configs:
        if not agrees[c]:
            print(f"WARNING: {c}'s own runs give another row than {source[c]}'s log", file=sys.stderr)
    print()
    print(format_intervals(rows, intervals))
    pooled = ablation_order(rows, intervals)
    values = [trial_values(scenarios[s]) for s in seeds]  # each trial's drawn setup
    print(f"all trials pooled: {'orders as the paper' if pooled.holds else 'does not order as the paper'} ("
          + ", ".join(f"{c.to_dict()['claim']} {'ok' if c.holds else 'NO'}" for c in pooled.checks)
          + (f"; not checked: {', '.join(pooled.missing)}" if pooled.missing else "") + ")")
    setups = None
    if n_per:
        setups = per_setup(logs, n_per, {c: CONFIGS[c].corrections for c in configs}, values)
        print()
        print(format_per_setup(setups))
    timing = run_timing(results.values(), events)
    print(f"\n{len(configs) * args.trials} trials of stream {st.name!r} (seeds {seeds[0]}..{seeds[-1]}) in "
          f"{len(jobs)} runs (a method's correction variants fork from one run; {args.workers} "
          f"worker{'s' if args.workers > 1 else ''}{', Ray' if args.ray is not None else ''}); partial results: {partial}")
    print(format_timing(timing))
    n_max = max(sc.wound.sutures for sc in scenarios.values())
    png = args.png or (args.json.with_suffix(".png") if args.json else Path("trials_histogram.png"))
    png.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(png), draw_histogram(rows, n_max)):
        raise UserError(f"cannot write {png}")
    print(f"histogram: {png}")
    if args.json is not None:
        out: dict = {c: {**{k: rows[c][k] for k in JSON_KEYS + EXTRA_KEYS},
                         "intervals_95": intervals[c],
                         "by_range": by_range(logs[c], values, ranges, CONFIGS[c].corrections)
                         if args.scenario is None else {},
                         # the configuration whose log records gave these figures, and whether
                         # this configuration's own runs give the same row
                         "log": source[c], "same_as_own_runs": agrees[c],
                         # the method's autonomous and "+k" rows from those same log records
                         "paper_rows": {name: {k: r[k] for k in ROW_KEYS}
                                        for name, r in paper_rows(logs[c], CONFIGS[source[c]].corrections).items()}}
                     for c in configs}
        out["_ablation_order"] = pooled.to_dict()
        if setups is not None:
            out["_per_setup"] = {"setups": setups, "trials_per_setup": n_per,
                                 "setups_ordered_as_paper": sum(x["ablation"]["orders_as_paper"] for x in setups)}
        out["_meta"] = {
            "stream": st.name, "seed": args.seed, "seeds": seeds, "trials": args.trials,
            "per_setup": args.per_setup, "trials_per_setup": n_per,
            "scenario": str(args.scenario) if args.scenario else "drawn per trial",
            "ranges": ranges.as_dict() if args.scenario is None else None,
            "errors": scenario_to_dict(base)["errors"],
            "per_trial": [{"seed": s, **v} for s, v in zip(seeds, values)],
            "grasp_tol_m": grasp_tol_m,  # None: each method's own (ControllerConfig.grasp_tol_m)
            "sutures_histogram": {c: rows[c]["sutures_histogram"] for c in configs},
            "bootstrap": {"resamples": 2000, "seed": BOOTSTRAP_SEED, "level": 0.95},
            # differs from run to run (and between a resumed sweep and an uninterrupted one)
            "timing": {**timing, "workers": args.workers, "ray": args.ray is not None},
        }
        write_json(args.json, out)
        print(f"json: {args.json}")
    if args.events is not None:
        with args.events.open("w") as f:
            for (c, seed), evs in sorted(events.items()):
                for e in evs:
                    f.write(json.dumps({"config": c, "seed": seed, **e}) + "\n")
    return 0
