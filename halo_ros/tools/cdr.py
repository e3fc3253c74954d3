"""CDR (the ROS 2 wire format) written and read without ROS, for the hot paths of the nodes.

ROS 2 messages travel as CDR with a 4-byte encapsulation header (``00 01`` little endian,
``00 00`` big endian) and every primitive aligned to its size relative to the body that follows
the header. :data:`CDR_LE`, :data:`PAD`, :data:`U32`, :data:`STAMP` and :func:`cdr_string`
are the pieces of a little-endian message (:func:`float64_array_cdr` writes a
``std_msgs/Float64MultiArray``; the writers of ``visualization_msgs/MarkerArray``
and ``tf2_msgs/TFMessage`` are in :mod:`halo_ros.tools.live_view`; their padding bytes are
zeros, the middleware leaves its own undefined, so messages compare decoded, not as bytes).
:class:`CdrReader` reads either byte order; the readers below take the few fields the live
view uses from a message's bytes (what ``take_message(..., raw=True)`` returns), without
building the message objects (those of Odometry, JointState and Float64MultiArray through the
views below). :data:`VIEWS` read whole messages of the 100-400 Hz input topics
into light stand-ins (every node's subscriptions of those types take them,
:func:`halo_ros.nodes.interfaces.subscription`): about 4 us per Odometry against rclpy's 50 us.
:class:`CdrLayout` builds one ``struct.Struct`` for a message of fixed strings and sequence
lengths; on it, the writers of the hot outputs (:class:`ImuCdr`, :class:`JointStateCdr`,
:class:`WrenchStampedCdr`, :class:`Float64ArrayCdr`) pack what a node publishes as bytes.
"""

from __future__ import annotations

import functools
import struct
from collections import namedtuple

import numpy as np

#: Encapsulation header of a little-endian CDR body.
CDR_LE = b"\x00\x01\x00\x00"
#: Padding: ``PAD[k]`` is k zero bytes. In a buffer that starts with the 4-byte header, the
#: padding to a multiple of n bytes from the body's start is ``PAD[(4 - len(buf)) % n]``.
PAD = tuple(b"\x00" * k for k in range(8))
#: ns in a s: a stamp of t ns is ``divmod(t, NS_PER_S)`` = (sec, nanosec).
NS_PER_S = 1_000_000_000
#: A little-endian uint32 (lengths, counts) and a builtin_interfaces/Time (sec, nanosec).
U32 = struct.Struct("<I")
STAMP = struct.Struct("<iI")


@functools.lru_cache(maxsize=1024)
def cdr_string(text: str) -> bytes:
    """A CDR string (4-byte aligned where it starts): length with the NUL, UTF-8, the NUL."""
    b = text.encode()
    return U32.pack(len(b) + 1) + b + b"\x00"


def float64_array_cdr(values) -> bytes:
    """A serialized std_msgs/Float64MultiArray of ``values`` (no layout dimensions, offset 0)."""
    data = [float(v) for v in values]
    return Float64ArrayCdr((), len(data)).pack(data)


class CdrError(ValueError):
    """Bytes that are not a CDR message of the expected type."""


class CdrReader:
    """Reads a CDR message from its start (the encapsulation header); a read past the end or
    a malformed length raises :class:`CdrError`."""

    def __init__(self, data: bytes | bytearray | memoryview) -> None:
        self.data = bytes(data)
        if len(self.data) < 4 or self.data[0] != 0 or self.data[1] not in (0, 1):
            raise CdrError("no CDR encapsulation header")
        self.order = "<" if self.data[1] == 1 else ">"
        self.pos = 4

    def align(self, n: int) -> None:
        self.pos += -(self.pos - 4) % n

    def _take(self, n: int) -> int:
        start, self.pos = self.pos, self.pos + n
        if n < 0 or self.pos > len(self.data):
            raise CdrError(f"message ends at byte {len(self.data)}, field needs {self.pos}")
        return start

    def u32(self) -> int:
        self.align(4)
        return struct.unpack_from(self.order + "I", self.data, self._take(4))[0]

    def string(self) -> str:
        n = self.u32()
        if n == 0:
            return ""
        start = self._take(n)
        try:
            return self.data[start:start + n - 1].decode()
        except UnicodeDecodeError as exc:
            raise CdrError(f"string: {exc}") from None

    def f64(self, k: int) -> np.ndarray:
        """``k`` float64 (a new array)."""
        if k == 0:
            return np.zeros(0)
        self.align(8)
        return np.frombuffer(self.data, self.order + "f8", k, self._take(8 * k)).astype(float)

    def f32(self, k: int) -> np.ndarray:
        """``k`` float32, as float64."""
        if k == 0:
            return np.zeros(0)
        self.align(4)
        return np.frombuffer(self.data, self.order + "f4", k, self._take(4 * k)).astype(float)

    def u8(self, k: int) -> np.ndarray:
        """``k`` uint8 (a new array)."""
        return np.frombuffer(self.data, np.uint8, k, self._take(k)).copy()

    def header(self) -> str:
        """A std_msgs/Header; returns its frame_id (the stamp is skipped)."""
        self.align(4)
        self._take(8)
        return self.string()

    def skip_layout(self) -> None:
        """A std_msgs/MultiArrayLayout (skipped)."""
        for _ in range(self.u32()):
            self.string()
            self.u32()
            self.u32()
        self.u32()


