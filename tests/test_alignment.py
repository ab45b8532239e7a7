"""3D suture alignment: each step on synthetic clouds with known answers, the plan value,
bad input, and one end-to-end render -> plan check against the simulator's truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.alignment import (
    AT,
    BEYOND,
    NEARER,
    AlignmentConfig,
    AlignmentError,
    SuturePlanner,
    align,
    check_stereo_pair,
    fit_centreline,
    fit_surface_plane,
    plan_from_disparity,
    suture_positions,
    wound_height,
    wound_width,
)
from core.camera import Intrinsics, StereoRig
from core.suture_plan import SuturePlan
from core.geometry import axis_angle_to_R, look_at_R, make_T, transform_points
from core.segmentation import GeometricWoundSegmenter
from core.sim.scene import Wound
from core.sim.truth import ground_truth_plan
from core.suture_rule import suture_offsets

CFG = AlignmentConfig()


def _T_left_world(distance=0.35, tilt_deg=30.0, yaw_deg=0.0):
    """A camera like the simulator's: looking down and along +y at the wound centre."""
    t = np.radians(tilt_deg)
    forward = np.array([0.0, np.sin(t), -np.cos(t)])
    R = look_at_R(forward, np.array([1.0, 0.0, 0.0]))
    T_world_left = make_T(R, -distance * forward)
    T_yaw = make_T(axis_angle_to_R(np.array([0.0, 0.0, 1.0]), np.radians(yaw_deg)), np.zeros(3))
    return np.linalg.inv(T_yaw @ T_world_left)


def _wound_clouds(wound: Wound, T_left_world, rng, noise=0.0001, step=0.0003, outliers=0):
    """Surface (top face), phantom (pad around the ridge) and centre (cut) clouds, left frame."""
    W, H, L = wound.width_m, wound.height_m, wound.length_m
    # Uniformly scattered samples, like pixels' footprints on the surfaces.
    k = int(W * L / step**2)
    top = np.column_stack([rng.uniform(-W / 2, W / 2, k), rng.uniform(-L / 2, L / 2, k), np.full(k, H)])
    centre = top[np.abs(top[:, 0]) <= wound.slit_width_m / 2]
    k = int(0.06 * 0.1 / (4 * step) ** 2)
    pad = np.column_stack([rng.uniform(-0.03, 0.03, k), rng.uniform(-0.05, 0.05, k), np.zeros(k)])
    pad = pad[(np.abs(pad[:, 0]) > W / 2 + 0.002) | (np.abs(pad[:, 1]) > L / 2 + 0.002)]
    clouds = []
    for P in (top, pad, centre):
        P = P + rng.normal(0.0, noise, P.shape)
        clouds.append(transform_points(T_left_world, P))
    if outliers:
        # Stray points: a few mm off the surface, anywhere over the ridge.
        stray = np.column_stack([rng.uniform(-W, W, outliers), rng.uniform(-L / 2, L / 2, outliers),
                                 H + rng.uniform(-0.004, 0.004, outliers)])
        clouds[0] = np.vstack([clouds[0], transform_points(T_left_world, stray)])
    return clouds


def _plan_error(plan, truth):
    return max(np.abs(plan.insertion - truth.insertion).max(), np.abs(plan.extraction - truth.extraction).max())


def test_planes_and_height_from_synthetic_clouds():
    T = _T_left_world()
    wound = Wound(0.07, 0.009, 0.01)
    rng = np.random.default_rng(0)
    top_pts, pad_pts, _ = _wound_clouds(wound, T, rng)
    top = fit_surface_plane(top_pts, CFG.top_threshold_m, CFG, rng, "wound surface")
    pad = fit_surface_plane(pad_pts, CFG.pad_threshold_m, CFG, rng, "phantom pad")
    up = T[:3, :3] @ np.array([0.0, 0.0, 1.0])
    # Normals face the camera (the left frame's origin) and equal the world's up.
    assert top.normal @ up > 0.99999 and pad.normal @ up > 0.99999
    assert wound_height(top, pad) == pytest.approx(0.01, abs=5e-5)


