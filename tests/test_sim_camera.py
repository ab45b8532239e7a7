"""The simulated camera reuses its last render only while nothing it shows has moved."""

import copy
import dataclasses

import numpy as np
import pytest

from core.scenario import CameraConfig, Scenario
from core.sim import task_world
from core.sim.render import render_inputs
from core.sim.trial import build_sim

# A small camera keeps the renders cheap; the errors stay on (the right image is shifted).
SCENARIO = Scenario(camera=CameraConfig(width=320, height=240, focal_px=400.0))


@pytest.fixture
def renders(monkeypatch):
    """Counts the camera's clean renders."""
    calls = []
    real = task_world.render_clean

    def counted(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(task_world, "render_clean", counted)
    return calls


def _same(a, b):
    assert len(a) == len(b)
    for fa, fb in zip(a, b):
        assert np.array_equal(fa.left, fb.left) and np.array_equal(fa.right, fb.right)
        assert (fa.t_s, fa.seq) == (fb.t_s, fb.seq)


def test_a_still_world_is_rendered_once_and_the_frames_are_those_of_a_fresh_render(renders):
    sim = build_sim(SCENARIO, 3, corrections=None)
    assert any(sim.errors.right_shift_px)  # the shifted right image is part of what is kept
    reused = sim.camera.grab(2) + sim.camera.grab(3)
    assert len(renders) == 1
    fresh_sim = build_sim(SCENARIO, 3, corrections=None)
    fresh = fresh_sim.camera.grab(2)
    fresh_sim.camera._last_render = None  # forget the render: the next grab renders again
    fresh += fresh_sim.camera.grab(3)
    assert len(renders) == 3
    _same(reused, fresh)
    assert not np.array_equal(reused[0].left, reused[1].left)  # each pair has its own noise


def test_anything_that_moves_is_rendered_again(renders):
    sim = build_sim(SCENARIO, 3, corrections=None)
    before = sim.camera.grab(1)[0]
    g2 = sim.robot.g2
    T = g2.measured_cp().T.copy()
    T[:3, 3] += np.array([0.004, 0.0, 0.0])
    g2.move_cp(T).wait()
    after = sim.camera.grab(1)[0]
    assert len(renders) == 2
    assert not np.array_equal(before.left, after.left)
    g2.jaw.move_jp(0.2).wait()  # the jaw alone
    sim.camera.grab(1)
    assert len(renders) == 3


def test_a_forked_camera_renders_afresh_and_sees_the_same(renders):
    sim = build_sim(SCENARIO, 3, corrections=None)
    sim.camera.grab(1)
    fork = copy.deepcopy(sim)
    assert fork.camera._last_render is None
    _same(sim.camera.grab(2), fork.camera.grab(2))
    assert len(renders) == 2


def test_render_inputs_tell_every_change_apart():
    sim = build_sim(SCENARIO, 3, corrections=None)
    scene, rig = sim.world.state.scene, sim.world.rig
    key = render_inputs(rig, scene, 6)
    assert render_inputs(copy.deepcopy(rig), copy.deepcopy(scene), 6) == key
    g = scene.grippers[0]
    T = g.T_world_tool.copy()
    T[0, 3] = np.nextafter(T[0, 3], 1.0)  # one ulp
    moved = dataclasses.replace(scene, grippers=(dataclasses.replace(g, T_world_tool=T),) + scene.grippers[1:])
    assert render_inputs(rig, moved, 6) != key
    dim = dataclasses.replace(scene, appearance=dataclasses.replace(scene.appearance, light_intensity=0.9))
    assert render_inputs(rig, dim, 6) != key
    assert render_inputs(rig, scene, 5) != key  # the truth's plan has n sutures
