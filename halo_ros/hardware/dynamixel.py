"""Dynamixel X-series servos on one bus, through ROBOTIS's ``dynamixel_sdk`` (Protocol 2.0).

:class:`DynamixelBus` drives the joints' servos: ``step(now, targets, armed)`` sends the Goal
Positions of every joint in one GroupSyncWrite (address 116) and reads Present Current /
Load, Velocity and Position of every joint in one SYNC_READ of the contiguous block 126..135,
then returns a :class:`DynamixelFeedback`. Time is an argument; the only I/O is the SDK's port
(a ``PortHandler``, or any object with its methods, such as the emulator's in-process port).

Frames and units: joint angle q (rad, the robot's joint frame) and servo position p (ticks,
0.088° = 2π/4096 rad each, 2048 = the horn's centre) are related by
``q = offset + sign · (p − 2048) · 2π/4096``; velocities by ``q̇ = sign · v · 0.229 rpm``.
Profile Velocity (112) is the robot's ``servo_speed`` (rad/s) in 0.229 rpm units.

Rules:

- Start-up refuses (one-line reason, no write at all, so nothing moves) when the port does not
  open, a configured id does not answer a ping, answers as another model, the bus answers with
  CRC errors, or a servo is not in position control mode (Operating Mode 11 ≠ 3). Duplicated
  ids, unknown models and lists of the wrong length are refused when the parameters are built.
- Torque is enabled only once every joint's present position has been read and is within
  ``torque_on_tolerance`` of the target (max-norm); until then targets are refused (counted,
  with the reason) and torque stays off. Goal Position is written (= that target) just before
  Torque Enable, so the servos do not jump. Torque is never disabled while armed.
- The status packet's alert bit (0x80) makes the driver read Hardware Error Status (70); its
  bits become a per-joint fault flag with a one-line reason (the servo itself cuts its torque).
- A reply that does not arrive is counted per joint; ``dead_after`` misses in a row mark the
  servo as not answering. A corrupt status packet (CRC) is counted and dropped: the previous
  good value stays, with its age.
- Reboot and EEPROM writes (ID, baud rate, operating mode, return delay) are refused while
  armed, and on a servo whose torque is on.
- The serial device is locked (``flock``) while the driver has it open: a second driver on the
  same bus (a second bridge) is refused at its start with the reason and retries every
  ``reopen_period`` s (two drivers on one half-duplex bus collide on the line and each takes
  the other's replies).
- A port that fails (unplugged adapter: an OSError from the SDK's serial port) is reported,
  counted and closed; the bus tries to start again every ``reopen_period`` s.
- ``realtime_priority`` > 0: the thread that cycles the bus runs under SCHED_FIFO at that
  priority (:func:`set_thread_realtime`, applied by the caller's thread; refused with the
  reason without CAP_SYS_NICE).

May import: ``halo_ros.core`` and ``dynamixel_sdk`` (PyPI ``dynamixel-sdk``, or the ROS package
``ros-jazzy-dynamixel-sdk``, rosdep key ``dynamixel_sdk``); never rclpy, never a clock.
"""

from __future__ import annotations

import errno
import math
import os
import select
import struct
import termios
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from halo_ros.core.clock import sample_age
from halo_ros.core.config import ConfigError, RobotParams
from halo_ros.core.params import build, param
from halo_ros.hardware.transport import lock_device

# --- control tables (ROBOTIS e-manual, X series, Protocol 2.0) -------------------------------

#: Position unit: 0.088° per tick = 2π/4096 rad.
POSITION_UNIT = 2.0 * math.pi / 4096.0
#: The tick that is 0 rad in the servo's frame (the horn's centre).
POSITION_CENTRE = 2048
#: Velocity unit (Present Velocity 128, Profile Velocity 112): 0.229 rpm in rad/s.
VELOCITY_UNIT = 0.229 * 2.0 * math.pi / 60.0
#: Operating Mode (11) value of position control.
POSITION_MODE = 3
#: First RAM address; below it is EEPROM (written only with torque off).
EEPROM_END = 64
#: Baud Rate register (8) value -> bit/s.
BAUD_RATES = {0: 9600, 1: 57600, 2: 115200, 3: 1_000_000, 4: 2_000_000, 5: 3_000_000,
              6: 4_000_000, 7: 4_500_000}

#: Fields common to the X-series models here: name -> (address, size in bytes, writable).
_X_FIELDS: dict[str, tuple[int, int, bool]] = {
    "model_number": (0, 2, False),
    "firmware_version": (6, 1, False),
    "id": (7, 1, True),
    "baud_rate": (8, 1, True),
    "return_delay_time": (9, 1, True),
    "drive_mode": (10, 1, True),
    "operating_mode": (11, 1, True),
    "homing_offset": (20, 4, True),
    "velocity_limit": (44, 4, True),
    "max_position_limit": (48, 4, True),
    "min_position_limit": (52, 4, True),
    "shutdown": (63, 1, True),
    "torque_enable": (64, 1, True),
    "led": (65, 1, True),
    "status_return_level": (68, 1, True),
    "hardware_error_status": (70, 1, False),
    "goal_velocity": (104, 4, True),
    "profile_acceleration": (108, 4, True),
    "profile_velocity": (112, 4, True),
    "goal_position": (116, 4, True),
    "moving": (122, 1, False),
    "present_pwm": (124, 2, False),
    "present_velocity": (128, 4, False),
    "present_position": (132, 4, False),
    "present_input_voltage": (144, 2, False),
    "present_temperature": (146, 1, False),
}
_CURRENT_FIELDS = {"current_limit": (38, 2, True), "goal_current": (102, 2, True),
                   "present_current": (126, 2, False)}