def test_centreline_and_positions_from_synthetic_clouds():
    T = _T_left_world()
    wound = Wound(0.07, 0.009, 0.01)
    rng = np.random.default_rng(1)
    top_pts, _, centre_pts = _wound_clouds(wound, T, rng)
    top = fit_surface_plane(top_pts, CFG.top_threshold_m, CFG, rng, "wound surface")
    line = fit_centreline(centre_pts, top, CFG, rng)
    truth_line = transform_points(T, wound.centreline_world)
    # Oriented from the near end (world -y, towards the camera) to the far end.
    assert np.linalg.norm(line.start - truth_line[0]) < 5e-4
    assert np.linalg.norm(line.end - truth_line[1]) < 5e-4
    positions, s = suture_positions(line, 6, CFG)
    assert s == pytest.approx(0.07 / 6, abs=1e-4)
    t = (positions - line.start) @ line.direction
    assert np.allclose(t, suture_offsets(line.length, 6))


@settings(max_examples=15, deadline=None)
@given(
    W=st.floats(0.006, 0.012), H=st.floats(0.006, 0.014), n=st.integers(3, 10),
    yaw=st.floats(-15, 15), tilt=st.floats(10, 45), seed=st.integers(0, 1000),
)
def test_align_matches_the_paper_rule(W, H, n, yaw, tilt, seed):
    """The whole geometric chain on clean synthetic clouds reproduces the ground-truth plan."""
    T = _T_left_world(tilt_deg=tilt, yaw_deg=yaw)
    wound = Wound(0.07, W, H)
    rng = np.random.default_rng(seed)
    surface, phantom, centre = _wound_clouds(wound, T, rng, outliers=40)
    plan = align(surface, phantom, centre, n, rng)
    truth = ground_truth_plan(wound, n, T)
    assert plan.width_m == pytest.approx(W, abs=3e-4)
    assert plan.height_m == pytest.approx(H, abs=1e-4)
    assert _plan_error(plan, truth) < 5e-4
    # Insertion on the image-left (-x camera) wall, extraction on the right.
    assert np.all(plan.insertion[:, 0] < plan.extraction[:, 0])
    assert plan.spacing_m == pytest.approx(truth.spacing, abs=1e-4)
    assert plan.thread_length_m == pytest.approx(truth.thread_length, abs=8e-4)
    assert np.allclose(plan.cinch_m, [n * plan.thread_length_m - i * plan.thread_length_m for i in range(n)])


def test_width_is_robust_to_stray_points_and_uses_right_view_edge():
    T = _T_left_world()
    wound = Wound(0.07, 0.009, 0.01)
    rng = np.random.default_rng(2)
    surface, _, centre = _wound_clouds(wound, T, rng)
    top = fit_surface_plane(surface, CFG.top_threshold_m, CFG, rng, "wound surface")
    line = fit_centreline(centre, top, CFG, rng)
    # 1 % stray points 3 mm beyond the left edge, on the top plane: max-min would say 12 mm.
    k = len(surface) // 100
    stray = np.column_stack([np.full(k, -0.0075), rng.uniform(-0.03, 0.03, k), np.full(k, 0.01)])
    noisy = np.vstack([surface, transform_points(T, stray)])
    _, W, _ = wound_width(noisy, top, line, CFG)
    assert W == pytest.approx(0.009, abs=2e-4)
    # Left view widened on its image-left edge by 0.6 mm; the right view's points fix it.
    X = np.linalg.inv(T)
    P = transform_points(X, surface)
    fat = transform_points(T, P[P[:, 0] < -0.0039] - np.array([0.0006, 0.0, 0.0]))
    widened = np.vstack([surface, fat])
    _, W_fat, _ = wound_width(widened, top, line, CFG)
    _, W_fixed, _ = wound_width(widened, top, line, CFG, right_view_points=surface)
    assert W_fat > 0.0093
    assert W_fixed == pytest.approx(0.009, abs=2e-4)


