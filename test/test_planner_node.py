"""transformation_planner over DDS (smoke): the stream flows and follows a target, a refusal is
answered in diagnostics, use_sim_time drives it, the executable honours rate_hz and SIGINT.

Behaviour and timing are asserted on PlannerCore (test_planner_core.py); here only events are
waited for, with bounds far above the nominal.
"""

from pathlib import Path

import numpy as np
import pytest

#: One worker runs the tests of the group 'processes' in turn (see .ci/run-tests.sh): at most two
#: process/DDS tests run at once, one per group.
pytestmark = pytest.mark.xdist_group("processes")

pytest.importorskip("rclpy")

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from harness import node_process, stop_process
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from halo_ros.core.config import load_config
from halo_ros.nodes.interfaces import joint_state
from halo_ros.planning.planner import key_forms

CONFIG = Path(__file__).resolve().parent.parent / "config" / "halo.yaml"
NAMES = [f"joint{i}" for i in range(1, 9)]
FORMS = dict(key_forms(load_config(CONFIG)))
OK, ERROR = DiagnosticStatus.OK, DiagnosticStatus.ERROR
STAMP0 = Time()


def statuses(diags):
    """Latest 'plan' and 'target' statuses as (level, message, values dict)."""
    out = {}
    for msg in diags.msgs:
        for st in msg.status:
            if st.name.startswith("transformation_planner: "):
                out[st.name.split(": ", 1)[1]] = (st.level, st.message,
                                                  {kv.key: kv.value for kv in st.values})
    return out


def start_planner(ros, *params):
    from halo_ros.nodes.transformation_planner import TransformationPlannerNode

    return ros.add(TransformationPlannerNode(
        context=ros.context,
        parameter_overrides=[Parameter("config_file", value=str(CONFIG)), *params]))


def test_stream_follows_a_target_and_a_refusal_is_answered(ros):
    start_planner(ros)
    user = ros.node("user")
    targets = ros.subscribe(user, JointState, "joint_targets")
    diags = ros.subscribe(user, DiagnosticArray, "diagnostics")
    pub_state = user.create_publisher(JointState, "joint_states", 10)
    pub_target = user.create_publisher(JointState, "target_form", 10)
    servo = {"q": FORMS["octagon"].copy()}  # ideal servos: the latest target is measured back
    user.create_subscription(JointState, "joint_targets",
                             lambda m: servo.update(q=np.array(m.position)), 10)
    user.create_timer(0.02, lambda: pub_state.publish(
        joint_state(NAMES[::-1], servo["q"][::-1], STAMP0)))  # by name, any order

    assert ros.spin_until(lambda: len(targets) >= 3, 60.0), "no joint_targets"
    np.testing.assert_allclose(targets.last.position, FORMS["octagon"], atol=1e-12)
    assert list(targets.last.name) == NAMES
    goal = FORMS["oval"]
    pub_target.publish(joint_state(NAMES, goal, STAMP0))
    assert ros.spin_until(
        lambda: statuses(diags).get("plan", (0, "", {}))[1] == "target reached", 120.0)
    np.testing.assert_allclose(targets.last.position, goal, atol=1e-4)

    unclosed = FORMS["octagon"] + np.array([0.1, 0, 0, 0, 0, 0, 0, 0])
    pub_target.publish(joint_state(NAMES, unclosed, STAMP0))
    assert ros.spin_until(lambda: statuses(diags).get("target", (OK,))[0] == ERROR, 60.0)
    assert "refused" in statuses(diags)["target"][1]
    assert "ring not closed" in statuses(diags)["target"][1]
    n = len(targets)
    assert ros.spin_until(lambda: len(targets) >= n + 3, 60.0)  # the held form keeps flowing
    np.testing.assert_allclose(targets.last.position, goal, atol=1e-4)


