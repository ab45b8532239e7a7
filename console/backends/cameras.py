"""Stereo camera sources behind ``core.control.ports.FrameSource``: DDS/ROS 2 image topics,
a ROS 2 bag, a folder of pairs, a stereo video.

Every source hands out rectified (H, W, 3) uint8 RGB pairs and the rectified rig. The rig
comes from the cameras' ``CameraInfo`` (topics and bags) or from a calibration the caller
loaded (folders and videos). ROS convention: the ``camera_info`` beside an ``image_rect``
topic still holds the raw camera's K and D; the rectified camera is P. So images whose
topic says ``rect`` (or ``rectified=True``) are used as they are with the rig from P;
raw images are rectified with K, D, R, P (``core.calibration.rectify``).

Live sources raise :class:`StaleFrames` when no new pair came for ``stale_after_s``;
recorded ones (bag, folder, video) when they have run out. Input that cannot be used (no
such topic, images of different sizes, no camera info) raises :class:`CameraError` with
one message saying what and where.
"""

from __future__ import annotations

import collections
import math
import re
import threading
import time
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from core.calibration import CalibrationError, Rectification, StereoCalibration, rectify
from core.camera import Intrinsics, StereoRig
from core.control.ports import StaleFrames, StereoFrame
from core.geometry import Array

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
STAMP_TOLERANCE_S = 0.005  # left/right of one exposure; synchronised cameras share stamps


class CameraError(ValueError):
    """Camera input that cannot be used; the message names the topic, file or field."""


TRANSPORTS = ("compressed",)  # image_transport sub-topics: /image_rect/compressed


def _base_image_topic(image_topic: str) -> str:
    t = image_topic.rstrip("/")
    head, _, last = t.rpartition("/")
    return head if last in TRANSPORTS else t


def info_topic(image_topic: str) -> str:
    """``/stereo/left/image_rect`` (or ``.../image_rect/compressed``) -> ``/stereo/left/camera_info``
    (the ROS convention: camera info beside the image, whatever its transport)."""
    head, _, _ = _base_image_topic(image_topic).rpartition("/")
    return f"{head}/camera_info"


def is_compressed(image_topic: str) -> bool:
    return image_topic.rstrip("/").rsplit("/", 1)[-1] in TRANSPORTS


def looks_rectified(image_topic: str) -> bool:
    return bool(re.search(r"rect", _base_image_topic(image_topic).rsplit("/", 1)[-1]))


# ----------------------------------------------------------------------------- decoding
def decode_image(m: Any, where: str) -> Array:
    """A ROS ``Image`` or ``CompressedImage`` (DDS or rosbags object) as (H, W, 3) RGB uint8."""
    import cv2

    raw = m.data
    data = np.frombuffer(raw, np.uint8) if isinstance(raw, bytes) else np.asarray(raw, np.uint8).ravel()
    if hasattr(m, "format"):  # CompressedImage
        img = cv2.imdecode(data, cv2.IMREAD_COLOR)
        if img is None:
            raise CameraError(f"{where}: cannot decode the compressed image (format {m.format!r})")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8UC1": 1, "8UC3": 3}
    enc = m.encoding
    if enc not in channels:
        raise CameraError(f"{where}: image encoding {enc!r} is not supported ({', '.join(channels)})")
    c, h, w = channels[enc], int(m.height), int(m.width)
    step = int(m.step) or w * c
    if step < w * c or data.size < step * h:
        raise CameraError(f"{where}: image data is {data.size} bytes, too short for {w}x{h} {enc}")
    img = data[: step * h].reshape(h, step)[:, : w * c].reshape(h, w, c)
    if c == 1:
        return np.repeat(img, 3, axis=2)
    if enc.startswith("bgr"):
        img = img[:, :, 2::-1]
    return np.ascontiguousarray(img[:, :, :3])


def stamp_s(m: Any) -> float:
    return m.header.stamp.sec + m.header.stamp.nanosec * 1e-9


