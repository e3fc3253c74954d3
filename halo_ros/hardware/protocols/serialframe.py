"""The plain serial protocol: COBS-framed binary messages with sequence number and CRC-16.

Wire format. Every frame is sent as ``0x00 COBS(body) 0x00``: COBS (Consistent Overhead Byte
Stuffing, Cheshire & Baker 1999) removes every zero byte from the body, so 0x00 only ever
delimits frames; the leading delimiter ends any partial frame a lost byte left behind, so the
receiver resynchronises on the next good frame. Empty frames (two delimiters) are ignored.

Body (before COBS), little-endian:

| offset | size | field | meaning |
|---:|---:|---|---|
| 0 | 1 | type | message type, table below |
| 1 | 2 | seq | sender's sequence number, u16, +1 per frame, wraps at 65536 |
| 3 | 1 | len | payload length in bytes, 0 … 255 (the body is len + 6 bytes) |
| 4 | len | payload | fields of the message type, table below |
| 4 + len | 2 | crc | CRC-16/CCITT-FALSE over bytes 0 … 3 + len |

CRC-16/CCITT-FALSE: polynomial 0x1021, init 0xFFFF, no reflection, xorout 0 (check value of
"123456789" = 0x29B1). A body is at most 261 bytes, a COBS-encoded body at most 263; a longer run
between delimiters is dropped as oversized. n ≤ 8 rotors or joints, link order; f32 = IEEE-754
single; t = board time u64 in µs since boot. Direction: B→b bridge to board, b→B board to bridge.

| type | name | dir | payload | bytes |
|---:|---|---|---|---:|
| 0x01 | HEARTBEAT | both | role u8 (0 bridge, 1 board), flags u8 (see below) | 2 |
| 0x02 | MOTOR_COMMAND | B→b | n u8, throttle f32 × n (0 … 1) | 1 + 4n |
| 0x03 | JOINT_TARGETS | B→b | n u8, angle f32 × n (rad) | 1 + 4n |
| 0x04 | JOINT_STATE | b→B | t, n u8, angle f32 × n (rad), rate f32 × n (rad/s) | 9 + 8n |
| 0x05 | ACTUATOR_OUTPUTS | b→B | t, n u8, throttle applied f32 × n | 9 + 4n |
| 0x06 | ESC_TELEMETRY | b→B | t, n u8, rpm f32 × n, volt f32 × n, amp f32 × n | 9 + 12n |
| 0x07 | BOARD_STATUS | b→B | t, flags u32, accepted u32, rejected u32, rx_err u32, trips u16 | 26 |
| 0x08 | TIMESYNC | both | remote ns i64 (0 = request), origin ns i64 (echoed) | 16 |
| 0x09 | GRIPPER_COMMAND | B→b | command id u32 (> 0), g u8, on u8 × g (0 off, 1 on) | 5 + g |
| 0x0A | GRIPPER_STATE | b→B | t, last command id u32 (0 = none), g u8, state u8 × g | 13 + g |
| 0x0B | IMU | b→B | t, gyro f32 × 3 (rad/s), accel f32 × 3 (m/s²) | 32 |

g ≤ 16 grippers, in ``robot.gripper_links`` order; state 0 off, 1 on, 2 on and holding. The
board applies a GRIPPER_COMMAND whose id differs from the last one applied (the bridge repeats a
command, same id, until GRIPPER_STATE echoes it) and keeps its gripper state when the link is
lost.

IMU: one sample of the board's IMU, ``t`` = its sample time; gyro = angular rate, accel =
specific force (reads +9.81 on z at rest level), both x y z in the body axes x forward, y left,
z up (FLU, ``base_link``), sent at the IMU's rate (400 Hz by default: 41 bytes a frame on the
wire, 16.4 kB/s, 18 % of a 921600 baud 8N1 link; docs/hardware.md has the whole budget).

Flags: bridge bit0 = armed; board bit0 = ESCs armed, bit1 = watchdog tripped, bit2 = servo fault.
Heartbeats go both ways at 1 Hz.

Receiver checks, in order (each failure drops the frame and bumps one counter): run length
(``oversized``), COBS (``framing_errors``), body ≥ 6 bytes and len field = body − 6 (``truncated``
/ ``bad_length``), CRC (``crc_errors``), known type (``unknown``), payload size for the type and
n (``bad_length`` / ``invalid_values``), sequence number ahead of the last one (``duplicates``,
and skipped numbers add to ``seq_gaps``; a sender that restarted is re-synchronised only after
0.5 s without an accepted frame, so replayed frames never re-synchronise a live sender).
"""

from __future__ import annotations

