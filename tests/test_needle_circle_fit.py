"""Circle fit on synthetic needle pointclouds with known answers (property tests)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.camera import Intrinsics
from core.geometry import angle_between, axis_angle_to_R
from core.needle.circle_fit import (
    CircleFit,
    arc_ends,
    fit_circle_2d,
    fit_needle_circle,
    label_tip_and_swage,
)
from core.needle.endpoints import CircleMeasurement, HeldEnd, held_end_evidence, with_held_end


def _needle_points(rng, R_needle, centre, radius, n=300, depth_sigma=0.0, lateral_sigma=0.0):
    t = np.linspace(0.0, np.pi, n)
    P = centre + (radius * np.column_stack([np.cos(t), np.sin(t), 0 * t])) @ R_needle.T
    rays = P / np.linalg.norm(P, axis=1, keepdims=True)
    P = P + rng.normal(size=P.shape) * lateral_sigma + rays * rng.normal(size=(n, 1)) * depth_sigma
    return P


poses = st.tuples(
    st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(0.0, 1.2),
    st.floats(0.008, 0.018), st.floats(0.25, 0.45), st.integers(0, 2**31 - 1),
)


@settings(max_examples=40, deadline=None)
@given(poses)
def test_exact_points_give_the_exact_circle(p):
    ax, ay, az, angle, radius, z, seed = p
    rng = np.random.default_rng(seed)
    axis = np.array([ax, ay, az]) if np.linalg.norm([ax, ay, az]) > 1e-3 else np.array([0, 0, 1.0])
    Rn = axis_angle_to_R(axis, angle)
    centre = np.array([0.01, -0.005, z])
    P = _needle_points(rng, Rn, centre, radius)
    for known in (None, radius):
        fit = fit_needle_circle(P, rng, radius_m=known)
        assert np.linalg.norm(fit.center - centre) < 1e-6
        assert abs(fit.radius_m - radius) < 1e-6
        assert min(angle_between(fit.normal, Rn[:, 2]), angle_between(-fit.normal, Rn[:, 2])) < 1e-5
        ends = {tuple(np.round(fit.end_a, 6)), tuple(np.round(fit.end_b, 6))}
        assert ends == {tuple(np.round(P[0], 6)), tuple(np.round(P[-1], 6))}


@settings(max_examples=25, deadline=None)
@given(poses)
def test_noisy_stereo_points_stay_submillimetre(p):
    ax, ay, az, angle, radius, z, seed = p
    rng = np.random.default_rng(seed)
    axis = np.array([ax, ay, az]) if np.linalg.norm([ax, ay, az]) > 1e-3 else np.array([0, 0, 1.0])
    Rn = axis_angle_to_R(axis, angle)
    centre = np.array([0.0, 0.0, z])
    P = _needle_points(rng, Rn, centre, radius, depth_sigma=3e-4, lateral_sigma=5e-5)
    outliers = centre + rng.normal(size=(15, 3)) * 0.01  # a few gross outliers
    fit = fit_needle_circle(np.vstack([P, outliers]), rng, radius_m=radius)
    assert np.linalg.norm(fit.center - centre) < 5e-4
    n_err = min(angle_between(fit.normal, Rn[:, 2]), angle_between(-fit.normal, Rn[:, 2]))
    assert np.degrees(n_err) < 3.0


@settings(max_examples=50, deadline=None)
@given(st.floats(0.0, 2 * np.pi), st.floats(0.5, 5.5), st.integers(0, 1000))
def test_arc_ends_are_the_extreme_angles(start, extent, seed):
    rng = np.random.default_rng(seed)
    t = start + rng.permutation(np.linspace(0.0, extent, 60))  # gaps inside << the one outside
    a, b = arc_ends(t)
    assert np.isclose(np.mod(a - start, 2 * np.pi), 0.0, atol=1e-9) or np.isclose(
        np.mod(a - start, 2 * np.pi), 2 * np.pi, atol=1e-9
    )
    assert np.isclose(b - a, extent, atol=1e-9)


def test_circle_2d_fits_a_semicircle_with_and_without_radius():
    t = np.linspace(0, np.pi, 100)
    xy = np.column_stack([3 + 2 * np.cos(t), -1 + 2 * np.sin(t)])
    c, r = fit_circle_2d(xy)
    assert np.allclose(c, [3, -1]) and np.isclose(r, 2)
    c, r = fit_circle_2d(xy + 0.3, radius=2.0)
    assert np.allclose(c, [3.3, -0.7]) and r == 2.0


def test_too_few_points_is_a_clear_error():
    import pytest

    with pytest.raises(ValueError, match="at least 10"):
        fit_needle_circle(np.zeros((3, 3)), np.random.default_rng(0))


def test_thread_near_one_end_marks_the_swage_and_signs_the_normal():
    K = Intrinsics(1600, 1600, 640, 480, 1280, 960)
    r = 0.01
    c = np.array([0.0, 0.0, 0.3])
    # Seen from +z (the camera looks along +z) the arc runs counter-clockwise from a to b.
    fit = CircleFit(c, np.array([0, 0, 1.0]), r, c + [r, 0, 0], c + [-r, 0, 0], 100, 100, 0.0)
    uv_a = K.project((c + [r, 0, 0])[None])[0]
    uv_b = K.project((c + [-r, 0, 0])[None])[0]
    thread = np.zeros((960, 1280), bool)
    for uv, other in ((uv_b, fit.end_b), (uv_a, fit.end_a)):
        thread[:] = False
        thread[int(uv[1]) - 2 : int(uv[1]) + 3, int(uv[0]) - 12 : int(uv[0]) + 12] = True
        m = label_tip_and_swage(fit, thread, K, radius_px=15)
        assert np.allclose(m.swage, other)
        assert m.swage_evidence == 1.0
        # the arc runs counter-clockwise about the normal from the tip to the swage
        assert np.cross(m.tip - c, np.array([0, r, 0])) @ m.normal > 0


@settings(max_examples=20, deadline=None)
@given(poses)
def test_stereo_skeleton_refinement_recovers_the_circle(p):
    from core.needle.circle_fit import plane_basis, skeleton_distances, stereo_skeleton_refine

    ax, ay, az, angle, radius, z, seed = p
    rng = np.random.default_rng(seed)
    axis = np.array([ax, ay, az]) if np.linalg.norm([ax, ay, az]) > 1e-3 else np.array([0, 0, 1.0])
    n = axis_angle_to_R(axis, angle) @ np.array([0.0, 0.0, -1.0])  # within 70 deg of facing
    c = np.array([0.003, -0.002, z])
    K = Intrinsics(1600.0, 1600.0, 639.5, 479.5, 1280, 960)
    e1, e2 = plane_basis(n)
    t = np.linspace(0.0, np.pi, 300)
    P = c + radius * (np.outer(np.cos(t), e1) + np.outer(np.sin(t), e2))
    uv_l = K.project(P) + rng.normal(size=(300, 2)) * 0.3  # skeleton pixels, 0.3 px noise
    uv_r = K.project(P - [0.06, 0, 0]) + rng.normal(size=(300, 2)) * 0.3
    c0 = c + rng.normal(size=3) * 0.001  # a pointcloud fit about a millimetre off
    n0 = n + rng.normal(size=3) * 0.05
    c1, n1 = stereo_skeleton_refine(c0, n0 / np.linalg.norm(n0), radius, uv_l, uv_r, K, 0.06)
    dl, angles = skeleton_distances(c1, n1, radius, uv_l, K)
    misfit = np.median(np.concatenate([dl, skeleton_distances(c1, n1, radius, uv_r, K, 0.06)[0]]))
    assert misfit < 0.6
    # The stereo rig resolves depth to z^2 / (f B) per pixel of disparity (1 mm at 0.31 m,
    # 2 mm at 0.44 m here) and the image plane to z / f per pixel: bound each by a fraction of
    # a pixel (observed over 300 draws: up to 0.36 px in depth, 0.06 mm laterally).
    f, B = K.fx, 0.06
    assert abs(c1[2] - c[2]) < 0.5 * z**2 / (f * B)
    assert np.linalg.norm(c1[:2] - c[:2]) < 1.0 * z / f
    # Facing the camera a tilt theta shrinks the image only by r_px theta^2 / 2, so the normal
    # is resolved to sqrt(2 delta / r_px) for delta a fraction of a pixel: a few degrees, more
    # for a small far needle (4.2 deg seen at r = 9.8 mm, z = 0.44 m: r_px = 36 px).
    r_px = f * radius / z
    bound_deg = max(4.0, np.degrees(np.sqrt(2 * 0.25 / r_px)))
    assert np.degrees(min(angle_between(n1, n), angle_between(-n1, n))) < bound_deg
    assert angles.shape == (300,)


def test_a_jaw_at_one_end_puts_that_end_one_half_circle_from_the_other():
    from core.needle.circle_fit import angle_on, circle_at, complete_arc

    K = Intrinsics(1600, 1600, 640, 480, 1280, 960)
    c, n, r = np.array([0.0, 0.0, 0.3]), np.array([0.0, 0.0, -1.0]), 0.01
    a, b = 0.3, 0.3 + 2.6  # visible arc 2.6 rad: 0.54 rad of a half circle hidden
    fit = CircleFit(c, n, r, circle_at(c, n, r, a), circle_at(c, n, r, b), 100, 100, 0.0)
    jaw = np.zeros((960, 1280), bool)
    uv_b = K.project(fit.end_b[None])[0]
    jaw[int(uv_b[1]) - 3 : int(uv_b[1]) + 4, int(uv_b[0]) - 3 : int(uv_b[0]) + 4] = True
    done = complete_arc(fit, np.pi, jaw, K, radius_px=8)
    assert np.allclose(done.end_a, fit.end_a)
    assert np.isclose(np.mod(angle_on(c, n, done.end_b) - a, 2 * np.pi), np.pi)
    # no jaw at either end: nothing to complete; a full half circle is centred
    assert complete_arc(fit, np.pi, np.zeros_like(jaw), K, 8) == fit
    full = CircleFit(c, n, r, circle_at(c, n, r, 0.0), circle_at(c, n, r, np.pi + 0.1), 100, 100, 0.0)
    centred = complete_arc(full, np.pi, jaw, K, 8)
    assert np.isclose(angle_on(c, n, centred.end_a), 0.05)


def _tilted_needle(phi: float, tilt: float, radius: float, c: np.ndarray, rng, baseline=0.05, n_px=300,
                   arc=(0.0, np.pi), noise_px=0.3):
    """Skeleton pixels of an arc (a half circle by default, ``noise_px`` noise) of a needle
    tilted ``tilt`` from the line of sight: (K, normal, left (N, 2), right (N, 2))."""
    from core.needle.circle_fit import plane_basis

    d = c / np.linalg.norm(c)
    a, b = plane_basis(-d)
    n = np.cos(tilt) * -d + np.sin(tilt) * (np.cos(phi) * a + np.sin(phi) * b)
    K = Intrinsics(1600.0, 1600.0, 639.5, 479.5, 1280, 960)
    e1, e2 = plane_basis(n)
    t = np.linspace(*arc, n_px)
    P = c + radius * (np.outer(np.cos(t), e1) + np.outer(np.sin(t), e2))
    uv_l = K.project(P) + rng.normal(size=(n_px, 2)) * noise_px
    uv_r = K.project(P - [baseline, 0, 0]) + rng.normal(size=(n_px, 2)) * noise_px
    return K, n, uv_l, uv_r


def _mirrored(n: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The normal mirrored about the line of sight to c: the ellipse's other circle."""
    d = c / np.linalg.norm(c)
    return 2.0 * (n @ d) * d - n


