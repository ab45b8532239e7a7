"""`stitch train needle-unet`: render a training set with the simulator, train, write weights.

Reproducible from the command line: the seed fixes the scenes, the noise, the batches and
the initial weights. Prints the held-out mask IoU, in distribution and for needle sizes and
lighting outside the training ranges.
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
    seed, scene count, crop size, scene ranges and base scenario, and the source of the
    modules that render and label it (an edited renderer must not reuse old images)."""
    import dataclasses
    import hashlib
    import json

    import core.sim.needle_dataset as nd
    import core.sim.needle_poses
    import core.sim.render
    import core.sim.scene
    import core.sim.world
    from core.scenario import Scenario

    h = hashlib.sha256(json.dumps({
        "version": nd.DATASET_VERSION, "seed": args.seed, "scenes": args.scenes,
        "crop_px": _CROP_PX, "ranges": dataclasses.asdict(ranges), "base": repr(Scenario()),
    }, sort_keys=True).encode())
    for mod in (nd, core.sim.needle_poses, core.sim.render, core.sim.scene, core.sim.world):
        h.update(Path(mod.__file__).read_bytes())
    return h.hexdigest()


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
                                      crop_px=_CROP_PX, progress=bar.update)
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


def run(args: argparse.Namespace) -> int:
    if args.scenes < 1 or args.steps < 1 or args.batch < 1 or args.eval_scenes < 1:
        raise UserError("--scenes, --eval-scenes, --steps and --batch must be positive")
    import numpy as np
    import torch
    from tqdm import tqdm

    from core.sim.streams import TRAINING

    from core.sim.needle_dataset import (
        HELD_OUT_RANGES,
        TRAIN_RANGES,
        render_dataset,
    )
    from core.segmentation.unet import (
        GRIPPER,
        NEEDLE,
        THREAD,
        WEIGHTS_PATH,
        UNet,
        UNetSegmenter,
        checkpoint,
        mask_iou,
        train_unet,
    )

    out = args.out or WEIGHTS_PATH
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    t0 = time.perf_counter()
    fine, coarse = _training_set(args, render_dataset, TRAIN_RANGES, tqdm)
    model = UNet(base=args.base, levels=args.levels)
    n_params = sum(p.numel() for p in model.parameters())
    with tqdm(total=args.steps, desc=f"train U-Net ({n_params} params)", file=sys.stderr) as bar:

        def tick(loss: float) -> None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.3f}", refresh=False)

        losses = train_unet(model, [fine, coarse, fine], args.steps, args.batch, args.seed,
                            lr=args.lr, crop_px=args.crop, progress=tick)
    seg = UNetSegmenter(model)
    report: dict = {"params": n_params, "train_scenes": args.scenes, "steps": args.steps,
                    "stream": TRAINING.name, "seed": args.seed, "final_loss": float(np.mean(losses[-50:])), "held_out": {}}
    for i, (name, ranges) in enumerate(HELD_OUT_RANGES.items()):
        rng = TRAINING.rng(10_000 + 7919 * (i + 1) + args.seed)
        with tqdm(total=args.eval_scenes, desc=f"render held-out {name}", file=sys.stderr) as bar:
            f, c = render_dataset(args.eval_scenes, rng, ranges, progress=bar.update)
        report["held_out"][name] = {
            "needle_iou": round(mask_iou(seg, f, NEEDLE), 4),
            "thread_iou": round(mask_iou(seg, f, THREAD), 4),
            "gripper_iou": round(mask_iou(seg, f, GRIPPER), 4),
            "coarse_needle_iou": round(mask_iou(seg, c, NEEDLE), 4),
            "radius_mm": list(ranges.radius_mm),
            "lighting": list(ranges.lighting),
        }
    report["minutes"] = round((time.perf_counter() - t0) / 60.0, 1)
    _save_weights(out, checkpoint(model, **report))
    print(f"{'held-out set':28s} {'needle IoU':>10s} {'thread IoU':>10s} {'gripper IoU':>11s} "
          f"{'coarse IoU':>10s}")
    for name, r in report["held_out"].items():
        print(f"{name:28s} {r['needle_iou']:10.3f} {r['thread_iou']:10.3f} {r['gripper_iou']:11.3f} "
              f"{r['coarse_needle_iou']:10.3f}")
    print(f"weights: {out} ({out.stat().st_size / 1e6:.2f} MB, {n_params} params, "
          f"{report['minutes']} min)")
    if args.json:
        from console.files import write_json

        write_json(args.json, report)
    return 0
