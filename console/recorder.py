"""Every console run recorded as a ROS 2 bag (MCAP storage, written with rosbags).

A lab opens the recording in Foxglove (or `ros2 bag play` it into RViz). Topics, all
stamped with the source's time (wall seconds), frames as TF names:

====================================  =========================================  ===================
topic                                 type                                       rate
====================================  =========================================  ===================
/stereo/{left,right}/image_rect/      sensor_msgs/CompressedImage (JPEG)         <= ``image_hz``
compressed
/stereo/{left,right}/camera_info      sensor_msgs/CameraInfo (rectified)         with each image
/PSM{1,2}/measured_cp                 geometry_msgs/PoseStamped (arm base)       <= ``arm_hz``
/PSM{1,2}/jaw/measured_js             sensor_msgs/JointState                     <= ``arm_hz``
/tf_static                            tf2_msgs/TFMessage: camera_left -> PSMn_base  once
/stitch/plan                          visualization_msgs/MarkerArray (camera)    per plan
/stitch/needle                        visualization_msgs/MarkerArray (camera)    per estimate
/stitch/needle/pose                   geometry_msgs/PoseWithCovarianceStamped    per estimate
/stitch/events                        std_msgs/String (one JSON object)          per event
====================================  =========================================  ===================

Bounds: images are skipped (and one event says so) once the bag holds ``max_bytes``;
images and arm states beyond their rates are dropped, so a long run stays a few hundred
MB. The bag is written into ``<name>.partial/<name>/`` and moved to ``<name>/`` by
:meth:`RunRecorder.close`, so a ``<name>/`` folder is a complete recording. Log times are
the records' times, kept strictly increasing (two records in one clock tick, or one fed
late, get the next nanosecond), so players and the stamps agree.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from core.camera import StereoRig
from core.geometry import Array, R_to_wxyz
from core.robot import JointState, PoseStamped

CAMERA_FRAME = "camera_left"
ROS_ARMS = {"g1": "PSM1", "g2": "PSM2"}


class RecorderError(Exception):
    """The recording cannot be started or a record is malformed (nothing written for it)."""


@dataclass(frozen=True)
class RecorderLimits:
    """How much a run may record: bytes in all, images and arm states per second."""

    max_bytes: int = 2_000_000_000
    image_hz: float = 2.0  # the dashboard's live-view rate
    arm_hz: float = 20.0
    jpeg_quality: int = 85


TOPICS: dict[str, str] = {
    "/stereo/left/image_rect/compressed": "sensor_msgs/msg/CompressedImage",
    "/stereo/right/image_rect/compressed": "sensor_msgs/msg/CompressedImage",
    "/stereo/left/camera_info": "sensor_msgs/msg/CameraInfo",
    "/stereo/right/camera_info": "sensor_msgs/msg/CameraInfo",
    "/PSM1/measured_cp": "geometry_msgs/msg/PoseStamped",
    "/PSM2/measured_cp": "geometry_msgs/msg/PoseStamped",
    "/PSM1/jaw/measured_js": "sensor_msgs/msg/JointState",
    "/PSM2/jaw/measured_js": "sensor_msgs/msg/JointState",
    "/tf_static": "tf2_msgs/msg/TFMessage",
    "/stitch/plan": "visualization_msgs/msg/MarkerArray",
    "/stitch/needle": "visualization_msgs/msg/MarkerArray",
    "/stitch/needle/pose": "geometry_msgs/msg/PoseWithCovarianceStamped",
    "/stitch/events": "std_msgs/msg/String",
}


class RunRecorder:
    """Feed it what the run sees; :meth:`close` finishes the bag and returns its ``.mcap``.

    ``rig`` is the rectified stereo rig (the camera info written with every image).
    ``clock`` gives wall seconds for records fed without a time. Thread-safe.
    """

    def __init__(self, folder: str | Path, rig: StereoRig, name: str | None = None,
                 limits: RecorderLimits = RecorderLimits(), clock: Callable[[], float] = time.time) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        self.limits = limits
        self._clock = clock
        self._rig = rig
        self._ts = get_typestore(Stores.ROS2_HUMBLE)
        folder = Path(folder)
        name = name or time.strftime("run-%Y%m%d-%H%M%S", time.gmtime(clock()))
        self.path = folder / name
        self._partial = folder / f"{name}.partial"  # holds <name>/ (rosbags names the .mcap after it)
        if self.path.exists() or self._partial.exists():
            raise RecorderError(f"{self.path}: a recording of that name exists already")
        try:
            self._partial.mkdir(parents=True)
            self._writer = Writer(self._partial / name, version=9, storage_plugin=StoragePlugin.MCAP)
            self._writer.open()
            self._conns = {t: self._writer.add_connection(t, typ, typestore=self._ts) for t, typ in TOPICS.items()}
        except Exception as exc:  # noqa: BLE001 - OSError and rosbags' WriterError
            raise RecorderError(f"{folder}: cannot start a recording ({exc})") from None
        self._lock = threading.Lock()
        self._log_ns = 0
        self.bytes = 0
        self.counts: dict[str, int] = {t: 0 for t in TOPICS}
        self._last: dict[str, float] = {}
        self._images_full = False
        self._closed = False

    # ------------------------------------------------------------------ writing
    def _t(self, t_s: float | None) -> float:
        t = self._clock() if t_s is None else float(t_s)
        if not math.isfinite(t):
            raise RecorderError(f"record time must be finite, got {t_s!r}")
        return t

    def _due(self, key: str, t_s: float, hz: float) -> bool:
        """True (and counted as taken) if ``1/hz`` passed since the last record of ``key``."""
        with self._lock:
            last = self._last.get(key)
            if last is not None and last <= t_s < last + 1.0 / hz - 1e-9:
                return False
            self._last[key] = t_s
            return True

    def _write(self, items: list[tuple[str, Any]], t_s: float) -> None:
        """Serialise every message first, then write them at log time ``t_s`` (kept strictly
        increasing): a bad message writes none."""
        data = [(t, self._ts.serialize_cdr(m, TOPICS[t])) for t, m in items]
        with self._lock:
            if self._closed:
                raise RecorderError(f"{self.path}: the recording is closed")
            for topic, raw in data:
                self._log_ns = max(self._log_ns + 1, int(round(t_s * 1e9)))
                self._writer.write(self._conns[topic], self._log_ns, raw)
                self.bytes += len(raw)
                self.counts[topic] += 1

    def _header(self, t_s: float, frame: str):
        T = self._ts.types
        ns = int(round(t_s * 1e9))
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                        frame_id=frame)

    def _pose(self, Tm: Array):
        T = self._ts.types
        Tm = np.asarray(Tm, float)
        if Tm.shape != (4, 4) or not np.all(np.isfinite(Tm)):
            raise RecorderError("a pose must be a finite 4x4 transform")
        w, x, y, z = R_to_wxyz(Tm[:3, :3])
        p = Tm[:3, 3]
        return T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
            orientation=T["geometry_msgs/msg/Quaternion"](x=float(x), y=float(y), z=float(z), w=float(w)))

    def record_frame(self, left: Array, right: Array, t_s: float | None = None) -> bool:
        """A rectified stereo pair (H, W, 3) RGB; False if dropped (rate or size bound)."""
        import cv2

        t = self._t(t_s)
        K = self._rig.intrinsics
        for side, img in (("left", left), ("right", right)):
            if np.shape(img) != (K.height, K.width, 3):
                raise RecorderError(f"{side} image is {np.shape(img)}, the rig is {K.width}x{K.height} RGB")
        if self._images_full:
            return False
        if self.bytes >= self.limits.max_bytes:
            self._images_full = True
            self.record_event("recording", {"images": "stopped", "reason": f"bag reached {self.limits.max_bytes} bytes"}, t)
            return False
        if not self._due("image", t, self.limits.image_hz):
            return False
        Ty = self._ts.types
        items = []
        for side, img in (("left", left), ("right", right)):
            ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(img, np.uint8), cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, self.limits.jpeg_quality])
            if not ok:
                raise RecorderError(f"cannot JPEG-encode the {side} image")
            frame = f"camera_{side}"
            items.append((f"/stereo/{side}/camera_info", self._camera_info(side, t)))
            items.append((f"/stereo/{side}/image_rect/compressed", Ty["sensor_msgs/msg/CompressedImage"](
                header=self._header(t, frame), format="jpeg", data=np.frombuffer(jpg.tobytes(), np.uint8))))
        self._write(items, t)
        return True

    def _camera_info(self, side: str, t_s: float):
        Ty = self._ts.types
        K = self._rig.intrinsics
        Km = np.array([[K.fx, 0.0, K.cx], [0.0, K.fy, K.cy], [0.0, 0.0, 1.0]])
        P = np.hstack([Km, np.zeros((3, 1))])
        if side == "right":
            P[0, 3] = -K.fx * self._rig.baseline_m
        return Ty["sensor_msgs/msg/CameraInfo"](
            header=self._header(t_s, f"camera_{side}"), height=K.height, width=K.width,
            distortion_model="plumb_bob", d=np.zeros(5), k=Km.reshape(-1), r=np.eye(3).reshape(-1),
            p=P.reshape(-1), binning_x=0, binning_y=0,
            roi=Ty["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))

    def record_registration(self, T_left_base: Mapping[str, Array], t_s: float | None = None) -> None:
        """Each arm's base in the left camera frame, as ``/tf_static`` (so viewers place the arms)."""
        Ty = self._ts.types
        t = self._t(t_s)
        tfs = []
        for arm, T in T_left_base.items():
            p = self._pose(T)
            tfs.append(Ty["geometry_msgs/msg/TransformStamped"](
                header=self._header(t, CAMERA_FRAME), child_frame_id=f"{ROS_ARMS[arm]}_base",
                transform=Ty["geometry_msgs/msg/Transform"](
                    translation=Ty["geometry_msgs/msg/Vector3"](x=p.position.x, y=p.position.y, z=p.position.z),
                    rotation=p.orientation)))
        self._write([("/tf_static", Ty["tf2_msgs/msg/TFMessage"](transforms=tfs))], t)

    def record_arms(self, poses: Mapping[str, PoseStamped], jaws: Mapping[str, JointState],
                    t_s: float | None = None) -> bool:
        """Both arms' ``measured_cp`` (base frame) and jaw; False if dropped by the rate bound."""
        t = self._t(t_s)
        if not self._due("arms", t, self.limits.arm_hz):
            return False
        Ty = self._ts.types
        items = []
        for arm, ps in poses.items():
            ros = ROS_ARMS[arm]
            items.append((f"/{ros}/measured_cp", Ty["geometry_msgs/msg/PoseStamped"](
                header=self._header(ps.t_s, f"{ros}_base"), pose=self._pose(ps.T))))
        for arm, js in jaws.items():
            ros = ROS_ARMS[arm]
            items.append((f"/{ros}/jaw/measured_js", Ty["sensor_msgs/msg/JointState"](
                header=self._header(js.t_s, ""), name=["jaw"], position=np.asarray(js.position, float).reshape(-1),
                velocity=np.asarray(js.velocity, float).reshape(-1), effort=np.zeros(0))))
        self._write(items, t)
        return True

    def _marker(self, t_s: float, ns: str, mid: int, kind: int, points: Array, rgb: tuple[float, float, float],
                scale: float):
        Ty = self._ts.types
        pts = np.asarray(points, float).reshape(-1, 3)
        if not np.all(np.isfinite(pts)):
            raise RecorderError(f"{ns}: marker points must be finite")
        P = Ty["geometry_msgs/msg/Point"]
        return Ty["visualization_msgs/msg/Marker"](
            header=self._header(t_s, CAMERA_FRAME), ns=ns, id=mid, type=kind, action=0,
            pose=self._pose(np.eye(4)),
            scale=Ty["geometry_msgs/msg/Vector3"](x=scale, y=scale, z=scale),
            color=Ty["std_msgs/msg/ColorRGBA"](r=rgb[0], g=rgb[1], b=rgb[2], a=1.0),
            lifetime=Ty["builtin_interfaces/msg/Duration"](sec=0, nanosec=0), frame_locked=False,
            points=[P(x=float(a), y=float(b), z=float(c)) for a, b, c in pts], colors=[],
            texture_resource="", texture=Ty["sensor_msgs/msg/CompressedImage"](
                header=self._header(t_s, ""), format="", data=np.zeros(0, np.uint8)),
            uv_coordinates=[], text="", mesh_resource="",
            mesh_file=Ty["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
            mesh_use_embedded_materials=False)

    def record_plan(self, plan: Any, t_s: float | None = None) -> None:
        """A ``core.alignment.SuturePlan`` (left camera frame) as markers: insertion points
        (blue spheres), extraction points (orange), bites (white lines), the centre line."""
        Ty = self._ts.types
        t = self._t(t_s)
        M = Ty["visualization_msgs/msg/Marker"]
        bites = np.stack([plan.insertion, plan.extraction], axis=1).reshape(-1, 3)
        markers = [
            self._marker(t, "plan/insertion", 0, M.SPHERE_LIST, plan.insertion, (0.16, 0.47, 1.0), 0.002),
            self._marker(t, "plan/extraction", 1, M.SPHERE_LIST, plan.extraction, (1.0, 0.55, 0.0), 0.002),
            self._marker(t, "plan/bites", 2, M.LINE_LIST, bites, (1.0, 1.0, 1.0), 0.0005),
            self._marker(t, "plan/centreline", 3, M.LINE_STRIP, plan.centreline, (1.0, 1.0, 0.0), 0.0005),
        ]
        self._write([("/stitch/plan", Ty["visualization_msgs/msg/MarkerArray"](markers=markers))], t)

    def record_needle(self, est: Any, t_s: float | None = None) -> None:
        """A ``core.needle.pose.NeedlePose`` (left camera frame): its arc as a line strip,
        tip and swage as spheres, and the pose with a 6x6 covariance (see :func:`pose_covariance`).
        A ``NeedleNotFound`` is recorded as an event."""
        t = self._t(t_s)
        if not getattr(est, "found", False):
            self.record_event("needle_not_found", {"reason": getattr(est, "reason", "")}, t)
            return
        Ty = self._ts.types
        M = Ty["visualization_msgs/msg/Marker"]
        T = est.T_left_needle
        x = est.tip - est.center
        sw = est.swage - est.center
        arc = math.atan2(float(np.cross(x, sw) @ est.normal), float(x @ sw)) % (2 * math.pi)
        a = np.linspace(0.0, arc, 48)
        pts = (T @ np.stack([est.radius_m * np.cos(a), est.radius_m * np.sin(a), 0 * a, 1 + 0 * a]))[:3].T
        markers = [
            self._marker(t, "needle/arc", 0, M.LINE_STRIP, pts, (0.8, 0.8, 0.85), 0.0008),
            self._marker(t, "needle/tip", 1, M.SPHERE_LIST, est.tip, (1.0, 0.2, 0.2), 0.0015),
            self._marker(t, "needle/swage", 2, M.SPHERE_LIST, est.swage, (0.2, 1.0, 0.2), 0.0015),
        ]
        pose = Ty["geometry_msgs/msg/PoseWithCovarianceStamped"](
            header=self._header(t, CAMERA_FRAME), pose=Ty["geometry_msgs/msg/PoseWithCovariance"](
                pose=self._pose(T), covariance=pose_covariance(est).reshape(-1)))
        self._write([("/stitch/needle", Ty["visualization_msgs/msg/MarkerArray"](markers=markers)),
                     ("/stitch/needle/pose", pose)], t)

    def record_event(self, kind: str, data: Mapping[str, Any] | None = None, t_s: float | None = None) -> None:
        """One event as a JSON object ``{**data, "t": seconds, "kind": ...}`` (``t`` and
        ``kind`` are the recorder's). A console log record's data comes with its ``seq``,
        ``run_id``, ``t_s`` (the run's clock) and ``hash`` (``console.recording``)."""
        t = self._t(t_s)
        try:
            text = json.dumps({**(data or {}), "t": t, "kind": kind}, allow_nan=False, default=str)
        except ValueError as exc:
            raise RecorderError(f"event {kind!r}: numbers must be finite ({exc})") from None
        self._write([("/stitch/events", self._ts.types["std_msgs/msg/String"](data=text))], t)

    def close(self) -> Path:
        """Finish the bag and move it to its final name; the path of its ``.mcap`` file."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._writer.close()
                os.replace(self._partial / self.path.name, self.path)
                self._partial.rmdir()
        return next(self.path.glob("*.mcap"))

    def __enter__(self) -> "RunRecorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def pose_covariance(est: Any) -> Array:
    """The 6x6 covariance (x, y, z, rotation about x, y, z; camera frame) of a needle pose.

    Position: the centre's 3x3 block. Rotation: a small rotation w moves the normal by
    w x n, so rotations off the normal have covariance [n]x Sigma_n [n]x^T; the rotation
    about the normal moves the tip along the arc's tangent t by r w, so its variance is
    t^T Sigma_tip t / r^2.
    """
    from core.needle.pose import L, N

    cov = np.asarray(est.covariance, float)
    n = np.asarray(est.normal, float)
    nx = np.array([[0.0, -n[2], n[1]], [n[2], 0.0, -n[0]], [-n[1], n[0], 0.0]])
    x = est.tip - est.center
    tangent = np.cross(n, x / np.linalg.norm(x))
    out = np.zeros((6, 6))
    out[:3, :3] = cov[:3, :3]
    out[3:, 3:] = nx @ cov[N, N] @ nx.T + (tangent @ cov[L, L] @ tangent) / est.radius_m**2 * np.outer(n, n)
    return out
