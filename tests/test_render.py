"""The simulated stereo scene: images consistent with their ground truth, matchable by a
stereo matcher, deterministic by seed; and the `stitch render` command."""

import dataclasses
import json

import cv2
import numpy as np
import pytest

from console.cli import main
from core.calibration import parse_opencv_yaml, rectify
from core.geometry import transform_points
from core.scenario import Scenario, parse_scenario
from core.sim.render import add_sensor_noise, render_clean, render_stereo
from core.sim.scene import Gripper, Label, Needle
from core.sim.world import gripper_capsules, grasp_needle, make_scene, needle_tangent, rig_from_camera

SCENARIO = Scenario()


@pytest.fixture(scope="module")
def default():
    rig = rig_from_camera(SCENARIO.camera)
    scene = make_scene(SCENARIO, np.random.default_rng(SCENARIO.seed))
    clean = render_clean(rig, scene, SCENARIO.wound.sutures)
    pair = add_sensor_noise(clean, SCENARIO.noise.sensor_sigma, np.random.default_rng(1))
    return rig, scene, clean, pair


def test_images_and_truth_have_the_documented_types(default):
    rig, _, clean, pair = default
    H, W = rig.intrinsics.height, rig.intrinsics.width
    assert pair.left.shape == pair.right.shape == (H, W, 3) and pair.left.dtype == np.uint8
    assert clean.left.dtype == np.float32 and 0 <= clean.left.min() and clean.left.max() <= 255
    t = pair.truth
    assert t.depth_left.shape == (H, W) and t.depth_left.dtype == np.float32
    assert t.labels_left.dtype == t.labels_right.dtype == np.uint8
    # Every class is in view, and depth is NaN exactly where nothing was hit.
    assert set(np.unique(t.labels_left)) == {int(v) for v in Label}
    assert np.array_equal(np.isnan(t.depth_left), t.labels_left == Label.BACKGROUND)


def _deproject_left(rig, mask, depth):
    v, u = np.nonzero(mask)
    return rig.intrinsics.deproject(np.column_stack([u, v]).astype(float), depth[v, u])


def test_depth_truth_is_the_drawn_geometry(default):
    rig, scene, _, pair = default
    t = pair.truth
    # Pad pixels lie on the pad plane, top-face wound pixels on the top plane.
    P = _deproject_left(rig, t.labels_left == Label.PAD, t.depth_left)
    assert np.max(np.abs((P - t.wound.pad_point) @ t.wound.pad_normal)) < 2e-5
    P = _deproject_left(rig, t.labels_left == Label.WOUND_CENTER, t.depth_left)
    assert np.max(np.abs((P - t.wound.top_point) @ t.wound.top_normal)) < 2e-5
    # Needle pixels lie within a wire radius of the needle circle.
    n = t.needle
    P = _deproject_left(rig, t.labels_left == Label.NEEDLE, t.depth_left) - n.center
    along_normal = P @ n.normal
    radial = np.linalg.norm(P - along_normal[:, None] * n.normal, axis=1)
    off_circle = np.hypot(radial - n.radius, along_normal)
    assert np.percentile(off_circle, 99) < scene.needle.wire_diameter_m / 2 + 1e-4


def test_plan_positions_sit_on_the_drawn_slit(default):
    rig, _, _, pair = default
    t = pair.truth
    uv = rig.intrinsics.project(t.plan.positions)
    u, v = np.round(uv).astype(int).T
    assert np.all(t.labels_left[v, u] == Label.WOUND_CENTER)
    assert np.allclose(t.depth_left[v, u], t.plan.positions[:, 2], atol=5e-4)


def test_plan_follows_the_paper_rule(default):
    _, scene, _, pair = default
    plan, w = pair.truth.plan, scene.wound
    gaps = np.linalg.norm(np.diff(plan.positions, axis=0), axis=1)
    assert np.allclose(gaps, w.length_m / 6) and plan.spacing == pytest.approx(w.length_m / 6)
    ends = pair.truth.wound.centreline
    assert np.linalg.norm(plan.positions[0] - ends[0]) == pytest.approx(plan.spacing / 2)
    across, up = pair.truth.wound.x_across, pair.truth.wound.top_normal
    assert np.allclose(plan.insertion, plan.positions - w.width_m / 2 * across - w.height_m / 2 * up)
    assert np.allclose(plan.extraction, plan.positions + w.width_m / 2 * across - w.height_m / 2 * up)
    assert plan.thread_length == pytest.approx(w.width_m + w.height_m + np.hypot(w.width_m, plan.spacing))


