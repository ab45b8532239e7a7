"""The shared suture placement rule and the paper's cinching equation."""

import math

import numpy as np
import pytest

from core.suture_rule import (
    cinch_distance,
    suture_offsets,
    suture_spacing,
    thread_length_per_suture,
)


def test_offsets_even_with_half_spacing_margin():
    off = suture_offsets(0.070, 6)
    s = suture_spacing(0.070, 6)
    assert np.allclose(np.diff(off), s)
    assert np.isclose(off[0], s / 2) and np.isclose(0.070 - off[-1], s / 2)


def test_cinch_distance_is_paper_equation():
    d = thread_length_per_suture(0.070 / 6, 0.009, 0.010)
    assert math.isclose(d, 0.009 + 0.010 + math.hypot(0.009, 0.070 / 6))
    assert [cinch_distance(6, i, d) for i in (1, 6)] == pytest.approx([6 * d, d])
    with pytest.raises(ValueError):
        cinch_distance(6, 7, d)
    with pytest.raises(ValueError):
        suture_offsets(0.07, 0)
