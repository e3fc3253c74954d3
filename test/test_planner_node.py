"""transformation_planner node over DDS: targets in, a 20 Hz stream of valid joint_targets out."""

import itertools
import math
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from halo_ros.core.config import load_config
from halo_ros.core.model import RobotModel
from halo_ros.planning.planner import key_forms
from halo_ros.planning.qp.limits import circle_distances

CONFIG = Path(__file__).resolve().parent.parent / "config" / "halo.yaml"
NAMES = [f"joint{i}" for i in range(1, 9)]
OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


@pytest.fixture(scope="module")
def setup():
    cfg = load_config(CONFIG)
    model = RobotModel(cfg.robot)
    forms = dict(key_forms(cfg))
    return cfg, model, forms


def joint_state(q, names=NAMES):
    msg = JointState()
    msg.name = list(names)
    msg.position = [float(v) for v in q]
    return msg


class FakeServos:
    """Publishes joint_states at 50 Hz: the start form, then the latest joint_targets (ideal
    servos), with the joints listed in reverse order (the planner must match by name)."""

    def __init__(self, ros, q0):
        self.node = ros.node("fake_servos")
        self.q = np.array(q0, dtype=float)
        self.running = True
        self.pub = self.node.create_publisher(JointState, "joint_states", 10)
        self.node.create_subscription(JointState, "joint_targets", self._follow, 10)
        self.node.create_timer(0.02, self._send)

    def _follow(self, msg):
        self.q = np.array(msg.position, dtype=float)

    def _send(self):
        if self.running:
            self.pub.publish(joint_state(self.q[::-1], NAMES[::-1]))


def start_planner(ros):
    from halo_ros.nodes.transformation_planner import TransformationPlannerNode

    node = TransformationPlannerNode(
        context=ros.context,
        parameter_overrides=[Parameter("config_file", value=str(CONFIG))])
    return ros.add(node)


def plan_status(diag_collector):
    """Latest 'plan' and 'target' statuses as (level, message, values dict)."""
    out = {}
    for msg in diag_collector.msgs:
        for st in msg.status:
            if st.name.startswith("transformation_planner: "):
                key = st.name.split(": ", 1)[1]
                out[key] = (st.level, st.message, {kv.key: kv.value for kv in st.values})
    return out


