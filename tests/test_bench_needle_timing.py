"""`stitch bench needle` reports the timings the speed targets are stated in."""

from __future__ import annotations

import numpy as np
import pytest

from console.commands.bench_needle import _camera_paced_latency, _summary


def _row(first: float, rest: float, paced_first: float, paced_rest: float, n: int = 10) -> dict:
    return {"kind": "held", "scene": 0, "draw": 0, "first_draw": True, "kept": True, "suture": 0,
            "n_measurements": n, "n_first": 10,
            "estimate_s": 0.3, "estimate_cpu_s": 0.5, "latency_s": 0.04, "visible_share": 1.0,
            "radius_mm": 12.0, "distance_mm": 300.0, "baseline_mm": 60.0, "lighting": 1.0, "specularity": 0.5,
            "measurements_ms": [first] + [rest] * 9, "paced_measurements_ms": [paced_first] + [paced_rest] * 9,
            "stages_ms": [{"locate": 30.0, "segment": 10.0}] + [{"segment": 10.0, "stereo": 5.0}] * 9,
            "timings_ms": {"measurements": 200.0, "ekf": 1.0, "tip_refinement": 12.0},
            "found": True, "tip": 0.1, "swage": 0.1, "normal": 0.3, "center": 0.05, "quality": "good",
            "success": True}


def test_summary_reports_first_median_paced_latency_cpu_and_stages():
    s = _summary([_row(70.0, 20.0, 75.0, 22.0), _row(90.0, 24.0, 95.0, 26.0, n=13)])
    per = s["measurements_per_estimate"]
    assert per["median"] == 11.5 and per["max"] == 13 and per["more_than_first"] == 1
    assert s["measurement_ms"]["median"] == 24.0 and s["measurement_ms"]["first_with_locate_median"] == 80.0
    assert s["measurement_paced_ms"]["median"] == 26.0
    assert s["measurement_paced_ms"]["first_with_locate_median"] == 85.0
    assert s["latency_after_last_frame_s"]["median"] == 0.04 and s["estimate_cpu_s"]["median"] == 0.5
    assert s["stage_ms_median"] == {"locate": 30.0, "segment": 10.0, "stereo": 5.0, "ekf": 1.0,
                                    "tip_refinement": 12.0}
    assert "paced_measurements_ms" not in s["scenes"][0]


class _Clock:
    """Simulated time: sleeping and the stand-in's work advance it, nothing else does."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


class _Estimator:
    """Takes `work_s` per pair on ``clock`` (a stand-in for the pipeline's timing only: the
    bench's pacing arithmetic is what is tested here)."""

    def __init__(self, n: int, work_s: float, clock: _Clock) -> None:
        self.remaining, self.work_s, self.clock = n, work_s, clock

    def add(self, left, right) -> None:
        self.clock.sleep(self.work_s)
        self.remaining -= 1

    def finish(self) -> None:
        pass


def test_camera_paced_latency_counts_from_the_last_frame_and_times_each_measurement():
    frames = [(None, None)] * 4
    clock = _Clock()
    latency, each = _camera_paced_latency(_Estimator(4, 0.01, clock), frames, fps=20.0,
                                          clock=clock, sleep=clock.sleep)
    assert each == pytest.approx([10.0] * 4)
    # each pair is measured before the next arrives (50 ms apart): ready one measurement after the last
    assert latency == pytest.approx(0.01) and np.isfinite(latency)
    # a measurement slower than the frame period: each later pair waits, the latency grows
    clock = _Clock()
    latency, each = _camera_paced_latency(_Estimator(4, 0.08, clock), frames, fps=20.0,
                                          clock=clock, sleep=clock.sleep)
    assert each == pytest.approx([80.0] * 4)
    assert latency == pytest.approx(4 * 0.08 - 3 * 0.05)


def test_cpu_stage_timings_refuse_parallel_workers(capsys):
    from console.cli import main

    assert main(["bench", "needle", "--scenarios", "1", "--stage-clock", "cpu", "--workers", "2"]) == 2
    assert "use --workers 1" in capsys.readouterr().err


def test_extra_pairs_are_drawn_once_and_fed_alike_to_every_estimate(monkeypatch):
    """The pairs beyond the first ten come from the scene's own generator, drawn when first
    asked for, and each estimate of the scene (every configuration, paced or not) gets the same."""
    import core.sim.render as render
    from console.commands.bench_needle import _ExtraPairs

    drawn = []

    class _Pair:
        def __init__(self, k):
            self.left, self.right = f"L{k}", f"R{k}"

    def noise(clean, sigma, rng):
        drawn.append(rng.integers(1000))
        return _Pair(len(drawn))

    monkeypatch.setattr(render, "add_sensor_noise", noise)
    extra = _ExtraPairs(type("Clean", (), {"sensor_sigma": 2.0})(), np.random.default_rng(0))
    first, second = extra.feed(), extra.feed()
    assert first(1) == [("L1", "R1")] and first(2) == [("L2", "R2"), ("L3", "R3")]
    assert second(3) == [("L1", "R1"), ("L2", "R2"), ("L3", "R3")] and len(drawn) == 3
    assert second(1) == [("L4", "R4")] and len(drawn) == 4