def test_centreline_follows_the_wound_under_an_occluder_and_refuses_a_hidden_end():
    T = _T_left_world()
    wound = Wound(0.07, 0.009, 0.01)
    rng = np.random.default_rng(3)
    surface, _, centre = _wound_clouds(wound, T, rng)
    top = fit_surface_plane(surface, CFG.top_threshold_m, CFG, rng, "wound surface")
    world_y = lambda P: transform_points(np.linalg.inv(T), P)[:, 1]  # noqa: E731
    gap = lambda P: (world_y(P) > 0.005) & (world_y(P) < 0.012)  # noqa: E731
    cut = centre[~gap(centre)]

    def hidden_in_gap(P):  # the camera sees past the line, except behind the "needle" in the gap
        out = np.full(len(P), BEYOND, np.int8)
        out[gap(P)] = NEARER
        return out

    line = fit_centreline(cut, top, CFG, rng, hidden_in_gap)
    assert line.length == pytest.approx(0.07, abs=6e-4)
    # Without a visibility test the gap splits the line: the longer piece is taken.
    assert fit_centreline(cut, top, CFG, rng).length < 0.05

    def far_end_hidden(P):  # something nearer hides the line beyond y = 0.03
        out = np.full(len(P), BEYOND, np.int8)
        out[world_y(P) > 0.03] = NEARER
        return out

    short = centre[world_y(centre) <= 0.03]
    with pytest.raises(AlignmentError, match="far end of the wound is not visible"):
        fit_centreline(short, top, CFG, rng, far_end_hidden)

    def wound_goes_on(P):  # the camera sees a surface on the line beyond y = 0.03: more wound
        out = np.full(len(P), BEYOND, np.int8)
        out[world_y(P) > 0.03] = AT
        return out

    with pytest.raises(AlignmentError, match="continue past its far end"):
        fit_centreline(short, top, CFG, rng, wound_goes_on)


def test_bad_clouds_give_clear_errors():
    T = _T_left_world()
    wound = Wound(0.07, 0.009, 0.01)
    rng = np.random.default_rng(4)
    surface, phantom, centre = _wound_clouds(wound, T, rng)
    with pytest.raises(AlignmentError, match="too few wound-centre points"):
        align(surface, phantom, centre[:10], 6, rng)
    with pytest.raises(AlignmentError, match="too few phantom pad points"):
        align(surface, np.full((500, 3), np.nan), centre, 6, rng)
    with pytest.raises(AlignmentError, match="wound too short for 30 sutures"):
        align(surface, phantom, centre, 30, rng)
    tilted = transform_points(make_T(axis_angle_to_R(np.array([1.0, 0, 0]), 0.5), np.zeros(3)), phantom)
    with pytest.raises(AlignmentError, match="planes differ"):
        align(surface, tilted, centre, 6, rng)


def _plan(rng=None):
    T = _T_left_world()
    rng = rng or np.random.default_rng(5)
    return align(*_wound_clouds(Wound(0.07, 0.009, 0.01), T, rng), 6, rng)


def test_plan_json_round_trip_and_stable_hash():
    plan = _plan()
    text = plan.to_json()
    back = SuturePlan.from_json(text)
    assert back.plan_hash == plan.plan_hash
    assert np.array_equal(back.insertion, plan.insertion)
    assert back.diagnostics == plan.diagnostics and back.top_plane == plan.top_plane
    assert _plan(np.random.default_rng(5)).plan_hash == plan.plan_hash  # deterministic by seed
    moved = dataclasses.replace(plan, width_m=plan.width_m + 1e-6)
    assert moved.plan_hash != plan.plan_hash
    with pytest.raises(ValueError, match="not valid JSON"):
        SuturePlan.from_json("{")
    with pytest.raises(ValueError, match="missing"):
        SuturePlan.from_json('{"version": 1}')
    with pytest.raises(ValueError):
        plan.insertion[0, 0] = 1.0  # frozen arrays


def test_plan_refuses_nan():
    plan = _plan()
    bad = plan.insertion.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        dataclasses.replace(plan, insertion=bad)


def _rig(w=320, h=240):
    return StereoRig(Intrinsics(400.0, 400.0, w / 2, h / 2, w, h), 0.06)


def test_bad_images_give_clear_errors():
    rig = _rig()
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    with pytest.raises(AlignmentError, match="differ in size"):
        check_stereo_pair(img, img[:, :300], rig)
    with pytest.raises(AlignmentError, match="calibrated for"):
        check_stereo_pair(img[:200], img[:200], rig)
    with pytest.raises(AlignmentError, match="black or uniform"):
        check_stereo_pair(np.zeros_like(img), img, rig)
    with pytest.raises(AlignmentError, match="no usable depth"):
        plan_from_disparity(img, np.full((240, 320), np.nan, np.float32), rig, GeometricWoundSegmenter(), 6, rng)


# --- end to end on the simulator ---------------------------------------------------------


def _render(scenario, clear=True):
    from core.sim.render import render_stereo
    from core.sim.world import make_scene, rig_from_camera

    rng = np.random.default_rng(scenario.seed)
    rig = rig_from_camera(scenario.camera)
    scene = make_scene(scenario, rng)
    if clear:
        scene = dataclasses.replace(scene, needle=None, thread=None, grippers=())
    return rig, scene, render_stereo(rig, scene, rng, scenario.wound.sutures)


