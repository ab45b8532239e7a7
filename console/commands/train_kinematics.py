"""`stitch train kinematics`: reproduce the shipped calibration weights (seeded).

Runs a simulated calibration session per arm (random motions observed by a tracker), fits
the GRU correction of ``core.calibration_model`` and writes ``core/weights/kinematics.pt``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from console.errors import UserError

DEFAULT_OUT = Path(__file__).resolve().parents[2] / "core" / "weights" / "kinematics.pt"


def register(add) -> None:
    p = add("train", "kinematics", "train the learned kinematic correction of g1 and g2")
    p.add_argument("--samples", type=int, default=20000, help="calibration motions per arm")
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--arms", default="g1,g2", help="comma-separated arm names")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="weights file to write")
    p.add_argument(
        "--static", action="store_true", help="hide the command history (a static baseline)"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch
    from tqdm import tqdm

    from core.calibration_model import save_corrections, train_correction
    from core.sim.calibration_data import simulated_calibration_data
    from core.robot import ARM_NAMES
    from core.sim.dvrk import ARM_UNIT_SEEDS

    arms = [a.strip() for a in args.arms.split(",") if a.strip()]
    bad = [a for a in arms if a not in ARM_NAMES]
    if bad or not arms:
        raise UserError(f"--arms: unknown arm {bad[0] if bad else args.arms!r} (known: g1, g2)")
    if args.samples < 100 or args.epochs < 1:
        raise UserError("--samples must be >= 100 and --epochs >= 1")
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    corrections = {}
    for k, name in enumerate(arms):
        with tqdm(total=args.samples, desc=f"{name} calibration motions", file=sys.stderr) as bar:
            data, centre = simulated_calibration_data(
                name, args.samples, seed=args.seed * 100 + k, progress=bar.update
            )
        with tqdm(total=args.epochs, desc=f"{name} training", file=sys.stderr) as bar:

            def progress(epoch: int, loss: float) -> None:
                bar.set_postfix(loss=f"{loss:.4f}")
                bar.update(1)

            corr = train_correction(
                name, data, centre, seed=args.seed * 100 + k, epochs=args.epochs,
                history=not args.static, progress=progress,
            )
        held, _ = simulated_calibration_data(name, 1000, seed=10_000 + args.seed * 100 + k)
        windows = held.windows if not args.static else np.repeat(held.commands[:, None], held.windows.shape[1], 1)
        pred = np.array([corr.predict(w, c) for w, c in zip(windows, held.commands)])
        before = np.linalg.norm(held.errors[:, :3], axis=1)
        after = np.linalg.norm(held.errors[:, :3] - pred[:, :3], axis=1)
        print(
            f"{name}: held-out position error {np.median(before):.2f} mm -> "
            f"{np.median(after):.2f} mm median (p95 {np.percentile(before, 95):.2f} -> "
            f"{np.percentile(after, 95):.2f} mm)"
        )
        corrections[name] = corr
    meta = {
        "seed": args.seed,
        "samples": args.samples,
        "epochs": args.epochs,
        "history": not args.static,
        "unit_seeds": {n: ARM_UNIT_SEEDS[n] for n in arms},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_bytes(save_corrections(corrections, meta))
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KB) in {time.perf_counter() - t0:.0f} s")
    return 0
