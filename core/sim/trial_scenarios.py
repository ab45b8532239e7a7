"""Setups for Table I trials: each trial draws its own scenario from documented ranges.

A method that only works on the default scenario is tuned, not good. ``stitch bench trials``
therefore draws every trial's camera (distance, baseline, focal length, tilt), needle (radius,
wire, shine), wound (length, width, height, suture count), light and sensor noise uniformly
from :class:`TrialRanges` (the needle bench's :class:`~core.sim.needle_poses.SceneRanges`
for what both share), with the scenario's error magnitudes (``errors``) kept from the base.
The draw of trial seed ``s`` depends on ``s`` alone, so every method sees the same setups.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from core.scenario import Scenario
from core.sim.needle_poses import SceneRanges

_NEEDLE = SceneRanges()
# Tag of the scenario draw's generator, beside the trial seed (the trial's own streams come
# from ``SeedSequence(seed)``: a different entropy, so the draws are independent of them).
_SCENARIO_TAG = 0x5CE7


@dataclass(frozen=True)
class TrialRanges:
    """Uniform ranges of a trial's setup (people's units; ``sutures`` inclusive integers)."""

    distance_mm: tuple[float, float] = _NEEDLE.distance_mm
    baseline_mm: tuple[float, float] = _NEEDLE.baseline_mm
    focal_px: tuple[float, float] = (1400.0, 1800.0)
    tilt_deg: tuple[float, float] = (20.0, 40.0)
    radius_mm: tuple[float, float] = _NEEDLE.radius_mm
    wire_diameter_mm: tuple[float, float] = (0.8, 1.0)
    specularity: tuple[float, float] = _NEEDLE.specularity
    length_mm: tuple[float, float] = (50.0, 90.0)
    width_mm: tuple[float, float] = (7.0, 11.0)
    height_mm: tuple[float, float] = (8.0, 12.0)
    sutures: tuple[int, int] = (4, 8)
    lighting: tuple[float, float] = _NEEDLE.lighting
    sensor_sigma: tuple[float, float] = (1.0, 4.0)
    # For the per-range breakdown: each range is cut into this many equal bins.
    bins: int = field(default=3, compare=False)

    def as_dict(self) -> dict[str, list[float]]:
        return {f.name: list(getattr(self, f.name)) for f in dataclasses.fields(self) if f.name != "bins"}


def trial_values(s: Scenario) -> dict[str, float]:
    """The drawn values of a scenario, by :class:`TrialRanges`' names (for the breakdown)."""
    return {"distance_mm": s.camera.distance_mm, "baseline_mm": s.camera.baseline_mm,
            "focal_px": s.camera.focal_px, "tilt_deg": s.camera.tilt_deg, "radius_mm": s.needle.radius_mm,
            "wire_diameter_mm": s.needle.wire_diameter_mm, "specularity": s.needle.specularity,
            "length_mm": s.wound.length_mm, "width_mm": s.wound.width_mm, "height_mm": s.wound.height_mm,
            "sutures": float(s.wound.sutures), "lighting": s.lighting.intensity,
            "sensor_sigma": s.noise.sensor_sigma}


def draw_trial_scenario(base: Scenario, ranges: TrialRanges, trial_seed: int) -> Scenario:
    """``base`` with every ranged value drawn for the trial of ``trial_seed``."""
    rng = np.random.default_rng([_SCENARIO_TAG, trial_seed])
    u = lambda r: round(float(rng.uniform(*r)), 3)  # noqa: E731
    lo, hi = ranges.sutures
    return dataclasses.replace(
        base,
        seed=int(rng.integers(0, 2**31 - 1)),
        camera=dataclasses.replace(base.camera, distance_mm=u(ranges.distance_mm), baseline_mm=u(ranges.baseline_mm),
                                   focal_px=u(ranges.focal_px), tilt_deg=u(ranges.tilt_deg)),
        needle=dataclasses.replace(base.needle, radius_mm=u(ranges.radius_mm),
                                   wire_diameter_mm=u(ranges.wire_diameter_mm), specularity=u(ranges.specularity)),
        wound=dataclasses.replace(base.wound, length_mm=u(ranges.length_mm), width_mm=u(ranges.width_mm),
                                  height_mm=u(ranges.height_mm), sutures=int(rng.integers(lo, hi + 1))),
        lighting=dataclasses.replace(base.lighting, intensity=u(ranges.lighting)),
        noise=dataclasses.replace(base.noise, sensor_sigma=u(ranges.sensor_sigma)),
    )


def range_bin(ranges: TrialRanges, name: str, value: float) -> str:
    """The bin label (e.g. '250-317') of ``value`` in range ``name``."""
    lo, hi = getattr(ranges, name)
    if name == "sutures":
        return str(int(value))
    if hi <= lo:
        return f"{lo:g}"
    k = int(np.clip((value - lo) / (hi - lo) * ranges.bins, 0, ranges.bins - 1))
    w = (hi - lo) / ranges.bins
    return f"{lo + k * w:.4g}-{lo + (k + 1) * w:.4g}"
