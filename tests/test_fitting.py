"""RANSAC plane and line fits on synthetic point sets with known answers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.fitting import (
    LineFit,
    PlaneFit,
    fit_line_lstsq,
    fit_line_ransac,
    fit_plane_lstsq,
    fit_plane_ransac,
    point_plane_distance,
    project_to_plane,
)
from core.geometry import normalize


def _plane_points(rng, normal, point, n, noise, extent=0.05):
    normal = normalize(normal)
    a = normalize(np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0]))
    b = np.cross(normal, a)
    uv = rng.uniform(-extent, extent, size=(n, 2))
    P = point + uv[:, :1] * a + uv[:, 1:] * b
    return P + rng.normal(0.0, noise, size=(n, 1)) * normal


unit_vectors = st.tuples(
    st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)
).filter(lambda v: np.linalg.norm(v) > 0.2)


@settings(max_examples=30, deadline=None)
@given(normal=unit_vectors, seed=st.integers(0, 2**16), frac_out=st.floats(0.0, 0.45))
def test_plane_ransac_recovers_plane_despite_outliers(normal, seed, frac_out):
    rng = np.random.default_rng(seed)
    n_true = normalize(np.array(normal))
    p0 = np.array([0.01, -0.02, 0.3])
    n_in = 400
    P_in = _plane_points(rng, n_true, p0, n_in, noise=0.0002)
    n_out = int(frac_out * n_in / (1 - frac_out))
    P_out = p0 + rng.uniform(-0.05, 0.05, size=(n_out, 3))
    P = np.vstack([P_in, P_out])
    fit = fit_plane_ransac(P, threshold_m=0.001, iterations=200, rng=np.random.default_rng(seed))
    assert abs(abs(fit.normal @ n_true) - 1.0) < 1e-4
    assert abs(point_plane_distance(p0[None], fit)[0]) < 2e-4
    assert np.linalg.norm(fit.normal) == pytest.approx(1.0)
    # Nearly all true inliers found; outliers kept only if they happen to lie on the plane.
    assert np.isin(np.arange(n_in), fit.inliers).mean() > 0.97
    assert fit.rms < 0.0004


def test_plane_ransac_is_deterministic_by_seed():
    rng = np.random.default_rng(1)
    P = np.vstack([_plane_points(rng, [0, 0, 1], np.zeros(3), 300, 0.0005), rng.uniform(-0.05, 0.05, (100, 3))])
    a = fit_plane_ransac(P, 0.001, 100, np.random.default_rng(7))
    b = fit_plane_ransac(P, 0.001, 100, np.random.default_rng(7))
    assert np.array_equal(a.normal, b.normal) and np.array_equal(a.inliers, b.inliers)


def test_plane_fit_is_frozen():
    rng = np.random.default_rng(0)
    fit = fit_plane_ransac(_plane_points(rng, [0, 0, 1], np.zeros(3), 50, 0.0), 0.001, 20, rng)
    with pytest.raises(ValueError):
        fit.normal[0] = 5.0
    with pytest.raises(AttributeError):
        fit.rms = 1.0  # type: ignore[misc]


@pytest.mark.parametrize(
    "points, message",
    [
        (np.zeros((2, 3)), "at least 3"),
        (np.zeros((10, 3)), "degenerate"),
        (np.column_stack([np.linspace(0, 1, 10), np.zeros(10), np.zeros(10)]), "degenerate"),
        (np.full((10, 3), np.nan), "NaN"),
        (np.zeros((10, 2)), "shape"),
    ],
)
def test_plane_ransac_rejects_bad_input(points, message):
    with pytest.raises(ValueError, match=message):
        fit_plane_ransac(points, 0.001, 50, np.random.default_rng(0))


def test_plane_ransac_rejects_bad_threshold():
    P = _plane_points(np.random.default_rng(0), [0, 0, 1], np.zeros(3), 20, 0.0)
    with pytest.raises(ValueError, match="threshold"):
        fit_plane_ransac(P, 0.0, 50, np.random.default_rng(0))


def test_projection_lands_on_plane_and_facing_flips_normal():
    plane = PlaneFit(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]), np.arange(3), 0.0)
    P = np.array([[1.0, 2.0, 5.0], [0.0, 0.0, -1.0]])
    Q = project_to_plane(P, plane)
    assert np.allclose(Q, [[1.0, 2.0, 1.0], [0.0, 0.0, 1.0]])
    assert np.allclose(point_plane_distance(P, plane), [4.0, -2.0])
    down = plane.facing(np.zeros(3))
    assert np.allclose(down.normal, [0, 0, -1])
    assert plane.facing(np.array([0, 0, 9.0])) is plane


def test_lstsq_fits_exact_data():
    rng = np.random.default_rng(3)
    P = _plane_points(rng, [1, 2, 3], np.array([0.1, 0.0, 0.2]), 30, 0.0)
    c, n, rms = fit_plane_lstsq(P)
    assert abs(abs(n @ normalize(np.array([1.0, 2, 3]))) - 1) < 1e-9 and rms < 1e-12
    t = np.linspace(-1, 1, 20)
    L = np.array([1.0, 2.0, 3.0]) + np.outer(t, normalize(np.array([0.0, -1.0, 0.5])))
    c, v, rms = fit_line_lstsq(L)
    assert abs(abs(v @ normalize(np.array([0.0, -1.0, 0.5]))) - 1) < 1e-9 and rms < 1e-12
    assert v[np.argmax(np.abs(v))] > 0


@settings(max_examples=30, deadline=None)
@given(direction=unit_vectors, seed=st.integers(0, 2**16), dims=st.sampled_from([2, 3]))
def test_line_ransac_recovers_line_despite_outliers(direction, seed, dims):
    rng = np.random.default_rng(seed)
    u = np.array(direction)[:dims]
    if np.linalg.norm(u) < 0.2:
        u = np.eye(dims)[0]
    u = normalize(u)
    p0 = np.arange(dims) * 0.01
    t = rng.uniform(-0.03, 0.03, 300)
    P_in = p0 + np.outer(t, u) + rng.normal(0, 0.0001, (300, dims))
    P_out = p0 + rng.uniform(-0.03, 0.03, (120, dims))
    P = np.vstack([P_in, P_out])
    fit = fit_line_ransac(P, 0.0005, 200, np.random.default_rng(seed))
    assert isinstance(fit, LineFit)
    assert abs(abs(fit.direction @ u) - 1.0) < 1e-3
    assert fit.distance(p0[None])[0] < 2e-4
    assert np.isin(np.arange(300), fit.inliers).mean() > 0.95
    # Line coordinates round-trip through at().
    ts = fit.parameters(P_in[:5])
    assert np.allclose(fit.distance(fit.at(ts)), 0.0, atol=1e-12)


@pytest.mark.parametrize(
    "points, message",
    [(np.zeros((1, 3)), "at least 2"), (np.ones((5, 3)), "degenerate"), (np.zeros((5, 4)), "shape")],
)
def test_line_ransac_rejects_bad_input(points, message):
    with pytest.raises(ValueError, match=message):
        fit_line_ransac(points, 0.001, 50, np.random.default_rng(0))


def test_adaptive_ransac_stops_early_only_when_inliers_are_many():
    from core.fitting import _needed_hypotheses

    # (1 - w^m)^k < 1e-8: 3-point samples at 50 % inliers need ~138, at 90 % ~15.
    assert 130 < _needed_hypotheses(0.5, 3) < 145
    assert 10 < _needed_hypotheses(0.9, 3) < 20
    assert _needed_hypotheses(0.0, 3) == np.inf and _needed_hypotheses(1.0, 2) == 1.0
    # A plane holding only a quarter of the points is still found (no early stop there).
    rng = np.random.default_rng(5)
    n_true = normalize(np.array([0.2, -0.3, 1.0]))
    P = np.vstack([_plane_points(rng, n_true, np.zeros(3), 250, 0.0002), rng.uniform(-0.05, 0.05, (750, 3))])
    fit = fit_plane_ransac(P, 0.001, 2000, np.random.default_rng(0))
    assert abs(abs(fit.normal @ n_true) - 1.0) < 1e-4
    assert np.isin(np.arange(250), fit.inliers).mean() > 0.97
