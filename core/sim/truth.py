"""Ground truth of a simulated frame, in the LEFT camera frame (metres): what perception is
scored against (and never reads).

The suture plan follows the paper's rule (``core.suture_rule``): n positions evenly spaced
on the wound centre line at the ridge top; the insertion point is the position offset by
half the wound width across the wound (to the -x wall) and half the height down, so it sits
at mid-height on the wound boundary; the extraction point is the mirror image on the +x wall.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.geometry import Array, rotate_vectors, transform_points
from core.sim.scene import Needle, Wound
from core.suture_rule import suture_offsets, suture_spacing, thread_length_per_suture


@dataclass(frozen=True)
class NeedleTruth:
    """The needle circle: centre (3,), unit normal (3,), radius, tip and swage ends (3,)."""

    center: Array
    normal: Array
    radius: float
    tip: Array
    swage: Array
    arc_rad: float
    T_left_needle: Array


@dataclass(frozen=True)
class WoundTruth:
    """Wound geometry: centre line (2, 3) on the ridge top, W, H, L, and the two planes.

    ``x_across`` is the unit wound width direction (world +x), ``up`` the pad normal.
    """

    centreline: Array
    width: float
    height: float
    length: float
    top_point: Array
    top_normal: Array
    pad_point: Array
    pad_normal: Array
    x_across: Array


@dataclass(frozen=True)
class PlanTruth:
    """The ground-truth suture plan: (n, 3) positions, insertion and extraction points."""

    positions: Array
    insertion: Array
    extraction: Array
    spacing: float
    thread_length: float  # d, thread consumed per running-suture loop


def needle_truth(needle: Needle, T_left_world: Array) -> NeedleTruth:
    T = T_left_world @ needle.T_world_needle
    return NeedleTruth(
        center=T[:3, 3].copy(),
        normal=T[:3, 2].copy(),
        radius=needle.radius_m,
        tip=transform_points(T_left_world, needle.tip),
        swage=transform_points(T_left_world, needle.swage),
        arc_rad=needle.arc_rad,
        T_left_needle=T,
    )


def wound_truth(wound: Wound, T_left_world: Array) -> WoundTruth:
    up = np.array([0.0, 0.0, 1.0])
    return WoundTruth(
        centreline=transform_points(T_left_world, wound.centreline_world),
        width=wound.width_m,
        height=wound.height_m,
        length=wound.length_m,
        top_point=transform_points(T_left_world, np.array([0.0, 0.0, wound.height_m])),
        top_normal=rotate_vectors(T_left_world, up),
        pad_point=transform_points(T_left_world, np.zeros(3)),
        pad_normal=rotate_vectors(T_left_world, up),
        x_across=rotate_vectors(T_left_world, np.array([1.0, 0.0, 0.0])),
    )


def ground_truth_plan(wound: Wound, n: int, T_left_world: Array) -> PlanTruth:
    """The paper's plan for ``n`` sutures on ``wound``, in the frame ``T_left_world`` maps to."""
    start, end = wound.centreline_world
    along = (end - start) / wound.length_m
    positions = start + suture_offsets(wound.length_m, n)[:, None] * along
    across = np.array([1.0, 0.0, 0.0])
    up = np.array([0.0, 0.0, 1.0])
    half_w, half_h = wound.width_m / 2.0, wound.height_m / 2.0
    insertion = positions - half_w * across - half_h * up
    extraction = positions + half_w * across - half_h * up
    spacing = suture_spacing(wound.length_m, n)
    return PlanTruth(
        positions=transform_points(T_left_world, positions),
        insertion=transform_points(T_left_world, insertion),
        extraction=transform_points(T_left_world, extraction),
        spacing=spacing,
        thread_length=thread_length_per_suture(spacing, wound.width_m, wound.height_m),
    )