import binascii
import struct
import time
from collections.abc import Callable
from typing import Any

from halo_ros.hardware.protocols.base import CodecStats, SeqTracker
from halo_ros.hardware.protocols.messages import (
    MAX_ACTUATORS,
    MAX_GRIPPERS,
    ActuatorOutputs,
    BoardStatus,
    EscTelemetry,
    GripperCommand,
    GripperState,
    Heartbeat,
    ImuSample,
    JointState,
    JointTargets,
    Message,
    MotorCommand,
    TimeSync,
)

HEARTBEAT = 0x01
MOTOR_COMMAND = 0x02
JOINT_TARGETS = 0x03
JOINT_STATE = 0x04
ACTUATOR_OUTPUTS = 0x05
ESC_TELEMETRY = 0x06
BOARD_STATUS = 0x07
TIMESYNC = 0x08
GRIPPER_COMMAND = 0x09
GRIPPER_STATE = 0x0A
IMU = 0x0B

HEADER = struct.Struct("<BHB")
CRC = struct.Struct("<H")
MAX_PAYLOAD = 255
MAX_BODY = HEADER.size + MAX_PAYLOAD + CRC.size          # 261
MAX_ENCODED = MAX_BODY + (MAX_BODY + 253) // 254          # 263

_HB = struct.Struct("<BB")
_STATUS = struct.Struct("<QIIIIH")
_SYNC = struct.Struct("<qq")
_TIME_N = struct.Struct("<QB")
_GRIP_CMD = struct.Struct("<IB")
_GRIP_STATE = struct.Struct("<QIB")
_IMU = struct.Struct("<Q6f")


def _u8s(values: tuple[int, ...], allowed: tuple[int, ...]) -> bytes:
    if len(values) > MAX_GRIPPERS:
        raise ValueError(f"{len(values)} grippers exceed the {MAX_GRIPPERS}-gripper limit")
    if any(int(v) not in allowed for v in values):
        raise ValueError(f"gripper values must be in {allowed}, got {list(values)}")
    return bytes(int(v) for v in values)


def _crc_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


_TABLE = _crc_table()


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (``binascii.crc_hqx`` is this CRC: polynomial 0x1021,
    unreflected; started at 0xFFFF; :func:`crc16_reference` is the table form)."""
    return binascii.crc_hqx(data, 0xFFFF)


def crc16_reference(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data``, table-driven in Python (the reference for :func:`crc16`)."""
    crc = 0xFFFF
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ _TABLE[((crc >> 8) ^ b) & 0xFF]
    return crc


def cobs_encode(data: bytes) -> bytes:
    """COBS-encode ``data`` (the result contains no zero byte): each zero-free run between
    zeros becomes (length + 1, run), a run of 254 non-zero bytes becomes (255, run) without an
    implied zero."""
    out = bytearray()
    parts = bytes(data).split(b"\x00")
    if len(data) < 254:  # no run can reach 254 bytes
        for part in parts:
            out.append(len(part) + 1)
            out += part
        return bytes(out)
    for part in parts:
        while len(part) >= 254:
            out.append(255)
            out += part[:254]
            part = part[254:]
        out.append(len(part) + 1)
        out += part
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Invert :func:`cobs_encode`; raises ValueError on an invalid encoding."""
    n = len(data)
    if n and data[0] != 255 and 0 not in data:
        # the usual case (a frame split at its delimiters, no 254-byte run): the decoded body
        # is the encoding without its first code and with every later code replaced by the
        # zero it stands for
        out = bytearray(data)
        i = out[0]
        while i < n:
            code = out[i]
            if code == 255:
                return _cobs_decode(data)
            out[i] = 0
            i += code
        if i > n:
            raise ValueError("COBS block runs past the end of the frame")
        del out[0]
        return bytes(out)
    return _cobs_decode(data)


def _cobs_decode(data: bytes) -> bytes:
    """:func:`cobs_decode` block by block, with every check (zero bytes, 255 codes)."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise ValueError("zero byte inside a COBS frame")
        end = i + code
        if end > n:
            raise ValueError("COBS block runs past the end of the frame")
        block = data[i + 1:end]
        if 0 in block:
            raise ValueError("zero byte inside a COBS frame")
        out += block
        i = end
        if code != 255 and i < n:
            out.append(0)
    return bytes(out)


#: "<kf" structs, k = 0 ... 3 * MAX_ACTUATORS (the float arrays of the payloads)
_FLOATS = tuple(struct.Struct(f"<{k}f") for k in range(3 * MAX_ACTUATORS + 1))
#: "<B kf" structs: a count and k floats (MOTOR_COMMAND, JOINT_TARGETS)
_N_FLOATS = tuple(struct.Struct(f"<B{k}f") for k in range(MAX_ACTUATORS + 1))


