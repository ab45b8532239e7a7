"""Progress for people (``GET /api/progress``): subtasks, the per-suture strip, failures with
what was measured, the clock, human phase names and the plan review."""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np

from console.progress import PHASE_NAMES, ProgressTracker, _recs, plan_review
from core.control import machine as m
from core.suture_plan import PlaneEstimate
from tests.test_api import AUTH, approval, make_client, wait_for


def _progress(c):
    r = c.get("/api/progress")
    assert r.status_code == 200, r.text
    return r.json()


def test_every_phase_has_a_human_name():
    assert set(PHASE_NAMES) == set(m.Phase)
    assert all("_" not in v for v in PHASE_NAMES.values())
    assert PHASE_NAMES[m.Phase.PRE_INSERTION] == "Pre-insertion alignment"


def test_progress_through_approve_takeover_and_skip(tmp_path):
    from tests.console_fakes import FakeRun

    c, run = make_client(tmp_path, FakeRun(step_delay_s=0.01, ticks_per_subtask=4))
    with c:
        s = wait_for(c, lambda s: s["phase"] == "AWAITING_APPROVAL")
        p = _progress(c)
        assert p["phase_name"] == "Waiting for your approval"
        assert [x["state"] for x in p["subtasks"]] == ["not needed", "next", "pending", "pending", "pending"]
        assert [x["state"] for x in p["sutures"]] == ["current", "pending"]
        assert p["review"]["suture"] == 1 and p["review"]["n_sutures"] == 2
        assert p["review"]["changes"]["known"] is False
        assert c.post("/api/approve", json=approval(s), headers=AUTH).status_code == 200
        wait_for(c, lambda s: s["phase"] == "INSERTION")
        p = _progress(c)
        states = {x["phase"]: x["state"] for x in p["subtasks"]}
        assert states["PRE_INSERTION"] == "done" and states["INSERTION"] == "current"
        assert states["THREAD_SWEEP"] == "pending"
        assert p["clock"]["elapsed_s"] > 0 and "after the first suture" in p["clock"]["left_text"]
        r = c.post("/api/takeover", json={"operator": "dr-a"}, headers=AUTH)
        assert r.status_code == 200, r.text
        p = _progress(c)
        assert p["phase_name"] == "Taken over by a person"
        states = {x["phase"]: x["state"] for x in p["subtasks"]}
        assert states["INSERTION"] == "taken over"  # a voluntary take-over: nothing failed
        assert "failed" not in states.values()
        r = c.post("/api/handback", json={"operator": "dr-a", "error_type": "T", "note": "thread caught",
                                          "choice": "skip"}, headers=AUTH)
        assert r.status_code == 200, r.text
        p = _progress(c)
        assert p["sutures"][0]["state"] == "skipped" and p["sutures"][0]["errors"] == ["T"]
        assert p["sutures"][0]["label"] == "skipped T"


def test_failures_carry_measured_values_and_checks():
    tracker = ProgressTracker()
    recs = [
        SimpleNamespace(seq=1, t_s=0.0, t_wall=100.0, kind="trial_start", data={"n_sutures": 2}),
        SimpleNamespace(seq=2, t_s=1.0, t_wall=101.0, kind="approval", data={"suture": 1, "plan_hash": "ab"}),
        SimpleNamespace(seq=3, t_s=9.0, t_wall=109.0, kind="subtask",
                        data={"name": "INSERTION", "suture": 1, "outcome": "bite too shallow",
                              "measured": {"bite_depth_mm": 0.8}}),
        SimpleNamespace(seq=4, t_s=9.0, t_wall=109.0, kind="failure",
                        data={"error_type": "I", "detail": "bite too shallow", "suture": 1, "subtask": "INSERTION"}),
    ]
    state = m.MachineState(phase=m.Phase.FAILED, n_sutures=2, suture=1, failed_phase=m.Phase.INSERTION)
    p = tracker.report(recs, SimpleNamespace(plan=None, plan_hash=""), state, now_s=10.0, now_wall=110.0)
    (f,) = p["failures"]
    assert f["measured"] == {"bite_depth_mm": 0.8} and f["error_name"] == "insertion"
    assert f["subtask_name"] == "Needle insertion" and "depth" in f["check"]
    assert p["sutures"][0]["label"] == "failed I"
    assert {x["phase"]: x["state"] for x in p["subtasks"]}["INSERTION"] == "failed"
    assert p["clock"]["elapsed_s"] == 10.0 and p["clock"]["elapsed_wall_s"] == 10.0


