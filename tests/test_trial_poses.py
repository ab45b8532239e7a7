"""Needle poses taken from a trial's own estimates (``core.sim.trial_poses``)."""

import numpy as np
import pytest

from core.geometry import transform_points
from core.scenario import Scenario, WoundConfig
from core.sim.trial import START_ASIDE_WORLD
from core.sim.trial_poses import ALL_POSE_KINDS, TRIAL_POSE_PHASES, posed_scene, sample_trial_pose, trial_poses
from core.sim.world import make_scene, rig_from_camera

SC = Scenario(wound=WoundConfig(sutures=3))


def _gripper(scene, name):
    return next(g for g in scene.grippers if g.name == name)


def _jaw_to_needle_m(scene, name):
    pts = scene.needle.points_world(64)
    return float(np.min(np.linalg.norm(pts - _gripper(scene, name).T_world_tool[:3, 3], axis=1)))


def test_a_trial_records_its_estimates_in_order_where_the_arms_put_the_needle():
    poses = trial_poses(SC, 3, lambda k, i: True, lambda ps: len(ps) >= 5)
    # (the handover measures twice: as the extraction left the needle, then aligned by g2)
    assert [(p.kind, p.suture) for p in poses] == [
        ("trial_pre_insertion", 1), ("trial_extraction", 1), ("trial_handover", 2), ("trial_handover", 2),
        ("trial_pre_insertion", 2)]
    first, extraction, handover, aligned, second = poses
    assert [p.holder for p in poses] == ["g1", "tissue", "g2", "g2", "g1"]
    # the cue each estimate had: none at the start (a person handed the needle over), then
    # the tissue's tip, g2's grasp of the tip, g1's of the swage end; each near that end
    assert [None if p.held is None else p.held.end for p in poses] == [None, "tip", "tip", "tip", "swage"]
    T_left_world = rig_from_camera(SC.camera).T_left_world
    for p in poses[1:]:
        end = p.scene.needle.tip if p.held.end == "tip" else p.scene.needle.swage
        assert np.linalg.norm(p.held.point_left - transform_points(T_left_world, end)) < 0.005
    assert _jaw_to_needle_m(aligned.scene, "g2") < 0.002
    # the first estimate: g1 holds the needle at the trial's start, beside the wound on g1's
    # side (build_sim moves make_scene's grasp by START_ASIDE_WORLD; the arms are exact here)
    start = make_scene(SC, np.random.default_rng(np.random.SeedSequence(3).spawn(6)[0]))
    assert np.allclose(_gripper(first.scene, "g1").T_world_tool[:3, 3],
                       _gripper(start, "g1").T_world_tool[:3, 3] + START_ASIDE_WORLD, atol=1e-6)
    assert _jaw_to_needle_m(first.scene, "g1") < 0.002
    assert first.scene.needle.tip[0] < 0.0  # beside the wound, on the insertion (-x) side
    # at extraction the tip has come out beyond the far wall; at the handover g2 holds it
    assert extraction.scene.needle.tip[0] > SC.wound.width_m / 2
    assert _jaw_to_needle_m(handover.scene, "g2") < 0.002
    # a stitch is laid by the time of the handover, and rendered with the scene
    assert len(handover.scene.stitches) >= 1 and len(first.scene.stitches) == 0


@pytest.mark.parametrize("kind", list(TRIAL_POSE_PHASES))
def test_sampled_trial_poses_are_of_their_kind(kind):
    rng = np.random.default_rng(7)
    p = sample_trial_pose(SC, kind, rng)
    assert p.kind == kind and p.holder == {"trial_pre_insertion": "g1", "trial_extraction": "tissue",
                                           "trial_handover": "g2"}[kind]
    assert (p.suture == 2) if kind == "trial_handover" else p.suture in (1, 2)
    rig = rig_from_camera(SC.camera)
    uv = rig.project_left(p.scene.needle.points_world(32))
    assert np.all((uv >= 0) & (uv < [1280, 960]))


def test_every_kind_is_posed_and_a_wrong_one_is_refused():
    rng = np.random.default_rng(1)
    rig = rig_from_camera(SC.camera)
    assert set(ALL_POSE_KINDS) >= {"held", "trial_pre_insertion", "trial_handover"}
    assert posed_scene(SC, rig, "facing", rng).suture == 0
    with pytest.raises(ValueError, match="unknown needle pose kind"):
        posed_scene(SC, rig, "upside_down", rng)
    with pytest.raises(ValueError, match="no handover"):
        sample_trial_pose(Scenario(wound=WoundConfig(sutures=1)), "trial_handover", rng)
