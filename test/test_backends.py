"""Hardware backends behind the bridge's gates, the codec registry, Dynamixel servos in the loop.

The registries are the one switch (every user's choices come from them); the bridge core keeps
its gates in front of every backend (a refused joint target never reaches the Dynamixel bus);
the lock-step flies the mission with the Dynamixel bus on the in-process SDK port (7/7
figures); a servo overload in flight withholds joint_states and the flight controller's
failsafe lands; an unknown or duplicated id is refused at start; a bus whose pty is closed is
reported.
"""

from __future__ import annotations

import os
import time
from dataclasses import replace

import numpy as np
import pytest
from test_lockstep import quick_settings

from halo_ros.core.config import ConfigError, RobotParams, load_config
from halo_ros.core.status import ERROR, OK
from halo_ros.hardware.backends import (
    GRIPPER_BACKENDS,
    MOTOR_BACKENDS,
    SERVO_BACKENDS,
    GripperBackend,
    MotorBackend,
    ServoBackend,
    make_backends,
)
from halo_ros.hardware.backends.halo_board import BOARD_COMMAND_TIMEOUT
from halo_ros.hardware.bridge import BridgeCore, BridgeParams, FeedbackOut
from halo_ros.hardware.protocols.base import CodecStats
from halo_ros.hardware.protocols.messages import (
    FLAG_ESC_ARMED,
    FLAG_SERVO_FAULT,
    ROLE_BOARD,
    Heartbeat,
    JointState,
    JointTargets,
    MotorCommand,
)
from halo_ros.hardware.protocols.registry import CODECS, PROTOCOLS, codec_class
from halo_ros.hardware.transport import LinkError, TransportSettings, make_codec
from halo_ros.planning import mission_core as M
from halo_ros.sim import emulator as emu_mod
from halo_ros.sim.dynamixel_bus import DynamixelPtyServer, EmulatedBus, InProcessPort
from halo_ros.sim.emulator import EmulatorParams
from halo_ros.sim.world import SimulatorParams

pytest.importorskip("dynamixel_sdk")

ROBOT = RobotParams()
OCTAGON = (2 * np.pi / 8,) * 8


# --- the registries ---------------------------------------------------------------------------

def test_one_codec_registry_feeds_every_protocol_choice():
    from halo_ros.core.params import specs

    assert PROTOCOLS == tuple(CODECS) == ("mavlink", "serial")
    assert specs(BridgeParams)["transport"].choices == PROTOCOLS
    assert specs(SimulatorParams)["transport"].choices == PROTOCOLS
    for name in PROTOCOLS:
        codec = make_codec(TransportSettings(protocol=name))
        assert isinstance(codec, codec_class(name))
        assert isinstance(codec.stats, CodecStats)
    with pytest.raises(LinkError, match=r"unknown protocol 'can' \(mavlink \| serial\)"):
        make_codec(TransportSettings(protocol="can"))
    # the serial-port protocol maps to the serial device, the other to its URL
    assert BridgeParams(transport="serial").transport_settings(8).url == \
        "serial:/tmp/halo_board:921600"
    assert BridgeParams().transport_settings(8).url == BridgeParams().mavlink_url
    with pytest.raises(SystemExit) as exc:     # the emulator's --transport takes PROTOCOLS
        emu_mod.main(["--transport", "can"])
    assert exc.value.code == 2
    assert EmulatorParams().command_timeout == BOARD_COMMAND_TIMEOUT


def test_backend_registries_feed_the_bridge_and_simulator_choices():
    from halo_ros.core.params import specs

    sp = specs(BridgeParams)
    assert sp["servo_backend"].choices == tuple(SERVO_BACKENDS) == ("halo_board", "dynamixel")
    assert sp["motor_backend"].choices == tuple(MOTOR_BACKENDS) == ("halo_board",)
    assert sp["gripper_backend"].choices == tuple(GRIPPER_BACKENDS) == ("halo_board",)
    assert specs(SimulatorParams)["servo_bus"].choices == tuple(SERVO_BACKENDS)
    b = make_backends(BridgeParams(), ROBOT)
    assert isinstance(b.servos, ServoBackend) and isinstance(b.motors, MotorBackend)
    assert isinstance(b.grippers, GripperBackend)
    assert b.names() == {"servos": "halo_board", "motors": "halo_board",
                         "grippers": "halo_board"}
    assert b.motors.command_timeout == BOARD_COMMAND_TIMEOUT
    with pytest.raises(ConfigError, match="servo_backend: unknown backend 'can'"):
        make_backends(replace(BridgeParams(), servo_backend="can"), ROBOT)


