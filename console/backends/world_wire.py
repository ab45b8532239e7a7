"""The simulator's task world on the wire: JSON of the ``TaskWorld`` calls and their answers.

A simulator in another process (``stitch sim-dvrk --dds``) serves its task world on
simulator-only topics (``std_msgs/String`` JSON; a real dVRK has none of them), under the
ROS namespace like every other topic:

===============================  ========================  ================================
ROS 2 topic                      direction                 JSON
===============================  ========================  ================================
``/stitch_sim/world/request``    console -> simulator      ``{"id", "op", ...arguments}``
``/stitch_sim/world/reply``      simulator -> console      ``{"id", "ok", "result"|"error"}``
``/stitch_sim/world/view``       simulator -> console      :func:`encode_view` (5 Hz)
``/stitch_sim/correction``       console -> simulator      ``{"phase", "suture", "choice"}``
===============================  ========================  ================================

``op`` is ``hello``, ``begin`` (phase, suture, sub), ``after_step`` (step), ``finish``,
``estimate_truth`` (estimate) or ``corrections`` (how many take-over corrections the world
applied, and the last). Poses and points are in the console's left camera frame where they
are the console's (the plan's moves, the estimate) and in the same frame when the
simulator shows its world (the view); lengths in metres. Python's ``json`` round-trips
floats exactly, so the simulator steps on the very poses the controller planned.
"""

from __future__ import annotations

import json
from typing import Any, Mapping

import numpy as np

from core.control.machine import Phase
from core.control.ports import SubtaskReport
from core.control.subtasks import Move, Step, SubtaskPlan
from core.control.workspace import Workspace
from core.geometry import Array, transform_points
from core.needle.pose import NeedlePose, Quality
from core.sim.task_world import WorldView

OPS = ("hello", "begin", "after_step", "finish", "estimate_truth", "corrections")


class WireError(ValueError):
    """A message that is not what the world protocol says (the field at fault named)."""


def _arr(v: Any, shape: tuple[int, ...] | None, what: str) -> Array:
    try:
        a = np.array(v, dtype=float)
    except (TypeError, ValueError):
        raise WireError(f"{what}: not an array of numbers") from None
    if shape is not None and a.shape != shape:
        raise WireError(f"{what}: shape {a.shape}, expected {shape}")
    return a


def _points(v: Any, what: str) -> Array:
    a = _arr(v, None, what)
    if a.size == 0:
        return np.zeros((0, 3))
    if a.ndim != 2 or a.shape[1] != 3:
        raise WireError(f"{what}: shape {a.shape}, expected (N, 3)")
    return a


def _get(d: Mapping, key: str, what: str) -> Any:
    if not isinstance(d, Mapping):
        raise WireError(f"{what}: expected an object")
    if key not in d:
        raise WireError(f"{what}: missing {key!r}")
    return d[key]


def dumps(obj: Mapping[str, Any]) -> str:
    return json.dumps(obj, separators=(",", ":"))


