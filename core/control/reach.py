"""Can the arms carry a plan out? Checked when the plan is made, before the surgeon approves.

Each suture's key tool positions are predicted from the plan alone (no needle estimate yet):
g1 at the insertion site; g2 at the extraction site, at the end of the cinch pull D_i (the
pull grows with the sutures still to come: D_1 = n d is the longest) and over the next site
for the handover. A position outside an arm's workspace box (in its base frame, less a
``margin_m`` kept for the needle's offset in the jaw and the estimates' errors) refuses the
suture with the reason; the robot would refuse the motion mid-suture anyway
(``GoalRejected``), after the needle is already in the tissue.

Refusals are typed by the subtask that cannot be carried out (``core.events.ERROR_TYPES``):
the insertion (I), the extraction grasp or the handover (M), the cinch pull (T: the thread
cannot be cinched, as a short pull is typed by the task physics).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from core.control.subtasks import SubtaskParams, site_frame
from core.geometry import Array, invert_T, normalize
from core.suture_plan import SuturePlan


@dataclass(frozen=True)
class Workspace:
    """Per arm, the box it reaches in its base frame (m): ``lo``/``hi`` (3,) each."""

    lo: Mapping[str, tuple[float, float, float]]
    hi: Mapping[str, tuple[float, float, float]]
    margin_m: float = 0.005

    def outside(self, arm: str, p_base: Array) -> float:
        """How far (m) ``p_base`` lies outside ``arm``'s box shrunk by the margin (0 inside)."""
        lo = np.asarray(self.lo[arm]) + self.margin_m
        hi = np.asarray(self.hi[arm]) - self.margin_m
        return float(np.linalg.norm(np.maximum(lo - p_base, 0.0) + np.maximum(p_base - hi, 0.0)))


@dataclass(frozen=True)
class Refusal:
    """Suture ``suture`` cannot be carried out: the subtask (phase name) that cannot, the
    error type it fails with and why."""

    suture: int
    phase: str
    error_type: str
    reason: str


def _goals(plan: SuturePlan, i: int, p: SubtaskParams) -> list[tuple[str, str, str, str, Array]]:
    """(arm, phase, error type, what, left-frame position) of suture i's key tool positions."""
    S = site_frame(plan, i)
    x, y, z = S[:3, 0], S[:3, 1], S[:3, 2]
    d = p.cinch_direction_site
    out_point = plan.extraction[i - 1] + p.extract_pullout_m * normalize(x + z)
    cinch_end = out_point + float(plan.cinch_m[i - 1]) * normalize(d[0] * x + d[1] * y + d[2] * z)
    goals = [("g1", "INSERTION", "I", "the insertion", plan.insertion[i - 1]),
             ("g2", "EXTRACTION", "M", "the extraction grasp", plan.extraction[i - 1]),
             ("g2", "EXTRACTION", "T", f"the end of the {1000 * float(plan.cinch_m[i - 1]):.0f} mm cinch pull",
              cinch_end)]
    if i < plan.n:
        nxt = site_frame(plan, i + 1)
        goals.append(("g2", "EXTRACTION", "M", "the handover position over the next site",
                      nxt[:3, 3] + p.handover_height_m * nxt[:3, 2]))
    return goals


def check_plan(plan: SuturePlan, T_left_base: Mapping[str, Array], ws: Workspace,
               p: SubtaskParams = SubtaskParams()) -> dict[int, Refusal]:
    """The sutures of ``plan`` the arms cannot carry out (by suture index; empty: all can)."""
    out: dict[int, Refusal] = {}
    for i in range(1, plan.n + 1):
        for arm, phase, kind, what, q in _goals(plan, i, p):
            p_base = (invert_T(T_left_base[arm]) @ np.append(q, 1.0))[:3]
            miss = ws.outside(arm, p_base)
            if miss > 0.0:
                out[i] = Refusal(i, phase, kind, f"{what} lies {1000 * miss:.0f} mm outside {arm}'s workspace "
                                          f"(margin {1000 * ws.margin_m:.0f} mm)")
                break
    return out
