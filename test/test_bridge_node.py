"""hardware_bridge over real DDS: a few smoke tests (the behaviour and every deadline are tested
on the core with a fake clock in test_bridge.py). They wait for events and never assert a
wall-clock duration tighter than 5x its nominal value.
"""

from __future__ import annotations

import math
import os
import struct
import time
from pathlib import Path

import numpy as np
import pytest

#: One worker runs the tests of the group 'processes_b' in turn (see .ci/run-tests.sh): at most two
#: process/DDS tests run at once, one per group.
pytestmark = pytest.mark.xdist_group("processes_b")

pytest.importorskip("rclpy")

from harness import node_process, start_process, stop_process, wait_process

from halo_ros.core.model import RobotModel
from halo_ros.hardware.bridge import ThrustCurve
from halo_ros.hardware.protocols.messages import FLAG_ESC_ARMED
from halo_ros.planning.planner import project_to_closed
from halo_ros.sim.emulator import make_emulator

ROOT = Path(__file__).resolve().parent.parent
ENV = {"PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", ""))
                                     if p)}
NAMES = [f"joint{i}" for i in range(1, 9)]
CURVE = ThrustCurve()
MODEL = RobotModel()
#: A burst of a second publisher's rotor_thrusts the bridge must take (and refuse) whole.
THRUST_BURST = 5


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


@pytest.fixture(params=["mavlink", "serial"])
def rig(request, ros, tmp_path, config_path):
    """``make(**params) -> (bridge node, emulator)``; everything is torn down afterwards."""
    from rclpy.parameter import Parameter

    from halo_ros.nodes.hardware_bridge import HardwareBridge

    made = []

    def make(emu_key: str = "", **params):
        if request.param == "mavlink":
            emu = make_emulator("mavlink", "udpin:127.0.0.1:0", signing_key=emu_key)
            link = {"transport": "mavlink",
                    "mavlink_url": f"udpout:127.0.0.1:{emu.transport.link.address[1]}"}
        else:
            emu = make_emulator("serial", pty=str(tmp_path / f"board{len(made)}"))
            link = {"transport": "serial", "serial_port": str(tmp_path / f"board{len(made)}")}
        emu.start()
        overrides = [Parameter(k, value=v) for k, v in
                     {"config_file": str(config_path), **link, **params}.items()]
        node = HardwareBridge(context=ros.context, parameter_overrides=overrides)
        made.append((node, emu))
        ros.add(node)
        return node, emu

    yield make
    for node, emu in made:
        if node.runner is not None:
            node.runner.stop()
        emu.stop()


class Driver:
    """Test-side node: arm state, thrusts, joint targets, grippers, collectors."""

    def __init__(self, ros) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Bool, Float64MultiArray, UInt8MultiArray

        from halo_ros.nodes import interfaces as itf

        self.ros = ros
        self.node = ros.node("driver")
        self.armed = itf.publisher(self.node, "flight_controller/armed")
        self.thrust = itf.publisher(self.node, "rotor_thrusts")
        self.targets = itf.publisher(self.node, "joint_targets")
        self.grip_cmd = itf.publisher(self.node, "grippers/command")
        self.grip_set = itf.client(self.node, "grippers/set")
        self.joint_states = ros.subscribe(self.node, JointState, "joint_states")
        self.grippers = ros.subscribe(self.node, UInt8MultiArray, "grippers/state")
        self.diagnostics = ros.subscribe(self.node, DiagnosticArray, "diagnostics")
        from sensor_msgs.msg import BatteryState
        self.battery = ros.subscribe(self.node, BatteryState, "battery")
        self.Bool, self.F64, self.JS, self.U8 = Bool, Float64MultiArray, JointState, \
            UInt8MultiArray

    def arm(self, value: bool) -> None:
        self.armed.publish(self.Bool(data=value))

    def send_thrust(self, values) -> None:
        self.thrust.publish(self.F64(data=[float(v) for v in values]))

    def send_targets(self, q) -> None:
        self.targets.publish(self.JS(name=NAMES, position=[float(v) for v in q]))

    def set_grippers(self, on: bool):
        from std_srvs.srv import SetBool

        assert self.grip_set.wait_for_service(timeout_sec=10.0)
        return self.ros.call(self.grip_set, SetBool.Request(data=on))

    def value(self, name: str, key: str):
        for arr in reversed(self.diagnostics.msgs):
            for st in arr.status:
                if st.name == f"hardware_bridge: {name}":
                    return {kv.key: kv.value for kv in st.values}.get(key)
        return None


