"""CDR (the ROS 2 wire format) written and read without ROS, for the visualizer's hot path.

ROS 2 messages travel as CDR with a 4-byte encapsulation header (``00 01`` little endian,
``00 00`` big endian) and every primitive aligned to its size relative to the body that follows
the header. :data:`CDR_LE`, :data:`PAD`, :data:`U32`, :data:`STAMP` and :func:`cdr_string`
are the pieces of a little-endian message (:func:`float64_array_cdr` writes a
``std_msgs/Float64MultiArray``; the writers of ``visualization_msgs/MarkerArray``
and ``tf2_msgs/TFMessage`` are in :mod:`halo_ros.tools.live_view`; their padding bytes are
zeros, the middleware leaves its own undefined, so messages compare decoded, not as bytes).
:class:`CdrReader` reads either byte order; the readers below take the few fields the live
view uses from a message's bytes (what ``take_message(..., raw=True)`` returns), without
building the message objects.
"""

from __future__ import annotations

import functools
import struct

import numpy as np

#: Encapsulation header of a little-endian CDR body.
CDR_LE = b"\x00\x01\x00\x00"
#: Padding: ``PAD[k]`` is k zero bytes. In a buffer that starts with the 4-byte header, the
#: padding to a multiple of n bytes from the body's start is ``PAD[(4 - len(buf)) % n]``.
PAD = tuple(b"\x00" * k for k in range(8))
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
    # dim count, data_offset, data count (body offsets 0, 4, 8), padding to 8, the doubles
    return CDR_LE + struct.pack(f"<3I4x{len(data)}d", 0, 0, len(data), *data)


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
    r = CdrReader(data)
    frame = r.header()
    child = r.string()
    pose = r.f64(7)
    return frame, child, pose[:3], pose[3:]


def read_pose_stamped(data: bytes) -> tuple[str, np.ndarray, np.ndarray]:
    """geometry_msgs/PoseStamped: (frame_id, position (3,) m, orientation (4,) xyzw)."""
    r = CdrReader(data)
    frame = r.header()
    pose = r.f64(7)
    return frame, pose[:3], pose[3:]


def read_joint_state(data: bytes) -> tuple[list[str], np.ndarray]:
    """sensor_msgs/JointState: (names, positions rad)."""
    r = CdrReader(data)
    r.header()
    names = [r.string() for _ in range(r.u32())]
    return names, r.f64(r.u32())


def read_float64_array(data: bytes) -> np.ndarray:
    """std_msgs/Float64MultiArray: its data."""
    r = CdrReader(data)
    r.skip_layout()
    return r.f64(r.u32())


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
