"""Reach: a cinch pull beyond g2's reach is finished by regrasps of the thread, predicted at
planning; the thread physics of a regrasp (catch, draw, slack, release)."""

import dataclasses

import numpy as np
import pytest

from core.control import subtasks as st
from core.control.machine import Phase
from core.control.reach import check_plan, predict
from core.control.workspace import Reach, Workspace
from core.geometry import make_T, normalize
from core.sim import thread_draw as td
from core.sim.trial import TRIAL_ARM_CONFIG, build_sim
from core.sim.world_state import Bite
from test_physics import world0
from test_subtasks import make_plan
from test_trial import SCENARIO, new_run

LO, HI = TRIAL_ARM_CONFIG.workspace_min, TRIAL_ARM_CONFIG.workspace_max
FULL = Workspace({"g1": LO, "g2": LO}, {"g1": HI, "g2": HI})


def _reach_and_plan(n: int):
    sim = build_sim(dataclasses.replace(SCENARIO, wound=dataclasses.replace(SCENARIO.wound, sutures=n)), 0,
                    corrections=None)
    plan = make_plan(sim.camera.rig.T_left_world, n)
    return Reach({a: sim.robot.T_left_base(a) for a in ("g1", "g2")}, FULL), plan


def test_workspace_extent_is_where_the_ray_leaves_the_shrunk_box():
    ws = Workspace({"a": (-0.1, -0.1, -0.1)}, {"a": (0.1, 0.1, 0.1)}, margin_m=0.01)
    assert ws.extent("a", np.zeros(3), np.array([1.0, 0, 0])) == pytest.approx(0.09, abs=2e-6)
    u = normalize(np.array([1.0, 1.0, 0]))
    assert ws.extent("a", np.zeros(3), u) == pytest.approx(0.09 * np.sqrt(2), abs=2e-6)
    assert ws.extent("a", np.array([0.095, 0, 0]), np.array([-1.0, 0, 0])) == 0.0  # starts outside the margin
    end = 0.05 * np.ones(3) + ws.extent("a", 0.05 * np.ones(3), u) * u
    assert ws.outside("a", end) == 0.0


def test_the_plan_check_predicts_regrasps_where_the_pull_leaves_g2s_reach():
    reach, plan = _reach_and_plan(8)
    preds = [predict(plan, i, reach, 0.0127, _tools(plan)) for i in range(1, 9)]
    assert all(p.refusal is None for p in preds), [p.refusal for p in preds]
    # D_1 = 8 d is the longest pull: beyond g2's reach, finished by g1; the last ones are short
    assert preds[0].regrasps >= 1 and preds[0].g2_pull_m < plan.cinch_m[0]
    assert preds[-1].regrasps == 0 and preds[-1].g2_pull_m == pytest.approx(plan.cinch_m[-1])
    assert [p.regrasps for p in preds] == sorted((p.regrasps for p in preds), reverse=True)


def test_a_pull_no_regrasp_can_finish_is_refused_at_planning():
    reach, plan = _reach_and_plan(8)
    # the strokes capped: the cinch beyond g2's reach cannot be finished, refused with the reason
    p = st.SubtaskParams(regrasp_max=0)
    refused = check_plan(plan, reach.T_left_base, FULL, p, radius_m=0.0127, tools=_tools(plan))
    assert 1 in refused and refused[1].phase is Phase.EXTRACTION and refused[1].error_type == "T"
    assert "cinch pull" in refused[1].reason and "regrasps" in refused[1].reason


def _tools(plan):
    from core.control.reach import _default_tools

    return _default_tools(plan)


# --- thread physics of a regrasp --------------------------------------------------------------


def _drawing(exit_=np.array([0.005, 0.0, 0.005]), swage_at=np.array([0.005, 0.10, 0.105])):
    """A world whose needle came out and is held by g2 with its swage at ``swage_at``."""
    w = world0()
    T_needle = w.needle.T_world_needle.copy()
    T_needle[:3, 3] += swage_at - w.needle.swage
    from core.sim.world_state import with_needle_pose

    w = with_needle_pose(w, T_needle)
    w = dataclasses.replace(w, holder="g2", T_tool_needle=np.eye(4),
                            bite=Bite(1, np.array([-0.005, 0.0, 0.005]), exit_, True))
    return td.start_draw(w, w.needle.swage)


