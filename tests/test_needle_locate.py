"""Where the first measurement looks: boxes grown only as far as the needle can reach."""

from __future__ import annotations

import core.needle.pipeline as pl


def test_a_box_grows_only_by_what_the_needle_can_still_span():
    shape = (960, 1280)
    margins = 2 * 20
    r = 60.0  # needle radius, px; the whole needle spans at most 2.4 r = 144 px
    # seen 40 x 30 px (plus margins): a jaw may hide the rest, so a full radius each way
    assert pl._grown_to_span((500, 400, 580, 470), r, 2.4 * r, margins, shape) == (440, 340, 640, 530)
    # seen 130 px wide: at most 14 px more of needle on either side; 30 px high: a full radius
    assert pl._grown_to_span((500, 400, 670, 470), r, 2.4 * r, margins, shape) == (486, 340, 684, 530)
    # seen across its whole span: no growth; and never past the image
    assert pl._grown_to_span((0, 0, 200, 200), r, 2.4 * r, margins, shape) == (0, 0, 200, 200)
    assert pl._grown_to_span((1200, 900, 1280, 960), r, 2.4 * r, margins, shape) == (1140, 840, 1280, 960)