def test_phantom_pixels_moved_by_their_true_disparity_land_on_the_same_colour(default):
    rig, _, _, pair = default
    t = pair.truth
    fb = rig.intrinsics.fx * rig.baseline_m
    phantom = np.isin(t.labels_left, [Label.PAD, Label.WOUND_SURFACE])
    # Stay away from label edges (occlusion boundaries and anti-aliased rims).
    phantom = cv2.erode(phantom.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    v, u = np.nonzero(phantom)
    d = fb / t.depth_left[v, u]
    left = cv2.cvtColor(pair.left, cv2.COLOR_RGB2GRAY).astype(np.float32)
    right = cv2.cvtColor(pair.right, cv2.COLOR_RGB2GRAY).astype(np.float32)

    def sample(img, x, y):  # bilinear along the row (y is integral)
        x0 = np.floor(x).astype(int)
        f = x - x0
        yi = y.astype(int)
        return (1 - f) * img[yi, x0] + f * img[yi, x0 + 1]

    ur = u - d
    same_surface = t.labels_right[v, np.clip(np.round(ur).astype(int), 0, rig.intrinsics.width - 1)] == t.labels_left[v, u]
    keep = (ur > 2) & (ur < rig.intrinsics.width - 3) & same_surface
    err = np.abs(sample(right, ur[keep], v[keep].astype(float)) - left[v[keep], u[keep]])
    wrong = np.abs(sample(right, ur[keep] + 2.0, v[keep].astype(float)) - left[v[keep], u[keep]])
    sigma = SCENARIO.noise.sensor_sigma
    assert keep.sum() > 200_000
    # Two independent noisy samples differ by sigma * sqrt(2): median |diff| ~ 0.67 of that.
    assert np.median(err) < 1.2 * sigma
    assert np.median(wrong) > 2.0 * np.median(err), (np.median(wrong), np.median(err))


def test_stereo_sgbm_recovers_the_phantom_depth_within_a_millimetre(default):
    rig, _, _, pair = default
    t = pair.truth
    fb = rig.intrinsics.fx * rig.baseline_m
    valid_gt = t.depth_left[np.isfinite(t.depth_left)]
    d_min = int(fb / valid_gt.max()) - 16
    num = int(np.ceil((fb / valid_gt.min() + 16 - d_min) / 16)) * 16
    bs = 5
    sgbm = cv2.StereoSGBM_create(
        minDisparity=d_min, numDisparities=num, blockSize=bs, P1=8 * bs * bs, P2=32 * bs * bs,
        uniquenessRatio=10, speckleWindowSize=100, speckleRange=2, disp12MaxDiff=1,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    gray = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in (pair.left, pair.right)]
    disp = sgbm.compute(*gray).astype(np.float32) / 16.0
    valid = disp > d_min
    phantom = np.isin(t.labels_left, [Label.PAD, Label.WOUND_SURFACE, Label.WOUND_CENTER]) & valid
    assert phantom.sum() > 0.7 * np.isin(t.labels_left, [Label.PAD, Label.WOUND_SURFACE]).sum()
    err_mm = np.abs(fb / disp[phantom] - t.depth_left[phantom]) * 1000
    assert np.median(err_mm) < 1.0


def test_needle_shows_saturated_highlights_slit_is_dark_thread_is_green(default):
    _, _, clean, pair = default
    t, img = pair.truth, clean.left
    needle = img[t.labels_left == Label.NEEDLE]
    assert needle.max() >= 250
    slit = img[t.labels_left == Label.WOUND_CENTER].mean()
    assert slit < 0.4 * img[t.labels_left == Label.WOUND_SURFACE].mean()
    r, g, b = img[t.labels_left == Label.THREAD].mean(axis=0)
    assert g > 1.5 * r and g > 1.5 * b


def test_specularity_zero_removes_the_highlights(default):
    rig, scene, _, _ = default
    dull = dataclasses.replace(scene, appearance=dataclasses.replace(scene.appearance, needle_specularity=0.0))
    c = render_clean(rig, dull)
    assert c.left[c.truth.labels_left == Label.NEEDLE].max() < 200


def test_the_holding_jaw_occludes_the_needle_where_it_grasps(default):
    rig, scene, _, pair = default
    g1 = scene.grippers[0]
    u, v = np.round(rig.project_left(g1.T_world_tool[:3, 3][None])[0]).astype(int)
    assert pair.truth.labels_left[v, u] == Label.GRIPPER
    # ...while the rest of the needle arc is visible.
    assert (pair.truth.labels_left == Label.NEEDLE).sum() > 300


def test_rendering_is_deterministic_by_seed():
    s = parse_scenario("camera: {width: 320, height: 240, focal_px: 400}")
    rig = rig_from_camera(s.camera)

    def pair(seed):
        return render_stereo(rig, make_scene(s, np.random.default_rng(seed)), np.random.default_rng(seed))

    a, b, c = pair(5), pair(5), pair(6)
    assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
    assert np.array_equal(a.truth.labels_left, b.truth.labels_left)
    assert not np.array_equal(a.left, c.left)


def test_sensor_noise_has_the_requested_sigma(default):
    _, _, clean, _ = default
    mid = (clean.left > 20) & (clean.left < 235)
    exact = add_sensor_noise(clean, 0.0, np.random.default_rng(3)).left.astype(np.float32)
    assert np.abs(exact - clean.left).max() <= 0.5 + 1e-4  # just rounded
    for sigma in (2.0, 8.0):
        noisy = add_sensor_noise(clean, sigma, np.random.default_rng(3)).left.astype(np.float32)
        diff = (noisy - clean.left)[mid]
        assert 0.97 * sigma < diff.std() < 1.03 * np.hypot(sigma, 1 / np.sqrt(12))
        assert abs(diff.mean()) < 0.05
        assert np.mean(np.abs(diff) > 2 * sigma) > 0.02  # Gaussian-like tails (5% beyond 2 sigma)
    with pytest.raises(ValueError, match="sigma"):
        add_sensor_noise(clean, -1.0, np.random.default_rng(0))


def test_an_empty_scene_and_an_extreme_camera_render():
    s = parse_scenario("camera: {width: 320, height: 240, focal_px: 300, distance_mm: 1000, tilt_deg: 75}")
    rig = rig_from_camera(s.camera)
    scene = dataclasses.replace(make_scene(s, np.random.default_rng(0)), needle=None, thread=None, grippers=())
    p = render_stereo(rig, scene, np.random.default_rng(0))
    t = p.truth
    assert t.needle is None
    assert set(np.unique(t.labels_left)) <= {Label.BACKGROUND, Label.PAD, Label.WOUND_SURFACE, Label.WOUND_CENTER}
    assert (t.labels_left == Label.BACKGROUND).any() and (t.labels_left == Label.PAD).any()
    assert np.array_equal(np.isnan(t.depth_left), t.labels_left == Label.BACKGROUND)


@pytest.mark.parametrize("seed", range(8))
def test_default_starts_keep_needle_and_thread_clear_of_the_phantom(seed):
    scene = make_scene(SCENARIO, np.random.default_rng(seed))
    w = scene.wound
    arc = scene.needle.points_world(100)
    assert arc[:, 2].min() > w.height_m + 1e-3  # hovering above the ridge top
    th = scene.thread.points_world
    assert np.allclose(th[0], scene.needle.swage)
    assert th[:, 2].min() >= 0.0
    assert np.all((th[:, 0] < -w.width_m / 2) | (th[:, 2] > w.height_m))  # never inside the ridge
    assert np.all(np.abs(th[:, :2]) <= 0.08)  # on the pad
    g1 = scene.grippers[0]
    assert g1.name == "g1" and not g1.is_open and scene.grippers[1].name == "g2"


def test_grasp_puts_the_wire_between_the_closed_jaws():
    needle = Needle(0.0127, 0.0009, np.eye(4))
    g = grasp_needle(Gripper("g1", np.eye(4), 0.7), needle, 2.0, np.array([0.0, 0.0, -1.0]))
    T = g.T_world_tool
    assert g.jaw_angle_rad == 0.0
    assert np.allclose(T[:3, 3], needle.point_at(2.0))
    assert np.allclose(T[:3, 1], needle_tangent(needle, 2.0))
    assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3)) and np.linalg.det(T[:3, :3]) == pytest.approx(1)
    fingers = gripper_capsules(g)[:2]
    for p0, p1, r in fingers:  # each finger passes within its radius of the grasp point
        s = np.clip(np.dot(T[:3, 3] - p0, p1 - p0) / np.dot(p1 - p0, p1 - p0), 0, 1)
        assert np.linalg.norm(p0 + s * (p1 - p0) - T[:3, 3]) < r
    with pytest.raises(ValueError):
        grasp_needle(g, needle, 4.0)


