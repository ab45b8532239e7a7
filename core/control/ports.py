"""The controller's ports: everything it needs from the world, as typed Protocols.

The controller (:mod:`core.control.controller`) knows only these; what stands behind them
decides whether it sutures in the simulator or on a real dVRK:

=================  ===========================================  ================================
port               simulator                                     real dVRK (``console.backends``)
=================  ===========================================  ================================
``Bimanual``       ``SimDVRK.robot`` (+ ``CorrectedPSM``)        CRTK PSMs over ROS 2 / DDS
``FrameSource``    renders the scene at the arms' true poses     endoscope topics, a bag, a folder
``Perception``     :class:`core.perception.PipelinePerception`   the same
``TaskWorld``      task physics, a person's correction, truth    :class:`NullWorld` (does nothing)
=================  ===========================================  ================================

A simulator in another process (the dVRK stand-in, ``stitch sim-dvrk --dds``) serves its task
world over DDS (``console.backends.dds_world.RemoteWorld``); a world there that stops
answering raises :class:`StaleWorld`, and the run holds as it does on stale robot data.

``core.robot.Bimanual`` is the arm port (see :mod:`core.robot` for its contracts). A task
world is what only a simulator has: it answers a step's physical event (a jaw closing on
the wire, the bite), says what it measured when a subtask ends, applies the correction a
person makes in a take-over, and scores estimates against its ground truth for benchmarks.
On a real robot the tissue answers by itself, the surgeon reports what failed, and nothing
is scored against truth: :class:`NullWorld`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Protocol, Sequence

import numpy as np

from core.suture_plan import SuturePlan
from core.camera import StereoRig
from core.events import ErrorType
from core.control.machine import HandBackChoice, Phase
from core.control.subtasks import Step, SubtaskPlan
from core.frames import StaleFrames, StereoFrame
from core.needle.endpoints import HeldEnd
from core.needle.pose import NeedleResult
from core.perception import EstimateCancelled, NeedleReading, PlanCancelled

__all__ = ["EstimateCancelled", "ErrorType", "FrameSource", "HandBackChoice", "NeedleReading", "NullWorld", "Perception", "PlanCancelled", "StaleFrames",
           "StaleWorld", "StereoFrame", "SubtaskReport", "TaskWorld"]


class FrameSource(Protocol):
    """Rectified stereo pairs of the work site and the rig that took them."""

    @property
    def rig(self) -> StereoRig:
        """The (rectified) stereo rig: intrinsics, baseline, ``T_left_world`` where known."""
        ...

    def grab(self, k: int) -> list[StereoFrame]:
        """``k`` fresh pairs of the site as it is now (the arms hold while they are taken);
        raises :class:`StaleFrames` if the camera stopped delivering."""
        ...

    def latest(self) -> StereoFrame | None:
        """The newest pair taken (for views); never blocks."""
        ...


class Perception(Protocol):
    """Images in, plan and needle pose out (perception never sees a simulator's state)."""

    def plan(self, frame: StereoFrame, n: int, rng: np.random.Generator,
             cancelled: Callable[[], bool] = lambda: False) -> SuturePlan:
        """The suture plan; raises ``core.alignment.AlignmentError`` if the images allow none
        and :class:`PlanCancelled` (between its stages) once ``cancelled()`` is true."""
        ...

    def n_frames(self, config: str) -> int:
        """How many stereo pairs a needle estimate under ``config`` takes at least."""
        ...

    def needle(self, frames: Sequence[StereoFrame], config: str, rng: np.random.Generator,
               cancelled: Callable[[], bool] = lambda: False, held: HeldEnd | None = None,
               more: Callable[[int], Sequence[StereoFrame]] | None = None) -> NeedleReading:
        """A needle estimate from pairs of the static scene; raises :class:`EstimateCancelled`
        (between measurements) once ``cancelled()`` is true. ``held``: where one end is, as the
        controller knows from its own actions (its grasp, or where it left the needle in the
        tissue): a cue besides the thread (None: not known). ``more(k)``: ``k`` fresh pairs,
        for an estimate that wants more than ``frames`` (the paper's 10-15 measurements; None:
        it makes do with ``frames``). The reading's ``n_frames`` counts the pairs used."""
        ...


class StaleWorld(Exception):
    """The task world did not answer in time (a simulator in another process stopped or is
    out of reach): the run holds, as on stale robot data."""


@dataclass(frozen=True)
class SubtaskReport:
    """What the world measured when a subtask's motions ended.

    ``failure`` is (error type, detail) when the subtask failed, decided by what happened
    (never by the method); ``measured`` holds the measured values for the log (mm, degrees);
    ``stitch_closed`` is known after an extraction where the world can tell (else None)."""

    failure: tuple[ErrorType, str] | None = None
    measured: Mapping[str, float] = field(default_factory=dict)
    stitch_closed: bool | None = None


class TaskWorld(Protocol):
    """What only a simulated world has (a real one: :class:`NullWorld`)."""

    def begin(self, phase: Phase, suture: int, sub: SubtaskPlan) -> None:
        """A subtask's motions are about to start."""
        ...

    def after_step(self, step: Step) -> None:
        """The step's moves completed: answer its physical event (``step.event``)."""
        ...

    def finish(self) -> SubtaskReport:
        """The subtask's motions all completed: what happened."""
        ...

    def take_over(self, phase: Phase, suture: int) -> None:
        """A person takes the arms (the robot already holds): on a real dVRK, teleoperation."""
        ...

    def correct(self, phase: Phase, suture: int, choice: HandBackChoice) -> None:
        """The person hands back after correcting ``phase`` of suture ``suture`` (on a real
        dVRK: teleoperation ends and the arms are still and ENABLED when this returns)."""
        ...

    def estimate_truth(self, est: NeedleResult) -> dict[str, float]:
        """Errors of an estimate against ground truth (benchmarks only; {} when unknown)."""
        ...

    def view(self) -> Any:
        """What the world can show beyond the arms (thread, stitches...), or None."""
        ...


class NullWorld:
    """The task world of a real robot: the tissue answers by itself, nothing is scored."""

    def begin(self, phase: Phase, suture: int, sub: SubtaskPlan) -> None:
        return None

    def after_step(self, step: Step) -> None:
        return None

    def finish(self) -> SubtaskReport:
        return SubtaskReport()

    def take_over(self, phase: Phase, suture: int) -> None:
        return None

    def correct(self, phase: Phase, suture: int, choice: HandBackChoice) -> None:
        return None

    def estimate_truth(self, est: NeedleResult) -> dict[str, float]:
        return {}

    def view(self) -> Any:
        return None
