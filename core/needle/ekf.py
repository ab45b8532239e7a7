"""The paper's EKF needle estimate: a new filter per needle interaction, F = H = I.

State and measurement are the 13-D ``x = [c, l, r, n, radius]`` (``core.needle.pose``).
The needle is stationary while it is measured, so the state transition is the identity
(``F = I``, no process noise) and so is the measurement model (``H = I``). As in the paper:

1. the initial state and covariance come from averaging the first ``n_init`` (7)
   measurements;
2. the EKF update is applied to the next ``n_update`` (3) measurements that lie within
   ``gate_sigma`` (3) standard deviations of the initial state; the others are skipped.

Before averaging, every measurement is put in the same order (the tip in ``l``, the swage
end in ``r``, the normal signed to match): one measurement whose thread cue was missed has
its endpoints swapped and normal flipped, and averaging it unaligned would put both
endpoints near the middle of the arc. The majority of the thread evidence decides which end
is the tip. The initial average also drops measurements that lie far from the component-wise
median (a robust start; with only 7 samples one bad fit would otherwise move the mean by
millimetres), and the per-component spread is floored so a near-identical set of
measurements cannot make the filter infinitely sure.

The spread of the initial measurements serves twice: ``R`` (one measurement's noise) is
their variance, and the initial ``P`` is that variance divided by their number (the
uncertainty of their mean), so the final estimate weighs all accepted measurements alike.
Only the diagonal is used: 7 samples cannot estimate a full 13x13 covariance (rank <= 6).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from core.geometry import Array
from core.needle.pose import L, N, R, RADIUS, STATE_DIM

_I = np.eye(STATE_DIM)


@dataclass(frozen=True)
class EkfConfig:
    """Measurement counts, gate and the smallest per-component standard deviation."""

    n_init: int = 7
    n_update: int = 3
    gate_sigma: float = 3.0
    min_std_position_m: float = 0.0003
    min_std_normal: float = 0.01
    min_std_radius_m: float = 0.0001

    def __post_init__(self) -> None:
        floors = (self.min_std_position_m, self.min_std_normal, self.min_std_radius_m)
        if self.n_init < 1 or self.n_update < 0 or self.gate_sigma <= 0 or min(floors) <= 0:
            raise ValueError(f"invalid EKF configuration {self}")

    @property
    def min_std(self) -> Array:
        """(13,) floor of the per-component standard deviation."""
        s = np.full(STATE_DIM, self.min_std_position_m)
        s[N] = self.min_std_normal
        s[RADIUS] = self.min_std_radius_m
        return s


@dataclass(frozen=True)
class EkfEstimate:
    """The filtered state ``x`` (13,), covariance ``P`` (13, 13) and what went into them."""

    x: Array
    P: Array
    n_init_used: int
    n_updates: int
    n_gated_out: int
    tip_agreement: float  # thread evidence for the chosen tip end, summed, in [-1, 1]


def flip(z: Array) -> Array:
    """The same circle with its endpoints swapped and its normal reversed."""
    out = z.copy()
    out[L], out[R], out[N] = z[R], z[L], -z[N]
    return out


def align_measurements(Z: Array, evidence: Array) -> tuple[Array, Array]:
    """(M, 13) measurements put in one endpoint order; their evidence signed to match.

    The reference is the medoid under the order-free distance, so one odd measurement does
    not set the order; the thread evidence summed over all of them picks the tip end.
    """
    Z = np.asarray(Z, dtype=float)
    ev = np.asarray(evidence, dtype=float).copy()
    F = np.array([flip(z) for z in Z])
    same = np.linalg.norm(Z[:, None, 3:9] - Z[None, :, 3:9], axis=2)
    swapped = np.linalg.norm(Z[:, None, 3:9] - F[None, :, 3:9], axis=2)
    ref = int(np.argmin(np.minimum(same, swapped).sum(axis=1)))
    out = Z.copy()
    for i in range(len(Z)):
        if swapped[ref, i] < same[ref, i]:
            out[i], ev[i] = F[i], -ev[i]
    if ev.sum() < 0:
        out = np.array([flip(z) for z in out])
        ev = -ev
    return out, ev


def renormalise(x: Array) -> Array:
    """The state with its normal block rescaled to unit length (averages shrink it)."""
    out = x.copy()
    out[N] = x[N] / max(np.linalg.norm(x[N]), 1e-12)
    return out


def initial_state(Z_init: Array, cfg: EkfConfig) -> tuple[Array, Array, Array, int]:
    """x0, P0, R from the first measurements: (13,), (13, 13), (13, 13), number averaged."""
    Z = np.asarray(Z_init, dtype=float)
    floor = cfg.min_std
    med = np.median(Z, axis=0)
    mad_std = np.maximum(1.4826 * np.median(np.abs(Z - med), axis=0), floor)
    score = np.max(np.abs(Z - med) / mad_std, axis=1)
    keep = score <= cfg.gate_sigma
    if keep.sum() < (len(Z) + 1) // 2:  # at least the better half is averaged
        keep = score <= np.sort(score)[(len(Z) + 1) // 2 - 1]
    K = Z[keep]
    x0 = renormalise(K.mean(axis=0))
    std = K.std(axis=0, ddof=1) if len(K) > 1 else np.zeros(STATE_DIM)
    var = np.maximum(std, floor) ** 2
    return x0, np.diag(var / len(K)), np.diag(var), int(len(K))


def within_gate(z: Array, x0: Array, R: Array, k: float) -> bool:
    """The paper's gate: every component of z within k standard deviations of x0."""
    return bool(np.all(np.abs(z - x0) <= k * np.sqrt(np.diag(R))))


