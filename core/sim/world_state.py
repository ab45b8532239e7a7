"""The simulated world between two robot motions: scene, needle custody, thread, tissue, gap.

A :class:`WorldState` is frozen; :mod:`core.sim.physics` returns new ones. It holds only what
the robot's own state does not: where the needle is (in a jaw, in the tissue, on the pad),
the thread, the finished stitches and the wound gap. The grippers' true poses come from the
simulated dVRK (``true_cp``) and are written into the scene by :func:`with_grippers` before
every render or physics step, so a held needle always moves with its jaw.

Frames: the world frame of ``core`` (x across the wound, y along it, z up, metres).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from core.geometry import Array, invert_T
from core.sim.scene import Gripper, Needle, Scene, Thread
from core.suture_rule import suture_offsets, suture_spacing

HOLDERS = ("g1", "g2", "tissue", "pad")


@dataclass(frozen=True)
class ThreadState:
    """What matters about the thread near the needle.

    ``side_m``: signed offset of the thread's free run from the needle plane on the
    extraction side; > 0 means in front (clear of g2's approach to the tip), < 0 behind;
    ``rest_m`` where it lies when nothing holds it.
    ``drape_m``: height of the thread above the ridge top where it crosses the wound centre
    line (what a sweeping jaw must get under). ``held_by``: the gripper holding it forward
    during extraction. ``caught_on``: a gripper the thread got caught in (tangle).
    ``crossed``: the thread was pulled across the needle (a cross-stitch).
    """

    side_m: float = 0.004
    rest_m: float = 0.004
    drape_m: float = 0.002
    held_by: str = ""
    caught_on: str = ""
    crossed: bool = False

    @property
    def behind(self) -> bool:
        return self.side_m < 0.0

    @property
    def clean(self) -> bool:
        return not (self.caught_on or self.crossed)


@dataclass(frozen=True)
class Bite:
    """The needle's path through the ridge for the current suture (world points, metres)."""

    suture: int  # 1-based
    entry: Array  # (3,) where the tip crossed the -x wall
    exit: Array  # (3,) where it crossed the +x wall
    stable: bool  # the needle holds in the tissue after g1 lets go


@dataclass(frozen=True)
class Stitch:
    """A finished suture: its bite, whether it closed the wound gap there."""

    suture: int
    entry: Array
    exit: Array
    closed: bool


@dataclass(frozen=True)
class Draw:
    """The thread being drawn through the tissue during one cinch (world points, metres).

    ``exit`` is where the thread leaves the tissue (the bite's exit); ``drawn_m`` how much has
    been drawn through so far; ``needle_start`` where the jaw holding the needle was when the
    needle came out (its translation since draws thread: the paper's model of D_i).
    ``out_m`` is the thread length from the exit to the swage. While a jaw ``grip`` holds the
    thread itself (a regrasp nearer the tissue), ``grip_out_m`` is the thread length from the
    exit to that jaw (taut: its distance from the exit) and ``grip_slack_m`` the fixed length
    from that jaw on to the swage; ``needle_drawn_m`` is what the needle's own pull drew.
    See :mod:`core.sim.thread_draw`."""

    exit: Array
    needle_start: Array
    out_m: float
    taut_end: Array  # the thread runs taut in a line from the exit to here (swage or a jaw)
    drawn_m: float = 0.0
    needle_drawn_m: float = 0.0
    grip: str = ""
    grip_out_m: float = 0.0
    grip_slack_m: float = 0.0
    grip_in_tool: Array = field(default_factory=lambda: np.zeros(3))  # the caught thread point, tool frame
    strokes: int = 0  # regrasp strokes so far


@dataclass(frozen=True)
class WorldState:
    """The mutable-by-replacement simulated world.

    ``holder`` is who holds the needle ('g1', 'g2', 'tissue' or 'pad'); ``T_tool_needle``
    is the needle's pose in that jaw's tool frame (None unless a jaw holds it). While both
    jaws hold it during a handover, ``second`` names the other jaw and ``T_second_needle``
    its grasp. ``gap_m`` is the wound gap at each suture site, (n,).
    """

    scene: Scene
    n_sutures: int
    holder: str
    T_tool_needle: Array | None
    thread: ThreadState = field(default_factory=ThreadState)
    bite: Bite | None = None
    stitches: tuple[Stitch, ...] = ()
    gap_m: tuple[float, ...] = ()
    second: str = ""
    T_second_needle: Array | None = None
    thread_seed: int = 0
    draw: Draw | None = None  # the thread being drawn through (between extraction and cinch)

    def __post_init__(self) -> None:
        if self.holder not in HOLDERS:
            raise ValueError(f"holder must be one of {HOLDERS}, got {self.holder!r}")
        if self.holder in ("g1", "g2") and self.T_tool_needle is None:
            raise ValueError("a jaw holds the needle but T_tool_needle is None")

    @property
    def needle(self) -> Needle:
        if self.scene.needle is None:
            raise ValueError("the world has no needle")
        return self.scene.needle

    def gripper(self, name: str) -> Gripper:
        for g in self.scene.grippers:
            if g.name == name:
                return g
        raise KeyError(f"no gripper {name!r} in the scene")

    def suture_sites_world(self) -> Array:
        """(n, 3) the ideal suture positions on the ridge top (the suture rule)."""
        w = self.scene.wound
        y = -w.length_m / 2.0 + suture_offsets(w.length_m, self.n_sutures)
        return np.column_stack([np.zeros_like(y), y, np.full_like(y, w.height_m)])

    @property
    def spacing_m(self) -> float:
        return suture_spacing(self.scene.wound.length_m, self.n_sutures)


def initial_world(scene: Scene, n_sutures: int, initial_gap_m: float, thread_seed: int) -> WorldState:
    """The start of a trial: the needle in the jaw that holds it in ``scene`` (g1), an open gap.

    The grasp is read off the scene's gripper and needle poses (the renderer's start places
    the wire in g1's jaw).
    """
    if scene.needle is None:
        raise ValueError("the scene has no needle")
    g1 = next((g for g in scene.grippers if g.name == "g1"), None)
    if g1 is None:
        raise ValueError("the scene has no gripper g1")
    T_tool_needle = invert_T(g1.T_world_tool) @ scene.needle.T_world_needle
    return WorldState(
        scene=scene,
        n_sutures=n_sutures,
        holder="g1",
        T_tool_needle=T_tool_needle,
        gap_m=tuple([initial_gap_m] * n_sutures),
        thread_seed=thread_seed,
    )


def with_grippers(world: WorldState, T_world_tool: dict[str, Array], jaw_rad: dict[str, float]) -> WorldState:
    """The world with the grippers at their true poses and a held needle carried along."""
    grippers = tuple(
        dataclasses.replace(g, T_world_tool=np.asarray(T_world_tool[g.name], float),
                            jaw_angle_rad=float(jaw_rad[g.name]))
        if g.name in T_world_tool
        else g
        for g in world.scene.grippers
    )
    scene = dataclasses.replace(world.scene, grippers=grippers)
    if world.holder in ("g1", "g2") and world.holder in T_world_tool:
        T_needle = T_world_tool[world.holder] @ world.T_tool_needle
        scene = dataclasses.replace(scene, needle=dataclasses.replace(world.needle, T_world_needle=T_needle))
    return dataclasses.replace(world, scene=scene)


def with_needle_pose(world: WorldState, T_world_needle: Array) -> WorldState:
    scene = dataclasses.replace(world.scene, needle=dataclasses.replace(world.needle, T_world_needle=T_world_needle))
    return dataclasses.replace(world, scene=scene)


def with_thread_points(world: WorldState, points: Array) -> WorldState:
    thread = Thread(points_world=points) if world.scene.thread is None else dataclasses.replace(
        world.scene.thread, points_world=points)
    return dataclasses.replace(world, scene=dataclasses.replace(world.scene, thread=thread))