# ----------------------------------------------------------------------------- the command
SMALL = "seed: 2\ncamera: {width: 320, height: 240, focal_px: 400}\nwound: {sutures: 4}\n"


def test_stitch_render_writes_the_documented_files(tmp_path):
    scenario = tmp_path / "s.yaml"
    scenario.write_text(SMALL)
    out = tmp_path / "out"
    assert main(["render", "--scenario", str(scenario), "--out", str(out)]) == 0
    left = cv2.imread(str(out / "left.png"))
    labels = cv2.imread(str(out / "labels.png"), cv2.IMREAD_UNCHANGED)
    depth = np.load(out / "depth.npy")
    assert left.shape == (240, 320, 3) and labels.shape == (240, 320) and labels.dtype == np.uint8
    assert depth.dtype == np.float32 and np.array_equal(np.isnan(depth), labels == Label.BACKGROUND)
    # The written images are the renderer's output for that scenario and seed.
    s = parse_scenario(SMALL)
    rng = np.random.default_rng(s.seed)
    rig = rig_from_camera(s.camera)
    pair = render_stereo(rig, make_scene(s, rng), rng, n_sutures=4)
    assert np.array_equal(cv2.cvtColor(left, cv2.COLOR_BGR2RGB), pair.left)
    rect = rectify(parse_opencv_yaml((out / "rig.yaml").read_text()))
    assert rect.maps is None and rect.rig.intrinsics == rig.intrinsics
    truth = json.loads((out / "truth.json").read_text())
    assert np.allclose(truth["plan"]["positions"], pair.truth.plan.positions)
    assert len(truth["plan"]["insertion"]) == 4
    assert np.allclose(truth["needle"]["tip"], pair.truth.needle.tip)
    assert truth["wound"]["width"] == pytest.approx(0.009)
    assert np.allclose(transform_points(rig.T_world_left, np.array(truth["wound"]["centreline"])), make_scene(s, np.random.default_rng(2)).wound.centreline_world)