def test_use_sim_time_drives_the_stream_and_its_stamps(ros):
    start_planner(ros, Parameter("use_sim_time", value=True))
    user = ros.node("sim_clock")
    targets = ros.subscribe(user, JointState, "joint_targets")
    pub_clock = user.create_publisher(Clock, "/clock", 10)
    pub_state = user.create_publisher(JointState, "joint_states", 10)
    sim = {"t": 1000.0}

    def tick():  # 10 ms of simulated time per 10 ms timer tick, joint_states with each
        sim["t"] += 0.01
        sec = int(sim["t"])
        pub_clock.publish(Clock(clock=Time(sec=sec, nanosec=int((sim["t"] - sec) * 1e9))))
        pub_state.publish(joint_state(NAMES, FORMS["bean"], STAMP0))

    user.create_timer(0.01, tick)
    assert ros.spin_until(lambda: len(targets) >= 5, 60.0), "no joint_targets on sim time"
    stamps = [m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in targets.msgs]
    assert min(stamps) >= 1000.0 and max(stamps) <= sim["t"] + 1e-6  # the simulated clock
    np.testing.assert_allclose(targets.last.position, FORMS["bean"], atol=1e-12)


def test_executable_takes_rate_hz_refuses_a_target_and_stops_on_sigint(ros):
    with node_process(["-m", "halo_ros.nodes.transformation_planner", "--ros-args",
                       "-p", f"config_file:={CONFIG}", "-p", "rate_hz:=10.0"]) as proc:
        user = ros.node("user2")
        targets = ros.subscribe(user, JointState, "joint_targets")
        diags = ros.subscribe(user, DiagnosticArray, "diagnostics")
        pub_state = user.create_publisher(JointState, "joint_states", 10)
        pub_target = user.create_publisher(JointState, "target_form", 10)
        user.create_timer(0.02, lambda: pub_state.publish(
            joint_state(NAMES, FORMS["oval"], STAMP0)))
        assert ros.spin_until(lambda: len(targets) >= 10, 60.0), "no joint_targets"
        bad = FORMS["oval"].copy()
        bad[0] = 1.7
        pub_target.publish(joint_state(NAMES, bad, STAMP0))
        assert ros.spin_until(
            lambda: "outside" in statuses(diags).get("target", (0, ""))[1], 60.0)
        # The period on the planner's own stamps: 0.1 s at rate_hz 10 (the default would be
        # 0.05 s); a loaded machine only makes it later, never shorter.
        stamps = [m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in targets.msgs]
        assert 0.08 <= float(np.median(np.diff(stamps))) <= 0.5
        code, _out, err = stop_process(proc)
    assert code == 0, err
    assert "target refused" in err and "joint1" in err


def test_servo_fault_bounds_are_refused_while_armed_over_the_parameter_service(ros):
    """Without the gate a ``SetParameters`` in flight (servo_fault_time 60 s, servo_fault_error
    3 rad) switches the stuck-servo detection off mid-transformation; the flight controller
    already refuses its own fault bounds while armed. Refused with the reason while the latest
    ``flight_controller/armed`` says armed; ``tracking_warn`` (a report bound) is taken."""
    from rclpy.parameter_client import AsyncParameterClient
    from std_msgs.msg import Bool

    from halo_ros.nodes import interfaces as itf

    planner = start_planner(ros)
    user = ros.node("operator")
    armed = itf.publisher(user, "flight_controller/armed")
    pc = AsyncParameterClient(user, "transformation_planner")
    assert ros.spin_until(pc.services_are_ready, 10.0)

    def set_param(name, value):
        fut = pc.set_parameters([Parameter(name, value=value)])
        assert ros.spin_until(fut.done, 10.0)
        return fut.result().results[0]

    armed.publish(Bool(data=True))
    assert ros.spin_until(lambda: planner._armed, 10.0)
    r = set_param("servo_fault_time", 60.0)
    assert not r.successful
    assert r.reason == "servo_fault_time: refused while armed (flight-critical; land and " \
                       "disarm first)"
    assert not set_param("servo_fault_error", 3.0).successful
    assert planner.core.params.servo_fault_time == 0.5
    assert planner.core.params.servo_fault_error == 0.2
    assert set_param("tracking_warn", 0.3).successful
    armed.publish(Bool(data=False))
    assert ros.spin_until(lambda: not planner._armed, 10.0)
    assert set_param("servo_fault_time", 1.0).successful
    assert planner.core.params.servo_fault_time == 1.0