def test_commands_targets_grippers_and_feedback_over_dds(ros, rig):
    node, emu = rig(diagnostics_rate=5.0)
    d = Driver(ros)
    d.arm(True)
    assert ros.spin_until(lambda: node.core.link_up and emu.esc_armed
                          and bool((node.core.board_flags or 0) & FLAG_ESC_ARMED), 15.0)
    thrust = [1.0, 2.0, 4.0, 6.0, 8.0, 12.0, 16.5, 30.0]
    expected = tuple(f32(u) for u in CURVE.command(thrust))

    def board_has_it() -> bool:
        d.send_thrust(thrust)
        last = emu.last_command()
        return last is not None and last.commands == expected and last.accepted

    assert ros.spin_until(board_has_it, 10.0)
    # the pack from the ESC telemetry: the emulator's 25.2 V less 0.01 ohm x the summed current
    assert ros.spin_until(lambda: d.battery.last is not None and d.battery.last.current > 50.0,
                          10.0)
    b = d.battery.last
    assert b.voltage == pytest.approx(25.2 - 0.01 * b.current, abs=1e-4) and b.present
    assert math.isnan(b.percentage) and b.header.stamp.sec > 0
    target = project_to_closed(MODEL, MODEL.regular_polygon() + np.r_[0.05, -0.05, [0.0] * 6])
    d.send_targets(target)
    assert ros.spin_until(lambda: d.joint_states.last is not None and
                          abs(d.joint_states.last.position[0] - target[0]) < 0.01, 10.0)
    js = d.joint_states.last
    assert list(js.name) == NAMES and len(js.velocity) == 8 and js.header.stamp.sec > 0
    d.send_targets([1e300] + list(target[1:]))        # refused at the gate, counted
    assert ros.spin_until(lambda: d.value("commands", "joint_targets_out_of_range") == "1",
                          10.0)
    reply = d.set_grippers(True)
    assert reply.success, reply.message
    assert ros.spin_until(lambda: d.grippers.last is not None
                          and bytes(d.grippers.last.data) == b"\x01" * 8, 10.0)
    d.grip_cmd.publish(d.U8(data=bytes([1, 0, 1, 0, 1, 0, 1])))   # 7 values: refused
    d.grip_cmd.publish(d.U8(data=bytes([1, 0] * 4)))
    assert ros.spin_until(lambda: bytes(d.grippers.last.data) == bytes([1, 0] * 4), 10.0)
    assert ros.spin_until(lambda: d.value("grippers", "gripper_requests_refused") == "1", 10.0)
    assert ros.spin_until(lambda: d.value("grippers", "state") == "1 0 1 0 1 0 1 0", 10.0)
    assert d.value("link", "link") == "up" and d.value("link", "dropped") == "0"


@pytest.mark.slow
@pytest.mark.parametrize("rig", ["mavlink"], indirect=True)  # signing is a MAVLink feature
def test_signing_key_parameter(ros, rig):
    node, _ = rig(emu_key="shared secret", signing_key="shared secret")
    assert ros.spin_until(lambda: node.core.link_up, 10.0)
    bad, bad_emu = rig(emu_key="shared secret", signing_key="wrong")
    ros.spin_for(1.5)
    assert not bad.core.link_up                       # cannot complete the heartbeat exchange
    assert bad_emu.transport.stats.foreign_peer > 0 and bad.transport.stats.rx_frames == 0