@settings(max_examples=10, deadline=None)
@given(st.floats(0.0, 2 * np.pi), st.floats(np.radians(25.0), np.radians(50.0)),
       st.floats(0.008, 0.018), st.integers(0, 2**31 - 1))
def test_a_start_with_the_mirrored_normal_is_recovered_by_the_other_starts(phi, tilt, radius, seed):
    """Started with the normal mirrored about the line of sight (the ellipse's other circle),
    the refinement alone keeps it; the best of ``refinement_starts`` finds the needle."""
    from core.needle.circle_fit import refinement_starts, skeleton_distances, stereo_skeleton_refine

    c = np.array([0.004, -0.003, 0.33])
    K, n, uv_l, uv_r = _tilted_needle(phi, tilt, radius, c, np.random.default_rng(seed))
    n_mirror = _mirrored(n, c)
    starts = refinement_starts(c, n_mirror, radius)
    assert all(abs(np.linalg.norm(m) - 1.0) < 1e-9 for _, m in starts)

    def misfit(c1, n1):
        return np.median(np.concatenate([skeleton_distances(c1, n1, radius, uv_l, K)[0],
                                         skeleton_distances(c1, n1, radius, uv_r, K, 0.05)[0]]))

    fits = [stereo_skeleton_refine(c0, n0, radius, uv_l, uv_r, K, 0.05) for c0, n0 in [(c, n_mirror), *starts]]
    assert np.degrees(angle_between(fits[0][1], n)) > 20.0  # alone: the wrong circle
    best = min(fits, key=lambda f: misfit(*f))
    assert np.degrees(angle_between(best[1], n)) < 4.0
    assert misfit(*best) < misfit(*fits[0])


