"""The needle estimate handed to the controller: a frozen pose, or a "not found" result.

The pose is a circle in the **left camera frame** (metres): centre ``c``, unit normal ``n``,
radius, and the two endpoints, the tip and the swage end (where the thread attaches). The
normal's sign follows the needle frame of :attr:`NeedlePose.T_left_needle`: seen from
``+n`` the arc runs counter-clockwise from the tip to the swage end.

The paper's 13-D EKF state is ``x = [c, l, r, n, radius]``; here the "left" endpoint ``l``
is the tip and the "right" endpoint ``r`` the swage end, so every measurement orders them
the same way before they are averaged.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import Enum

import numpy as np

from core.geometry import Array, check_rigid, make_T, normalize, rotate_vectors, transform_points

STATE_DIM = 13
C = slice(0, 3)  # circle centre c
L = slice(3, 6)  # "left" endpoint l: the tip
R = slice(6, 9)  # "right" endpoint r: the swage end
N = slice(9, 12)  # unit normal n
RADIUS = 12  # radius r


def _finite_vec(name: str, v: Array, shape: tuple[int, ...]) -> Array:
    a = np.array(v, dtype=float, copy=True)
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be a finite array of shape {shape}, got {a.shape}")
    a.setflags(write=False)
    return a


def state_vector(center: Array, tip: Array, swage: Array, normal: Array, radius: float) -> Array:
    """The paper's 13-D state ``[c, l, r, n, radius]`` as a 1-D ``(13,)`` array."""
    return np.concatenate([center, tip, swage, normal, [radius]]).astype(float)


class Quality(str, Enum):
    """How far the controller may trust a pose: ``GOOD`` to act on, ``WEAK`` to re-measure."""

    GOOD = "good"
    WEAK = "weak"


@dataclass(frozen=True)
class NeedlePose:
    """A needle estimate in the left camera frame (another after :meth:`in_frame`); every
    field is finite by construction.

    ``covariance`` is the ``(13, 13)`` covariance of the state ``[c, l, r, n, radius]``
    (m^2; the normal's block is dimensionless). ``confidence`` in [0, 1] combines the
    share of measurements that passed the gate with how clearly the thread marked the swage
    end.
    """

    center: Array
    normal: Array
    radius_m: float
    tip: Array
    swage: Array
    covariance: Array
    n_measurements: int
    confidence: float
    quality: Quality
    note: str = ""  # why the quality is what it is, for people

    def __post_init__(self) -> None:
        for name in ("center", "tip", "swage"):
            object.__setattr__(self, name, _finite_vec(name, getattr(self, name), (3,)))
        n = _finite_vec("normal", self.normal, (3,))
        if abs(np.linalg.norm(n) - 1.0) > 1e-6:
            n = normalize(n)
            n.setflags(write=False)
        object.__setattr__(self, "normal", n)
        cov = _finite_vec("covariance", self.covariance, (STATE_DIM, STATE_DIM))
        object.__setattr__(self, "covariance", cov)
        if not np.isfinite(self.radius_m) or self.radius_m <= 0:
            raise ValueError(f"radius must be positive and finite, got {self.radius_m}")
        if not 0.0 <= self.confidence <= 1.0:
            raise ValueError(f"confidence must be in [0, 1], got {self.confidence}")
        if self.n_measurements < 1:
            raise ValueError("a pose needs at least one measurement")
        object.__setattr__(self, "quality", Quality(self.quality))

    @property
    def found(self) -> bool:
        return True

    @property
    def state(self) -> Array:
        """The 13-D state ``[c, l, r, n, radius]``."""
        return state_vector(self.center, self.tip, self.swage, self.normal, self.radius_m)

    @property
    def endpoint_std_m(self) -> float:
        """Largest 1-sigma position uncertainty of either endpoint, metres."""
        d = np.diag(self.covariance)
        return float(np.sqrt(max(d[L].max(), d[R].max())))

    def in_frame(self, T_new_old: Array) -> "NeedlePose":
        """The same estimate in another frame, ``T_new_old`` mapping this pose's frame into it.

        Centre, tip and swage are transformed, the normal rotated, and the covariance follows
        the same linear map: ``J P J^T`` with ``J = diag(R, R, R, R, 1)`` (a translation adds
        no uncertainty; the radius is frame-free).
        """
        T = check_rigid(T_new_old, "T_new_old")
        Rot = T[:3, :3]
        J = np.eye(STATE_DIM)
        for block in (C, L, R, N):
            J[block, block] = Rot
        cov = J @ self.covariance @ J.T
        return replace(
            self,
            center=transform_points(T, self.center),
            normal=rotate_vectors(T, self.normal),
            tip=transform_points(T, self.tip),
            swage=transform_points(T, self.swage),
            covariance=0.5 * (cov + cov.T),
        )

    @property
    def T_left_needle(self) -> Array:
        """4x4 pose of the needle frame in the left camera frame (the simulator models the same frame).

        x points from the centre to the tip, z along the normal, so the arc is at angles
        [0, arc] about z; ``T_world_needle = T_world_left @ T_left_needle``.
        """
        x = self.tip - self.center
        x = normalize(x - (x @ self.normal) * self.normal)
        return make_T(np.column_stack([x, np.cross(self.normal, x), self.normal]), self.center)


@dataclass(frozen=True)
class NeedleNotFound:
    """No usable needle estimate; ``reason`` says why in words a person can act on."""

    reason: str
    n_measurements: int = 0

    @property
    def found(self) -> bool:
        return False


NeedleResult = NeedlePose | NeedleNotFound
