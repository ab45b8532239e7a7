"""ROS 2 message types as DDS sees them, written once (Cyclone DDS Python IDL structs).

A ROS 2 node on ``rmw_cyclonedds_cpp`` (or Fast DDS) puts message ``pkg/msg/Name`` on the
wire as the final (XCDR1) struct ``pkg::msg::dds_::Name_`` with the fields of the ``.msg``
file in order; ROS 2 topic ``/PSM1/measured_cp`` is DDS topic ``rt/PSM1/measured_cp``. The
structs below mirror these definitions field for field (ROS 2 Humble/Jazzy):

=================================  ==========================================================
ROS 2 type                         fields
=================================  ==========================================================
builtin_interfaces/Time            int32 sec, uint32 nanosec
std_msgs/Header                    Time stamp, string frame_id
std_msgs/String                    string data
std_msgs/Bool                      bool data
std_msgs/Empty                     (uint8 structure_needs_at_least_one_member, as rosidl makes it)
geometry_msgs/Point, Vector3       float64 x, y, z
geometry_msgs/Quaternion           float64 x, y, z, w
geometry_msgs/Pose                 Point position, Quaternion orientation
geometry_msgs/PoseStamped          Header header, Pose pose
geometry_msgs/Transform            Vector3 translation, Quaternion rotation
geometry_msgs/TransformStamped     Header header, string child_frame_id, Transform transform
sensor_msgs/JointState             Header header, string[] name, float64[] position,
                                   float64[] velocity, float64[] effort
sensor_msgs/Image                  Header header, uint32 height, uint32 width, string encoding,
                                   uint8 is_bigendian, uint32 step, uint8[] data
sensor_msgs/CompressedImage        Header header, string format, uint8[] data
sensor_msgs/RegionOfInterest       uint32 x_offset, y_offset, height, width, bool do_rectify
sensor_msgs/CameraInfo             Header header, uint32 height, uint32 width,
                                   string distortion_model, float64[] d, float64[9] k,
                                   float64[9] r, float64[12] p, uint32 binning_x, binning_y,
                                   RegionOfInterest roi
crtk_msgs/OperatingState           Header header, string state, bool is_homed, bool is_busy
crtk_msgs/StringStamped            Header header, string string
=================================  ==========================================================

Image bytes: Cyclone's Python serialiser packs ``sequence[uint8]`` one element at a time
(0.4 s for a 1280x960 RGB frame); the wire form is a uint32 length and the raw bytes, so
:func:`_raw_octets` swaps in a serialiser that writes ``bytes`` as they are (2 ms), keeping
the declared type (``sequence<uint8>``) that ROS 2 peers match on.

Conversions (4x4 ``T`` <-> Pose, seconds <-> Time, RGB arrays <-> Image) live here too, so
every backend reads and writes these messages the same way.
"""

import math
from dataclasses import dataclass, field

import numpy as np
from cyclonedds.idl import IdlStruct
from cyclonedds.idl import types as t
from cyclonedds.idl._machinery import Machine, StructMachine

from core.geometry import Array, R_to_wxyz, wxyz_to_R


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: t.int32 = 0
    nanosec: t.uint32 = 0


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
class String(IdlStruct, typename="std_msgs::msg::dds_::String_"):
    data: str = ""


@dataclass
class Bool(IdlStruct, typename="std_msgs::msg::dds_::Bool_"):
    data: bool = False


@dataclass
class Empty(IdlStruct, typename="std_msgs::msg::dds_::Empty_"):
    structure_needs_at_least_one_member: t.uint8 = 0  # as rosidl generates an empty message


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0
    w: t.float64 = 1.0


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
class PoseStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseStamped_"):
    header: Header = field(default_factory=Header)
    pose: Pose = field(default_factory=Pose)


@dataclass
class Transform(IdlStruct, typename="geometry_msgs::msg::dds_::Transform_"):
    translation: Vector3 = field(default_factory=Vector3)
    rotation: Quaternion = field(default_factory=Quaternion)


@dataclass
class TransformStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TransformStamped_"):
    header: Header = field(default_factory=Header)
    child_frame_id: str = ""
    transform: Transform = field(default_factory=Transform)


@dataclass
class JointState(IdlStruct, typename="sensor_msgs::msg::dds_::JointState_"):
    header: Header = field(default_factory=Header)
    name: t.sequence[str] = field(default_factory=list)
    position: t.sequence[t.float64] = field(default_factory=list)
    velocity: t.sequence[t.float64] = field(default_factory=list)
    effort: t.sequence[t.float64] = field(default_factory=list)


@dataclass
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header = field(default_factory=Header)
    height: t.uint32 = 0
    width: t.uint32 = 0
    encoding: str = ""
    is_bigendian: t.uint8 = 0
    step: t.uint32 = 0
    data: t.sequence[t.uint8] = b""


@dataclass
class CompressedImage(IdlStruct, typename="sensor_msgs::msg::dds_::CompressedImage_"):
    header: Header = field(default_factory=Header)
    format: str = ""
    data: t.sequence[t.uint8] = b""


@dataclass
class RegionOfInterest(IdlStruct, typename="sensor_msgs::msg::dds_::RegionOfInterest_"):
    x_offset: t.uint32 = 0
    y_offset: t.uint32 = 0
    height: t.uint32 = 0
    width: t.uint32 = 0
    do_rectify: bool = False


