"""One needle measurement from its pointcloud and images: the public names in one place.

The measurement's steps live in one module each:

* ``core.needle.circle``: circle primitives (plane bases, points at angles, arc ends, the
  2D least-squares circle);
* ``core.needle.circle_3d``: the paper's circle fit on the needle pointcloud (RANSAC circle
  of the known radius, RANSAC plane, in-plane circle);
* ``core.needle.image_refine``: an addition that makes it sub-millimetre: the circle refined
  against the centre lines of *both* images, from more starts where the pointcloud's circle
  is poor, with stray mask pixels trimmed;
* ``core.needle.endpoints``: the ends of a partly hidden needle put back along its known
  arc, and the tip told from the swage end by the thread.

This module re-exports their public names, so ``from core.needle.circle_fit import ...``
keeps working for callers that want the whole measurement.
"""

from __future__ import annotations

from core.needle.circle import (
    CircleFit,
    angle_on,
    arc_coverage,
    arc_ends,
    circle_at,
    circle_distance,
    circle_from_angles,
    fit_circle_2d,
    plane_basis,
    within_arc,
)
from core.needle.circle_3d import circle_ransac_inliers, fit_needle_circle
from core.needle.endpoints import (
    ARC_TOLERANCE_RAD,
    CircleMeasurement,
    complete_arc,
    distance_to_mask,
    label_tip_and_swage,
    mask_pixels_near,
    thread_passes_by,
)
from core.needle.image_refine import (
    SkeletonFit,
    ellipse_starts,
    refine_on_skeletons,
    refinement_starts,
    skeleton_distances,
    stereo_skeleton_refine,
)

__all__ = [
    "ARC_TOLERANCE_RAD",
    "CircleFit",
    "CircleMeasurement",
    "SkeletonFit",
    "angle_on",
    "arc_coverage",
    "arc_ends",
    "circle_at",
    "circle_distance",
    "circle_from_angles",
    "circle_ransac_inliers",
    "complete_arc",
    "distance_to_mask",
    "ellipse_starts",
    "fit_circle_2d",
    "fit_needle_circle",
    "label_tip_and_swage",
    "mask_pixels_near",
    "plane_basis",
    "refine_on_skeletons",
    "refinement_starts",
    "skeleton_distances",
    "stereo_skeleton_refine",
    "thread_passes_by",
    "within_arc",
]
