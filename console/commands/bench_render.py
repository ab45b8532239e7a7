"""`stitch bench render`: time the stereo renderer per 1280x960 pair (target: median <= 150 ms).

Two workloads, because the renderer caches the static phantom:

* **suture frames**: what a simulated suture does, frame after frame: the phantom stays,
  the needle, g1 and the thread move, new sensor noise each frame (the headline number);
* **new phantom**: every pair a new scene (new texture seed, needle pose), nothing cached
  but the per-camera ray tables: the cost of the first frame of a scene.
"""

from __future__ import annotations

import argparse
import time


def register(add) -> None:
    p = add("bench", "render", "time the stereo renderer (median/p90 ms per pair)")
    p.add_argument("--scenario", default=None, help="scenario YAML file (default: built-in defaults)")
    p.add_argument("--repeats", type=int, default=30, help="pairs per workload (default 30)")
    p.add_argument("--json", dest="json_out", default=None, help="write the results as JSON")
    p.set_defaults(func=run)


def _moved(scene, k: int):
    """Frame k of a simple motion: the needle (in g1's jaw) drifts and turns a little."""
    import dataclasses

    import numpy as np

    from core.geometry import axis_angle_to_R, make_T
    from core.sim.world import grasp_needle, thread_from_swage

    needle = scene.needle
    phase = 0.3 * k
    T = needle.T_world_needle.copy()
    T = make_T(axis_angle_to_R(np.array([0.0, 0.0, 1.0]), 0.02 * np.sin(phase)), np.zeros(3)) @ T
    T[:3, 3] += np.array([0.002 * np.sin(phase), 0.001 * k % 0.004, 0.001 * np.cos(phase)])
    needle = dataclasses.replace(needle, T_world_needle=T)
    g1 = grasp_needle(scene.grippers[0], needle, needle.arc_rad * 0.62, scene.grippers[0].T_world_tool[:3, 2])
    thread = dataclasses.replace(
        scene.thread, points_world=thread_from_swage(needle.swage, scene.wound, np.random.default_rng(k))
    )
    return dataclasses.replace(scene, needle=needle, grippers=(g1, *scene.grippers[1:]), thread=thread)


def _stats(ms: list[float]) -> dict:
    import numpy as np

    a = np.asarray(ms)
    return {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)), "n": len(ms)}


def run(args: argparse.Namespace) -> int:
    import dataclasses

    import numpy as np
    from tqdm import tqdm

    from console.files import load_scenario, write_json
    from console.errors import UserError
    from core.sim.render import add_sensor_noise, render_clean
    from core.sim.world import make_scene, rig_from_camera

    if args.repeats < 1:
        raise UserError(f"--repeats: must be >= 1, got {args.repeats}")
    scenario = load_scenario(args.scenario)
    rig = rig_from_camera(scenario.camera)
    rng = np.random.default_rng(scenario.seed)
    base = make_scene(scenario, rng)
    n = scenario.wound.sutures
    sigma = scenario.noise.sensor_sigma
    render_clean(rig, base, n)  # warm the ray tables and the phantom cache

    results: dict[str, dict[str, list[float]]] = {}
    workloads = {
        "suture frames": lambda k: _moved(base, k),
        "new phantom": lambda k: make_scene(dataclasses.replace(scenario, seed=scenario.seed + 1 + k), np.random.default_rng(scenario.seed + 1 + k)),
    }
    for name, scene_of in workloads.items():
        times: dict[str, list[float]] = {"clean": [], "noise": [], "total": [], "cpu": []}
        for k in tqdm(range(args.repeats), desc=f"bench render: {name}", leave=False):
            scene = scene_of(k)
            c0 = time.process_time()
            t0 = time.perf_counter()
            clean = render_clean(rig, scene, n)
            t1 = time.perf_counter()
            add_sensor_noise(clean, sigma, rng)
            t2 = time.perf_counter()
            times["cpu"].append((time.process_time() - c0) * 1e3)
            times["clean"].append((t1 - t0) * 1e3)
            times["noise"].append((t2 - t1) * 1e3)
            times["total"].append((t2 - t0) * 1e3)
        results[name] = times

    K = rig.intrinsics
    print(f"stitch bench render: {K.width}x{K.height} stereo pairs, {args.repeats} per workload")
    print(f"{'workload':<16} {'clean med':>10} {'noise med':>10} {'total med':>10} {'total p90':>10} {'cpu med':>8}  (ms per pair)")
    summary = {}
    for name, t in results.items():
        s = {k: _stats(v) for k, v in t.items()}
        summary[name] = s
        print(
            f"{name:<16} {s['clean']['median_ms']:>10.1f} {s['noise']['median_ms']:>10.1f} "
            f"{s['total']['median_ms']:>10.1f} {s['total']['p90_ms']:>10.1f} {s['cpu']['median_ms']:>8.1f}"
        )
    target = 150.0
    headline = summary["suture frames"]["total"]["median_ms"]
    print(
        f"median per pair (suture frames): {headline:.1f} ms wall, target <= {target:.0f} ms: "
        f"{'met' if headline <= target else 'NOT met'} (cpu = this process's CPU time; wall grows when "
        "other work shares the cores)"
    )
    if args.json_out:
        write_json(
            args.json_out,
            {
                "image_size": [K.width, K.height],
                "repeats": args.repeats,
                "target_median_ms": target,
                "median_ms": headline,
                "workloads": summary,
            },
        )
    return 0
