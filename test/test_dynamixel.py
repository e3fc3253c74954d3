"""Dynamixel servo bus: the emulator's packets, and the real SDK driving it over a pty.

Packet tests check the emulator against the ROBOTIS e-manual's Protocol 2.0 examples and
against the SDK's own packet handler (stuffing both ways). Bus tests run
:class:`~halo_ros.hardware.dynamixel.DynamixelBus` (the real ``dynamixel_sdk`` PortHandler)
against :class:`~halo_ros.sim.dynamixel_bus.DynamixelPtyServer`, and the lock-step variant on
:class:`~halo_ros.sim.dynamixel_bus.InProcessPort`.
"""

from __future__ import annotations

import math
import os
import select
import time

import dynamixel_sdk as sdk
import numpy as np
import pytest

from halo_ros.core.config import ConfigError, RobotParams
from halo_ros.core.params import build
from halo_ros.hardware.dynamixel import (
    CONTROL_TABLES,
    POSITION_UNIT,
    VELOCITY_UNIT,
    DynamixelBus,
    DynamixelParams,
    decode_hardware_error,
    joint_to_ticks,
    speed_to_units,
    ticks_to_joint,
    torque_rule,
)
from halo_ros.sim.dynamixel_bus import (
    ERR_ACCESS,
    ERR_CRC,
    ERR_DATA_LIMIT,
    ERR_INSTRUCTION,
    FACTORY_RETURN_DELAY,
    INST_BULK_READ,
    INST_PING,
    INST_READ,
    INST_REBOOT,
    INST_SYNC_READ,
    INST_SYNC_WRITE,
    INST_WRITE,
    DynamixelPtyServer,
    EmulatedBus,
    InProcessPort,
    PacketReader,
    crc16,
    encode,
    status,
    stuff,
    unstuff,
    wire_time,
)

# The pty tests wait on a real clock (the emulator paces replies): one worker runs them in turn.
pytestmark = pytest.mark.xdist_group("processes")

IDS = [1, 2, 3, 4, 5, 6, 7, 8]
TICK = POSITION_UNIT
OVERLOAD = 1 << 5


def parse(data: bytes):
    out = PacketReader().feed(data)
    assert len(out) == 1
    return out[0]


def replies(bus: EmulatedBus, dxl_id: int, inst: int, params: bytes = b"", now: float = 0.0):
    return [(t, parse(d)) for t, d in bus.process(encode(dxl_id, inst, params), now)]


def u16(v: int) -> bytes:
    return v.to_bytes(2, "little")


# --- packets ----------------------------------------------------------------------------------

def test_crc_matches_the_emanual_examples():
    # e-manual Protocol 2.0: READ id 1 addr 132 len 4, PING id 1 and its status (XM430-W210).
    assert encode(1, INST_READ, u16(132) + u16(4)) == bytes.fromhex("FFFFFD0001070002840004001D15")
    assert encode(1, INST_PING) == bytes.fromhex("FFFFFD0001030001194E")
    assert crc16(bytes.fromhex("FFFFFD000107005500060426")) == 0x5D65
    # the SDK's table-driven CRC agrees on an arbitrary block
    blob = bytes(range(256)) * 3
    assert crc16(blob) == sdk.PacketHandler(2.0).updateCRC(0, blob, len(blob))


@pytest.mark.parametrize("seed", range(6))
def test_the_drivers_status_reader_takes_what_the_sdk_would_from_any_stream(seed):
    """Good statuses (some stuffed), corrupt ones, garbage, a non-status packet, in random
    chunks: the reader gives exactly the good ones in order and counts each corrupt one."""
    import random

    from halo_ros.hardware.dynamixel import StatusReader

    rng = random.Random(seed)
    stream, want, corrupt = b"", [], 0
    for k in range(40):
        dxl_id = rng.randrange(1, 9)
        data = bytes(rng.randrange(256) for _ in range(10))
        if k % 7 == 3:
            data = b"\xff\xff\xfd" + data[3:]                      # stuffed on the wire
        pkt = status(dxl_id, 0x80 if k % 5 == 0 else 0, data)
        kind = rng.randrange(6)
        if kind == 0:                                              # corrupt: counted, dropped
            stream += pkt[:-1] + bytes([pkt[-1] ^ 0x5A])
            corrupt += 1
            continue
        if kind == 1:
            stream += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 9)))
        elif kind == 2:
            stream += encode(dxl_id, INST_READ, u16(132) + u16(4))  # an instruction, no status
        stream += pkt
        want.append((dxl_id, 0x80 if k % 5 == 0 else 0, data))
    reader, got, i = StatusReader(), [], 0
    while i < len(stream):
        n = rng.randrange(1, 60)
        reader.feed(stream[i:i + n])
        i += n
        while (p := reader.next()) is not None:
            got.append(p)
    assert got == want and reader.crc_errors == corrupt and corrupt > 0
    assert not reader.partial
    reader.feed(status(3, 0, bytes(10))[:15])                      # cut short
    assert reader.next() is None and reader.partial


