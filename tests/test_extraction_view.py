"""A needle not seen at the extraction: the insertion's estimate carried to where g1 let go of
it stands in, weak, for the surgeon to confirm (never ground truth)."""

import pytest

from core.control import machine as m
from core.control.machine import Phase
from core.control.ports import NeedleReading
from core.needle.pose import NeedleNotFound
from test_trial import TruthPerception, new_run


class BlindAtExtraction(TruthPerception):
    """The stand-in perception, except that it sees no needle at the extraction."""

    def needle(self, frames, config, rng, cancelled=lambda: False, held=None, more=None):
        if self.run.state.phase is Phase.EXTRACTION:
            return NeedleReading(NeedleNotFound("no needle in view"), 1, 0.0)
        return super().needle(frames, config, rng, cancelled, held)


@pytest.mark.slow
def test_an_unseen_needle_at_extraction_is_grasped_where_the_insertion_left_it_once_confirmed():
    run = new_run(perception=BlindAtExtraction())
    while not run.finished:  # the surgeon confirms each review (the scripted one would take over)
        if run.state.phase is Phase.REVIEW:
            run.controller.submit(m.Accept("ann"))
        else:
            run.step()
    evs = run.events
    reviews = [e for e in evs if e.kind == "review" and e.data["subtask"] == "EXTRACTION"]
    assert reviews and "not seen at the extraction" in reviews[0].data["reason"]
    assert "where the insertion left it" in reviews[0].data["reason"]
    # confirmed as it is (not seen), the carried estimate drives the grasp: it holds
    assert [e.data["success"] for e in evs if e.kind == "needle_estimate" and e.data["subtask"] == "EXTRACTION"][0] \
        is False
    ext = [e for e in evs if e.kind == "subtask" and e.data["name"] == "EXTRACTION"]
    assert ext and all(e.data["outcome"] == "ok" for e in ext)
    assert evs[-1].data["sutures"] == 2


def test_without_the_review_an_unseen_needle_still_fails_the_extraction():
    run = new_run("no-ekf", perception=BlindAtExtraction())
    evs = run.run_to_end()
    fail = next(e for e in evs if e.kind == "failure")
    assert fail.data["subtask"] == "EXTRACTION" and "no needle estimate" in fail.data["detail"]