def _floats(values: tuple[float, ...]) -> bytes:
    return _FLOATS[len(values)].pack(*values) if len(values) < len(_FLOATS) else \
        struct.pack(f"<{len(values)}f", *values)


def _n(values: tuple[float, ...]) -> int:
    if len(values) > MAX_ACTUATORS:
        raise ValueError(f"{len(values)} values exceed the {MAX_ACTUATORS}-actuator limit")
    return len(values)


def _enc_heartbeat(msg: Heartbeat) -> tuple[int, bytes]:
    return HEARTBEAT, _HB.pack(msg.role & 0xFF, msg.flags & 0xFF)


def _enc_motor(msg: MotorCommand) -> tuple[int, bytes]:
    n = _n(msg.commands)
    return MOTOR_COMMAND, _N_FLOATS[n].pack(n, *msg.commands)


def _enc_targets(msg: JointTargets) -> tuple[int, bytes]:
    n = _n(msg.positions)
    return JOINT_TARGETS, _N_FLOATS[n].pack(n, *msg.positions)


def _enc_joint_state(msg: JointState) -> tuple[int, bytes]:
    if len(msg.velocities) != len(msg.positions):
        raise ValueError("JointState positions and velocities differ in length")
    n = _n(msg.positions)
    return JOINT_STATE, (_TIME_N.pack(msg.time_us, n)
                         + _FLOATS[2 * n].pack(*msg.positions, *msg.velocities))


def _enc_outputs(msg: ActuatorOutputs) -> tuple[int, bytes]:
    return ACTUATOR_OUTPUTS, _TIME_N.pack(msg.time_us, _n(msg.outputs)) + _floats(msg.outputs)


def _enc_esc(msg: EscTelemetry) -> tuple[int, bytes]:
    if not len(msg.rpm) == len(msg.voltage) == len(msg.current):
        raise ValueError("EscTelemetry arrays differ in length")
    return ESC_TELEMETRY, (_TIME_N.pack(msg.time_us, _n(msg.rpm)) + _floats(msg.rpm)
                           + _floats(msg.voltage) + _floats(msg.current))


def _enc_status(msg: BoardStatus) -> tuple[int, bytes]:
    return BOARD_STATUS, _STATUS.pack(msg.time_us, msg.flags, msg.commands_accepted,
                                      msg.commands_rejected, msg.rx_errors, msg.watchdog_trips)


def _enc_sync(msg: TimeSync) -> tuple[int, bytes]:
    return TIMESYNC, _SYNC.pack(msg.remote_ns, msg.origin_ns)


def _enc_grip_cmd(msg: GripperCommand) -> tuple[int, bytes]:
    body = _u8s(msg.on, (0, 1))
    return GRIPPER_COMMAND, _GRIP_CMD.pack(msg.command_id, len(body)) + body


def _enc_grip_state(msg: GripperState) -> tuple[int, bytes]:
    body = _u8s(msg.states, (0, 1, 2))
    return GRIPPER_STATE, _GRIP_STATE.pack(msg.time_us, msg.command_id, len(body)) + body


def _enc_imu(msg: ImuSample) -> tuple[int, bytes]:
    if len(msg.gyro) != 3 or len(msg.accel) != 3:
        raise ValueError("ImuSample gyro and accel need 3 values each")
    return IMU, _IMU.pack(msg.time_us, *msg.gyro, *msg.accel)


#: message class -> its payload encoder
_ENCODERS: dict[type, Callable[[Any], tuple[int, bytes]]] = {
    Heartbeat: _enc_heartbeat, MotorCommand: _enc_motor, JointTargets: _enc_targets,
    JointState: _enc_joint_state, ActuatorOutputs: _enc_outputs, EscTelemetry: _enc_esc,
    BoardStatus: _enc_status, TimeSync: _enc_sync, GripperCommand: _enc_grip_cmd,
    GripperState: _enc_grip_state, ImuSample: _enc_imu}


def encode_payload(msg: Message) -> tuple[int, bytes]:
    """(type, payload bytes) of a message."""
    enc = _ENCODERS.get(type(msg))
    if enc is None:
        enc = next((f for cls, f in _ENCODERS.items() if isinstance(msg, cls)), None)
        if enc is None:
            raise TypeError(f"no serial mapping for {type(msg).__name__}")
    return enc(msg)


class _BadLength(ValueError):
    pass