# ---------------------------------------------------------------- as processes

def test_unsafe_safe_command_is_a_one_line_config_error():
    code, _, err = wait_process(start_process(
        ["-m", "halo_ros.nodes.hardware_bridge", "--ros-args", "-p", "safe_command:=1.0"],
        **ENV), timeout=60.0)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("config error: hardware_bridge.safe_command: 1 gives 16.5 N")


def _default_port_busy(err: str) -> None:
    if "Address already in use" in err or "cannot open the board link" in err:
        pytest.skip("default port 14600 busy (another run uses the defaults)")


@pytest.mark.slow  # covered by test_simulator_and_bridge_on_defaults_switch_the_magnets
def test_defaults_find_each_other(ros):
    """`hardware_bridge` and `python -m halo_ros.sim.emulator`, both without arguments."""
    from sensor_msgs.msg import JointState

    with node_process(["-m", "halo_ros.sim.emulator"], **ENV) as emu:
        end = time.monotonic() + 20
        while emu.poll() is None and time.monotonic() < end:
            if "halo board emulator:" in emu.stdout.readline():
                break
        if emu.poll() is not None:
            err = emu.stderr.read()
            _default_port_busy(err)
            pytest.fail(err)
        with node_process(["-m", "halo_ros.nodes.hardware_bridge"], **ENV) as bridge:
            listener = ros.node("listener")
            js = ros.subscribe(listener, JointState, "joint_states")
            assert ros.spin_until(lambda: len(js) >= 5, 30.0), \
                stop_process(bridge)[2] if bridge.poll() is not None else "no joint_states"
            assert list(js.last.name) == NAMES
            code, _, err = stop_process(bridge)
            assert code == 0 and "Traceback" not in err, err
        stop_process(emu)


@pytest.mark.slow
def test_simulator_and_bridge_on_defaults_switch_the_magnets(ros):
    """``simulator`` + ``hardware_bridge`` on defaults: ``grippers/set true`` turns every
    magnet on, seen on ``grippers/state`` (the 0.1 s latency is asserted on the fake clock in
    test_bridge.py; here only that it happens)."""
    from std_msgs.msg import UInt8MultiArray
    from std_srvs.srv import SetBool

    from halo_ros.nodes import interfaces as itf

    with node_process(["-m", "halo_ros.nodes.simulator"], **ENV) as sim, \
            node_process(["-m", "halo_ros.nodes.hardware_bridge"], **ENV) as bridge:
        n = ros.node("operator")
        state = ros.subscribe(n, UInt8MultiArray, "grippers/state")
        client = itf.client(n, "grippers/set")
        if not ros.spin_until(lambda: len(state) > 0, 60.0):
            for p in (sim, bridge):
                if p.poll() is not None:
                    _default_port_busy(p.stderr.read())
            pytest.fail("no grippers/state from the bridge")
        assert bytes(state.last.data) == b"\x00" * 8
        assert client.wait_for_service(timeout_sec=10.0)
        reply = ros.call(client, SetBool.Request(data=True))
        assert reply.success, reply.message
        assert ros.spin_until(lambda: bytes(state.last.data) == b"\x01" * 8, 10.0)
        for p in (bridge, sim):
            code, _, err = stop_process(p)
            assert code == 0 and "Traceback" not in err, err