def read_odometry_pose(data: bytes) -> tuple[str, str, np.ndarray, np.ndarray]:
    """nav_msgs/Odometry: (frame_id, child_frame_id, position (3,) m, orientation (4,) xyzw)."""
    v = odometry_view(data)
    return (v.header.frame_id, v.child_frame_id, np.array(v.pose.pose.position, dtype=float),
            np.array(v.pose.pose.orientation, dtype=float))


def read_pose_stamped(data: bytes) -> tuple[str, np.ndarray, np.ndarray]:
    """geometry_msgs/PoseStamped: (frame_id, position (3,) m, orientation (4,) xyzw)."""
    r = CdrReader(data)
    frame = r.header()
    pose = r.f64(7)
    return frame, pose[:3], pose[3:]


def read_joint_state(data: bytes) -> tuple[list[str], np.ndarray]:
    """sensor_msgs/JointState: (names, positions rad)."""
    v = joint_state_view(data)
    return v.name, np.array(v.position, dtype=float)


def read_float64_array(data: bytes) -> np.ndarray:
    """std_msgs/Float64MultiArray: its data."""
    return np.array(float64_array_view(data).data, dtype=float)


def read_uint8_array(data: bytes) -> np.ndarray:
    """std_msgs/UInt8MultiArray: its data."""
    r = CdrReader(data)
    r.skip_layout()
    return r.u8(r.u32())


def read_polygon_stamped(data: bytes) -> tuple[str, np.ndarray]:
    """geometry_msgs/PolygonStamped: (frame_id, points (k, 3) m)."""
    r = CdrReader(data)
    frame = r.header()
    return frame, r.f32(3 * r.u32()).reshape(-1, 3)


def read_string(data: bytes) -> str:
    """std_msgs/String: its data."""
    return CdrReader(data).string()


# ----------------------------------------------------------------------------- message views
# Read-only stand-ins for the message objects of the hot input topics, decoded from the bytes a
# raw subscription takes in one pass of ``struct`` (rclpy's own conversion builds every nested
# message and covariance array, several times the cost). They have the field names and nesting
# of the ROS types; arrays are tuples / lists of float, names a list of str.
Time = namedtuple("Time", "sec nanosec")
Header = namedtuple("Header", "stamp frame_id")
Vector3 = namedtuple("Vector3", "x y z")
Quaternion = namedtuple("Quaternion", "x y z w")
Pose = namedtuple("Pose", "position orientation")
Twist = namedtuple("Twist", "linear angular")
PoseWithCovariance = namedtuple("PoseWithCovariance", "pose covariance")
TwistWithCovariance = namedtuple("TwistWithCovariance", "twist covariance")
Odometry = namedtuple("Odometry", "header child_frame_id pose twist")
Imu = namedtuple("Imu", "header orientation orientation_covariance angular_velocity "
                        "angular_velocity_covariance linear_acceleration "
                        "linear_acceleration_covariance")
JointState = namedtuple("JointState", "header name position velocity effort")
MultiArrayDimension = namedtuple("MultiArrayDimension", "label size stride")
MultiArrayLayout = namedtuple("MultiArrayLayout", "dim data_offset")
Float64MultiArray = namedtuple("Float64MultiArray", "layout data")

_ORDERED = {o: (struct.Struct(o + "iI"), struct.Struct(o + "I"), struct.Struct(o + "85d"),
                struct.Struct(o + "37d")) for o in "<>"}


def _order(data: bytes) -> str:
    if len(data) < 4 or data[0] != 0 or data[1] > 1:
        raise CdrError("no CDR encapsulation header")
    return "<" if data[1] == 1 else ">"


def _str(data: bytes, off: int, u32: struct.Struct) -> tuple[str, int]:
    """The string at body offset ``off`` (4-aligned first) and the offset after it."""
    off += -(off - 4) % 4
    (n,) = u32.unpack_from(data, off)
    end = off + 4 + n
    if end > len(data):
        raise CdrError(f"string of {n} bytes past the message's end ({len(data)})")
    return (data[off + 4:end - 1].decode() if n else ""), end


def _header(data: bytes, s: tuple) -> tuple[Header, int]:
    sec, nsec = s[0].unpack_from(data, 4)
    frame, off = _str(data, 12, s[1])
    return Header(Time(sec, nsec), frame), off


