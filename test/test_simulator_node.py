"""simulator node over real DDS: a few smoke tests (the behaviour is tested on the core).

Waits for events only; no wall-clock duration is asserted.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np
import pytest

#: One worker runs the tests of the group 'processes_b' in turn (see .ci/run-tests.sh): at most two
#: process/DDS tests run at once, one per group.
pytestmark = pytest.mark.xdist_group("processes_b")

pytest.importorskip("rclpy")

from harness import start_process, stop_process

ROOT = Path(__file__).resolve().parent.parent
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


def stamp(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def test_odom_and_object_flow_on_the_node_clock(ros, config_path):
    from geometry_msgs.msg import PolygonStamped
    from nav_msgs.msg import Odometry
    from std_msgs.msg import Bool

    from halo_ros.nodes.interfaces import LATCHED_QOS

    sim, _ = make_sim(ros, config_path)
    drv = ros.node("driver")
    odom = ros.subscribe(drv, Odometry, "odom")
    obj = ros.subscribe(drv, PolygonStamped, "simulator/object")
    grasped = ros.subscribe(drv, Bool, "simulator/grasped", LATCHED_QOS)
    assert ros.spin_until(lambda: len(odom) >= 20 and len(obj) >= 1 and len(grasped), 60.0), \
        f"odom {len(odom)}, object {len(obj)}, simulated {sim.world.time:.2f} s"
    o = odom.last
    assert (o.header.frame_id, o.child_frame_id) == ("world", "base_link")
    assert abs(o.pose.pose.position.z) < 0.01  # on the ground, mocap noise 0.5 mm
    assert o.pose.covariance[0] == pytest.approx(0.0005 ** 2)
    st = np.array([stamp(m) for m in odom.msgs])
    assert np.all(np.diff(st) > 0)
    d = np.diff(st) / 0.01  # captures on the 100 Hz grid of simulated time
    assert np.allclose(d, np.round(d), atol=0.21)
    now = drv.get_clock().now().nanoseconds * 1e-9
    assert now - 60.0 < st[-1] <= now  # node-clock (wall) stamps, captured before receipt
    assert len(obj.last.polygon.points) >= 3 and obj.last.header.frame_id == "world"
    assert grasped.last.data is False
    # magnets on away from the object (through the board model, as the bridge would): no grasp
    sim.world.apply_gripper_command(np.ones(8, dtype=bool), sim.world.time)
    assert ros.spin_until(lambda: sim.world.status()["magnets_on"] == 8, 10.0)
    assert not sim.world.object.grasped and grasped.last.data is False


def test_ground_truth_flows_while_an_injected_odom_loss_stops_odom(ros, config_path):
    from nav_msgs.msg import Odometry
    from std_msgs.msg import String

    from halo_ros.nodes.interfaces import LATCHED_QOS

    sim, _ = make_sim(ros, config_path, fault_odom_loss=[0.5, 0.0])
    drv = ros.node("driver")
    odom = ros.subscribe(drv, Odometry, "odom")
    truth = ros.subscribe(drv, Odometry, "simulator/ground_truth")
    faults = ros.subscribe(drv, String, "simulator/faults", LATCHED_QOS)
    assert ros.spin_until(lambda: len(faults) >= 1 and len(truth) >= 100, 60.0), \
        f"faults {len(faults)}, ground truth {len(truth)}, simulated {sim.world.time:.2f} s"
    assert faults.last.data == "fault: odom loss at 0.50 s for good"
    n_odom = len(odom)
    assert ros.spin_until(lambda: len(truth) >= 150, 60.0)
    assert len(odom) == n_odom  # no odom since the loss, the ground truth goes on
    t0 = sim._t0_ns * 1e-9
    assert all(stamp(m) - t0 < 0.5 for m in odom.msgs)
    assert stamp(truth.last) - t0 > 1.0
    m = truth.last
    assert (m.header.frame_id, m.child_frame_id) == ("world", "base_link")
    assert abs(m.pose.pose.position.z) < 1e-3 and m.pose.covariance[0] == 0.0


def test_clock_source_drives_a_sim_time_node(ros, config_path):
    """publish_clock: /clock advances from 0, odom stamps follow it, a use_sim_time node sees
    that time; real_time_factor is a run-time parameter (validated)."""
    from nav_msgs.msg import Odometry
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock

    sim, _ = make_sim(ros, config_path, publish_clock=True, object_sample="", sync_timeout=0.5)
    listener = ros.node("listener",
                        parameter_overrides=[Parameter("use_sim_time", value=True)])
    clock = ros.subscribe(listener, Clock, "/clock")
    odom = ros.subscribe(listener, Odometry, "odom")
    assert ros.spin_until(lambda: len(clock) >= 50 and len(odom) >= 20, 30.0)
    c = np.array([m.clock.sec + m.clock.nanosec * 1e-9 for m in clock.msgs])
    assert np.all(np.diff(c) > 0) and c[-1] < 120.0  # simulated time since the start
    h = 1.0 / sim.params.value.clock_rate
    steps = np.diff(c) / h  # one /clock per step (a keep-last queue may drop some)
    assert np.allclose(steps, np.round(steps), atol=1e-3)
    s = np.array([stamp(m) for m in odom.msgs])
    assert np.all(np.diff(s) > 0) and 0.0 <= s[0] and s[-1] <= sim.world.time + 1e-9
    assert abs(s[-1] - c[-1]) < 1.0
    assert ros.spin_until(lambda: listener.get_clock().now().nanoseconds > 0, 10.0)
    seen = listener.get_clock().now().nanoseconds * 1e-9
    assert 0.0 < seen <= sim.world.time + 1e-9 and seen < 120.0  # sim time, not the epoch
    assert sim.get_clock().now().nanoseconds * 1e-9 < 120.0  # the simulator is on it too
    ok = sim.set_parameters([Parameter("real_time_factor", value=2.0)])[0]
    bad = sim.set_parameters([Parameter("real_time_factor", value=-1.0)])[0]
    fixed = sim.set_parameters([Parameter("clock_rate", value=100.0)])[0]
    assert ok.successful and sim.params.value.real_time_factor == 2.0
    assert not bad.successful and "real_time_factor" in bad.reason
    assert not fixed.successful and "clock_rate" in fixed.reason
    t0 = sim.world.time
    assert ros.spin_until(lambda: sim.world.time > t0 + 0.5, 30.0)  # still running

    # the clock gate: a controller whose wrench_cmd stays at one stamp holds the clock (no
    # step beyond) until sync_timeout lets it go; then the world runs on
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import WrenchStamped

    gate = sim.clock_gate
    assert gate.enabled and gate.lead == pytest.approx(0.008)
    assert gate.leads["joint_states"] == pytest.approx(0.008 + 0.01)  # one feedback period more
    ctl = ros.node("lagging_controller")
    pub = ctl.create_publisher(WrenchStamped, "wrench_cmd", 10)
    late = WrenchStamped()
    s0 = sim.world.time
    late.header.stamp = Time(sec=int(s0), nanosec=int((s0 % 1.0) * 1e9))

    def heard() -> bool:
        if "wrench_cmd" not in gate.streams:
            pub.publish(late)  # best-effort subscription: repeat until one is taken
        return "wrench_cmd" in gate.streams

    assert ros.spin_until(heard, 30.0)
    held: list[float] = []

    def released() -> bool:
        st = gate.streams["wrench_cmd"]
        if st.releases == 0 and st.held:
            held.append(sim.world.time)
        return st.releases >= 1

    assert ros.spin_until(released, 30.0)
    assert len(held) >= 2, held
    assert max(held) - min(held) <= 2 * h + 1e-9, (min(held), max(held))  # held still
    assert gate.t - s0 > gate.lead  # held at a step the stamp trails by more than the lead
    t1 = sim.world.time
    assert ros.spin_until(lambda: sim.world.time > t1 + 0.1, 30.0)  # let go: runs on


@pytest.mark.slow  # the defaults also meet in the bridge node magnet test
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
