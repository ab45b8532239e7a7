"""The paper's perception behind the controller's ``Perception`` port: images in, plan and
needle pose out. It never sees a simulator's state, so the same object runs on rendered
frames, a recorded bag or a live endoscope.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

__all__ = ["EstimateCancelled", "NeedleReading", "PipelinePerception", "PlanCancelled"]

import numpy as np

from core.alignment import PlanCancelled, SuturePlanner
from core.suture_plan import SuturePlan
from core.camera import StereoRig
from core.frames import StereoFrame
from core.needle.endpoints import HeldEnd
from core.needle.pipeline import EstimateCancelled, Mapper
from core.needle.pose import NeedleResult
from core.stereo import DisparityFactory


@dataclass(frozen=True)
class NeedleReading:
    """A needle estimate and what it cost: ``n_frames`` pairs used, ``compute_s`` seconds."""

    result: NeedleResult
    n_frames: int
    compute_s: float
    timings_ms: Mapping[str, float] = field(default_factory=dict)


class PipelinePerception:
    """3D suture alignment (Phase A) and the 6D needle pose estimator (Phase B).

    ``needle_segmenter`` is the needle U-Net (``core.segmentation.unet.UNetSegmenter``,
    loaded by the console: core reads no files); ``needle_radius_m`` the needle's nominal
    specification (the paper's assumption 1); ``clock`` (seconds) times each estimate, so a
    reading's ``compute_s`` is measured where a clock is given and 0 otherwise; ``mapper``
    (a ``map``: the console passes a thread pool's) segments both images of a pair side by
    side.
    """

    def __init__(self, rig: StereoRig, planner: SuturePlanner, needle_segmenter: Any,
                 needle_radius_m: float, clock: Callable[[], float] | None = None,
                 backend_factory: DisparityFactory | None = None, mapper: Mapper = map) -> None:
        self.rig, self.planner, self.segmenter = rig, planner, needle_segmenter
        self.radius_m = needle_radius_m
        self.clock = clock
        self.backend_factory = backend_factory  # None: each phase's tuned SGBM
        self.mapper = mapper

    @classmethod
    def default(cls, rig: StereoRig, distance_m: float, needle_segmenter: Any, needle_radius_m: float,
                clock: Callable[[], float] | None = None,
                backend_factory: DisparityFactory | None = None, mapper: Mapper = map) -> "PipelinePerception":
        """Disparity over 0.7-1.4 x the camera's working distance and the geometric wound
        segmenter; one ``backend_factory`` (``core.stereo.DisparityFactory``) serves both
        phases (None: each phase's tuned SGBM)."""
        planner = SuturePlanner.default(rig, 0.7 * distance_m, 1.4 * distance_m, backend_factory)
        return cls(rig, planner, needle_segmenter, needle_radius_m, clock, backend_factory, mapper)

    def plan(self, frame: StereoFrame, n: int, rng: np.random.Generator,
             cancelled: Callable[[], bool] = lambda: False) -> SuturePlan:
        """The plan; ``PlanCancelled`` between its stages once ``cancelled()``."""
        return self.planner.plan(frame.left, frame.right, self.rig, n, rng, cancelled)

    def n_frames(self, config: str) -> int:
        from core.needle.pipeline import pipeline_config

        return pipeline_config(config, radius_m=self.radius_m).n_measurements

    def needle(self, frames: Sequence[StereoFrame], config: str, rng: np.random.Generator,
               cancelled: Callable[[], bool] = lambda: False, held: HeldEnd | None = None,
               more: Callable[[int], Sequence[StereoFrame]] | None = None) -> NeedleReading:
        """The estimate; ``EstimateCancelled`` before a measurement once ``cancelled()``;
        ``held``: where one end is known to be (``core.needle.endpoints.HeldEnd``); ``more``:
        fresh pairs when the filter wants more than ``frames``."""
        from core.needle.pipeline import estimate_needle, pipeline_config

        cfg = pipeline_config(config, radius_m=self.radius_m)
        t0 = self.clock() if self.clock is not None else 0.0
        pairs = [(f.left, f.right) for f in frames]
        extra = None if more is None else (lambda k: [(f.left, f.right) for f in more(k)])
        est = estimate_needle(pairs, self.rig, self.segmenter, cfg, rng, self.clock, self.backend_factory,
                              cancelled=cancelled, mapper=self.mapper, held=held, more=extra)
        dt = (self.clock() - t0) if self.clock is not None else 0.0
        return NeedleReading(est.result, len(est.measurements), dt, dict(est.timings_ms))
