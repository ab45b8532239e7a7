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
    with pytest.raises(ValueError, match="wants no more stereo pairs"):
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


def _circle(offset_m: float) -> "pl.CircleMeasurement":
    """A half-circle needle 300 mm in front of the camera, moved ``offset_m`` along x."""
    c = np.array([offset_m, 0.0, 0.3])
    n, r = np.array([0.0, 0.0, 1.0]), 0.012
    return pl.CircleMeasurement(center=c, normal=n, radius_m=r, tip=c + [r, 0, 0], swage=c - [r, 0, 0],
                                swage_evidence=1.0, n_points=200, n_inliers=200, rms_m=1e-4)


def _scripted(monkeypatch, offsets):
    """``measure_needle`` replaced: the k-th pair gives the circle moved ``offsets[k]`` (None:
    no needle); returns the list of pairs measured."""
    seen = []

    def measure(left, right, *a, **k):
        off = offsets[len(seen)]
        seen.append(left)
        if off is None:
            return pl.Measurement(None, "the segmentation found no needle", None)
        return pl.Measurement(_circle(off), "", None)

    monkeypatch.setattr(pl, "measure_needle", measure)
    return seen


def _estimate(monkeypatch, offsets, n_given=10, more=True):
    seen = _scripted(monkeypatch, offsets)
    frames = [(k, k) for k in range(n_given)]
    asked = []

    def fresh(k):
        asked.append(k)
        return [(len(frames) + len(asked), 0)] * k

    cfg = pl.pipeline_config("stitch2", radius_m=0.012, refine_tip=False)
    rig = None  # (the scripted measurements need no camera)
    est = pl.estimate_needle(frames, rig, _no_segmenter, cfg, np.random.default_rng(0),
                             more=fresh if more else None)
    return est, seen, asked


def test_update_measurements_outside_the_gate_bring_more_pairs_until_three_pass(monkeypatch):
    """The paper's 10-15 measurements: 7 to start the filter, then pairs until 3 updates
    lie within its 3-sigma gate (three 5 mm outliers: 13 pairs)."""
    offsets = [0.0] * 7 + [0.005] * 3 + [0.0] * 5
    ekf = pl.ekf_needle_estimate
    runs = []
    monkeypatch.setattr(pl, "ekf_needle_estimate", lambda Z, *a: runs.append(len(Z)) or ekf(Z, *a))
    est, seen, asked = _estimate(monkeypatch, offsets)
    assert runs == [10, 11, 12, 13]  # the filter once per set of measurements, its last reused at the end
    assert len(seen) == 13 and asked == [1, 1, 1]
    assert est.result.found and est.result.n_measurements == 10  # 7 averaged + 3 updates
    assert est.result.quality.value == "good" and len(est.measurements) == 13
    assert abs(est.result.center[0]) < 1e-6  # the outliers did not move it


def test_no_update_within_the_gate_stops_at_fifteen_and_is_weak(monkeypatch):
    est, seen, asked = _estimate(monkeypatch, [0.0] * 7 + [0.005] * 8)
    assert len(seen) == 15 and len(asked) == 5
    assert est.result.found and est.result.quality.value == "weak"
    assert "gated out" in est.result.note


def test_ten_that_agree_take_no_more_and_a_missing_one_is_replaced(monkeypatch):
    est, seen, asked = _estimate(monkeypatch, [0.0] * 15)
    assert len(seen) == 10 and asked == []
    # one of the first ten found no needle: the filter has 7 + 2, so one more pair; the miss
    # still marks the estimate weak (a needle hidden in one frame may be hidden wrongly in others)
    est, seen, asked = _estimate(monkeypatch, [0.0] * 4 + [None] + [0.0] * 10)
    assert len(seen) == 11 and asked == [1]
    assert est.result.quality.value == "weak" and "1 of 11 measurements found no needle" in est.result.note


def test_without_more_pairs_the_estimate_makes_do_with_those_given(monkeypatch):
    est, seen, asked = _estimate(monkeypatch, [0.0] * 7 + [0.005] * 8, more=False)
    assert len(seen) == 10 and est.result.quality.value == "weak"
    # pairs given beyond the first ten are used before any are asked for
    est, seen, asked = _estimate(monkeypatch, [0.0] * 7 + [0.005] * 3 + [0.0] * 5, n_given=12)
    assert len(seen) == 13 and asked == [1]


def test_nothing_found_in_ten_pairs_asks_for_no_more(monkeypatch):
    est, seen, asked = _estimate(monkeypatch, [None] * 15)
    assert len(seen) == 10 and asked == [] and not est.result.found
