"""Rigid transforms and small vector helpers shared by perception, control and simulation."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def normalize(v: Array) -> Array:
    """Unit vector(s) along the last axis; raises on a zero-length vector."""
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError("cannot normalize a zero-length vector")
    return v / n


def make_T(R: Array, t: Array) -> Array:
    """4x4 transform from a 3x3 rotation and a (3,) translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert_T(T: Array) -> Array:
    """Inverse of a rigid transform, using R^T rather than a general matrix inverse."""
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def check_rigid(T: Array, name: str = "transform") -> Array:
    """``T`` as a float (4, 4) rigid transform; raises ValueError naming what is wrong.

    A frame change applied to a plan or a pose must not scale, shear or mirror it.
    """
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{name} must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0 or not np.allclose(
        T[3], [0.0, 0.0, 0.0, 1.0]
    ):
        raise ValueError(f"{name} is not a rigid transform (rotation + translation)")
    return T


def transform_points(T_a_b: Array, P_b: Array) -> Array:
    """Map (N, 3) (or (3,)) points from frame b to frame a."""
    P_b = np.asarray(P_b, dtype=float)
    return P_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def rotate_vectors(T_a_b: Array, V_b: Array) -> Array:
    """Map (N, 3) (or (3,)) direction vectors from frame b to frame a (no translation)."""
    return np.asarray(V_b, dtype=float) @ T_a_b[:3, :3].T


def skew(v: Array) -> Array:
    """The (3, 3) matrix ``K`` with ``K @ x == cross(v, x)``."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def axis_angle_to_R(axis: Array, angle: float) -> Array:
    """Rodrigues' rotation matrix for a rotation of ``angle`` radians about ``axis``."""
    K = skew(normalize(axis))
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def R_to_axis_angle(R: Array) -> tuple[Array, float]:
    """Inverse of :func:`axis_angle_to_R`; the angle is in [0, pi]."""
    angle = float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
    if angle < 1e-9:
        return np.array([0.0, 0.0, 1.0]), 0.0
    if np.pi - angle < 1e-6:
        # Near pi the skew part vanishes; read the axis off the symmetric part.
        B = (R + np.eye(3)) / 2.0
        axis = normalize(B[int(np.argmax(np.diag(B)))])
        return axis, angle
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return w / (2.0 * np.sin(angle)), angle


def R_to_wxyz(R: Array) -> Array:
    """Unit quaternion (w, x, y, z) of a rotation matrix, with w >= 0 (viser's convention)."""
    axis, angle = R_to_axis_angle(R)
    q = np.concatenate([[np.cos(angle / 2.0)], np.sin(angle / 2.0) * axis])
    return q if q[0] >= 0 else -q


def wxyz_to_R(q: Array) -> Array:
    """Rotation matrix of a (w, x, y, z) quaternion (normalised first)."""
    w, x, y, z = normalize(np.asarray(q, dtype=float))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def look_at_R(forward: Array, right_hint: Array) -> Array:
    """Rotation whose columns are (x right, y down, z forward): an OpenCV camera frame."""
    z = normalize(forward)
    x = normalize(right_hint - np.dot(right_hint, z) * z)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def angle_between(u: Array, v: Array) -> float:
    """Angle in radians between two (3,) vectors."""
    c = np.dot(normalize(u), normalize(v))
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def circle_points(center: Array, normal: Array, radius: float, n: int = 64) -> Array:
    """(n + 1, 3) a closed circle of ``radius`` about ``center`` in the plane normal to ``normal``."""
    nz = normalize(normal)
    a = np.cross(nz, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 1e-6:
        a = np.cross(nz, [0.0, 1.0, 0.0])
    a = normalize(a)
    b = np.cross(nz, a)
    t = np.linspace(0.0, 2 * np.pi, n + 1)
    return np.asarray(center, float) + radius * (np.outer(np.cos(t), a) + np.outer(np.sin(t), b))