def _axis_error_deg(a, b):
    return float(np.degrees(min(angle_between(a, b), angle_between(-a, b))))


@settings(max_examples=20, deadline=None)
@given(st.floats(0.0, 2 * np.pi), st.floats(np.radians(10.0), np.radians(65.0)),
       st.floats(0.008, 0.018), st.floats(0.25, 0.45), st.integers(0, 2**31 - 1))
def test_the_ellipse_starts_hold_a_circle_near_the_needle(phi, tilt, radius, z, seed):
    """Read off the images alone, one start lies within the refinement's reach of the needle."""
    from core.needle.circle_fit import ellipse_starts

    c = np.array([0.004, -0.003, z])
    K, n, uv_l, uv_r = _tilted_needle(phi, tilt, radius, c, np.random.default_rng(seed))
    starts = ellipse_starts(uv_l, uv_r, K, 0.05, radius)
    assert len(starts) == 4 and all(abs(np.linalg.norm(m) - 1) < 1e-9 for _, m in starts)
    # A half arc's ellipse is fitted loosely: a start, not an answer (over 200 random draws
    # the best start was at most 3.3 deg and 0.32 radii off).
    assert any(_axis_error_deg(m, n) < 10.0 and np.linalg.norm(s - c) < 0.5 * radius for s, m in starts)


