"""Geometry of the five subtasks: the paper's parameters, frames, grasp points, the twist."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs

from core.suture_plan import PlanDiagnostics, PlaneEstimate, SuturePlan
from core.control import subtasks as st
from core.geometry import R_to_axis_angle, angle_between, axis_angle_to_R, make_T, normalize
from core.needle.pose import NeedlePose, Quality
from core.suture_rule import cinch_distance, suture_offsets, suture_spacing, thread_length_per_suture

W, H, L, N = 0.009, 0.010, 0.070, 6
R_NEEDLE = 0.0127


def make_plan(T_left_world: np.ndarray = np.eye(4), n: int = N) -> SuturePlan:
    """A plan for the default wound, expressed in the frame T_left_world maps world into."""
    def tp(P):
        return np.asarray(P) @ T_left_world[:3, :3].T + T_left_world[:3, 3]

    def tv(v):
        return T_left_world[:3, :3] @ np.asarray(v)

    y = -L / 2 + suture_offsets(L, n)
    pos = np.column_stack([np.zeros(n), y, np.full(n, H)])
    ins = pos + [-W / 2, 0, -H / 2]
    ext = pos + [W / 2, 0, -H / 2]
    s = suture_spacing(L, n)
    d = thread_length_per_suture(s, W, H)
    pe = PlaneEstimate((0.0, 0.0, H), (0.0, 0.0, 1.0), 100, 0.0)
    return SuturePlan(
        n=n, positions=tp(pos), insertion=tp(ins), extraction=tp(ext),
        centreline=tp([[0, -L / 2, H], [0, L / 2, H]]), direction=tv([0, 1.0, 0]),
        width_direction=tv([1.0, 0, 0]), top_plane=pe, pad_plane=pe, width_m=W, height_m=H,
        length_m=L, spacing_m=s, thread_length_m=d,
        cinch_m=np.array([cinch_distance(n, i, d) for i in range(1, n + 1)]),
        diagnostics=PlanDiagnostics(1, 1, 1, 1, 1, 1, 0.0, 0.0, 0.0, 0.0, 1.0),
    )


def pose_from_T(T: np.ndarray, r: float = R_NEEDLE) -> NeedlePose:
    c = T[:3, 3]
    tip = c + r * T[:3, 0]
    swage = c - r * T[:3, 0]
    return NeedlePose(center=c, normal=T[:3, 2], radius_m=r, tip=tip, swage=swage,
                      covariance=np.eye(13) * 1e-8, n_measurements=10, confidence=1.0,
                      quality=Quality.GOOD)


def some_needle() -> NeedlePose:
    R = axis_angle_to_R(np.array([0.3, -0.5, 0.8]), 1.1)
    return pose_from_T(make_T(R, np.array([-0.02, 0.0, 0.04])))


def tools() -> dict:
    g1 = make_T(axis_angle_to_R(np.array([1.0, 0, 0]), 2.5), np.array([-0.02, 0.005, 0.045]))
    g2 = make_T(axis_angle_to_R(np.array([0, 1.0, 0]), 2.5), np.array([0.03, 0.0, 0.04]))
    return {"g1": g1, "g2": g2, "g2_home": g2.copy()}


def moved_needle(sub_move: st.Move, tool_now: np.ndarray, est: NeedlePose) -> np.ndarray:
    """Where a rigidly held needle ends up when the tool goes from tool_now to the move's goal."""
    return sub_move.T_left_tool @ np.linalg.inv(tool_now) @ est.T_left_needle


def test_site_frame_is_right_handed_on_the_plan():
    plan = make_plan()
    for i in range(1, N + 1):
        S = st.site_frame(plan, i)
        assert np.allclose(S[:3, :3].T @ S[:3, :3], np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(S[:3, :3]), 1.0)
        assert np.allclose(S[:3, 3], plan.positions[i - 1])
        assert np.allclose(S[:3, 2], [0, 0, 1])
    with pytest.raises(ValueError):
        st.site_frame(plan, 0)


@settings(max_examples=40, deadline=None)
@given(hs.floats(-1, 1), hs.floats(-1, 1), hs.floats(-1, 1), hs.floats(0.1, 3.0),
       hs.floats(-0.05, 0.05), hs.floats(0.0, 0.6))
