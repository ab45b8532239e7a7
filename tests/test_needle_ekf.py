"""The EKF against hand-computed steps, the 3-sigma gate and the endpoint alignment."""

import numpy as np
import pytest

from core.needle.ekf import (
    EkfConfig,
    align_measurements,
    ekf_needle_estimate,
    flip,
    initial_state,
    within_gate,
)
from core.needle.pose import L, N, R, RADIUS


def _state(c=(0, 0, 0.3), r=0.01):
    c = np.asarray(c, float)
    return np.concatenate([c, c + [r, 0, 0], c + [-r, 0, 0], [0, 0, 1.0], [r]])


def test_one_update_matches_the_hand_computed_kalman_step():
    # Negligible floors, so the numbers are the textbook scalar steps per component.
    cfg = EkfConfig(n_init=2, n_update=1, gate_sigma=100.0,
                    min_std_position_m=1e-7, min_std_normal=1e-7, min_std_radius_m=1e-7)
    x = _state()
    a, b = x.copy(), x.copy()
    a[0], b[0] = 0.001, 0.003  # centre x: mean 0.002, sample var 2e-6
    a[RADIUS], b[RADIUS] = 0.010, 0.012  # radius: mean 0.011, sample var 2e-6
    z = x.copy()
    z[0], z[RADIUS] = 0.004, 0.011
    est = ekf_needle_estimate(np.stack([a, b, z]), np.ones(3), cfg)
    # x0 = 0.002, P0 = var / 2 = 1e-6, R = var = 2e-6 -> K = 1/3
    assert est.x[0] == pytest.approx(0.002 + (0.004 - 0.002) / 3)
    assert est.P[0, 0] == pytest.approx((1 - 1 / 3) * 1e-6)
    assert est.x[RADIUS] == pytest.approx(0.011)
    assert est.n_init_used == 2 and est.n_updates == 1 and est.n_gated_out == 0


def test_gate_is_three_standard_deviations_per_component():
    x0 = np.zeros(13)
    Rm = np.diag(np.full(13, 1e-6))  # sigma = 1 mm
    z = np.zeros(13)
    z[4] = 0.0029
    assert within_gate(z, x0, Rm, 3.0)
    z[4] = 0.0031
    assert not within_gate(z, x0, Rm, 3.0)


def test_measurements_outside_the_gate_are_skipped_and_the_next_ones_used():
    rng = np.random.default_rng(1)
    base = _state()
    Z = base + rng.normal(size=(12, 13)) * 1e-4
    Z[7, :3] += 0.02  # 2 cm off: gated out
    est = ekf_needle_estimate(Z, np.ones(12), EkfConfig())
    assert est.n_gated_out == 1 and est.n_updates == 3
    assert np.linalg.norm(est.x[:3] - base[:3]) < 2e-4


def test_all_updates_gated_out_leaves_the_initial_average():
    rng = np.random.default_rng(2)
    Z = _state() + rng.normal(size=(10, 13)) * 1e-4
    Z[7:, :3] += 0.05
    est = ekf_needle_estimate(Z, np.ones(10))
    x0, *_ = initial_state(Z[:7], EkfConfig())
    assert est.n_updates == 0 and est.n_gated_out == 3
    assert np.allclose(est.x, x0)


def test_a_swapped_measurement_is_aligned_before_averaging():
    x = _state()
    Z = np.stack([x, x, flip(x), x])
    ev = np.array([0.5, 0.5, -0.5, 0.5])  # the flipped one also had the thread cue reversed
    out, ev2 = align_measurements(Z, ev)
    assert np.allclose(out, x) and np.all(ev2 > 0)
    est = ekf_needle_estimate(Z, ev, EkfConfig(n_init=4, n_update=0))
    assert np.allclose(est.x[L], x[L]) and np.allclose(est.x[R], x[R])
    assert np.allclose(est.x[N], [0, 0, 1])


def test_thread_majority_picks_the_tip_end():
    x = _state()
    out, ev = align_measurements(np.stack([x, x, x]), np.array([-0.9, -0.8, 0.1]))
    assert np.allclose(out, flip(x)) and ev.sum() > 0


def test_an_outlier_among_the_first_measurements_does_not_move_the_start():
    rng = np.random.default_rng(3)
    Z = _state() + rng.normal(size=(7, 13)) * 1e-4
    Z[3, :9] += 0.01
    x0, P0, Rm, n = initial_state(Z, EkfConfig())
    assert n == 6 and np.linalg.norm(x0[:3] - _state()[:3]) < 2e-4
    assert np.all(np.diag(P0) > 0) and np.all(np.diag(Rm) >= np.diag(P0))


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError):
        ekf_needle_estimate(np.zeros((0, 13)), np.zeros(0))
    Z = np.tile(_state(), (3, 1))
    Z[1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        ekf_needle_estimate(Z, np.ones(3))