def test_byte_stuffing_round_trips_and_matches_the_sdk():
    assert stuff(b"\x03\xff\xff\xfd\x01") == b"\x03\xff\xff\xfd\xfd\x01"
    assert stuff(b"\xff\xff\xfd\xfd") == b"\xff\xff\xfd\xfd\xfd"
    for body in (b"\xff\xff\xfd\xfd", b"\xff\xff\xfd\xff\xff\xfd", b"\x01\xff\xfd\xfd"):
        assert unstuff(stuff(body)) == body
    pkt = encode(1, INST_WRITE, u16(112) + b"\xff\xff\xfd\x00")
    assert pkt[7:14] == bytes([INST_WRITE, 112, 0, 0xFF, 0xFF, 0xFD, 0xFD])
    assert int.from_bytes(pkt[5:7], "little") == 10   # stuffed length
    # the SDK stuffs its WRITE, the emulator unstuffs; the emulator stuffs its status, the SDK
    # unstuffs: the register holds the bytes and reads back equal.
    bus = EmulatedBus.of([1])
    port = InProcessPort(bus)
    port.openPort()
    ph = sdk.PacketHandler(2.0)
    res, err = ph.write4ByteTxRx(port, 1, 112, 0x00FDFFFF)
    assert (res, err) == (sdk.COMM_SUCCESS, 0)
    assert bytes(bus.servo(1).mem[112:116]) == b"\xff\xff\xfd\x00"
    value, res, err = ph.read4ByteTxRx(port, 1, 112)
    assert (value, res, err) == (0x00FDFFFF, sdk.COMM_SUCCESS, 0)


def test_ping_unicast_and_broadcast():
    bus = EmulatedBus.of([3, 1, 2], return_delay=0)
    [(_, st)] = replies(bus, 2, INST_PING)
    assert (st.id, st.instruction, st.params) == (2, 0x55, bytes([0]) + u16(1020) + bytes([48]))
    got = replies(bus, 0xFE, INST_PING)
    assert [p.id for _, p in got] == [1, 2, 3]
    assert replies(bus, 9, INST_PING) == []


def test_read_write_and_the_control_table_rules():
    bus = EmulatedBus.of([1], positions=[0.5])
    [(_, st)] = replies(bus, 1, INST_READ, u16(132) + u16(4))
    assert st.params[0] == 0
    assert int.from_bytes(st.params[1:], "little") == round(2048 + 0.5 / TICK)
    [(_, st)] = replies(bus, 1, INST_WRITE, u16(64) + b"\x01")        # torque on
    assert st.params == b"\x00" and bus.servo(1).torque
    [(_, st)] = replies(bus, 1, INST_WRITE, u16(7) + b"\x05")         # EEPROM, torque on
    assert st.params[0] == ERR_ACCESS and bus.servo(1).id == 1
    [(_, st)] = replies(bus, 1, INST_WRITE, u16(132) + u16(0) * 2)    # read-only
    assert st.params[0] == ERR_ACCESS
    [(_, st)] = replies(bus, 1, INST_WRITE, u16(116) + (5000).to_bytes(4, "little"))
    assert st.params[0] == ERR_DATA_LIMIT and bus.servo(1).get("goal_position") != 5000
    [(_, st)] = replies(bus, 1, 0x77)
    assert st.params[0] == ERR_INSTRUCTION
    bad = bytearray(encode(1, INST_READ, u16(132) + u16(4)))
    bad[-1] ^= 0xFF
    [(_, st)] = [(t, parse(d)) for t, d in bus.process(bytes(bad), 0.0)]
    assert st.params[0] == ERR_CRC