def test_the_keepalive_must_beat_the_motor_watchdog():
    BridgeCore(BridgeParams(keepalive_period=0.29))
    with pytest.raises(ConfigError, match=r"keepalive_period: 0.3 s is not shorter than the "
                                          r"halo_board motors' watchdog \(0.3 s\)"):
        BridgeCore(BridgeParams(keepalive_period=0.3))


def test_a_board_servo_fault_flag_withholds_joint_states_and_is_reported():
    core = BridgeCore(BridgeParams())
    core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED), 0.0)
    out, _ = core.on_message(JointState(1000, OCTAGON, (0.0,) * 8), 0.01)
    assert isinstance(out, FeedbackOut)
    core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED | FLAG_SERVO_FAULT), 0.02)
    out, _ = core.on_message(JointState(2000, OCTAGON, (0.0,) * 8), 0.03)
    assert out is None and core.c.joint_states_withheld_servo_fault == 1
    assert core.c.servo_fault_onsets == 1
    texts = [e.text for e in core.take_events()]
    assert any(t.startswith("servo fault: the link board reports a servo fault") for t in texts)
    st = {s.name: s for s in core.diagnostics(0.04, CodecStats(), 0, 0.0, 0.0, "x")}
    assert st["servos"].level == ERROR
    core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED), 0.05)
    out, _ = core.on_message(JointState(3000, OCTAGON, (0.0,) * 8), 0.06)
    assert isinstance(out, FeedbackOut)


# --- the Dynamixel backend on the in-process port --------------------------------------------

def dxl_core(sections=None, bus_ids=range(1, 9), **params):
    """A bridge core with Dynamixel servos on an in-process emulated bus at the octagon."""
    bus = EmulatedBus.of(list(bus_ids), positions=[OCTAGON[0]] * len(bus_ids))
    port = InProcessPort(bus)
    bp = BridgeParams(servo_backend="dynamixel", **params)
    core = BridgeCore(bp, 0.0, ROBOT, backends=make_backends(bp, ROBOT, sections or {}, port))
    return core, bus, port


def cycle(core, port, now):
    port.set_time(now)
    return core.on_servo_reading(core.servos.cycle(now, core.armed), now)


def test_dynamixel_behind_the_gates_refused_targets_never_reach_the_bus():
    core, bus, port = dxl_core()
    core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED), 0.0)
    fb = cycle(core, port, 0.0)
    assert isinstance(fb, FeedbackOut)
    assert fb.positions == pytest.approx(OCTAGON, abs=1e-3)
    # with Dynamixel servos, a board JointState does not speak for them: ignored, counted
    out, _ = core.on_message(JointState(1000, OCTAGON, (0.0,) * 8), 0.001)
    assert out is None and core.c.joint_states_board_ignored == 1
    names = [f"joint{i + 1}" for i in range(8)]
    assert core.on_joint_targets(names, list(OCTAGON), 0.01)
    open_ring = list(OCTAGON)
    open_ring[0] += 0.05
    assert not core.on_joint_targets(names, open_ring, 0.02)   # the closure gate
    assert not core.on_joint_targets(names, [np.nan] * 8, 0.03)
    msgs = []
    t = 0.0
    for _ in range(30):
        t += 0.01
        msgs += core.tick(t)
        cycle(core, port, t)
    # the setpoint went to the bus, never to the board
    assert not any(isinstance(m, JointTargets) for m in msgs)
    assert any(isinstance(m, MotorCommand) for m in msgs)   # the motors still on the board
    goal = [bus.servo(i).get("goal_position") for i in range(1, 9)]
    assert max(abs(g - 2048 - OCTAGON[0] / (2 * np.pi / 4096)) for g in goal) <= 1
    assert core.servo_state == "running" and core.c.joint_states_passed >= 30
    st = {s.name: s for s in core.diagnostics(t, CodecStats(), 0, 0.0, 0.0, "x")}
    assert st["servos"].level == OK and st["servos"].values["backend"] == "dynamixel"


