"""The needle estimate fed a pair at a time, side by side on two threads, and cancelled."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

import core.needle.pipeline as pl
from tests.test_needle_pipeline import _frames, _no_segmenter


def test_pair_by_pair_and_threaded_give_the_batch_estimate(monkeypatch):
    rig, sc, truth, frames = _frames("held", 3, monkeypatch=monkeypatch)
    cfg = pl.pipeline_config("stitch2", radius_m=sc.needle.radius_m)
    batch = pl.estimate_needle(frames, rig, _no_segmenter, cfg, np.random.default_rng(0)).result
    stream = pl.NeedleEstimator(rig, _no_segmenter, cfg, np.random.default_rng(0))
    for left, right in frames:
        assert stream.remaining > 0
        stream.add(left, right)
    assert stream.remaining == 0
    with pytest.raises(ValueError, match="takes 10 stereo pairs"):
        stream.add(*frames[0])
    streamed = stream.finish().result
    with ThreadPoolExecutor(2) as pool:
        threaded = pl.estimate_needle(frames, rig, _no_segmenter, cfg, np.random.default_rng(0),
                                      mapper=pool.map).result
    assert batch.found and np.linalg.norm(batch.tip - truth.tip) < 1e-3
    for pose in (streamed, threaded):
        assert np.array_equal(pose.state, batch.state) and np.array_equal(pose.covariance, batch.covariance)


def test_an_estimate_cannot_finish_early(monkeypatch):
    rig, sc, _, frames = _frames("facing", 1, n=3, monkeypatch=monkeypatch)
    est = pl.NeedleEstimator(rig, _no_segmenter, pl.pipeline_config("stitch2", radius_m=sc.needle.radius_m),
                             np.random.default_rng(0))
    est.add(*frames[0])
    with pytest.raises(ValueError, match="needs 10 stereo pairs, got 1"):
        est.finish()


def test_cancelled_stops_before_the_next_measurement(monkeypatch):
    rig, sc, _, frames = _frames("facing", 1, monkeypatch=monkeypatch)
    cfg = pl.pipeline_config("stitch2", radius_m=sc.needle.radius_m)
    measured = []
    real = pl.measure_needle

    def counting(*a, **k):
        measured.append(1)
        return real(*a, **k)

    monkeypatch.setattr(pl, "measure_needle", counting)
    with pytest.raises(pl.EstimateCancelled, match="after 3 of 10"):
        pl.estimate_needle(frames, rig, _no_segmenter, cfg, np.random.default_rng(0),
                           cancelled=lambda: len(measured) >= 3)
    assert len(measured) == 3


def test_cancelled_after_the_last_measurement_stops_before_the_tip_refinement(monkeypatch):
    rig, sc, _, frames = _frames("facing", 1, monkeypatch=monkeypatch)
    cfg = pl.pipeline_config("stitch2", radius_m=sc.needle.radius_m)
    measured, finished = [], []
    real_measure, real_finish = pl.measure_needle, pl.NeedleEstimator.finish

    def counting(*a, **k):
        measured.append(1)
        return real_measure(*a, **k)

    monkeypatch.setattr(pl, "measure_needle", counting)
    monkeypatch.setattr(pl.NeedleEstimator, "finish", lambda self: finished.append(1) or real_finish(self))
    with pytest.raises(pl.EstimateCancelled, match="before the tip refinement"):
        pl.estimate_needle(frames, rig, _no_segmenter, cfg, np.random.default_rng(0),
                           cancelled=lambda: len(measured) >= cfg.n_measurements)
    assert len(measured) == cfg.n_measurements and finished == []