def test_the_ellipse_starts_need_enough_pixels():
    from core.needle.circle_fit import ellipse_starts

    K = Intrinsics(1600.0, 1600.0, 639.5, 479.5, 1280, 960)
    assert ellipse_starts(np.zeros((3, 2)), np.zeros((3, 2)), K, 0.05, 0.01) == []


@settings(max_examples=10, deadline=None)
@given(st.floats(0.0, 2 * np.pi), st.floats(np.radians(15.0), np.radians(60.0)),
       st.floats(0.008, 0.018), st.integers(0, 2**31 - 1))
def test_a_wrong_pointcloud_circle_and_a_stray_blob_do_not_mislead_the_refinement(phi, tilt, radius, seed):
    """The pointcloud's circle 40 mm off (bad disparities) and a blob of false needle pixels
    (another jaw's glint) beside the arc: the ellipse starts find the needle, the blob is
    trimmed and the angles cover the arc only."""
    from core.needle.circle_fit import refine_on_skeletons

    rng = np.random.default_rng(seed)
    c = np.array([0.004, -0.003, 0.33])
    K, n, uv_l, uv_r = _tilted_needle(phi, tilt, radius, c, rng)
    blob = K.project(c[None])[0] + [2.5 * radius * K.fx / c[2], 0] + rng.normal(size=(40, 2)) * 2
    wrong_c, wrong_n = c + [0.04, 0.0, 0.0], np.array([1.0, 0.0, 0.0])
    fit = refine_on_skeletons(wrong_c, wrong_n, radius, np.vstack([uv_l, blob]), uv_r, K, 0.05)
    assert fit.misfit_px < 0.8
    assert _axis_error_deg(fit.normal, n) < 4.0
    assert np.linalg.norm(fit.center - c) < 0.001
    assert len(fit.angles) == len(uv_l)  # the blob's pixels are not on the circle
    assert 0.85 < fit.inlier_share < 0.95