def test_stitch_render_help_documents_the_label_legend(capsys):
    with pytest.raises(SystemExit):
        main(["render", "--help"])
    text = capsys.readouterr().out
    for name in ("background", "phantom pad", "wound surface", "wound centre", "needle", "thread", "gripper"):
        assert name in text


@pytest.mark.parametrize(
    "content, message",
    [
        (None, "scenario file not found"),
        ("camera: {widht: 640}\n", "camera.widht: unknown key"),
        ("wound: {sutures: 0}\n", "wound.sutures: must be between"),
        ("camera: [1\n", "not valid YAML"),
    ],
)
def test_stitch_render_reports_bad_scenarios_clearly(tmp_path, capsys, content, message):
    path = tmp_path / "bad.yaml"
    if content is not None:
        path.write_text(content)
    assert main(["render", "--scenario", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert message in err and str(path) in err
    assert not (tmp_path / "o" / "left.png").exists()


def test_stitch_bench_render_prints_a_table_and_writes_json(tmp_path, capsys):
    scenario = tmp_path / "s.yaml"
    scenario.write_text(SMALL)
    out = tmp_path / "bench.json"
    assert main(["bench", "render", "--scenario", str(scenario), "--repeats", "2", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "suture frames" in text and "new phantom" in text and "median" in text
    data = json.loads(out.read_text())
    assert data["median_ms"] > 0 and data["workloads"]["new phantom"]["total"]["n"] == 2


def test_the_ridge_hides_the_part_of_the_needle_inside_the_tissue():
    s = parse_scenario("camera: {width: 640, height: 480, focal_px: 800}")
    rig = rig_from_camera(s.camera)
    scene = make_scene(s, np.random.default_rng(0))
    # A full circle across the wound (normal along y), centred on the ridge top: its lower
    # half runs through the ridge and below the pad.
    from core.geometry import make_T

    R = np.column_stack([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    needle = dataclasses.replace(scene.needle, T_world_needle=make_T(R, np.array([0.0, 0.0, scene.wound.height_m])), arc_rad=2 * np.pi)
    c = render_clean(rig, dataclasses.replace(scene, needle=needle, grippers=(), thread=None))
    t = c.truth
    P = _deproject_left(rig, t.labels_left == Label.NEEDLE, t.depth_left)
    P_world = transform_points(rig.T_world_left, P)
    inside = (np.abs(P_world[:, 0]) < scene.wound.width_m / 2 - 1e-3) & (P_world[:, 2] < scene.wound.height_m - 1e-3)
    assert len(P) > 100 and not inside.any()
    assert P_world[:, 2].min() > -1e-4  # nor is any of it seen through the pad
    assert (P_world[:, 2] > scene.wound.height_m).any()


def test_a_shaft_passing_beside_the_camera_is_clipped_not_dropped():
    s = parse_scenario("camera: {width: 320, height: 240, focal_px: 400}")
    rig = rig_from_camera(s.camera)
    scene = make_scene(s, np.random.default_rng(0))
    cam = rig.T_world_left[:3, 3]
    # A gripper whose shaft runs from near the wound to well behind the camera.
    from core.sim.world import parked_gripper

    g = parked_gripper("g2", np.array([0.01, 0.0, 0.03]), (np.array([0.01, 0.0, 0.03]) - (cam + [0.0, 0.0, 0.1])), 0.0)
    c = render_clean(rig, dataclasses.replace(scene, grippers=(g,)))
    assert (c.truth.labels_left == Label.GRIPPER).sum() > 500


def test_render_stereo_equals_clean_render_plus_noise(default):
    rig, scene, clean, _ = default
    a = render_stereo(rig, scene, np.random.default_rng(9))
    b = add_sensor_noise(clean, scene.appearance.sensor_sigma, np.random.default_rng(9))
    assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
    assert np.array_equal(a.truth.depth_left, b.truth.depth_left, equal_nan=True)