def _plan(shift: float = 0.0):
    ins = np.array([[-0.0045, -0.01, 0.1], [-0.0045, 0.01, 0.1]]) + [0, shift, 0]
    return SimpleNamespace(insertion=ins, extraction=ins + [0.009, 0, 0], width_m=0.009, height_m=0.006,
                           spacing_m=0.02, thread_length_m=0.03, cinch_m=np.array([0.06, 0.03]),
                           top_plane=PlaneEstimate((0.0, 0.0, 0.097), (0.0, 0.0, -1.0), 100, 1e-4),
                           diagnostics=None)


def test_plan_review_numbers_and_changes_since_the_last_approval():
    robot = {"g1": SimpleNamespace(position_left_m=(-0.0045, 0.01, 0.09)), "g2": SimpleNamespace(position_left_m=None)}
    st = SimpleNamespace(plan=_plan(), plan_hash="aa", robot=robot, needle=None)
    tracker = ProgressTracker()
    tracker.observe(st)
    r = plan_review(st, 2, None)
    assert r["width_mm"] == 9.0 and r["height_mm"] == 6.0 and r["bite_span_mm"] == 9.0
    assert r["insertion_depth_mm"] == 3.0  # 3 mm below the fitted top (the normal faces the camera)
    assert r["thread_length_mm"] == 30.0 and r["cinch_mm"] == 30.0
    assert r["arm_travel_mm"] == {"g1": 10.0}
    recs = [SimpleNamespace(seq=1, t_s=0.0, t_wall=0.0, kind="approval", data={"suture": 1, "plan_hash": "aa"})]
    state = m.MachineState(phase=m.Phase.AWAITING_APPROVAL, n_sutures=2, suture=2, plan_hash="bb")
    moved = SimpleNamespace(plan=_plan(0.0005), plan_hash="bb", robot=robot, needle=None)
    rep = tracker.report(recs, moved, state, now_s=1.0, now_wall=time.time())
    ch = rep["review"]["changes"]
    assert ch["known"] and not ch["same"] and ch["insertion_moved_mm"] == 0.5


def test_a_take_over_shows_failed_only_after_a_detected_failure():
    """Taken over after a detected failure: "failed"; after a hand-back (retry) and a new,
    voluntary take-over of the same subtask: "taken over"."""
    from console.progress import subtasks_of

    def rec(seq, kind, **data):
        return SimpleNamespace(seq=seq, t_s=float(seq), t_wall=100.0 + seq, kind=kind, data=data)

    recs = [rec(1, "transition", **{"from": "PRE_INSERTION", "to": "INSERTION", "suture": 1}),
            rec(2, "failure", error_type="I", detail="bite too shallow", suture=1, subtask="INSERTION"),
            rec(3, "transition", **{"from": "INSERTION", "to": "FAILED", "suture": 1}),
            rec(4, "transition", **{"from": "FAILED", "to": "TAKEN_OVER", "suture": 1})]
    taken = m.MachineState(phase=m.Phase.TAKEN_OVER, n_sutures=2, suture=1, failed_phase=m.Phase.INSERTION)
    state = lambda rs: {x["phase"]: x["state"] for x in subtasks_of(_recs(rs), taken, 10.0)}["INSERTION"]  # noqa: E731
    assert state(recs) == "failed"
    recs += [rec(5, "handback", error_type="I", note="", choice="retry"),
             rec(6, "transition", **{"from": "TAKEN_OVER", "to": "AWAITING_APPROVAL", "suture": 1}),
             rec(7, "transition", **{"from": "AWAITING_APPROVAL", "to": "INSERTION", "suture": 1}),
             rec(8, "transition", **{"from": "INSERTION", "to": "TAKEN_OVER", "suture": 1})]
    assert state(recs) == "taken over"
    assert state(recs[:6] + [rec(8, "transition", **{"from": "AWAITING_APPROVAL", "to": "TAKEN_OVER",
                                                     "suture": 1})]) == "taken over"  # taken over while waiting


def test_a_review_marks_its_subtask_as_waiting_for_the_surgeon():
    from console.progress import subtasks_of

    review = m.MachineState(phase=m.Phase.REVIEW, n_sutures=2, suture=1, review_phase=m.Phase.PRE_INSERTION)
    paused = m.MachineState(phase=m.Phase.PAUSED, n_sutures=2, suture=1, review_phase=m.Phase.PRE_INSERTION,
                            interrupted=m.Phase.REVIEW)
    for state in (review, paused):
        rows = {x["phase"]: x["state"] for x in subtasks_of([], state, 1.0)}
        assert rows == {"HANDOVER": "not needed", "PRE_INSERTION": "review", "INSERTION": "pending",
                        "THREAD_SWEEP": "pending", "EXTRACTION": "pending"}