def test_within_arc_keeps_the_needle_arc_and_drops_pixels_beyond_it():
    from core.needle.circle_fit import within_arc

    rng = np.random.default_rng(3)
    for start in (0.2, 5.5):  # also across the 2 pi wrap
        arc = start + np.linspace(0.0, np.pi, 200)
        stray = start + np.pi + 0.9 + rng.normal(size=15) * 0.02  # thread taken for wire
        kept = within_arc(rng.permutation(np.concatenate([arc, stray])), np.pi + 0.15)
        assert len(kept) == 200
        assert np.isclose(np.ptp(kept), np.pi)
    assert len(within_arc(np.array([]), np.pi)) == 0


def test_a_hidden_thread_start_is_read_from_farther_and_counts_half():
    K = Intrinsics(1600, 1600, 640, 480, 1280, 960)
    r, c = 0.01, np.array([0.0, 0.0, 0.3])
    fit = CircleFit(c, np.array([0, 0, 1.0]), r, c + [r, 0, 0], c + [-r, 0, 0], 100, 100, 0.0)
    uv_b = K.project(fit.end_b[None])[0]
    thread = np.zeros((960, 1280), bool)
    thread[int(uv_b[1]) + 20 : int(uv_b[1]) + 23, int(uv_b[0]) - 5 : int(uv_b[0]) + 5] = True  # 20 px off
    near = label_tip_and_swage(fit, thread, K, radius_px=15)
    assert near.swage_evidence == 0.0  # no thread within 15 px of either end: a guess
    far = label_tip_and_swage(fit, thread, K, radius_px=15, far_radius_px=53)
    assert np.allclose(far.swage, fit.end_b)
    assert 0.0 < far.swage_evidence <= 0.5


def test_arc_coverage_counts_the_occupied_share_of_the_arc():
    from core.needle.circle_fit import arc_coverage

    assert arc_coverage(np.linspace(0.0, np.pi, 500, endpoint=False), np.pi) == 1.0
    half = np.concatenate([np.linspace(0.0, 0.5, 50), np.linspace(2.0, 2.5, 50)])  # jaw between
    assert abs(arc_coverage(half, np.pi) - 1.0 / 3.0) < 0.1
    assert arc_coverage(np.array([]), np.pi) == 0.0


@settings(max_examples=10, deadline=None)
@given(st.floats(0.0, 2 * np.pi), st.floats(np.radians(30.0), np.radians(55.0)), st.integers(0, 2**31 - 1))
def test_a_short_arc_started_on_its_mirror_circle_is_refined_from_every_start(phi, tilt, seed):
    """Seen over a third of its arc, a needle started on the mirrored circle is found."""
    from core.needle.circle_fit import refine_on_skeletons

    radius, c = 0.012, np.array([0.004, -0.003, 0.33])
    K, n, uv_l, uv_r = _tilted_needle(phi, tilt, radius, c, np.random.default_rng(seed), n_px=120,
                                      arc=(0.3, 0.3 + np.pi / 3), noise_px=0.2)
    fit = refine_on_skeletons(c, _mirrored(n, c), radius, uv_l, uv_r, K, 0.05, arc_rad=np.pi)
    assert _axis_error_deg(fit.normal, n) < 5.0


