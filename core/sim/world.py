"""Building the simulated world: the stereo rig from a scenario, the default suturing start,
and the geometry of the grippers (as capsules) that the renderer and the task physics share.

World frame (see ``core``): origin at the wound centre on the pad top, x across the wound,
y along it (away from the camera), z up. Gripper tool frame (see ``core.sim.scene``): origin
at the grasp point between the jaw tips, z along the jaw (wrist -> tips), x the opening
direction, so a grasped wire runs along the tool y axis.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from core.camera import Intrinsics, StereoRig
from core.geometry import Array, axis_angle_to_R, look_at_R, make_T, normalize, transform_points
from core.scenario import CameraConfig, Scenario
from core.sim.scene import Appearance, Gripper, Needle, Scene, Thread, Wound

# Gripper dimensions (metres), roughly a dVRK large needle driver on an 8 mm shaft.
JAW_LENGTH_M = 0.009  # pivot to grasp point
JAW_TIP_M = 0.0012  # how far the jaw fingers reach beyond the grasp point
JAW_RADIUS_M = 0.0009  # each finger is a capsule of this radius
WRIST_LENGTH_M = 0.006
WRIST_RADIUS_M = 0.0024
SHAFT_LENGTH_M = 0.16
SHAFT_RADIUS_M = 0.004


def rig_from_camera(cfg: CameraConfig) -> StereoRig:
    """The rectified rig of a scenario's camera section.

    The left camera's optical axis passes through the wound centre (world origin) at
    ``cfg.distance_m``, tilted ``cfg.tilt_rad`` from the pad normal towards -y, so the camera
    looks down and along +y: the wound runs up the image and world x is image right. The
    right camera sits ``baseline`` along the left camera's +x axis.
    """
    t = cfg.tilt_rad
    forward = np.array([0.0, np.sin(t), -np.cos(t)])
    R = look_at_R(forward, np.array([1.0, 0.0, 0.0]))
    position = -cfg.distance_m * forward
    K = Intrinsics(
        fx=cfg.focal_px,
        fy=cfg.focal_px,
        cx=(cfg.width - 1) / 2.0,
        cy=(cfg.height - 1) / 2.0,
        width=int(cfg.width),
        height=int(cfg.height),
    )
    return StereoRig(intrinsics=K, baseline_m=cfg.baseline_m, T_world_left=make_T(R, position))


def gripper_capsules(gripper: Gripper) -> list[tuple[Array, Array, float]]:
    """The gripper as world-frame capsules ``(p0, p1, radius)``: two jaw fingers, wrist, shaft.

    The fingers pivot at ``-JAW_LENGTH_M`` on the tool z axis and open symmetrically by
    ``jaw_angle_rad`` about the tool y axis; closed, they touch along the tool z axis, so a
    wire held at the origin is hidden between them.
    """
    half = 0.5 * max(gripper.jaw_angle_rad, 0.0)
    pivot = np.array([0.0, 0.0, -JAW_LENGTH_M])
    reach = JAW_LENGTH_M + JAW_TIP_M
    local: list[tuple[Array, Array, float]] = []
    for side in (-1.0, 1.0):
        direction = np.array([side * np.sin(half), 0.0, np.cos(half)])
        offset = np.array([side * JAW_RADIUS_M * 0.8, 0.0, 0.0])
        local.append((pivot + offset, pivot + offset + reach * direction, JAW_RADIUS_M))
    wrist_end = pivot - np.array([0.0, 0.0, WRIST_LENGTH_M])
    local.append((pivot, wrist_end, WRIST_RADIUS_M))
    local.append((wrist_end, wrist_end - np.array([0.0, 0.0, SHAFT_LENGTH_M]), SHAFT_RADIUS_M))
    T = gripper.T_world_tool
    return [(transform_points(T, a), transform_points(T, b), r) for a, b, r in local]


def needle_tangent(needle: Needle, t: float) -> Array:
    """Unit world direction of the needle wire at arc angle t (towards the swage end)."""
    local = np.array([-np.sin(t), np.cos(t), 0.0])
    return normalize(needle.T_world_needle[:3, :3] @ local)


def grasp_needle(
    gripper: Gripper,
    needle: Needle,
    t_grasp: float,
    approach_world: Array = np.array([0.0, 0.0, -1.0]),
) -> Gripper:
    """The gripper closed on the needle wire at arc angle ``t_grasp``.

    The grasp point (tool origin) is on the wire, the wire runs along the tool y axis (between
    the jaw fingers) and the jaw points along ``approach_world`` made perpendicular to the wire.
    """
    if not 0.0 <= t_grasp <= needle.arc_rad:
        raise ValueError(f"grasp angle {t_grasp} outside the needle arc [0, {needle.arc_rad}]")
    y = needle_tangent(needle, t_grasp)
    a = np.asarray(approach_world, dtype=float)
    z = a - np.dot(a, y) * y
    if np.linalg.norm(z) < 1e-6:
        raise ValueError("approach direction is parallel to the needle wire")
    z = normalize(z)
    x = np.cross(y, z)
    T = make_T(np.column_stack([x, y, z]), needle.point_at(t_grasp))
    return dataclasses.replace(gripper, T_world_tool=T, jaw_angle_rad=0.0)


def parked_gripper(name: str, position: Array, approach_world: Array, jaw_angle_rad: float) -> Gripper:
    """A gripper at ``position`` with its jaw pointing along ``approach_world``."""
    z = normalize(np.asarray(approach_world, dtype=float))
    hint = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    y = normalize(hint - np.dot(hint, z) * z)
    x = np.cross(y, z)
    return Gripper(name, make_T(np.column_stack([x, y, z]), np.asarray(position, float)), jaw_angle_rad)


def thread_from_swage(
    swage: Array,
    wound: Wound,
    rng: np.random.Generator,
    length_m: float = 0.12,
    n: int = 120,
    pad_half: float = 0.075,
) -> Array:
    """(n, 3) thread polyline: from the swage down to the pad on the -x side, then meandering.

    The thread stays on the -x side of the ridge (x < -W/2 - 2 mm), resting on the pad at
    z = its radius, so it never passes through the wound, and within ``pad_half`` of the centre.
    """
    r = 0.00025
    x_max = -wound.width_m / 2.0 - 0.002
    land = np.array([min(swage[0] - 0.008, x_max - 0.004), swage[1] - 0.01, r])
    drop = float(np.linalg.norm(land - swage))
    n_drop = max(8, int(n * drop / length_m))
    s = np.linspace(0.0, 1.0, n_drop)[:, None]
    ctrl = np.array([min(swage[0] - 0.002, x_max), swage[1] - 0.004, r])
    drop_pts = (1 - s) ** 2 * swage + 2 * (1 - s) * s * ctrl + s**2 * land
    # A smooth meander on the pad: the heading turns with a random, slowly varying curvature
    # and is steered away from the allowed region's edges (the ridge side, the pad's rim).
    n_pad = max(2, n - n_drop)
    step = max(length_m - drop, 0.01) / n_pad
    heading = np.deg2rad(-135.0) + rng.uniform(-0.5, 0.5)
    curvature = np.cumsum(rng.normal(0.0, 0.8, n_pad)) * 0.05 + rng.uniform(-2, 2)
    lo = np.array([-pad_half + 0.005, -pad_half + 0.005])
    hi = np.array([x_max - r - 0.002, pad_half - 0.005])
    margin = 0.012
    pts = [land]
    for k in range(n_pad - 1):
        p_xy = pts[-1][:2]
        push = np.clip((lo + margin - p_xy) / margin, 0, 1) - np.clip((p_xy - (hi - margin)) / margin, 0, 1)
        turn = curvature[k] * step * 10
        if np.any(push):
            want = np.arctan2(push[1], push[0])
            turn += 0.35 * np.linalg.norm(push) * np.angle(np.exp(1j * (want - heading)))
        heading += turn
        p = pts[-1] + step * np.array([np.cos(heading), np.sin(heading), 0.0])
        p[0] = min(p[0], x_max - r)
        p[:2] = np.clip(p[:2], -pad_half, pad_half)
        pts.append(p)
    return np.vstack([drop_pts[:-1], np.array(pts)])


def make_scene(scenario: Scenario, rng: np.random.Generator) -> Scene:
    """The default suturing start, deterministic by ``rng``.

    The needle hangs in g1's (PSM1's) jaw above the wound, its plane roughly facing the camera
    and its arc opening down (tip at +x, swage at -x); the thread runs from the swage down to
    the pad on the -x side; g2 (PSM2) is parked open on the -x side. Appearance comes from the
    scenario; the texture seed is drawn from ``rng``.
    """
    w = scenario.wound
    wound = Wound(length_m=w.length_m, width_m=w.width_m, height_m=w.height_m)
    nc = scenario.needle
    R_base = np.column_stack([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # arc up, normal -y
    roll = rng.uniform(-0.25, 0.25)
    yaw = rng.uniform(-0.35, 0.35)
    pitch = rng.uniform(-0.25, 0.25)
    R = (
        axis_angle_to_R(np.array([0.0, 0.0, 1.0]), yaw)
        @ axis_angle_to_R(np.array([1.0, 0.0, 0.0]), pitch)
        @ R_base
        @ axis_angle_to_R(np.array([0.0, 0.0, 1.0]), roll)
    )
    centre = np.array(
        [rng.uniform(-0.004, 0.006), rng.uniform(-0.012, 0.012), w.height_m + rng.uniform(0.008, 0.02)]
    )
    needle = Needle(radius_m=nc.radius_m, wire_diameter_m=nc.wire_diameter_m, T_world_needle=make_T(R, centre))
    # Keep the swage clear of the ridge so the thread drops beside it.
    clear = -w.width_m / 2.0 - 0.003 - needle.swage[0]
    if clear < 0:
        centre = centre + np.array([clear, 0.0, 0.0])
        needle = dataclasses.replace(needle, T_world_needle=make_T(R, centre))
    t_grasp = needle.arc_rad * rng.uniform(0.55, 0.72)
    approach = np.array([-0.15 + rng.uniform(-0.1, 0.1), -0.55 + rng.uniform(-0.1, 0.1), -0.8])
    g1 = grasp_needle(Gripper("g1", np.eye(4)), needle, t_grasp, approach)
    g2 = parked_gripper(
        "g2",
        np.array([-0.035 + rng.uniform(-0.005, 0.005), 0.015 + rng.uniform(-0.005, 0.005), 0.03]),
        np.array([0.5, -0.35, -0.8]),
        jaw_angle_rad=0.5,
    )
    thread = Thread(points_world=thread_from_swage(needle.swage, wound, rng))
    appearance = Appearance(
        light_intensity=scenario.lighting.intensity,
        needle_specularity=nc.specularity,
        sensor_sigma=scenario.noise.sensor_sigma,
        texture_seed=int(rng.integers(0, 2**31 - 1)),
    )
    return Scene(wound=wound, needle=needle, thread=thread, grippers=(g1, g2), appearance=appearance)
