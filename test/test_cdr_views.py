"""The message views of the hot input topics (:data:`halo_ros.tools.cdr.VIEWS`) against the
rosbags typestore's own CDR serialiser: random messages in both byte orders, every field equal;
a cut message is one CdrError."""

from __future__ import annotations

import numpy as np
import pytest

from halo_ros.tools import cdr
from halo_ros.tools.bags import jazzy_typestore

ALPHABET = list("abcxyz_019") + ["ö", "→", "雲"]


def _text(rng: np.random.Generator) -> str:
    return "".join(rng.choice(ALPHABET, size=int(rng.integers(0, 12))))


def _random(ts, typename: str, rng: np.random.Generator):
    """A message of ``typename`` with every field random (sequences 0-9 long)."""
    cls = ts.types[typename]
    fields = ts.fielddefs[typename][1]
    values = {}
    for name, (kind, detail) in fields:
        values[name] = _field(ts, kind, detail, rng)
    return cls(**values)


def _field(ts, kind, detail, rng):
    from rosbags.interfaces import Nodetype

    if kind == Nodetype.BASE:
        prim = detail[0]
        if prim == "string":
            return _text(rng)
        if prim in ("float64", "float32"):
            return float(rng.normal(0.0, 10.0))
        return int(rng.integers(0, 2**31 - 1))
    if kind == Nodetype.NAME:
        return _random(ts, detail, rng)
    (sub_kind, sub_detail), size = detail
    n = size if kind == Nodetype.ARRAY else int(rng.integers(0, 10))
    if sub_kind == Nodetype.BASE and sub_detail[0] == "float64":
        return rng.normal(0.0, 10.0, n)
    return [_field(ts, sub_kind, sub_detail, rng) for _ in range(n)]


def _same(view, msg, path: str) -> None:
    """Every field of the typestore message ``msg`` equals the view's."""
    if hasattr(msg, "__msgtype__"):
        for name in msg.__dataclass_fields__:
            if name != "__msgtype__":
                _same(getattr(view, name), getattr(msg, name), f"{path}.{name}")
        return
    if isinstance(msg, np.ndarray):
        assert [float(v) for v in view] == msg.tolist(), path
        return
    if isinstance(msg, list):
        assert len(view) == len(msg), path
        for k, (v, m) in enumerate(zip(view, msg, strict=True)):
            _same(v, m, f"{path}[{k}]")
        return
    assert view == msg and type(view) is type(msg), path


@pytest.mark.parametrize("typename", sorted(cdr.VIEWS))
@pytest.mark.parametrize("little", [True, False])
def test_a_view_has_every_field_of_the_message(typename, little):
    ts = jazzy_typestore()
    rng = np.random.default_rng(7 + little)
    for _ in range(40):
        msg = _random(ts, typename, rng)
        data = bytes(ts.serialize_cdr(msg, typename, little_endian=little))
        _same(cdr.VIEWS[typename](data), msg, typename)


@pytest.mark.parametrize("typename", sorted(cdr.VIEWS))
def test_a_view_of_rclpy_bytes_equals_the_rclpy_message(typename):
    """The bytes a raw subscription takes (rclpy's serialiser): the view equals the message
    rclpy would have built, on the fields the nodes read."""
    pytest.importorskip("rclpy")
    from rclpy.serialization import deserialize_message, serialize_message

    from halo_ros.nodes.interfaces import ros_type

    ts = jazzy_typestore()
    cls = ros_type(typename)
    rng = np.random.default_rng(3)
    for _ in range(10):
        data = bytes(ts.serialize_cdr(_random(ts, typename, rng), typename))
        msg = deserialize_message(data, cls)
        _same_rclpy(cdr.VIEWS[typename](serialize_message(msg)), msg, typename)


def _same_rclpy(view, msg, path: str) -> None:
    """Every field of the rclpy message ``msg`` equals the view's."""
    if hasattr(msg, "get_fields_and_field_types"):
        for name in msg.get_fields_and_field_types():
            _same_rclpy(getattr(view, name), getattr(msg, name), f"{path}.{name}")
        return
    if isinstance(msg, list | tuple) and msg and hasattr(msg[0], "get_fields_and_field_types"):
        assert len(view) == len(msg), path
        for k, (v, m) in enumerate(zip(view, msg, strict=True)):
            _same_rclpy(v, m, f"{path}[{k}]")
        return
    if isinstance(msg, str | int | float):
        assert view == msg, path
        return
    assert list(view) == [float(m) if isinstance(m, float) else m for m in msg], path


