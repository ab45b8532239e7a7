"""`stitch bench needle`'s figures: by pose kind, with redraws and without (every first draw)."""

import math

import pytest

from console.commands import bench_needle as bn


def _row(scene, kind, *, first, kept, success, tip=0.5):
    return {"scene": scene, "kind": kind, "first_draw": first, "kept": kept, "success": success,
            "n_measurements": 10, "n_first": 10,
            "found": True, "quality": "good", "tip": tip, "swage": 0.5, "center": 0.3, "normal": 1.0,
            "estimate_s": 1.0, "estimate_cpu_s": 1.0, "latency_s": math.nan, "visible_share": 0.9,
            "radius_mm": 12.0, "distance_mm": 300.0, "baseline_mm": 60.0, "lighting": 1.0, "specularity": 0.5,
            "measurements_ms": [100.0], "stages_ms": [{"segment": 50.0}], "timings_ms": {"ekf": 1.0}}


def test_hidden_first_draws_count_without_redraws_and_are_replaced_with_them():
    rows = [
        _row(0, "trial_pre_insertion", first=True, kept=True, success=True, tip=0.2),
        # scene 1: the first draw was hidden and failed; its redraw succeeded
        _row(1, "trial_pre_insertion", first=True, kept=False, success=False, tip=6.0),
        _row(1, "trial_pre_insertion", first=False, kept=True, success=True, tip=0.4),
        _row(2, "held", first=True, kept=True, success=False, tip=3.0),
    ]
    s = bn._summary(rows)
    assert s["n"] == 3 and s["success_rate"] == pytest.approx(2 / 3, abs=1e-4)
    assert s["no_redraw"]["n"] == 3 and s["no_redraw"]["success_rate"] == pytest.approx(1 / 3, abs=1e-4)
    assert s["no_redraw"]["hidden_first_draws"] == 1
    trial = s["by_pose"]["trial_pre_insertion"]
    assert trial["n"] == 2 and trial["success_rate"] == 1.0
    assert trial["no_redraw"]["success_rate"] == 0.5 and trial["no_redraw"]["tip_error_mm"]["median"] == 3.1
    assert s["by_pose"]["held"]["no_redraw"]["success_rate"] == 0.0
    assert list(s["by_pose"]) == ["trial_pre_insertion", "held"]  # in the order drawn
    assert len(s["scenes"]) == 4  # every scored draw is in the JSON, flagged


def test_pose_kinds_are_parsed_and_checked():
    known = ("held", "trial_handover")
    assert bn.pose_kinds("all", known) == known
    assert bn.pose_kinds(" trial_handover ", known) == ("trial_handover",)
    with pytest.raises(bn.UserError, match="unknown upside"):
        bn.pose_kinds("held,upside", known)


@pytest.mark.slow
def test_a_tiny_bench_reports_the_trials_poses_by_kind(tmp_path):
    import json

    from console.cli import main

    out = tmp_path / "n.json"
    assert main(["bench", "needle", "--scenarios", "2", "--configs", "stitch1", "--camera-fps", "0",
                 "--workers", "1", "--poses", "trial_pre_insertion,trial_handover", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["poses"] == ["trial_pre_insertion", "trial_handover"] and "redraw_rule" in d
    s = d["configs"]["stitch1"]
    assert set(s["by_pose"]) == {"trial_pre_insertion", "trial_handover"}
    for p in s["by_pose"].values():
        assert p["n"] == 1 and p["no_redraw"]["n"] == 1
    scenes = s["scenes"]
    pre, handover = [x for x in scenes if x["first_draw"]]
    assert pre["suture"] in (1, 2) and handover["suture"] == 2  # the first handover opens suture 2
    # each estimated with the trial's own cue: g2 holds the tip at the handover, g1 the swage
    # end at suture 2's pre-insertion, and the first estimate has none
    assert handover["held"] == "tip" and pre["held"] == ("" if pre["suture"] == 1 else "swage")
    assert all(x["first_draw"] or x["kept"] for x in scenes)