def loads(text: str, what: str) -> dict:
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise WireError(f"{what}: not JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise WireError(f"{what}: expected a JSON object")
    return obj


# -- the subtask's plan and steps ---------------------------------------------------------------
def encode_move(mv: Move) -> dict:
    return {"arm": mv.arm, "T_left_tool": None if mv.T_left_tool is None else np.asarray(mv.T_left_tool).tolist(),
            "jaw_rad": mv.jaw_rad, "path": mv.path}


def decode_move(d: Mapping) -> Move:
    T = _get(d, "T_left_tool", "move")
    jaw = _get(d, "jaw_rad", "move")
    try:
        return Move(str(_get(d, "arm", "move")), None if T is None else _arr(T, (4, 4), "move.T_left_tool"),
                    None if jaw is None else float(jaw), bool(_get(d, "path", "move")))
    except (TypeError, ValueError) as exc:
        raise WireError(f"move: {exc}") from None


def encode_step(step: Step) -> dict:
    return {"name": step.name, "moves": [encode_move(mv) for mv in step.moves], "event": step.event,
            "arm": step.arm}


def decode_step(d: Mapping) -> Step:
    moves = _get(d, "moves", "step")
    if not isinstance(moves, list):
        raise WireError("step.moves: expected a list")
    try:
        return Step(str(_get(d, "name", "step")), tuple(decode_move(m) for m in moves),
                    str(_get(d, "event", "step")), str(_get(d, "arm", "step")))  # type: ignore[arg-type]
    except WireError:
        raise
    except (TypeError, ValueError) as exc:
        raise WireError(f"step: {exc}") from None


def encode_subtask(sub: SubtaskPlan) -> dict:
    info = {k: np.asarray(v).tolist() if isinstance(v, np.ndarray) else v for k, v in sub.info.items()}
    return {"phase": sub.phase.value, "suture": sub.suture, "steps": [encode_step(s) for s in sub.steps],
            "pivot_left": None if sub.pivot_left is None else np.asarray(sub.pivot_left).tolist(),
            "pull_m": sub.pull_m, "info": info}


def decode_subtask(d: Mapping) -> SubtaskPlan:
    steps, info, pivot = _get(d, "steps", "sub"), _get(d, "info", "sub"), _get(d, "pivot_left", "sub")
    if not isinstance(steps, list) or not isinstance(info, dict):
        raise WireError("sub: steps must be a list and info an object")
    try:
        return SubtaskPlan(Phase(_get(d, "phase", "sub")), int(_get(d, "suture", "sub")),
                           tuple(decode_step(s) for s in steps),
                           None if pivot is None else _arr(pivot, None, "sub.pivot_left"),
                           float(_get(d, "pull_m", "sub")),
                           {k: _arr(v, None, f"sub.info.{k}") if isinstance(v, list) else v for k, v in info.items()})
    except WireError:
        raise
    except (TypeError, ValueError) as exc:
        raise WireError(f"sub: {exc}") from None


# -- what the world answers ---------------------------------------------------------------------
def encode_workspace(ws: Workspace) -> dict:
    """The arms' reach as the simulator's arms have it (told in ``hello``: the controller's
    plan check and regrasps then ask the same question as the simulated arms)."""
    return {arm: {"lo": list(map(float, ws.lo[arm])), "hi": list(map(float, ws.hi[arm]))} for arm in ws.lo}


def decode_workspace(d: Any, where: str = "hello.workspace") -> Workspace:
    """The boxes of :func:`encode_workspace` (also a ``--workspace`` file's content, ``where``
    naming it in the errors)."""
    if not isinstance(d, dict) or set(d) != {"g1", "g2"}:
        raise WireError(f"{where}: expected boxes for g1 and g2, got {d!r}")
    lo, hi = {}, {}
    for arm, box in d.items():
        a, b = (_arr(_get(box, k, f"{where}.{arm}"), (3,), f"{where}.{arm}.{k}")
                for k in ("lo", "hi"))
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            raise WireError(f"{where}.{arm}: lo and hi must be finite (metres)")
        if not np.all(a < b):
            raise WireError(f"{where}.{arm}: lo must lie below hi")
        lo[arm], hi[arm] = tuple(map(float, a)), tuple(map(float, b))
    return Workspace(lo, hi)


def encode_report(r: SubtaskReport) -> dict:
    return {"failure": None if r.failure is None else list(r.failure), "measured": dict(r.measured),
            "stitch_closed": r.stitch_closed}


def decode_report(d: Mapping) -> SubtaskReport:
    failure, measured, closed = _get(d, "failure", "report"), _get(d, "measured", "report"), _get(d, "stitch_closed", "report")
    if failure is not None and not (isinstance(failure, list) and len(failure) == 2
                                    and failure[0] in ("A", "T", "I", "M") and isinstance(failure[1], str)):
        raise WireError(f"report.failure: expected [A|T|I|M, detail] or null, got {failure!r}")
    if not isinstance(measured, dict):
        raise WireError("report.measured: expected an object")
    if closed is not None and not isinstance(closed, bool):
        raise WireError(f"report.stitch_closed: expected true, false or null, got {closed!r}")
    try:
        values = {str(k): float(v) for k, v in measured.items()}
    except (TypeError, ValueError):
        raise WireError("report.measured: values must be numbers") from None
    return SubtaskReport(None if failure is None else (failure[0], failure[1]), values, closed)


def encode_estimate(est: NeedlePose) -> dict:
    return {"center": est.center.tolist(), "normal": est.normal.tolist(), "radius_m": est.radius_m,
            "tip": est.tip.tolist(), "swage": est.swage.tolist(), "covariance": np.asarray(est.covariance).tolist(),
            "n_measurements": est.n_measurements, "confidence": est.confidence, "quality": est.quality.value,
            "note": est.note}


def decode_estimate(d: Mapping) -> NeedlePose:
    g = lambda k: _get(d, k, "estimate")  # noqa: E731
    try:
        return NeedlePose(_arr(g("center"), (3,), "estimate.center"), _arr(g("normal"), (3,), "estimate.normal"),
                          float(g("radius_m")), _arr(g("tip"), (3,), "estimate.tip"),
                          _arr(g("swage"), (3,), "estimate.swage"), _arr(g("covariance"), None, "estimate.covariance"),
                          int(g("n_measurements")), float(g("confidence")), Quality(g("quality")), str(g("note")))
    except WireError:
        raise
    except (TypeError, ValueError) as exc:
        raise WireError(f"estimate: {exc}") from None


def encode_view(view: WorldView, T_left_world: Array) -> dict:
    """The simulator's world as the console shows it, in the left camera frame."""
    T = np.asarray(T_left_world, float)
    pts = lambda P: transform_points(T, np.asarray(P, float).reshape(-1, 3)).tolist()  # noqa: E731
    return {"frame": "camera_left",
            "gripper_poses": {g: (T @ P).tolist() for g, P in view.gripper_poses_world.items()},
            "jaw_rad": dict(view.jaw_rad), "needle_points": pts(view.needle_points_world),
            "thread_points": pts(view.thread_points_world), "stitches": [pts(s) for s in view.stitches_world],
            "needle_holder": view.needle_holder}


def decode_view(d: Mapping) -> WorldView:
    """A :class:`WorldView` whose "world" frame is the left camera frame."""
    poses, jaws = _get(d, "gripper_poses", "view"), _get(d, "jaw_rad", "view")
    stitches = _get(d, "stitches", "view")
    if not (isinstance(poses, dict) and isinstance(jaws, dict) and isinstance(stitches, list)):
        raise WireError("view: gripper_poses and jaw_rad must be objects, stitches a list")
    try:
        return WorldView({str(g): _arr(P, (4, 4), f"view.gripper_poses.{g}") for g, P in poses.items()},
                         {str(g): float(a) for g, a in jaws.items()},
                         _points(_get(d, "needle_points", "view"), "view.needle_points"),
                         _points(_get(d, "thread_points", "view"), "view.thread_points"),
                         tuple(_points(s, "view.stitches[]") for s in stitches),
                         str(_get(d, "needle_holder", "view")))
    except WireError:
        raise
    except (TypeError, ValueError) as exc:
        raise WireError(f"view: {exc}") from None