def test_jaws_at_both_ends_centre_the_arc_and_a_hidden_end_marks_the_swage():
    from core.needle.circle_fit import angle_on, circle_at, complete_arc

    K = Intrinsics(1600, 1600, 640, 480, 1280, 960)
    c, n, r = np.array([0.0, 0.0, 0.3]), np.array([0.0, 0.0, -1.0]), 0.01
    a, b = 0.3, 0.3 + 2.6  # 0.54 rad of the half circle hidden
    fit = CircleFit(c, n, r, circle_at(c, n, r, a), circle_at(c, n, r, b), 100, 100, 0.0)
    jaws = np.zeros((960, 1280), bool)
    for t in (a - 0.15, b + 0.15):  # the wire would go on under a jaw at each end
        uv = K.project(circle_at(c, n, r, t)[None])[0].astype(int)
        jaws[uv[1] - 4 : uv[1] + 5, uv[0] - 4 : uv[0] + 5] = True
    done = complete_arc(fit, np.pi, jaws, K, radius_px=8)
    assert np.isclose(np.mod(angle_on(c, n, done.end_a), 2 * np.pi), a - (np.pi - 2.6) / 2)
    assert np.isclose(np.mod(angle_on(c, n, done.end_b) - angle_on(c, n, done.end_a), 2 * np.pi), np.pi)
    assert done.hidden_a and done.hidden_b
    # the robot's own grasp holds the needle near end b: one jaw, so end a is where it is seen
    held = complete_arc(fit, np.pi, jaws, K, radius_px=8, held_point=circle_at(c, n, r, b + 0.2))
    assert held.hidden_b and not held.hidden_a
    assert np.allclose(held.end_a, fit.end_a)
    assert np.isclose(np.mod(angle_on(c, n, held.end_b) - angle_on(c, n, held.end_a), 2 * np.pi), np.pi)
    held = complete_arc(fit, np.pi, jaws, K, radius_px=8, held_point=circle_at(c, n, r, a - 0.2))
    assert held.hidden_a and not held.hidden_b and np.allclose(held.end_b, fit.end_b)
    # one jaw, at end b; no thread near either end: the hidden end is taken for the swage
    uv_b = K.project(circle_at(c, n, r, b + 0.15)[None])[0].astype(int)
    one = np.zeros_like(jaws)
    one[uv_b[1] - 4 : uv_b[1] + 5, uv_b[0] - 4 : uv_b[0] + 5] = True
    done = complete_arc(fit, np.pi, one, K, radius_px=8)
    assert done.hidden_b and not done.hidden_a
    m = label_tip_and_swage(done, np.zeros_like(jaws), K, radius_px=15, far_radius_px=50)
    assert np.allclose(m.swage, done.end_b) and 0 < m.swage_evidence < 0.5


def test_a_thread_passing_by_an_end_is_no_evidence_and_a_touching_jaw_is_weak_evidence():
    from core.needle.circle_fit import thread_passes_by

    K = Intrinsics(1600, 1600, 640, 480, 1280, 960)
    r, c = 0.01, np.array([0.0, 0.0, 0.3])
    fit = CircleFit(c, np.array([0, 0, 1.0]), r, c + [r, 0, 0], c + [-r, 0, 0], 100, 100, 0.0)
    uv_a, uv_b = K.project(np.stack([fit.end_a, fit.end_b])).astype(int)
    thread = np.zeros((960, 1280), bool)
    thread[uv_a[1] - 40 : uv_a[1] + 40, uv_a[0] - 1 : uv_a[0] + 2] = True  # across end a
    assert thread_passes_by(thread, uv_a, 15)
    starts = np.zeros_like(thread)
    starts[uv_b[1] : uv_b[1] + 40, uv_b[0] - 1 : uv_b[0] + 2] = True  # from end b outwards
    assert not thread_passes_by(starts, uv_b, 15)
    # passing over end a only: no thread evidence; an instrument touching end b decides
    jaw = np.zeros_like(thread)
    jaw[uv_b[1] - 6 : uv_b[1] + 7, uv_b[0] - 6 : uv_b[0] + 7] = True
    m = label_tip_and_swage(fit, thread, K, radius_px=15, gripper_mask=jaw)
    assert np.allclose(m.swage, fit.end_b) and np.isclose(m.swage_evidence, 0.3)
    m = label_tip_and_swage(fit, thread | starts, K, radius_px=15, gripper_mask=jaw)
    assert np.allclose(m.swage, fit.end_b) and m.swage_evidence == 1.0