def test_sync_write_sync_read_bulk_read_and_return_delay():
    bus = EmulatedBus.of(IDS, return_delay=250)   # factory 500 µs
    data = b"".join(bytes([i]) + (2048 + 10 * i).to_bytes(4, "little") for i in IDS)
    assert replies(bus, 0xFE, INST_SYNC_WRITE, u16(116) + u16(4) + data) == []
    assert [bus.servo(i).get("goal_position") for i in IDS] == [2048 + 10 * i for i in IDS]
    got = replies(bus, 0xFE, INST_SYNC_READ, u16(116) + u16(4) + bytes([5, 2, 7]))
    assert [p.id for _, p in got] == [5, 2, 7]
    assert [int.from_bytes(p.params[1:], "little") for _, p in got] == [2098, 2068, 2118]
    one = 500e-6 + wire_time(15, 1_000_000)   # return delay + an 15-byte status packet
    assert [t for t, _ in got] == pytest.approx([one, 2 * one, 3 * one])
    bulk = bytes([1]) + u16(116) + u16(4) + bytes([2]) + u16(7) + u16(1)
    got = replies(bus, 0xFE, INST_BULK_READ, bulk)
    assert [(p.id, p.params[1:]) for _, p in got] == [(1, (2058).to_bytes(4, "little")),
                                                      (2, b"\x02")]


def test_hardware_error_sets_the_alert_bit_cuts_torque_and_reboot_clears_it():
    bus = EmulatedBus.of([1])
    s = bus.servo(1)
    replies(bus, 1, INST_WRITE, u16(64) + b"\x01")
    s.set_hardware_error(OVERLOAD)
    [(_, st)] = replies(bus, 1, INST_READ, u16(70) + u16(1))
    assert st.params == bytes([0x80, OVERLOAD]) and not s.torque
    [(_, st)] = replies(bus, 1, INST_WRITE, u16(64) + b"\x01")
    assert st.params[0] == 0x80 | 1 and not s.torque    # result fail: torque stays off
    [(_, st)] = replies(bus, 1, INST_REBOOT)
    assert st.params == b"\x80"                      # answered before it reboots
    assert s.hardware_error == 0 and s.reboots == 1 and not s.torque


def test_the_profile_plant_moves_at_profile_velocity():
    bus = EmulatedBus.of([1])
    s = bus.servo(1)
    units = speed_to_units(1.0)
    replies(bus, 1, INST_WRITE, u16(112) + units.to_bytes(4, "little"))
    replies(bus, 1, INST_WRITE, u16(116) + (2048 + 1000).to_bytes(4, "little"))
    replies(bus, 1, INST_WRITE, u16(64) + b"\x01")
    bus.advance(0.5)
    assert s.position == pytest.approx(0.5 * units * VELOCITY_UNIT, abs=TICK)
    assert s.get("present_velocity") == pytest.approx(units, abs=1)
    s.stuck = True
    bus.advance(1.0)
    assert s.position == pytest.approx(0.5 * units * VELOCITY_UNIT, abs=TICK)


class FakeClock:
    """A clock that only sleeping moves (s)."""

    def __init__(self) -> None:
        self.t = 100.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.sleeps.append(dt)
        self.t += dt


def exchange(srv: DynamixelPtyServer, data: bytes, size: int) -> bytes:
    """``data`` written to the server's pty as the SDK's port would, and the first ``size``
    reply bytes (or more) read back."""
    fd = os.open(srv.slave_path, os.O_RDWR | os.O_NOCTTY)
    try:
        os.write(fd, data)
        got = b""
        while len(got) < size:
            select.select([fd], [], [], 5.0)
            got += os.read(fd, 4096)
    finally:
        os.close(fd)
    return got


@pytest.mark.parametrize("latency", [0.0, 1e-3])
def test_the_pty_server_paces_replies_at_wire_time(latency):
    clock = FakeClock()
    bus = EmulatedBus.of(IDS, return_delay=0, now=clock.t)
    ask = encode(0xFE, INST_SYNC_READ, u16(126) + u16(10) + bytes(IDS))
    with DynamixelPtyServer(bus, latency_timer=latency, clock=clock, sleep=clock.sleep) as srv:
        got = exchange(srv, ask, 8 * 21)
    assert [p.id for p in PacketReader().feed(got)] == IDS
    status = wire_time(21, 1_000_000)                       # 0.21 ms a status packet
    last = 8 * status if latency == 0.0 else 2e-3           # 1.68 ms; or the 2nd 1 ms chunk
    assert sum(clock.sleeps) == pytest.approx(wire_time(len(ask), 1_000_000) + last)
    assert len(clock.sleeps) == (8 if latency == 0.0 else 2)