@dataclass(frozen=True)
class ControlTable:
    """One model's control table: ``fields`` name -> (address, size, writable).

    ``current_unit``: A per unit of Present Current (126), None when the model has no current
    sensing (126 is then Present Load, 0.1 %). ``max_speed``: no-load speed at the nominal
    voltage, rad/s. ``size``: bytes of the table modelled (through Present Temperature).
    """

    model: str
    model_number: int
    fields: Mapping[str, tuple[int, int, bool]]
    current_unit: float | None
    max_speed: float
    size: int = 147

    def address(self, name: str) -> int:
        return self.fields[name][0]

    def width(self, name: str) -> int:
        return self.fields[name][1]


def _x_table(model: str, number: int, current_unit: float | None, rpm: float) -> ControlTable:
    f = dict(_X_FIELDS)
    if current_unit is not None:
        f.update(_CURRENT_FIELDS)
    else:
        f["present_load"] = (126, 2, False)
    return ControlTable(model, number, f, current_unit, rpm * 2.0 * math.pi / 60.0)


#: Control table per model name.
CONTROL_TABLES: dict[str, ControlTable] = {t.model: t for t in (
    _x_table("XM430-W350", 1020, 2.69e-3, 46.0),   # 46 rpm at 12 V, 2.69 mA/unit
    _x_table("XL430-W250", 1060, None, 57.0),      # 57 rpm at 11.1 V, Present Load only
    _x_table("XC330-M288", 1240, 1.0e-3, 81.0),    # 81 rpm at 5 V, 1 mA/unit
)}

#: The feedback block read every cycle: Present Current/Load 126 .. Present Position 135.
FEEDBACK_ADDRESS = 126
FEEDBACK_LENGTH = 10
#: Most bytes taken from the port per read (eight feedback statuses are 168).
READ_CHUNK = 4096
GOAL_ADDRESS = 116

#: Protocol 2.0 instructions the driver sends itself (the groups send SYNC_READ / SYNC_WRITE).
INST_PING, INST_READ, INST_WRITE, INST_REBOOT = 0x01, 0x02, 0x03, 0x08

#: Hardware Error Status (70) bit -> name.
HARDWARE_ERROR_BITS = {0: "input voltage", 2: "overheating", 3: "motor encoder",
                       4: "electrical shock", 5: "overload"}
#: Status packet error byte: alert bit, and the low 7 bits' error numbers.
ALERT_BIT = 0x80
ERR_RESULT_FAIL, ERR_INSTRUCTION, ERR_CRC, ERR_DATA_RANGE = 1, 2, 3, 4
ERR_DATA_LENGTH, ERR_DATA_LIMIT, ERR_ACCESS = 5, 6, 7
STATUS_ERRORS = {ERR_RESULT_FAIL: "result fail", ERR_INSTRUCTION: "instruction error",
                 ERR_CRC: "CRC error", ERR_DATA_RANGE: "data range", ERR_DATA_LENGTH: "data length",
                 ERR_DATA_LIMIT: "data limit", ERR_ACCESS: "access error"}


# --- the wire: Protocol 2.0 packets -----------------------------------------------------------

#: Packet header (then a reserved 0x00), the status instruction, the highest servo id and the
#: longest packet length field the SDK accepts.
HEADER = b"\xff\xff\xfd"
INST_STATUS = 0x55
MAX_ID = 0xFC
MAX_LENGTH = 1024


