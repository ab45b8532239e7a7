"""Table I metrics on hand-written event lists."""

import pytest

from core.events import Event, event
from core.metrics import table_row, summarize_trial


def trial(n_ok: int, closed: int, failure: str | None, corrected: str | None = None,
          estimates: tuple[float, ...] = (), dur: float = 30.0) -> list[Event]:
    evs = [event(0.0, "trial_start", config="x", seed=0, n_sutures=6)]
    t = 0.0
    for i in range(1, n_ok + 1):
        if corrected and i == 2:
            evs += [event(t, "failure", error_type=corrected, detail="", suture=i, subtask="INSERTION"),
                    event(t, "takeover", operator="s", phase="INSERTION", suture=i),
                    event(t, "handback", operator="s", error_type=corrected, note="", choice="skip")]
        t += dur
        evs.append(event(t, "suture_done", index=i, success=True, closed=i <= closed, duration_s=dur))
    for err in estimates:
        evs.append(event(t, "needle_estimate", config="stitch2", subtask="EXTRACTION", suture=1,
                         success=err >= 0, n_measurements=10, compute_s=4.0,
                         truth={} if err < 0 else {"center_err_mm": 0.5, "tip_err_mm": err,
                                                   "swage_err_mm": 0.5, "normal_err_deg": 1.0}))
    if failure:
        evs.append(event(t, "failure", error_type=failure, detail="", suture=n_ok + 1, subtask="EXTRACTION"))
    evs.append(event(t, "trial_end", sutures=n_ok, reason=""))
    return evs


def test_table_row_counts_and_rates():
    trials = [trial(6, 6, None), trial(3, 2, "T"), trial(4, 3, "I", estimates=(0.5, 5.0, -1.0, 1.0))]
    row = table_row(trials)
    assert row["trials"] == 3
    assert row["avg_sutures"] == pytest.approx(13 / 3)
    assert row["std_sutures"] == pytest.approx(1.5275, abs=1e-3)  # sample std of 6, 3, 4
    assert row["single_suture_success_rate"] == pytest.approx(100 * 13 / 15)
    assert row["closure_rate"] == pytest.approx(100 * 11 / 18)
    assert row["errors"] == {"A": 0, "T": 1, "I": 1, "M": 0, "total": 2}
    assert row["needle_estimate_success_rate"] == pytest.approx(50.0)  # 0.5 and 1.0 pass
    assert row["mean_time_per_suture_s"] == pytest.approx(30.0)
    assert row["sutures_histogram"][6] == 1 and row["sutures_histogram"][3] == 1


def test_corrected_failures_are_not_errors():
    s = summarize_trial(trial(6, 6, None, corrected="A"))
    assert s.failures == () and s.corrected == 1 and s.sutures == 6
    row = table_row([trial(6, 6, None, corrected="M")] * 2)
    assert row["single_suture_success_rate"] == 100.0 and row["errors"]["total"] == 0


def test_handback_end_keeps_the_failure():
    evs = trial(2, 2, "M")[:-1] + [event(9.0, "takeover", operator="a", phase="EXTRACTION", suture=3),
                                   event(9.0, "handback", operator="a", error_type="M", note="",
                                         choice="end"),
                                   event(9.0, "trial_end", sutures=2, reason="")]
    assert summarize_trial(evs).failures == ("M",)


def test_empty_input_gives_zeros_not_nan():
    row = table_row([])
    assert row["trials"] == 0 and row["avg_sutures"] == 0.0 and row["closure_rate"] == 0.0


def test_event_round_trip_and_validation():
    e = event(1.5, "approval", operator="ann", plan_hash="h", suture=1)
    assert Event.from_dict(e.to_dict()) == e
    with pytest.raises(ValueError):
        event(1.0, "nonsense")
    with pytest.raises(ValueError):
        event(float("nan"), "pause", source="x", phase="IDLE")
    with pytest.raises(ValueError):
        event(1.0, "failure", error_type="A", detail=float("inf"))