def test_an_unknown_id_is_refused_at_start_and_reported():
    core, bus, port = dxl_core({"dynamixel": {"ids": [1, 2, 3, 4, 5, 6, 7, 9]}})
    assert cycle(core, port, 0.0) is None
    assert core.servo_state == "refused" and core.c.servo_readings_unusable == 1
    texts = [e.text for e in core.take_events()]
    assert any("servo id 9 (joint 8) does not answer a ping" in t for t in texts), texts
    st = {s.name: s for s in core.diagnostics(0.0, CodecStats(), 0, 0.0, 0.0, "x")}
    assert st["servos"].level == ERROR and "does not answer" in st["servos"].message
    assert all(bus.servo(i).get("torque_enable") == 0 for i in range(1, 9))  # nothing moved


def test_a_duplicated_id_or_unknown_model_is_refused_when_the_bridge_starts():
    with pytest.raises(ConfigError, match=r"dynamixel.ids: duplicated servo id\(s\) \[3\]"):
        dxl_core({"dynamixel": {"ids": [1, 2, 3, 3, 5, 6, 7, 8]}})
    with pytest.raises(ConfigError, match="unknown model"):
        dxl_core({"dynamixel": {"models": ["XM999"] * 8}})
    with pytest.raises(ConfigError, match="dynamixel.ids: 7 ids for 8 joints"):
        dxl_core({"dynamixel": {"ids": [1, 2, 3, 4, 5, 6, 7], "offsets": [0.0] * 7,
                                "signs": [1] * 7, "models": ["XM430-W350"] * 7}})


def test_a_servo_that_stops_answering_is_counted_and_reported():
    core, bus, port = dxl_core()
    t = 0.0
    assert cycle(core, port, t) is not None
    bus.servo(5).silent = True
    outs = []
    for _ in range(4):
        t += 0.02
        outs.append(cycle(core, port, t))
    assert outs == [None] * 4                          # joint 5 not read: nothing published
    assert core.c.servo_readings_incomplete == 4 and core.c.servo_not_answering_onsets == 1
    assert any(e.text == "servo of joint 5 not answering" for e in core.take_events())
    st = {s.name: s for s in core.diagnostics(t, CodecStats(), 0, 0.0, 0.0, "x")}
    assert st["servos"].level == ERROR and st["servos"].message == "joints 5 not answering"
    bus.servo(5).silent = False
    assert cycle(core, port, t + 0.02) is not None
    assert any(e.text == "servo of joint 5 answers again" for e in core.take_events())


def _cycle_in_a_thread(core, port, now):
    """One bus cycle from a new thread (as the bridge's ``bridge-servos``): (reading, the
    thread's scheduling policy after it)."""
    import threading

    out = []

    def body():
        port.set_time(now)
        out.append((core.servos.cycle(now, core.armed), os.sched_getscheduler(0)))

    t = threading.Thread(target=body)
    t.start()
    t.join()
    return out[0]


@pytest.mark.skipif(not hasattr(os, "SCHED_FIFO"), reason="no SCHED_FIFO")
def test_the_bus_thread_runs_under_sched_fifo_when_asked(monkeypatch):
    core, _, port = dxl_core()
    reading, policy = _cycle_in_a_thread(core, port, 0.0)
    assert policy == os.SCHED_OTHER and core.servos.realtime_refused == ""
    core, _, port = dxl_core({"dynamixel": {"realtime_priority": 50}})
    assert core.servos.describe().endswith(", SCHED_FIFO 50")
    if os.geteuid() == 0:
        reading, policy = _cycle_in_a_thread(core, port, 0.0)
        assert policy == os.SCHED_FIFO and core.servos.realtime_refused == ""
        assert reading.state == "waiting" and "refused" not in reading.reason
        assert os.sched_getscheduler(0) == os.SCHED_OTHER     # only that thread
    # refused (no CAP_SYS_NICE): the first reading says why, the bus runs all the same
    def deny(*_):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", deny)
    core, _, port = dxl_core({"dynamixel": {"realtime_priority": 50}})
    reading, policy = _cycle_in_a_thread(core, port, 0.0)
    assert reading.reason.endswith(
        "; SCHED_FIFO priority 50 refused: [Errno 1] Operation not permitted"), reading.reason
    assert reading.state == "waiting" and policy == os.SCHED_OTHER
    port.set_time(0.02)
    assert "refused" not in core.servos.cycle(0.02, False).reason   # said once