def _planner(scenario, rig):
    d = scenario.camera.distance_m
    return SuturePlanner.default(rig, 0.7 * d, 1.4 * d)


def test_render_to_plan_matches_ground_truth():
    from core.scenario import Scenario

    sc = Scenario()
    rig, _, pair = _render(sc)
    plan = _planner(sc, rig).plan(pair.left, pair.right, rig, 6, np.random.default_rng(0))
    truth = pair.truth.plan
    err = np.linalg.norm(np.vstack([plan.insertion - truth.insertion, plan.extraction - truth.extraction]), axis=1)
    assert np.median(err) < 0.00075 and err.max() < 0.0015
    assert plan.width_m == pytest.approx(0.009, abs=5e-4)
    assert plan.height_m == pytest.approx(0.010, abs=5e-4)
    assert plan.diagnostics.top_inliers > 1000


def test_render_without_wound_in_view_and_too_short_wound():
    from core.scenario import scenario_from_dict

    sc = scenario_from_dict(None)
    rig, scene, pair = _render(sc)
    # Look 190 mm to the side: the wound is out of the image, only an edge of the pad in it.
    T = rig.T_world_left.copy()
    T[0, 3] += 0.19
    away = StereoRig(rig.intrinsics, rig.baseline_m, T)
    from core.sim.render import render_stereo

    p2 = render_stereo(away, scene, np.random.default_rng(1), 6)
    with pytest.raises(AlignmentError, match="no wound in view"):
        _planner(sc, away).plan(p2.left, p2.right, away, 6, np.random.default_rng(0))
    short = scenario_from_dict({"wound": {"length_mm": 25, "sutures": 10}})
    rig, _, p3 = _render(short)
    with pytest.raises(AlignmentError, match="wound too short for 10 sutures"):
        _planner(short, rig).plan(p3.left, p3.right, rig, 10, np.random.default_rng(0))


def test_a_raised_region_too_short_to_be_elongated_is_named_against_n():
    from core.scenario import scenario_from_dict

    # A 10 mm x 9 mm ridge is no elongated region in the image: the refusal is about its
    # length (measured, ~10 mm) against what n sutures need, not "no wound in view".
    sc = scenario_from_dict({"wound": {"length_mm": 10, "sutures": 6}})
    rig, _, pair = _render(sc)
    planner = _planner(sc, rig)
    with pytest.raises(AlignmentError, match="wound too short for 6 sutures") as err:
        planner.plan(pair.left, pair.right, rig, 6, np.random.default_rng(0))
    msg = str(err.value)
    assert "need at least 18.0 mm" in msg
    measured = float(msg.split("found is ")[1].split(" mm")[0])
    assert 8.0 < measured < 14.0
    # Few enough sutures for its length: still no linear wound, and it says so with sizes.
    with pytest.raises(AlignmentError, match="no linear wound in view: .* mm long"):
        planner.plan(pair.left, pair.right, rig, 2, np.random.default_rng(0))


def test_a_wound_the_half_size_pass_misses_is_found_at_full_resolution():
    """A far camera looking nearly straight down (a development-stream setup, 436 mm, 20 deg
    of tilt): at half size the wound's top is not told from the pad, and the plan comes from
    the full-size pair instead of "no wound" (the plan within 1.5 mm of the truth)."""
    from core.alignment import locate_wound
    from core.scenario import scenario_from_dict

    sc = scenario_from_dict({"camera": {"focal_px": 1419.743, "baseline_mm": 77.43, "distance_mm": 435.58,
                                        "tilt_deg": 20.028},
                             "wound": {"length_mm": 58.247, "width_mm": 10.916, "height_mm": 10.875},
                             "lighting": {"intensity": 1.348}, "noise": {"sensor_sigma": 2.704}})
    rig, _, pair = _render(sc)
    planner = _planner(sc, rig)
    with pytest.raises(AlignmentError):  # what the half-size pass alone says
        locate_wound(pair.left, pair.right, rig, planner.coarse_backend, planner.segmenter,
                     np.random.default_rng(0), n=6)
    plan = planner.plan(pair.left, pair.right, rig, 6, np.random.default_rng(0))
    truth = pair.truth.plan
    err = np.linalg.norm(np.vstack([plan.insertion - truth.insertion, plan.extraction - truth.extraction]), axis=1)
    assert err.max() < 0.0015, err