@pytest.mark.parametrize("typename", sorted(cdr.VIEWS))
def test_a_cut_message_is_one_cdr_error(typename):
    ts = jazzy_typestore()
    msg = _random(ts, typename, np.random.default_rng(11))
    data = bytes(ts.serialize_cdr(msg, typename))
    read = cdr.VIEWS[typename]
    read(data)
    cuts = 0
    for n in range(len(data)):
        try:
            read(data[:n])
        except cdr.CdrError:
            cuts += 1
    # every cut inside the payload fails; a cut in the trailing alignment padding cannot
    assert cuts >= len(data) - 8, (cuts, len(data))
    with pytest.raises(cdr.CdrError, match="encapsulation"):
        read(b"\x07\x01\x00\x00" + data[4:])


def _xyz(v) -> tuple[float, float, float]:
    return (v.x, v.y, v.z)


def test_the_writers_bytes_are_the_serialisers():
    """The hot-path writers (:class:`cdr.ImuCdr`, :class:`cdr.WrenchStampedCdr`,
    :class:`cdr.JointStateCdr`, :class:`cdr.Float64ArrayCdr`) against the rosbags typestore's
    serialiser, byte for byte (both pad with zeros): random messages of the shape each writer
    fixes (frames and names of any length, 1-9 joints, with and without velocities)."""
    ts = jazzy_typestore()
    rng = np.random.default_rng(5)
    for k in range(40):
        imu = _random(ts, "sensor_msgs/msg/Imu", rng)
        st = imu.header.stamp
        assert cdr.ImuCdr(imu).pack(st.sec, st.nanosec, _xyz(imu.angular_velocity),
                                    _xyz(imu.linear_acceleration)) == \
            bytes(ts.serialize_cdr(imu, "sensor_msgs/msg/Imu"))
        w = _random(ts, "geometry_msgs/msg/WrenchStamped", rng)
        st = w.header.stamp
        assert cdr.WrenchStampedCdr(w.header.frame_id).pack(
            st.sec, st.nanosec, (*_xyz(w.wrench.force), *_xyz(w.wrench.torque))) == \
            bytes(ts.serialize_cdr(w, "geometry_msgs/msg/WrenchStamped"))
        js = _random(ts, "sensor_msgs/msg/JointState", rng)
        n = 1 + k % 9
        names = [_text(rng) for _ in range(n)]
        q, v = rng.normal(0.0, 1.0, n), rng.normal(0.0, 1.0, n) if k % 2 else np.zeros(0)
        js = type(js)(header=type(js.header)(stamp=js.header.stamp, frame_id=""), name=names,
                      position=q, velocity=v, effort=np.zeros(0))
        st = js.header.stamp
        assert cdr.JointStateCdr(names).pack(st.sec, st.nanosec, q,
                                             v.tolist() if k % 2 else None) == \
            bytes(ts.serialize_cdr(js, "sensor_msgs/msg/JointState"))
        a = _random(ts, "std_msgs/msg/Float64MultiArray", rng)
        dims = [(d.label, d.size, d.stride) for d in a.layout.dim]
        assert cdr.Float64ArrayCdr(dims, len(a.data), a.layout.data_offset).pack(a.data) == \
            bytes(ts.serialize_cdr(a, "std_msgs/msg/Float64MultiArray"))


def test_the_writers_bytes_decode_in_rclpy():
    """What a node publishes as bytes is the message rclpy reads back."""
    pytest.importorskip("rclpy")
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Imu, JointState

    imu = Imu()
    imu.header.frame_id = "imu_link"
    imu.orientation.w = 1.0
    imu.orientation_covariance = [-1.0] + [0.0] * 8
    imu.angular_velocity_covariance = [1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-4]
    got = deserialize_message(cdr.ImuCdr(imu).pack(12, 345, (0.1, -0.2, 0.3), (0.0, 0.5, 9.8)),
                              Imu)
    assert (got.header.stamp.sec, got.header.stamp.nanosec, got.header.frame_id) == \
        (12, 345, "imu_link")
    assert _xyz(got.angular_velocity) == (0.1, -0.2, 0.3)
    assert _xyz(got.linear_acceleration) == (0.0, 0.5, 9.8)
    assert list(got.orientation_covariance) == [-1.0] + [0.0] * 8
    assert list(got.angular_velocity_covariance) == [1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-4]
    names = [f"joint{i}" for i in range(1, 9)]
    got = deserialize_message(cdr.JointStateCdr(names).pack(3, 4, [0.5] * 8, [-0.1] * 8),
                              JointState)
    assert got.name == names and list(got.position) == [0.5] * 8
    assert list(got.velocity) == [-0.1] * 8 and list(got.effort) == []