def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x8005) if c & 0x8000 else c << 1
        table.append(c & 0xFFFF)
    return table


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray, crc: int = 0) -> int:
    """Dynamixel CRC-16 (polynomial 0x8005, initial 0, not reflected) of ``data``."""
    for b in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Byte stuffing of a packet body: an ``FD`` after ``FF FF FD`` is added."""
    if HEADER not in body:
        return bytes(body)
    out = bytearray()
    for b in body:
        out.append(b)
        if len(out) >= 3 and out[-3:] == HEADER:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """Inverse of :func:`stuff`: the ``FD`` after ``FF FF FD`` is dropped."""
    if HEADER not in body:
        return bytes(body)
    out = bytearray()
    stuffed = False
    for b in body:
        if b == 0xFD and not stuffed and out[-3:] == HEADER:
            stuffed = True
            continue
        out.append(b)
        stuffed = False
    return bytes(out)


class StatusReader:
    """Status packets out of the bytes read from the bus, with the checks of the SDK's
    ``rxPacket``: header ``FF FF FD 00``, id <= :data:`MAX_ID`, length <= :data:`MAX_LENGTH`,
    instruction 0x55 (anything else: one byte dropped, the search goes on), CRC (a packet that
    fails it is dropped and counted in ``crc_errors``), unstuffed. The driver reads everything
    waiting at once and takes the packets from here: one read per burst instead of two reads
    and a wait per packet."""

    def __init__(self) -> None:
        self.buf = bytearray()
        self.crc_errors = 0

    def feed(self, data: bytes | Sequence[int]) -> None:
        self.buf += bytes(data)

    @property
    def partial(self) -> bool:
        """Bytes of a packet that has not fully arrived are waiting."""
        return self.buf.find(HEADER) >= 0

    def next(self) -> tuple[int, int, bytes] | None:
        """(id, error byte, parameters) of the next good status packet, None: none complete."""
        buf = self.buf
        while True:
            i = buf.find(HEADER)
            if i < 0:
                keep = 2 if buf.endswith(b"\xff\xff") else 1 if buf.endswith(b"\xff") else 0
                del buf[:len(buf) - keep]
                return None
            del buf[:i]
            if len(buf) < 11:   # the shortest status: header .. error, CRC
                return None
            length = buf[5] | buf[6] << 8
            if buf[3] != 0 or buf[4] > MAX_ID or length > MAX_LENGTH or length < 4 or \
                    buf[7] != INST_STATUS:
                del buf[:1]
                continue
            total = 7 + length
            if len(buf) < total:
                return None
            raw = bytes(buf[:total])
            del buf[:total]
            if crc16(raw[:-2]) != (raw[-2] | raw[-1] << 8):
                self.crc_errors += 1
                continue
            body = unstuff(raw[7:-2])
            return raw[4], body[1], body[2:]


# --- units ------------------------------------------------------------------------------------

def joint_to_ticks(q: float, offset: float = 0.0, sign: int = 1) -> int:
    """Goal Position ticks for joint angle ``q`` (rad)."""
    return round(POSITION_CENTRE + sign * (q - offset) / POSITION_UNIT)


def ticks_to_joint(ticks: int, offset: float = 0.0, sign: int = 1) -> float:
    """Joint angle (rad) of servo position ``ticks``."""
    return offset + sign * (ticks - POSITION_CENTRE) * POSITION_UNIT


def speed_to_units(speed: float) -> int:
    """Profile Velocity units (0.229 rpm) of ``speed`` rad/s, at least 1 (0 means unlimited)."""
    return max(1, round(abs(speed) / VELOCITY_UNIT))


def signed(value: int, size: int) -> int:
    """Two's-complement value of an unsigned ``size``-byte register."""
    bits = 8 * size
    return value - (1 << bits) if value >= 1 << (bits - 1) else value


def unsigned(value: int, size: int) -> int:
    """Register bytes' unsigned value of a signed ``value``."""
    return value & ((1 << (8 * size)) - 1)


#: The 126..135 block: Present Current (int16), Velocity (int32), Position (int32), little-endian.
_FEEDBACK_BLOCK = struct.Struct("<hii")


def decode_feedback(block: Sequence[int], table: ControlTable, offset: float,
                    sign: int) -> tuple[float, float, float]:
    """(q rad, q̇ rad/s, current A or nan) of the 126..135 block of one servo."""
    cur, vel, pos = _FEEDBACK_BLOCK.unpack_from(bytes(block))
    current = cur * table.current_unit if table.current_unit is not None else math.nan
    return ticks_to_joint(pos, offset, sign), sign * vel * VELOCITY_UNIT, sign * current


def decode_hardware_error(bits: int) -> str:
    """One-line reason of a Hardware Error Status value ('' when 0)."""
    names = [f"{name} (bit {b})" for b, name in HARDWARE_ERROR_BITS.items() if bits & (1 << b)]
    unknown = bits & ~sum(1 << b for b in HARDWARE_ERROR_BITS)
    if unknown:
        names.append(f"unknown bits 0x{unknown:02x}")
    return ", ".join(names)


def torque_rule(present: np.ndarray, fresh: np.ndarray, target: np.ndarray | None,
                tolerance: float) -> tuple[bool, str]:
    """May torque be enabled: every joint read and within ``tolerance`` (rad) of ``target``?"""
    if target is None:
        return False, "torque off: no target yet"
    if not np.all(fresh):
        missing = [i + 1 for i in np.flatnonzero(~fresh)]
        return False, f"torque off: joints {missing} not read yet"
    err = np.abs(present - target)
    j = int(np.argmax(err))
    if err[j] > tolerance:
        return False, (f"torque off: joint {j + 1} at {present[j]:.3f} rad, target "
                       f"{target[j]:.3f} rad ({err[j]:.3f} > {tolerance:g} rad)")
    return True, ""


# --- parameters -------------------------------------------------------------------------------