def test_the_line_is_half_duplex_an_instruction_follows_the_bytes_still_on_it():
    """A sync write read on its own, then the sync read 0.1 ms later: the sync read follows
    the write's 54 bytes on the wire, the statuses follow it, and the next instruction the
    statuses (the cycle's 2.44 ms floor at 1 Mbps)."""
    bus = EmulatedBus.of(IDS, return_delay=0)
    srv = DynamixelPtyServer(bus)
    try:
        ask = encode(0xFE, INST_SYNC_READ, u16(126) + u16(10) + bytes(IDS))
        replies = bus.process(ask, 0.0)
        assert srv.schedule(54, [], 0.0) == []                      # the sync write
        plan = srv.schedule(len(ask), replies, 1e-4)
        byte = wire_time(1, 1_000_000)
        assert [due for due, _ in plan] == pytest.approx(
            [(54 + len(ask) + 21 * (k + 1)) * byte for k in range(8)])
        assert plan[-1][0] == pytest.approx(2.44e-3) and [len(c) for _, c in plan] == [1] * 8
        # the next instruction, read at once, waits for the statuses to leave the line
        assert srv.schedule(len(ask), replies[:1], 0.0)[0][0] == pytest.approx(
            2.44e-3 + (len(ask) + 21) * byte)
        # a full-duplex schedule (a planted bug) would have had the first status 0.54 ms early
        assert plan[0][0] - (1e-4 + (len(ask) + 21) * byte) > 0.4e-3
    finally:
        srv.unplug()


class RecordingServer(DynamixelPtyServer):
    """The paced pty server, each write to the line logged as (clock s, bytes)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.writes: list[tuple[float, bytes]] = []

    def _send(self, replies: list[bytes], due: float) -> bool:
        data = b"".join(replies)
        ok = super()._send(replies, due)
        self.writes.append((self.clock(), data))
        return ok


@pytest.mark.parametrize("return_delay", [0, FACTORY_RETURN_DELAY])
def test_the_paced_pty_line_never_answers_before_the_instruction_has_left_it(return_delay):
    """A sync write and a sync read written at once to the paced pty server, on a clock only
    its sleeps move: the 76 instruction bytes take 0.76 ms at 1 Mbps; each of the 8 status
    packets starts no earlier than the bytes before it (the instruction, then the previous
    status) left the line plus its servo's Return Delay Time (0 or 250 x 2 us), and the bytes
    leave no faster than 1 Mbps allows (15 B = 0.15 ms a status)."""
    clock = FakeClock()
    t0 = clock.t
    bus = EmulatedBus.of(IDS, return_delay=return_delay, now=t0)
    rd = return_delay * 2e-6                                 # s
    byte = wire_time(1, 1_000_000)                           # 10 us
    write = encode(0xFE, INST_SYNC_WRITE, u16(116) + u16(4) + b"".join(
        bytes([i]) + (2048).to_bytes(4, "little") for i in IDS))
    ask = encode(0xFE, INST_SYNC_READ, u16(132) + u16(4) + bytes(IDS))
    assert (len(write), len(ask)) == (54, 22)
    with RecordingServer(bus, clock=clock, sleep=clock.sleep) as srv:
        got = exchange(srv, write + ask, 8 * 15)
    assert srv.rx_bytes == 76 and [p.id for p in PacketReader().feed(got)] == IDS
    ends = np.array([t for t, _ in srv.writes]) - t0             # s after the bytes came in
    sizes = [len(d) for _, d in srv.writes]
    assert sizes == [15] * 8                                     # one status a write
    starts = ends - np.array(sizes) * byte
    line_free = np.concatenate([[76 * byte], ends[:-1]])         # instruction, then statuses
    assert np.all(starts >= line_free + rd - 1e-12)
    assert ends == pytest.approx(76 * byte + (np.arange(8) + 1) * (rd + 15 * byte))
    assert ends[-1] == pytest.approx({0: 1.96e-3, FACTORY_RETURN_DELAY: 5.96e-3}[return_delay])
    # paced: by each write, no more bytes sent than the wire carried since the instruction
    sent = np.cumsum(sizes)
    assert np.all(sent * byte <= ends - 76 * byte + 1e-12)


class MovingJoints:
    """A model whose joints move at 1 rad/s from 0.5 rad; its own time lags the boards'."""

    def __init__(self) -> None:
        self.t = 10.0            # the model's time, s
        self.sampled: list[float] = []

    def clock(self) -> float:
        return self.t

    def joint_angles(self, t: float) -> np.ndarray:
        self.sampled.append(t)
        return np.full(8, 0.5 + 1.0 * (t - 10.0))

    def apply_joint_targets(self, q, t: float) -> None:
        pass