@dataclass
class CameraInfo(IdlStruct, typename="sensor_msgs::msg::dds_::CameraInfo_"):
    header: Header = field(default_factory=Header)
    height: t.uint32 = 0
    width: t.uint32 = 0
    distortion_model: str = ""
    d: t.sequence[t.float64] = field(default_factory=list)
    k: t.array[t.float64, 9] = field(default_factory=lambda: [0.0] * 9)
    r: t.array[t.float64, 9] = field(default_factory=lambda: [0.0] * 9)
    p: t.array[t.float64, 12] = field(default_factory=lambda: [0.0] * 12)
    binning_x: t.uint32 = 0
    binning_y: t.uint32 = 0
    roi: RegionOfInterest = field(default_factory=RegionOfInterest)


@dataclass
class OperatingState(IdlStruct, typename="crtk_msgs::msg::dds_::OperatingState_"):
    header: Header = field(default_factory=Header)
    state: str = ""
    is_homed: bool = False
    is_busy: bool = False


@dataclass
class StringStamped(IdlStruct, typename="crtk_msgs::msg::dds_::StringStamped_"):
    header: Header = field(default_factory=Header)
    string: str = ""


class _RawOctets(Machine):
    """``sequence<uint8>`` on the wire (uint32 length, raw bytes), ``bytes`` in Python."""

    def __init__(self) -> None:  # Machine.__init__ wants a primitive type; this has none
        self.alignment = 4

    def serialize(self, buffer, value, serialize_kind=None, key_enabled=None):
        data = value.tobytes() if isinstance(value, np.ndarray) else bytes(value)
        buffer.align(4)
        buffer.write("I", 4, len(data))
        buffer.write_bytes(data)

    def deserialize(self, buffer, deserialize_kind=None, key_enabled=None):
        buffer.align(4)
        return buffer.read_bytes(buffer.read("I", 4))

    def default_initialize(self):
        return b""

    def key_scan(self):  # never a key; as cyclonedds' own BytesMachine
        from cyclonedds.idl._machinery import KeyScanner

        return KeyScanner.infinity()


def _raw_octets(cls: type, member: str) -> None:
    """Serialise ``cls.member`` (declared ``sequence[uint8]``) as raw bytes (module doc)."""
    idl = cls.__idl__
    idl.populate()
    for machine in (idl.v1_machine, idl.v2_machine):
        m = machine
        while not isinstance(m, StructMachine):  # XCDR2 may wrap the struct (delimited)
            m = getattr(m, "machine", None) or getattr(m, "submachine")
        m.members_machines[member] = _RawOctets()


_raw_octets(Image, "data")
_raw_octets(CompressedImage, "data")


# ----------------------------------------------------------------------------- conversions
def time_msg(t_s: float) -> Time:
    """Seconds (e.g. since the epoch) as a ROS 2 Time."""
    ns = int(round(float(t_s) * 1e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def time_s(stamp: Time) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def header(t_s: float, frame_id: str = "") -> Header:
    return Header(stamp=time_msg(t_s), frame_id=frame_id)


def pose_msg(T: Array) -> Pose:
    """A 4x4 transform (metres) as a ROS Pose (quaternion x, y, z, w)."""
    T = np.asarray(T, dtype=float)
    w, x, y, z = R_to_wxyz(T[:3, :3])
    p = T[:3, 3]
    return Pose(Point(float(p[0]), float(p[1]), float(p[2])), Quaternion(float(x), float(y), float(z), float(w)))


def pose_T(pose: Pose) -> Array:
    """A ROS Pose as a 4x4 transform; ValueError if its quaternion is not a rotation."""
    q = pose.orientation
    wxyz = np.array([q.w, q.x, q.y, q.z], dtype=float)
    n = float(np.linalg.norm(wxyz))
    if not (math.isfinite(n) and abs(n - 1.0) < 1e-3):
        raise ValueError(f"pose orientation is not a unit quaternion (norm {n:.6g})")
    T = np.eye(4)
    T[:3, :3] = wxyz_to_R(wxyz / n)
    T[:3, 3] = [pose.position.x, pose.position.y, pose.position.z]
    if not np.all(np.isfinite(T)):
        raise ValueError("pose is not finite")
    return T


def image_msg(rgb: Array, t_s: float, frame_id: str) -> Image:
    """An (H, W, 3) uint8 RGB array as a ``rgb8`` Image."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) RGB image, got shape {rgb.shape}")
    h, w, _ = rgb.shape
    return Image(header(t_s, frame_id), h, w, "rgb8", 0, 3 * w, rgb.tobytes())


def camera_info_msg(K: Array, P: Array, size: tuple[int, int], t_s: float, frame_id: str,
                    D: Array | None = None, R: Array | None = None) -> CameraInfo:
    """A CameraInfo for a ``size`` = (width, height) camera with 3x3 ``K`` and 3x4 ``P``."""
    w, h = size
    return CameraInfo(
        header(t_s, frame_id), int(h), int(w), "plumb_bob",
        [float(x) for x in (np.zeros(5) if D is None else np.asarray(D, float).ravel())],
        [float(x) for x in np.asarray(K, float).ravel()],
        [float(x) for x in (np.eye(3) if R is None else np.asarray(R, float)).ravel()],
        [float(x) for x in np.asarray(P, float).ravel()],
    )