@dataclass(frozen=True)
class DynamixelParams:
    """The servo bus: port, baud rate, and per joint (joint order) id, offset, sign, model.

    Robot numbers (joint count, servo_speed) come from ``robot`` (not a parameter).
    """

    port: str = param("/dev/ttyUSB0", desc="serial device of the bus (U2D2, USB-RS485)")
    baud: int = param(1_000_000, choices=tuple(BAUD_RATES.values()), unit="baud",
                      desc="bus baud rate (every servo set to it)")
    ids: tuple[int, ...] = param([1, 2, 3, 4, 5, 6, 7, 8], kind="int[]", lo=0, hi=252,
                                 desc="servo id per joint")
    offsets: tuple[float, ...] = param([0.0] * 8, kind="float[]", lo=-math.pi, hi=math.pi,
                                       unit="rad", desc="joint angle at servo position 2048")
    signs: tuple[int, ...] = param([1] * 8, kind="int[]", lo=-1, hi=1,
                                   desc="+1 or -1: joint angle direction vs servo ticks")
    models: tuple[str, ...] = param(["XM430-W350"] * 8, kind="str[]",
                                    desc="servo model per joint: "
                                         + ", ".join(CONTROL_TABLES))
    torque_on_tolerance: float = param(0.05, lo=0.001, hi=1.0, unit="rad",
                                       desc="torque is enabled only when every present "
                                            "position is this close to the target")
    read_timeout_ms: float = param(10.0, lo=1.0, hi=100.0, unit="ms",
                                   desc="wait for the status packets of one sync read")
    dead_after: int = param(3, lo=1, hi=1000,
                            desc="missed replies in a row before a servo is not answering")
    reopen_period: float = param(1.0, lo=0.05, hi=60.0, unit="s",
                                 desc="between start-up attempts after a refusal or a lost "
                                      "port")
    realtime_priority: int = param(0, lo=0, hi=99,
                                   desc="SCHED_FIFO priority of the thread that cycles the "
                                        "bus (0: the default scheduler; needs root or "
                                        "CAP_SYS_NICE)")
    robot: RobotParams | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        n = len(self.ids)
        for name in ("offsets", "signs", "models"):
            if len(getattr(self, name)) != n:
                raise ConfigError(f"dynamixel.{name}: {len(getattr(self, name))} entries for "
                                  f"{n} ids")
        if self.robot is not None and n != self.robot.n_links:
            raise ConfigError(f"dynamixel.ids: {n} ids for {self.robot.n_links} joints")
        dup = sorted({i for i in self.ids if self.ids.count(i) > 1})
        if dup:
            raise ConfigError(f"dynamixel.ids: duplicated servo id(s) {dup}")
        bad = [s for s in self.signs if s not in (-1, 1)]
        if bad:
            raise ConfigError(f"dynamixel.signs: must be +1 or -1, got {bad}")
        unknown = sorted({m for m in self.models if m not in CONTROL_TABLES})
        if unknown:
            raise ConfigError(f"dynamixel.models: unknown model(s) {unknown}; known: "
                              f"{', '.join(CONTROL_TABLES)}")

    @classmethod
    def from_values(cls, robot: RobotParams, values: Mapping[str, Any]) -> DynamixelParams:
        """Validated parameters from a mapping (a halo.yaml section) for ``robot``."""
        return replace(build(cls, values, "dynamixel"), robot=robot)

    @property
    def servo_speed(self) -> float:
        """Profile speed, rad/s: the robot's servo_speed."""
        return (self.robot or RobotParams()).servo_speed


# --- the bus ----------------------------------------------------------------------------------

def set_thread_realtime(priority: int) -> str:
    """Put the calling thread under SCHED_FIFO at ``priority`` (1..99; 0 leaves it as it is):
    its wake-ups preempt every normal process, as a servo loop on a robot computer does.
    Returns '' or the one-line reason it was refused (no CAP_SYS_NICE, no SCHED_FIFO)."""
    if priority <= 0:
        return ""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        return f"SCHED_FIFO priority {priority} refused: {exc}"
    return ""


CLOSED, REFUSED, WAITING, RUNNING, LOST = "closed", "refused", "waiting", "running", "lost"

#: What a failing serial port raises through the SDK (pyserial's errors are OSErrors;
#: a tcflush on a vanished pty raises termios.error).
PORT_ERRORS = (OSError, termios.error)


@dataclass
class DynamixelCounters:
    """Event counters of the servo bus."""

    cycles: int = 0
    crc_errors: int = 0          # corrupt status packets (dropped)
    missed_replies: int = 0      # expected status packets that did not arrive
    status_errors: int = 0       # status packets with an error number (not the alert bit)
    tx_failures: int = 0         # instruction packets the SDK could not send
    refused_targets: int = 0     # targets not sent (torque rule, not finite, out of range)
    refused_requests: int = 0    # torque-off / reboot / EEPROM requests refused
    port_losses: int = 0         # the port failed while open
    start_refusals: int = 0      # start-up attempts refused
    fault_onsets: int = 0        # a joint's hardware error status went non-zero


@dataclass(frozen=True)
class Reply:
    """Answer to a request: accepted, or the reason why not."""

    accepted: bool
    reason: str = ""


