"""Cable-driven kinematic error of a simulated PSM: why the paper calibrates (Hwang et al. 2020).

On a dVRK the pose from encoders + forward kinematics (what ``measured_cp`` reports) is not
where the tool is: cables stretch and slip, so the true tool pose differs by a few mm, and by
a different amount depending on where the arm is and which way it came from. This module is
that difference, as a pure function of the commanded (kinematic) pose and a small state:

    q        = rcm_joints(p_cmd)                     yaw, pitch (rad), insertion (m)
    y_i      = play_{r_i}(q)                         backlash (play) operators, M widths r_i
    q_true   = q + sum_i w_i (y_i - q)               lags behind the motion (hysteresis)
    p_true   = rcm_position(q_true) + b(p_cmd) + n   b: smooth static bias, n: noise
    R_true   = Rot(rho(p_cmd)) @ R_cmd               rho: small position-dependent tilt

* ``play_r`` is the classic backlash operator ``y <- clip(y, q - r, q + r)``: rate
  independent, so the error at a point depends on the path that led there, not on speed. A
  weighted sum of plays of different widths (a Prandtl-Ishlinskii model) is smooth, which
  keeps it learnable by a small recurrent model fed with the recent command path.
* ``b(p) = b0 + sum_j a_j sin(k_j . (p - p_ref) + phi_j)``: a constant offset (as a
  registration or joint-offset error) plus a few long-wavelength (120-250 mm) waves, so the
  static part varies smoothly by a few mm over the workspace (cable stretch under gravity
  and preload changes with the arm's configuration).
* ``n`` is repeatability noise, an Ornstein-Uhlenbeck process in *path length*: it changes
  only while the arm moves (sigma per axis, correlation length), so a held arm stands still.

The constants of one arm (its "unit", like a robot's serial number) are drawn once from a
generator seeded per arm (``sample_params``); trials only vary the noise. With the shipped units
(``core.sim.dvrk.ARM_UNIT_SEEDS``) the uncorrected position error is about 3.4 mm (g1) and
1.9 mm (g2) median, p95 4-6 mm, and about 1 degree in orientation: the few-mm scale that
Hwang et al. report for the dVRK before calibration.

Constants (``sample_params``): b0 ~ N(0, 1.2 mm) per axis; J = 4 waves, amplitudes
N(0, 0.8 mm) per axis, wavelengths 120-250 mm; rho: offset N(0, 0.5 deg) per axis, gradient
N(0, 0.5 deg) per 50 mm; M = 3 plays per joint, widths 2, 4, 8 mrad (yaw, pitch) and 0.2,
0.4, 0.8 mm (insertion), each x U(0.8, 1.2) per joint, weights 0.5 (a lag of up to ~1 mm
at the wound); noise sigma 0.1 mm per axis, correlation length 5 mm of path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.geometry import Array, axis_angle_to_R


def rcm_joints(p: Array) -> Array:
    """(3,) or (N, 3) tool positions in the base (RCM) frame -> yaw, pitch (rad), insertion (m).

    The base frame's origin is the remote centre of motion; at yaw = pitch = 0 the tool lies
    on -z at distance ``insertion``: ``p = r (cos(pitch) sin(yaw), -sin(pitch),
    -cos(pitch) cos(yaw))``.
    """
    p = np.asarray(p, dtype=float)
    if p.shape == (3,):  # the per-tick case: the same arithmetic on scalars, without stack
        x, y, z = p
        return np.array([np.arctan2(x, -z), np.arctan2(-y, np.sqrt(x * x + z * z)), np.sqrt(x * x + y * y + z * z)])
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    r = np.sqrt(x * x + y * y + z * z)
    yaw = np.arctan2(x, -z)
    pitch = np.arctan2(-y, np.sqrt(x * x + z * z))
    return np.stack([yaw, pitch, r], axis=-1)


def rcm_position(q: Array) -> Array:
    """Inverse of :func:`rcm_joints`."""
    q = np.asarray(q, dtype=float)
    if q.shape == (3,):  # the per-tick case (see rcm_joints)
        yaw, pitch, r = q
        cp = np.cos(pitch)
        return np.array([r * cp * np.sin(yaw), -r * np.sin(pitch), -r * cp * np.cos(yaw)])
    yaw, pitch, r = q[..., 0], q[..., 1], q[..., 2]
    cp = np.cos(pitch)
    return np.stack([r * cp * np.sin(yaw), -r * np.sin(pitch), -r * cp * np.cos(yaw)], axis=-1)


@dataclass(frozen=True)
class KinematicErrorParams:
    """The fixed error constants of one arm. Shapes: J bias waves, M play operators."""

    p_ref_m: Array  # (3,) centre of the workspace the field is expanded about
    bias_offset_m: Array  # (3,) b0
    bias_k_rad_m: Array  # (J, 3) wave vectors
    bias_phase_rad: Array  # (J,)
    bias_amp_m: Array  # (J, 3)
    rot_offset_rad: Array  # (3,) rotation vector at p_ref
    rot_grad_rad_m: Array  # (3, 3) d rho / d p
    play_width: Array  # (M, 3) per joint: yaw, pitch (rad), insertion (m)
    play_weight: Array  # (M,)
    noise_sigma_m: float = 0.0001  # per axis, stationary
    noise_length_m: float = 0.005  # correlation length along the path

    def bias_m(self, p: Array) -> Array:
        """Static position bias b(p), (3,)."""
        phase = self.bias_k_rad_m @ (np.asarray(p, float) - self.p_ref_m) + self.bias_phase_rad
        return self.bias_offset_m + np.sin(phase) @ self.bias_amp_m

    def rot_error_rad(self, p: Array) -> Array:
        """Orientation error rho(p) as a rotation vector, (3,)."""
        return self.rot_offset_rad + self.rot_grad_rad_m @ (np.asarray(p, float) - self.p_ref_m)


def sample_params(rng: np.random.Generator, p_ref_m: Array) -> KinematicErrorParams:
    """Draw one arm's constants (see the module docstring for the magnitudes)."""
    J = 4
    wavelength = rng.uniform(0.12, 0.25, J)
    dirs = rng.normal(size=(J, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    scale = rng.uniform(0.8, 1.2, 3)
    base_width = np.array([0.002, 0.004, 0.008])  # rad for yaw/pitch; x0.1 m for insertion
    width = np.outer(base_width, scale * np.array([1.0, 1.0, 0.1]))
    return KinematicErrorParams(
        p_ref_m=np.asarray(p_ref_m, float).copy(),
        bias_offset_m=rng.normal(0.0, 0.0012, 3),
        bias_k_rad_m=(2 * np.pi / wavelength)[:, None] * dirs,
        bias_phase_rad=rng.uniform(0, 2 * np.pi, J),
        bias_amp_m=rng.normal(0.0, 0.0008, (J, 3)),
        rot_offset_rad=np.radians(rng.normal(0.0, 0.5, 3)),
        rot_grad_rad_m=np.radians(rng.normal(0.0, 0.5, (3, 3))) / 0.05,
        play_width=width,
        play_weight=np.full(3, 0.5),
    )


@dataclass(frozen=True)
class KinematicErrorState:
    """What the error remembers: play outputs (M, 3), the noise (3,) and the last position."""

    play: Array
    noise_m: Array
    p_last_m: Array


def initial_state(params: KinematicErrorParams, p_cmd: Array) -> KinematicErrorState:
    """State of an arm that has been at ``p_cmd`` for a while (no hysteresis offset yet)."""
    q = rcm_joints(p_cmd)
    M = len(params.play_weight)
    return KinematicErrorState(
        play=np.tile(q, (M, 1)), noise_m=np.zeros(3), p_last_m=np.asarray(p_cmd, float).copy()
    )


def update(
    params: KinematicErrorParams,
    state: KinematicErrorState,
    p_cmd: Array,
    rng: np.random.Generator,
) -> KinematicErrorState:
    """Advance the state to the commanded position ``p_cmd`` (call once per tick it moved)."""
    p_cmd = np.asarray(p_cmd, float)
    d = p_cmd - state.p_last_m
    ds = math.sqrt(d.dot(d))  # np.linalg.norm's formula for a vector, without its overhead
    if ds == 0.0:
        return state
    q = rcm_joints(p_cmd)
    play = np.minimum(np.maximum(state.play, q - params.play_width), q + params.play_width)  # np.clip
    decay = np.exp(-ds / params.noise_length_m)
    noise = decay * state.noise_m + params.noise_sigma_m * np.sqrt(1 - decay * decay) * rng.normal(
        size=3
    )
    return KinematicErrorState(play=play, noise_m=noise, p_last_m=p_cmd.copy())


def true_pose(params: KinematicErrorParams, state: KinematicErrorState, T_cmd: Array) -> Array:
    """The true tool pose (4x4, base frame) when the kinematics say ``T_cmd``."""
    p = T_cmd[:3, 3]
    q = rcm_joints(p)
    q_true = q + params.play_weight @ (state.play - q)
    T = np.eye(4)
    T[:3, 3] = rcm_position(q_true) + params.bias_m(p) + state.noise_m
    rho = params.rot_error_rad(p)
    angle = float(np.linalg.norm(rho))
    R_err = axis_angle_to_R(rho, angle) if angle > 1e-12 else np.eye(3)
    T[:3, :3] = R_err @ T_cmd[:3, :3]
    return T