def _unpack_floats(payload: bytes, offset: int, n: int, arrays: int) -> list[tuple[float, ...]]:
    if len(payload) != offset + 4 * n * arrays:
        raise _BadLength
    vals = _FLOATS[n * arrays].unpack_from(payload, offset)
    return [vals[k * n:(k + 1) * n] for k in range(arrays)]


def _dec_heartbeat(kind: int, payload: bytes) -> Message:
    if len(payload) != _HB.size:
        raise _BadLength
    role, flags = _HB.unpack(payload)
    return Heartbeat(role, flags)


def _dec_n_floats(kind: int, payload: bytes) -> Message:
    if not payload:
        raise _BadLength
    n = payload[0]
    if n > MAX_ACTUATORS:
        raise ValueError("too many actuators")
    (vals,) = _unpack_floats(payload, 1, n, 1)
    return MotorCommand(vals) if kind == MOTOR_COMMAND else JointTargets(vals)


def _dec_sync(kind: int, payload: bytes) -> Message:
    if len(payload) != _SYNC.size:
        raise _BadLength
    return TimeSync(*_SYNC.unpack(payload))


def _dec_gripper(kind: int, payload: bytes) -> Message:
    head = _GRIP_CMD if kind == GRIPPER_COMMAND else _GRIP_STATE
    if len(payload) < head.size:
        raise _BadLength
    fields = head.unpack_from(payload)
    g = fields[-1]
    if g > MAX_GRIPPERS:
        raise ValueError("too many grippers")
    if len(payload) != head.size + g:
        raise _BadLength
    vals = tuple(payload[head.size:])
    if kind == GRIPPER_COMMAND:
        if fields[0] == 0 or any(v > 1 for v in vals):
            raise ValueError("gripper command values must be 0/1, id > 0")
        return GripperCommand(fields[0], vals)
    if any(v > 2 for v in vals):
        raise ValueError("gripper states must be 0/1/2")
    return GripperState(fields[0], fields[1], vals)


def _dec_imu(kind: int, payload: bytes) -> Message:
    if len(payload) != _IMU.size:
        raise _BadLength
    v = _IMU.unpack(payload)
    return ImuSample(v[0], v[1:4], v[4:7])


def _dec_status(kind: int, payload: bytes) -> Message:
    if len(payload) != _STATUS.size:
        raise _BadLength
    return BoardStatus(*_STATUS.unpack(payload))


def _dec_time_arrays(kind: int, payload: bytes) -> Message:
    if len(payload) < _TIME_N.size:
        raise _BadLength
    t, n = _TIME_N.unpack_from(payload)
    if n > MAX_ACTUATORS:
        raise ValueError("too many actuators")
    if kind == JOINT_STATE:
        a = _unpack_floats(payload, _TIME_N.size, n, 2)
        return JointState(t, a[0], a[1])
    if kind == ACTUATOR_OUTPUTS:
        a = _unpack_floats(payload, _TIME_N.size, n, 1)
        return ActuatorOutputs(t, a[0])
    a = _unpack_floats(payload, _TIME_N.size, n, 3)
    return EscTelemetry(t, a[0], a[1], a[2])


#: message type -> its payload decoder
_DECODERS: dict[int, Callable[[int, bytes], Message]] = {
    HEARTBEAT: _dec_heartbeat, MOTOR_COMMAND: _dec_n_floats, JOINT_TARGETS: _dec_n_floats,
    TIMESYNC: _dec_sync, GRIPPER_COMMAND: _dec_gripper, GRIPPER_STATE: _dec_gripper,
    IMU: _dec_imu, BOARD_STATUS: _dec_status, JOINT_STATE: _dec_time_arrays,
    ACTUATOR_OUTPUTS: _dec_time_arrays, ESC_TELEMETRY: _dec_time_arrays}


def decode_payload(kind: int, payload: bytes) -> Message:
    """Message from (type, payload); _BadLength / ValueError / KeyError on a bad payload."""
    return _DECODERS[kind](kind, payload)