def rectification_from_info(left: Any, right: Any, rectified: bool) -> Rectification:
    """The rectified rig (and remap tables for raw images) from two ``CameraInfo``."""
    size = (int(left.width), int(left.height))
    if (int(right.width), int(right.height)) != size:
        raise CameraError(f"camera_info: left is {size[0]}x{size[1]} but right is "
                          f"{int(right.width)}x{int(right.height)}")
    P1 = np.asarray(left.p, float).reshape(3, 4)
    P2 = np.asarray(right.p, float).reshape(3, 4)
    if not (P2[0, 0] > 0 and P2[0, 3] < 0):
        raise CameraError("right camera_info: p[3] must be -fx * baseline < 0 (a calibrated stereo pair)")
    if rectified:
        try:
            rig = StereoRig(Intrinsics(P1[0, 0], P1[1, 1], P1[0, 2], P1[1, 2], *size), -P2[0, 3] / P2[0, 0])
        except ValueError as exc:
            raise CameraError(f"camera_info: {exc}") from None
        return Rectification(rig, np.eye(3), None)
    R1 = np.asarray(left.r, float).reshape(3, 3)
    R2 = np.asarray(right.r, float).reshape(3, 3)
    baseline = -P2[0, 3] / P2[0, 0]
    try:
        cal = StereoCalibration(
            K1=np.asarray(left.k, float), D1=np.asarray(left.d, float), K2=np.asarray(right.k, float),
            D2=np.asarray(right.d, float), R=R2.T @ R1, T=-R2.T @ np.array([baseline, 0.0, 0.0]),
            image_size=size, R1=R1, R2=R2, P1=P1, P2=P2,
        )
        return rectify(cal)
    except (CalibrationError, ValueError) as exc:
        raise CameraError(f"camera_info: {exc}") from None


class _Pairs:
    """Left/right frames matched by stamp (within ``tol_s``), oldest first."""

    def __init__(self, tol_s: float = STAMP_TOLERANCE_S, keep: int = 16) -> None:
        self.tol_s = tol_s
        self._waiting: dict[str, collections.deque] = {s: collections.deque(maxlen=keep) for s in ("left", "right")}

    def add(self, side: str, t_s: float, item: Any) -> tuple[float, Any, Any] | None:
        other = "right" if side == "left" else "left"
        for i, (t_o, it_o) in enumerate(self._waiting[other]):
            if abs(t_o - t_s) <= self.tol_s:
                del self._waiting[other][i]
                # frames older than the match will never pair: drop them
                while self._waiting[other] and self._waiting[other][0][0] < t_o:
                    self._waiting[other].popleft()
                return (t_s, item, it_o) if side == "left" else (t_o, it_o, item)
        self._waiting[side].append((t_s, item))
        return None


def _check_pair(L: Array, R: Array, rect: Rectification, where: str) -> tuple[Array, Array]:
    """The pair rectified, after checking both images have the calibration's size."""
    K = rect.rig.intrinsics
    if L.shape != R.shape:
        raise CameraError(f"{where}: left image is {L.shape[1]}x{L.shape[0]} but right is {R.shape[1]}x{R.shape[0]}")
    if L.shape[:2] != (K.height, K.width):
        raise CameraError(f"{where}: images are {L.shape[1]}x{L.shape[0]} but the calibration is for "
                          f"{K.width}x{K.height}")
    return rect.apply(L, R)


class _Recorded:
    """A finite source: pairs in order; ``grab`` takes the next ones, StaleFrames at the end."""

    def __init__(self, rect: Rectification, pairs: Iterator[tuple[float, Array, Array]], what: str) -> None:
        self._rect = rect
        self._pairs = pairs
        self._what = what
        self._seq = 0
        self._latest: StereoFrame | None = None

    @property
    def rig(self) -> StereoRig:
        return self._rect.rig

    def grab(self, k: int) -> list[StereoFrame]:
        out = []
        for _ in range(k):
            try:
                t_s, L, R = next(self._pairs)
            except StopIteration:
                raise StaleFrames(f"{self._what}: no more stereo pairs ({self._seq} read)") from None
            L, R = _check_pair(L, R, self._rect, f"{self._what} pair {self._seq + 1}")
            self._seq += 1
            self._latest = StereoFrame(L, R, t_s, self._seq)
            out.append(self._latest)
        return out

    def latest(self) -> StereoFrame | None:
        return self._latest


