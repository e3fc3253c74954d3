"""flight_controller node over DDS: smoke tests of the wiring (behaviour is tested on the core
with a fake clock in test_flight_core.py).

Start-up, arming over the service, thrusts flowing while armed and zero while disarmed, a
parameter change refused with its reason, an arm-service storm, use_sim_time driven by /clock,
and the JointState parsing rules of the node. Waits are for events; no wall-clock duration is
asserted tighter than 5x its nominal value.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

#: One worker runs the tests of the group 'processes' in turn (see .ci/run-tests.sh): at most two
#: process/DDS tests run at once, one per group.
pytestmark = pytest.mark.xdist_group("processes")

pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import WrenchStamped
from harness import start_process, stop_process, wait_process
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64MultiArray
from std_srvs.srv import SetBool

from halo_ros.core.model import RobotModel
from halo_ros.nodes import interfaces as ifc
from halo_ros.nodes.common import node_time, stamp_to_sec
from halo_ros.nodes.flight_controller import FlightControllerNode
from halo_ros.nodes.interfaces import LATCHED_QOS

G = 9.80665
MASS = 6.8
STARTUP = 30.0  # s, bound for a node process to come up on a loaded machine
HOVER_SUM = MASS * G / math.cos(math.radians(20.0))  # N, level hover in the octagon


class FakeSensors:
    """Publishes odom (hovering still at ``z``) and joint_states at ``rate`` Hz from a thread of
    its own on an absolute schedule, as a mocap driver would."""

    def __init__(self, ros, rate: float = 100.0, z: float = 0.5) -> None:
        self.node = ros.node("fake_sensors")
        self.odom_pub = self.node.create_publisher(Odometry, "odom", 10)
        self.joint_pub = self.node.create_publisher(JointState, "joint_states", 10)
        self.q = RobotModel().regular_polygon()
        self.z = z
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(1.0 / rate,), daemon=True)
        self._thread.start()
        ros.on_close(self.close)

    def _run(self, period: float) -> None:
        t_next = time.monotonic()
        while not self._stop.is_set():
            m = Odometry()
            m.header.frame_id, m.child_frame_id = "world", "base_link"
            m.pose.pose.position.z = self.z
            m.pose.pose.orientation.w = 1.0
            self.odom_pub.publish(m)
            self.joint_pub.publish(JointState(name=ifc.joint_names(8),
                                              position=[float(x) for x in self.q]))
            t_next += period
            self._stop.wait(max(0.0, t_next - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)


def controller_args(**params) -> list[str]:
    """``python -m halo_ros.nodes.flight_controller`` arguments: the tests' diagnostics rate and
    input timeouts, then ``params``."""
    args = ["-m", "halo_ros.nodes.flight_controller", "--ros-args"]
    for k, v in {"diagnostics_rate": 10.0, "odom_timeout": 1.0, "joint_timeout": 1.0,
                 **params}.items():
        args += ["-p", f"{k}:={v}"]
    return args


@pytest.fixture
def controller_process():
    """``python -m halo_ros.nodes.flight_controller`` with parameters, its own process (as in
    production); stopped at teardown (exit code 0)."""
    procs = []

    def start(**params):
        procs.append(start_process(controller_args(**params)))
        return procs[-1]

    yield start
    for p in procs:
        code, _, err = stop_process(p)
        assert code == 0, err


TOPICS = {
    "thrusts": (Float64MultiArray, "rotor_thrusts", 1000),
    "wrench": (WrenchStamped, "wrench_cmd", 1000),
    "armed": (Bool, "flight_controller/armed", LATCHED_QOS),
    "payload": (WrenchStamped, "flight_controller/payload_estimate", 1000),
    "diag": (DiagnosticArray, "diagnostics", 100),
}


@pytest.fixture
def probe(ros):
    """Helper node + arm client (the interface table's QoS); ``watch(*names)`` collects."""
    node = ros.node("probe")
    client = ifc.client(node, "flight_controller/arm")

    def watch(*names):
        return {n: ros.subscribe(node, TOPICS[n][0], TOPICS[n][1], TOPICS[n][2]) for n in names}

    return node, watch, client


def arm(ros, client, on: bool = True, timeout: float = STARTUP) -> SetBool.Response:
    return ros.call(client, SetBool.Request(data=on), timeout)


def arm_when_ready(ros, client, timeout: float = STARTUP) -> SetBool.Response:
    """Retry arming until the controller has seen fresh odom and joints."""
    end = time.monotonic() + timeout
    res = None
    while time.monotonic() < end:
        res = arm(ros, client)
        if res is not None and res.success:
            return res
        ros.spin_for(0.1)
    return res


def status(msg: DiagnosticArray, name: str) -> dict[str, str]:
    for st in msg.status:
        if st.name.endswith(name):
            return {kv.key: kv.value for kv in st.values} | {"_level": st.level,
                                                             "_message": st.message}
    return {}


@pytest.fixture(scope="class")
def default_controller():
    """``get(fresh=False)``: one controller process with the default parameters for the tests
    of a class; ``fresh`` replaces one that already served a test. Stopped after the class
    (exit code 0)."""
    state: dict = {"proc": None, "served": False}

    def stop() -> None:
        code, _, err = stop_process(state["proc"])
        state["proc"] = None
        assert code == 0, err

    def get(fresh: bool = False):
        if state["proc"] is not None and fresh and state["served"]:
            stop()
        if state["proc"] is None:
            state["proc"] = start_process(controller_args())
        state["served"] = True
        return state["proc"]

    yield get
    if state["proc"] is not None:
        stop()


class TestOneDefaultProcess:
    """Tests served by one controller process (a node start less), each with its own sensors
    and probe."""

    def test_start_arm_thrusts_and_disarm(self, ros, probe, default_controller):
        """Disarmed: zero thrust. Arming without inputs is refused naming them. Armed: hover thrust
        and wrench_cmd in base_link, payload_estimate in base_link (no grasp: zero weight),
        diagnostics with the observer and the payload estimate. Disarmed again: zeros from the
        first zero on. (A fresh process: it must never have seen inputs.)"""
        _, watch, client = probe
        cols = watch("thrusts", "wrench", "armed", "diag", "payload")
        default_controller(fresh=True)
        th, armed = cols["thrusts"], cols["armed"]
        assert ros.spin_until(lambda: len(th) >= 20 and len(armed) >= 1, STARTUP)
        assert armed.last.data is False
        assert not cols["payload"].msgs  # published only while armed
        assert all(len(m.data) == 8 and max(abs(x) for x in m.data) == 0.0 for m in th.msgs)
        res = arm(ros, client)  # (another test process on this domain may publish odom)
        assert res is not None and not res.success and "stale or missing" in res.message
        FakeSensors(ros)
        res = arm_when_ready(ros, client)
        assert res is not None and res.success, res
        assert ros.spin_until(lambda: armed.last.data is True, 10.0)
        def first_armed() -> int | None:  # messages queued before arming arrive first
            return next((i for i, m in enumerate(th.msgs) if max(m.data) > 0.0), None)

        assert ros.spin_until(lambda: (i := first_armed()) is not None and len(th) > i + 25, 10.0)
        hover = [sum(m.data) for m in th.msgs[first_armed() + 5:]]
        assert np.allclose(hover, HOVER_SUM, rtol=0.05)
        assert ros.spin_until(lambda: len(cols["wrench"]) > 5, 10.0)
        w = cols["wrench"].last
        assert w.header.frame_id == "base_link"
        assert w.wrench.force.z == pytest.approx(MASS * G, rel=0.05)
        assert ros.spin_until(lambda: bool(cols["diag"].msgs) and status(
            cols["diag"].last, "control").get("armed") == "True", 10.0)
        s = status(cols["diag"].last, "control")
        assert 200.0 / 5 < float(s["rate_hz"]) < 5 * 200.0
        pe = status(cols["diag"].last, "payload estimate")
        assert pe["active"] == "False" and float(pe["mass_kg"]) == 0.0, pe
        assert "force_z" in status(cols["diag"].last, "disturbance observer")
        assert ros.spin_until(lambda: len(cols["payload"]) >= 3, 10.0)  # 10 Hz
        m = cols["payload"].last
        assert m.header.frame_id == "base_link"
        assert m.wrench.force.z == 0.0 and m.wrench.torque.x == 0.0
        assert arm(ros, client, False).success
        assert ros.spin_until(lambda: armed.last.data is False, 10.0)
        start = first_armed()

        def zeros_after_disarm() -> int:  # the stream may still deliver queued armed messages
            first = next((i for i in range(start, len(th)) if max(th.msgs[i].data) == 0.0), None)
            return 0 if first is None else len(th) - first

        assert ros.spin_until(lambda: zeros_after_disarm() > 20, 20.0)
        first = len(th) - zeros_after_disarm()
        assert all(max(m.data) == 0.0 for m in th.msgs[first:])

    def test_arm_storm_every_request_answered_and_the_last_disarm_holds(self, ros, probe,
                                                                        default_controller):
        """40 arm/disarm requests in flight at once (the default service queue kept 10): every one
        is answered, in order, and the last one - a disarm - is the state that holds."""
        node, watch, client = probe
        cols = watch("armed", "thrusts", "wrench")
        default_controller()
        FakeSensors(ros)
        assert arm_when_ready(ros, client).success
        assert arm(ros, client, False).success
        futures = [client.call_async(SetBool.Request(data=(i % 2 == 0))) for i in range(40)]
        assert ros.spin_until(lambda: all(f.done() for f in futures), 60.0), \
            sum(f.done() for f in futures)
        answered = node.get_clock().now().nanoseconds * 1e-9  # after the last answer arrived
        results = [f.result() for f in futures]
        assert all(r.success for r in results[1::2])  # every disarm
        assert sum(r.success for r in results[0::2]) >= 15  # arms (fresh inputs, load permitting)
        assert results[-1].message in ("disarmed", "already disarmed")
        th = cols["thrusts"]
        n0 = len(th)
        # topics are not ordered against service answers, so armed cycles computed before the
        # last disarm may still be queued (a loaded machine: many); the stream must end in zeros
        assert ros.spin_until(lambda: len(th) > n0 + 60
                              and all(max(m.data) == 0.0 for m in th.msgs[-20:]), 20.0)
        # none may be computed after it (wrench_cmd is stamped with the cycle's due time, on this
        # host's clock, in armed cycles only)
        late = [t for t in (stamp_to_sec(m.header.stamp) for m in cols["wrench"].msgs)
                if t > answered]
        assert not late, (answered, late[:3])
        assert cols["armed"].last.data is False


def test_parameter_change_refused_with_the_reason(ros, probe):
    node, _, _ = probe
    ctrl = ros.add(FlightControllerNode(context=ros.context, parameter_overrides=[
        Parameter("diagnostics_rate", value=1.0)]))
    from rclpy.parameter_client import AsyncParameterClient

    pc = AsyncParameterClient(node, "flight_controller")
    assert ros.spin_until(lambda: pc.services_are_ready(), STARTUP)

    def set_params(params, atomic=False):
        fut = (pc.set_parameters_atomically if atomic else pc.set_parameters)(params)
        assert ros.spin_until(fut.done, STARTUP)
        res = fut.result()
        return res.result if atomic else res.results[0]

    before = ctrl.controller.gains
    r = set_params([Parameter("kp_pos", value=[6.0, -1.0, 6.0])])
    assert not r.successful and "flight_controller.kp_pos: must be >= 0.0" in r.reason
    r = set_params([Parameter("ki_pos", value=[0.3, 40.0, 0.5])])  # > kd*kp = 30
    assert not r.successful and "kd*kp > ki" in r.reason
    r = set_params([Parameter("payload_mass", value=20.0)])
    assert not r.successful
    r = set_params([Parameter("robot.link_mass", value=1.0)])
    assert not r.successful and "read-only" in r.reason
    fut = pc.describe_parameters(["payload_mass", "kp_att", "robot.link_mass"])
    assert ros.spin_until(fut.done, STARTUP)
    d = {n: x for n, x in zip(["payload_mass", "kp_att", "robot.link_mass"],
                              fut.result().descriptors, strict=True)}
    assert d["payload_mass"].floating_point_range[0].to_value == 5.0
    assert "[kg]" in d["payload_mass"].description and "range 0.0 .. 400.0" in \
        d["kp_att"].description
    assert d["robot.link_mass"].read_only and "[kg]" in d["robot.link_mass"].description
    r = set_params([Parameter("rate_hz", value=500.0)])
    assert not r.successful and "read-only parameter: rate_hz" in r.reason
    r = set_params([Parameter("kp_pos", value=[9.0, 9.0, 9.0]),
                    Parameter("failsafe", value="explode")], atomic=True)
    assert not r.successful and "failsafe" in r.reason
    assert ctrl.controller.gains == before
    r = set_params([Parameter("kp_pos", value=[8.0, 8.0, 7.0]),
                    Parameter("max_target_speed", value=0.5)], atomic=True)
    assert r.successful, r.reason
    assert ctrl.controller.gains.kp_pos == (8.0, 8.0, 7.0)
    assert ctrl.core.setpoint.speed == 0.5
    assert ctrl.params._armed() is ctrl.core.armed is False  # the gate reads the core's state
    ctrl.params._armed = lambda: True  # in flight (the core would disarm without inputs)
    r = set_params([Parameter("kp_pos", value=[5.0, 5.0, 5.0])])
    assert not r.successful and "kp_pos: refused while armed" in r.reason
    assert ctrl.controller.gains.kp_pos == (8.0, 8.0, 7.0)
    r = set_params([Parameter("payload_mass", value=1.25)])  # the mission's grasp feed-forward
    assert r.successful, r.reason


@pytest.mark.slow
def test_use_sim_time_runs_the_loop_on_the_clock_topic(ros, probe, controller_process):
    """use_sim_time: no /clock, no cycle. A /clock from 1000 s in 5 ms steps drives the loop:
    the controller arms on sim-time input ages and stamps diagnostics and wrench_cmd with the
    simulated time; when /clock stops, the loop stops."""
    from rosgraph_msgs.msg import Clock

    node, watch, client = probe
    cols = watch("thrusts", "wrench", "diag")
    clock_pub = node.create_publisher(Clock, "/clock", 10)
    controller_process(use_sim_time=True)
    assert ros.spin_until(lambda: clock_pub.get_subscription_count() > 0, STARTUP)
    FakeSensors(ros)
    ros.spin_for(1.0)
    assert len(cols["thrusts"]) == 0  # sim time stands still
    state = {"t": 1000.0, "run": True}

    def tick() -> None:
        while state["run"]:
            state["t"] += 0.005
            msg = Clock()
            ns = round(state["t"] * 1e9)
            msg.clock.sec, msg.clock.nanosec = ns // 10**9, ns % 10**9
            clock_pub.publish(msg)
            time.sleep(0.005)  # pacing of the simulated clock (not a wait for an event)

    th = threading.Thread(target=tick, daemon=True)
    th.start()
    try:
        assert ros.spin_until(lambda: len(cols["thrusts"]) > 20, STARTUP)
        assert arm_when_ready(ros, client).success
        assert ros.spin_until(lambda: len(cols["wrench"]) > 5, STARTUP)
        t_sim = state["t"]
        stamp = stamp_to_sec(cols["wrench"].last.header.stamp)
        assert 1000.0 < stamp <= t_sim + 0.01
        assert ros.spin_until(lambda: len(cols["diag"]) > 0, STARTUP)
        assert 1000.0 < stamp_to_sec(cols["diag"].last.header.stamp) <= state["t"] + 0.01
    finally:
        state["run"] = False
        th.join(timeout=5.0)
    ros.spin_for(0.5)
    n = len(cols["thrusts"])
    ros.spin_for(1.0)
    assert len(cols["thrusts"]) <= n + 1  # the clock stopped: so did the loop


def test_joint_state_rules_of_the_node(ros):
    """The node parses JointState with the interface table's rules and counts every refusal in
    the core by reason (called directly: no DDS)."""
    ctrl = ros.add(FlightControllerNode(context=ros.context))
    q = [math.pi / 4] * 8
    names = ifc.joint_names(8)
    cases = [(JointState(name=names[:7] + ["joint2"], position=q),
              "names: joint 'joint2' appears twice"),
             (JointState(name=names[:7], position=q[:7]), "names: missing joints: joint8"),
             (JointState(position=q[:5]), "names: 5 unnamed positions"),
             (JointState(name=names, position=q[:7] + [math.nan]), "non-finite"),
             (JointState(name=names, position=q[:7] + [1e300]), "range: joint(s) [8]")]
    for msg, reason in cases:
        ctrl._on_joints(msg)
        assert ctrl.core.last_reject["joint_states"].startswith(reason), (
            reason, ctrl.core.last_reject)
    assert ctrl.core.rejected["joint_states"] == {"names": 3, "non-finite": 1, "range": 1}
    ctrl._on_joints(JointState(name=list(reversed(names)), position=q,
                               velocity=[0.1] * 8))
    assert ctrl.core._joints is not None and ctrl.core._joints[2] is not None
    assert ctrl.core.rejected_total("joint_states") == 5


def test_a_second_flight_controller_in_the_graph_refuses_to_arm(ros):
    """Two nodes named flight_controller in one namespace: the second one's arm() is refused
    with the reason while the first exists, and it arms once the first is gone."""
    FakeSensors(ros)
    first = FlightControllerNode(context=ros.context, parameter_overrides=[
        Parameter("diagnostics_rate", value=1.0)])
    second = ros.add(FlightControllerNode(context=ros.context, parameter_overrides=[
        Parameter("diagnostics_rate", value=1.0)]))
    assert ros.spin_until(lambda: len(second.twins()) == 1, STARTUP)
    assert ros.spin_until(lambda: max(second.core.ages(node_time(second))) < 0.5, STARTUP)
    ok, message = second.core.arm(node_time(second), True, second.twins())
    assert not ok and "another node named /flight_controller is in the graph" in message
    assert not second.core.armed
    first.destroy_node()
    assert ros.spin_until(lambda: not second.twins(), STARTUP)
    ok, message = second.core.arm(node_time(second), True, second.twins())
    assert ok, message


#: A process that publishes ``joint_targets`` (the controller's ring form, valid) as fast as it
#: can up to argv[2] Hz for argv[1] s once a subscriber is matched, then prints how many it sent.
FLOODER = """
import math, sys, time, rclpy
from sensor_msgs.msg import JointState
from halo_ros.nodes import interfaces as ifc
rclpy.init()
node = rclpy.create_node("flooder")
pub = ifc.publisher(node, "joint_targets")
msg = JointState(name=ifc.joint_names(8), position=[math.pi / 4] * 8)
end = time.monotonic() + 10.0
while pub.get_subscription_count() == 0 and time.monotonic() < end:
    time.sleep(0.01)
secs, hz = float(sys.argv[1]), float(sys.argv[2])
t0, k = time.monotonic(), 0
while time.monotonic() - t0 < secs:
    pub.publish(msg)
    k += 1
    while time.monotonic() < t0 + k / hz:
        pass
print(k, flush=True)
node.destroy_node()
rclpy.shutdown()
"""


@pytest.mark.slow
def test_a_joint_targets_flood_does_not_slow_the_control_loop(ros, probe, controller_process):
    """Without the polled take every ``joint_targets`` ran a callback of the single-threaded
    executor: a 10 kHz stream (a planner at a wrong rate, a loop in a script) held the armed
    200 Hz loop to 54 Hz (the demo's flight oscillates away at 115 Hz). The newest is taken at
    each cycle: the loop keeps at least 80 % of its rate without the flood."""
    _, watch, client = probe
    th = watch("thrusts")["thrusts"]
    controller_process(odom_timeout=0.1, joint_timeout=0.1)
    FakeSensors(ros)
    assert arm_when_ready(ros, client).success

    def rate(seconds: float) -> float:
        n0, t0 = len(th), time.monotonic()
        ros.spin_for(seconds)
        return (len(th) - n0) / (time.monotonic() - t0)

    ros.spin_for(0.5)
    quiet = rate(2.0)
    flood = start_process(["-c", FLOODER, "4.0", "10000"])
    ros.spin_for(1.5)  # the flooder's start-up and discovery
    during = rate(2.0)
    code, out, err = wait_process(flood, 30.0)
    assert code == 0, err
    sent = int(out.split()[-1])
    assert sent >= 4.0 * 5000, f"the flooder sent only {sent / 4.0:.0f} Hz"
    assert during >= 0.8 * quiet, (quiet, during)


def test_a_low_pack_on_the_battery_topic_refuses_arming(ros):
    """sensor_msgs/BatteryState at 20.5 V (3.42 V a cell of 6) on ``battery`` over DDS: the
    node's core filters it and arming is refused, naming the threshold; at 24 V it arms."""
    from sensor_msgs.msg import BatteryState

    FakeSensors(ros)
    ctrl = ros.add(FlightControllerNode(context=ros.context, parameter_overrides=[
        Parameter("diagnostics_rate", value=1.0), Parameter("battery_filter_time", value=0.0)]))
    sender = ros.node("pack")
    pub = ifc.publisher(sender, "battery")
    volts = [20.5]
    sender.create_timer(0.1, lambda: pub.publish(BatteryState(voltage=volts[0], present=True)))
    assert ros.spin_until(lambda: ctrl.core.battery.last == pytest.approx(20.5)
                          and max(ctrl.core.ages(node_time(ctrl))) < 0.5, STARTUP)
    ok, message = ctrl.core.arm(node_time(ctrl), True)
    assert not ok and message.startswith("refused: battery at 20.500 V (3.42 V a cell over 6)")
    volts[0] = 24.0
    assert ros.spin_until(lambda: ctrl.core.battery.last == pytest.approx(24.0), STARTUP)
    ok, message = ctrl.core.arm(node_time(ctrl), True)
    assert ok, message


def test_the_land_service_is_refused_disarmed_and_lands_armed(ros):
    """``flight_controller/land`` over DDS: refused with the reason while disarmed; armed, it
    starts the landing (the core's mode, its reply)."""
    FakeSensors(ros)
    ctrl = ros.add(FlightControllerNode(context=ros.context, parameter_overrides=[
        Parameter("diagnostics_rate", value=1.0)]))
    caller = ros.node("operator")
    land = ifc.client(caller, "flight_controller/land")
    assert land.wait_for_service(timeout_sec=STARTUP)

    def call():
        from std_srvs.srv import Trigger
        future = land.call_async(Trigger.Request())
        assert ros.spin_until(future.done, STARTUP)
        return future.result()

    reply = call()
    assert (reply.success, reply.message) == (False, "not armed")
    assert ros.spin_until(lambda: max(ctrl.core.ages(node_time(ctrl))) < 0.5, STARTUP)
    assert ctrl.core.arm(node_time(ctrl), True)[0]
    reply = call()
    assert (reply.success, reply.message) == (True, "landing at 0.3 m/s")
    assert ctrl.core.land_request.startswith("requested at ")


def test_a_second_battery_publisher_is_filtered_apart_and_the_lowest_judged(ros):
    """Two publishers on ``battery`` over DDS, a pack at 20.5 V (low) and a replay at 24 V:
    one filter over both read about 22 V and armed; each publisher is filtered apart, the
    low one is judged (arming refused), the second one said in one line and counted."""
    from sensor_msgs.msg import BatteryState

    FakeSensors(ros)
    ctrl = ros.add(FlightControllerNode(context=ros.context, parameter_overrides=[
        Parameter("diagnostics_rate", value=1.0)]))
    pubs = [ifc.publisher(ros.node(name), "battery") for name in ("pack", "replay")]
    for pub, volts in zip(pubs, (20.5, 24.0), strict=True):
        ros.node("pack").create_timer(
            0.1, lambda pub=pub, volts=volts: pub.publish(BatteryState(voltage=volts,
                                                                       present=True)))

    def both() -> bool:
        now = node_time(ctrl)
        return (ctrl.core.diagnostics(now)[-1].values["publishers"] == 2
                and max(ctrl.core.ages(now)) < 0.5)

    assert ros.spin_until(both, STARTUP)
    ros.spin_for(0.5)   # a few samples of each
    ok, message = ctrl.core.arm(node_time(ctrl), True)
    assert not ok and message.startswith("refused: battery at 20.5"), message
    assert ctrl.core.judged_battery(node_time(ctrl)).voltage == pytest.approx(20.5, abs=0.01)
    assert ctrl.core.battery_other_samples >= 3