def _takeover(t, suture, typed, choice="retry", subtask="INSERTION"):
    return [event(t, "takeover", operator="dr-a", phase=subtask, suture=suture),
            event(t, "handback", operator="dr-a", error_type=typed, note="", choice=choice)]


def test_surgeon_take_overs_are_interventions_with_their_typed_errors():
    """Three take-overs typed I, A and T and one automatic failure: all four count."""
    evs = [event(0.0, "trial_start", config="x", seed=0, n_sutures=6)]
    evs.append(event(1.0, "suture_done", index=1, success=True, closed=True, duration_s=30.0))
    evs += _takeover(2.0, 2, "I")
    evs.append(event(3.0, "suture_done", index=2, success=True, closed=True, duration_s=30.0))
    evs += _takeover(4.0, 3, "A") + _takeover(5.0, 3, "T", subtask="THREAD_SWEEP")
    evs.append(event(6.0, "failure", error_type="M", detail="", suture=3, subtask="EXTRACTION"))
    evs += _takeover(7.0, 3, "M", choice="done", subtask="EXTRACTION")
    evs.append(event(8.0, "suture_done", index=3, success=True, closed=True, duration_s=30.0))
    evs.append(event(9.0, "trial_end", sutures=3, reason=""))
    ivs = summarize_trial(evs).interventions
    assert [(iv.error_type, iv.typed_by) for iv in ivs] == [("I", "surgeon"), ("A", "surgeon"),
                                                              ("T", "surgeon"), ("M", "automatic")]
    whole = table_row([evs])
    assert whole["corrections"] == 4 and whole["errors"]["total"] == 0 and whole["avg_sutures"] == 3
    auto = table_row([evs], corrections=0)  # the autonomous row ends at the first take-over
    assert auto["avg_sutures"] == 1 and auto["errors"] == {"A": 0, "T": 0, "I": 1, "M": 0, "total": 1}
    assert auto["errors_by"]["surgeon"]["I"] == 1 and auto["single_suture_success_rate"] == 50.0
    plus1 = table_row([evs], corrections=1)
    assert plus1["avg_sutures"] == 2 and plus1["errors"]["A"] == 1 and plus1["corrections"] == 1
    plus3 = table_row([evs], corrections=3)
    assert plus3["avg_sutures"] == 2 and plus3["errors"]["M"] == 1 and plus3["errors_by"]["automatic"]["M"] == 1
    assert table_row([evs], corrections=4) ["avg_sutures"] == 3
    from core.metrics import paper_rows

    assert list(paper_rows([evs])) == ["autonomous", "+1", "+2"]


def test_a_skipped_suture_is_not_a_success():
    evs = [event(0.0, "trial_start", config="x", seed=0, n_sutures=2),
           *_takeover(1.0, 1, "", choice="skip"),
           event(1.0, "suture_done", index=1, success=False, closed=False, skipped=True, duration_s=0.0),
           event(2.0, "suture_done", index=2, success=True, closed=True, duration_s=30.0),
           event(2.0, "trial_end", sutures=1, reason="")]
    row = table_row([evs])
    assert row["avg_sutures"] == 1 and row["skipped"] == 1 and row["corrections"] == 1
    assert row["errors"]["total"] == 0 and row["closure_rate"] == 50.0


def _grasp(subtask: str, suture: int, found: bool, outcome: str, fail: str | None = None) -> list[Event]:
    evs = [event(0.0, "needle_estimate", config="stitch2", subtask=subtask, suture=suture, success=found,
                 n_measurements=10, compute_s=1.0, truth={}),
           event(0.0, "subtask", name=subtask, suture=suture, outcome=outcome, duration_s=1.0, measured={})]
    if fail:
        evs.append(event(0.0, "failure", error_type=fail, detail=outcome, suture=suture, subtask=subtask))
    return evs


