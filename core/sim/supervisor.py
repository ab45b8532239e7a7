"""The scripted human supervisor of augmented dexterity, and what a take-over does to the world.

The paper lets a person intervene when a trial cannot go on (at most k times): needle
realignment, thread untangling, removing the thread from a gripper, replacing a dropped
needle. :func:`correct` is that person's effect on the simulated world; the headless trials'
scripted supervisor and the console's take-over in simulation both apply it:

* ``choice='done'``: the person completes the failed subtask by hand (inserts the needle
  along the planned bite, extracts and cinches it, re-tensions a stitch that left the gap
  open, hands the needle over to g1), so the run goes on with the next subtask;
* ``choice='retry'``: the person restores a state the failed subtask can be redone from
  (needle back in the jaw that held it before, thread freed) and the controller redoes it;
* ``choice='skip'``: the suture is not placed: the person pulls a needle out of the tissue
  if it is in, frees the thread and puts the needle back in g1 as after a handover, so the
  run goes on with the next suture's pre-insertion.

The person sees the real world, so this module uses the simulator's ground truth: it is part
of the simulated world, not of the controller.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from core.control.machine import Phase
from core.geometry import Array, axis_angle_to_R, invert_T, make_T, normalize
from core.sim import physics as ph
from core.sim.scene import Gripper
from core.sim.world import grasp_needle
from core.sim.world_state import Bite, Stitch, WorldState, with_needle_pose

TILT_RAD = math.radians(20.0)
TWIST_RAD = math.radians(40.0)
FINAL_M = 0.002


@dataclass
class Supervisor:
    """Counts the corrections the scripted supervisor may still make."""

    k: int
    used: int = 0

    @property
    def left(self) -> int:
        return max(0, self.k - self.used)

    def may_correct(self) -> bool:
        return self.used < self.k


def _needle_frame(centre: Array, tip_dir: Array, normal: Array) -> Array:
    n = normalize(normal)
    x = normalize(tip_dir - (tip_dir @ n) * n)
    return make_T(np.column_stack([x, np.cross(n, x), n]), centre)


def ideal_inserted_needle(world: WorldState, suture: int) -> tuple[Array, Bite]:
    """World pose of the needle after the paper's insertion along suture i's planned bite."""
    w = world.scene.wound
    r = world.needle.radius_m
    y = world.suture_sites_world()[suture - 1][1]
    entry = np.array([-w.width_m / 2.0, y, w.height_m / 2.0])
    exit_ = np.array([w.width_m / 2.0, y, w.height_m / 2.0])
    tip_dir = np.array([math.sin(TILT_RAD), 0.0, -math.cos(TILT_RAD)])
    T = _needle_frame(entry - r * tip_dir, tip_dir, np.array([0.0, 1.0, 0.0]))
    T[:3, 3] += np.array([w.width_m, 0.0, 0.0])
    c = T[:3, 3].copy()
    R = axis_angle_to_R(np.array([0.0, -1.0, 0.0]), TWIST_RAD)
    T = make_T(R, c - R @ c) @ T
    T[:3, 3] += np.array([FINAL_M, 0.0, 0.0])
    return T, Bite(suture=suture, entry=entry, exit=exit_, stable=True)


def grasp_in_jaw(world: WorldState, T_world_needle: Array, t_arc: float, approach: Array) -> Array:
    """T_tool_needle of a clean grasp at arc angle ``t_arc`` approached along ``approach``."""
    needle = dataclasses.replace(world.needle, T_world_needle=T_world_needle)
    g = grasp_needle(Gripper("g", np.eye(4)), needle, t_arc, approach)
    return invert_T(g.T_world_tool) @ T_world_needle


def _u_pose(centre: Array) -> Array:
    """The handover orientation: endpoints level, arc below, normal along the wound."""
    return _needle_frame(centre, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))


def _in_jaw(world: WorldState, arm: str, T_world_tool: Array, T_tool_needle: Array) -> WorldState:
    w = dataclasses.replace(world, holder=arm, T_tool_needle=T_tool_needle, second="", T_second_needle=None)
    return with_needle_pose(w, T_world_tool @ T_tool_needle)


def correct(world: WorldState, phase: Phase, suture: int, T_world_tool: dict[str, Array],
            rng: np.random.Generator, choice: str = "done") -> WorldState:
    """The world after a person's correction of a failure in ``phase`` of suture ``suture``."""
    r = world.needle.radius_m
    near_swage = math.pi - 0.002 / r
    near_tip = 0.002 / r
    w = ph.untangle(world)
    if choice == "skip":  # no stitch here: the needle back in g1, ready for the next suture
        T_tn = grasp_in_jaw(w, _u_pose(np.zeros(3)), near_swage, normalize(np.array([-0.5, 0, -1.0])))
        return dataclasses.replace(_in_jaw(w, "g1", T_world_tool["g1"], T_tn), bite=None)
    if phase is Phase.PRE_INSERTION or (phase is Phase.INSERTION and choice == "retry"):
        # the needle back in g1, seated as after a handover (for a pre-insertion done by hand,
        # the insertion then measures it afresh)
        T_tn = grasp_in_jaw(w, _u_pose(np.zeros(3)), near_swage, normalize(np.array([-0.5, 0, -1.0])))
        return dataclasses.replace(_in_jaw(w, "g1", T_world_tool["g1"], T_tn), bite=None)
    if phase is Phase.INSERTION:
        T_needle, bite = ideal_inserted_needle(w, suture)
        w = dataclasses.replace(w, holder="tissue", T_tool_needle=None, second="", T_second_needle=None,
                                bite=bite)
        return ph.thread_falls(with_needle_pose(w, T_needle), rng)
    if phase is Phase.THREAD_SWEEP:
        return w
    if phase is Phase.EXTRACTION and any(st.suture == suture for st in w.stitches):
        # The stitch formed but left the gap open: re-tensioned by hand, the edges meet.
        stitches = tuple(dataclasses.replace(st, closed=True) if st.suture == suture else st
                         for st in w.stitches)
        gap = list(w.gap_m)
        gap[suture - 1] = 0.0
        return dataclasses.replace(w, stitches=stitches, gap_m=tuple(gap))
    if phase is Phase.EXTRACTION:
        bite = w.bite if (w.bite is not None and w.bite.stable) else ideal_inserted_needle(w, suture)[1]
        T_needle = w.needle.T_world_needle if w.holder == "tissue" else ideal_inserted_needle(w, suture)[0]
        if choice == "retry":  # the needle left in (or put back into) the tissue, thread freed
            w = dataclasses.replace(w, holder="tissue", T_tool_needle=None, bite=bite)
            return with_needle_pose(w, T_needle)
        T_tn = grasp_in_jaw(w, T_needle, near_tip, normalize(np.array([0.5, 0.0, -1.0])))
        gap = list(w.gap_m)
        gap[suture - 1] = 0.0
        w = dataclasses.replace(
            w, stitches=w.stitches + (Stitch(suture, bite.entry, bite.exit, True),), bite=None,
            gap_m=tuple(gap))
        return _in_jaw(w, "g2", T_world_tool["g2"], T_tn)
    if phase is Phase.HANDOVER:
        if choice == "retry":  # a dropped needle replaced into g2's jaw
            T_tn = grasp_in_jaw(w, _u_pose(np.zeros(3)), near_tip, normalize(np.array([0.5, 0, -1.0])))
            return _in_jaw(w, "g2", T_world_tool["g2"], T_tn)
        T_tn = grasp_in_jaw(w, _u_pose(np.zeros(3)), near_swage, normalize(np.array([-0.5, 0, -1.0])))
        return _in_jaw(w, "g1", T_world_tool["g1"], T_tn)
    raise ValueError(f"nothing to correct in phase {phase.value}")


def continue_trial(world: WorldState, T_world_tool: dict[str, Array], placed: dict[int, bool]) -> WorldState:
    """The world of an interrupted trial rebuilt from its log: the sutures it placed as
    stitches along their planned bites (closing the gap where the log says they closed), the
    needle back in g1 as after a handover, the thread free."""
    w = ph.untangle(world)
    gap = list(w.gap_m)
    stitches = list(w.stitches)
    for i, closed in sorted(placed.items()):
        _, bite = ideal_inserted_needle(w, i)
        stitches.append(Stitch(i, bite.entry, bite.exit, closed))
        if closed:
            gap[i - 1] = 0.0
    r = w.needle.radius_m
    T_tn = grasp_in_jaw(w, _u_pose(np.zeros(3)), math.pi - 0.002 / r, normalize(np.array([-0.5, 0, -1.0])))
    w = dataclasses.replace(w, stitches=tuple(stitches), gap_m=tuple(gap), bite=None)
    return _in_jaw(w, "g1", T_world_tool["g1"], T_tn)