def test_the_thread_is_read_where_the_visible_arc_ended_and_a_jaw_two_steps_on_hides_an_end():
    """Held at its swage, the wire runs on between the jaw's fingers before the jaw shows:
    the jaw is found two steps past the visible end, that end is put back, and the thread
    coming out there still marks it."""
    from core.needle.circle_fit import angle_on, circle_at, complete_arc

    K = Intrinsics(1600, 1600, 640, 480, 1280, 960)
    c, n, r = np.array([0.0, 0.0, 0.3]), np.array([0.0, 0.0, -1.0]), 0.01
    a, b = 0.3, 0.3 + 2.6
    fit = CircleFit(c, n, r, circle_at(c, n, r, a), circle_at(c, n, r, b), 100, 100, 0.0)
    jaw = np.zeros((960, 1280), bool)
    uv = K.project(circle_at(c, n, r, b + 0.3)[None])[0].astype(int)  # 3 mm on, not 1.5
    jaw[uv[1] - 4 : uv[1] + 5, uv[0] - 4 : uv[0] + 5] = True
    done = complete_arc(fit, np.pi, jaw, K, radius_px=8)
    assert done.hidden_b and np.isclose(np.mod(angle_on(c, n, done.end_b) - a, 2 * np.pi), np.pi)
    thread = np.zeros_like(jaw)
    uv_b = K.project(fit.end_b[None])[0].astype(int)
    thread[uv_b[1] : uv_b[1] + 40, uv_b[0] - 1 : uv_b[0] + 2] = True  # out from the visible end
    m = label_tip_and_swage(done, thread, K, radius_px=15, seen_ends=(fit.end_a, fit.end_b))
    assert np.allclose(m.swage, done.end_b) and m.swage_evidence == 1.0
    far = label_tip_and_swage(done, thread, K, radius_px=15)  # read at the put-back end
    assert far.swage_evidence < 1.0


def test_the_end_a_grasp_holds_is_evidence_in_the_thread_cues_form():
    c, r = np.array([0.0, 0.0, 0.3]), 0.01
    a, b = c + [r, 0, 0], c + [-r, 0, 0]
    m = CircleMeasurement(c, np.array([0, 0, 1.0]), r, tip=a, swage=b, swage_evidence=0.1,
                          n_points=100, n_inliers=100, rms_m=0.0)
    near_b = b + [0.0, 0.002, 0.0]  # a jaw 2 mm from b
    # the jaw holds the swage at b: the labels agree, the evidence grows (d_far - d_near) / sum
    agree = with_held_end(m, HeldEnd(near_b, "swage"))
    d_near, d_far = 0.002, float(np.linalg.norm(a - near_b))
    assert np.allclose(agree.swage, b) and agree.swage_evidence == pytest.approx(0.1 + (d_far - d_near) / (d_far + d_near))
    # the jaw holds the tip at b: the labels were the wrong way round; swapped, normal reversed
    swapped = with_held_end(m, HeldEnd(near_b, "tip"))
    assert np.allclose(swapped.tip, b) and np.allclose(swapped.swage, a)
    assert np.allclose(swapped.normal, -m.normal) and swapped.swage_evidence > 0.6
    # a jaw midway between the ends is no evidence: the thread's labels and evidence stay
    mid = with_held_end(m, HeldEnd(c + [0, r, 0], "tip"))
    assert np.allclose(mid.tip, a) and mid.swage_evidence == pytest.approx(0.1)
    assert held_end_evidence(m, HeldEnd(near_b, "swage")) == pytest.approx(-held_end_evidence(m, HeldEnd(near_b, "tip")))