@pytest.mark.slow
def test_link_lost_and_back_are_logged_once_each(ros):
    """The bridge as its own process: the board's heartbeat stops, then comes back; its log
    has one 'lost' and one 'back' line (waits for the events, no timing asserted)."""
    from diagnostic_msgs.msg import DiagnosticArray

    emu = make_emulator("mavlink", "udpin:127.0.0.1:0")
    emu.start()
    url = f"udpout:127.0.0.1:{emu.transport.link.address[1]}"
    listener = ros.node("listener")
    diag = ros.subscribe(listener, DiagnosticArray, "diagnostics")

    def link_is(state: str) -> bool:
        for arr in reversed(diag.msgs[-5:]):
            for st in arr.status:
                if st.name == "hardware_bridge: link":
                    return {kv.key: kv.value for kv in st.values}.get("link") == state
        return False

    try:
        with node_process(["-m", "halo_ros.nodes.hardware_bridge", "--ros-args", "-p",
                           f"mavlink_url:={url}", "-p", "heartbeat_timeout:=1.5", "-p",
                           "diagnostics_rate:=10.0"], **ENV) as bridge:
            assert ros.spin_until(lambda: link_is("up"), 30.0)
            emu.heartbeat_enabled = False
            assert ros.spin_until(lambda: link_is("down"), 30.0)
            emu.heartbeat_enabled = True
            assert ros.spin_until(lambda: link_is("up"), 30.0)
            code, out, err = stop_process(bridge)
    finally:
        emu.stop()
    log = out + err
    assert code == 0 and "Traceback" not in log, log
    assert log.count("board link lost: no board heartbeat for 1.5 s") == 1, log
    assert log.count("board link back after") == 1 and log.count("board link up") == 1, log


def test_each_message_comes_with_its_publishers_gid(ros):
    """Two publishers of one topic in one process (one participant: their GIDs share the
    12-byte prefix): each message is handed over with the GID the graph lists for its own
    publisher."""
    from std_msgs.msg import Bool

    from halo_ros.nodes import interfaces as itf
    from halo_ros.nodes import sender

    got: list[tuple[bool, str]] = []
    listener = ros.node("gid_listener")
    sub = sender.subscription(listener, "flight_controller/armed",
                              lambda m, gid: got.append((m.data, gid)))
    ros.on_close(sub.destroy)
    pubs = [itf.publisher(ros.node(n), "flight_controller/armed") for n in ("pub_a", "pub_b")]
    assert ros.spin_until(lambda: sub.get_publisher_count() == 2, 10.0)
    graph = {i.node_name: bytes(i.endpoint_gid).hex()
             for i in listener.get_publishers_info_by_topic(sub.topic_name)}
    for k, pub in enumerate(pubs):
        pub.publish(Bool(data=bool(k)))
        assert ros.spin_until(lambda k=k: len(got) == k + 1, 10.0)
    assert got == [(False, graph["pub_a"]), (True, graph["pub_b"])]
    assert graph["pub_a"] != graph["pub_b"] and graph["pub_a"][:24] == graph["pub_b"][:24]


def _driver_flying(ros, rig):
    """The bridge armed by Driver ``d`` (node /driver), A's tagged thrusts reaching the board:
    (node, emu, d, a_commands, events) with ``a_commands()`` sending one thrust message and
    saying whether the board has A's command, ``events`` the bridge's logged lines."""
    from std_msgs.msg import MultiArrayDimension, MultiArrayLayout

    from halo_ros.hardware.bridge import thrust_tag

    node, emu = rig(diagnostics_rate=5.0)
    events: list[str] = []
    log = node.runner.on_event
    node.runner.on_event = lambda e: (events.append(e.text), log(e))
    d = Driver(ros)
    layout = MultiArrayLayout(dim=[MultiArrayDimension(
        label=thrust_tag("/driver", "aaaa0001"), size=8, stride=8)])
    thrust = [8.0] * 8
    expected = tuple(f32(u) for u in CURVE.command(thrust))

    def a_commands() -> bool:
        d.thrust.publish(d.F64(layout=layout, data=thrust))
        last = emu.last_command()
        return last is not None and last.commands == expected and last.accepted

    assert ros.spin_until(lambda: node.core.link_up and emu.esc_armed, 15.0)
    d.arm(True)
    assert ros.spin_until(lambda: node.core.armed, 10.0)
    assert ros.spin_until(a_commands, 10.0)
    assert node.core.lock.source.node == "/driver"
    return node, emu, d, a_commands, events