# --- the bus over a pty: unplugged ------------------------------------------------------------

def test_the_bus_unplugged_is_reported_and_joint_states_stop(tmp_path):
    bus = EmulatedBus.of(list(range(1, 9)), positions=[OCTAGON[0]] * 8, now=time.monotonic())
    server = DynamixelPtyServer(bus, symlink=str(tmp_path / "dxl")).start()
    try:
        bp = BridgeParams(servo_backend="dynamixel")
        core = BridgeCore(bp, 0.0, ROBOT, backends=make_backends(
            bp, ROBOT, {"dynamixel": {"port": str(tmp_path / "dxl"), "read_timeout_ms": 100.0}}))
        assert core.servos.describe().startswith(f"Dynamixel bus {tmp_path / 'dxl'} at")
        fb = core.on_servo_reading(core.servos.cycle(0.0, False), 0.0)
        assert isinstance(fb, FeedbackOut)
        server.unplug()
        fb = core.on_servo_reading(core.servos.cycle(0.05, False), 0.05)
        assert fb is None and core.servo_state == "lost"
        texts = [e.text for e in core.take_events()]
        assert any(t.startswith(f"servo bus lost: port {tmp_path / 'dxl'} failed") for t in texts)
        st = {s.name: s for s in core.diagnostics(0.6, CodecStats(), 0, 0.0, 0.0, "x")}
        assert st["servos"].level == ERROR and st["joint_states"].level != OK
    finally:
        server.unplug()


# --- Dynamixel in the lock-step loop ----------------------------------------------------------

@pytest.fixture(scope="module")
def config():
    return load_config()


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_lockstep_with_dynamixel_servos_passes_the_figures(config, tmp_path):
    from halo_ros.nodes.demo import analyse
    from halo_ros.tools.lockstep import Lockstep

    s = quick_settings(config)
    run = Lockstep(config, s.mission, bag=tmp_path / "bag", servos="dynamixel")
    res = run.run(limit=300.0)
    assert res.completed, (res.result, res.log[-10:])
    text, passed = analyse(tmp_path / "bag", tmp_path, config, s, completed=True, plots=False)
    assert passed and "RESULT: PASS (7/7 figures)" in text, text
    c = run.bridge.c
    assert run.bridge.servos.name == "dynamixel" and run.servo_bus is not None
    # every joint_states came from the bus (the board's were ignored), none lost a joint
    assert c.joint_states_passed == res.counters["joint_states"] > 0.9 * res.sim_time * 50
    assert c.joint_states_board_ignored > 0 and c.joint_states_received == 0
    assert c.servo_readings_incomplete == 0 and c.servo_fault_onsets == 0
    assert run.servo_bus.plant.targets_applied > 100
    assert run.board.joint_targets_received == 0


#: A bus fault on joint 3 in the hover: how it is planted on the lock-step bus and port, and
#: what the bridge reports.
BUS_FAULTS = {
    "overload": (lambda bus, port: bus.servo(3).set_hardware_error(1 << 5),
                 "hardware_bridge: servo fault: joint 3: overload (bit 5); joint_states withheld"),
    "unplugged": (lambda bus, port: port.unplug(),
                  "hardware_bridge: servo bus lost: port "),
    "crc_errors": (lambda bus, port: setattr(bus.servo(3), "corrupt_replies", -1),
                   "hardware_bridge: servo of joint 3 not answering"),
}


