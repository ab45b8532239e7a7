"""A console recording (``console.recorder``'s MCAP bag) read back for replay, read-only.

Everything small is read at once (arm poses, registration, plans, needle estimates,
events); images stay in the bag and are decoded when a view asks for the pair nearest a
time. Times are the recording's stamps (wall seconds); frames as the recorder names them
(arm poses in their bases, markers in ``camera_left``).
"""

from __future__ import annotations

import bisect
import json
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from core.camera import StereoRig
from core.geometry import Array, make_T, wxyz_to_R


class RecordingError(ValueError):
    """The file is not a stitch recording that can be replayed."""


MCAP_MAGIC = b"\x89MCAP0\r\n"
# Keys the recording feed sets beside a log record's data (``console.recording.event_record``).
_RECORD_KEYS = ("t", "kind", "seq", "run_id", "t_s", "hash")


@dataclass(frozen=True)
class LogRecord:
    """One event of the recording as the console's log had it (``console.store.Record``'s
    fields): ``seq`` counts the recording's events from 1 (the log's own seq is
    ``log_seq``), ``t_wall`` its wall time, ``t_s`` the run's clock (the wall time since the
    recording began where a record has none), ``hash`` the log's ('' where not recorded)."""

    seq: int
    run_id: str
    t_wall: float
    t_s: float
    kind: str
    data: dict[str, Any]
    log_seq: int | None = None
    prev_hash: str = ""
    hash: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"seq": self.seq, "run_id": self.run_id, "t_wall": self.t_wall, "t_s": self.t_s,
                "kind": self.kind, "data": self.data, "log_seq": self.log_seq,
                "prev_hash": self.prev_hash, "hash": self.hash}


def log_records(events: list[dict[str, Any]], t0_s: float, run_id: str) -> list[LogRecord]:
    """The recorded events (JSON objects) as log records in time order (the recorder's own
    events can be written a moment before log records drained late)."""
    out: list[LogRecord] = []
    ordered = sorted(events, key=lambda e: float(e["t"]) if isinstance(e.get("t"), (int, float)) else t0_s)
    for i, e in enumerate(ordered, start=1):
        t = float(e.get("t", t0_s))
        data = {k: v for k, v in e.items() if k not in _RECORD_KEYS}
        t_s = e.get("t_s")
        seq = e.get("seq")
        out.append(LogRecord(i, str(e.get("run_id") or run_id), t, float(t_s) if isinstance(t_s, (int, float)) else t - t0_s,
                             str(e.get("kind", "")), data, seq if isinstance(seq, int) else None,
                             out[-1].hash if out else "", str(e.get("hash", ""))))
    return out


def _stamp(m: Any) -> float:
    return m.header.stamp.sec + m.header.stamp.nanosec * 1e-9


def _T(pose: Any) -> Array:
    q = pose.orientation
    return make_T(wxyz_to_R(np.array([q.w, q.x, q.y, q.z])), [pose.position.x, pose.position.y, pose.position.z])


@dataclass
class RecordedNeedle:
    """A recorded needle estimate, left camera frame (m): its arc (48, 3), tip and swage
    (3,), and where recorded the pose ``T_left_needle`` (4, 4; z the circle's normal) with
    its 6x6 covariance (x, y, z, rotations; ``console.recorder.pose_covariance``)."""

    arc: Array
    tip: Array
    swage: Array
    T_left_needle: Array | None = None
    covariance6: Array | None = None

    @property
    def center(self) -> Array:
        return self.T_left_needle[:3, 3] if self.T_left_needle is not None else self.arc.mean(axis=0)

    @property
    def radius_m(self) -> float:
        return float(np.median(np.linalg.norm(self.arc - self.center, axis=1)))


