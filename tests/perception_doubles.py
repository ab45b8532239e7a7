"""A perception double that can doubt: the simulator's truth, except for the faults a test
arms (tests only). Makes the controller's doubt gate (REVIEW) and a lost needle (FAILED)
reachable on purpose, where the plain truth double never gets there."""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from core.control.ports import NeedleReading
from core.needle.pose import NeedleNotFound, Quality
from test_trial import TruthPerception

Fault = Literal["weak", "sigma", "lost"]
# 1 mm 1-sigma on every coordinate: the tip's 3-sigma is 3 mm, over the 2 mm grasp tolerance.
SIGMA_M = 1e-3


class FaultyPerception(TruthPerception):
    """:class:`TruthPerception` whose next estimates carry the armed faults, one each:
    'weak' (quality WEAK, confidence 0.1), 'sigma' (tip 3-sigma ``3 * sigma_m``), 'lost'
    (no needle found)."""

    def __init__(self, sigma_m: float = SIGMA_M, **kw) -> None:
        super().__init__(**kw)
        self.faults: list[Fault] = []
        self.fault_sigma_m = sigma_m

    def arm(self, fault: Fault, n: int = 1) -> None:
        self.faults = [fault] * n

    def needle(self, frames, config, rng, cancelled=lambda: False, held=None, more=None):
        reading = super().needle(frames, config, rng, cancelled, held)
        if not self.faults:
            return reading
        fault = self.faults.pop(0)
        if fault == "lost":
            return NeedleReading(NeedleNotFound("test: the needle is not seen"), reading.n_frames, 0.0)
        pose = reading.result
        if fault == "weak":
            pose = dataclasses.replace(pose, quality=Quality.WEAK, confidence=0.1, note="test: weak")
        else:
            pose = dataclasses.replace(pose, covariance=np.eye(13) * self.fault_sigma_m ** 2)
        return NeedleReading(pose, reading.n_frames, 0.0)
