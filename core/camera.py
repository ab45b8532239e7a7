"""A calibrated, rectified stereo rig: pinhole intrinsics, baseline and pose in the world.

After rectification both cameras share the intrinsics ``K`` and differ by a pure translation
of ``baseline_m`` along the left camera's +x axis, so a left pixel (u, v) with disparity d
matches the right pixel (u - d, v) and depth is ``Z = fx * baseline / d``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.geometry import Array, invert_T, make_T, transform_points


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an undistorted (rectified) camera; pixels, image size in px."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(vals)) or self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"intrinsics must be finite with positive focal lengths, got {vals}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    @property
    def K(self) -> Array:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, P_cam: Array) -> Array:
        """(N, 3) points in the camera frame -> (N, 2) pixel coordinates (u, v).

        Points at or behind the camera (Z <= 0) project to NaN.
        """
        P = np.atleast_2d(np.asarray(P_cam, dtype=float))
        Z = P[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * P[:, 0] / Z + self.cx
            v = self.fy * P[:, 1] / Z + self.cy
        uv = np.column_stack([u, v])
        uv[Z <= 0] = np.nan
        return uv

    def rays(self, uv: Array) -> Array:
        """(N, 2) pixels -> (N, 3) unit ray directions in the camera frame."""
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        d = np.column_stack(
            [(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy, np.ones(len(uv))]
        )
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def deproject(self, uv: Array, depth: Array) -> Array:
        """(N, 2) pixels and (N,) depths (Z, metres) -> (N, 3) points in the camera frame."""
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        Z = np.asarray(depth, dtype=float).reshape(-1)
        X = (uv[:, 0] - self.cx) / self.fx * Z
        Y = (uv[:, 1] - self.cy) / self.fy * Z
        return np.column_stack([X, Y, Z])

    def scaled(self, s: float) -> "Intrinsics":
        """Intrinsics of the same camera with the image resized by factor ``s``."""
        return Intrinsics(
            self.fx * s,
            self.fy * s,
            (self.cx + 0.5) * s - 0.5,
            (self.cy + 0.5) * s - 0.5,
            int(round(self.width * s)),
            int(round(self.height * s)),
        )


@dataclass(frozen=True)
class StereoRig:
    """A rectified stereo pair: shared intrinsics, baseline (m) and the left camera's pose."""

    intrinsics: Intrinsics
    baseline_m: float
    T_world_left: Array = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        if not np.isfinite(self.baseline_m) or self.baseline_m <= 0:
            raise ValueError(f"baseline must be positive, got {self.baseline_m}")
        T = np.asarray(self.T_world_left, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError("T_world_left must be a finite 4x4 transform")
        object.__setattr__(self, "T_world_left", T)

    @property
    def T_left_right(self) -> Array:
        """Pose of the right camera in the left camera frame (pure +x translation)."""
        return make_T(np.eye(3), np.array([self.baseline_m, 0.0, 0.0]))

    @property
    def T_world_right(self) -> Array:
        return self.T_world_left @ self.T_left_right

    @property
    def T_left_world(self) -> Array:
        return invert_T(self.T_world_left)

    def depth_from_disparity(self, disparity: Array) -> Array:
        """Disparity (px) -> depth Z (m); non-positive or non-finite disparity gives NaN."""
        d = np.asarray(disparity, dtype=np.float64)
        out = np.full(d.shape, np.nan)
        ok = np.isfinite(d) & (d > 0)
        out[ok] = self.intrinsics.fx * self.baseline_m / d[ok]
        return out

    def disparity_from_depth(self, depth: Array) -> Array:
        """Depth Z (m) -> disparity (px); non-positive or non-finite depth gives NaN."""
        z = np.asarray(depth, dtype=np.float64)
        out = np.full(z.shape, np.nan)
        ok = np.isfinite(z) & (z > 0)
        out[ok] = self.intrinsics.fx * self.baseline_m / z[ok]
        return out

    def world_to_left(self, P_world: Array) -> Array:
        return transform_points(self.T_left_world, P_world)

    def project_left(self, P_world: Array) -> Array:
        """(N, 3) world points -> (N, 2) left-image pixels."""
        return self.intrinsics.project(self.world_to_left(P_world))

    def project_right(self, P_world: Array) -> Array:
        """(N, 3) world points -> (N, 2) right-image pixels."""
        P_right = transform_points(invert_T(self.T_world_right), P_world)
        return self.intrinsics.project(P_right)
