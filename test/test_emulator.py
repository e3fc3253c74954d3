"""Board emulator: servo dynamics, ESC acceptance, watchdog, heartbeat, pluggable plant, process."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from halo_ros.hardware.protocols.messages import (
    FLAG_ESC_ARMED,
    FLAG_WATCHDOG_TRIPPED,
    ROLE_BOARD,
    ROLE_BRIDGE,
    BoardStatus,
    EscTelemetry,
    GripperCommand,
    GripperState,
    Heartbeat,
    JointState,
    JointTargets,
    MotorCommand,
    TimeSync,
)
from halo_ros.hardware.transport import (
    MemoryLink,
    TransportSettings,
    UdpLink,
    open_link,
    open_transport,
)
from halo_ros.sim.emulator import (
    BoardEmulator,
    BoardModel,
    EmulatorParams,
    MotorTelemetry,
    ServoEscModel,
    board_settings,
    make_emulator,
)

#: One worker runs the tests of the group 'processes_b' in turn (see .ci/run-tests.sh): at most two
#: process/DDS tests run at once, one per group.
pytestmark = pytest.mark.xdist_group("processes_b")

ROOT = Path(__file__).resolve().parent.parent


class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def rig(protocol: str = "serial", model: BoardModel | None = None, **params):
    """(emulator on a fake clock, bridge-side transport, clock) over an in-memory link."""
    a, b = MemoryLink.pair()
    clock = FakeClock()
    emu = BoardEmulator(open_transport(board_settings(protocol), link=a),
                        EmulatorParams(**params), model=model, clock=clock)
    bridge = open_transport(TransportSettings(protocol=protocol), link=b)
    return emu, bridge, clock


def advance(emu: BoardEmulator, clock: FakeClock, seconds: float, dt: float = 0.01) -> None:
    for _ in range(round(seconds / dt)):
        clock.t += dt
        emu.step()


def drain(transport) -> list:
    out = []
    while True:
        got = transport.receive(0.0)
        if not got:
            return out
        out.extend(got)


# ---------------------------------------------------------------- default physics

def test_servo_moves_at_the_servo_speed_and_stays_in_range():
    m = ServoEscModel(8, -math.pi / 2, math.pi / 2, servo_speed=1.0, q0=np.zeros(8), t0=0.0)
    m.apply_joint_targets(np.array([1.0, -0.5, 3.0, 0, 0, 0, 0, 0]), 0.0)
    t, q_prev, speeds, reached = 0.0, m.joint_angles(0.0), [], None
    while t < 3.0:
        t += 0.01
        q = m.joint_angles(t)
        speeds.append(np.max(np.abs(q - q_prev)) / 0.01)
        if reached is None and q[0] >= 0.99:
            reached = t
        q_prev = q
    assert max(speeds) <= 1.0 + 1e-9
    assert max(speeds) >= 0.999            # it does go at the full speed
    # joint 3 has the farthest to go (pi/2, clamped): it sets the pace, the others follow in
    # proportion and arrive together: pi/2 s at 1 rad/s, plus the final first-order approach
    assert 1.5 <= reached <= 1.7, reached
    mid = m.joint_angles(3.0)  # (all arrived) and half-way the motion was a straight line:
    m2 = ServoEscModel(8, -math.pi / 2, math.pi / 2, servo_speed=1.0, q0=np.zeros(8), t0=0.0)
    m2.apply_joint_targets(np.array([1.0, -0.5, 3.0, 0, 0, 0, 0, 0]), 0.0)
    half = m2.joint_angles(0.5)
    np.testing.assert_allclose(half[:3] / half[2], np.array(mid[:3]) / mid[2], atol=1e-9)
    assert q_prev[1] == pytest.approx(-0.5, abs=1e-3)
    assert q_prev[2] == pytest.approx(math.pi / 2, abs=1e-3)   # target clamped to the range


def test_rotor_speed_follows_the_command_with_a_lag():
    m = ServoEscModel(2, -1.0, 1.0, 1.0, t0=0.0, rpm_max=9000.0, motor_tau=0.05)
    m.apply_motor_commands(np.array([1.0, 0.5]), 0.0)
    tm = m.motor_telemetry(0.05)
    assert tm.rpm[0] == pytest.approx(9000 * (1 - math.exp(-1)), rel=1e-6)
    tm = m.motor_telemetry(1.0)
    assert tm.rpm == pytest.approx([9000.0, 4500.0], rel=1e-6)
    assert tm.current[0] > tm.current[1] > 0 and np.all(tm.voltage < 25.2)


# ---------------------------------------------------------------- firmware

@pytest.mark.parametrize("protocol", ["serial", "mavlink"])
def test_esc_acceptance_arming_and_invalid_commands(protocol):
    emu, bridge, clock = rig(protocol)
    spin = MotorCommand((0.4,) * 8)
    bridge.send(spin)                       # ESCs unarmed: rejected, motors stay safe
    advance(emu, clock, 0.01)
    assert emu.rejected == 1 and not emu.esc_armed and np.all(emu.outputs == 0.0)
    for _ in range(12):                     # 0.11 s of safe commands arms them
        bridge.send(MotorCommand((0.0,) * 8))
        advance(emu, clock, 0.01)
    assert emu.esc_armed
    bridge.send(spin)
    advance(emu, clock, 0.01)
    assert emu.outputs == pytest.approx([0.4] * 8, abs=1e-6)
    accepted = emu.accepted
    for bad in ((math.nan,) + (0.4,) * 7, (1.5,) * 8, (-0.1,) * 8, (0.4,) * 7, (math.inf,) * 8):
        bridge.send(MotorCommand(bad))
        advance(emu, clock, 0.01)
    assert emu.rejected == 1 + 5 and emu.accepted == accepted
    assert emu.outputs == pytest.approx([0.4] * 8, abs=1e-6)   # the last good command holds
    assert [c.accepted for c in emu.commands][-6:] == [True] + [False] * 5


def test_command_watchdog_trips_disarms_and_is_reported():
    emu, bridge, clock = rig("mavlink", command_timeout=0.3, esc_arm_time=0.0)
    bridge.send(MotorCommand((0.0,) * 8))
    advance(emu, clock, 0.01)
    bridge.send(MotorCommand((0.6,) * 8))
    advance(emu, clock, 0.01)
    assert emu.esc_armed and emu.outputs == pytest.approx([0.6] * 8, abs=1e-6)
    advance(emu, clock, 0.28)
    assert not emu.watchdog_tripped
    advance(emu, clock, 0.04)
    assert emu.watchdog_tripped and emu.watchdog_trips == 1
    assert np.all(emu.outputs == 0.0) and not emu.esc_armed
    advance(emu, clock, 0.1)  # one telemetry period
    statuses = [m for m in drain(bridge) if isinstance(m, BoardStatus)]
    assert statuses[-1].flags & FLAG_WATCHDOG_TRIPPED and not statuses[-1].flags & FLAG_ESC_ARMED
    assert statuses[-1].watchdog_trips == 1 and statuses[-1].commands_accepted == 2


def test_joint_targets_are_clamped_and_drive_the_model():
    emu, bridge, clock = rig("serial")
    bridge.send(JointTargets((2.5, -2.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)))
    bridge.send(JointTargets((math.nan,) * 8))
    advance(emu, clock, 2.5)
    assert emu.last_joint_targets[:2] == pytest.approx((math.pi / 2, -math.pi / 2))
    assert emu.joint_targets_rejected == 1
    js = [m for m in drain(bridge) if isinstance(m, JointState)]
    assert js[-1].positions[0] == pytest.approx(math.pi / 2, abs=1e-3)
    assert js[-1].positions[2] == pytest.approx(0.0, abs=1e-3)


def test_heartbeat_feedback_and_telemetry_rates_and_heartbeat_stop():
    emu, bridge, clock = rig("mavlink", feedback_rate=100.0, telemetry_rate=10.0)
    bridge.send(Heartbeat(ROLE_BRIDGE, 0))
    advance(emu, clock, 5.0)
    got = drain(bridge)
    hbs = [m for m in got if isinstance(m, Heartbeat)]
    assert 5 <= len(hbs) <= 6 and all(h.role == ROLE_BOARD for h in hbs)
    assert 495 <= sum(isinstance(m, JointState) for m in got) <= 502
    assert 49 <= sum(isinstance(m, EscTelemetry) for m in got) <= 51
    assert emu.bridge_heartbeats == 1
    emu.heartbeat_enabled = False
    advance(emu, clock, 3.0)
    got = drain(bridge)
    assert not any(isinstance(m, Heartbeat) for m in got)
    assert sum(isinstance(m, JointState) for m in got) >= 295   # feedback keeps going


def test_timesync_request_is_answered():
    emu, bridge, clock = rig("mavlink")
    bridge.send(TimeSync(0, 123456))
    advance(emu, clock, 0.01)
    (reply,) = [m for m in drain(bridge) if isinstance(m, TimeSync)]
    assert reply.origin_ns == 123456 and reply.remote_ns == pytest.approx(clock.t * 1e9, rel=1e-9)


class RecordingModel:
    """A stand-in plant: records what the firmware hands it, reports fixed angles."""

    def __init__(self) -> None:
        self.motor_calls: list[tuple[float, tuple]] = []
        self.joint_calls: list[tuple] = []

    def apply_motor_commands(self, cmds: np.ndarray, t: float) -> None:
        self.motor_calls.append((t, tuple(cmds)))

    def apply_joint_targets(self, q: np.ndarray, t: float) -> None:
        self.joint_calls.append(tuple(q))

    def joint_angles(self, t: float) -> np.ndarray:
        return np.arange(8) * 0.1

    def motor_telemetry(self, t: float) -> MotorTelemetry:
        return MotorTelemetry(np.full(8, 1234.0), np.full(8, 24.0), np.full(8, 2.0))

    def apply_gripper_command(self, on: np.ndarray, t: float) -> None:
        self.gripper_calls = [*getattr(self, "gripper_calls", []), (t, tuple(on))]

    def gripper_state(self, t: float) -> np.ndarray:
        on = getattr(self, "gripper_calls", [(0.0, (False,) * 8)])[-1][1]
        return np.where(on, 2, 0).astype(np.uint8)  # every magnet that is on holds


def test_board_model_is_pluggable():
    model = RecordingModel()
    assert isinstance(model, BoardModel) and isinstance(ServoEscModel(8, -1, 1, 1), BoardModel)
    emu, bridge, clock = rig("serial", model=model, esc_arm_time=0.0)
    bridge.send(MotorCommand((0.0,) * 8))
    bridge.send(MotorCommand((0.3,) * 8))
    bridge.send(MotorCommand((3.0,) * 8))     # rejected: never reaches the plant
    bridge.send(JointTargets((0.2,) * 8))
    advance(emu, clock, 0.2)
    assert [c for _, c in model.motor_calls][-2:] == [(0.0,) * 8, pytest.approx((0.3,) * 8)]
    assert model.joint_calls == [pytest.approx((0.2,) * 8)]
    got = drain(bridge)
    js = [m for m in got if isinstance(m, JointState)]
    assert js[-1].positions == pytest.approx(tuple(np.arange(8) * 0.1), abs=1e-6)
    esc = [m for m in got if isinstance(m, EscTelemetry)]
    assert esc[-1].rpm == pytest.approx((1234.0,) * 8)
    bridge.send(GripperCommand(1, (1, 0) * 4))
    advance(emu, clock, 0.02)
    assert [c for _, c in model.gripper_calls] == [(True, False) * 4]
    states = [m for m in drain(bridge) if isinstance(m, GripperState)]
    assert states[-1] == GripperState(states[-1].time_us, 1, (2, 0) * 4)


# ---------------------------------------------------------------- grippers

@pytest.mark.parametrize("protocol", ["serial", "mavlink"])
def test_gripper_commands_once_per_id_and_state_at_the_feedback_rate(protocol):
    emu, bridge, clock = rig(protocol)
    advance(emu, clock, 0.1)
    assert {m.states for m in drain(bridge) if isinstance(m, GripperState)} == {(0,) * 8}
    bridge.send(GripperCommand(7, (1,) * 8))
    advance(emu, clock, 0.01)
    bridge.send(GripperCommand(7, (1,) * 8))          # a retransmission: applied once
    bridge.send(GripperCommand(8, (1,) * 7))          # wrong length: rejected
    advance(emu, clock, 1.0)
    assert (emu.gripper_commands_applied, emu.gripper_commands_rejected) == (1, 1)
    got = [m for m in drain(bridge) if isinstance(m, GripperState)]
    assert 99 <= len(got) <= 101                     # 100 Hz, as the joint feedback
    assert got[-1].states == (1,) * 8 and got[-1].command_id == 7
    times = np.array([m.time_us for m in got])
    assert np.all(np.diff(times) > 0)  # board time increases


def test_link_loss_trips_the_motors_but_keeps_the_magnets():
    emu, bridge, clock = rig("serial", esc_arm_time=0.0)
    bridge.send(MotorCommand((0.0,) * 8))
    bridge.send(GripperCommand(1, (1,) * 8))
    advance(emu, clock, 0.05)
    advance(emu, clock, 10.0)                        # the bridge is gone
    assert emu.watchdog_trips == 1 and not emu.esc_armed
    assert tuple(emu.gripper_state(clock.t)) == (1,) * 8


# ---------------------------------------------------------------- UDP peer pinning

def test_udp_emulator_answers_only_its_pinned_peer():
    """Random bytes and a stranger's heartbeat from other local sockets neither steal the
    feedback stream nor reach the firmware; both are counted (``foreign_peer``)."""
    with make_emulator("mavlink", "udpin:127.0.0.1:0") as emu:
        port = emu.transport.link.address[1]
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stranger.bind(("127.0.0.1", 0))
        stranger.settimeout(0.05)
        for _ in range(20):
            stranger.sendto(os.urandom(40), ("127.0.0.1", port))
        time.sleep(0.2)
        bridge = open_transport(TransportSettings(url=f"udpout:127.0.0.1:{port}"))
        bridge.send(Heartbeat(ROLE_BRIDGE, 0))          # the heartbeat exchange pins us
        got = _collect(bridge, lambda ms: any(isinstance(m, Heartbeat) for m in ms))
        assert any(isinstance(m, Heartbeat) and m.role == ROLE_BOARD for m in got)
        impostor = open_transport(TransportSettings(url=f"udpout:127.0.0.1:{port}"))
        for _ in range(20):
            impostor.send(Heartbeat(ROLE_BRIDGE, 0))
            impostor.send(MotorCommand((1.0,) * 8))
            stranger.sendto(os.urandom(40), ("127.0.0.1", port))
        stolen = impostor.receive(0.3)
        bridge.send(MotorCommand((0.0,) * 8))
        got = _collect(bridge, lambda ms: sum(isinstance(m, JointState) for m in ms) > 10)
        impostor.close()
        bridge.close()
        stranger.close()
    assert stolen == []
    assert sum(isinstance(m, JointState) for m in got) > 10
    assert emu.transport.stats.foreign_peer >= 80 and emu.transport.link.pins == 1
    assert all(not c.accepted or c.commands == (0.0,) * 8 for c in emu.commands)


def test_udp_bridge_end_reads_only_the_board_and_binds_where_told():
    board = UdpLink(bind=("127.0.0.1", 0))
    link = open_link(f"udpout:127.0.0.1:{board.address[1]}")
    assert link.address[0] == "127.0.0.1"
    far = open_link("udpout:192.0.2.7:14600")            # not loopback: still not 0.0.0.0
    assert far.address[0] != "0.0.0.0"
    told = open_link(f"udpout:127.0.0.1:{board.address[1]}?bind=127.0.0.1")
    assert told.address[0] == "127.0.0.1"
    fixed = open_link("udpin:127.0.0.1:0?peer=localhost:9")
    assert fixed.peer == ("127.0.0.1", 9) and fixed.fixed_peer and not fixed.may_pin(0.0)
    fixed.close()
    with pytest.raises(ValueError, match="only option"):
        open_link("udpin:127.0.0.1:0?bind=127.0.0.1")
    tr = open_transport(TransportSettings(protocol="serial"), link=link)
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other.bind(("127.0.0.1", 0))
    from halo_ros.hardware.protocols.serialframe import SerialCodec
    frame = SerialCodec().encode(Heartbeat(ROLE_BOARD, 0))
    other.sendto(frame, link.address)
    time.sleep(0.05)
    assert tr.receive(0.1) == [] and tr.stats.foreign_peer == 1
    board.sock.sendto(frame, link.address)
    assert _collect(tr, lambda ms: ms != [], timeout=2.0) == [Heartbeat(ROLE_BOARD, 0)]
    for x in (other, ):
        x.close()
    for x in (board, far, told, tr):
        x.close()


# ---------------------------------------------------------------- thread and process modes

def test_thread_mode_over_udp_starts_and_stops_cleanly():
    before = threading.active_count()
    with make_emulator("mavlink", "udpin:127.0.0.1:0") as emu:
        port = emu.transport.link.address[1]
        bridge = open_transport(TransportSettings(url=f"udpout:127.0.0.1:{port}"))
        bridge.send(Heartbeat(ROLE_BRIDGE, 0))
        got = _collect(bridge, lambda ms: any(isinstance(m, JointState) for m in ms)
                       and any(isinstance(m, Heartbeat) for m in ms))
        bridge.close()
    assert any(isinstance(m, Heartbeat) and m.role == ROLE_BOARD for m in got)
    assert threading.active_count() <= before


def _collect(transport, done, timeout: float = 10.0) -> list:
    got: list = []
    end = time.monotonic() + timeout
    while not done(got) and time.monotonic() < end:
        got.extend(transport.receive(0.05))
    return got


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "halo_ros.sim.emulator", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _stop(proc: subprocess.Popen) -> tuple[int, str, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        out, err = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return proc.returncode, out, err


def test_process_mode_mavlink_udp():
    port = _free_udp_port()
    proc = _start(["--url", f"udpin:127.0.0.1:{port}", "--command-timeout", "5"])
    bridge = open_transport(TransportSettings(url=f"udpout:127.0.0.1:{port}"))
    try:
        def talk(ms):
            bridge.send(Heartbeat(ROLE_BRIDGE, 0))
            bridge.send(MotorCommand((0.0,) * 8))
            return any(isinstance(m, BoardStatus) and m.flags & FLAG_ESC_ARMED for m in ms)

        got = _collect(bridge, talk, timeout=20.0)
        assert any(isinstance(m, JointState) for m in got), got[:5]
        for _ in range(5):
            bridge.send(MotorCommand((0.5,) * 8))
        time.sleep(0.2)
    finally:
        bridge.close()
        code, out, err = _stop(proc)
    assert code == 0, err
    accepted = int(out.split("accepted")[1].split()[0])
    assert accepted >= 5 and "udp 127.0.0.1" in out


def test_process_mode_serial_pty(tmp_path):
    link = tmp_path / "board"
    proc = _start(["--transport", "serial", "--pty", str(link)])
    try:
        end = time.monotonic() + 20
        while not link.is_symlink() and time.monotonic() < end and proc.poll() is None:
            time.sleep(0.05)
        assert link.is_symlink(), proc.stderr.read() if proc.poll() is not None else ""
        bridge = open_transport(TransportSettings(protocol="serial", url=f"{link}:921600"))
        got = _collect(bridge, lambda ms: any(isinstance(m, Heartbeat) for m in ms)
                       and any(isinstance(m, JointState) for m in ms))
        bridge.close()
        assert any(isinstance(m, Heartbeat) and m.role == ROLE_BOARD for m in got)
    finally:
        code, _, err = _stop(proc)
    assert code == 0, err
    assert not os.path.lexists(link)  # the emulator removes its link on exit
