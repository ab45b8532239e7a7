"""The suture plan (Phase A's output): its type, its JSON form and the hash an approval signs.

A plan is a frozen value in one named frame (``frame``; alignment produces it in the left
camera frame, OpenCV axes, metres). :meth:`SuturePlan.in_frame` maps it into another frame
(e.g. the world frame for the 3D view), points and directions alike, planes included.
The canonical JSON (sorted keys, no spaces) is what :attr:`SuturePlan.plan_hash` digests,
so a plan read back from its JSON has the same hash.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from core.geometry import Array, check_rigid, rotate_vectors, transform_points

PLAN_VERSION = 1
_PLAN_ARRAYS = (
    "positions", "insertion", "extraction", "centreline", "direction", "width_direction", "cinch_m"
)


@dataclass(frozen=True)
class PlaneEstimate:
    """A fitted plane in the plan's frame: unit ``normal`` towards the camera."""

    point: tuple[float, float, float]
    normal: tuple[float, float, float]
    inliers: int
    rms_m: float


@dataclass(frozen=True)
class PlanDiagnostics:
    """How well the data supported the plan (counts of points, RANSAC residuals)."""

    surface_points: int
    phantom_points: int
    centre_points: int
    top_inliers: int
    pad_inliers: int
    centre_inliers: int
    top_rms_m: float
    pad_rms_m: float
    centre_rms_m: float
    plane_angle_deg: float  # between the top and pad normals (0 for a flat raised wound)
    valid_depth_frac: float  # of the image's pixels with a valid disparity (1.0 from clouds)


@dataclass(frozen=True, eq=False)
class SuturePlan:
    """Where to put n sutures, in frame ``frame`` (the left camera, metres, from alignment), and why.

    ``positions`` (n, 3) lie on the centre line on the wound top; ``insertion`` and
    ``extraction`` (n, 3) at mid-height on the -x (image-left) and +x walls. ``centreline``
    (2, 3) is the measured start (near the camera) and end. ``thread_length_m`` is the paper's
    d and ``cinch_m`` (n,) its D_i = n d - (i - 1) d.
    """

    n: int
    positions: Array
    insertion: Array
    extraction: Array
    centreline: Array
    direction: Array  # (3,) unit, along the wound from start to end
    width_direction: Array  # (3,) unit, across the wound towards the extraction side
    top_plane: PlaneEstimate
    pad_plane: PlaneEstimate
    width_m: float
    height_m: float
    length_m: float
    spacing_m: float
    thread_length_m: float
    cinch_m: Array
    diagnostics: PlanDiagnostics
    frame: str = "left_camera"
    version: int = PLAN_VERSION

    def __post_init__(self) -> None:
        for name in _PLAN_ARRAYS:
            a = np.array(getattr(self, name), dtype=float)
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        n = self.n
        shapes = {"positions": (n, 3), "insertion": (n, 3), "extraction": (n, 3),
                  "centreline": (2, 3), "direction": (3,), "width_direction": (3,), "cinch_m": (n,)}
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"plan field {name} must have shape {shape}")
        scalars = (self.width_m, self.height_m, self.length_m, self.spacing_m, self.thread_length_m)
        if not all(np.all(np.isfinite(getattr(self, k))) for k in _PLAN_ARRAYS) or not np.all(
            np.isfinite(scalars)
        ):
            raise ValueError("a suture plan must be finite (it holds NaN or infinite values)")

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k in ("version", "frame", "n", "width_m", "height_m", "length_m", "spacing_m",
                  "thread_length_m"):
            out[k] = getattr(self, k)
        for k in _PLAN_ARRAYS:
            out[k] = getattr(self, k).tolist()
        out["top_plane"] = asdict(self.top_plane)
        out["pad_plane"] = asdict(self.pad_plane)
        out["diagnostics"] = asdict(self.diagnostics)
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, indent=1)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SuturePlan":
        if d.get("version") != PLAN_VERSION:
            raise ValueError(f"unsupported suture plan version {d.get('version')!r}")
        plane = lambda p: PlaneEstimate(tuple(p["point"]), tuple(p["normal"]), int(p["inliers"]),  # noqa: E731
                                        float(p["rms_m"]))
        return cls(
            n=int(d["n"]),
            positions=np.array(d["positions"]),
            insertion=np.array(d["insertion"]),
            extraction=np.array(d["extraction"]),
            centreline=np.array(d["centreline"]),
            direction=np.array(d["direction"]),
            width_direction=np.array(d["width_direction"]),
            top_plane=plane(d["top_plane"]),
            pad_plane=plane(d["pad_plane"]),
            width_m=float(d["width_m"]),
            height_m=float(d["height_m"]),
            length_m=float(d["length_m"]),
            spacing_m=float(d["spacing_m"]),
            thread_length_m=float(d["thread_length_m"]),
            cinch_m=np.array(d["cinch_m"]),
            diagnostics=PlanDiagnostics(**d["diagnostics"]),
            frame=str(d["frame"]),
            version=int(d["version"]),
        )

    @classmethod
    def from_json(cls, text: str) -> "SuturePlan":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"suture plan is not valid JSON: {exc}") from exc
        try:
            return cls.from_dict(data)
        except (KeyError, TypeError) as exc:
            raise ValueError(f"suture plan JSON is missing or mistypes a field: {exc}") from exc

    def in_frame(self, T_new_old: Array, frame: str) -> "SuturePlan":
        """The same plan expressed in frame ``frame``, ``T_new_old`` mapping this plan's
        frame into it: points (positions, insertion, extraction, centre line, plane points)
        are transformed, directions (line, width, plane normals) rotated; lengths and
        diagnostics are frame-free and stay."""
        T = check_rigid(T_new_old, "T_new_old")

        def plane(p: PlaneEstimate) -> PlaneEstimate:
            point = transform_points(T, np.array(p.point))
            normal = rotate_vectors(T, np.array(p.normal))
            return replace(p, point=tuple(float(v) for v in point), normal=tuple(float(v) for v in normal))

        return replace(
            self,
            positions=transform_points(T, self.positions),
            insertion=transform_points(T, self.insertion),
            extraction=transform_points(T, self.extraction),
            centreline=transform_points(T, self.centreline),
            direction=rotate_vectors(T, self.direction),
            width_direction=rotate_vectors(T, self.width_direction),
            top_plane=plane(self.top_plane),
            pad_plane=plane(self.pad_plane),
            frame=frame,
        )

    def suture(self, i: int) -> dict[str, Any]:
        """What an approval of suture ``i`` (1-based) covers: its insertion and extraction
        points (m, this plan's frame), the width W and height H, the thread per suture d and
        its cinch distance D_i, with the plan it belongs to."""
        if not 1 <= i <= self.n:
            raise ValueError(f"suture {i} is not in a plan of {self.n}")
        return {
            "suture": i, "n": self.n, "frame": self.frame, "plan_hash": self.plan_hash,
            "insertion": [float(v) for v in self.insertion[i - 1]],
            "extraction": [float(v) for v in self.extraction[i - 1]],
            "width_m": float(self.width_m), "height_m": float(self.height_m),
            "thread_length_m": float(self.thread_length_m), "cinch_m": float(self.cinch_m[i - 1]),
        }

    def suture_hash(self, i: int) -> str:
        """SHA-256 of :meth:`suture` ``(i)``: what the surgeon's approval of suture i signs."""
        canon = json.dumps(self.suture(i), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canon.encode()).hexdigest()

    @property
    def plan_hash(self) -> str:
        """SHA-256 of the canonical JSON: what an approval refers to (stable across round trips)."""
        canon = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canon.encode()).hexdigest()
