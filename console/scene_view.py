"""From the controller's status to view data (world frame, metres): the one place where it
is built, for the 3D view's frame (:class:`SceneView`) and for the status's plan and needle
(:func:`plan_world`, :func:`needle_world`).

The scene pointcloud is what the camera measured: SGBM on a half-size copy of the newest
stereo pair the camera delivered (the frames perception used), voxel-downsampled, recomputed
when that pair changed and at most once per subtask, plan or stitch. Plan and needle come in
the left camera frame and are mapped with ``T_world_left``; a simulator's world adds the
true grippers, thread, stitches and needle; on a real robot the grippers are the arms'
measured poses.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from console.snapshots import get as _get
from console.viewer import NeedleCircle, ViewFrame
from core.control.controller import RunStatus
from core.control.ports import FrameSource
from core.geometry import Array, transform_points
from core.sim.task_world import WorldView
from core.stereo import DisparityFactory
from core.suture_plan import SuturePlan

SCENE_VOXEL_M = 0.0015  # ~15k points over the 18 cm work site: light for the browser
WORK_SITE_HALF_M = 0.09  # the cloud kept: the work site, not stereo outliers far off
IMAGE_STEP = 4  # the camera image in the 3D view, every 4th pixel


PIN_ABOVE_TOP_M = 0.003  # a bite's pin ends this far above the wound's top plane


def plan_pins(plan: SuturePlan) -> np.ndarray:
    """(2n, 2, 3) segments from each insertion, then each extraction point, up the top plane's
    normal to ``PIN_ABOVE_TOP_M`` above it, in the plan's frame: the bites lie on the walls,
    below the top, behind the wall from most views; a pin shows where each one is."""
    normal, point = np.asarray(plan.top_plane.normal, float), np.asarray(plan.top_plane.point, float)
    bites = np.vstack([plan.insertion, plan.extraction])
    below = (point - bites) @ normal  # how far each bite lies below the top plane
    return np.stack([bites, bites + (below + PIN_ABOVE_TOP_M)[:, None] * normal], axis=1)


class SceneView:
    """Builds :class:`console.viewer.ViewFrame` s from a run's snapshots (called off the loop).

    ``status`` returns the run's :class:`RunStatus`; ``camera`` is the run's frame source;
    ``distance_m`` the working distance the stereo search is centred on; ``backend_factory``
    the disparity backends perception uses (``core.stereo.DisparityFactory``; default SGBM).
    """

    def __init__(self, status: Any, camera: FrameSource, T_world_left: Array, distance_m: float,
                 backend_factory: DisparityFactory | None = None) -> None:
        from core.stereo import SgbmBackend

        self._status, self._camera = status, camera
        self._backend_factory = backend_factory or SgbmBackend.for_rig
        self.T_world_left = np.asarray(T_world_left, float)
        self._distance_m = distance_m
        self._scene_key: tuple | None = None
        self._scene: tuple[Array, Array] | None = None
        self._scene_version = 0
        self._image_seq: int | None = None
        self._image_version = 0

    def _scene_cloud(self, left: Array, right: Array) -> tuple[Array, Array]:
        from core.stereo import pointcloud, resize_image, scaled_rig, voxel_downsample

        rig2 = scaled_rig(self._camera.rig, 0.5)
        L, R = resize_image(left, rig2), resize_image(right, rig2)
        d = self._distance_m
        disp = self._backend_factory(rig2, 0.6 * d, 1.5 * d).compute(L, R)
        cloud = pointcloud(disp, rig2, L)  # left camera frame
        Pw = transform_points(self.T_world_left, cloud.points)
        h = WORK_SITE_HALF_M
        keep = (np.abs(Pw[:, 0]) < h) & (np.abs(Pw[:, 1]) < h) & (Pw[:, 2] > -0.01) & (Pw[:, 2] < 0.08)
        down = voxel_downsample(cloud.select(keep), SCENE_VOXEL_M)  # one point per voxel
        return (transform_points(self.T_world_left, down.points).astype(np.float32),
                np.asarray(down.colours, dtype=np.uint8))

    def frame(self) -> ViewFrame:
        s: RunStatus = self._status()
        T = self.T_world_left
        w = s.world if isinstance(s.world, WorldView) else None  # a simulator's world, else none
        latest = self._camera.latest()
        key = (s.plan_hash, s.phase, s.suture, 0 if w is None else len(w.stitches_world))
        if latest is not None and s.plan is not None and key != self._scene_key:
            self._scene_key = key
            self._scene = self._scene_cloud(latest.left, latest.right)
            self._scene_version += 1
        if latest is not None and latest.seq != self._image_seq:
            self._image_seq = latest.seq
            self._image_version += 1
        K = self._camera.rig.intrinsics
        plan = None if s.plan is None else s.plan.in_frame(T, "world")
        return ViewFrame(
            grippers=self._grippers(s, w),
            thread=None if w is None else w.thread_points_world,
            stitches=() if w is None else tuple(w.stitches_world),
            needle_points=None if w is None else w.needle_points_world,
            needle=self._needle(s),
            plan_hash=s.plan_hash if plan is not None else "",
            suture_hash=s.suture_hash if plan is not None else "",
            insertion=None if plan is None else plan.insertion,
            extraction=None if plan is None else plan.extraction,
            next_index=s.suture - 1,
            centreline=None if plan is None else plan.centreline,
            pins=None if plan is None else plan_pins(plan),
            scene_points=None if self._scene is None else self._scene[0],
            scene_colors=None if self._scene is None else self._scene[1],
            scene_version=self._scene_version,
            image=None if latest is None else latest.left[::IMAGE_STEP, ::IMAGE_STEP].copy(),
            image_version=self._image_version,
            T_world_left=T,
            fov_y_rad=float(2 * np.arctan(K.height / (2 * K.fy))),
            aspect=K.width / K.height,
        )

    def _grippers(self, s: RunStatus, w: WorldView | None) -> tuple[tuple[str, Array, float], ...]:
        if w is not None:  # the simulator knows where the tools truly are
            return tuple((g, T, float(w.jaw_rad.get(g, 0.0))) for g, T in w.gripper_poses_world.items())
        return tuple((g, self.T_world_left @ a.T_left_tool, float(a.jaw_rad or 0.0))
                     for g, a in s.robot.items() if a.T_left_tool is not None)

    def _needle(self, s: RunStatus) -> NeedleCircle | None:
        if s.needle is None:
            return None
        n = s.needle.in_frame(self.T_world_left)
        return NeedleCircle(n.center, n.normal, n.radius_m, n.tip, n.swage, centre_sigma_m(n.covariance),
                            n.quality.value)


def centre_sigma_m(covariance: Any) -> float:
    """The needle centre's 1-sigma (RMS over the axes) from the 13x13 estimate covariance,
    the size the views draw its uncertainty at (0 where no covariance is known)."""
    cov = np.asarray(covariance, dtype=float)
    return float(np.sqrt(max(np.trace(cov[:3, :3]), 0.0) / 3.0)) if cov.shape == (13, 13) else 0.0


def plan_world(snapshot: Any, T_world_left: Array | None) -> dict[str, Any] | None:
    """The current plan (``core.suture_plan.SuturePlan``, left camera frame) in the world
    frame (``SuturePlan.in_frame``); without ``T_world_left`` (a replay), as it is."""
    plan, h = _get(snapshot, "plan"), _get(snapshot, "plan_hash")
    if plan is None or not h:
        return None
    if T_world_left is not None:
        plan = plan.in_frame(T_world_left, "world")
    return {
        "hash": h,
        "suture_hash": _get(snapshot, "suture_hash", "") or "",  # the current suture's (approvals name it)
        "n": int(_get(plan, "n", len(_get(plan, "insertion")))),
        "insertion": np.asarray(_get(plan, "insertion"), dtype=float),
        "extraction": np.asarray(_get(plan, "extraction"), dtype=float),
        "centreline": np.asarray(_get(plan, "centreline"), dtype=float),
        "frame": "world" if T_world_left is not None else "left_camera",
    }


def needle_world(snapshot: Any, T_world_left: Array | None) -> dict[str, Any] | None:
    """The last needle estimate (``core.needle.pose.NeedlePose``) in the world frame
    (``NeedlePose.in_frame``); without ``T_world_left`` (a replay), as it is."""
    pose = _get(snapshot, "needle")
    if pose is None:
        return None if _get(snapshot, "needle_found") is None else {"found": False}
    if T_world_left is not None:
        pose = pose.in_frame(T_world_left)
    return {
        "found": True,
        "center_world": np.asarray(_get(pose, "center"), dtype=float),
        "normal_world": np.asarray(_get(pose, "normal"), dtype=float),
        "tip_world": np.asarray(_get(pose, "tip"), dtype=float),
        "swage_world": np.asarray(_get(pose, "swage"), dtype=float),
        "radius_m": float(_get(pose, "radius_m")),
        "sigma_m": centre_sigma_m(_get(pose, "covariance")),
        "confidence": float(_get(pose, "confidence", 0.0)),
        "quality": _get(pose, "quality", ""),
        "n_measurements": int(_get(pose, "n_measurements", 0)),
    }
