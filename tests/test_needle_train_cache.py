"""`stitch train needle-unet --data-cache`: reused only for the same dataset, never trusted."""

import argparse
import contextlib
import dataclasses

import numpy as np

from console.commands import train_needle_unet as tr
from core.sim.needle_dataset import (
    HELD_OUT_RANGES,
    TRAIN_RANGES,
    SegmentationSet,
)


def _args(tmp_path, **kw):
    return argparse.Namespace(**{"seed": 0, "scenes": 2, "poses": "all", "data_cache": tmp_path / "set.npz", **kw})


class _Renderer:
    """Stands in for render_dataset: counts calls, returns tiny sets made from the seed."""

    def __init__(self):
        self.calls = 0

    def __call__(self, n, rng, ranges, crop_px, progress, kinds):
        self.calls += 1
        img = rng.integers(0, 255, (n, 4, 4, 3), dtype=np.uint8)
        tgt = np.zeros((n, 3, 4, 4), np.uint8)
        return SegmentationSet(img, tgt), SegmentationSet(img[:, :1, :1], tgt[:, :, :1, :1])


def _no_bar(**_):
    return contextlib.nullcontext(argparse.Namespace(update=lambda k=1: None))


def test_key_covers_every_dataset_argument(tmp_path):
    base = tr._dataset_key(_args(tmp_path), TRAIN_RANGES)
    assert base == tr._dataset_key(_args(tmp_path), TRAIN_RANGES)
    others = {
        tr._dataset_key(_args(tmp_path, seed=1), TRAIN_RANGES),
        tr._dataset_key(_args(tmp_path, scenes=3), TRAIN_RANGES),
        tr._dataset_key(_args(tmp_path, poses="held,trial_handover"), TRAIN_RANGES),
        tr._dataset_key(_args(tmp_path), HELD_OUT_RANGES["small_needle_dim_light"]),
        tr._dataset_key(_args(tmp_path), dataclasses.replace(TRAIN_RANGES, lighting=(0.7, 1.31))),
    }
    assert base not in others and len(others) == 5


def test_cache_is_reused_for_the_same_key_and_rendered_again_otherwise(tmp_path):
    render = _Renderer()
    first = tr._training_set(_args(tmp_path), render, TRAIN_RANGES, _no_bar)
    again = tr._training_set(_args(tmp_path), render, TRAIN_RANGES, _no_bar)
    assert render.calls == 1 and np.array_equal(first[0].images, again[0].images)
    tr._training_set(_args(tmp_path, scenes=3), render, TRAIN_RANGES, _no_bar)
    assert render.calls == 2


def test_damaged_cache_is_rendered_again_and_replaced(tmp_path, capsys):
    args = _args(tmp_path)
    args.data_cache.write_bytes(b"PK\x03\x04 not really a zip")
    render = _Renderer()
    tr._training_set(args, render, TRAIN_RANGES, _no_bar)
    assert render.calls == 1 and "unreadable data cache" in capsys.readouterr().err
    assert tr._read_cache(args.data_cache, tr._dataset_key(args, TRAIN_RANGES)) is not None
