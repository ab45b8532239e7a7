"""One disparity factory serves both phases: whatever it builds is what they match with.

A recording wrapper around the real SGBM backends (it delegates every call) shows that the
suture plan and the needle estimate use the factory they are given, for every disparity
they compute, through the ``DisparityBackend`` protocol only, with the same results as the
default.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

import core.needle.pipeline as pl
from core.alignment import SuturePlanner
from core.stereo import DisparityBackend, SgbmBackend
from tests.test_alignment import _render
from tests.test_needle_pipeline import _frames, _no_segmenter


@dataclass
class _Log:
    built: list[tuple[float, float]] = field(default_factory=list)
    computed: int = 0


class _Recording:
    """A DisparityBackend that is not an SgbmBackend: it logs and delegates."""

    name = "recording"

    def __init__(self, inner: DisparityBackend, log: _Log) -> None:
        self.inner, self.log = inner, log

    def compute(self, left_gray, right_gray, roi=None):
        self.log.computed += 1
        return self.inner.compute(left_gray, right_gray, roi)

    def narrowed(self, d_lo, d_hi):
        return _Recording(self.inner.narrowed(d_lo, d_hi), self.log)


def _recording_factory(inner_factory, log: _Log):
    def factory(rig, z_min_m, z_max_m):
        log.built.append((z_min_m, z_max_m))
        return _Recording(inner_factory(rig, z_min_m, z_max_m), log)

    return factory


def test_the_plan_matches_with_the_factory_it_is_given():
    from core.scenario import Scenario

    sc = Scenario()
    rig, _, pair = _render(sc)
    d = sc.camera.distance_m
    log = _Log()
    planner = SuturePlanner.default(rig, 0.7 * d, 1.4 * d, _recording_factory(SgbmBackend.for_rig, log))
    assert isinstance(planner.backend, DisparityBackend) and not isinstance(planner.backend, SgbmBackend)
    plan = planner.plan(pair.left, pair.right, rig, 6, np.random.default_rng(0))
    default = SuturePlanner.default(rig, 0.7 * d, 1.4 * d).plan(pair.left, pair.right, rig, 6,
                                                                np.random.default_rng(0))
    assert log.built == [(0.7 * d, 1.4 * d)] * 2  # full and half size
    assert log.computed == 3  # the coarse pass, then both views around the wound
    assert plan.plan_hash == default.plan_hash


def test_the_needle_estimate_matches_with_the_factory_it_is_given(monkeypatch):
    rig, sc, truth, frames = _frames("facing", 1, monkeypatch=monkeypatch)
    cfg = pl.pipeline_config("stitch2", radius_m=sc.needle.radius_m)
    log = _Log()
    # the same tuning as the default, so the estimate must not change
    factory = _recording_factory(pl.needle_sgbm_factory(cfg.sgbm_block), log)
    est = pl.estimate_needle(frames, rig, _no_segmenter, cfg, np.random.default_rng(0), backend_factory=factory)
    assert all(m.circle is not None for m in est.measurements)
    assert log.computed == cfg.n_measurements + 1  # each measurement and the tip window
    assert len(log.built) == log.computed
    default = pl.estimate_needle(frames, rig, _no_segmenter, cfg, np.random.default_rng(0))
    assert est.result.found and default.result.found
    # the tip window's matcher (block 3 here, 5 by default) is the only difference
    assert np.linalg.norm(est.result.center - default.result.center) < 1e-9
    assert np.linalg.norm(est.result.tip - truth.tip) < 1e-3


def test_search_backend_searches_exactly_the_asked_disparities():
    from core.camera import Intrinsics, StereoRig

    rng = np.random.default_rng(0)
    for _ in range(200):
        f, b = rng.uniform(500, 3000), rng.uniform(0.02, 0.1)
        rig = StereoRig(Intrinsics(f, f, 640, 480, 1280, 960), b)
        lo, num = int(rng.integers(0, 600)), 16 * int(rng.integers(1, 20))
        p = pl.search_backend(pl.needle_sgbm_factory(3), rig, (lo, num)).params
        assert (p.min_disparity, p.num_disparities, p.block_size, p.min_texture) == (lo, num, 3, 0.0)
