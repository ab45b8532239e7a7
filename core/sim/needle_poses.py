"""Needle poses as they occur in suturing, for the needle benchmark and the U-Net's data.

Each sampler returns a new :class:`~core.sim.scene.Scene` from a base scene (the pad, wound,
appearance and the two grippers of ``core.sim.world.make_scene``) with the needle moved,
grasped and its thread re-laid from the swage end:

* ``held``: in g1's jaw on the swage half (as for insertion), partly hidden by the jaw,
  the needle plane within 35 degrees of facing the camera;
* ``handover``: hovering in g2's jaw near the tip (after extraction), g1 open beside the
  swage end, ready to take it;
* ``facing``: held, the plane within 12 degrees of facing the camera;
* ``turned_away``: held, the plane turned 45-65 degrees away from the camera: the ellipse
  the paper names as its hard case.

The arc opens downwards, give or take a random roll, as it does when held over the wound.
Poses are redrawn until the whole needle lies inside both images with a margin;
:func:`visible_share` tells how much of it an instrument hides (the benchmark redraws a pose
that hides more than half: nothing can measure a needle it cannot see).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import numpy as np

from core.camera import StereoRig
from core.geometry import Array, axis_angle_to_R, make_T, normalize
from core.scenario import Scenario
from core.sim.scene import Gripper, Label, Scene, Thread
from core.sim.world import grasp_needle, parked_gripper, thread_from_swage

POSE_KINDS = ("held", "handover", "facing", "turned_away")
_TILT_DEG = {"held": (0.0, 35.0), "handover": (0.0, 35.0), "facing": (0.0, 12.0),
             "turned_away": (45.0, 65.0)}
_MARGIN_PX = 24
_MAX_TRIES = 50


def _normal_towards_camera(rig: StereoRig, tilt_rad: float, rng: np.random.Generator) -> Array:
    """A unit normal ``tilt_rad`` from the direction to the camera, random azimuth and sign."""
    to_cam = -rig.T_world_left[:3, 2]
    perp = normalize(np.cross(to_cam, rng.normal(size=3)))
    n = axis_angle_to_R(perp, tilt_rad) @ to_cam
    return n if rng.random() < 0.5 else -n


def _needle_frame(normal: Array, roll_rad: float) -> Array:
    """Needle rotation: z = normal, the arc's middle (local +y) towards world up, rolled."""
    up = np.array([0.0, 0.0, 1.0])
    u = up - (up @ normal) * normal
    if np.linalg.norm(u) < 1e-3:
        u = np.array([0.0, 1.0, 0.0]) - normal[1] * normal
    y = axis_angle_to_R(normal, roll_rad) @ normalize(u)
    return np.column_stack([np.cross(y, normal), y, normal])


def _in_view(rig: StereoRig, points: Array) -> bool:
    K = rig.intrinsics
    for uv in (rig.project_left(points), rig.project_right(points)):
        if not np.all(np.isfinite(uv)):
            return False
        if uv[:, 0].min() < _MARGIN_PX or uv[:, 0].max() > K.width - 1 - _MARGIN_PX:
            return False
        if uv[:, 1].min() < _MARGIN_PX or uv[:, 1].max() > K.height - 1 - _MARGIN_PX:
            return False
    return True


def _gripper(scene: Scene, name: str) -> Gripper:
    for g in scene.grippers:
        if g.name == name:
            return g
    return Gripper(name, np.eye(4))


