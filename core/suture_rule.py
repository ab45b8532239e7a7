"""The suture placement rule, shared by the planner and the simulator's ground truth.

n sutures are spaced evenly along a wound of length L: spacing s = L / n, the first at s / 2
from the start of the centre line (a margin of s / 2 at either end). Each running-suture loop
consumes a thread length d = W + H + sqrt(W^2 + s^2): across the tissue between the insertion
and extraction points (W), up and over the top (H / 2 each way) and diagonally across the
wound to the next insertion point. Cinching after suture i (1-based) pulls
``D_i = n * d - (i - 1) * d`` (the paper's Eq. 1).
"""

from __future__ import annotations

import math

import numpy as np

from core.geometry import Array


def suture_spacing(length_m: float, n: int) -> float:
    if n < 1:
        raise ValueError(f"need at least one suture, got {n}")
    return length_m / n


def suture_offsets(length_m: float, n: int) -> Array:
    """(n,) distances of the suture positions from the start of the centre line."""
    s = suture_spacing(length_m, n)
    return s / 2.0 + s * np.arange(n)


def thread_length_per_suture(spacing_m: float, width_m: float, height_m: float) -> float:
    """d: thread one running-suture loop consumes."""
    return width_m + height_m + math.hypot(width_m, spacing_m)


def cinch_distance(n: int, i: int, d: float) -> float:
    """D_i = n*d - (i-1)*d, the thread pulled when cinching suture i (1-based) of n."""
    if not 1 <= i <= n:
        raise ValueError(f"suture index {i} outside 1..{n}")
    return n * d - (i - 1) * d
