"""Task physics: grasps and seating, drops, the insertion bite, the thread, cinching, closure."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs

from core.sim.supervisor import ideal_inserted_needle
from core.geometry import axis_angle_to_R, make_T, normalize
from core.scenario import Scenario
from core.sim import physics as ph
from core.sim.scene import Gripper, Needle
from core.sim.world import grasp_needle, make_scene, needle_tangent
from core.sim.world_state import Bite, ThreadState, initial_world, with_grippers, with_needle_pose

R = 0.0127


def world0():
    scene = make_scene(Scenario(), np.random.default_rng(3))
    return initial_world(scene, 6, initial_gap_m=0.0012, thread_seed=1)


def jaw_on(needle: Needle, t: float, approach=(0.0, 0.3, -1.0)) -> np.ndarray:
    return grasp_needle(Gripper("g2", np.eye(4)), needle, t, np.array(approach)).T_world_tool


@settings(max_examples=50, deadline=None)
@given(hs.floats(0.3, 2.8), hs.floats(-0.0015, 0.0015), hs.floats(-0.0008, 0.004))
def test_grasp_within_the_jaw_catches_and_seats(t, dx, dz):
    w = world0()
    needle = w.needle
    T = jaw_on(needle, t)
    T_off = T @ make_T(np.eye(3), np.array([dx, 0.0, dz]))
    res = ph.grasp_check(T_off, needle.T_world_needle, needle.radius_m, needle.arc_rad)
    assert res.caught, res
    assert res.offset_m == pytest.approx(abs(dx), abs=2e-4)
    seated = ph.seat_in_jaw(np.linalg.inv(T_off) @ needle.T_world_needle, needle.radius_m, res.t_arc)
    p = seated @ np.array([R * math.cos(res.t_arc), R * math.sin(res.t_arc), 0, 1.0])
    tan = seated[:3, :3] @ np.array([-math.sin(res.t_arc), math.cos(res.t_arc), 0])
    assert abs(p[0]) < 1e-9 and abs(tan[0]) < 1e-9  # wire centred, in the jaw's face plane


def test_grasp_misses_outside_the_jaw_and_past_the_end():
    needle = world0().needle
    T = jaw_on(needle, 1.5)
    # The tool shifted by +z leaves the wire behind (-z, towards the pivot), and vice versa.
    for offset, why in [((0.003, 0, 0), "outside"), ((0, 0, -0.003), "outside"), ((0, 0, 0.009), "outside")]:
        res = ph.grasp_check(T @ make_T(np.eye(3), np.array(offset)), needle.T_world_needle, R, math.pi)
        assert not res.caught and why in res.reason
    # A jaw closing 3 mm beyond the tip, along the wire's direction there, finds nothing.
    tip_dir = -needle_tangent(needle, 0.0)
    T_past = make_T(jaw_on(needle, 0.0)[:3, :3], needle.tip + 0.003 * tip_dir)
    res = ph.grasp_check(T_past, needle.T_world_needle, R, math.pi)
    assert not res.caught and res.reason == "past the needle end"


def test_an_end_between_the_fingers_is_pinched_though_the_plane_cuts_the_arc_elsewhere():
    """A jaw closing just past the swage end, its plane also cutting the wire far away
    (outside the jaw), pinches the end if it lies within the fingers' width of the plane."""
    needle = world0().needle
    # the jaw at the swage end, the wire 25 degrees off its y axis (so the plane cuts the arc again)
    T_end = jaw_on(needle, math.pi) @ make_T(axis_angle_to_R(np.array([1.0, 0.0, 0.0]), math.radians(25.0)), np.zeros(3))
    into = np.linalg.inv(T_end)[:3, :3] @ -needle_tangent(needle, math.pi)  # along the wire into the needle (tool)
    for gap, caught in ((0.0005, True), (0.0015, False)):  # the end this far from the jaw plane
        T = T_end @ make_T(np.eye(3), np.array([0.0, -gap * math.copysign(1.0, into[1]), 0.0]))
        T_tool_needle = np.linalg.inv(T) @ needle.T_world_needle
        far = ph._wire_crossing(T_tool_needle, R, math.pi)
        assert far and all(np.linalg.norm(T_tool_needle[:3, :3] @ [R * math.cos(t), R * math.sin(t), 0]
                                          + T_tool_needle[:3, 3]) > 0.005 for t in far)  # cut far from the jaw
        res = ph.grasp_check(T, needle.T_world_needle, R, math.pi)
        assert res.caught is caught, res
        if caught:
            assert res.t_arc == pytest.approx(math.pi) and abs(res.depth_m) < 1e-6