def sample_needle_scene(
    base: Scene, rig: StereoRig, kind: str, rng: np.random.Generator
) -> Scene:
    """``base`` with the needle in a suturing pose of ``kind`` (one of :data:`POSE_KINDS`)."""
    if kind not in POSE_KINDS:
        raise ValueError(f"unknown needle pose kind {kind!r} (known: {', '.join(POSE_KINDS)})")
    if base.needle is None:
        raise ValueError("the base scene has no needle to pose")
    needle0 = base.needle
    r = needle0.radius_m
    h = base.wound.height_m
    lo, hi = np.radians(_TILT_DEG[kind])
    for _ in range(_MAX_TRIES):
        n = _normal_towards_camera(rig, rng.uniform(lo, hi), rng)
        R = _needle_frame(n, rng.uniform(-0.6, 0.6))
        centre = np.array(
            [rng.uniform(-0.015, 0.015), rng.uniform(-0.015, 0.015), h + r + rng.uniform(0.004, 0.02)]
        )
        needle = dataclasses.replace(needle0, T_world_needle=make_T(R, centre))
        if _in_view(rig, needle.points_world(32)):
            break
    else:
        raise ValueError("could not place the needle inside both images; check the camera")
    approach = np.array([rng.uniform(-0.3, 0.1), rng.uniform(-0.65, -0.4), -0.8])
    g1, g2 = _gripper(base, "g1"), _gripper(base, "g2")
    if kind == "handover":
        g2 = grasp_needle(g2, needle, needle.arc_rad * rng.uniform(0.08, 0.3), approach)
        beside = needle.swage + np.array([rng.uniform(-0.012, -0.006), -0.004, 0.01])
        g1 = parked_gripper("g1", beside, np.array([0.3, -0.3, -0.8]), jaw_angle_rad=0.6)
    else:
        g1 = grasp_needle(g1, needle, needle.arc_rad * rng.uniform(0.6, 0.88), approach)
    thread = Thread(thread_from_swage(needle.swage, base.wound, rng))
    return dataclasses.replace(base, needle=needle, thread=thread, grippers=(g1, g2))



def visible_share(rig: StereoRig, scene: Scene, labels_left: Array, labels_right: Array) -> float:
    """Share of the needle's arc seen in the worse of the two images (0 without a needle).

    A point of the wire's centre line is seen where the rendered label at its pixel is the
    needle's: not hidden by an instrument, the thread or the edge of the image.
    """
    if scene.needle is None:
        return 0.0
    P = scene.needle.points_world(64)
    shares = []
    for labels, uv in ((labels_left, rig.project_left(P)), (labels_right, rig.project_right(P))):
        h, w = labels.shape
        ok = np.all(np.isfinite(uv), axis=1)
        u = np.rint(np.where(ok, uv[:, 0], -1)).astype(int)
        v = np.rint(np.where(ok, uv[:, 1], -1)).astype(int)
        inside = ok & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        seen = np.zeros(len(P), bool)
        seen[inside] = labels[v[inside], u[inside]] == Label.NEEDLE
        shares.append(float(seen.mean()))
    return min(shares)


@dataclass(frozen=True)
class SceneRanges:
    """Uniform ranges of the scenario values a needle scene is drawn from (people's units)."""

    radius_mm: tuple[float, float] = (8.0, 18.0)
    distance_mm: tuple[float, float] = (250.0, 450.0)
    baseline_mm: tuple[float, float] = (40.0, 80.0)
    lighting: tuple[float, float] = (0.6, 1.4)
    specularity: tuple[float, float] = (0.0, 1.0)
    wire_diameter_mm: tuple[float, float] = (0.9, 0.9)


def random_scenario(base: Scenario, ranges: SceneRanges, rng: np.random.Generator) -> Scenario:
    """``base`` with camera distance and baseline, needle size and shine, and light drawn."""
    u = lambda r: float(rng.uniform(*r))  # noqa: E731
    return dataclasses.replace(
        base,
        seed=int(rng.integers(0, 2**31 - 1)),
        camera=dataclasses.replace(base.camera, distance_mm=u(ranges.distance_mm),
                                   baseline_mm=u(ranges.baseline_mm)),
        needle=dataclasses.replace(base.needle, radius_mm=u(ranges.radius_mm),
                                   specularity=u(ranges.specularity),
                                   wire_diameter_mm=u(ranges.wire_diameter_mm)),
        lighting=dataclasses.replace(base.lighting, intensity=u(ranges.lighting)),
    )