def test_target_in_stream_out_and_refusal(ros, setup):
    cfg, model, forms = setup
    planner_node = start_planner(ros)
    servos = FakeServos(ros, forms["octagon"])
    user = ros.node("user")
    targets = ros.subscribe(user, JointState, "joint_targets")
    diags = ros.subscribe(user, DiagnosticArray, "diagnostics")
    pub_target = user.create_publisher(JointState, "target_form", 5)

    # Holding the measured form before any target.
    assert ros.spin_until(lambda: len(targets) >= 5, timeout=15.0)
    np.testing.assert_allclose(targets.last.position, forms["octagon"], atol=1e-12)
    assert list(targets.last.name) == NAMES

    # A valid target: the stream moves there through valid forms.
    goal = forms["bean"]
    start_count = len(targets)
    t_sent = time.monotonic()
    pub_target.publish(joint_state(goal[::-1], NAMES[::-1]))  # by name, any order
    reached = ros.spin_until(
        lambda: plan_status(diags).get("plan", (0, "", {}))[2].get("reached") == "True",
        timeout=30.0)
    assert reached, plan_status(diags)
    elapsed = time.monotonic() - t_sent
    moved = [np.array(m.position) for m in targets.msgs[start_count - 1:]]
    np.testing.assert_allclose(moved[-1], goal, atol=1e-3)
    bound = planner_node.planner.step_bound(forms["octagon"], goal)  # 76 steps = 3.8 s at 20 Hz
    assert elapsed < 3 * bound / 20.0  # generous: 2 cores shared with the rest of the suite
    pairs = model.collision_pairs()
    p = planner_node.planner.params
    step_max = cfg.robot.servo_speed / p.rate_hz
    for prev, q in itertools.pairwise(moved):
        r = model.closure_residual(q)
        assert math.hypot(r[0], r[1]) < 1e-3 and abs(r[2]) < 1e-3
        assert np.all(np.abs(q) <= math.pi / 2)
        assert circle_distances(model, q, pairs)[0].min() >= p.d_s
        assert model.manipulability(q) >= p.w_s
        assert np.max(np.abs(q - prev)) <= step_max + 1e-12
    level, message, values = plan_status(diags)["plan"]
    assert float(values["joint_error_rad"]) < 1e-3 and float(values["closure_position_m"]) < 1e-6
    assert float(values["min_circle_distance_m"]) >= p.d_s and float(values["manipulability"]) > 1
    assert level == OK and message == "target reached"

    # The stream keeps flowing after the target is reached (held form). Its rate is asserted on
    # the executable below, as its own process: here the planner shares this test's executor,
    # and a loaded CI machine slowed its 20 Hz timer to 10 Hz.
    n0 = len(targets)
    assert ros.spin_until(lambda: len(targets) >= n0 + 10, 10.0)

    # A refused target (not closed): ERROR diagnostics with the reason, the form is held.
    unclosed = forms["octagon"] + np.array([0.1, 0, 0, 0, 0, 0, 0, 0])
    n_before = len(targets)
    pub_target.publish(joint_state(unclosed))
    assert ros.spin_until(lambda: plan_status(diags).get("target", (OK,))[0] == ERROR, timeout=10.0)
    level, message, _ = plan_status(diags)["target"]
    assert "refused" in message and "not closed" in message
    ros.spin_until(lambda: len(targets) >= n_before + 10, timeout=10.0)
    held = np.array([m.position for m in targets.msgs[n_before:]])
    np.testing.assert_allclose(held, np.tile(goal, (len(held), 1)), atol=1e-3)
    assert np.ptp(held, axis=0).max() == 0.0

    # Wrong names are refused too.
    pub_target.publish(joint_state(forms["oval"], [f"j{i}" for i in range(8)]))
    assert ros.spin_until(lambda: "missing joints" in plan_status(diags)["target"][1],
                          timeout=10.0)

    # Stale joint_states: the planner holds even with a fresh valid target.
    servos.running = False
    assert ros.spin_until(lambda: plan_status(diags)["plan"][2].get("state") == "stale",
                          timeout=10.0)
    pub_target.publish(joint_state(forms["oval"]))
    assert ros.spin_until(lambda: plan_status(diags)["target"][0] == OK, timeout=10.0)
    n_stale = len(targets)
    ros.spin_until(lambda: len(targets) >= n_stale + 10, timeout=10.0)
    stale = np.array([m.position for m in targets.msgs[n_stale:]])
    assert np.ptp(stale, axis=0).max() == 0.0  # held while stale
    assert plan_status(diags)["plan"][0] == WARN
    # ... and moves on when joint_states are back.
    servos.running = True
    assert ros.spin_until(
        lambda: np.max(np.abs(np.array(targets.last.position) - forms["oval"])) < 1e-3,
        timeout=30.0)


def test_executable_runs_and_refuses_out_of_range_target(ros, setup):
    """The console entry point as its own process: real DDS between processes, clean exit."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from harness import start_process, stop_process

    _cfg, _model, forms = setup
    proc = start_process(["-m", "halo_ros.nodes.transformation_planner", "--ros-args",
                          "-p", f"config_file:={CONFIG}", "-p", "rate_hz:=10.0"])
    try:
        user = ros.node("user2")
        targets = ros.subscribe(user, JointState, "joint_targets")
        diags = ros.subscribe(user, DiagnosticArray, "diagnostics")
        pub_state = user.create_publisher(JointState, "joint_states", 10)
        pub_target = user.create_publisher(JointState, "target_form", 5)
        user.create_timer(0.02, lambda: pub_state.publish(joint_state(forms["oval"])))
        assert ros.spin_until(lambda: len(targets) >= 3, timeout=30.0), "no joint_targets"
        np.testing.assert_allclose(targets.last.position, forms["oval"], atol=1e-12)
        bad = forms["oval"].copy()
        bad[0] = 1.7
        assert ros.spin_until(lambda: pub_target.get_subscription_count() > 0, timeout=10.0)
        pub_target.publish(joint_state(bad))
        assert ros.spin_until(
            lambda: "outside" in plan_status(diags).get("target", (0, ""))[1], timeout=10.0)
        n0, t0 = len(targets), time.monotonic()
        ros.spin_for(1.5)
        rate = (len(targets) - n0) / (time.monotonic() - t0)
        assert 5.0 <= rate <= 11.5, rate  # the rate_hz override took effect (received here)
        # on the planner's own clock (its stamps), independent of this process's load
        stamps = [m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in targets.msgs[n0:]]
        assert np.median(np.diff(stamps)) == pytest.approx(0.1, abs=0.01)
        np.testing.assert_allclose(targets.last.position, forms["oval"], atol=1e-12)
    finally:
        code, _out, err = stop_process(proc)
    assert code == 0, err
    assert "target refused" in err and "joint1" in err