@pytest.mark.parametrize("ahead", [0.0, 0.06])
def test_the_simulators_bus_reads_the_joints_at_the_boards_time(tmp_path, ahead):
    """The simulator's bus on its boards' clock: a servo reports its joint at the time it is
    read, not where a lagging physics thread left the model (60 ms behind: 0.06 rad at
    1 rad/s)."""
    from types import SimpleNamespace

    from halo_ros.core.config import load_config
    from halo_ros.sim.dynamixel_bus import simulator_servo_bus

    model = MovingJoints()
    boards = [model.t + ahead]
    p = SimpleNamespace(servo_bus="dynamixel", dynamixel_pty=str(tmp_path / "dxl"))
    server = simulator_servo_bus(p, load_config(), model, lambda: boards[0])
    try:
        boards[0] += 0.01
        ask = encode(0xFE, INST_SYNC_READ, u16(132) + u16(4) + bytes(IDS))
        got = [parse(r) for _, r in server.bus.process(ask, server.clock())]
        ticks = [int.from_bytes(g.params[1:5], "little", signed=True) for g in got]
        want = 0.5 + ahead + 0.01          # the joint at the boards' time
        assert model.sampled[-1] == pytest.approx(10.0 + ahead + 0.01)
        assert [ticks_to_joint(t) for t in ticks] == pytest.approx([want] * 8, abs=TICK)
        stale = simulator_servo_bus(p, load_config(), model)   # the model's own time
        model.t += 0.01  # the physics moved on, still behind the boards
        got = [parse(r) for _, r in stale.bus.process(ask, stale.clock())]
        stale.unplug()
        lagging = ticks_to_joint(int.from_bytes(got[0].params[1:5], "little", signed=True))
        assert want - lagging == pytest.approx(ahead, abs=TICK)
    finally:
        server.unplug()


# --- units and rules --------------------------------------------------------------------------

def test_units_and_the_named_rules():
    assert POSITION_UNIT == pytest.approx(math.radians(0.08789), rel=1e-4)
    assert VELOCITY_UNIT == pytest.approx(0.023981, rel=1e-4)
    assert speed_to_units(1.0) == 42                          # 1 rad/s = 41.7 x 0.229 rpm
    assert joint_to_ticks(0.3, offset=0.1, sign=-1) == round(2048 - 0.2 / TICK)
    assert ticks_to_joint(joint_to_ticks(0.3, 0.1, -1), 0.1, -1) == pytest.approx(0.3, abs=TICK)
    assert decode_hardware_error(OVERLOAD | 1) == "input voltage (bit 0), overload (bit 5)"
    assert decode_hardware_error(0) == ""
    fresh = np.ones(2, bool)
    assert torque_rule(np.zeros(2), fresh, np.array([0.0, 0.04]), 0.05) == (True, "")
    ok, why = torque_rule(np.zeros(2), fresh, np.array([0.0, 0.5]), 0.05)
    assert not ok and "joint 2 at 0.000 rad, target 0.500 rad" in why
    assert not torque_rule(np.zeros(2), np.array([True, False]), np.zeros(2), 0.05)[0]
    assert CONTROL_TABLES["XL430-W250"].current_unit is None
    assert CONTROL_TABLES["XM430-W350"].address("present_current") == 126


def test_parameters_refuse_duplicates_unknown_models_and_bad_signs():
    with pytest.raises(ConfigError, match=r"duplicated servo id\(s\) \[3\]"):
        build(DynamixelParams, {"ids": [1, 2, 3, 3, 5, 6, 7, 8]}, "dynamixel")
    with pytest.raises(ConfigError, match="unknown model"):
        build(DynamixelParams, {"models": ["XM430-W350"] * 7 + ["AX-12A"]}, "dynamixel")
    with pytest.raises(ConfigError, match=r"\+1 or -1"):
        build(DynamixelParams, {"signs": [1, 0, 1, 1, 1, 1, 1, 1]}, "dynamixel")
    with pytest.raises(ConfigError, match="7 entries for 8 ids"):
        build(DynamixelParams, {"offsets": [0.0] * 7}, "dynamixel")
    with pytest.raises(ConfigError, match="8 ids for 6 joints"):
        six = RobotParams(n_links=6, tilt_signs=(1, -1) * 3, spin_dirs=(1, -1) * 3,
                          gripper_links=tuple(range(1, 7)), gripper_offsets=(0.6,) * 6)
        DynamixelParams.from_values(six, {})