# ----------------------------------------------------------------------------- ROS 2 bag
class BagFrames(_Recorded):
    """Stereo pairs from a ROS 2 bag (a folder, ``.mcap`` or ``.db3``), read with rosbags.

    ``left_topic`` / ``right_topic`` carry ``Image`` or ``CompressedImage``; their camera
    info is on the sibling ``camera_info`` topics unless ``calibration`` is given (a
    :class:`StereoCalibration` for raw images). The bag is checked before any pair is
    returned: topics present with image types, camera info found, pairs matched.
    """

    def __init__(self, path: str | Path, left_topic: str, right_topic: str,
                 calibration: StereoCalibration | None = None, rectified: bool | None = None,
                 tol_s: float = STAMP_TOLERANCE_S) -> None:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        if not self.path.exists():
            raise CameraError(f"{self.path}: bag not found")
        rect_in = looks_rectified(left_topic) if rectified is None else rectified
        try:
            reader = AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            reader.open()
        except Exception as exc:  # noqa: BLE001 - rosbags raises many kinds for a bad file
            raise CameraError(f"{self.path}: cannot read the bag ({exc})") from None
        self._reader = reader
        conns = {c.topic: c for c in reader.connections}
        images = sorted(t for t, c in conns.items() if c.msgtype in IMAGE_TYPES)
        for side, topic in (("left", left_topic), ("right", right_topic)):
            if topic not in conns:
                raise CameraError(f"{self.path}: no {side} topic {topic!r} in the bag (image topics: "
                                  f"{', '.join(images) or 'none'})")
            if conns[topic].msgtype not in IMAGE_TYPES:
                raise CameraError(f"{self.path}: {topic} is {conns[topic].msgtype}, not an Image or CompressedImage")
        if calibration is not None:
            try:
                rect = rectify(calibration)
            except (CalibrationError, ValueError) as exc:
                raise CameraError(f"calibration: {exc}") from None
        else:
            infos = {}
            for side, topic in (("left", left_topic), ("right", right_topic)):
                t_info = info_topic(topic)
                if t_info not in conns:
                    raise CameraError(f"{self.path}: no camera info for the {side} camera: topic {t_info!r} "
                                      f"is not in the bag (record it, or give a calibration file)")
                msgs = reader.messages(connections=[conns[t_info]])
                try:
                    c, _, raw = next(msgs)
                except StopIteration:
                    raise CameraError(f"{self.path}: {t_info} has no messages") from None
                infos[side] = reader.deserialize(raw, c.msgtype)
            rect = rectification_from_info(infos["left"], infos["right"], rect_in)
        self.topics = (left_topic, right_topic)
        super().__init__(rect, self._iter(conns[left_topic], conns[right_topic], tol_s), str(self.path))
        first = self.grab(1)  # a bag whose images never pair is bad input, said now
        self._first = first[0]

    def _iter(self, left, right, tol_s: float) -> Iterator[tuple[float, Array, Array]]:
        pairs = _Pairs(tol_s)
        side_of = {left.id: "left", right.id: "right"}
        for conn, _t, raw in self._reader.messages(connections=[left, right]):
            m = self._reader.deserialize(raw, conn.msgtype)
            got = pairs.add(side_of[conn.id], stamp_s(m), m)
            if got is not None:
                t_s, ml, mr = got
                yield t_s, decode_image(ml, self.topics[0]), decode_image(mr, self.topics[1])

    def first(self) -> StereoFrame:
        """The bag's first stereo pair (read when the bag was opened)."""
        return self._first

    def close(self) -> None:
        self._reader.close()


# ----------------------------------------------------------------------------- files
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}