def _f64s(data: bytes, off: int, u32: struct.Struct, order: str) -> tuple[list[float], int]:
    """A float64 sequence at ``off``: (values, offset after)."""
    off += -(off - 4) % 4
    (n,) = u32.unpack_from(data, off)
    off += 4
    if n == 0:
        return [], off
    off += -(off - 4) % 8
    return list(struct.unpack_from(f"{order}{n}d", data, off)), off + 8 * n


def _viewer(fn):
    """A view reader: a short or garbled message is one :class:`CdrError`."""
    @functools.wraps(fn)
    def read(data: bytes):
        try:
            return fn(data)
        except (struct.error, UnicodeDecodeError, IndexError) as exc:
            raise CdrError(f"{fn.__name__}: {exc}") from None
    return read


@_viewer
def odometry_view(data: bytes) -> Odometry:
    """nav_msgs/Odometry from its CDR bytes."""
    o = _order(data)
    s = _ORDERED[o]
    header, off = _header(data, s)
    child, off = _str(data, off, s[1])
    off += -(off - 4) % 8
    v = s[2].unpack_from(data, off)
    pose = PoseWithCovariance(Pose(Vector3(*v[0:3]), Quaternion(*v[3:7])), v[7:43])
    twist = TwistWithCovariance(Twist(Vector3(*v[43:46]), Vector3(*v[46:49])), v[49:85])
    return Odometry(header, child, pose, twist)


@_viewer
def imu_view(data: bytes) -> Imu:
    """sensor_msgs/Imu from its CDR bytes."""
    s = _ORDERED[_order(data)]
    header, off = _header(data, s)
    off += -(off - 4) % 8
    v = s[3].unpack_from(data, off)
    return Imu(header, Quaternion(*v[0:4]), v[4:13], Vector3(*v[13:16]), v[16:25],
               Vector3(*v[25:28]), v[28:37])


@_viewer
def joint_state_view(data: bytes) -> JointState:
    """sensor_msgs/JointState from its CDR bytes."""
    o = _order(data)
    s = _ORDERED[o]
    header, off = _header(data, s)
    off += -(off - 4) % 4
    (n,) = s[1].unpack_from(data, off)
    off += 4
    names = []
    for _ in range(n):
        name, off = _str(data, off, s[1])
        names.append(name)
    position, off = _f64s(data, off, s[1], o)
    velocity, off = _f64s(data, off, s[1], o)
    effort, off = _f64s(data, off, s[1], o)
    return JointState(header, names, position, velocity, effort)


@_viewer
def float64_array_view(data: bytes) -> Float64MultiArray:
    """std_msgs/Float64MultiArray from its CDR bytes."""
    o = _order(data)
    u32 = _ORDERED[o][1]
    (n,) = u32.unpack_from(data, 4)
    off, dims = 8, []
    for _ in range(n):
        label, off = _str(data, off, u32)
        off += -(off - 4) % 4
        size, stride = struct.unpack_from(o + "2I", data, off)
        off += 8
        dims.append(MultiArrayDimension(label, size, stride))
    off += -(off - 4) % 4
    (offset,) = u32.unpack_from(data, off)
    values, off = _f64s(data, off + 4, u32, o)
    return Float64MultiArray(MultiArrayLayout(dims, offset), values)


#: The view reader of each ROS type name that has one.
VIEWS = {"nav_msgs/msg/Odometry": odometry_view, "sensor_msgs/msg/Imu": imu_view,
         "sensor_msgs/msg/JointState": joint_state_view,
         "std_msgs/msg/Float64MultiArray": float64_array_view}


# --- writers of the hot outgoing messages --------------------------------------------------
# Each fixes what every message of a publisher shares (frame, names, layout, covariances) and
# packs the rest per message: what ``Publisher.publish(bytes)`` sends as it is (about 10 us a
# message less than rclpy converting and serializing the message object).


class CdrLayout:
    """A little-endian CDR body layout (alignment relative to the body, as ROS 2 / rosbags
    serialise it) built field by field into one ``struct.Struct``: strings and sequence
    lengths are fixed per layout (a publisher's frames, joint names and array sizes are).
    :meth:`string` adds two values (length with the NUL, the UTF-8 bytes): :func:`string_values`
    gives them; an empty sequence has no element padding."""

    def __init__(self) -> None:
        self._fmt = ["<"]
        self._pos = 0

    def _align(self, n: int) -> None:
        pad = -self._pos % n
        if pad:
            self._fmt.append(f"{pad}x")
            self._pos += pad

    def u32(self, count: int = 1) -> CdrLayout:
        """``count`` 4-byte integers (int32 / uint32 packed by the caller's values)."""
        self._align(4)
        self._fmt.append(f"{count}I")
        self._pos += 4 * count
        return self

    def i32(self) -> CdrLayout:
        self._align(4)
        self._fmt.append("i")
        self._pos += 4
        return self

    def stamp(self) -> CdrLayout:
        """A builtin_interfaces/Time: sec (int32), nanosec (uint32)."""
        return self.i32().u32()

    def f64(self, count: int) -> CdrLayout:
        """``count`` doubles (a fixed array or a sequence's elements, after its length)."""
        if count:
            self._align(8)
            self._fmt.append(f"{count}d")
            self._pos += 8 * count
        return self

    def string(self, text: str) -> CdrLayout:
        """A string field of fixed content: its length (with the NUL) and bytes are constants."""
        raw = text.encode()
        self._align(4)
        self._fmt.append(f"I{len(raw) + 1}s")
        self._pos += 4 + len(raw) + 1
        return self

    def struct(self) -> struct.Struct:
        return struct.Struct("".join(self._fmt))