# --- the real SDK over a pty ------------------------------------------------------------------

OFFSETS = [0.1, -0.2, 0.0, 0.3, -0.1, 0.05, 0.0, -0.3]
SIGNS = [1, -1, 1, -1, 1, -1, 1, -1]


@pytest.fixture
def emu():
    bus = EmulatedBus.of(IDS, now=time.monotonic())
    with DynamixelPtyServer(bus) as server:
        yield server


def make(server, **values) -> DynamixelBus:
    """A bus on the emulator's pty; a long read timeout, so load on the test machine does not
    turn a late reply into a miss."""
    vals = {"port": server.path, "offsets": OFFSETS, "signs": SIGNS, "read_timeout_ms": 100.0,
            **values}
    return DynamixelBus(DynamixelParams.from_values(RobotParams(servo_speed=4.0), vals))


def run(d: DynamixelBus, n: int, targets, armed: bool = False):
    fb = None
    for _ in range(n):
        fb = d.step(time.monotonic(), targets, armed)
    return fb


def synced(d: DynamixelBus) -> None:
    """Wait until the emulator has handled every instruction sent (a ping is answered after
    them); SYNC_WRITE has no reply."""
    assert d.scan([IDS[0]]) == {IDS[0]: 1020}


def home() -> np.ndarray:
    """Joint angles of the emulated servos at tick 2048: the offsets."""
    return np.array(OFFSETS)


def test_scan_finds_the_eight_servos(emu):
    d = make(emu)
    fb = d.step(time.monotonic(), None, False)
    assert fb.state == "waiting"
    assert d.scan(range(12)) == dict.fromkeys(IDS, 1020)


def test_sync_write_and_sync_read_every_cycle_positions_follow(emu):
    d = make(emu)
    run(d, 1, home())
    assert d.state == "running"
    synced(d)
    n0, fb = emu.bus.instructions, None
    target = home() + np.array([0.2, -0.1, 0.15, 0.05, -0.2, 0.1, 0.0, 0.12])
    for _ in range(40):
        fb = d.step(time.monotonic(), target, True)
        assert fb.fresh.all()
    synced(d)
    assert emu.bus.instructions - n0 == 80 + 1      # one SYNC_WRITE + one SYNC_READ a cycle
    for _ in range(200):
        fb = d.step(time.monotonic(), target, True)
        if np.max(np.abs(fb.position - target)) <= TICK:
            break
    assert fb.position == pytest.approx(target, abs=TICK)
    synced(d)
    servo = np.array([emu.bus.servo(i).position for i in IDS])
    assert servo == pytest.approx(np.array(SIGNS) * (target - home()), abs=TICK)
    assert emu.bus.servo(2).get("goal_position") == joint_to_ticks(target[1], OFFSETS[1], -1)
    assert emu.bus.servo(1).get("profile_velocity") == speed_to_units(4.0)
    assert fb.counters.missed_replies == 0 and fb.counters.crc_errors == 0
    assert np.all(np.isfinite(fb.current)) and fb.torque_on


