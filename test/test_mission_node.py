"""The mission executable over DDS (run_node's single-threaded executor): its services answer,
its timers follow ``/clock`` under use_sim_time, SIGINT stops it with exit code 0.

The mission's behaviour is asserted on MissionCore (test_mission_core.py); here only the
process's answers are waited for, with bounds far above the nominal.
"""

from pathlib import Path

import pytest

#: One worker runs the tests of the group 'processes' in turn (see .ci/run-tests.sh).
pytestmark = pytest.mark.xdist_group("processes")

pytest.importorskip("rclpy")

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from harness import node_process, stop_process
from rosgraph_msgs.msg import Clock
from std_srvs.srv import Trigger

from halo_ros.nodes import interfaces as itf

CONFIG = Path(__file__).resolve().parent.parent / "config" / "halo.yaml"
#: s of simulated time the test's /clock starts at (far from the wall clock's epoch seconds).
SIM_START = 1000.0


def mission(*params: str):
    args = ["-m", "halo_ros.nodes.mission", "--ros-args", "-p", f"config_file:={CONFIG}"]
    for p in params:
        args += ["-p", p]
    return node_process(args)


def test_the_executable_answers_mission_start_with_the_refusal_and_stops_on_sigint(ros):
    with mission() as proc:
        user = ros.node("operator")
        answer = ros.call(itf.client(user, "mission/start"), Trigger.Request(), timeout=60.0)
        assert answer is not None, "mission/start unanswered"
        assert answer.success is False
        assert "odom is stale or missing" in answer.message  # no odom: refused, with the reason
        again = ros.call(itf.client(user, "mission/abort"), Trigger.Request(), timeout=60.0)
        assert again is not None, "mission/abort unanswered"
        code, _out, err = stop_process(proc)
    assert code == 0, err
    assert "mission/start: refused" in err


def test_the_executable_on_sim_time_stamps_its_diagnostics_with_the_clock(ros):
    with mission("use_sim_time:=true") as proc:
        user = ros.node("sim_clock")
        diags = ros.subscribe(user, DiagnosticArray, "diagnostics")
        pub_clock = user.create_publisher(Clock, "/clock", 10)
        sim = {"t": SIM_START}

        def tick():  # 10 ms of simulated time per 10 ms of wall time
            sim["t"] += 0.01
            sec = int(sim["t"])
            pub_clock.publish(Clock(clock=Time(sec=sec, nanosec=int((sim["t"] - sec) * 1e9))))

        user.create_timer(0.01, tick)
        # the diagnostics timer (1 s of the node clock) fires only as /clock moves
        assert ros.spin_until(lambda: len(diags) >= 2, 60.0), "no diagnostics on sim time"
        stamps = [m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in diags.msgs]
        assert min(stamps) >= SIM_START and max(stamps) <= sim["t"] + 1e-6
        code, _out, err = stop_process(proc)
    assert code == 0, err


def test_the_newest_valid_odom_reaches_the_step_rotated_into_world():
    """100 Hz odom is kept raw and read once per step: the newest finite unit-quaternion
    sample wins (a NaN or a non-unit one after it is refused, not kept), its base_link
    velocity rotated into world (yaw 90 deg: +x body is +y world)."""
    import math
    import threading
    from types import SimpleNamespace

    import numpy as np
    from nav_msgs.msg import Odometry
    from rclpy.serialization import serialize_message

    from halo_ros.nodes.mission import MissionNode
    from halo_ros.planning.mission_core import MissionObs
    from halo_ros.tools.cdr import odometry_view

    t = [5.0]
    clock = SimpleNamespace(now=lambda: SimpleNamespace(nanoseconds=round(t[0] * 1e9)))
    node = SimpleNamespace(lock=threading.Lock(), _odom=None, obs=MissionObs(),
                           get_clock=lambda: clock)

    def odom(x: float, qz: float, qw: float, vx: float):
        m = Odometry()
        m.pose.pose.position.x, m.pose.pose.position.z = x, 1.0
        m.pose.pose.orientation.z, m.pose.pose.orientation.w = qz, qw
        m.twist.twist.linear.x = vx
        return odometry_view(serialize_message(m))

    s = math.sqrt(0.5)
    MissionNode._on_odom(node, odom(0.5, 0.0, 1.0, 0.0))
    t[0] = 5.01
    MissionNode._on_odom(node, odom(1.5, s, s, 2.0))           # the newest valid one
    t[0] = 5.02
    MissionNode._on_odom(node, odom(math.nan, s, s, 2.0))      # refused
    MissionNode._on_odom(node, odom(2.5, 2 * s, 2 * s, 2.0))   # |q| = 2: refused
    assert node.obs.odom_time is None                          # nothing read before the step
    MissionNode._take_odom(node)
    assert node.obs.odom_time == pytest.approx(5.01)
    assert node.obs.position.tolist() == [1.5, 0.0, 1.0]
    np.testing.assert_allclose(node.obs.velocity, [0.0, 2.0, 0.0], atol=1e-12)
    assert node._odom is None
