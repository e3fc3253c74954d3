"""The launch-free harness itself: real DDS traffic between two nodes, bounded spin, teardown."""

import os
import threading

import pytest

#: One worker runs the tests of the group 'processes' in turn (see .ci/run-tests.sh): at most two
#: process/DDS tests run at once, one per group.
pytestmark = pytest.mark.xdist_group("processes")

pytest.importorskip("rclpy")


def test_environment_is_isolated():
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert 0 < int(os.environ["ROS_DOMAIN_ID"]) <= 101


def test_diagnostics_round_trip_between_nodes(ros):
    """A node publishes diagnostics built by halo_ros.nodes.common; another receives them."""
    from diagnostic_msgs.msg import DiagnosticArray

    from halo_ros.nodes.common import WARN, diagnostic_array, diagnostic_status

    pub_node = ros.node("talker")
    sub_node = ros.node("listener")
    got = ros.subscribe(sub_node, DiagnosticArray, "diagnostics")
    pub = pub_node.create_publisher(DiagnosticArray, "diagnostics", 10)

    def send():
        st = diagnostic_status(pub_node, WARN, "saturated", {"rate_hz": 199.5, "count": 3})
        pub.publish(diagnostic_array(pub_node, [st]))

    pub_node.create_timer(0.02, send)
    assert ros.spin_until(lambda: len(got) >= 3, timeout=10.0)
    st = got.last.status[0]
    assert st.name == "talker: status" and st.level == WARN
    assert {kv.key: kv.value for kv in st.values} == {"rate_hz": "199.5", "count": "3"}


def test_spin_until_is_bounded(ros):
    import time

    ros.node("idle")
    t0 = time.monotonic()
    assert ros.spin_until(lambda: False, timeout=0.3) is False
    assert 0.3 <= time.monotonic() - t0 < 2.0


def test_no_threads_left_after_context_shutdown(ros_context):
    from harness import RosHarness

    before = threading.active_count()
    h = RosHarness(ros_context)
    h.node("short_lived")
    h.spin_for(0.1)
    h.close()
    assert h.nodes == []
    assert threading.active_count() <= before


def test_node_time_reads_the_node_clock_also_under_sim_time(ros):
    """``node_time`` (through ``clock_reader``) is the node clock: the wall clock within a
    millisecond, and exactly the ``/clock`` time once the clock follows it; a clock without
    rclpy's handle falls back to ``now()``."""
    import time
    from types import SimpleNamespace

    from rclpy.time import Time

    from halo_ros.nodes.common import clock_reader, node_time

    node = ros.node("clocked")
    assert abs(node_time(node) - time.time()) < 1e-3
    clock = node.get_clock()
    clock._set_ros_time_is_active(True)
    clock.set_ros_time_override(Time(seconds=12, nanoseconds=345_000_000))
    assert node_time(node) == 12.345 == node.get_clock().now().nanoseconds * 1e-9
    clock.set_ros_time_override(Time(seconds=13))
    assert node_time(node) == 13.0
    fake = SimpleNamespace(get_clock=lambda: SimpleNamespace(
        now=lambda: SimpleNamespace(nanoseconds=2_500_000_000)))
    assert clock_reader(fake)() == 2.5 == node_time(fake)