class SerialCodec:
    """Encoder/decoder of the framed serial protocol (see the module docstring)."""

    #: One line for parameter descriptions (the registry's choices).
    summary = "COBS frames"
    #: True: it runs on the board's serial port (``serial_port`` / a pty in the simulator).
    serial_link = True

    @classmethod
    def from_settings(cls, s: Any, clock: Callable[[], float] = time.monotonic,
                      wall_clock: Callable[[], float] = time.time) -> SerialCodec:
        """The codec for any :class:`~halo_ros.hardware.transport.TransportSettings` (the
        frames carry no ids or signature; ``wall_clock`` is not used)."""
        return cls(clock=clock)

    def __init__(self, clock: Callable[[], float] = time.monotonic,
                 resync_silence: float = 0.5) -> None:
        """``clock``: monotonic s for the sequence check's re-synchronisation (an I/O clock)."""
        self.stats = CodecStats()
        self.clock = clock
        self._tx_seq = 0
        self._buf = bytearray()
        self._overflow = False
        self._seq = SeqTracker(16, resync_silence=resync_silence)

    def encode(self, msg: Message) -> bytes:
        """``0x00 COBS(body) 0x00`` for ``msg``; advances the sequence number."""
        kind, payload = encode_payload(msg)
        body = HEADER.pack(kind, self._tx_seq, len(payload)) + payload
        body += CRC.pack(binascii.crc_hqx(body, 0xFFFF))
        self._tx_seq = (self._tx_seq + 1) & 0xFFFF
        if len(body) < 254:  # cobs_encode between the delimiters, no run reaches 254 bytes
            frame = bytearray(b"\x00")
            for part in body.split(b"\x00"):
                frame.append(len(part) + 1)
                frame += part
            frame.append(0)
            frame = bytes(frame)
        else:
            frame = b"\x00" + cobs_encode(body) + b"\x00"
        st = self.stats
        st.tx_frames += 1
        st.tx_bytes += len(frame)
        return frame

    def decode(self, data: bytes) -> list[Message]:
        """Feed received bytes (any chunking); returns the good messages. Never raises."""
        n = len(data)
        self.stats.rx_bytes += n
        if n > 2 and data[0] == 0 == data[-1] and not self._buf and not self._overflow \
                and data.find(0, 1) == n - 1:  # one whole frame (a datagram): as below
            if n - 2 > MAX_ENCODED:
                self.stats.oversized += 1
                return []
            msg = self._frame(bytes(data[1:-1]))
            return [] if msg is None else [msg]
        out: list[Message] = []
        parts = bytes(data).split(b"\x00")
        rest = parts.pop()  # after the last delimiter: the start of a frame still to come
        for k, part in enumerate(parts):  # each run ends at a delimiter
            if k == 0 and (self._buf or self._overflow):  # the end of a pending frame
                self._append(part)
                msg = self._end_frame()
            elif len(part) > MAX_ENCODED:  # as _append then _end_frame, without the copies
                self.stats.oversized += 1
                msg = None
            else:
                msg = self._frame(part) if part else None
            if msg is not None:
                out.append(msg)
        self._append(rest)
        return out

    def flush(self) -> list[Message]:
        """Drop a pending partial frame (end of a datagram, or the line went idle)."""
        if self._buf or self._overflow:
            if self._overflow:
                self.stats.oversized += 1
            else:
                self.stats.truncated += 1
        self._buf.clear()
        self._overflow = False
        return []

    def _append(self, chunk: bytes) -> None:
        if self._overflow or not chunk:
            return
        self._buf += chunk
        if len(self._buf) > MAX_ENCODED:
            self._overflow = True
            self._buf.clear()

    def _end_frame(self) -> Message | None:
        st = self.stats
        if self._overflow:
            self._overflow = False
            st.oversized += 1
            return None
        if not self._buf:
            return None
        raw = bytes(self._buf)
        self._buf.clear()
        return self._frame(raw)

    def _frame(self, raw: bytes) -> Message | None:
        """The message of one COBS-encoded frame (no delimiters), or None (counted)."""
        st = self.stats
        try:
            body = cobs_decode(raw)
        except ValueError:
            st.framing_errors += 1
            return None
        size = len(body) - 6  # the payload's, after the header and the CRC
        if size < 0:
            st.truncated += 1
            return None
        kind, seq, length = HEADER.unpack_from(body)
        if length != size:
            if length > size:
                st.truncated += 1
            else:
                st.bad_length += 1
            return None
        if body[-2] | body[-1] << 8 != binascii.crc_hqx(body[:-2], 0xFFFF):  # CRC, LE u16
            st.crc_errors += 1
            return None
        dec = _DECODERS.get(kind)
        if dec is None:
            st.unknown += 1
            return None
        try:
            msg = dec(kind, body[4:-2])
        except _BadLength:
            st.bad_length += 1
            return None
        except (ValueError, struct.error):
            st.invalid_values += 1
            return None
        tracker = self._seq
        if not tracker.next_in_order(seq, self.clock()):
            gaps, dups = tracker.gaps, tracker.duplicates
            ok = tracker.check(seq, self.clock())
            if tracker.gaps != gaps:
                st.seq_gaps += tracker.gaps - gaps
            if tracker.duplicates != dups:
                st.duplicates += tracker.duplicates - dups
            if not ok:
                return None
        st.rx_frames += 1
        return msg
