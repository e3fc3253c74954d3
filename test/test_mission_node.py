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
    """Odom (100 Hz) and joint_states are polled at each 25 Hz step: the newest sample is
    read, stamped with the step's time, its base_link velocity rotated into world (yaw 90 deg:
    +x body is +y world); a NaN or non-unit newest sample is refused and the previous one
    stays; no new sample leaves the observation as it was."""
    import math
    import threading
    from types import SimpleNamespace

    import numpy as np
    from nav_msgs.msg import Odometry
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    from halo_ros.nodes.interfaces import joint_names
    from halo_ros.nodes.mission import MissionNode
    from halo_ros.planning.mission_core import MissionObs
    from halo_ros.tools.cdr import joint_state_view, odometry_view

    def odom(x: float, qz: float, qw: float, vx: float):
        m = Odometry()
        m.pose.pose.position.x, m.pose.pose.position.z = x, 1.0
        m.pose.pose.orientation.z, m.pose.pose.orientation.w = qz, qw
        m.twist.twist.linear.x = vx
        return odometry_view(serialize_message(m))

    names = joint_names(8)
    joints = joint_state_view(serialize_message(JointState(name=names, position=[0.1] * 8)))
    waiting = {"odom": [], "joints": []}
    node = SimpleNamespace(
        lock=threading.Lock(), obs=MissionObs(), names=names,
        _odom_in=SimpleNamespace(take=lambda: waiting["odom"].pop() if waiting["odom"] else None),
        _joints_in=SimpleNamespace(
            take=lambda: waiting["joints"].pop() if waiting["joints"] else None))
    node._read_odom = lambda msg, now: MissionNode._read_odom(node, msg, now)

    s = math.sqrt(0.5)
    waiting["odom"].append(odom(1.5, s, s, 2.0))
    waiting["joints"].append(joints)
    MissionNode._take_inputs(node, 5.0)
    assert node.obs.odom_time == 5.0 and node.obs.joints_time == 5.0
    assert node.obs.position.tolist() == [1.5, 0.0, 1.0]
    np.testing.assert_allclose(node.obs.velocity, [0.0, 2.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(node.obs.q, [0.1] * 8)
    for bad in (odom(math.nan, s, s, 2.0), odom(2.5, 2 * s, 2 * s, 2.0)):   # NaN, |q| = 2
        waiting["odom"].append(bad)
        MissionNode._take_inputs(node, 5.04)
        assert node.obs.odom_time == 5.0 and node.obs.position.tolist() == [1.5, 0.0, 1.0]
    MissionNode._take_inputs(node, 5.08)                         # nothing new: unchanged
    assert node.obs.odom_time == 5.0 and node.obs.joints_time == 5.0


def test_two_missions_in_the_graph_both_refuse_to_start(ros):
    """A ``mission/start`` request reaches every server of the service: without the refusal two
    mission nodes (one started twice) both start and both fly the robot, with interleaved
    targets. Each refuses while the other is in the graph, with one line naming it; inputs are
    fresh, so nothing else stands in the way."""
    import math

    from nav_msgs.msg import Odometry
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState

    from halo_ros.nodes.mission import MissionNode

    missions = [ros.add(MissionNode(context=ros.context, parameter_overrides=[
        Parameter("config_file", value=str(CONFIG))])) for _ in range(2)]
    user = ros.node("operator")
    odom_pub = itf.publisher(user, "odom")
    joints_pub = itf.publisher(user, "joint_states")

    def sensors():
        m = Odometry()
        m.header.frame_id, m.child_frame_id = "world", "base_link"
        m.pose.pose.orientation.w = 1.0
        odom_pub.publish(m)
        joints_pub.publish(JointState(name=itf.joint_names(8), position=[math.pi / 4] * 8))

    user.create_timer(0.02, sensors)
    assert ros.spin_until(lambda: all(m.obs.odom_time is not None and m.obs.joints_time is not None
                                      for m in missions), 20.0)
    answer = ros.call(itf.client(user, "mission/start"), Trigger.Request(), timeout=30.0)
    assert answer is not None and answer.success is False, answer
    assert answer.message == ("refused: another node named /mission is in the graph (2 in all): "
                              "one mission per robot")
    assert not any(m.core.running for m in missions)


def test_setpoints_and_outlines_are_stamped_in_the_controllers_world_frame(ros, tmp_path):
    """The flight controller refuses a target_pose in any frame but its ``world_frame``: with
    ``flight_controller.world_frame: map`` the mission's setpoints and outlines say ``map``,
    and that controller takes the setpoint (a ``world`` one it refuses)."""
    import numpy as np
    import yaml
    from rclpy.parameter import Parameter

    from halo_ros.core.config import load_config
    from halo_ros.core.flight_core import FlightCore, FlightParams
    from halo_ros.core.params import build
    from halo_ros.nodes.mission import MissionNode

    data = yaml.safe_load(CONFIG.read_text())
    data["flight_controller"] = {"ros__parameters": {"world_frame": "map"}}
    path = tmp_path / "halo.yaml"
    path.write_text(yaml.safe_dump(data))
    node = ros.add(MissionNode(context=ros.context, parameter_overrides=[
        Parameter("config_file", value=str(path))]))
    stamp = node.get_clock().now().to_msg()
    target = node._setpoint_msg(stamp, [1.0, 2.0, 1.0], 0.5)
    outline = node._outline_msg(stamp, np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]), 0.05)
    assert (target.header.frame_id, outline.header.frame_id) == ("map", "map")
    assert [round(pt.z, 9) for pt in outline.polygon.points] == [0.05] * 3
    config = load_config(path)
    fc = FlightCore(config.robot, build(FlightParams, config.node_params("flight_controller"),
                                        "flight_controller"))
    q = target.pose.orientation
    quat = np.array([q.x, q.y, q.z, q.w])
    p = target.pose.position
    assert fc.target(1.0, None, np.array([p.x, p.y, p.z]), quat, target.header.frame_id) == ""
    assert "frame" in fc.target(1.0, None, np.array([p.x, p.y, p.z]), quat, "world")


def test_outlines_and_grasp_poses_in_another_frame_are_dropped(ros):
    """The mission flies to the grasp pose in world coordinates: a grasp pose or an outline in
    the frame of a table (the form optimizer answers in the outline's frame) is not taken for
    a world one; the same in ``world`` is."""
    from geometry_msgs.msg import PolygonStamped, PoseStamped
    from rclpy.parameter import Parameter

    from halo_ros.nodes.mission import MissionNode

    node = ros.add(MissionNode(context=ros.context, parameter_overrides=[
        Parameter("config_file", value=str(CONFIG))]))
    stamp = node.get_clock().now().to_msg()
    for frame in ("table", "world"):
        pose = itf.pose_stamped(stamp, frame, [1.4, 0.2, 0.3], [0.0, 0.0, 0.0, 1.0])
        outline = itf.polygon(stamp, frame, [(0.0, 0.0, 0.05), (1.0, 0.0, 0.05),
                                             (1.0, 1.0, 0.05)])
        assert isinstance(pose, PoseStamped) and isinstance(outline, PolygonStamped)
        node._on_grasp_pose(pose)
        node._on_outline(outline)
        taken = (node.obs.grasp_pose is not None, node.obs.outline is not None)
        assert taken == ((False, False) if frame == "table" else (True, True)), frame
    assert node.obs.grasp_pose[1].tolist() == [1.4, 0.2, 0.3]
    assert node.obs.outline[1].shape == (3, 2) and abs(node.obs.outline[2] - 0.05) < 1e-6