@pytest.mark.parametrize("rig", ["mavlink"], indirect=True)  # the rule is about the graph
def test_a_second_command_publisher_cannot_disarm_or_command_the_first(ros, rig):
    """Over DDS: driver A arms and sends thrusts; a second node then publishes armed=false and
    a burst of five zero-thrust messages (none pushes another out of the bridge's queue). Each
    one is refused and counted (one log line per foreign publisher), the bridge stays armed on
    A's command."""
    from halo_ros.nodes import interfaces as itf

    node, _, d, a_commands, events = _driver_flying(ros, rig)
    lock = node.core.lock
    other = ros.node("second_controller")
    armed_b = itf.publisher(other, "flight_controller/armed")
    thrust_b = itf.publisher(other, "rotor_thrusts")
    assert ros.spin_until(lambda: armed_b.get_subscription_count() > 0
                          and thrust_b.get_subscription_count() > 0, 10.0)
    armed_b.publish(d.Bool(data=False))
    assert ros.spin_until(lambda: lock.armed_refused == 1, 10.0)
    assert node.core.armed and ros.spin_until(a_commands, 10.0)
    for _ in range(THRUST_BURST):  # a burst: each is queued, none pushes another out
        thrust_b.publish(d.F64(data=[0.0] * 8))
    assert ros.spin_until(lambda: lock.thrusts_refused == THRUST_BURST, 10.0), \
        lock.thrusts_refused
    assert node.core.armed and ros.spin_until(a_commands, 10.0)
    assert ros.spin_until(lambda: d.value("commands", "thrusts_refused_foreign")
                          == str(THRUST_BURST), 10.0)
    assert d.value("commands", "armed_refused_foreign") == "1"
    assert lock.armed_refused == 1 and lock.source.node == "/driver"
    foreign = [e for e in events if "/second_controller" in e]
    assert len(foreign) == 2, events      # its armed and its rotor_thrusts publisher
    assert all("refused" in e and "following /driver" in e for e in foreign), foreign


@pytest.mark.parametrize("rig", ["mavlink"], indirect=True)
def test_a_disarm_whose_publisher_left_before_it_was_taken_is_refused(ros, rig):
    """A third node publishes armed=false and is gone before the bridge takes the message (as
    ``ros2 topic pub --once`` may be): the graph then shows only A, yet the message is refused
    by its own GID; the bridge stays armed and A keeps commanding."""
    from halo_ros.nodes import interfaces as itf

    node, _, d, a_commands, _ = _driver_flying(ros, rig)
    for k in range(3):
        other = ros.node(f"gone_{k}")
        pub = itf.publisher(other, "flight_controller/armed")
        end = time.monotonic() + 10.0
        while pub.get_subscription_count() == 0 and time.monotonic() < end:
            time.sleep(0.001)     # not spinning: the bridge takes nothing meanwhile
        pub.publish(d.Bool(data=False))
        ros.executor.remove_node(other)
        other.destroy_node()
        assert [e.node for e in node.armed_publishers()] == ["/driver"]
        assert ros.spin_until(lambda k=k: node.core.lock.armed_refused == k + 1, 10.0), \
            "the message was not taken"
        assert node.core.armed and ros.spin_until(a_commands, 10.0)


