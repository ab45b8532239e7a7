"""`stitch train needle-unet`: render a training set with the simulator, train, write weights.

Reproducible from the command line: the seed fixes the scenes, the noise, the batches and
the initial weights (or ``--init FILE``: fine-tune from those weights, same architecture).
Prints the held-out mask IoU, in distribution and for needle sizes and lighting outside the
training ranges, and the needle IoU by pose kind (the hand-drawn kinds and the trial's own,
``core.sim.trial_poses``). ``--eval-only`` prints the same for existing weights, training
nothing. The weights' metadata records the command, the training stream and its seed.

Streams (``core.sim.streams``): the training set is the ``train`` stream's seed ``--seed``; the
held-out sets by range are other seeds of the ``train`` stream (never the training set's
generator); the by-pose sets are the ``dev`` stream's (what one decides on); the ``report``
stream is never used here.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from console.errors import UserError


def register(add) -> None:
    p = add("train", "needle-unet", "train the needle segmentation U-Net on rendered scenes")
    p.add_argument("--scenes", type=int, default=240, help="training scenes to render (default 240)")
    p.add_argument("--eval-scenes", type=int, default=20, help="held-out scenes per test set")
    p.add_argument("--steps", type=int, default=1600, help="optimiser steps (default 1600)")
    p.add_argument("--batch", type=int, default=8, help="images per step (default 8)")
    p.add_argument("--base", type=int, default=8, help="U-Net base channels (default 8)")
    p.add_argument("--levels", type=int, default=3, help="U-Net poolings (default 3)")
    p.add_argument("--lr", type=float, default=4e-3, help="peak learning rate")
    p.add_argument("--crop", type=int, default=128, help="training crop size, px (default 128)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--poses", default="all",
                   help="comma-separated needle pose kinds to train on (default all; see bench needle --poses)")
    p.add_argument("--init", type=Path, default=None,
                   help="start from these weights (fine-tune; --base/--levels are taken from the file); "
                        "with --eval-only, the weights to evaluate (default: shipped)")
    p.add_argument("--eval-only", action="store_true",
                   help="evaluate --init (default: the shipped weights) on the held-out sets; train nothing")
    p.add_argument("--threads", type=int, default=0,
                   help="torch CPU threads (default: torch's choice; 1 is faster on a busy machine)")
    p.add_argument("--data-cache", type=Path, default=None,
                   help="keep the rendered training set in this .npz (reused only if made with the same "
                        "dataset arguments and rendering code)")
    p.add_argument("--out", type=Path, default=None, help="weights file (default: the shipped one)")
    p.add_argument("--json", type=Path, default=None, help="also write the IoU report here")
    p.set_defaults(func=run)


_CROP_PX = 160  # fine training crops, px


def _dataset_key(args, ranges) -> str:
    """A digest of everything that decides the rendered training set: the dataset version,
    seed, scene count, crop size, pose kinds, scene ranges and base scenario, and the source
    of the modules that render, pose and label it (an edited renderer must not reuse old
    images; the trial's poses come from the controller and the simulator: all of both)."""
    import dataclasses
    import hashlib
    import json

    import core.control
    import core.sim
    import core.sim.needle_dataset as nd
    from core.scenario import Scenario

    h = hashlib.sha256(json.dumps({
        "version": nd.DATASET_VERSION, "seed": args.seed, "scenes": args.scenes, "poses": args.poses,
        "crop_px": _CROP_PX, "ranges": dataclasses.asdict(ranges), "base": repr(Scenario()),
    }, sort_keys=True).encode())
    for pkg in (core.sim, core.control):
        for f in sorted(Path(pkg.__file__).parent.glob("*.py")):
            h.update(f.read_bytes())
    return h.hexdigest()


def _kinds(arg: str) -> tuple[str, ...]:
    from console.commands.bench_needle import pose_kinds
    from core.sim.trial_poses import ALL_POSE_KINDS

    return pose_kinds(arg, ALL_POSE_KINDS)


def _read_cache(cache: Path, key: str):
    """The cached (fine, coarse) sets if ``cache`` holds this key, else None (a damaged or
    foreign file is reported and rendered again, never trusted)."""
    import zipfile

    import numpy as np

    from core.sim.needle_dataset import SegmentationSet

    try:
        with np.load(cache, allow_pickle=False) as z:
            if str(z["key"]) != key:
                print(f"{cache}: made with other dataset arguments or code; rendering again",
                      file=sys.stderr)
                return None
            return (SegmentationSet(z["fine_images"], z["fine_targets"]),
                    SegmentationSet(z["coarse_images"], z["coarse_targets"]))
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        print(f"{cache}: unreadable data cache ({type(exc).__name__}); rendering again",
              file=sys.stderr)
        return None


def _training_set(args, render_dataset, ranges, tqdm):
    """Render the training set, or reload it from ``--data-cache`` if made with these args."""
    import os

    import numpy as np

    from core.sim.streams import TRAINING  # the training stream: the shipped weights' seeds

    key = _dataset_key(args, ranges)
    cache = args.data_cache
    if cache is not None and cache.exists():
        cached = _read_cache(cache, key)
        if cached is not None:
            return cached
    with tqdm(total=args.scenes, desc="render training scenes", file=sys.stderr) as bar:
        fine, coarse = render_dataset(args.scenes, TRAINING.rng(args.seed), ranges,
                                      crop_px=_CROP_PX, progress=bar.update, kinds=_kinds(args.poses))
    if cache is not None:
        tmp = cache.with_name(cache.name + ".tmp")
        try:
            cache.parent.mkdir(parents=True, exist_ok=True)
            with open(tmp, "wb") as f:
                np.savez(f, key=np.array(key), fine_images=fine.images, fine_targets=fine.targets,
                         coarse_images=coarse.images, coarse_targets=coarse.targets)
            os.replace(tmp, cache)
        except OSError as exc:
            raise UserError(f"cannot write the data cache {cache}: {exc.strerror or exc}") from None
    return fine, coarse


def _save_weights(out: Path, state: dict) -> None:
    """Write the checkpoint atomically and read it back the way every user will
    (``load_unet``: tensors and plain data only), so a file that would not load never ships."""
    import io
    import os

    import torch

    from core.segmentation.unet import load_unet

    buf = io.BytesIO()
    torch.save(state, buf)
    try:
        load_unet(buf.getvalue())
    except ValueError as exc:
        raise UserError(f"the trained checkpoint does not read back: {exc}") from None
    tmp = out.with_name(out.name + ".tmp")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_bytes(buf.getvalue())
        os.replace(tmp, out)
    except OSError as exc:
        raise UserError(f"cannot write {out}: {exc.strerror or exc}") from None


def _initial_model(path: Path | None):
    """The model in the weights file ``path`` (None: the shipped weights), trainable (not
    fused), and its metadata."""
    from console.weights import read_shipped_unet
    from core.segmentation.unet import load_unet_model

    what = f"--init {path}" if path is not None else "the shipped weights"
    try:
        return load_unet_model(read_shipped_unet() if path is None else path.read_bytes())
    except FileNotFoundError:
        raise UserError(f"{what}: not found") from None
    except ValueError as exc:  # a damaged or foreign file: one line, nothing lost
        raise UserError(f"{what}: {exc}") from None


def _evaluate(seg, args, tqdm) -> dict:
    """Held-out IoU by scene ranges (train stream, other seeds) and needle IoU by pose kind
    (dev stream, in-distribution ranges)."""
    from core.segmentation.unet import GRIPPER, NEEDLE, THREAD, mask_iou
    from core.sim.needle_dataset import HELD_OUT_RANGES, TRAIN_RANGES, render_dataset
    from core.sim.streams import DEVELOPMENT, TRAINING
    from core.sim.trial_poses import ALL_POSE_KINDS

    out: dict = {"held_out": {}, "by_pose": {}, "held_out_stream": TRAINING.name,
                 "by_pose_stream": DEVELOPMENT.name, "eval_scenes": args.eval_scenes}
    for i, (name, ranges) in enumerate(HELD_OUT_RANGES.items()):
        rng = TRAINING.rng(10_000 + 7919 * (i + 1) + args.seed)
        with tqdm(total=args.eval_scenes, desc=f"render held-out {name}", file=sys.stderr) as bar:
            f, c = render_dataset(args.eval_scenes, rng, ranges, progress=bar.update)
        out["held_out"][name] = {
            "needle_iou": round(mask_iou(seg, f, NEEDLE), 4),
            "thread_iou": round(mask_iou(seg, f, THREAD), 4),
            "gripper_iou": round(mask_iou(seg, f, GRIPPER), 4),
            "coarse_needle_iou": round(mask_iou(seg, c, NEEDLE), 4),
            "radius_mm": list(ranges.radius_mm),
            "lighting": list(ranges.lighting),
        }
    for k, kind in enumerate(ALL_POSE_KINDS):
        rng = DEVELOPMENT.rng(70_000 + 101 * k + args.seed)
        with tqdm(total=args.eval_scenes, desc=f"render {kind}", file=sys.stderr) as bar:
            f, c = render_dataset(args.eval_scenes, rng, TRAIN_RANGES, progress=bar.update, kinds=(kind,))
        out["by_pose"][kind] = {"needle_iou": round(mask_iou(seg, f, NEEDLE), 4),
                                "coarse_needle_iou": round(mask_iou(seg, c, NEEDLE), 4)}
    return out


def _print_eval(report: dict) -> None:
    print(f"{'held-out set':28s} {'needle IoU':>10s} {'thread IoU':>10s} {'gripper IoU':>11s} "
          f"{'coarse IoU':>10s}")
    for name, r in report["held_out"].items():
        print(f"{name:28s} {r['needle_iou']:10.3f} {r['thread_iou']:10.3f} {r['gripper_iou']:11.3f} "
              f"{r['coarse_needle_iou']:10.3f}")
    print(f"{'pose kind (dev stream)':28s} {'needle IoU':>10s} {'coarse IoU':>10s}")
    for kind, r in report["by_pose"].items():
        print(f"{kind:28s} {r['needle_iou']:10.3f} {r['coarse_needle_iou']:10.3f}")


def run(args: argparse.Namespace) -> int:
    if args.scenes < 1 or args.steps < 1 or args.batch < 1 or args.eval_scenes < 1:
        raise UserError("--scenes, --eval-scenes, --steps and --batch must be positive")
    import shlex

    import numpy as np
    import torch
    from tqdm import tqdm

    from core.sim.needle_dataset import DATASET_VERSION, TRAIN_RANGES, render_dataset
    from core.sim.streams import TRAINING
    from core.segmentation.unet import WEIGHTS_PATH, UNet, UNetSegmenter, checkpoint, train_unet

    kinds = _kinds(args.poses)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    t0 = time.perf_counter()
    if args.eval_only:
        model, meta = _initial_model(args.init)
        model.eval()
        report = {"weights": str(args.init or "shipped"), "trained_with": {k: meta.get(k) for k in
                  ("command", "stream", "seed", "poses", "train_scenes", "steps")},
                  **_evaluate(UNetSegmenter(model), args, tqdm)}
        report["minutes"] = round((time.perf_counter() - t0) / 60.0, 1)
        _print_eval(report)
        if args.json:
            from console.files import write_json

            write_json(args.json, report)
        return 0
    out = args.out or WEIGHTS_PATH
    fine, coarse = _training_set(args, render_dataset, TRAIN_RANGES, tqdm)
    if args.init is not None:
        model, init_meta = _initial_model(args.init)
    else:
        model, init_meta = UNet(base=args.base, levels=args.levels), None
    n_params = sum(p.numel() for p in model.parameters())
    with tqdm(total=args.steps, desc=f"train U-Net ({n_params} params)", file=sys.stderr) as bar:

        def tick(loss: float) -> None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.3f}", refresh=False)

        losses = train_unet(model, [fine, coarse, fine], args.steps, args.batch, args.seed,
                            lr=args.lr, crop_px=args.crop, progress=tick)
    report: dict = {"params": n_params, "train_scenes": args.scenes, "steps": args.steps,
                    "command": shlex.join(["stitch", *sys.argv[1:]]), "stream": TRAINING.name,
                    "seed": args.seed, "poses": list(kinds), "dataset_version": DATASET_VERSION,
                    "init": None if args.init is None else {"path": str(args.init), "meta": init_meta},
                    "final_loss": float(np.mean(losses[-50:]))}
    report.update(_evaluate(UNetSegmenter(model), args, tqdm))
    report["minutes"] = round((time.perf_counter() - t0) / 60.0, 1)
    _save_weights(out, checkpoint(model, **report))
    _print_eval(report)
    print(f"weights: {out} ({out.stat().st_size / 1e6:.2f} MB, {n_params} params, "
          f"{report['minutes']} min)")
    if args.json:
        from console.files import write_json

        write_json(args.json, report)
    return 0
