"""mocap_bridge over real DDS: PoseStamped (and pose-only Odometry) in, odom with the
filter's twist out; the simulator's pose-only output feeds it. The numbers are the core's
(test_mocap_filter); these check the wiring."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytestmark = pytest.mark.xdist_group("processes")

pytest.importorskip("rclpy")

from halo_ros.core.mocap_filter import MocapEstimate, MocapFilter


def make_bridge(ros, config_path, **params):
    from rclpy.parameter import Parameter

    from halo_ros.nodes.mocap_bridge import MocapBridge

    values = {"config_file": str(config_path), **params}
    return ros.add(MocapBridge(context=ros.context, parameter_overrides=[
        Parameter(k, value=v) for k, v in values.items()]))


def _time(t: float):
    from builtin_interfaces.msg import Time

    ns = round(t * 1e9)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def poses(n: int, v: np.ndarray, yaw_rate: float) -> list[tuple[float, np.ndarray, np.ndarray]]:
    out = []
    for k in range(n):
        t = 100.0 + 0.01 * k
        yaw = yaw_rate * 0.01 * k
        out.append((t, np.array([0.0, 0.0, 1.0]) + v * 0.01 * k,
                    np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])))
    return out


def test_pose_stamped_in_odom_with_the_filters_twist_out(ros, config_path):
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Odometry

    from halo_ros.nodes.interfaces import TOPICS, pose_stamped

    bridge = make_bridge(ros, config_path, mocap_topic="/vrpn_mocap/halo/pose")
    drv = ros.node("driver")
    pub = drv.create_publisher(PoseStamped, "/vrpn_mocap/halo/pose", 10)
    odom = ros.subscribe(drv, Odometry, "odom", TOPICS["odom"].sub_qos())
    assert ros.spin_until(lambda: pub.get_subscription_count() >= 1, 30.0)
    v, yaw_rate = np.array([0.5, -0.2, 0.1]), 0.4
    samples = poses(40, v, yaw_rate)
    wrong = pose_stamped(_time(99.0), "map", [0, 0, 0], [0, 0, 0, 1])  # refused: frame
    pub.publish(wrong)
    assert ros.spin_until(lambda: bridge.core.wrong_frame == 1, 10.0)
    for k, (t, p, q) in enumerate(samples):  # one at a time: the input is best-effort
        pub.publish(pose_stamped(_time(t), "world", p, q))
        assert ros.spin_until(lambda k=k: bridge.core.filter.counts["accepted"] == k + 1, 10.0)
    assert ros.spin_until(lambda: len(odom) == len(samples) - 1, 30.0), len(odom)
    ref = MocapFilter()
    want: dict[float, MocapEstimate] = {}
    for t, p, q in samples:
        e = ref.update(t, p, q)
        if e is not None:
            want[round(t, 6)] = e
    for msg in odom.msgs:
        t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        e = want[round(t, 6)]  # the input's stamp
        assert (msg.header.frame_id, msg.child_frame_id) == ("world", "base_link")
        tw = msg.twist.twist
        np.testing.assert_allclose([tw.linear.x, tw.linear.y, tw.linear.z], e.linear, atol=1e-9)
        np.testing.assert_allclose([tw.angular.x, tw.angular.y, tw.angular.z], e.angular,
                                   atol=1e-9)
    last = odom.last.twist.twist
    assert last.angular.z == pytest.approx(yaw_rate, abs=1e-6)
    assert math.hypot(last.linear.x, last.linear.y) == pytest.approx(math.hypot(v[0], v[1]),
                                                                      abs=1e-6)
    assert bridge.core.wrong_frame == 1
    status = bridge.core.diagnostics(0.0)[0]
    assert status.name == "input" and status.values["wrong_frame"] == 1


def test_the_simulator_publishes_poses_only_and_the_bridge_makes_odom(ros, config_path):
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Odometry
    from rclpy.parameter import Parameter

    from halo_ros.nodes.interfaces import TOPICS
    from halo_ros.nodes.simulator import Simulator

    sim = ros.add(Simulator(context=ros.context, parameter_overrides=[
        Parameter("config_file", value=str(config_path)),
        Parameter("mavlink_url", value="udpin:127.0.0.1:0"),
        Parameter("mocap_output", value="pose")]))
    make_bridge(ros, config_path)
    drv = ros.node("driver")
    pose = ros.subscribe(drv, PoseStamped, "mocap/pose", TOPICS["mocap/pose"].sub_qos())
    odom = ros.subscribe(drv, Odometry, "odom", TOPICS["odom"].sub_qos())

    def t(m) -> float:
        return m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec

    # 1.5 s of odom: the plant settles onto its ground contact in the first tenths of a second
    assert ros.spin_until(lambda: len(odom) >= 20 and t(odom.last) - t(odom.msgs[0]) >= 1.5,
                          60.0), (len(pose), len(odom))
    assert sim.odom_pub.topic_name == "/mocap/pose"
    stamps = {(m.header.stamp.sec, m.header.stamp.nanosec) for m in pose.msgs}
    assert (odom.last.header.stamp.sec, odom.last.header.stamp.nanosec) in stamps
    # resting on the ground: the median speed of the last 10 odom twists (finite differences
    # of poses with the simulator's mocap noise; in this one-process test the poses come in
    # bursts with gaps of up to 1.5 s, so a single twist can carry a settling step)
    speeds = sorted(math.sqrt(v.x ** 2 + v.y ** 2 + v.z ** 2)
                    for v in (m.twist.twist.linear for m in odom.msgs[-10:]))
    assert speeds[5] < 0.1, speeds


def test_diagnostics_is_absolute_and_each_status_named_with_a_hardware_id(ros, config_path):
    from diagnostic_msgs.msg import DiagnosticArray

    from halo_ros.core.interface_spec import TOPICS

    assert TOPICS["diagnostics"].name == "/diagnostics"
    assert TOPICS["diagnostics"].path == "/diagnostics"
    bridge = make_bridge(ros, config_path, diagnostics_rate=20.0)
    assert bridge.diag_pub.topic_name == "/diagnostics"
    drv = ros.node("monitor", namespace="/elsewhere")  # a namespaced reader: the absolute name
    got = ros.subscribe(drv, DiagnosticArray, "/diagnostics")
    assert ros.spin_until(lambda: len(got) >= 1, 30.0)
    st = got.last.status[0]
    assert st.name == "mocap_bridge: input" and st.hardware_id
    assert st.level == bytes([3])  # STALE: no pose yet