def _jaw_across(point, along):
    """A jaw closing on a thread running along ``along`` at ``point`` (thread 3 mm deep)."""
    T = st.grasp_pose(point, along, np.array([0.0, 0.0, -1.0]))
    return T @ make_T(np.eye(3), np.array([0.0, 0.0, 0.003]))


def test_a_regrasp_catches_the_taut_thread_and_draws_what_it_pulls():
    w = _drawing()
    d = w.draw
    u = normalize(d.taut_end - d.exit)
    T = _jaw_across(d.exit + 0.006 * u, u)
    w2, why = td.grasp_thread(w, "g1", T)
    assert why == "" and w2.draw.grip == "g1"
    assert w2.draw.grip_out_m == pytest.approx(0.006, abs=1e-4)
    # pulling along the thread draws every mm; the needle's translation draws no more
    g2 = make_T(np.eye(3), w.needle.swage)
    w3, why = td.pull(w2, {"g1": st.translate(T, 0.030 * u), "g2": g2})
    assert why == "" and w3.draw.drawn_m == pytest.approx(0.030, abs=1e-4)
    w4 = td.release_thread(w3, "g1")
    assert w4.draw.grip == "" and w4.draw.strokes == 1
    w5, _ = td.pull(w4, {"g1": T, "g2": g2})  # g1 let go and went back: nothing drawn
    assert w5.draw.drawn_m == pytest.approx(w3.draw.drawn_m)
    _, drawn, strokes = td.finish_draw(w5)
    assert drawn == pytest.approx(0.030, abs=1e-4) and strokes == 1


def test_a_regrasp_beside_the_thread_misses_and_a_pull_past_the_slack_fails():
    w = _drawing()
    d = w.draw
    u = normalize(d.taut_end - d.exit)
    across = normalize(np.cross(u, [0.0, 0.0, 1.0]))
    T = _jaw_across(d.exit + 0.006 * u + 0.003 * across, u)  # 3 mm off: beyond the 2 mm half opening
    _, why = td.grasp_thread(w, "g1", T)
    assert "outside the jaw" in why
    T = _jaw_across(d.exit + 0.006 * u, u)
    w2, _ = td.grasp_thread(w, "g1", T)
    # pulled beyond the needle by more than the slack left: taut between the jaws
    far = st.translate(T, w.needle.swage - d.exit + (w2.draw.grip_slack_m + 0.01) * u)
    _, why = td.pull(w2, {"g1": far, "g2": make_T(np.eye(3), w.needle.swage)})
    assert "taut between g1 and the needle" in why


@pytest.mark.slow
def test_a_pull_beyond_reach_completes_with_the_regrasps_the_plan_check_predicted():
    sc = dataclasses.replace(SCENARIO, wound=dataclasses.replace(SCENARIO.wound, sutures=8))
    run = new_run(scenario=sc)
    for _ in range(200):
        run.step()
        if any(e.kind == "suture_done" for e in run.events) or run.finished:
            break
    check = next(e for e in run.events if e.kind == "plan_check")
    assert check.data["refused"] == [] and check.data["regrasps"]["1"] >= 1
    ext = next(e for e in run.events if e.kind == "subtask" and e.data["name"] == "EXTRACTION")
    assert ext.data["outcome"] == "ok"
    assert ext.data["measured"]["regrasps"] == check.data["regrasps"]["1"]
    assert ext.data["measured"]["pull_mm"] >= 0.9 * 1000 * run.controller.plan.cinch_m[0]
    done = next(e for e in run.events if e.kind == "suture_done")
    assert done.data["success"] and done.data["closed"]
    assert not any(e.kind == "failure" for e in run.events)  # the robot refused nothing either
