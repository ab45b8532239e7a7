"""The suturing needle-pose samplers used by the needle benchmark and the U-Net's data."""

import dataclasses

import numpy as np
import pytest

from core.geometry import angle_between
from core.scenario import Scenario
from core.sim.needle_poses import POSE_KINDS, SceneRanges, random_scenario, sample_needle_scene
from core.sim.world import make_scene, rig_from_camera


@pytest.mark.parametrize("kind", POSE_KINDS)
def test_poses_are_in_view_tilted_as_named_and_held(kind):
    rng = np.random.default_rng(0)
    sc = Scenario()
    rig = rig_from_camera(sc.camera)
    base = make_scene(sc, rng)
    to_cam = -rig.T_world_left[:3, 2]
    for _ in range(5):
        scene = sample_needle_scene(base, rig, kind, rng)
        pts = scene.needle.points_world(32)
        uv = rig.project_left(pts)
        assert np.all((uv >= 0) & (uv < [1280, 960]))
        tilt = np.degrees(min(angle_between(scene.needle.normal, to_cam),
                              angle_between(-scene.needle.normal, to_cam)))
        lo, hi = {"facing": (0, 12), "turned_away": (45, 65)}.get(kind, (0, 35))
        assert lo - 1e-6 <= tilt <= hi + 1e-6
        holder = "g2" if kind == "handover" else "g1"
        g = next(g for g in scene.grippers if g.name == holder)
        assert np.min(np.linalg.norm(pts - g.T_world_tool[:3, 3], axis=1)) < scene.needle.radius_m * 0.1
        assert np.allclose(scene.thread.points_world[0], scene.needle.swage)
        assert np.all(pts[:, 2] > scene.wound.height_m)  # above the ridge


def test_random_scenarios_stay_in_their_ranges():
    rng = np.random.default_rng(1)
    r = SceneRanges()
    for _ in range(20):
        s = random_scenario(Scenario(), r, rng)
        assert r.radius_mm[0] <= s.needle.radius_mm <= r.radius_mm[1]
        assert r.distance_mm[0] <= s.camera.distance_mm <= r.distance_mm[1]
        assert r.baseline_mm[0] <= s.camera.baseline_mm <= r.baseline_mm[1]
        assert r.lighting[0] <= s.lighting.intensity <= r.lighting[1]
    with pytest.raises(ValueError, match="unknown needle pose"):
        sample_needle_scene(make_scene(Scenario(), rng), rig_from_camera(Scenario().camera), "x", rng)


def test_visible_share_counts_the_arc_an_instrument_hides():
    from core.sim.needle_poses import visible_share
    from core.sim.render import render_clean
    from core.sim.scene import Label

    rng = np.random.default_rng(4)
    sc = Scenario()
    rig = rig_from_camera(sc.camera)
    scene = sample_needle_scene(make_scene(sc, rng), rig, "facing", rng)
    t = render_clean(rig, scene).truth
    share = visible_share(rig, scene, t.labels_left, t.labels_right)
    assert 0.5 < share < 1.0  # the jaw covers a little of it
    # paint an instrument over the first half of the arc in the left labels only
    hidden = t.labels_left.copy()
    uv = np.rint(rig.project_left(scene.needle.points_world(64)[:40])).astype(int)
    for u, v in uv:
        hidden[v - 4 : v + 5, u - 4 : u + 5] = Label.GRIPPER
    assert visible_share(rig, scene, hidden, t.labels_right) <= 24 / 64
    assert visible_share(rig, dataclasses.replace(scene, needle=None), hidden, hidden) == 0.0
