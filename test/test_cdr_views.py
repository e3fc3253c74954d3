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