def test_handover_snap_drop_and_tissue_hold():
    w = world0()
    T_g1 = w.gripper("g1").T_world_tool
    needle = w.needle
    # g2 grasps with a 20 degree misfit: both hold, nothing moves yet.
    T2 = jaw_on(needle, 0.6) @ make_T(axis_angle_to_R(np.array([0, 0, 1.0]), 0.0), np.zeros(3))
    T2 = T2 @ make_T(axis_angle_to_R(np.array([0.0, 0.0, 1.0]), math.radians(20)), np.zeros(3))
    w2, res = ph.close_jaw(w, "g2", T2)
    assert res.caught and w2.holder == "g1" and w2.second == "g2"
    assert np.allclose(w2.needle.T_world_needle, needle.T_world_needle)
    # g1 lets go: the needle snaps into g2's seat (it rotates by the misfit).
    w3 = ph.open_jaw(w2, "g1", T_g1)
    assert w3.holder == "g2" and w3.second == ""
    turned = math.degrees(math.acos(np.clip(w3.needle.normal @ needle.normal, -1, 1)))
    assert turned > 5.0
    # g2 lets go in the air: the needle drops onto the pad.
    w4 = ph.open_jaw(w3, "g2", T2)
    assert w4.holder == "pad" and w4.needle.center[2] == pytest.approx(w4.needle.wire_diameter_m / 2)
    # Released in a stable bite, it stays in the tissue.
    T_in, bite = ideal_inserted_needle(w, 1)
    w5 = dataclasses.replace(with_needle_pose(w, T_in), bite=bite)
    w5 = dataclasses.replace(w5, T_tool_needle=np.linalg.inv(T_g1) @ T_in)
    assert ph.open_jaw(w5, "g1", T_g1).holder == "tissue"


def insertion_path(w, dz=0.0, tilt=0.0, roll=0.0):
    """True g1 poses for an insertion from the standoff, with the needle held in g1."""
    wound = w.scene.wound
    y = w.suture_sites_world()[0][1]
    tip_dir = np.array([math.sin(math.radians(20) + tilt), 0, -math.cos(math.radians(20) + tilt)])
    entry = np.array([-wound.width_m / 2, y, wound.height_m / 2 + dz])
    n = axis_angle_to_R(tip_dir, roll) @ np.array([0, 1.0, 0])
    x = normalize(tip_dir - (tip_dir @ n) * n)
    T_needle = make_T(np.column_stack([x, np.cross(n, x), n]), entry - R * x)
    T_tool_needle = np.linalg.inv(jaw_on(Needle(R, 0.0009, T_needle), 2.9)) @ T_needle
    w = dataclasses.replace(w, T_tool_needle=T_tool_needle)
    T_tool = T_needle @ np.linalg.inv(T_tool_needle)
    path = [T_tool @ make_T(np.eye(3), np.zeros(3))]
    path[0] = make_T(T_tool[:3, :3], T_tool[:3, 3] - [0.004, 0, 0])
    path.append(T_tool)
    path.append(make_T(T_tool[:3, :3], T_tool[:3, 3] + [wound.width_m, 0, 0]))
    c = (path[-1] @ T_tool_needle)[:3, 3]
    Rt = axis_angle_to_R(np.array([0, -1.0, 0]), math.radians(40))
    path.append(make_T(Rt, c - Rt @ c) @ path[-1])
    path.append(make_T(path[-1][:3, :3], path[-1][:3, 3] + [0.002, 0, 0]))
    return w, path, c


@pytest.mark.parametrize("kw, cause, alignment", [
    ({}, "ok", False),
    ({"dz": 0.0025}, "tip at the wrong height", False),
    ({"dz": 0.0046}, "entry outside the wall", False),
    ({"roll": math.radians(30)}, "needle plane not across the wound", True),
    ({"tilt": math.radians(40)}, "needle tilt wrong for the wall", True),
])
def test_insertion_outcome_depends_on_height_and_angles(kw, cause, alignment):
    w, path, c = insertion_path(world0(), **kw)
    w2, res = ph.insert(w, 1, path, c, twist_index=2)
    assert res.cause == cause and res.stable == (cause == "ok") and res.alignment == alignment
    assert w2.bite is not None and w2.bite.stable == res.stable
    if cause == "ok":
        assert res.entry[0] == pytest.approx(-0.0045) and res.exit[0] == pytest.approx(0.0045)