def test_tool_for_needle_brings_the_estimate_to_the_goal(ax, ay, az, ang, t, tilt):
    if np.linalg.norm([ax, ay, az]) < 1e-3:
        return
    est = some_needle()
    goal = st.insertion_needle_pose(make_plan(), 3, R_NEEDLE, tilt)
    tool = make_T(axis_angle_to_R(np.array([ax, ay, az]), ang), np.array([t, -t, 0.04]))
    T_goal = st.tool_for_needle(tool, est.T_left_needle, goal)
    assert np.allclose(T_goal @ np.linalg.inv(tool) @ est.T_left_needle, goal, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(hs.integers(1, N), hs.floats(0.0, math.radians(45)))
def test_insertion_pose_tip_on_point_normal_along_wound_tilt(i, tilt):
    plan = make_plan()
    T = st.insertion_needle_pose(plan, i, R_NEEDLE, tilt)
    tip = T[:3, 3] + R_NEEDLE * T[:3, 0]
    assert np.allclose(tip, plan.insertion[i - 1], atol=1e-12)
    assert np.allclose(T[:3, 2], plan.direction)
    v = tip - T[:3, 3]  # centre -> tip
    assert math.isclose(angle_between(-v, [0, 0, 1]), tilt, abs_tol=1e-6)  # tip-centre line
    assert v[0] >= -1e-12  # the tip leans towards the wound
    # Travel direction of the tip (away from the arc body) points across the wound, tilt up.
    travel = -T[:3, 1]
    assert math.isclose(angle_between(travel, [1, 0, 0]), tilt, abs_tol=1e-6)
    assert travel[2] >= -1e-12


def test_insertion_twist_has_the_papers_parameters():
    plan, est, tl = make_plan(), some_needle(), tools()
    sub = st.plan_insertion(plan, 2, est, tl, st.SubtaskParams())
    names = [s.name for s in sub.steps]
    assert names[0] == "begin" and names[-2:] == ["release", "retreat"]
    poses = [s.moves[0].T_left_tool for s in sub.steps if s.moves and s.moves[0].arm == "g1"
             and s.moves[0].T_left_tool is not None]
    T0, T1 = poses[0], poses[1]
    # Step 1: tip on the insertion point at the paper's 20 degree tilt.
    needle0 = moved_needle(sub.steps[1].moves[0], tl["g1"], est)
    assert np.allclose(needle0[:3, 3] + R_NEEDLE * needle0[:3, 0], plan.insertion[1], atol=1e-9)
    # Translate one wound width (9 mm) across the wound.
    assert np.allclose(T1[:3, 3] - T0[:3, 3], [W, 0, 0], atol=1e-12)
    # Rotate 40 degrees about the wound direction through the estimated centre.
    T_tw = poses[1 + st.SubtaskParams().twist_waypoints]
    axis, ang = R_to_axis_angle(T_tw[:3, :3] @ T1[:3, :3].T)
    assert math.isclose(ang, math.radians(40), abs_tol=1e-9)
    assert np.allclose(axis, [0, -1, 0], atol=1e-9)
    p = sub.pivot_left
    Rd = T_tw[:3, :3] @ T1[:3, :3].T
    assert np.allclose(Rd @ (T1[:3, 3] - p) + p, T_tw[:3, 3], atol=1e-12)
    # Then 2 mm more and release.
    T3 = poses[2 + st.SubtaskParams().twist_waypoints]
    assert np.allclose(T3[:3, 3] - T_tw[:3, 3], [0.002, 0, 0], atol=1e-12)
    assert sub.steps[-2].moves[0].jaw_rad == st.SubtaskParams().jaw_open_rad and sub.steps[-2].event == "release"


def test_extraction_grasps_2mm_from_the_tip_and_pulls_D_i():
    plan, tl = make_plan(), tools()
    est = pose_from_T(st.insertion_needle_pose(plan, 3, R_NEEDLE, math.radians(60)))
    sub = st.plan_extraction(plan, 3, est, tl, st.SubtaskParams())
    grasp_step = next(s for s in sub.steps if s.event == "grasp")
    T_grasp = sub.steps[sub.steps.index(grasp_step) - 1].moves[0].T_left_tool
    arc_from_tip = 2 * R_NEEDLE * math.asin(np.linalg.norm(T_grasp[:3, 3] - est.tip) / (2 * R_NEEDLE))
    assert math.isclose(arc_from_tip, 0.002, rel_tol=1e-6)
    _, tangent = st.arc_point(est.T_left_needle, R_NEEDLE, 0.002 / R_NEEDLE)
    assert math.isclose(abs(T_grasp[:3, 1] @ tangent), 1.0, abs_tol=1e-9)  # wire along jaw y
    assert sub.pull_m == pytest.approx(cinch_distance(N, 3, plan.thread_length_m))
    cinch = next(s for s in sub.steps if s.event == "cinch")
    before = next(s for s in sub.steps if s.event == "extract").moves[0].T_left_tool
    assert np.linalg.norm(cinch.moves[0].T_left_tool[:3, 3] - before[:3, 3]) == pytest.approx(sub.pull_m)
    assert sub.steps[-1].name == "needle to the handover position"
    last = st.plan_extraction(plan, N, est, tl, st.SubtaskParams())
    assert last.steps[-1].event == "cinch"  # no handover after the last suture


def test_handover_aligns_normal_and_levels_endpoints_then_grasps_below_swage():
    plan, est, tl = make_plan(), some_needle(), tools()
    sub = st.plan_handover(plan, 2, est, tl, st.SubtaskParams())
    needle = moved_needle(sub.steps[0].moves[0], tl["g2"], est)
    assert np.allclose(needle[:3, 2], plan.direction, atol=1e-9)  # normal along the wound
    tip = needle[:3, 3] + R_NEEDLE * needle[:3, 0]
    swage = needle[:3, 3] - R_NEEDLE * needle[:3, 0]
    assert math.isclose(tip[2], swage[2], abs_tol=1e-12)  # endpoints level
    mid, _ = st.arc_point(needle, R_NEEDLE, math.pi / 2)
    assert mid[2] < tip[2]  # the arc hangs below the endpoints
    T_g1 = next(s for s in sub.steps if s.name.startswith("g1 to")).moves[0].T_left_tool
    depth = st.SubtaskParams().handover_grasp_depth_m
    wire = T_g1[:3, 3] - depth * T_g1[:3, 2]  # the wire sits this deep in the jaw
    chord = np.linalg.norm(wire - swage)
    assert math.isclose(2 * R_NEEDLE * math.asin(chord / (2 * R_NEEDLE)), 0.002, rel_tol=1e-6)
    assert wire[2] < swage[2]  # below the swage end
    events = [s.event for s in sub.steps]
    assert events.index("grasp") < events.index("release")  # g1 holds before g2 lets go
    assert "remeasure_at" not in sub.info


def test_handover_grasp_puts_the_wire_deep_in_the_jaw():
    """The wire ends ``handover_grasp_depth_m`` behind the grasp point, along the jaw, so an
    approach that falls short or overshoots by less than that still closes on it."""
    plan, est, tl = make_plan(), some_needle(), tools()
    p = st.SubtaskParams(handover_grasp_depth_m=0.003)
    sub = st.plan_handover_grasp(plan, 2, est, tl, p)
    T_pre, T_g1 = (s.moves[0].T_left_tool for s in sub.steps[:2])
    t = st._arc_angle(est, est.swage) - p.handover_grasp_below_swage_m / R_NEEDLE
    point, tan = st.arc_point(est.T_left_needle, R_NEEDLE, t)
    local = np.linalg.inv(T_g1) @ np.append(point, 1.0)
    assert np.allclose(local[:3], [0.0, 0.0, -0.003], atol=1e-9)
    assert math.isclose(abs(T_g1[:3, 1] @ tan), 1.0, abs_tol=1e-9)  # the wire along the jaw's y
    assert np.allclose(T_g1[:3, 3] - T_pre[:3, 3], p.approach_m * T_g1[:3, 2], atol=1e-12)  # comes in along z
    assert [s.event for s in sub.steps] == ["", "", "grasp", "release", ""]


def test_handover_with_a_remeasure_aligns_first_and_marks_the_grasp_to_replan():
    plan, est, tl = make_plan(), some_needle(), tools()
    p = st.SubtaskParams()
    one = st.plan_handover(plan, 2, est, tl, p)
    two = st.plan_handover(plan, 2, est, tl, p, remeasure=True)
    k = two.info["remeasure_at"]
    assert [m.arm for m in two.steps[0].moves] == ["g2"]  # g1 waits out of the view while measured
    assert np.allclose(two.steps[0].moves[0].T_left_tool, one.steps[0].moves[0].T_left_tool)
    assert two.steps[k].name == "g1 approaches" and two.steps[k + 2].event == "grasp"
    assert np.allclose(two.info["T_g2_est"], tl["g2"])
    # the same grasp as the one-shot plan when the aligned needle is where it was predicted
    g1 = lambda sub: next(s for s in sub.steps if s.name.startswith("g1 to")).moves[0].T_left_tool  # noqa: E731
    assert np.allclose(g1(one), g1(two), atol=1e-12)


def test_handover_disagreement_sees_a_flipped_needle():
    est = some_needle()
    p = st.SubtaskParams()
    assert st.handover_disagreement(est, est, p) == pytest.approx((0.0, 0.0), abs=1e-7)
    flipped = dataclasses.replace(est, normal=-est.normal, tip=est.swage, swage=est.tip)
    d, a = st.handover_disagreement(est, flipped, p)
    assert d > 2 * R_NEEDLE - 0.005  # the grasp points at opposite ends of the arc
    moved = st.carried_estimate(est, np.eye(4), st.translate(np.eye(4), np.array([0.001, 0.0, 0.0])))
    assert st.handover_disagreement(est, moved, p)[0] == pytest.approx(0.001, abs=1e-9)


def test_pre_insertion_tilt_and_standoff():
    plan, est, tl = make_plan(), some_needle(), tools()
    p = st.SubtaskParams()
    sub = st.plan_pre_insertion(plan, 4, est, tl, p)
    needle = moved_needle(sub.steps[0].moves[0], tl["g1"], est)
    tip = needle[:3, 3] + R_NEEDLE * needle[:3, 0]
    assert np.allclose(tip, plan.insertion[3] - [p.standoff_m, 0, 0], atol=1e-9)
    assert math.isclose(angle_between(needle[:3, 3] - tip, [0, 0, 1]), math.radians(20), abs_tol=1e-9)
    assert {m.arm for m in sub.steps[0].moves} == {"g1", "g2"}  # g2 holds the thread meanwhile


def test_thread_sweep_modes():
    plan, tl, p = make_plan(), tools(), st.SubtaskParams()
    s2 = st.plan_thread_sweep(plan, 2, tl, p, "stitch2")
    sweeps = [(s.event, s.arm) for s in s2.steps if s.event.startswith("sweep")]
    assert sweeps == [("sweep_hold", "g1"), ("sweep", "g2")]
    along = [s for s in s2.steps if s.event.startswith("sweep")][0].moves[0].T_left_tool
    tips = along[2, 3] + p.jaw_tip_m * along[2, 2]
    assert tips == pytest.approx(H + p.sweep_tip_clearance_m)  # finger tips just above the top
    assert abs(along[0, 3]) < 1e-12  # down the wound centre
    push = st.plan_thread_sweep(plan, 2, tl, p, "push")
    assert [s.arm for s in push.steps if s.event.startswith("sweep")] == ["g2"]
    assert st.plan_thread_sweep(plan, 2, tl, p, "none").steps == ()
    with pytest.raises(ValueError):
        st.plan_thread_sweep(plan, 2, tl, p, "braid")


def test_subtasks_work_in_a_tilted_camera_frame():
    T = make_T(axis_angle_to_R(normalize(np.array([1.0, 0.2, 0.1])), 2.4), np.array([0.01, 0.3, 0.2]))
    plan = make_plan(T)
    goal = st.insertion_needle_pose(plan, 1, R_NEEDLE, math.radians(20))
    tip = goal[:3, 3] + R_NEEDLE * goal[:3, 0]
    assert np.allclose(tip, plan.insertion[0], atol=1e-12)
    up = T[:3, 2]
    assert math.isclose(angle_between(goal[:3, 3] - tip, up), math.radians(20), abs_tol=1e-9)
