"""Scene model of the simulator: one world frame, metres (see ``core`` for the conventions).

The phantom is a flat pad whose top surface is the plane z = 0, with a raised linear wound:
a ridge of width W and height H along the world y axis, centred at the origin, with the cut
(a thin dark slit) along the middle of its top face. Sutures enter the -x side wall at
mid-height and exit the +x side wall.

The needle is an arc of a circle in its own frame: centre at the origin, plane z = 0,
points ``r (cos t, sin t, 0)`` for t in [0, arc]; the tip is at t = 0, the swage end (where
the thread attaches) at t = arc, the normal is +z.

A gripper's tool frame has its origin at the grasp point between the jaw tips, z along the
jaw (pointing from the wrist towards the tips), x the direction in which the jaws open.

All values are frozen; the simulator moves things by building new values with
``dataclasses.replace``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from core.geometry import Array, transform_points


class Label(IntEnum):
    """Per-pixel class ids of the ground-truth label image (``labels.png``)."""

    BACKGROUND = 0
    PAD = 1
    WOUND_SURFACE = 2
    WOUND_CENTER = 3
    NEEDLE = 4
    THREAD = 5
    GRIPPER = 6


@dataclass(frozen=True)
class Wound:
    """The raised linear wound ridge, centred on the world origin along +y."""

    length_m: float
    width_m: float
    height_m: float
    slit_width_m: float = 0.0012

    @property
    def centreline_world(self) -> Array:
        """(2, 3) start and end of the wound centre line on the ridge's top face."""
        h, l = self.height_m, self.length_m / 2.0
        return np.array([[0.0, -l, h], [0.0, l, h]])


@dataclass(frozen=True)
class Needle:
    """A circular suture needle (an arc of ``arc_rad``) at pose ``T_world_needle``."""

    radius_m: float
    wire_diameter_m: float
    T_world_needle: Array
    arc_rad: float = float(np.pi)

    def points_local(self, n: int = 64) -> Array:
        t = np.linspace(0.0, self.arc_rad, n)
        return self.radius_m * np.column_stack([np.cos(t), np.sin(t), np.zeros(n)])

    def points_world(self, n: int = 64) -> Array:
        """(n, 3) points along the arc from the tip to the swage end."""
        return transform_points(self.T_world_needle, self.points_local(n))

    def point_at(self, t: float) -> Array:
        """World point at arc angle t (0 = tip, arc = swage)."""
        p = self.radius_m * np.array([np.cos(t), np.sin(t), 0.0])
        return transform_points(self.T_world_needle, p)

    @property
    def center(self) -> Array:
        return self.T_world_needle[:3, 3].copy()

    @property
    def normal(self) -> Array:
        return self.T_world_needle[:3, 2].copy()

    @property
    def tip(self) -> Array:
        return self.point_at(0.0)

    @property
    def swage(self) -> Array:
        return self.point_at(self.arc_rad)


@dataclass(frozen=True)
class Thread:
    """The suture thread: a tube of ``diameter_m`` along a world polyline (from the swage)."""

    points_world: Array
    diameter_m: float = 0.0005


@dataclass(frozen=True)
class Gripper:
    """One PSM's jaw: ``name`` is 'g1' (PSM1) or 'g2' (PSM2)."""

    name: str
    T_world_tool: Array
    jaw_angle_rad: float = 0.0  # 0 = closed

    @property
    def is_open(self) -> bool:
        return self.jaw_angle_rad > 0.05


@dataclass(frozen=True)
class Appearance:
    """How the scene looks: light, needle shine, sensor noise and the texture's seed."""

    light_intensity: float = 1.0
    needle_specularity: float = 0.8
    sensor_sigma: float = 2.0
    texture_seed: int = 0
    light_position_m: tuple[float, float, float] = (-0.06, -0.12, 0.40)  # point light, world


@dataclass(frozen=True)
class Scene:
    """Everything the renderer draws for one frame."""

    wound: Wound
    needle: Needle | None
    thread: Thread | None
    grippers: tuple[Gripper, ...] = ()
    appearance: Appearance = field(default_factory=Appearance)
    pad_size_m: tuple[float, float] = (0.16, 0.16)
    stitches: tuple[Array, ...] = ()  # finished stitches: (N, 3) thread polylines on the pad