def test_estimate_success_by_the_grasp_it_drove():
    from core.metrics import grasp_estimates

    evs = (_grasp("EXTRACTION", 1, True, "ok")
           + _grasp("HANDOVER", 2, True, "handover grasp missed (x)", "M")
           + _grasp("EXTRACTION", 2, True, "thread caught on g2", "T")  # the grasp held
           # superseded by a re-measure: only the last estimate drove the grasp
           + [event(0.0, "needle_estimate", config="stitch2", subtask="EXTRACTION", suture=3, success=True,
                    n_measurements=10, compute_s=1.0, truth={})]
           + _grasp("EXTRACTION", 3, True, "extraction grasp missed (x)", "M")
           # a pre-insertion estimate drives no grasp
           + _grasp("PRE_INSERTION", 4, True, "ok"))
    assert grasp_estimates(evs) == (4, 2)
    none = [event(0.0, "needle_estimate", config="stitch2", subtask="HANDOVER", suture=2, success=False,
                  n_measurements=10, compute_s=1.0, truth={}),
            event(0.0, "failure", error_type="M", detail="no needle estimate (no needle in view)", suture=2,
                  subtask="HANDOVER")]
    assert grasp_estimates(evs + none) == (5, 2)  # no needle found: the grasp failed before it began
    # a subtask the robot refused mid-way drove no grasp
    refused = [event(0.0, "needle_estimate", config="stitch2", subtask="EXTRACTION", suture=1, success=True,
                     n_measurements=10, compute_s=1.0, truth={}),
               event(0.0, "failure", error_type="T", detail="the robot refused 'cinch'", suture=1,
                     subtask="EXTRACTION", cause="robot_refused")]
    assert grasp_estimates(refused) == (0, 0)
    row = table_row([[event(0.0, "trial_start", n_sutures=6)] + refused + [event(0.0, "trial_end", sutures=0)]])
    assert row["refused"] == 1 and row["errors"]["T"] == 1 and row["needle_estimate_success_rate_by_grasp"] is None


def test_bootstrap_intervals_contain_the_figure_and_are_seeded():
    from core.metrics import bootstrap_intervals

    trials = [trial(6, 6, None), trial(3, 2, "T"), trial(4, 3, "I"), trial(5, 5, "M"), trial(2, 1, "A")]
    row = table_row(trials)
    ci = bootstrap_intervals(trials, seed=1)
    assert ci == bootstrap_intervals(trials, seed=1)
    for k in ("avg_sutures", "single_suture_success_rate", "closure_rate"):
        lo, hi = ci[k]
        assert lo <= row[k] <= hi and lo < hi
    assert ci["mean_time_per_suture_s"] == [30.0, 30.0]
    assert ci["needle_estimate_success_rate"] is None  # no estimates at all
    same = bootstrap_intervals([trial(6, 6, None)] * 4)
    assert same["avg_sutures"] == [6.0, 6.0]


def test_a_missed_grasp_that_ends_the_row_still_fails_its_estimate():
    evs = ([event(0.0, "trial_start", n_sutures=6)] + _grasp("HANDOVER", 2, True, "handover grasp missed (x)", "M")
           + [event(0.0, "trial_end", sutures=1)])
    assert table_row([evs], corrections=0)["needle_estimate_success_rate_by_grasp"] == 0.0
    assert table_row([evs])["needle_estimate_success_rate_by_grasp"] == 0.0
    nothing = ([event(0.0, "trial_start", n_sutures=6),
                event(0.0, "needle_estimate", config="stitch2", subtask="EXTRACTION", suture=1, success=False,
                      n_measurements=10, compute_s=1.0, truth={}),
                event(0.0, "failure", error_type="M", detail="no needle estimate (x)", suture=1,
                      subtask="EXTRACTION"), event(0.0, "trial_end", sutures=0)])
    assert table_row([nothing], corrections=0)["needle_estimate_success_rate_by_grasp"] == 0.0