def test_insertion_pivot_far_from_the_needle_centre_fails():
    w, path, c = insertion_path(world0())
    _, res = ph.insert(w, 1, path, c + np.array([0.004, 0, 0.0]), twist_index=2)
    assert res.cause == "twist dragged the needle off its arc"


def test_thread_sweep_catch_spring_back_and_tangles():
    w = dataclasses.replace(world0(), thread=ThreadState(side_m=-0.001, rest_m=-0.001, drape_m=0.002))
    top = w.scene.wound.height_m
    w_miss, caught = ph.sweep_thread(w, "g1", np.array([top + 0.003]), hold=True)
    assert not caught and w_miss.thread.behind
    w_hold, caught = ph.sweep_thread(w, "g1", np.array([top + 0.001]), hold=True)
    assert caught and w_hold.thread.held_by == "g1" and not w_hold.thread.behind
    back = ph.let_go_thread(w_hold, "g1").thread
    assert back.side_m == pytest.approx(-0.001 + (1 - ph.THREAD_SPRING) * (ph.THREAD_FRONT_M + 0.001))
    # g2 closing on the tip with the thread just behind: caught with the needle.
    assert ph.catch_thread_on_grasp(w, "g2").thread.caught_on == "g2"
    far = dataclasses.replace(w, thread=ThreadState(side_m=-0.01, rest_m=-0.01))
    assert ph.catch_thread_on_grasp(far, "g2").thread.crossed
    front = dataclasses.replace(w, thread=ThreadState(side_m=0.003))
    assert ph.catch_thread_on_grasp(front, "g2").thread.clean


def test_thread_falls_deterministically():
    a = ph.thread_falls(world0(), np.random.default_rng(5)).thread
    b = ph.thread_falls(world0(), np.random.default_rng(5)).thread
    assert a == b and 0.0 <= a.drape_m <= ph.THREAD_DRAPE_MAX_M


def test_cinch_closes_only_a_clean_even_bite_with_enough_pull():
    w = world0()
    wound = w.scene.wound
    y = w.suture_sites_world()[1][1]
    good = Bite(2, np.array([-0.0045, y, 0.005]), np.array([0.0045, y, 0.0052]), True)
    w2 = dataclasses.replace(w, bite=good)
    out, stitch, why = ph.cinch(w2, 2, 0.1, 0.1)
    assert why == "" and stitch.closed and out.gap_m[1] == 0.0 and out.bite is None
    assert len(out.stitches) == 1
    uneven = dataclasses.replace(w, bite=dataclasses.replace(good, entry=good.entry - [0, 0, 0.0015]))
    _, stitch, why = ph.cinch(uneven, 2, 0.1, 0.1)
    assert why == "" and not stitch.closed  # formed, but the gap stays open
    low = dataclasses.replace(w, bite=Bite(2, good.entry - [0, 0, 0.0025], good.exit - [0, 0, 0.0025], True))
    assert not ph.cinch(low, 2, 0.1, 0.1)[1].closed  # level but too shallow a hold of the wall
    level = dataclasses.replace(w, bite=Bite(2, good.entry - [0, 0, 0.0012], good.exit - [0, 0, 0.0012], True))
    assert ph.cinch(level, 2, 0.1, 0.1)[1].closed
    assert ph.cinch(w2, 2, 0.05, 0.1)[2] == "short pull"
    tangled = dataclasses.replace(w2, thread=ThreadState(caught_on="g2"))
    assert ph.cinch(tangled, 2, 0.1, 0.1)[2] == "thread caught on g2"
    crossed = dataclasses.replace(w2, thread=ThreadState(crossed=True))
    assert ph.cinch(crossed, 2, 0.1, 0.1)[2] == "cross-stitch"
    assert ph.cinch(w, 2, 0.1, 0.1)[2] == "no bite"
    assert wound.height_m == 0.010


def test_held_needle_moves_with_the_jaw():
    w = world0()
    T = {g.name: g.T_world_tool for g in w.scene.grippers}
    T2 = dict(T)
    T2["g1"] = make_T(np.eye(3), np.array([0.01, 0.0, 0.0])) @ T["g1"]
    J = {"g1": 0.0, "g2": 0.5}
    moved = with_grippers(w, T2, J)
    assert np.allclose(moved.needle.center - w.needle.center, [0.01, 0, 0])
    assert np.allclose(moved.gripper("g1").T_world_tool, T2["g1"])