@pytest.mark.parametrize("rig", ["mavlink"], indirect=True)
def test_two_flight_controllers_started_together_exactly_one_is_followed(ros, rig, config_path):
    """Two ``flight_controller`` processes (nodes /fc_a and /fc_b) start at once: the bridge
    locks on exactly one, logs one warning line about the other and refuses its arm state."""
    node, _ = rig()
    events: list[tuple[str, str]] = []
    log = node.runner.on_event
    node.runner.on_event = lambda e: (events.append((e.level, e.text)), log(e))
    args = ["-m", "halo_ros.nodes.flight_controller", "--ros-args",
            "-p", f"config_file:={config_path}", "-r"]
    with node_process([*args, "__node:=fc_a"], **ENV) as fa, \
            node_process([*args, "__node:=fc_b"], **ENV) as fb:
        lock = node.core.lock
        # the other is refused by its GID at once; its node name follows from a later look at
        # the graph (discovery may name it after its first message)
        ok = ros.spin_until(lambda: lock.source is not None and len(lock.foreign) == 1
                            and lock.foreign[0].known
                            and any("second publisher" in t or "refused" in t
                                    for _, t in events), 60.0)
        procs = [stop_process(p) for p in (fa, fb)]
    assert ok, (events, procs)
    names = {lock.source.node, lock.foreign[0].node}
    assert names == {"/fc_a", "/fc_b"}, names
    other = lock.foreign[0]
    about_other = [(lv, t) for lv, t in events if other.gid in t]
    assert len(about_other) == 1 and about_other[0][0] == "warn", events
    assert f"following {lock.source.describe()} only" in about_other[0][1]
    assert not node.core.armed


@pytest.mark.slow
def test_imu_from_the_simulated_board_over_dds(ros, config_path):
    """In the slow set while an intermittent defect is open: about one run in six, the
    wall-clock emulator with the world behind it delivers the IMU at a third of its rate (stamps
    7.5 ms apart) or far fewer samples; alone it passes in ~3 s.
    The board emulator with the simulator's world behind it (its IMU at 400 Hz, wall clock
    from 0) and hardware_bridge in-process over MAVLink: ``imu`` arrives in ``base_link`` with
    REP 145's "no orientation" and the configured covariances, standing still (+g on z)."""
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Imu

    from halo_ros.core.config import load_config
    from halo_ros.hardware.bridge import BridgeParams
    from halo_ros.hardware.transport import open_transport
    from halo_ros.nodes.hardware_bridge import HardwareBridge
    from halo_ros.sim.emulator import BoardEmulator, EmulatorParams, board_settings
    from halo_ros.sim.world import world_from_config

    cfg = load_config(config_path)
    t0 = time.monotonic()
    board = open_transport(board_settings("mavlink", "udpin:127.0.0.1:0"))
    emu = BoardEmulator(board, EmulatorParams.from_robot(cfg.robot),
                        model=world_from_config(cfg), clock=lambda: time.monotonic() - t0)
    emu.start()
    url = f"udpout:127.0.0.1:{board.link.address[1]}"
    node = HardwareBridge(context=ros.context, parameter_overrides=[
        Parameter("config_file", value=str(config_path)), Parameter("mavlink_url", value=url)])
    ros.add(node)
    try:
        listener = ros.node("imu_listener")
        imu = ros.subscribe(listener, Imu, "imu")
        assert ros.spin_until(lambda: len(imu) >= 400, 60.0), f"{len(imu)} imu messages"
    finally:
        node.runner.stop()
        emu.stop()
    m = imu.last
    p = BridgeParams()
    assert m.header.frame_id == "base_link"
    assert m.orientation_covariance[0] == -1.0
    assert m.angular_velocity_covariance[0] == m.angular_velocity_covariance[8] == \
        pytest.approx(p.imu_gyro_noise ** 2)
    assert m.linear_acceleration_covariance[4] == pytest.approx(p.imu_accel_noise ** 2)
    acc_z = np.array([x.linear_acceleration.z for x in imu.msgs[-200:]])
    assert abs(acc_z.mean() - 9.80665) < 0.05
    stamps = np.array([x.header.stamp.sec + 1e-9 * x.header.stamp.nanosec for x in imu.msgs])
    assert np.median(np.diff(stamps)) == pytest.approx(0.0025, abs=1e-4)  # the board's 400 Hz
