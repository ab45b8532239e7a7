"""Drawing the thread through the tissue when a stitch is cinched, regrasps included.

From the moment the needle leaves the tissue (``start_draw``) to the cinch (``finish_draw``)
the world keeps a :class:`~core.sim.world_state.Draw`: the thread's exit from the tissue, how
much thread is out between the exit and the swage, and how much has been drawn through.
Everything is computed from TRUE jaw poses, after each step (``pull``):

* The jaw holding the needle draws thread by its translation since the needle came out (the
  paper's model of the cinch D_i: a translation of the gripper).
* A jaw that closes on the thread itself (``grasp_thread``) must catch it: the thread runs
  taut in a straight line from the exit to the outermost point that last pulled it (the swage,
  or where a jaw let go of it); the jaw catches it as it would the needle wire (the line
  crosses the jaw plane within ``JAW_CAPTURE_HALF_M`` of the jaw's centre, between the pivot
  and the finger tips, no more than ``GRASP_MAX_TILT_RAD`` off the jaw's axis). Caught, the
  thread is split there: the taut part from the exit to the jaw and a fixed length on to the
  swage.
* While a jaw holds the thread, moving it away from the exit draws thread through the tissue
  by the growth of its distance from the exit (the taut part lengthens; nothing slides back
  through the tissue when it lets go: the friction of the bite holds it). The part beyond it
  must stay slack: a jaw farther from the swage than that part's length would pull the
  thread taut between the two jaws (against the needle in the other jaw): a failure.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from core.geometry import Array, invert_T, normalize
from core.sim.physics import GRASP_MAX_TILT_RAD, JAW_CAPTURE_HALF_M, JAW_Z_MAX_M, JAW_Z_MIN_M
from core.sim.world_state import Draw, WorldState

_ARMS = ("g1", "g2")
_SLACK_TOL_M = 0.0005  # numerical tolerance on the slack part's length


def start_draw(world: WorldState, p_needle_jaw: Array) -> WorldState:
    """The needle just left the tissue in the jaw at ``p_needle_jaw`` (world, m)."""
    if world.bite is None:
        return world
    exit_ = np.asarray(world.bite.exit, float).copy()
    out = float(np.linalg.norm(world.needle.swage - exit_))
    d = Draw(exit=exit_, needle_start=np.asarray(p_needle_jaw, float).copy(), out_m=out,
             taut_end=world.needle.swage.copy())
    return dataclasses.replace(world, draw=d)


def pull(world: WorldState, T_world_tool: dict[str, Array]) -> tuple[WorldState, str]:
    """The jaws are at ``T_world_tool`` (true poses) after a step: thread drawn through the
    tissue since; '' or why the pull failed (the thread went taut between two jaws)."""
    d = world.draw
    if d is None:
        return world, ""
    if d.grip:
        g = (np.asarray(T_world_tool[d.grip], float) @ np.append(d.grip_in_tool, 1.0))[:3]
        dist = float(np.linalg.norm(g - d.exit))
        gain = max(0.0, dist - d.grip_out_m)
        d = dataclasses.replace(d, grip_out_m=d.grip_out_m + gain, out_m=d.out_m + gain,
                                drawn_m=d.drawn_m + gain, taut_end=g.copy())
        why = ""
        if world.holder in _ARMS and float(np.linalg.norm(world.needle.swage - g)) > d.grip_slack_m + _SLACK_TOL_M:
            why = f"the thread went taut between {d.grip} and the needle in {world.holder}"
        return dataclasses.replace(world, draw=d), why
    if world.holder in _ARMS and not d.strokes:
        moved = float(np.linalg.norm(np.asarray(T_world_tool[world.holder], float)[:3, 3] - d.needle_start))
        gain = max(0.0, moved - d.needle_drawn_m)
        if gain > 0.0:
            d = dataclasses.replace(d, needle_drawn_m=d.needle_drawn_m + gain, drawn_m=d.drawn_m + gain,
                                    out_m=d.out_m + gain, taut_end=world.needle.swage.copy())
    return dataclasses.replace(world, draw=d), ""


def grasp_thread(world: WorldState, arm: str, T_world_tool: Array) -> tuple[WorldState, str]:
    """``arm``'s jaw closes at its true pose on the taut thread: '' if caught, else why not."""
    d = world.draw
    if d is None:
        return world, "no thread is being drawn"
    if d.grip:
        return world, f"{d.grip} already holds the thread"
    T_tool_world = invert_T(T_world_tool)
    a = (T_tool_world @ np.append(d.exit, 1.0))[:3]
    b = (T_tool_world @ np.append(d.taut_end, 1.0))[:3]
    if (a[1] > 0.0) == (b[1] > 0.0):  # the jaw plane (tool y = 0) does not cut the taut thread
        return world, "the jaw closed beside the thread"
    s = a[1] / (a[1] - b[1])
    q = a + s * (b - a)
    tan = normalize(b - a)
    if abs(q[0]) > JAW_CAPTURE_HALF_M or not JAW_Z_MIN_M <= q[2] <= JAW_Z_MAX_M:
        return world, f"thread outside the jaw ({1000 * abs(q[0]):.1f} mm across, {1000 * q[2]:.1f} mm deep)"
    if math.acos(min(1.0, abs(float(tan[1])))) > GRASP_MAX_TILT_RAD:
        return world, "thread too oblique to the jaw"
    at = float(s * np.linalg.norm(d.taut_end - d.exit))  # thread length from the exit to the jaw
    d2 = dataclasses.replace(d, grip=arm, grip_out_m=at, grip_slack_m=d.out_m - at, grip_in_tool=q)
    return dataclasses.replace(world, draw=d2), ""


def release_thread(world: WorldState, arm: str) -> WorldState:
    """``arm`` lets go of the thread: what it drew stays drawn (the bite's friction holds it)."""
    d = world.draw
    if d is None or d.grip != arm:
        return world
    return dataclasses.replace(world, draw=dataclasses.replace(d, grip="", strokes=d.strokes + 1))


def finish_draw(world: WorldState) -> tuple[WorldState, float, int]:
    """The cinch ends: the world without its draw, the thread drawn (m) and the strokes made."""
    d = world.draw
    if d is None:
        return world, 0.0, 0
    return dataclasses.replace(world, draw=None), d.drawn_m, d.strokes
