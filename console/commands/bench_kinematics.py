"""`stitch bench kinematics`: tool position error without and with the learned correction.

For each arm, the same held-out random motions (a seed the training never used) are sent
to a raw simulated arm and to the corrected arm; after each move the TRUE tool pose is
compared with the desired one. Prints a table and writes JSON with ``--json OUT``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from console.errors import UserError
from console.files import write_json


def register(add) -> None:
    p = add("bench", "kinematics", "uncorrected vs corrected tool position error, per arm")
    p.add_argument("--moves", type=int, default=500, help="held-out motions per arm")
    p.add_argument("--seed", type=int, default=2024)
    p.add_argument("--weights", type=Path, default=None, help="weights file (default: shipped)")
    p.add_argument("--json", type=Path, default=None, metavar="OUT", help="write results here")
    p.set_defaults(func=run)


def _errors(arm, sim, goals) -> tuple[list[float], list[float]]:
    import numpy as np

    from core.geometry import R_to_axis_angle

    pos, rot = [], []
    for goal in goals:
        if not arm.move_cp(goal).wait():
            raise RuntimeError(f"{arm.name}: benchmark move did not reach its goal")
        T = sim.true_cp(arm.name).T
        pos.append(float(np.linalg.norm(T[:3, 3] - goal[:3, 3])) * 1000.0)
        rot.append(float(np.degrees(R_to_axis_angle(T[:3, :3] @ goal[:3, :3].T)[1])))
    return pos, rot


def _inference_us(corr, arm, n: int = 300) -> dict:
    """Median microseconds per command: after a move (history summary cached) and while
    streaming servo_cp (the history changed, so its GRU summary is recomputed too)."""
    import numpy as np

    from core.calibration_model import CommandHistory

    T = arm.inner.setpoint_cp().T
    window = CommandHistory(T[:3, 3]).window()
    state = corr.history_state(window)
    out = {}
    for key, call in (
        ("cached", lambda: corr.command_for(window, T, state=state)),
        ("new_history", lambda: corr.command_for(window, T)),
    ):
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            call()
            times.append(time.perf_counter() - t0)
        out[key] = float(np.median(times) * 1e6)
    return out


def _stats(values) -> dict:
    import numpy as np

    v = np.asarray(values)
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "max": float(v.max())}


def run(args: argparse.Namespace) -> int:
    import numpy as np
    from tqdm import tqdm

    from console.weights import read_shipped_kinematics
    from core.calibration_model import CorrectedPSM, calibration_goals, load_corrections
    from core.robot import ARM_NAMES
    from core.sim.dvrk import SimDVRK

    if args.moves < 10:
        raise UserError("--moves must be >= 10")
    if args.weights is not None and not args.weights.is_file():
        raise UserError(f"--weights: no such file: {args.weights}")
    try:
        data = args.weights.read_bytes() if args.weights else read_shipped_kinematics()
        corrections = load_corrections(data)
    except ValueError as exc:
        raise UserError(f"--weights: {exc}") from None
    results = {}
    for k, name in enumerate(ARM_NAMES):
        if name not in corrections:
            raise UserError(f"the weights have no correction for {name}")
        arms = {}
        for mode in ("uncorrected", "corrected"):
            sim = SimDVRK(np.random.default_rng([args.seed, k]))
            sim.ready()
            raw = sim.psms[name]
            arms[mode] = (CorrectedPSM(raw, corrections[name]) if mode == "corrected" else raw, sim)
        start = arms["uncorrected"][0].measured_cp().T
        goals = list(
            calibration_goals(
                np.random.default_rng([args.seed, k, 7]), args.moves, start,
                arms["uncorrected"][1].workspace_centre(name),
            )
        )
        row = {}
        for mode, (arm, sim) in arms.items():
            pos, rot = _errors(arm, sim, tqdm(goals, desc=f"{name} {mode}", file=sys.stderr))
            row[mode] = {"position_mm": _stats(pos), "rotation_deg": _stats(rot)}
        row["inference_us"] = _inference_us(corrections[name], arms["corrected"][0])
        results[name] = row
    print(f"{'arm':4} {'mode':12} {'pos median':>11} {'pos p95':>9} {'rot median':>11}")
    for name, row in results.items():
        for mode in ("uncorrected", "corrected"):
            r = row[mode]
            print(
                f"{name:4} {mode:12} {r['position_mm']['median']:8.2f} mm {r['position_mm']['p95']:6.2f} mm"
                f" {r['rotation_deg']['median']:7.2f} deg"
            )
        us = row["inference_us"]
        print(
            f"{name:4} inference per command: {us['cached']:.0f} us after a move, "
            f"{us['new_history']:.0f} us while streaming"
        )
    print("paper's target: about 0.5 mm residual after RNN calibration (Hwang et al. 2020)")
    if args.json:
        out = {"moves_per_arm": args.moves, "seed": args.seed, "arms": results}
        write_json(args.json, out)
        print(f"wrote {args.json}")
    return 0