def string_values(text: str) -> tuple[int, bytes]:
    """The two values a :meth:`CdrLayout.string` field packs."""
    raw = text.encode()
    return len(raw) + 1, raw


def _floats(values) -> list[float] | tuple:
    """``values`` as Python floats (a numpy array's ``tolist``: star-unpacking its scalars
    into ``struct.pack`` costs several times more; the bits are the same)."""
    tolist = getattr(values, "tolist", None)
    return tolist() if tolist is not None else values


class ImuCdr:
    """``sensor_msgs/Imu`` of one frame and fixed orientation and covariances (from
    ``template``, any object with the message's fields); :meth:`pack` adds the stamp (s, ns),
    the angular velocity (rad/s) and the linear acceleration (m/s^2)."""

    def __init__(self, template) -> None:
        o = template.orientation
        frame = template.header.frame_id
        self._st = CdrLayout().stamp().string(frame).f64(37).struct()
        self._frame = string_values(frame)
        self._orientation = (o.x, o.y, o.z, o.w, *template.orientation_covariance)
        self._gyro_cov = tuple(template.angular_velocity_covariance)
        self._accel_cov = tuple(template.linear_acceleration_covariance)

    def pack(self, sec: int, nanosec: int, gyro, accel) -> bytes:
        return CDR_LE + self._st.pack(sec, nanosec, *self._frame, *self._orientation,
                                      *_floats(gyro), *self._gyro_cov, *_floats(accel),
                                      *self._accel_cov)


class WrenchStampedCdr:
    """``geometry_msgs/WrenchStamped`` in ``frame_id``: :meth:`pack` adds the stamp (s, ns)
    and the wrench (force N, torque N m: fx fy fz tx ty tz)."""

    def __init__(self, frame_id: str) -> None:
        self._st = CdrLayout().stamp().string(frame_id).f64(6).struct()
        self._frame = string_values(frame_id)

    def pack(self, sec: int, nanosec: int, wrench) -> bytes:
        return CDR_LE + self._st.pack(sec, nanosec, *self._frame, *_floats(wrench))


class JointStateCdr:
    """``sensor_msgs/JointState`` of fixed ``names`` (frame ""), no effort: :meth:`pack` adds
    the stamp (s, ns), the positions (rad) and the velocities (rad/s, or None: none)."""

    def __init__(self, names) -> None:
        if not names:
            raise ValueError("JointStateCdr needs at least one joint name")
        self.n = n = len(names)
        self._consts: tuple = (*string_values(""), n)
        for name in names:
            self._consts += string_values(name)
        self._consts += (n,)   # the positions' length

        def layout(k: int) -> struct.Struct:
            L = CdrLayout().stamp().string("").u32()
            for name in names:
                L.string(name)
            return L.u32().f64(n).u32().f64(k).u32().struct()

        self._with, self._without = layout(n), layout(0)

    def pack(self, sec: int, nanosec: int, position, velocity=None) -> bytes:
        if velocity is None:
            return CDR_LE + self._without.pack(sec, nanosec, *self._consts, *_floats(position),
                                               0, 0)
        return CDR_LE + self._with.pack(sec, nanosec, *self._consts, *_floats(position),
                                        self.n, *_floats(velocity), 0)


class Float64ArrayCdr:
    """``std_msgs/Float64MultiArray`` with a fixed layout (``dims``: (label, size, stride)
    triples, ``data_offset``) and ``n`` values: :meth:`pack` adds the values."""

    def __init__(self, dims, n: int, data_offset: int = 0) -> None:
        L = CdrLayout().u32()
        self._consts: tuple = (len(dims),)
        for label, size, stride in dims:
            L.string(label).u32(2)
            self._consts += (*string_values(label), size, stride)
        self._st = L.u32(2).f64(n).struct()
        self._consts += (data_offset, n)

    def pack(self, values) -> bytes:
        return CDR_LE + self._st.pack(*self._consts, *_floats(values))
