"""Emulator of a Dynamixel Protocol 2.0 bus of X-series servos, at the wire level (no rclpy).

Packets: header ``FF FF FD 00``, id, length (LE, instruction/error + parameters + CRC), the
instruction (status: ``0x55`` and the error byte), parameters, CRC-16 (polynomial 0x8005,
MSB-first table, initial 0) over everything before it, after byte stuffing (``FF FF FD`` in
the body is sent as ``FF FF FD FD``). Instructions: PING (unicast and broadcast), READ, WRITE,
SYNC_READ, SYNC_WRITE, BULK_READ, REBOOT; anything else gets an instruction error.

Each :class:`EmulatedServo` holds its model's control table memory (the tables of
:mod:`halo_ros.hardware.dynamixel`: one source): EEPROM writable only with torque off, read-only
fields refused (access error), Goal Position outside the position limits refused (data
limit), a status packet after every unicast instruction (Status Return Level 2), after its
Return Delay Time (2 µs units), and the alert bit (0x80) in every status while Hardware Error
Status (70) is non-zero; such an error switches the torque off (Shutdown), REBOOT clears it.
Sync / bulk reads are answered in the order asked, one servo after the other.

Motion is pluggable (:class:`ServoPlant`): :class:`JointServoPlant` puts the simulator's world
(its servo model and joints) behind the bus (:func:`joint_bus`); :class:`ProfileServoPlant`
moves each torqued servo toward Goal Position at Profile Velocity (0: the model's no-load
speed). Fault hooks on a servo: ``silent`` (stops answering),
``corrupt_replies`` (that many status packets sent with a wrong CRC; -1: all),
``set_hardware_error(bits)`` (e.g. overload, bit 5) and ``stuck`` (does not move, stall
current).

Time: :meth:`EmulatedBus.handle` and ``advance`` take ``now`` (s). Two ways in:

- :class:`DynamixelPtyServer`: a thread serving a pseudo-terminal; the real SDK's
  ``PortHandler(server.path)`` talks to it. With ``pace`` the replies leave when they would
  on a wire at the bus's baud rate (instruction + return delays + status bytes, 10 bits per
  byte; half duplex: an instruction read while the line still carries earlier bytes follows
  them), optionally in chunks at a USB adapter's latency timer. Its clock and sleep are injected
  (default ``time.monotonic`` / ``time.sleep``).
- :class:`InProcessPort`: a ``PortHandler``-compatible object for the SDK's packet handler,
  deterministic: its time is virtual (advanced by the bytes on the wire and by polls of an
  empty line), so packet timeouts run on it, never on the wall clock (lock-step runs).

As a process: ``python -m halo_ros.sim.dynamixel_bus [--pty /tmp/halo_dxl] [--ids 1..8]``.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import select
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, Self

from halo_ros.core.config import ConfigError
from halo_ros.core.signals import StopFlag
from halo_ros.hardware.dynamixel import (
    ALERT_BIT,
    BAUD_RATES,
    CONTROL_TABLES,
    EEPROM_END,
    ERR_ACCESS,
    ERR_CRC,
    ERR_DATA_LENGTH,
    ERR_DATA_LIMIT,
    ERR_DATA_RANGE,
    ERR_INSTRUCTION,
    ERR_RESULT_FAIL,
    INST_PING,
    INST_READ,
    INST_REBOOT,
    INST_WRITE,
    POSITION_CENTRE,
    POSITION_MODE,
    POSITION_UNIT,
    VELOCITY_UNIT,
    ControlTable,
    DynamixelParams,
    crc16,
    set_thread_realtime,
    stuff,
    unsigned,
    unstuff,
)
from halo_ros.hardware.transport import configure_raw

HEADER = b"\xff\xff\xfd\x00"
_U32, _S32, _U16 = struct.Struct("<I"), struct.Struct("<i"), struct.Struct("<H")
BROADCAST_ID = 0xFE
MAX_LENGTH = 1024
INST_SYNC_READ, INST_SYNC_WRITE, INST_BULK_READ, INST_STATUS = 0x82, 0x83, 0x92, 0x55
FACTORY_RETURN_DELAY = 250   # 500 µs
SHUTDOWN_DEFAULT = 0x34      # overload | electrical shock | overheating


def encode(dxl_id: int, instruction: int, params: bytes = b"") -> bytes:
    """A complete packet: header, id, length, stuffed instruction + params, CRC (LE)."""
    body = stuff(bytes([instruction]) + bytes(params))
    pkt = HEADER + bytes([dxl_id]) + (len(body) + 2).to_bytes(2, "little") + body
    return pkt + crc16(pkt).to_bytes(2, "little")


def status(dxl_id: int, error: int, params: bytes = b"") -> bytes:
    """A status packet of servo ``dxl_id`` with ``error`` (alert bit | error number)."""
    return encode(dxl_id, INST_STATUS, bytes([error]) + bytes(params))


@dataclass(frozen=True)
class Packet:
    """A decoded packet: ``instruction`` (0x55 for status), ``params`` unstuffed (a status's
    first parameter is its error byte), ``crc_ok``, and the ``raw`` bytes as received."""

    id: int
    instruction: int
    params: bytes
    crc_ok: bool
    raw: bytes


class PacketReader:
    """Incremental decoder of a Protocol 2.0 byte stream (either direction)."""

    def __init__(self) -> None:
        self.buf = bytearray()
        self.crc_errors = 0
        self.skipped = 0   # bytes dropped while looking for a header

    def feed(self, data: bytes) -> list[Packet]:
        self.buf += data
        out: list[Packet] = []
        while True:
            i = self.buf.find(HEADER[:3])
            if i < 0:
                keep = 2 if self.buf.endswith(b"\xff\xff") else 1 if self.buf.endswith(b"\xff") \
                    else 0
                self.skipped += len(self.buf) - keep
                del self.buf[:len(self.buf) - keep]
                return out
            self.skipped += i
            del self.buf[:i]
            if len(self.buf) < 7:
                return out
            length = self.buf[5] | self.buf[6] << 8
            if self.buf[3] != 0 or not 3 <= length <= MAX_LENGTH:
                self.skipped += 1
                del self.buf[:1]
                continue
            total = 7 + length
            if len(self.buf) < total:
                return out
            raw = bytes(self.buf[:total])
            del self.buf[:total]
            ok = crc16(raw[:-2]) == int.from_bytes(raw[-2:], "little")
            if not ok:
                self.crc_errors += 1
            body = unstuff(raw[7:-2])
            out.append(Packet(raw[4], body[0] if body else -1, body[1:], ok, raw))


def wire_time(n_bytes: int, baud: int) -> float:
    """Seconds ``n_bytes`` take on the wire (8N1: 10 bits a byte)."""
    return n_bytes * 10.0 / baud


# --- servos -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class ServoCommand:
    """What a servo's controller asks of the plant: goal (rad, servo frame: 0 at tick 2048),
    speed (rad/s, > 0), torque on."""

    goal: float
    speed: float
    torque: bool


@dataclass(frozen=True)
class ServoMeasurement:
    """What the plant reports: position (rad, servo frame), velocity (rad/s), current (A)."""

    position: float
    velocity: float
    current: float


class ServoPlant(Protocol):
    """The physics behind the servos, by bus slot (stable when an id changes)."""

    def advance(self, commands: Mapping[int, ServoCommand],
                now: float) -> Mapping[int, ServoMeasurement]: ...


class ProfileServoPlant:
    """Each torqued servo moves toward its goal at its speed; current 0.1 A + 0.5 A at full
    speed; torque off: it stays where it is."""

    def __init__(self, positions: Mapping[int, float], now: float = 0.0) -> None:
        self.pos = dict(positions)
        self.t = now

    def advance(self, commands: Mapping[int, ServoCommand],
                now: float) -> Mapping[int, ServoMeasurement]:
        dt = max(0.0, now - self.t)
        self.t = max(self.t, now)
        out = {}
        for slot, cmd in commands.items():
            p = self.pos.get(slot, 0.0)
            v = 0.0
            if cmd.torque and dt > 0.0:
                step = max(-cmd.speed * dt, min(cmd.speed * dt, cmd.goal - p))
                p += step
                v = step / dt
            self.pos[slot] = p
            current = (0.1 + 0.5 * abs(v) / cmd.speed) if cmd.torque else 0.0
            out[slot] = ServoMeasurement(p, v, current)
        return out


class JointServoPlant:
    """The simulator's servo plant behind the bus: bus slot k is joint k of a
    :class:`~halo_ros.sim.emulator.BoardModel` (the simulated world), whose own servo model
    moves the joints. A torqued servo's goal (servo frame) becomes the joint target
    ``offset + sign · goal`` (rad); a servo without torque keeps its joint's last target.
    Positions and velocities are read back into the servo frame. ``clock``: the bus's time
    (s): the joints are sampled (and targets applied) at it, the model advanced to it first when
    it is ahead (the model's own time: sampled where the model is, as in a lock-step run)."""

    def __init__(self, model: Any, offsets: Sequence[float], signs: Sequence[int],
                 clock: Callable[[], float]) -> None:
        self.model, self.clock = model, clock
        self.offsets, self.signs = list(offsets), list(signs)
        t = clock()
        self._q = [float(v) for v in model.joint_angles(t)]
        self._t = t
        self._qd = [0.0] * len(self._q)
        self._target = list(self._q)
        self.targets_applied = 0

    def servo_positions(self) -> list[float]:
        """Present positions (rad, servo frame) of the joints now: the servos' start."""
        return [s * (q - o) for q, o, s in zip(self._q, self.offsets, self.signs, strict=True)]

    def advance(self, commands: Mapping[int, ServoCommand],
                now: float) -> Mapping[int, ServoMeasurement]:
        t = self.clock()
        target = list(self._target)
        for k, cmd in commands.items():
            if cmd.torque:
                target[k] = self.offsets[k] + self.signs[k] * cmd.goal
        if target != self._target:
            self._target = target
            self.model.apply_joint_targets(target, t)
            self.targets_applied += 1
        q = [float(v) for v in self.model.joint_angles(t)]
        dt = t - self._t
        if dt > 0:  # the rates over the model's time since the last sample (kept within it)
            self._qd = [(a - b) / dt for a, b in zip(q, self._q, strict=True)]
            self._q, self._t = q, t
        qd = self._qd
        out = {}
        for k, cmd in commands.items():
            s = self.signs[k]
            current = 0.1 + 0.5 * min(1.0, abs(qd[k]) / cmd.speed) if cmd.torque else 0.0
            out[k] = ServoMeasurement(s * (q[k] - self.offsets[k]), s * qd[k], current)
        return out


def joint_bus(model: Any, ids: Sequence[int], models: Sequence[str], offsets: Sequence[float],
              signs: Sequence[int], clock: Callable[[], float], baud: int = 1_000_000,
              return_delay: int = 0) -> EmulatedBus:
    """A bus of one servo per joint (``ids``/``models``/``offsets``/``signs`` in joint order, as
    :class:`~halo_ros.hardware.dynamixel.DynamixelParams`) driven by ``model``'s joints
    (:class:`JointServoPlant`), the servos starting where the joints are."""
    plant = JointServoPlant(model, offsets, signs, clock)
    servos = [EmulatedServo(i, m, p, baud, return_delay)
              for i, m, p in zip(ids, models, plant.servo_positions(), strict=True)]
    return EmulatedBus(servos, plant, now=clock(), baud=baud)


def simulator_servo_bus(p: Any, config: Any, model: Any,
                        clock: Callable[[], float] | None = None) -> DynamixelPtyServer | None:
    """The simulator's Dynamixel bus when ``p.servo_bus`` (a
    :class:`~halo_ros.sim.world.SimulatorParams`) is ``dynamixel``, else None: the config's
    ``dynamixel`` section's servos (ids, models, offsets, signs, baud; return delay 0) behind
    ``model``'s joints on ``clock`` (s; default the model's own time; the simulator passes its
    boards' clock, so a servo reports its joint at the time it is read, as the boards do, even
    while the physics lags), served on a new pty linked at
    ``p.dynamixel_pty`` (not started). Replies leave at once (no wire-time pacing): the server
    thread shares its process's interpreter with the physics, and each paced reply would wait
    for it again. ConfigError on a bad section or when no pty opens."""
    if p.servo_bus != "dynamixel":
        return None
    dp = DynamixelParams.from_values(config.robot, config.node_params("dynamixel"))
    clock = clock or model.clock
    bus = joint_bus(model, dp.ids, dp.models, dp.offsets, dp.signs, clock, baud=dp.baud)
    try:
        return DynamixelPtyServer(bus, symlink=p.dynamixel_pty, pace=False, clock=clock)
    except OSError as exc:
        raise ConfigError(f"simulator: cannot open the Dynamixel bus pty "
                          f"{p.dynamixel_pty}: {exc}") from exc


class EmulatedServo:
    """One servo: control table memory, fault hooks. ``position``: rad, servo frame."""

    def __init__(self, dxl_id: int, model: str = "XM430-W350", position: float = 0.0,
                 baud: int = 1_000_000, return_delay: int = FACTORY_RETURN_DELAY,
                 firmware: int = 48) -> None:
        self.table: ControlTable = CONTROL_TABLES[model]
        self._fields = self.table.fields
        a = self.table.address
        self._id_addr = a("id")
        self._torque_addr = a("torque_enable")
        # the registers every bus cycle touches
        self._goal = a("goal_position")
        self._profile = a("profile_velocity")
        self._present = (a("present_position"), a("present_velocity"), a("moving"))
        self._current = a("present_current" if self.table.current_unit is not None
                          else "present_load")
        self.mem = bytearray(self.table.size)
        self.silent = False
        self.corrupt_replies = 0
        self.stuck = False
        self.reboots = 0
        self._writable = self._access_map()
        baud_reg = next(k for k, v in BAUD_RATES.items() if v == baud)
        self._set("model_number", self.table.model_number)
        self._set("firmware_version", firmware)
        self._set("id", dxl_id)
        self._set("baud_rate", baud_reg)
        self._set("return_delay_time", return_delay)
        self._set("operating_mode", POSITION_MODE)
        self._set("velocity_limit", int(self.table.max_speed / VELOCITY_UNIT))
        self._set("max_position_limit", 4095)
        self._set("min_position_limit", 0)
        self._set("shutdown", SHUTDOWN_DEFAULT)
        self._ram_defaults(position)
        self.measure(ServoMeasurement(position, 0.0, 0.0))

    def _access_map(self) -> list[bool | None]:
        """Per address: True writable, False read-only, None reserved."""
        acc: list[bool | None] = [None] * self.table.size
        for addr, size, writable in self.table.fields.values():
            for a in range(addr, addr + size):
                acc[a] = writable
        return acc

    def _ram_defaults(self, position: float) -> None:
        self.mem[EEPROM_END:] = bytes(self.table.size - EEPROM_END)
        self._set("status_return_level", 2)
        self._set("present_input_voltage", 120)   # 12.0 V
        self._set("present_temperature", 30)
        self._set("goal_position", round(POSITION_CENTRE + position / POSITION_UNIT))

    def get(self, name: str) -> int:
        """Register ``name``, signed."""
        addr, size, _ = self._fields[name]
        return int.from_bytes(self.mem[addr:addr + size], "little", signed=True)

    def _set(self, name: str, value: int) -> None:
        addr, size, _ = self._fields[name]
        self.mem[addr:addr + size] = unsigned(int(value), size).to_bytes(size, "little")

    @property
    def id(self) -> int:
        return self.mem[self._id_addr]

    @property
    def torque(self) -> bool:
        return self.mem[self._torque_addr] == 1

    @property
    def return_delay(self) -> float:
        """Return Delay Time, s."""
        return (self.mem[self.table.address("return_delay_time")]) * 2e-6

    @property
    def position(self) -> float:
        """Present Position, rad (servo frame)."""
        return (self.get("present_position") - POSITION_CENTRE) * POSITION_UNIT

    def command(self) -> ServoCommand:
        mem = self.mem
        speed = _S32.unpack_from(mem, self._profile)[0] * VELOCITY_UNIT
        speed = min(speed, self.table.max_speed) if speed > 0 else self.table.max_speed
        goal = (_S32.unpack_from(mem, self._goal)[0] - POSITION_CENTRE) * POSITION_UNIT
        return ServoCommand(goal, speed, mem[self._torque_addr] == 1)

    def measure(self, m: ServoMeasurement) -> None:
        """Write a plant measurement into the Present registers."""
        mem = self.mem
        pos, vel, moving = self._present
        _U32.pack_into(mem, pos, unsigned(round(POSITION_CENTRE + m.position / POSITION_UNIT), 4))
        _U32.pack_into(mem, vel, unsigned(round(m.velocity / VELOCITY_UNIT), 4))
        unit = self.table.current_unit
        value = round(m.current / unit) if unit is not None else \
            round(1000.0 * min(1.0, m.current))
        _U16.pack_into(mem, self._current, unsigned(value, 2))
        mem[moving] = int(abs(m.velocity) > 0.0)

    def set_hardware_error(self, bits: int) -> None:
        """Hardware Error Status := ``bits``; a Shutdown bit switches the torque off."""
        self._set("hardware_error_status", bits)
        if bits & self.get("shutdown"):
            self._set("torque_enable", 0)

    @property
    def hardware_error(self) -> int:
        return self.get("hardware_error_status")

    def error_byte(self, number: int = 0) -> int:
        return (ALERT_BIT if self.hardware_error else 0) | number

    def read(self, addr: int, n: int) -> tuple[int, bytes]:
        """(error number, data) of a READ."""
        if n < 1 or addr < 0 or addr + n > self.table.size:
            return ERR_ACCESS, b""
        return 0, bytes(self.mem[addr:addr + n])

    def write(self, addr: int, data: bytes) -> int:
        """Error number of a WRITE (0: applied)."""
        end = addr + len(data)
        if not data or addr < 0 or end > self.table.size:
            return ERR_ACCESS
        writable = self._writable
        if any(writable[a] is False for a in range(addr, end)):
            return ERR_ACCESS
        if addr < EEPROM_END and self.torque:
            return ERR_ACCESS
        ga = self._goal
        if addr <= ga and end >= ga + 4:
            goal = _S32.unpack_from(data, ga - addr)[0]
            if not self.get("min_position_limit") <= goal <= self.get("max_position_limit"):
                return ERR_DATA_LIMIT
        ta = self._torque_addr
        if addr <= ta < end:
            value = data[ta - addr]
            if value not in (0, 1):
                return ERR_DATA_RANGE
            if value == 1 and self.hardware_error:
                return ERR_RESULT_FAIL
        ia = self._id_addr
        if addr <= ia < end and data[ia - addr] > 252:
            return ERR_DATA_RANGE
        self.mem[addr:end] = data
        return 0

    def reboot(self) -> None:
        """RAM to its defaults (torque off, hardware error cleared); position kept."""
        self.reboots += 1
        keep = bytes(self.mem[124:136])   # Present PWM .. Present Position
        self._ram_defaults(self.position)
        self.mem[124:136] = keep


class EmulatedBus:
    """Servos on one bus behind a :class:`ServoPlant` (default :class:`ProfileServoPlant`)."""

    def __init__(self, servos: Iterable[EmulatedServo], plant: ServoPlant | None = None,
                 now: float = 0.0, baud: int = 1_000_000) -> None:
        self.servos = list(servos)
        self.baud = baud
        self.plant = plant if plant is not None else ProfileServoPlant(
            {k: s.position for k, s in enumerate(self.servos)}, now)
        self.lock = threading.RLock()
        self.reader = PacketReader()
        self.instructions = 0
        self.t = now

    @classmethod
    def of(cls, ids: Sequence[int], model: str = "XM430-W350",
           positions: Sequence[float] | None = None, return_delay: int = 0,
           baud: int = 1_000_000, now: float = 0.0) -> EmulatedBus:
        """Servos ``ids`` of one model at ``positions`` (rad, servo frame; default 0)."""
        pos = positions if positions is not None else [0.0] * len(ids)
        return cls([EmulatedServo(i, model, p, baud, return_delay)
                    for i, p in zip(ids, pos, strict=True)], now=now, baud=baud)

    def servo(self, dxl_id: int) -> EmulatedServo:
        """The servo with that id (KeyError if none)."""
        for s in self.servos:
            if s.id == dxl_id:
                return s
        raise KeyError(dxl_id)

    def _find(self, dxl_id: int) -> EmulatedServo | None:
        for s in self.servos:
            if s.id == dxl_id:
                return s
        return None

    def advance(self, now: float) -> None:
        """Move the servos to ``now`` (s)."""
        with self.lock:
            if now <= self.t:
                return
            self.t = now
            cmds = {}
            for k, s in enumerate(self.servos):
                c = s.command()
                cmds[k] = ServoCommand(c.goal, c.speed, c.torque and not s.stuck)
            meas = self.plant.advance(cmds, now)
            for k, s in enumerate(self.servos):
                m = meas[k]
                if s.stuck and s.torque:
                    m = ServoMeasurement(m.position, 0.0, 1.0)
                s.measure(m)

    def process(self, data: bytes, now: float) -> list[tuple[float, bytes]]:
        """Feed instruction bytes received at ``now``; the status packets to send, each with
        its time after the end of the instruction (s; return delays and wire time)."""
        with self.lock:
            out: list[tuple[float, bytes]] = []
            for pkt in self.reader.feed(data):
                out += self.handle(pkt, now)
            return out

    def handle(self, pkt: Packet, now: float) -> list[tuple[float, bytes]]:
        """The replies to one instruction packet (see :meth:`process`)."""
        with self.lock:
            self.advance(now)
            self.instructions += 1
            replies = self._replies(pkt)
            out, t = [], 0.0
            for s, data in replies:
                if s.silent:
                    continue
                if s.corrupt_replies:
                    data = data[:-1] + bytes([data[-1] ^ 0x5A])
                    if s.corrupt_replies > 0:
                        s.corrupt_replies -= 1
                t += s.return_delay + wire_time(len(data), self.baud)
                out.append((t, data))
            return out

    def _replies(self, pkt: Packet) -> list[tuple[EmulatedServo, bytes]]:
        p, inst = pkt.params, pkt.instruction
        one = self._find(pkt.id)
        if not pkt.crc_ok:
            return [(one, status(one.id, one.error_byte(ERR_CRC)))] if one else []
        if inst == INST_PING:
            targets = sorted(self.servos, key=lambda s: s.id) if pkt.id == BROADCAST_ID \
                else [one] if one else []
            return [(s, status(s.id, s.error_byte(), s.table.model_number.to_bytes(2, "little")
                               + bytes([s.get("firmware_version")]))) for s in targets]
        if inst == INST_SYNC_WRITE:
            self._sync_write(p)
            return []
        if inst in (INST_SYNC_READ, INST_BULK_READ):
            return self._group_read(inst, p)
        if one is None:
            return []
        level = one.get("status_return_level")
        if inst == INST_READ:
            if len(p) != 4:
                return [(one, status(pkt.id, one.error_byte(ERR_DATA_LENGTH)))]
            err, data = one.read(int.from_bytes(p[0:2], "little"),
                                 int.from_bytes(p[2:4], "little"))
            return [(one, status(pkt.id, one.error_byte(err), data))] if level >= 1 else []
        if inst == INST_WRITE:
            err = one.write(int.from_bytes(p[0:2], "little"), p[2:]) if len(p) > 2 \
                else ERR_DATA_LENGTH
            return [(one, status(pkt.id, one.error_byte(err)))] if level >= 2 else []
        if inst == INST_REBOOT:
            reply = status(pkt.id, one.error_byte())
            one.reboot()
            return [(one, reply)] if level >= 2 else []
        return [(one, status(pkt.id, one.error_byte(ERR_INSTRUCTION)))]

    def _sync_write(self, p: bytes) -> None:
        if len(p) < 4:
            return
        addr, n = int.from_bytes(p[0:2], "little"), int.from_bytes(p[2:4], "little")
        for i in range(4, len(p) - n, n + 1):
            s = self._find(p[i])
            if s is not None:
                s.write(addr, p[i + 1:i + 1 + n])

    def _group_read(self, inst: int, p: bytes) -> list[tuple[EmulatedServo, bytes]]:
        asks: list[tuple[int, int, int]] = []
        if inst == INST_SYNC_READ and len(p) >= 4:
            addr, n = int.from_bytes(p[0:2], "little"), int.from_bytes(p[2:4], "little")
            asks = [(i, addr, n) for i in p[4:]]
        elif inst == INST_BULK_READ:
            asks = [(p[i], int.from_bytes(p[i + 1:i + 3], "little"),
                     int.from_bytes(p[i + 3:i + 5], "little")) for i in range(0, len(p) - 4, 5)]
        out = []
        for dxl_id, addr, n in asks:
            s = self._find(dxl_id)
            if s is None:
                continue
            err, data = s.read(addr, n)
            out.append((s, status(s.id, s.error_byte(err), data)))
        return out


# --- the two ways in --------------------------------------------------------------------------

class DynamixelPtyServer:
    """A thread serving ``bus`` on a new pseudo-terminal: open :attr:`path` with the SDK's
    ``PortHandler``. ``symlink``: a link to the slave at that path. ``pace``: replies leave at
    their wire time; ``latency_timer`` (s) > 0 delivers them in chunks at that period, as a USB
    adapter does (an FTDI set to 1 ms); 0: each reply at its own time."""

    def __init__(self, bus: EmulatedBus, symlink: str | None = None, pace: bool = True,
                 latency_timer: float = 0.0, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.bus, self.pace, self.clock, self.sleep = bus, pace, clock, sleep
        self.latency_timer = latency_timer
        self.master, self.slave = os.openpty()
        configure_raw(self.master)
        configure_raw(self.slave)
        os.set_blocking(self.master, False)
        self.slave_path = os.ttyname(self.slave)
        self.symlink = symlink
        if symlink:
            link = Path(symlink)
            with contextlib.suppress(FileNotFoundError):
                link.unlink()
            link.symlink_to(self.slave_path)
        self.rx_bytes = 0
        self.tx_bytes = 0
        self._line_free = -math.inf  # clock s: the end of the last bytes on the wire
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._open = True

    @property
    def path(self) -> str:
        return self.symlink or self.slave_path

    def start(self) -> Self:
        self._thread = threading.Thread(target=self._loop, name="dynamixel-bus", daemon=True)
        self._thread.start()
        return self

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.master], [], [], 0.05)
            except (OSError, ValueError):
                return
            if not ready:
                continue  # the servos move when an instruction arrives (handle advances them)
            now = self.clock()
            try:
                data = os.read(self.master, 4096)
            except BlockingIOError:
                continue
            except OSError:
                return
            self.rx_bytes += len(data)
            replies = self.bus.process(data, now)
            if not self.pace:  # at once, in one write
                if replies and not self._send([r for _, r in replies], now):
                    return
                continue
            for due, chunk in self.schedule(len(data), replies, now):
                if not self._send(chunk, due):
                    return

    def schedule(self, n_in: int, replies: list[tuple[float, bytes]],
                 now: float) -> list[tuple[float, list[bytes]]]:
        """When the replies to ``n_in`` instruction bytes read at ``now`` (clock s) leave:
        (due s, replies) in order. The line is half duplex: the instruction follows the bytes
        still on it, each reply its delay (:meth:`EmulatedBus.handle`) after the instruction's
        end; ``latency_timer`` groups them at its period."""
        t_end = max(now, self._line_free) + wire_time(n_in, self.bus.baud)
        self._line_free = t_end + (replies[-1][0] if replies else 0.0)
        out: list[tuple[float, list[bytes]]] = []
        for delay, reply in replies:
            due = t_end + delay
            if self.latency_timer > 0.0:
                due = t_end + self.latency_timer * math.ceil(delay / self.latency_timer)
            if out and due <= out[-1][0]:
                out[-1][1].append(reply)
            else:
                out.append((due, [reply]))
        return out

    def _send(self, replies: list[bytes], due: float) -> bool:
        """Write ``replies`` at ``due`` (clock s) when pacing; False when the pty is gone."""
        if self.pace:
            wait = due - self.clock()
            if wait > 0:
                self.sleep(wait)
        data = b"".join(replies)
        replies.clear()
        try:
            os.write(self.master, data)
        except OSError:
            return False
        self.tx_bytes += len(data)
        return True

    def unplug(self) -> None:
        """Close the pty (an unplugged adapter): the port's next I/O fails."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._open:
            self._open = False
            for fd in (self.master, self.slave):
                with contextlib.suppress(OSError):
                    os.close(fd)
        if self.symlink:
            with contextlib.suppress(OSError):
                if os.readlink(self.symlink) == self.slave_path:
                    os.unlink(self.symlink)

    stop = unplug

    def __enter__(self) -> Self:
        return self.start() if self._thread is None else self

    def __exit__(self, *exc: object) -> None:
        self.unplug()


class InProcessPort:
    """A ``dynamixel_sdk.PortHandler`` stand-in wired to ``bus``, on virtual time.

    ``time`` (s) advances by the wire time of what is written, to the arrival of a reply when
    a read finds nothing yet, and by ``poll_step`` s on a read of an idle line; the SDK's
    packet timeouts (``setPacketTimeout``: ms, latency ``latency_ms`` as the SDK's 16 ms
    default) run on it. :meth:`set_time` moves it forward to a caller's time (lock-step).
    """

    def __init__(self, bus: EmulatedBus, port_name: str = "inprocess", now: float = 0.0,
                 poll_step: float = 1e-4, latency_ms: float = 16.0) -> None:
        self.bus = bus
        self.port_name = port_name
        self.time = now
        self.poll_step = poll_step
        self.latency_ms = latency_ms
        self.is_open = False
        self.is_using = False
        self.baudrate = bus.baud
        self.tx_time_per_byte = 10000.0 / self.baudrate
        self.packet_start_time = 0.0
        self.packet_timeout = 0.0
        self.plugged = True
        self._rx: deque[tuple[float, bytes]] = deque()
        self._buf = bytearray()

    def set_time(self, now: float) -> None:
        self.time = max(self.time, now)

    def unplug(self) -> None:
        """The adapter is gone: every later I/O raises OSError."""
        self.plugged = False

    def _check(self) -> None:
        if not self.plugged:
            raise OSError(5, "Input/output error (unplugged)")
        if not self.is_open:
            raise OSError(9, "port not open")

    def openPort(self) -> bool:
        return self.setBaudRate(self.baudrate)

    def closePort(self) -> None:
        self.is_open = False

    def clearPort(self) -> None:
        self._check()
        self._deliver()
        self._buf.clear()

    def setPortName(self, port_name: str) -> None:
        self.port_name = port_name

    def getPortName(self) -> str:
        return self.port_name

    def setBaudRate(self, baudrate: int) -> bool:
        if not self.plugged or baudrate not in BAUD_RATES.values():
            return False
        self.baudrate = baudrate
        self.tx_time_per_byte = 10000.0 / baudrate   # ms per byte: 10 bits
        self.is_open = True
        return True

    def getBaudRate(self) -> int:
        return self.baudrate

    def _deliver(self) -> None:
        while self._rx and self._rx[0][0] <= self.time:
            self._buf += self._rx.popleft()[1]

    def getBytesAvailable(self) -> int:
        self._check()
        self._deliver()
        return len(self._buf)

    def readPort(self, length: int) -> bytes:
        self._check()
        self._deliver()
        if not self._buf:
            self.time = self._rx[0][0] if self._rx else self.time + self.poll_step
            self._deliver()
        data = bytes(self._buf[:length])
        del self._buf[:length]
        return data

    def writePort(self, packet: Sequence[int]) -> int:
        self._check()
        data = bytes(packet)
        self.time += wire_time(len(data), self.baudrate)
        t0 = max(self.time, self._rx[-1][0] if self._rx else self.time)
        for delay, reply in self.bus.process(data, self.time):
            self._rx.append((t0 + delay, reply))
        return len(data)

    def getCurrentTime(self) -> float:
        return self.time * 1000.0

    def getTimeSinceStart(self) -> float:
        return self.getCurrentTime() - self.packet_start_time

    def setPacketTimeout(self, packet_length: int) -> None:
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = self.tx_time_per_byte * packet_length + self.latency_ms * 2 + 2.0

    def setPacketTimeoutMillis(self, msec: float) -> None:
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = msec

    def isPacketTimeout(self) -> bool:
        if self.getTimeSinceStart() > self.packet_timeout:
            self.packet_timeout = 0
            return True
        return False


def main(argv: list[str] | None = None) -> int:
    """Serve an emulated bus on a pty until SIGINT / SIGTERM."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pty", default="/tmp/halo_dxl", help="symlink to the pty's slave")
    ap.add_argument("--ids", default="1,2,3,4,5,6,7,8", help="servo ids, comma separated")
    ap.add_argument("--model", default="XM430-W350", choices=sorted(CONTROL_TABLES))
    ap.add_argument("--baud", type=int, default=1_000_000, choices=sorted(BAUD_RATES.values()))
    ap.add_argument("--return-delay", type=int, default=0,
                    help="Return Delay Time register, 2 µs units (factory 250)")
    ap.add_argument("--no-pace", action="store_true", help="reply at once (no wire time)")
    ap.add_argument("--realtime-priority", type=int, default=0,
                    help="SCHED_FIFO priority of the process, its serving thread included "
                         "(0: the default scheduler)")
    args = ap.parse_args(argv)
    ids = [int(i) for i in args.ids.split(",") if i.strip()]
    bus = EmulatedBus.of(ids, args.model, return_delay=args.return_delay, baud=args.baud)
    refused = set_thread_realtime(args.realtime_priority)  # the server's thread inherits it
    server = DynamixelPtyServer(bus, symlink=args.pty, pace=not args.no_pace)
    done = StopFlag()
    done.install()
    with server:
        rt = "" if not args.realtime_priority else \
            f"; {refused}" if refused else f", SCHED_FIFO {args.realtime_priority}"
        print(f"dynamixel bus: {len(ids)} x {args.model} ids {ids} at {args.baud} baud on "
              f"{server.path} ({server.slave_path}){rt}", flush=True)
        while not done.wait(1.0):
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