def _read_rgb(path: Path) -> Array:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise CameraError(f"{path}: cannot read the image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def folder_pairs(folder: Path) -> list[tuple[Path, Path]]:
    """Pairs in ``folder``: ``left/`` + ``right/`` subfolders (same file names), or files
    named ``left*`` / ``right*`` with the same rest of the name (``left_0001.png``)."""
    if not folder.is_dir():
        raise CameraError(f"{folder}: not a folder")
    if (folder / "left").is_dir() and (folder / "right").is_dir():
        L = {p.name: p for p in (folder / "left").iterdir() if p.suffix.lower() in IMAGE_SUFFIXES}
        R = {p.name: p for p in (folder / "right").iterdir() if p.suffix.lower() in IMAGE_SUFFIXES}
    else:
        L = {p.name[4:]: p for p in folder.iterdir() if p.name.startswith("left") and p.suffix.lower() in IMAGE_SUFFIXES}
        R = {p.name[5:]: p for p in folder.iterdir() if p.name.startswith("right") and p.suffix.lower() in IMAGE_SUFFIXES}
    keys = sorted(set(L) & set(R))
    if not keys:
        raise CameraError(f"{folder}: no stereo pairs (left/ and right/ subfolders, or left*.png + right*.png)")
    return [(L[k], R[k]) for k in keys]


class FolderFrames(_Recorded):
    """Stereo pairs from a folder (see :func:`folder_pairs`), rectified with ``calibration``."""

    def __init__(self, folder: str | Path, calibration: StereoCalibration) -> None:
        folder = Path(folder)
        files = folder_pairs(folder)
        try:
            rect = rectify(calibration)
        except (CalibrationError, ValueError) as exc:
            raise CameraError(f"calibration: {exc}") from None
        pairs = ((float(i), _read_rgb(lp), _read_rgb(rp)) for i, (lp, rp) in enumerate(files))
        super().__init__(rect, pairs, str(folder))
        self.files = files


class VideoFrames(_Recorded):
    """Stereo pairs from two video files, or one with the pair side by side (left | right)."""

    def __init__(self, videos: Sequence[str | Path], calibration: StereoCalibration) -> None:
        import cv2

        paths = [Path(v) for v in videos]
        if len(paths) not in (1, 2):
            raise CameraError("a stereo video is two files (left, right) or one side-by-side file")
        caps = []
        for p in paths:
            cap = cv2.VideoCapture(str(p))
            if not p.is_file() or not cap.isOpened():
                raise CameraError(f"{p}: cannot open the video")
            caps.append(cap)
        try:
            rect = rectify(calibration)
        except (CalibrationError, ValueError) as exc:
            raise CameraError(f"calibration: {exc}") from None
        super().__init__(rect, self._iter(caps), " + ".join(map(str, paths)))

    @staticmethod
    def _iter(caps) -> Iterator[tuple[float, Array, Array]]:
        import cv2

        i = 0
        while True:
            frames = []
            for cap in caps:
                ok, img = cap.read()
                if not ok:
                    return
                frames.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
            t_s = caps[0].get(cv2.CAP_PROP_POS_MSEC) / 1000.0 or float(i)
            if len(frames) == 1:
                w = frames[0].shape[1]
                if w % 2:
                    raise CameraError(f"side-by-side video frame is {w} px wide: not two equal halves")
                frames = [frames[0][:, : w // 2], frames[0][:, w // 2:]]
            i += 1
            yield t_s, np.ascontiguousarray(frames[0]), np.ascontiguousarray(frames[1])


# ----------------------------------------------------------------------------- DDS topics
class DdsCamera:
    """A live stereo camera on DDS/ROS 2 topics (``Image`` or ``CompressedImage`` + ``CameraInfo``).

    A topic ending in ``/compressed`` (image_transport's) is read as ``CompressedImage``
    unless ``compressed`` says otherwise. Give it a link of its own (not the robot's):
    taking a megabyte image on the robot's dispatch thread would delay its state by
    milliseconds.
    ``link`` is a :class:`console.backends.dds.DdsLink`; topics are ROS names
    (``/stereo/left/image_rect``). The rig is known once both camera infos arrived
    (:meth:`wait_ready`); a camera info that changes image size later is refused. Pairs
    are matched by stamp; ``grab(k)`` returns the next ``k`` pairs that arrive after the
    call and raises :class:`StaleFrames` if none comes for ``stale_after_s``.
    """

    def __init__(self, link, left_topic: str = "/stereo/left/image_rect",
                 right_topic: str = "/stereo/right/image_rect", compressed: bool | None = None,
                 rectified: bool | None = None, stale_after_s: float = 2.0,
                 tol_s: float = STAMP_TOLERANCE_S) -> None:
        from console.backends import ros_msgs as msg
        from console.backends.dds import EVENT_READER_QOS, IMAGE_READER_QOS, ros_topic

        self.topics = (left_topic, right_topic)
        self.stale_after_s = stale_after_s
        self._rectified = looks_rectified(left_topic) if rectified is None else rectified
        self._cv = threading.Condition()
        self._pairs = _Pairs(tol_s)
        self._infos: dict[str, Any] = {}
        self._rect: Rectification | None = None
        self._raw: collections.deque = collections.deque(maxlen=32)  # (seq, t_s, t_mono, left msg, right msg)
        self._seq = 0
        self._latest: StereoFrame | None = None
        self.error: CameraError | None = None
        compressed = is_compressed(left_topic) if compressed is None else compressed
        typ = msg.CompressedImage if compressed else msg.Image
        for side, topic in (("left", left_topic), ("right", right_topic)):
            link.reader(ros_topic(topic), typ, lambda s, t, side=side: self._on_image(side, s, t),
                        IMAGE_READER_QOS)
            link.reader(ros_topic(info_topic(topic)), msg.CameraInfo,
                        lambda s, t, side=side: self._on_info(side, s), EVENT_READER_QOS)

    def _on_info(self, side: str, info: Any) -> None:
        with self._cv:
            self._infos[side] = info
            if len(self._infos) == 2 and self._rect is None:
                try:
                    self._rect = rectification_from_info(self._infos["left"], self._infos["right"], self._rectified)
                except CameraError as exc:
                    self.error = exc
                self._cv.notify_all()
            elif self._rect is not None:
                K = self._rect.rig.intrinsics
                if (int(info.width), int(info.height)) != (K.width, K.height):
                    self.error = CameraError(f"{self.topics[side == 'right']}: camera_info changed to "
                                             f"{info.width}x{info.height} from {K.width}x{K.height}")

    def _on_image(self, side: str, m: Any, t_mono: float) -> None:
        with self._cv:
            got = self._pairs.add(side, stamp_s(m), m)
            if got is not None:
                self._seq += 1
                self._raw.append((self._seq, got[0], t_mono, got[1], got[2]))
                self._cv.notify_all()

    def wait_ready(self, timeout_s: float = 5.0) -> StereoRig:
        """The rig, once both camera infos arrived; CameraError naming the topics if not."""
        end = time.monotonic() + timeout_s
        with self._cv:
            while self._rect is None and self.error is None:
                left = end - time.monotonic()
                if left <= 0:
                    missing = [info_topic(t) for s, t in zip(("left", "right"), self.topics) if s not in self._infos]
                    raise CameraError(f"no camera info on {', '.join(missing)} within {timeout_s:.1f} s "
                                      "(is the camera driver publishing camera_info?)")
                self._cv.wait(left)
            if self.error is not None:
                raise self.error
            return self._rect.rig

    @property
    def rig(self) -> StereoRig:
        return self.wait_ready()

    def grab(self, k: int) -> list[StereoFrame]:
        self.wait_ready()
        rect = self._rect
        with self._cv:
            after = self._seq
        out: list[StereoFrame] = []
        while len(out) < k:
            with self._cv:
                last = time.monotonic()
                while self._seq == after and self.error is None:
                    left = last + self.stale_after_s - time.monotonic()
                    if left <= 0:
                        raise StaleFrames(f"camera {self.topics[0]} + {self.topics[1]}: no stereo pair for "
                                          f"{self.stale_after_s:.1f} s")
                    self._cv.wait(left)
                if self.error is not None:
                    raise self.error
                seq, t_s, _, ml, mr = next(r for r in self._raw if r[0] > after)
                after = seq
            L, R = _check_pair(decode_image(ml, self.topics[0]), decode_image(mr, self.topics[1]), rect,
                               f"camera pair at {t_s:.3f} s")
            self._latest = StereoFrame(L, R, t_s, seq)
            out.append(self._latest)
        return out

    def latest(self) -> StereoFrame | None:
        return self._latest

    def age_s(self) -> float:
        """Seconds since the last pair arrived (inf before the first)."""
        with self._cv:
            return time.monotonic() - self._raw[-1][2] if self._raw else math.inf
