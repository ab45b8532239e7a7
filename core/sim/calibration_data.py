"""Kinematic calibration data recorded on a simulated arm (the real-arm recorder is
``core.calibration_model.collect_calibration_data``, fed by a tracker)."""

from __future__ import annotations

from typing import Callable

import numpy as np

from core.calibration_model import CalibrationData, calibration_goals, collect_calibration_data
from core.geometry import Array
from core.sim.dvrk import SimDVRK


def simulated_calibration_data(
    name: str,
    n: int,
    seed: int,
    tick_s: float = 5.0,
    tracker_sigma_m: float = 1e-4,
    progress: Callable[[int], None] | None = None,
) -> tuple[CalibrationData, Array]:
    """A calibration session on a simulated arm: ``n`` random motions observed by a tracker
    with ``tracker_sigma_m`` noise per axis. Returns the data and the workspace centre.

    A coarse tick (5 s: most moves end within one step) is exact here and ~100x cheaper:
    ``move_cp`` moves each RCM joint monotonically, and a play operator driven monotonically
    from y0 ends at ``clip(y0, q1 - r, q1 + r)`` whatever the steps; only the noise's path
    length becomes the chord.
    """
    rng = np.random.default_rng(seed)
    sim = SimDVRK(rng, tick_s=tick_s)
    sim.ready()
    arm = sim.psms[name]
    tracker = np.random.default_rng([seed, 1])

    def observe_true() -> Array:
        T = sim.true_cp(name).T.copy()
        T[:3, 3] += tracker.normal(0.0, tracker_sigma_m, 3)
        return T

    centre = sim.workspace_centre(name)
    goals = calibration_goals(rng, n, arm.setpoint_cp().T, centre)
    return collect_calibration_data(arm, observe_true, goals, progress), centre
