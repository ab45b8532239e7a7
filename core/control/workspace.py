"""The arms' reach as the controller knows it: a box per arm in its base frame.

Shared by the plan check (:mod:`core.control.reach`, before the surgeon approves) and the
subtasks (:mod:`core.control.subtasks`: a cinch pull that would leave g2's box is cut at the
edge of reach and finished by regrasps of the thread), so both ask the same question of the
same numbers. Positions come in the LEFT camera frame and are taken to each arm's base frame
through the registration ``T_left_base`` the controller was given.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from core.geometry import Array, invert_T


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

    def extent(self, arm: str, p0_base: Array, u_base: Array) -> float:
        """How far (m) the ray ``p0 + t u`` (``u`` a unit vector) stays in the shrunk box from
        ``p0`` (the slab method; 0 if ``p0`` is outside, ``inf`` if it never leaves)."""
        if self.outside(arm, p0_base) > 0.0:
            return 0.0
        lo = np.asarray(self.lo[arm]) + self.margin_m
        hi = np.asarray(self.hi[arm]) - self.margin_m
        t = np.inf
        for k in range(3):
            if u_base[k] > 1e-12:
                t = min(t, (hi[k] - p0_base[k]) / u_base[k])
            elif u_base[k] < -1e-12:
                t = min(t, (lo[k] - p0_base[k]) / u_base[k])
        return float(max(t - 1e-6, 0.0))  # (a hair inside, so the end point itself is inside)


@dataclass(frozen=True)
class Reach:
    """A workspace with the registrations that take left-camera positions to each base."""

    T_left_base: Mapping[str, Array]
    workspace: Workspace

    def _base(self, arm: str, p_left: Array) -> Array:
        return (invert_T(self.T_left_base[arm]) @ np.append(p_left, 1.0))[:3]

    def miss(self, arm: str, p_left: Array) -> float:
        """How far (m) ``p_left`` lies outside ``arm``'s reach (0 inside)."""
        return self.workspace.outside(arm, self._base(arm, p_left))

    def extent(self, arm: str, p0_left: Array, u_left: Array) -> float:
        """How far (m) ``arm`` reaches from ``p0_left`` along the unit direction ``u_left``."""
        u_base = invert_T(self.T_left_base[arm])[:3, :3] @ u_left
        return self.workspace.extent(arm, self._base(arm, p0_left), u_base)