@pytest.mark.timeout(300)
@pytest.mark.parametrize("fault", tuple(BUS_FAULTS))
def test_a_servo_bus_fault_in_flight_lands_by_the_failsafe_and_is_reported(config, fault):
    """Overload on joint 3, the adapter unplugged, or joint 3 answering with CRC errors, in the
    hover: the bridge reports it and publishes no joint_states, the flight controller lands by
    its failsafe (joint_states stale) and disarms on the ground."""
    from halo_ros.tools.lockstep import Lockstep

    s = quick_settings(config)
    run = Lockstep(config, s.mission, servos="dynamixel")
    plant, report = BUS_FAULTS[fault]
    fault_at: list[float] = []
    passed_at_fault: list[int] = []

    def operator(r):
        if not fault_at and any(p == M.HOVER for _, p in r.phases):
            plant(r.servo_bus, r.servo_port)
            fault_at.append(r.now)
            passed_at_fault.append(r.bridge.c.joint_states_passed)

    res = run.run(limit=60.0, on_step=operator)
    assert fault_at
    log = "\n".join(res.log)
    assert report in log, log[-2000:]
    assert "flight_controller: failsafe land: joint_states stale" in log, log[-2000:]
    assert "failsafe landing ended" in log, log[-2000:]
    assert not run.flight.armed and not res.completed
    z = run.world.plant.base_pose()[0][2]
    assert z < 0.05                                   # on the ground
    c = run.bridge.c
    assert c.joint_states_passed <= passed_at_fault[0] + 1   # at most the cycle in progress
    if fault == "overload":
        assert c.servo_fault_onsets == 1 and c.joint_states_withheld_servo_fault > 0
    elif fault == "unplugged":
        assert run.bridge.servo_state in ("lost", "refused") and c.servo_readings_unusable > 0
    else:
        assert c.servo_not_answering_onsets == 1 and c.servo_readings_incomplete > 0


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_demo_lockstep_full_mission_with_dynamixel_servos(tmp_path, capsys):
    from halo_ros.nodes import demo

    code = demo.main(["--lockstep", "--servos", "dynamixel", "--no-plots", "-o",
                      str(tmp_path / "out")])
    text = (tmp_path / "out" / "summary.txt").read_text()
    assert code == 0 and "RESULT: PASS (7/7 figures)" in text, text
    assert "servos dynamixel" in text


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_dds_demo_with_dynamixel_servos_flies_the_whole_mission(tmp_path):
    """`demo --short --servos dynamixel`, the wall-clock DDS demo (every node its own process;
    the simulator serves the emulated bus on a pty, the bridge's Dynamixel backend drives it):
    exit 0, 7/7 figures, the joint_states from the bus (none from the board), no process left.
    Bounded only by the test's timeout."""
    import subprocess
    import sys

    from test_demo import _alive, _pids, demo_env

    from halo_ros.tools.bags import BagReader

    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "halo_ros.nodes.demo", "--short", "--servos",
                           "dynamixel", "-o", str(out)], env=demo_env(), capture_output=True,
                          text=True, timeout=850, check=False)
    logs = "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}"
                     for p in sorted((out / "logs").glob("*.log"))) if out.exists() else ""
    assert proc.returncode == 0, f"{proc.stdout}\n{proc.stderr}\n{logs}"
    summary = (out / "summary.txt").read_text()
    assert "RESULT: PASS (7/7 figures)" in summary, summary
    assert "servo bus running" in (out / "logs" / "hardware_bridge.log").read_text()
    last: dict[str, dict[str, str]] = {}
    with BagReader(out / "bag") as bag:
        for m in bag.messages(["/diagnostics"]):
            for st in bag.deserialize(m).status:
                if st.name.startswith("hardware_bridge: "):
                    last[st.name] = {kv.key: kv.value for kv in st.values}
    servos, commands = last["hardware_bridge: servos"], last["hardware_bridge: commands"]
    assert servos["backend"] == "dynamixel" and int(servos["bus_cycles"]) > 1000
    assert int(commands["joint_states_received"]) == 0  # none from the link board
    assert int(commands["joint_states_passed"]) > 1000
    assert int(commands["joint_states_board_ignored"]) > 0
    left = [name for name, pid in _pids(out).items() if _alive(pid)]
    assert not left, f"still running: {left}"