@dataclass
class DynamixelFeedback:
    """The bus after one ``step`` (joint order; rad, rad/s, A; ages s at ``time``).

    ``position``/``velocity``/``current`` hold the last good reading (nan before the first;
    current nan on models without current sensing); ``fresh``: read in this step; ``age``:
    since the last good reading (inf: never). ``fault``/``fault_reason``: hardware error status.
    ``answering``: False after ``dead_after`` missed replies in a row. ``state``: closed,
    refused, waiting (torque off, torque rule pending), running (torque on) or lost.
    """

    time: float
    state: str
    reason: str
    torque_on: bool
    position: np.ndarray
    velocity: np.ndarray
    current: np.ndarray
    fresh: np.ndarray
    age: np.ndarray
    fault: np.ndarray
    fault_reason: tuple[str, ...]
    answering: np.ndarray
    counters: DynamixelCounters


def _sdk() -> Any:
    try:
        import dynamixel_sdk  # import ok: optional dependency, at bus construction only
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ConfigError("dynamixel: the dynamixel_sdk module is missing: pip install "
                          "'halo_ros[dynamixel]' (PyPI dynamixel-sdk) or apt install "
                          "ros-jazzy-dynamixel-sdk") from exc
    return dynamixel_sdk



def _lock(port: Any) -> bool:
    """Lock the serial device of an SDK ``port`` for this driver (``flock``, released when the
    port closes); False when another holds it. A port without a descriptor (the in-process
    port) is not locked."""
    fileno = getattr(getattr(port, "ser", None), "fileno", None)
    return True if fileno is None else lock_device(fileno())