def new_filter(x0: Array, P0: Array, R: Array) -> ExtendedKalmanFilter:
    """A filterpy EKF for a stationary needle: F = I, Q = 0, 1-D state ``(13,)``."""
    ekf = ExtendedKalmanFilter(dim_x=STATE_DIM, dim_z=STATE_DIM)
    ekf.x = x0.copy()
    ekf.P = P0.copy()
    ekf.R = R.copy()
    ekf.F = _I.copy()
    ekf.Q = np.zeros((STATE_DIM, STATE_DIM))
    return ekf


def H_jacobian(x: Array) -> Array:
    """H = I: the measurement is the state itself."""
    return _I


def h(x: Array) -> Array:
    return x


def ekf_needle_estimate(Z: Array, evidence: Array, cfg: EkfConfig = EkfConfig()) -> EkfEstimate:
    """Filter (M, 13) measurements of a stationary needle into one estimate.

    Raises ``ValueError`` when there are no measurements or they are not finite.
    """
    Z = np.asarray(Z, dtype=float)
    if Z.ndim != 2 or Z.shape[1] != STATE_DIM or len(Z) == 0:
        raise ValueError(f"EKF needs (M >= 1, 13) measurements, got {Z.shape}")
    if not np.all(np.isfinite(Z)):
        raise ValueError("EKF measurements contain NaN or infinite values")
    Z, ev = align_measurements(Z, evidence)
    n0 = min(cfg.n_init, len(Z))
    x0, P0, R_, n_used = initial_state(Z[:n0], cfg)
    ekf = new_filter(x0, P0, R_)
    updates = gated = 0
    for z in Z[n0:]:
        if updates == cfg.n_update:
            break
        if not within_gate(z, x0, R_, cfg.gate_sigma):
            gated += 1
            continue
        ekf.predict()
        ekf.update(z, H_jacobian, h)
        updates += 1
    x = renormalise(np.asarray(ekf.x, dtype=float).reshape(STATE_DIM))
    P = np.asarray(ekf.P, dtype=float)
    agreement = float(np.clip(ev.mean(), -1.0, 1.0))
    return EkfEstimate(x, 0.5 * (P + P.T), n_used, updates, gated, agreement)