def test_a_failure_pending_at_a_crash_is_not_merged_with_the_next_runs_take_over():
    """Failure I at suture 2, the console killed, the trial continued in a new run, then the
    surgeon takes over at suture 3 typing T: two interventions, the I one uncorrected."""
    first = [event(0.0, "trial_start", config="stitch2", seed=0, n_sutures=4),
             event(1.0, "suture_done", index=1, success=True, closed=True, duration_s=30.0),
             event(2.0, "failure", error_type="I", detail="", suture=2, subtask="INSERTION")]  # then killed
    second = [event(3.0, "trial_continue", config="stitch2", seed=0, n_sutures=4, suture=3),
              *_takeover(4.0, 3, "T", subtask="THREAD_SWEEP"),
              event(5.0, "suture_done", index=3, success=True, closed=True, duration_s=30.0),
              event(6.0, "trial_end", sutures=1, reason="")]
    ivs = summarize_trial(first + second).interventions
    assert [(iv.error_type, iv.typed_by, iv.suture, iv.corrected) for iv in ivs] == [
        ("I", "automatic", 2, False), ("T", "surgeon", 3, True)]
    whole = table_row([first + second])
    assert whole["errors"]["I"] == 1 and whole["corrections"] == 1 and whole["avg_sutures"] == 2
    assert whole["corrections_by"]["surgeon"]["T"] == 1
    # without the boundary the two would be one take-over of the failure, retyped T
    merged = summarize_trial(first + second[1:]).interventions
    assert [(iv.error_type, iv.suture) for iv in merged] == [("T", 2)]
    # a take-over nobody handed back before the crash also ends there
    open_ = first[:2] + [event(2.0, "takeover", operator="dr-a", phase="INSERTION", suture=2)] + second
    assert [(iv.error_type, iv.corrected) for iv in summarize_trial(open_).interventions] == [("", False),
                                                                                              ("T", True)]


def test_corrections_and_review_decisions_by_type_and_who_typed_them():
    evs = [event(0.0, "trial_start", config="x", seed=0, n_sutures=3),
           event(1.0, "review", subtask="PRE_INSERTION", suture=1, reason="weak", quality="weak",
                 confidence=0.1, tip_3sigma_mm=1.0),
           event(1.0, "review_decision", operator="a", decision="remeasure", subtask="PRE_INSERTION", suture=1),
           event(1.5, "review", subtask="PRE_INSERTION", suture=1, reason="weak", quality="weak",
                 confidence=0.1, tip_3sigma_mm=1.0),
           event(1.5, "review_decision", operator="a", decision="accept", subtask="PRE_INSERTION", suture=1),
           event(2.0, "suture_done", index=1, success=True, closed=True, duration_s=30.0),
           event(2.5, "review", subtask="EXTRACTION", suture=2, reason="weak", quality="weak",
                 confidence=0.1, tip_3sigma_mm=1.0),
           *_takeover(3.0, 2, "", subtask="EXTRACTION"),  # taken over at the review, no type given
           event(4.0, "failure", error_type="M", detail="", suture=2, subtask="HANDOVER"),
           *_takeover(4.0, 2, "A", choice="done", subtask="HANDOVER"),  # retyped by the surgeon
           event(5.0, "failure", error_type="T", detail="", suture=3, subtask="THREAD_SWEEP"),
           *_takeover(5.0, 3, "T", subtask="THREAD_SWEEP"),
           event(6.0, "trial_end", sutures=1, reason="")]
    row = table_row([evs])
    assert row["corrections"] == 3 and row["errors"]["total"] == 0
    assert row["corrections_by"] == {"automatic": {"A": 0, "T": 1, "I": 0, "M": 0, "none": 0},
                                     "surgeon": {"A": 1, "T": 0, "I": 0, "M": 0, "none": 1}}
    assert row["review_decisions"] == {"remeasure": 1, "accept": 1, "takeover": 1}
    assert [iv["error_type"] for iv in row["per_trial"][0]["interventions"]] == ["", "A", "T"]
    auto = table_row([evs], corrections=0)  # up to the review's take-over, which is in the row
    assert auto["review_decisions"] == {"remeasure": 1, "accept": 1, "takeover": 1}
    assert auto["corrections"] == 0 and auto["per_trial"][0]["interventions"][0]["corrected"] is False
    plus1 = table_row([evs], corrections=1)  # up to the failure M retyped A: an error of the row
    assert plus1["corrections_by"]["surgeon"]["none"] == 1 and plus1["errors_by"]["surgeon"]["A"] == 1