class DynamixelBus:
    """The servos of the joints on one Protocol 2.0 bus (see the module docstring).

    ``port``: a ``PortHandler``-compatible object (default: ``dynamixel_sdk.PortHandler`` on
    ``params.port``). Not thread-safe: one caller steps it.
    """

    def __init__(self, params: DynamixelParams, port: Any | None = None) -> None:
        self.sdk = _sdk()
        self.p = params
        self.n = len(params.ids)
        self.ids = list(params.ids)
        self.tables = [CONTROL_TABLES[m] for m in params.models]
        self.offsets = np.array(params.offsets, dtype=float)
        self.signs = np.array(params.signs, dtype=int)
        self.port = port if port is not None else self.sdk.PortHandler(params.port)
        self.ph = self.sdk.PacketHandler(2.0)
        self.counters = DynamixelCounters()
        self.state = CLOSED
        self.reason = "not started"
        self.torque_on = False
        self._torque_wanted = True
        self._next_start = -math.inf
        self._goal: np.ndarray | None = None
        self.position = np.full(self.n, math.nan)
        self.velocity = np.full(self.n, math.nan)
        self.current = np.full(self.n, math.nan)
        self._read_t: list[float | None] = [None] * self.n
        self.misses = np.zeros(self.n, dtype=int)
        self.hw_error = np.zeros(self.n, dtype=int)
        self._fresh = np.zeros(self.n, dtype=bool)

    # -- life cycle --

    def step(self, now: float, targets: Sequence[float] | None, armed: bool) -> DynamixelFeedback:
        """One bus cycle at ``now`` (s): start if needed, write ``targets`` (rad, joint order;
        None: keep the goals), read every servo. ``armed``: the robot is armed."""
        self._fresh[:] = False
        if self.state in (CLOSED, REFUSED, LOST) and now >= self._next_start:
            self._start(now)
        if self.state in (WAITING, RUNNING):
            try:
                self._cycle(now, targets)
            except PORT_ERRORS as exc:
                self._lose(now, f"port {self.p.port} failed: {exc}")
        return self.feedback(now)

    def close(self) -> None:
        """Close the port (torque is left as it is: the servos hold their goals)."""
        self._close_port()
        self.state, self.reason = CLOSED, "closed"

    def _close_port(self) -> None:
        try:
            if getattr(self.port, "is_open", False):
                self.port.closePort()
        except PORT_ERRORS:
            pass
        self.port.is_using = False

    def _refuse(self, now: float, reason: str) -> None:
        self.counters.start_refusals += 1
        self._close_port()
        self.state, self.reason = REFUSED, f"start refused: {reason}"
        self._next_start = now + self.p.reopen_period

    def _lose(self, now: float, reason: str) -> None:
        self.counters.port_losses += 1
        self._close_port()
        self.state, self.reason = LOST, reason
        self.torque_on = False   # unknown until the next start reads it
        self._next_start = now + self.p.reopen_period

    def _start(self, now: float) -> None:
        """Open, ping and check every servo; write Profile Velocity. Refuse with a reason."""
        try:
            self.port.is_using = False
            if not self.port.openPort() or not self.port.setBaudRate(self.p.baud):
                return self._refuse(now, f"cannot open {self.p.port} at {self.p.baud} baud")
        except PORT_ERRORS as exc:
            return self._refuse(now, f"cannot open {self.p.port}: {exc}")
        if not _lock(self.port):
            return self._refuse(now, f"{self.p.port} is open by another bus driver (flock): "
                                     f"one driver per bus")
        try:
            reason = self._check_servos()
            if reason:
                return self._refuse(now, reason)
            self._sync_write("profile_velocity",
                             [speed_to_units(self.p.servo_speed)] * self.n)
            torque = [self._read(j, "torque_enable") for j in range(self.n)]
        except PORT_ERRORS as exc:
            return self._refuse(now, f"port {self.p.port} failed: {exc}")
        self.torque_on = all(t == 1 for t in torque)
        self.state, self.reason = WAITING, ("torque off: waiting for a target near the present " \
                                           "positions")
        if self.torque_on and self._torque_wanted:
            self.state, self.reason = RUNNING, ""

    def _check_servos(self) -> str:
        c = self.sdk
        for j, (dxl_id, table) in enumerate(zip(self.ids, self.tables, strict=True)):
            number, res = self._ping(dxl_id)
            if res == c.COMM_RX_CORRUPT:
                return (f"the bus answers with CRC errors (ping of id {dxl_id}, joint {j + 1}):"
                        f" check the wiring, termination and baud rate")
            if res != c.COMM_SUCCESS:
                return (f"servo id {dxl_id} (joint {j + 1}) does not answer a ping on "
                        f"{self.p.port} at {self.p.baud} baud")
            if number != table.model_number:
                found = next((t.model for t in CONTROL_TABLES.values()
                              if t.model_number == number), f"model number {number}")
                return (f"servo id {dxl_id} (joint {j + 1}) is {found}, configured "
                        f"{table.model}")
            mode = self._read(j, "operating_mode")
            if mode is None:
                return f"servo id {dxl_id} (joint {j + 1}): operating mode unreadable"
            if mode != POSITION_MODE:
                return (f"servo id {dxl_id} (joint {j + 1}) is in operating mode {mode}, "
                        f"position control ({POSITION_MODE}) needed")
        return ""

    # -- one cycle --

    def _cycle(self, now: float, targets: Sequence[float] | None) -> None:
        self.counters.cycles += 1
        if self.state == RUNNING:
            self.reason = ""
        target = self._check_target(targets)
        if self.state == RUNNING and target is not None:
            self._write_goal(target)
        self._sync_read(now)
        if self.state == WAITING and self._torque_wanted and not np.any(self.hw_error):
            ok, why = torque_rule(self.position, self._fresh, target,
                                  self.p.torque_on_tolerance)
            if ok and target is not None:
                self._write_goal(target)
                self._sync_write("torque_enable", [1] * self.n)
                self.torque_on = True
                self.state, self.reason = RUNNING, ""
            else:
                if target is not None:
                    self.counters.refused_targets += 1
                self.reason = why

    def _check_target(self, targets: Sequence[float] | None) -> np.ndarray | None:
        if targets is None:
            return None
        q = np.asarray(targets, dtype=float)
        if q.shape != (self.n,) or not np.all(np.isfinite(q)):
            self.counters.refused_targets += 1
            self.reason = f"target refused: need {self.n} finite angles, got {targets!r}"
            return None
        ticks = [joint_to_ticks(q[j], self.offsets[j], self.signs[j]) for j in range(self.n)]
        out = [j for j, t in enumerate(ticks) if not 0 <= t <= 4095]
        if out:
            self.counters.refused_targets += 1
            self.reason = (f"target refused: joint {out[0] + 1} at {q[out[0]]:.3f} rad is "
                           f"outside its servo's range")
            return None
        return q

    def _write_goal(self, q: np.ndarray) -> None:
        ticks = [joint_to_ticks(q[j], self.offsets[j], self.signs[j]) for j in range(self.n)]
        self._sync_write("goal_position", ticks)
        self._goal = q.copy()

    def _sync_write(self, name: str, values: Sequence[int]) -> None:
        table = self.tables[0]
        addr, size = table.address(name), table.width(name)
        group = self.sdk.GroupSyncWrite(self.port, self.ph, addr, size)
        for dxl_id, v in zip(self.ids, values, strict=True):
            group.addParam(dxl_id, list(unsigned(int(v), size).to_bytes(size, "little")))
        if group.txPacket() != self.sdk.COMM_SUCCESS:
            self.counters.tx_failures += 1
        self.port.is_using = False

    def _txrx(self, dxl_id: int, instruction: int,
              params: Sequence[int] = ()) -> tuple[list[int], int, int]:
        """One unicast instruction and its status packet: (parameters, result, error byte).

        The SDK's ``txRxPacket`` with two changes: it waits for bytes in ``select`` instead of
        spinning, and its timeout is ``read_timeout_ms``."""
        c = self.sdk
        tx = [0] * (10 + len(params))
        tx[4], tx[5], tx[6], tx[7] = dxl_id, (len(params) + 3) & 0xFF, (len(params) + 3) >> 8, \
            instruction
        tx[8:8 + len(params)] = list(params)
        res = self.ph.txPacket(self.port, tx)
        if res != c.COMM_SUCCESS:
            self.counters.tx_failures += 1
            self.port.is_using = False
            return [], res, 0
        self.port.setPacketTimeoutMillis(self.p.read_timeout_ms)
        while True:
            if not self._wait_readable():
                res = c.COMM_RX_TIMEOUT
                break
            pkt, res = self.ph.rxPacket(self.port, False)
            if res != c.COMM_SUCCESS or pkt[4] == dxl_id:
                break
        self.port.is_using = False
        if res == c.COMM_RX_CORRUPT:
            self.counters.crc_errors += 1
        if res != c.COMM_SUCCESS:
            return [], res, 0
        n = (pkt[5] | pkt[6] << 8) - 4
        return list(pkt[9:9 + n]), res, pkt[8]

    def _ping(self, dxl_id: int) -> tuple[int, int]:
        """(model number, result) of a PING."""
        data, res, _ = self._txrx(dxl_id, INST_PING)
        return (data[0] | data[1] << 8 if len(data) >= 2 else 0), res

    def _read(self, j: int, name: str) -> int | None:
        """One register of joint ``j``'s servo (READ), None when it does not answer."""
        table = self.tables[j]
        addr, size = table.address(name), table.width(name)
        data, res, err = self._txrx(self.ids[j], INST_READ,
                                    [addr & 0xFF, addr >> 8, size & 0xFF, size >> 8])
        if res != self.sdk.COMM_SUCCESS or len(data) != size:
            return None
        self._status_error(j, err)
        return int.from_bytes(bytes(data), "little")

    def _sync_read(self, now: float) -> None:
        """SYNC_READ of 126..135 from every servo; each status packet is matched by its id, so
        a silent or corrupt one costs only its own joint."""
        c = self.sdk
        group = c.GroupSyncRead(self.port, self.ph, FEEDBACK_ADDRESS, FEEDBACK_LENGTH)
        for dxl_id in self.ids:
            group.addParam(dxl_id)
        if group.txPacket() != c.COMM_SUCCESS:
            self.counters.tx_failures += 1
            self.port.is_using = False
            return
        self.port.setPacketTimeoutMillis(self.p.read_timeout_ms)
        joint_of = {dxl_id: j for j, dxl_id in enumerate(self.ids)}
        pending = set(self.ids)
        alerts = []
        reader = StatusReader()
        while pending:
            got = reader.next()
            if got is None:
                data = None if self.port.isPacketTimeout() else self._read_waiting()
                if data is None:
                    if reader.partial:
                        reader.crc_errors += 1   # a partial packet at the timeout
                    break
                reader.feed(data)
                continue
            dxl_id, err, data = got
            j = joint_of.get(dxl_id)
            if j is None or dxl_id not in pending or len(data) < FEEDBACK_LENGTH:
                continue
            pending.discard(dxl_id)
            q, v, i = decode_feedback(data[:FEEDBACK_LENGTH], self.tables[j],
                                      self.offsets[j], self.signs[j])
            self.position[j], self.velocity[j], self.current[j] = q, v, i
            self._read_t[j] = now
            self._fresh[j] = True
            self.misses[j] = 0
            if err & ALERT_BIT:
                alerts.append(j)
            elif self.hw_error[j]:
                self.hw_error[j] = 0   # cleared (after a reboot)
            self._status_error(j, err)
        self.counters.crc_errors += reader.crc_errors
        self.port.is_using = False
        for dxl_id in pending:
            self.counters.missed_replies += 1
            self.misses[joint_of[dxl_id]] += 1
        for j in alerts:
            if not self.hw_error[j]:
                bits = self._read(j, "hardware_error_status")
                if bits:
                    self.counters.fault_onsets += 1
                    self.hw_error[j] = bits

    def _read_waiting(self) -> bytes | None:
        """What the port has, waiting up to ``read_timeout_ms`` for the first byte (blocked in
        ``select``, not spinning as the SDK's read loop does); None when nothing came.

        On a serial device: one ``select`` and one ``read`` of the descriptor per burst (the
        SDK's ``readPort`` asks the count first and pyserial selects again: four system calls).
        A port without a descriptor (the in-process port) is read through ``readPort``.
        """
        ser = getattr(self.port, "ser", None)
        fileno = getattr(ser, "fileno", None)
        if fileno is None:
            return bytes(self.port.readPort(READ_CHUNK))
        fd = fileno()
        ready, _, _ = select.select([fd], [], [], self.p.read_timeout_ms / 1000.0)
        if not ready:
            return None
        try:
            data = os.read(fd, READ_CHUNK)
        except BlockingIOError:
            return b""
        if not data:   # what pyserial raises too: readable, yet nothing (unplugged)
            raise OSError(errno.EIO, "the port reports data but returns none (unplugged?)")
        return data

    def _wait_readable(self) -> bool:
        """Block (not spin, as the SDK's read loop does) until the port has bytes or
        ``read_timeout_ms`` passed; True when it has, or when the port has no descriptor."""
        ser = getattr(self.port, "ser", None)
        if ser is None or not hasattr(ser, "fileno") or self.port.getBytesAvailable() > 0:
            return True
        ready, _, _ = select.select([ser.fileno()], [], [], self.p.read_timeout_ms / 1000.0)
        return bool(ready)

    def _status_error(self, j: int, err: int) -> None:
        if err & ~ALERT_BIT:
            self.counters.status_errors += 1

    # -- requests --

    def request_torque(self, on: bool, armed: bool) -> Reply:
        """Torque on (the torque rule applies again) or off (refused while armed)."""
        if not on and armed:
            return self._refused("torque off refused while armed")
        if self.state not in (WAITING, RUNNING):
            return self._refused(f"bus not running ({self.state}: {self.reason})")
        self._torque_wanted = on
        if not on:
            try:
                self._sync_write("torque_enable", [0] * self.n)
            except PORT_ERRORS as exc:
                return self._refused(f"port failed: {exc}")
            self.torque_on = False
            self.state, self.reason = WAITING, "torque off by request"
        elif not self.torque_on:
            self.state = WAITING
        return Reply(True)

    def request_reboot(self, joint: int, armed: bool) -> Reply:
        """REBOOT joint ``joint``'s servo (1-based), clearing its hardware error; refused while
        armed. The torque rule applies again afterwards."""
        if armed:
            return self._refused(f"reboot of joint {joint} refused while armed")
        j = self._joint(joint)
        if j is None:
            return self._refused(f"no joint {joint}")
        try:
            _, res, _ = self._txrx(self.ids[j], INST_REBOOT)
        except PORT_ERRORS as exc:
            return self._refused(f"port failed: {exc}")
        if res != self.sdk.COMM_SUCCESS:
            return self._refused(f"reboot of id {self.ids[j]}: {self.ph.getTxRxResult(res)}")
        self.hw_error[j] = 0
        self.torque_on = False
        self.state, self.reason = WAITING, f"joint {joint} rebooted: torque off"
        return Reply(True)

    def request_eeprom_write(self, joint: int, name: str, value: int, armed: bool) -> Reply:
        """Write EEPROM field ``name`` (e.g. ``id``, ``baud_rate``, ``operating_mode``,
        ``return_delay_time``) of joint ``joint``'s servo (1-based). Refused while armed and
        while its torque is on; a new id must be free."""
        if armed:
            return self._refused(f"EEPROM write ({name}) refused while armed")
        j = self._joint(joint)
        if j is None:
            return self._refused(f"no joint {joint}")
        table = self.tables[j]
        if name not in table.fields or table.address(name) >= EEPROM_END \
                or not table.fields[name][2]:
            return self._refused(f"{name} is not a writable EEPROM field of {table.model}")
        if name == "id" and (value in self.ids or not 0 <= value <= 252):
            return self._refused(f"id {value} is taken or invalid")
        try:
            if self._read(j, "torque_enable") != 0:
                return self._refused(f"EEPROM write ({name}) refused: joint {joint} torque on")
            addr = table.address(name)
            _, res, err = self._txrx(self.ids[j], INST_WRITE, [addr & 0xFF, addr >> 8,
                                     *value.to_bytes(table.width(name), "little")])
        except PORT_ERRORS as exc:
            return self._refused(f"port failed: {exc}")
        if res != self.sdk.COMM_SUCCESS:
            return self._refused(f"EEPROM write ({name}) failed: {self.ph.getTxRxResult(res)}")
        if err & ~ALERT_BIT:
            return self._refused(f"EEPROM write ({name}) failed: "
                                 f"{STATUS_ERRORS.get(err & ~ALERT_BIT, err & ~ALERT_BIT)}")
        if name == "id":
            self.ids[j] = value
        return Reply(True)

    def _joint(self, joint: int) -> int | None:
        return joint - 1 if 1 <= joint <= self.n else None

    def _refused(self, reason: str) -> Reply:
        self.counters.refused_requests += 1
        return Reply(False, reason)

    # -- feedback --

    def feedback(self, now: float) -> DynamixelFeedback:
        """The bus state at ``now`` (see :class:`DynamixelFeedback`)."""
        age = np.array([sample_age(now, t) for t in self._read_t])
        fault = self.hw_error != 0
        reasons = tuple(decode_hardware_error(b) if b else "" for b in self.hw_error.tolist())
        answering = self.misses < self.p.dead_after
        reason = self.reason
        if self.state in (WAITING, RUNNING):
            problems = [f"joint {j + 1} (id {self.ids[j]}) fault: {reasons[j]}"
                        for j in np.flatnonzero(fault)]
            problems += [f"joint {j + 1} (id {self.ids[j]}) not answering for "
                         f"{self.misses[j]} cycles" for j in np.flatnonzero(~answering)]
            reason = "; ".join(([reason] if reason else []) + problems)
        return DynamixelFeedback(
            time=now, state=self.state, reason=reason, torque_on=self.torque_on,
            position=self.position.copy(), velocity=self.velocity.copy(),
            current=self.current.copy(), fresh=self._fresh.copy(), age=age, fault=fault,
            fault_reason=reasons, answering=answering, counters=replace(self.counters))

    def scan(self, ids: Sequence[int]) -> dict[int, int]:
        """Ping ``ids`` on the open port: id -> model number of those that answer."""
        found = {}
        for dxl_id in ids:
            number, res = self._ping(dxl_id)
            if res == self.sdk.COMM_SUCCESS:
                found[dxl_id] = number
        return found