@dataclass
class Recording:
    """What a run recorded; see the module docstring. Close with :meth:`close`."""

    path: Path
    topics: dict[str, tuple[str, int]]
    t0_s: float
    t1_s: float
    rig: StereoRig | None = None  # the rectified rig of the recorded camera info
    registration: dict[str, Array] = field(default_factory=dict)  # arm -> T_left_base
    arm_t: dict[str, Array] = field(default_factory=dict)  # arm -> (N,) seconds
    arm_T: dict[str, Array] = field(default_factory=dict)  # arm -> (N, 4, 4) T_base_tool
    jaw_t: dict[str, Array] = field(default_factory=dict)  # arm -> (M,) seconds
    jaw_rad: dict[str, Array] = field(default_factory=dict)  # arm -> (M,) jaw angle
    plans: list[tuple[float, dict[str, Array]]] = field(default_factory=list)  # ns -> (K, 3) points
    needles: list[tuple[float, "RecordedNeedle"]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    _image_t: list[float] = field(default_factory=list)
    _image_log_ns: list[int] = field(default_factory=list)
    _reader: Any = None
    _lock: threading.Lock = field(default_factory=threading.Lock)  # one image read at a time

    @property
    def n_images(self) -> int:
        return len(self._image_t)

    @property
    def run_id(self) -> str:
        """The console run recorded (its log's run id; else the bag's name)."""
        ids = [e["run_id"] for e in self.events if isinstance(e.get("run_id"), str)]
        return ids[0] if ids else self.path.stem.removeprefix("run-")

    def records(self) -> list[LogRecord]:
        return log_records(self.events, self.t0_s, self.run_id)

    def image_index(self, t_s: float) -> int:
        """The index of the stereo pair recorded at or before ``t_s`` (-1 before the first)."""
        return bisect.bisect_right(self._image_t, t_s) - 1

    def jaw(self, arm: str, t_s: float) -> float | None:
        """The arm's last recorded jaw angle (rad) at or before ``t_s``."""
        ts = self.jaw_t.get(arm)
        if ts is None or len(ts) == 0 or t_s < ts[0]:
            return None
        return float(self.jaw_rad[arm][int(np.searchsorted(ts, t_s, side="right")) - 1])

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
        i = self.image_index(t_s)
        return None if i < 0 else self.image_pair_at(i)

    def image_pair_at(self, i: int) -> tuple[Array, Array] | None:
        """The ``i``-th recorded stereo pair, decoded (RGB), or None if the bag lacks a side."""
        from console.backends.cameras import decode_image

        with self._lock:
            if self._reader is None:
                raise RecordingError(f"{self.path}: the recording is closed")
            return self._pair_at(i, decode_image)

    def _pair_at(self, i: int, decode_image: Any) -> tuple[Array, Array] | None:
        log = self._image_log_ns[i]
        conns = [c for c in self._reader.connections if c.topic.endswith("image_rect/compressed")]
        got = {}
        for c, _, raw in self._reader.messages(connections=conns, start=log - 1_000_000, stop=log + 1_000_000):
            m = self._reader.deserialize(raw, c.msgtype)
            if abs(_stamp(m) - self._image_t[i]) < 1e-6:
                got["left" if "/left/" in c.topic else "right"] = decode_image(m, c.topic)
        return (got["left"], got["right"]) if len(got) == 2 else None

    def close(self) -> None:
        with self._lock:
            if self._reader is not None:
                self._reader.close()
                self._reader = None


def _why_unreadable(p: Path, exc: Exception) -> str:
    """One sentence on why rosbags could not open ``p``: not a bag, or a cut-off one."""
    mcaps = [p] if p.is_file() else sorted(p.glob("*.mcap"))
    head = b""
    if mcaps:
        with open(mcaps[0], "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    if head == MCAP_MAGIC:
        return (f"{p}: the recording is truncated or damaged ({exc}); a console stopped before it "
                "closed the bag leaves it so (its folder ends in .partial)")
    if p.is_file() and p.suffix not in (".mcap", ".db3"):
        return f"{p}: not a ROS 2 bag (an .mcap file or a bag folder)"
    return f"{p}: cannot read the recording: not a ROS 2 bag ({exc})"


def _rig(info: dict[str, Any]) -> StereoRig | None:
    from console.backends.cameras import CameraError, rectification_from_info

    if "left" not in info or "right" not in info:
        return None
    try:
        return rectification_from_info(info["left"], info["right"], rectified=True).rig
    except CameraError:
        return None


def open_recording(path: str | Path) -> Recording:
    """Read a recording (its ``.mcap`` or its folder); RecordingError saying why not: not a
    bag, a truncated bag, a bag that is not a stitch recording (no ``/stitch/events``)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    p = Path(path)
    if not p.exists():
        raise RecordingError(f"{p}: recording not found")
    try:
        reader = AnyReader([p], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:  # noqa: BLE001 - rosbags raises many kinds for a bad file
        raise RecordingError(_why_unreadable(p, exc)) from None
    try:
        return _read(p, reader)
    except RecordingError:
        reader.close()
        raise
    except Exception as exc:  # noqa: BLE001 - a damaged chunk surfaces while reading
        reader.close()
        raise RecordingError(f"{p}: the recording is damaged ({type(exc).__name__}: {exc})") from None


def _read(p: Path, reader: Any) -> Recording:
    counts: dict[str, int] = {}
    for c in reader.connections:
        counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
    topics = {c.topic: (c.msgtype, counts[c.topic]) for c in reader.connections}
    if "/stitch/events" not in topics:
        raise RecordingError(f"{p}: not a stitch recording (no /stitch/events topic)")
    rec = Recording(p, topics, reader.start_time * 1e-9, reader.end_time * 1e-9, _reader=reader)
    small = [c for c in reader.connections if not c.topic.endswith("/compressed")]
    arm_t: dict[str, list[float]] = {}
    arm_T: dict[str, list[Array]] = {}
    jaw_t: dict[str, list[float]] = {}
    jaw: dict[str, list[float]] = {}
    info: dict[str, Any] = {}
    poses: dict[float, tuple[Array, Array]] = {}
    for c, _, raw in reader.messages(connections=small):
        m = reader.deserialize(raw, c.msgtype)
        if c.topic.endswith("/camera_info"):
            side = "left" if "/left/" in c.topic else "right"
            info.setdefault(side, m)
        elif c.topic.endswith("/jaw/measured_js"):
            arm = {"/PSM1/jaw/measured_js": "g1", "/PSM2/jaw/measured_js": "g2"}.get(c.topic)
            if arm and len(m.position):
                jaw_t.setdefault(arm, []).append(_stamp(m))
                jaw.setdefault(arm, []).append(float(m.position[0]))
        elif c.topic.endswith("/measured_cp"):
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
            pts = {mk.ns: np.array([[q.x, q.y, q.z] for q in mk.points]) for mk in m.markers}
            if "needle/arc" in pts:
                rec.needles.append((_stamp(m.markers[0]), RecordedNeedle(
                    pts["needle/arc"], pts.get("needle/tip", pts["needle/arc"][-1:])[0],
                    pts.get("needle/swage", pts["needle/arc"][:1])[0])))
        elif c.topic == "/stitch/needle/pose":
            poses[round(_stamp(m), 6)] = (_T(m.pose.pose), np.asarray(m.pose.covariance, float).reshape(6, 6))
        elif c.topic == "/stitch/events":
            try:
                rec.events.append(json.loads(m.data))
            except json.JSONDecodeError:
                rec.events.append({"kind": "unreadable", "text": m.data})
    rec.arm_t = {a: np.asarray(v) for a, v in arm_t.items()}
    rec.arm_T = {a: np.asarray(v) for a, v in arm_T.items()}
    rec.jaw_t = {a: np.asarray(v) for a, v in jaw_t.items()}
    rec.jaw_rad = {a: np.asarray(v) for a, v in jaw.items()}
    rec.rig = _rig(info)
    times = [e["t"] for e in rec.events if isinstance(e.get("t"), (int, float))]
    if times:  # the run's first records (written as the recording started) begin the playback
        rec.t0_s, rec.t1_s = min(rec.t0_s, min(times)), max(rec.t1_s, max(times))
    for t, n in rec.needles:
        if round(t, 6) in poses:
            n.T_left_needle, n.covariance6 = poses[round(t, 6)]
    left = [c for c in reader.connections if c.topic == "/stereo/left/image_rect/compressed"]
    for c, log, raw in reader.messages(connections=left):
        rec._image_t.append(_stamp(reader.deserialize(raw, c.msgtype)))
        rec._image_log_ns.append(log)
    return rec
