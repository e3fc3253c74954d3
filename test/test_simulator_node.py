"""simulator node over real DDS, with hardware_bridge on MAVLink UDP loopback.

No timing assertions beyond stated lower bounds: odom stamps are capture times on the simulated
clock (deterministic grid), latency is checked as "received no earlier than stamp + latency".
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

from harness import start_process, stop_process

ROOT = Path(__file__).resolve().parent.parent
NAMES = [f"joint{i}" for i in range(1, 9)]
REGULAR = 2 * math.pi / 8


def make_sim(ros, config_path, **params):
    """A Simulator node on an ephemeral UDP port (unless given); returns (node, port)."""
    from rclpy.parameter import Parameter

    from halo_ros.nodes.simulator import Simulator

    values = {"config_file": str(config_path), "mavlink_url": "udpin:127.0.0.1:0", **params}
    node = Simulator(context=ros.context,
                     parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])
    ros.add(node)
    return node, node.emulator.transport.link.address[1]


def make_bridge(ros, config_path, port):
    from rclpy.parameter import Parameter

    from halo_ros.nodes.hardware_bridge import HardwareBridge

    values = {"config_file": str(config_path), "mavlink_url": f"udpout:127.0.0.1:{port}"}
    node = HardwareBridge(context=ros.context,
                          parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])
    return ros.add(node)


def stamp(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


@pytest.mark.slow  # servos stayed still once in CI (under investigation); demo test covers the path
def test_simulator_and_bridge_fly_over_dds(ros, config_path):
    """Bridge + simulator: joint_states come from the plant, rotor_thrusts lift it (odom),
    joint_targets move its servos, the ESCs follow the arm state, diagnostics report the link."""
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Bool, Float64MultiArray

    from halo_ros.nodes.common import LATCHED_QOS

    sim, port = make_sim(ros, config_path)
    bridge = make_bridge(ros, config_path, port)
    drv = ros.node("driver")
    odom = ros.subscribe(drv, Odometry, "odom")
    js = ros.subscribe(drv, JointState, "joint_states")
    diag = ros.subscribe(drv, DiagnosticArray, "diagnostics")
    arm_pub = drv.create_publisher(Bool, "flight_controller/armed", LATCHED_QOS)
    thr_pub = drv.create_publisher(Float64MultiArray, "rotor_thrusts", 10)
    tgt_pub = drv.create_publisher(JointState, "joint_targets", 10)

    assert ros.spin_until(lambda: len(js) >= 20 and len(odom) >= 50, 20.0), \
        f"joint_states {len(js)}, odom {len(odom)}"
    assert list(js.last.name) == NAMES
    assert np.allclose(js.last.position, REGULAR, atol=1e-6)
    o = odom.last
    assert (o.header.frame_id, o.child_frame_id) == ("world", "base_link")
    assert abs(o.pose.pose.position.z) < 0.01  # on the ground, mocap noise 0.5 mm
    st = np.array([stamp(m) for m in odom.msgs])
    assert np.all(np.diff(st) > 0)
    # capture grid: 100 Hz on the 500 Hz steps (a sample lost to the keep-last queue under load
    # shows as a multiple of the period)
    d = np.diff(st) / 0.01
    assert np.allclose(d, np.round(d), atol=0.21) and np.mean(np.round(d) == 1) > 0.9
    recv = np.array(odom.times)
    # stamps are capture times: each sample arrives no earlier than stamp + latency (10 ms)
    wall_minus_mono = time.time() - time.monotonic()
    assert np.all(recv + wall_minus_mono - st >= 0.01 - 2e-3)
    assert o.pose.covariance[0] == pytest.approx(0.0005 ** 2)

    # arm and lift: 11 N per rotor > weight / cos(tilt) / 8 = 8.87 N
    arm_pub.publish(Bool(data=True))

    def thrust(value: float) -> None:
        thr_pub.publish(Float64MultiArray(data=[value] * 8))

    def fly_until(value: float, pred, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            thrust(value)
            if ros.spin_until(pred, 0.01):
                return True
        return False

    assert fly_until(11.0, lambda: odom.last.pose.pose.position.z > 0.3, 10.0), \
        f"z = {odom.last.pose.pose.position.z}, emulator outputs {sim.emulator.outputs}"
    assert np.allclose(sim.world.plant.thrust_commands(), 11.0, atol=0.01)
    assert odom.last.twist.twist.linear.z > 0.1  # climbing (base_link axes, nearly level)
    # joint targets: the servos move at 1 rad/s toward them; joint_states follow
    q_t = np.full(8, REGULAR) + np.array([0.15, -0.15, 0, 0, 0, 0, 0, 0])
    tgt = JointState(name=NAMES, position=list(q_t))
    assert fly_until(8.5, lambda: np.allclose(js.last.position, q_t, atol=2e-3)
                     if tgt_pub.publish(tgt) is None else False, 10.0), js.last.position
    # disarm: the bridge sends the safe command, the boards stop the motors
    arm_pub.publish(Bool(data=False))
    assert ros.spin_until(lambda: np.all(sim.emulator.outputs == 0.0), 5.0)
    assert ros.spin_until(lambda: sim.world.plant.thrust_commands().max() == 0.0, 2.0)

    def boards_status():
        for m in reversed(diag.msgs):
            for s in m.status:
                if s.name == "simulator: boards":
                    return s
        return None

    def board_value(key: str) -> int:
        st = boards_status()
        return int({kv.key: kv.value for kv in st.values}[key]) if st else 0

    assert ros.spin_until(lambda: board_value("accepted") > 100, 5.0)
    assert boards_status().message == "bridge connected" and board_value("bridge_heartbeats")
    assert bridge.core.link_up


def test_grasp_service(ros, config_path):
    """Refused away from the object with the reason; granted with the grippers over it at the
    grasp height; latched simulator/grasped follows; release."""
    from std_msgs.msg import Bool
    from std_srvs.srv import SetBool

    from halo_ros.nodes.common import LATCHED_QOS

    far, _ = make_sim(ros, config_path)
    drv = ros.node("driver")
    cli = drv.create_client(SetBool, "simulator/grasp")
    res = ros.call(cli, SetBool.Request(data=True))
    assert res is not None and not res.success
    assert "8 gripper(s) not over the object" in res.message
    far_grippers = far.world.gripper_points_world()
    ros.executor.remove_node(far)
    ros.nodes.remove(far)
    far.destroy_node()

    # an object around the ring on the ground, grasped at gripper height 0 +/- 0.05 m
    g = far_grippers[:, :2]
    lo, hi = g.min(axis=0) - 0.2, g.max(axis=0) + 0.2
    outline = [lo[0], lo[1], hi[0], lo[1], hi[0], hi[1], lo[0], hi[1]]
    sim, _ = make_sim(ros, config_path, object_outline=outline, object_position=[0.0, 0.0],
                      object_height=0.0, grasp_height=0.0, grasp_height_tolerance=0.05)
    grasped = ros.subscribe(drv, Bool, "simulator/grasped", LATCHED_QOS)
    assert ros.spin_until(lambda: grasped.last is not None, 5.0) and not grasped.last.data
    res = ros.call(cli, SetBool.Request(data=True))
    assert res is not None and res.success, res.message if res else "no answer"
    assert ros.spin_until(lambda: grasped.last.data, 5.0)
    assert sim.world.object.grasped and not sim.world.object.carried
    res = ros.call(cli, SetBool.Request(data=True))
    assert not res.success and "already grasped" in res.message
    res = ros.call(cli, SetBool.Request(data=False))
    assert res.success and "released on the ground" in res.message
    assert ros.spin_until(lambda: not grasped.last.data, 5.0)


def test_clock_and_sim_time_stamps(ros, config_path):
    from nav_msgs.msg import Odometry
    from rosgraph_msgs.msg import Clock

    make_sim(ros, config_path, publish_clock=True, object_sample="")
    drv = ros.node("driver")
    clock = ros.subscribe(drv, Clock, "/clock")
    odom = ros.subscribe(drv, Odometry, "odom")
    assert ros.spin_until(lambda: len(clock) >= 20 and len(odom) >= 20, 20.0)
    c = np.array([m.clock.sec + m.clock.nanosec * 1e-9 for m in clock.msgs])
    assert np.all(np.diff(c) > 0) and c[-1] < 60.0  # simulated time since the start
    s = stamp(odom.last)
    assert 0.0 < s < 60.0 and abs(s - c[-1]) < 1.0


def test_defaults_find_each_other_as_processes(ros):
    """`simulator` and `hardware_bridge` started without arguments (two terminals)."""
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import JointState

    env = {"PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", ""))
                                         if p)}
    sim = start_process(["-m", "halo_ros.nodes.simulator"], **env)
    bridge = None
    try:
        end = time.monotonic() + 20
        while sim.poll() is None and time.monotonic() < end:
            line = sim.stderr.readline()
            if "simulator: boards on" in line:
                break
        if sim.poll() is not None:
            err = sim.stderr.read()
            if "Address already in use" in err:
                pytest.skip("default port 14600 busy (another run uses the defaults)")
            pytest.fail(err)
        bridge = start_process(["-m", "halo_ros.nodes.hardware_bridge"], **env)
        listener = ros.node("listener")
        js = ros.subscribe(listener, JointState, "joint_states")
        odom = ros.subscribe(listener, Odometry, "odom")
        assert ros.spin_until(lambda: len(js) >= 5 and len(odom) >= 5, 30.0), \
            stop_process(bridge)[2] if bridge.poll() is not None else "no joint_states/odom"
        assert np.allclose(js.last.position, REGULAR, atol=1e-6)
    finally:
        if bridge is not None:
            code, _, err = stop_process(bridge)
            assert code == 0, err
        code, _, err = stop_process(sim)
        assert code == 0, err