def test_no_torque_until_present_matches_the_target(emu):
    d = make(emu)
    far = home() + np.array([0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    fb = run(d, 5, far)
    assert fb.state == "waiting" and not fb.torque_on
    assert "joint 3 at 0.000 rad, target 0.500 rad (0.500 > 0.05 rad)" in fb.reason
    assert fb.counters.refused_targets == 5
    synced(d)
    assert not any(emu.bus.servo(i).torque for i in IDS)
    assert [emu.bus.servo(i).get("goal_position") for i in IDS] == [2048] * 8   # not sent
    near = home() + 0.04
    fb = run(d, 1, near)
    assert fb.state == "running" and fb.torque_on and fb.reason == ""
    synced(d)
    assert all(emu.bus.servo(i).torque for i in IDS)
    assert emu.bus.servo(1).get("goal_position") == joint_to_ticks(near[0], OFFSETS[0], 1)


def test_crc_errors_are_counted_and_the_previous_value_stays(emu):
    d = make(emu)
    run(d, 3, home())
    t_good = time.monotonic()
    good = d.step(t_good, home(), True)
    emu.bus.servo(3).corrupt_replies = 2
    fb = d.step(t_good + 0.01, home() + 0.01, True)
    assert fb.counters.crc_errors == 1
    assert not fb.fresh[2] and fb.fresh[[0, 1, 3, 4, 5, 6, 7]].all()
    assert fb.position[2] == good.position[2]
    assert fb.age[2] == pytest.approx(0.01) and fb.age[0] == 0.0
    fb = d.step(t_good + 0.02, home() + 0.01, True)
    assert fb.counters.crc_errors == 2 and fb.age[2] == pytest.approx(0.02)
    assert fb.answering.all()                           # 2 misses < dead_after 3
    fb = d.step(t_good + 0.03, home() + 0.01, True)
    assert fb.fresh.all() and fb.age[2] == 0.0 and fb.counters.crc_errors == 2


def test_a_dead_servo_is_counted_and_reported(emu):
    d = make(emu)
    run(d, 2, home())
    emu.bus.servo(5).silent = True
    fb = run(d, 4, home(), armed=True)
    assert fb.counters.missed_replies == 4
    assert d.misses.tolist() == [0, 0, 0, 0, 4, 0, 0, 0]
    assert not fb.answering[4] and fb.answering[[0, 1, 2, 3, 5, 6, 7]].all()
    assert "joint 5 (id 5) not answering for 4 cycles" in fb.reason
    assert fb.fresh.sum() == 7 and fb.state == "running"
    emu.bus.servo(5).silent = False
    fb = run(d, 1, home(), armed=True)
    assert fb.answering.all() and fb.fresh.all()


def test_overload_raises_the_fault_flag_with_its_reason(emu):
    d = make(emu)
    run(d, 2, home())
    emu.bus.servo(4).set_hardware_error(OVERLOAD)
    fb = run(d, 2, home(), armed=True)
    assert fb.fault.tolist() == [False, False, False, True, False, False, False, False]
    assert fb.fault_reason[3] == "overload (bit 5)"
    assert "joint 4 (id 4) fault: overload (bit 5)" in fb.reason
    assert fb.counters.fault_onsets == 1                # read once, not every cycle
    assert not emu.bus.servo(4).torque                  # the servo's own shutdown
    reply = d.request_reboot(4, armed=True)
    assert not reply.accepted and reply.reason == "reboot of joint 4 refused while armed"
    assert emu.bus.servo(4).reboots == 0
    assert d.request_reboot(4, armed=False).accepted
    fb = run(d, 1, home(), armed=False)
    assert not fb.fault.any() and fb.state == "running"   # torque rule passed again


def test_torque_off_and_eeprom_writes_refused_while_armed(emu):
    d = make(emu)
    run(d, 2, home())
    r = d.request_torque(False, armed=True)
    assert (r.accepted, r.reason) == (False, "torque off refused while armed")
    r = d.request_eeprom_write(2, "id", 20, armed=True)
    assert (r.accepted, r.reason) == (False, "EEPROM write (id) refused while armed")
    r = d.request_eeprom_write(2, "id", 20, armed=False)
    assert not r.accepted and "torque on" in r.reason
    assert d.counters.refused_requests == 3
    synced(d)
    assert all(emu.bus.servo(i).torque for i in IDS) and emu.bus.servo(2).id == 2
    assert d.request_torque(False, armed=False).accepted
    synced(d)
    assert not any(emu.bus.servo(i).torque for i in IDS)
    assert d.request_eeprom_write(2, "id", 20, armed=False).accepted
    assert emu.bus.servo(20).get("model_number") == 1020
    assert d.request_torque(True, armed=False).accepted
    fb = run(d, 1, home())
    synced(d)
    assert fb.state == "running" and fb.fresh.all() and emu.bus.servo(20).torque


def test_an_unknown_id_is_refused_at_start_and_nothing_moves(emu):
    d = make(emu, ids=[1, 2, 3, 4, 5, 6, 7, 9])
    fb = run(d, 3, home() + 0.3)
    assert fb.state == "refused"
    assert fb.reason == (f"start refused: servo id 9 (joint 8) does not answer a ping on "
                         f"{emu.path} at 1000000 baud")
    assert fb.counters.start_refusals == 1            # retried after reopen_period only
    for i in IDS:
        s = emu.bus.servo(i)
        assert (s.torque, s.get("goal_position"), s.get("profile_velocity")) == (False, 2048, 0)


def test_a_bus_answering_with_crc_errors_is_refused(emu):
    for i in IDS:
        emu.bus.servo(i).corrupt_replies = -1
    d = make(emu)
    fb = run(d, 1, home())
    assert fb.state == "refused" and "CRC errors (ping of id 1, joint 1)" in fb.reason
    assert not any(emu.bus.servo(i).torque for i in IDS)


def test_a_wrong_model_is_refused(emu):
    d = make(emu, models=["XM430-W350"] * 7 + ["XC330-M288"])
    fb = run(d, 1, home())
    assert fb.reason == "start refused: servo id 8 (joint 8) is XM430-W350, configured XC330-M288"


def test_a_second_driver_on_the_bus_is_refused_until_the_first_closes_it(emu):
    """Without the lock two drivers (two bridges) open one half-duplex bus: their instructions
    collide on the line and each takes replies meant for the other. The second is refused with
    the reason, counted, and starts once the first has closed the port."""
    first = make(emu)
    assert run(first, 1, home()).state in ("waiting", "running")
    second = make(emu)
    t = time.monotonic()
    fb = second.step(t, home(), False)
    assert fb.state == "refused" and fb.counters.start_refusals == 1
    assert fb.reason == (f"start refused: {emu.path} is open by another bus driver (flock): "
                         f"one driver per bus")
    kept = run(first, 2, home())
    assert kept.state == "running" and kept.fresh.all() and kept.counters.start_refusals == 0
    first.close()
    assert second.step(t + 1.02, home(), False).state in ("waiting", "running")
    second.close()


def test_the_port_closed_mid_run_is_reported(emu):
    d = make(emu)
    run(d, 2, home())
    t = time.monotonic()
    fb = d.step(t, home(), True)
    assert fb.fresh.all()
    emu.unplug()
    fb = d.step(t + 0.01, home(), True)
    assert fb.state == "lost" and fb.counters.port_losses == 1
    assert fb.reason.startswith(f"port {emu.path} failed: ")
    assert not fb.fresh.any() and fb.age == pytest.approx(np.full(8, 0.01))
    fb = d.step(t + 0.5, home(), True)                # before reopen_period: no retry
    assert fb.counters.start_refusals == 0 and fb.age[0] == pytest.approx(0.5)
    fb = d.step(t + 1.02, home(), True)               # retried: the pty is gone
    assert fb.state == "refused" and fb.counters.start_refusals == 1


# --- lock-step: the in-process port on virtual time -------------------------------------------

def lockstep_run(silent: int | None = None):
    bus = EmulatedBus.of(IDS)
    port = InProcessPort(bus)
    d = DynamixelBus(DynamixelParams(offsets=OFFSETS, signs=SIGNS), port)
    out = []
    for k in range(60):
        t = 0.01 * k
        port.set_time(t)
        if silent is not None and k == 30:
            bus.servo(silent).silent = True
        target = home() + 0.2 * min(1.0, k / 50)
        fb = d.step(t, target, True)
        out.append((port.time, fb.position.copy(), fb.fresh.copy()))
    return out, d


def test_the_in_process_port_is_deterministic_and_times_out_on_virtual_time():
    a, da = lockstep_run()
    b, _ = lockstep_run()
    assert [x[0] for x in a] == [x[0] for x in b]
    assert all(np.array_equal(x[1], y[1]) for x, y in zip(a, b, strict=True))
    assert da.state == "running" and a[-1][2].all()
    c, dc = lockstep_run(silent=6)
    assert not c[45][2][5] and c[45][2][[0, 1, 2, 3, 4, 6, 7]].all()
    assert dc.counters.missed_replies == 30
    # the cycle with a dead servo waits read_timeout_ms (10 ms) of virtual time
    t0 = 0.3
    bus = EmulatedBus.of(IDS)
    port = InProcessPort(bus)
    d = DynamixelBus(DynamixelParams(), port)
    d.step(0.0, np.zeros(8), False)
    port.set_time(t0)
    d.step(t0, np.zeros(8), False)
    busy = port.time - t0
    assert busy == pytest.approx(wire_time(54 + 22 + 8 * 21, 1_000_000), rel=0.05)
    bus.servo(8).silent = True
    port.set_time(t0 + 0.1)
    d.step(t0 + 0.1, np.zeros(8), False)
    # the timeout starts when the SYNC_READ has been sent
    assert port.time - (t0 + 0.1) == pytest.approx(wire_time(54 + 22, 1_000_000) + 0.010,
                                                   abs=2e-4)
