"""A console recording (``console.recorder``'s MCAP bag) read back for replay, read-only.

Everything small is read at once (arm poses, registration, plans, needle estimates,
events); images stay in the bag and are decoded when a view asks for the pair nearest a
time. Times are the recording's stamps (wall seconds); frames as the recorder names them
(arm poses in their bases, markers in ``camera_left``).
"""

from __future__ import annotations

import bisect
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from core.geometry import Array, make_T, wxyz_to_R


class RecordingError(ValueError):
    """The file is not a stitch recording that can be replayed."""


def _stamp(m: Any) -> float:
    return m.header.stamp.sec + m.header.stamp.nanosec * 1e-9


def _T(pose: Any) -> Array:
    q = pose.orientation
    return make_T(wxyz_to_R(np.array([q.w, q.x, q.y, q.z])), [pose.position.x, pose.position.y, pose.position.z])


@dataclass
class Recording:
    """What a run recorded; see the module docstring. Close with :meth:`close`."""

    path: Path
    topics: dict[str, tuple[str, int]]
    t0_s: float
    t1_s: float
    registration: dict[str, Array] = field(default_factory=dict)  # arm -> T_left_base
    arm_t: dict[str, Array] = field(default_factory=dict)  # arm -> (N,) seconds
    arm_T: dict[str, Array] = field(default_factory=dict)  # arm -> (N, 4, 4) T_base_tool
    plans: list[tuple[float, dict[str, Array]]] = field(default_factory=list)  # ns -> (K, 3) points
    needles: list[tuple[float, Array]] = field(default_factory=list)  # (48, 3) arc, camera frame
    events: list[dict[str, Any]] = field(default_factory=list)
    _image_t: list[float] = field(default_factory=list)
    _image_log_ns: list[int] = field(default_factory=list)
    _reader: Any = None

    @property
    def n_images(self) -> int:
        return len(self._image_t)

    def arm_pose(self, arm: str, t_s: float) -> Array | None:
        """The arm's last recorded ``T_base_tool`` at or before ``t_s`` (None before the first)."""
        ts = self.arm_t.get(arm)
        if ts is None or len(ts) == 0 or t_s < ts[0]:
            return None
        return self.arm_T[arm][int(np.searchsorted(ts, t_s, side="right")) - 1]

    def latest(self, items: list[tuple[float, Any]], t_s: float) -> Any:
        i = bisect.bisect_right([t for t, _ in items], t_s) - 1
        return items[i][1] if i >= 0 else None

    def image_pair(self, t_s: float) -> tuple[Array, Array] | None:
        """The recorded stereo pair at or before ``t_s``, decoded (RGB), or None."""
        from console.backends.cameras import decode_image

        i = bisect.bisect_right(self._image_t, t_s) - 1
        if i < 0:
            return None
        log = self._image_log_ns[i]
        conns = [c for c in self._reader.connections if c.topic.endswith("image_rect/compressed")]
        got = {}
        for c, _, raw in self._reader.messages(connections=conns, start=log - 1_000_000, stop=log + 1_000_000):
            m = self._reader.deserialize(raw, c.msgtype)
            if abs(_stamp(m) - self._image_t[i]) < 1e-6:
                got["left" if "/left/" in c.topic else "right"] = decode_image(m, c.topic)
        return (got["left"], got["right"]) if len(got) == 2 else None

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None


def open_recording(path: str | Path) -> Recording:
    """Read a recording (its ``.mcap`` or its folder); RecordingError saying why not."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    p = Path(path)
    if not p.exists():
        raise RecordingError(f"{p}: recording not found")
    try:
        reader = AnyReader([p], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:  # noqa: BLE001 - rosbags raises many kinds for a bad file
        raise RecordingError(f"{p}: cannot read the recording ({exc})") from None
    counts: dict[str, int] = {}
    for c in reader.connections:
        counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
    topics = {c.topic: (c.msgtype, counts[c.topic]) for c in reader.connections}
    if "/stitch/events" not in topics:
        reader.close()
        raise RecordingError(f"{p}: not a stitch recording (no /stitch/events topic)")
    rec = Recording(p, topics, reader.start_time * 1e-9, reader.end_time * 1e-9, _reader=reader)
    small = [c for c in reader.connections if not c.topic.startswith("/stereo/")]
    arm_t: dict[str, list[float]] = {}
    arm_T: dict[str, list[Array]] = {}
    for c, _, raw in reader.messages(connections=small):
        m = reader.deserialize(raw, c.msgtype)
        if c.topic.endswith("/measured_cp"):
            arm = {"/PSM1/measured_cp": "g1", "/PSM2/measured_cp": "g2"}.get(c.topic)
            if arm:
                arm_t.setdefault(arm, []).append(_stamp(m))
                arm_T.setdefault(arm, []).append(_T(m.pose))
        elif c.topic == "/tf_static":
            for tf in m.transforms:
                arm = {"PSM1_base": "g1", "PSM2_base": "g2"}.get(tf.child_frame_id)
                if arm:
                    tr, q = tf.transform.translation, tf.transform.rotation
                    rec.registration[arm] = make_T(wxyz_to_R(np.array([q.w, q.x, q.y, q.z])), [tr.x, tr.y, tr.z])
        elif c.topic == "/stitch/plan":
            pts = {mk.ns: np.array([[q.x, q.y, q.z] for q in mk.points]) for mk in m.markers}
            rec.plans.append((_stamp(m.markers[0]) if m.markers else 0.0, pts))
        elif c.topic == "/stitch/needle":
            arc = next((mk for mk in m.markers if mk.ns == "needle/arc"), None)
            if arc is not None:
                rec.needles.append((_stamp(arc), np.array([[q.x, q.y, q.z] for q in arc.points])))
        elif c.topic == "/stitch/events":
            try:
                rec.events.append(json.loads(m.data))
            except json.JSONDecodeError:
                rec.events.append({"kind": "unreadable", "text": m.data})
    rec.arm_t = {a: np.asarray(v) for a, v in arm_t.items()}
    rec.arm_T = {a: np.asarray(v) for a, v in arm_T.items()}
    left = [c for c in reader.connections if c.topic == "/stereo/left/image_rect/compressed"]
    for c, log, raw in reader.messages(connections=left):
        rec._image_t.append(_stamp(reader.deserialize(raw, c.msgtype)))
        rec._image_log_ns.append(log)
    return rec
