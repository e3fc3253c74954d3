"""flight_controller node over DDS: arming gate, stale-input failsafe, rejected input, rate,
run-time gains with validation, payload feed-forward parameters."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, WrenchStamped
from harness import start_process, stop_process
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import Log
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64MultiArray
from std_srvs.srv import SetBool

from halo_ros.core.model import RobotModel
from halo_ros.nodes.common import LATCHED_QOS, stamp_to_sec
from halo_ros.nodes.flight_controller import FlightControllerNode

G = 9.80665
MASS = 6.8
STARTUP = 30.0  # s, bound for a node process to come up on a loaded machine
# odom_timeout of the failsafe tests: long enough that this test process (which publishes the
# fake odom from a shared-core Python executor) does not starve the controller by accident (CI
# paused it for over 0.25 s once); the deadline logic does not depend on the value
TIMEOUT = 0.5


class FakeSensors:
    """Publishes odom (a robot hovering still at ``z``) and joint_states at ``rate`` Hz, from a
    thread of its own on an absolute schedule (as a mocap driver would): an executor timer here
    shares the test's executor with 200 Hz collectors and was held back > 0.25 s under CI load."""

    def __init__(self, ros, rate: float = 100.0, z: float = 0.5) -> None:
        self.node = ros.node("fake_sensors")
        self.odom_pub = self.node.create_publisher(Odometry, "odom", 10)
        self.joint_pub = self.node.create_publisher(JointState, "joint_states", 10)
        self.target_pub = self.node.create_publisher(PoseStamped, "target_pose", 10)
        self.q = RobotModel().regular_polygon()
        self.z = z
        self.odom_on = True
        self.joints_on = True
        self.nan_odom = False
        self.last_odom = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(1.0 / rate,), daemon=True)
        self._thread.start()
        ros.on_close(self.close)

    def _run(self, period: float) -> None:
        t_next = time.monotonic()
        while not self._stop.is_set():
            self._tick()
            t_next += period
            self._stop.wait(max(0.0, t_next - time.monotonic()))

    def close(self) -> None:
        """Stop publishing (before the node is destroyed)."""
        self._stop.set()
        self._thread.join(timeout=5.0)

    def odom_msg(self, nan: bool = False, frame: str = "world") -> Odometry:
        m = Odometry()
        m.header.stamp = self.node.get_clock().now().to_msg()
        m.header.frame_id = frame
        m.child_frame_id = "base_link"
        m.pose.pose.position.z = math.nan if nan else self.z
        m.pose.pose.orientation.w = 1.0
        return m

    def _tick(self) -> None:
        if self.odom_on:
            self.odom_pub.publish(self.odom_msg(nan=self.nan_odom))
            if not self.nan_odom:
                self.last_odom = time.monotonic()
        if self.joints_on:
            j = JointState()
            j.header.stamp = self.node.get_clock().now().to_msg()
            j.name = [f"joint{i + 1}" for i in range(8)]
            j.position = [float(x) for x in self.q]
            self.joint_pub.publish(j)


@pytest.fixture
def controller_process():
    """Start ``python -m halo_ros.nodes.flight_controller`` with parameters (own process, as in
    production: its timing does not share the test's executor); stopped at teardown."""
    procs = []

    def start(**params):
        args = ["-m", "halo_ros.nodes.flight_controller", "--ros-args"]
        for k, v in {"diagnostics_rate": 10.0, **params}.items():
            args += ["-p", f"{k}:={v}"]
        procs.append(start_process(args))
        return procs[-1]

    yield start
    for p in procs:
        code, _, err = stop_process(p)
        assert code == 0, err


def make_controller(ros, **params) -> FlightControllerNode:
    """An in-process controller (for tests that inspect it). Its timers share the test's
    executor (and the fake sensors' timer does too: a loaded CI machine once held odom back for
    2.4 s), so the input timeouts are the longest allowed: these tests are not about timing."""
    params = {"diagnostics_rate": 10.0, "odom_timeout": 10.0, "joint_timeout": 10.0, **params}
    overrides = [Parameter(k, value=v) for k, v in params.items()]
    return ros.add(FlightControllerNode(context=ros.context, parameter_overrides=overrides))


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


# deep reader queues: DDS keeps the samples while this Python process is busy, so a slow
# test process does not lose them
TOPICS = {
    "thrusts": (Float64MultiArray, "rotor_thrusts", 1000),
    "wrench": (WrenchStamped, "wrench_cmd", 1000),
    "armed": (Bool, "flight_controller/armed", LATCHED_QOS),
    "diag": (DiagnosticArray, "diagnostics", 100),
}


@pytest.fixture
def probe(ros):
    """Helper node + arm client; ``watch(*names)`` subscribes collectors to the named outputs
    (only what a test needs: every callback costs this Python process CPU time)."""
    node = ros.node("probe")
    client = node.create_client(SetBool, "flight_controller/arm")

    def watch(*names):
        return {n: ros.subscribe(node, TOPICS[n][0], TOPICS[n][1], TOPICS[n][2]) for n in names}

    return node, watch, client


def test_arming_gate(ros, probe, controller_process):
    """Disarmed: only zero thrust. Arming needs fresh odom + joints. Armed: hover thrust.
    Disarmed again: zeros."""
    _, watch, client = probe
    cols = watch("thrusts", "wrench", "armed")
    controller_process(odom_timeout=1.0, joint_timeout=1.0)
    th, armed = cols["thrusts"], cols["armed"]
    assert ros.spin_until(lambda: len(th) >= 40 and len(armed) >= 1, STARTUP)
    assert armed.last.data is False
    assert all(max(abs(x) for x in m.data) == 0.0 and len(m.data) == 8 for m in th.msgs)
    res = arm(ros, client)
    assert res is not None and not res.success and "odom" in res.message
    sensors = FakeSensors(ros)
    res = arm_when_ready(ros, client)
    assert res is not None and res.success, res
    assert ros.spin_until(lambda: armed.last.data is True, 5.0)
    n0 = len(th)
    assert ros.spin_until(lambda: len(th) > n0 + 20, 5.0)
    first = next(i for i, m in enumerate(th.msgs) if max(m.data) > 0.0)
    hover = [sum(m.data) for m in th.msgs[first + 5:]]
    # thrust sum = M g / cos(20 deg) when hovering level
    assert np.allclose(hover, MASS * G / math.cos(math.radians(20.0)), rtol=0.05)
    assert all(0.0 <= x <= 16.5 for m in th.msgs[n0:] for x in m.data)
    assert ros.spin_until(lambda: len(cols["wrench"]) > 5, 5.0)
    w = cols["wrench"].last
    assert w.header.frame_id == "base_link"
    assert w.wrench.force.z == pytest.approx(MASS * G, rel=0.05)
    res = arm(ros, client, False)
    assert res.success
    assert ros.spin_until(lambda: armed.last.data is False, 5.0)
    assert ros.spin_until(lambda: zero_tail(th.msgs) > 20, 10.0)
    assert_zero_from_first_zero(th.msgs, at_least=20)
    sensors.odom_on = False


def zero_tail(msgs) -> int:
    """Number of zero-thrust messages after the armed phase (0 while still armed/unknown)."""
    armed = next((i for i, m in enumerate(msgs) if max(m.data) > 0.0), None)
    if armed is None:
        return 0
    first = next((i for i, m in enumerate(msgs) if i > armed and max(m.data) == 0.0), None)
    return 0 if first is None else len(msgs) - first


def drain(ros, col, quiet: float = 0.3, timeout: float = 10.0) -> None:
    """Spin until ``col`` got nothing new for ``quiet`` s (a stream that has stopped)."""
    end = time.monotonic() + timeout
    n, t_n = len(col), time.monotonic()
    while time.monotonic() < end and time.monotonic() - t_n < quiet:
        ros.spin_for(0.02)
        if len(col) != n:
            n, t_n = len(col), time.monotonic()


def assert_zero_from_first_zero(msgs, at_least: int) -> None:
    """In publication order: after the armed (non-zero) phase, once a zero-thrust message came
    every later one is zero."""
    armed = next(i for i, m in enumerate(msgs) if max(m.data) > 0.0)
    first = next(i for i, m in enumerate(msgs) if i > armed and max(m.data) == 0.0)
    tail = msgs[first:]
    assert len(tail) >= at_least and all(max(m.data) == 0.0 for m in tail)


def first_error(cols) -> DiagnosticArray | None:
    for m in cols["diag"].msgs:
        if status(m, "control").get("_level") == b"\x02":
            return m
    return None


def test_stale_odom_cut_within_one_cycle(ros, probe, controller_process):
    """failsafe=cut: zero thrust and disarm once the odom is older than odom_timeout. The node
    reports that it started in the first cycle past the deadline, at most one 5 ms cycle late
    (+ 45 ms slack for late timer callbacks on a loaded machine); over DDS, stamp to stamp, the
    start is never early and within 100 ms slack. Logged exactly once."""
    node, watch, client = probe
    cols = watch("thrusts", "armed", "diag")
    logs = ros.subscribe(node, Log, "/rosout", 100)
    odom_stamps = ros.subscribe(node, Odometry, "odom")
    controller_process(failsafe="cut", odom_timeout=TIMEOUT, joint_timeout=TIMEOUT)
    sensors = FakeSensors(ros)
    assert arm_when_ready(ros, client).success
    th = cols["thrusts"]
    assert ros.spin_until(lambda: len(th) and sum(th.last.data) > 10.0, 5.0)
    ros.spin_for(0.2)
    sensors.odom_on = False
    assert ros.spin_until(lambda: cols["armed"].last.data is False, 5.0)
    assert ros.spin_until(lambda: first_error(cols) is not None, 5.0)
    diag = first_error(cols)
    s = status(diag, "control")
    assert "odom stale" in s["failsafe"]
    assert s["failsafe_first_cycle"] == "True"  # the first cycle past the deadline
    assert 0.0 <= float(s["failsafe_overrun_ms"]) <= 5.0 + 45.0
    # the last odom sent before the failsafe (a stalled test process may have paused the fake
    # sensors long enough to trip it before odom_on was cleared: that is a stale odom too)
    t_fs = stamp_to_sec(diag.header.stamp)
    last = max(t for m in odom_stamps.msgs if (t := stamp_to_sec(m.header.stamp)) <= t_fs)
    delay = t_fs - last
    assert TIMEOUT <= delay <= TIMEOUT + 0.005 + 0.1, delay
    assert ros.spin_until(lambda: zero_tail(th.msgs) > 10, 10.0)
    assert_zero_from_first_zero(th.msgs, at_least=10)
    fs = [m for m in logs.msgs if m.name == "flight_controller" and "failsafe" in m.msg
          and m.level == Log.ERROR]
    assert len(fs) == 1 and "odom stale" in fs[0].msg, [m.msg for m in fs]


def test_stale_odom_land_descends_then_disarms(ros, probe, controller_process):
    """failsafe=land without odom: open-loop descent (thrust below hover, then hover thrust at
    constant speed) from the last good pose (z = 0.5 m), then zero thrust and disarm at the
    dead-reckoned touchdown."""
    _, watch, client = probe
    cols = watch("thrusts", "wrench", "armed", "diag")
    controller_process(failsafe="land", odom_timeout=TIMEOUT, joint_timeout=TIMEOUT,
                       land_speed=0.5, land_accel=2.0)
    sensors = FakeSensors(ros, z=0.5)
    assert arm_when_ready(ros, client).success
    th = cols["thrusts"]
    ros.spin_for(0.3)
    sensors.odom_on = False
    assert ros.spin_until(lambda: cols["armed"].last.data is False, 5.0)
    drain(ros, cols["wrench"])  # wrench_cmd stops at disarm: read the whole backlog
    start_diag = first_error(cols)
    assert start_diag is not None
    t0 = stamp_to_sec(start_diag.header.stamp)  # the failsafe start, node clock
    wz = [(stamp_to_sec(m.header.stamp) - t0, m.wrench.force.z) for m in cols["wrench"].msgs]
    ramp = [f for dt, f in wz if 0.0 <= dt < 0.2]
    assert ramp and np.allclose(ramp, MASS * (G - 2.0), rtol=0.01)  # a = -land_accel
    coast = [f for dt, f in wz if 0.3 < dt < 0.8]
    assert coast and np.allclose(coast, MASS * G, rtol=0.01)  # constant descent speed
    # dead reckoning: 0.25 s ramp to 0.5 m/s then constant speed: (0.5 - 0.0625) / 0.5 + 0.25;
    # the last wrench is published in the last cycle before touchdown
    assert wz[-1][0] == pytest.approx(0.875 + 0.25, abs=0.03)
    assert ros.spin_until(lambda: zero_tail(th.msgs) > 10, 10.0)
    assert_zero_from_first_zero(th.msgs, at_least=10)


def test_nan_and_out_of_frame_input_rejected_and_counted(ros, probe):
    _, watch, client = probe
    cols = watch("thrusts", "armed", "diag")
    ctrl = make_controller(ros)
    sensors = FakeSensors(ros)
    assert arm_when_ready(ros, client).success
    th = cols["thrusts"]
    assert ros.spin_until(lambda: sensors.target_pub.get_subscription_count() > 0, 5.0)
    def rejected(kind: str) -> int:
        s = status(cols["diag"].last, "inputs") if cols["diag"].msgs else {}
        return int(s.get(f"rejected_{kind}", 0))

    def send_rejected(pub, msg, kind: str, reason: str) -> None:
        """Publish a bad message until the node counts it (odom/joint_states are best-effort
        inputs, so one sample can be lost on the way); the count must grow and name the reason."""
        before = rejected(kind)
        # the good stream of the same topic pauses meanwhile: under load the node takes its
        # inputs late and a keep-last queue of fresh samples would overwrite the bad one
        paused = {"odom": "odom_on", "joint_states": "joints_on"}.get(kind)
        if paused:
            setattr(sensors, paused, False)
        try:
            for _ in range(5):
                pub.publish(msg)
                if ros.spin_until(lambda: rejected(kind) > before, 3.0):
                    break
        finally:
            if paused:
                setattr(sensors, paused, True)
        s = status(cols["diag"].last, "inputs")
        assert rejected(kind) >= before + 1, (kind, s)
        assert reason in s[f"last_reject_{kind}"], (kind, s)

    for _ in range(3):  # NaN odometry, interleaved with the good stream
        send_rejected(sensors.odom_pub, sensors.odom_msg(nan=True), "odom", "non-finite")
    inf_twist = sensors.odom_msg()
    inf_twist.twist.twist.angular.z = math.inf
    send_rejected(sensors.odom_pub, inf_twist, "odom", "angular velocity: non-finite")
    send_rejected(sensors.odom_pub, sensors.odom_msg(frame="map"), "odom", "frame_id 'map'")
    bad_target = PoseStamped()
    bad_target.header.frame_id = "world"
    bad_target.pose.position.x = math.inf
    bad_target.pose.orientation.w = 1.0
    send_rejected(sensors.target_pub, bad_target, "target_pose", "non-finite")
    wrong = PoseStamped()
    wrong.header.frame_id = "map"
    wrong.pose.orientation.w = 1.0
    send_rejected(sensors.target_pub, wrong, "target_pose", "frame_id 'map'")
    zero_q = PoseStamped()
    zero_q.header.frame_id = "world"
    zero_q.pose.orientation.w = 0.0  # (ROS 2 defaults w to 1)
    send_rejected(sensors.target_pub, zero_q, "target_pose", "quaternion norm 0")
    send_rejected(sensors.joint_pub, JointState(name=["joint1"], position=[0.1]), "joint_states",
                  "missing joints")
    ok = rejected("odom") >= 5 and rejected("target_pose") >= 3
    s = status(cols["diag"].last, "inputs")
    assert ok, str(s)
    assert s["_level"] == b"\x01"
    hold = RobotModel().cog(sensors.q) + [0.0, 0.0, sensors.z]  # the target set at arming
    assert np.allclose(ctrl.controller.target_position, hold, atol=1e-9)
    assert all(math.isfinite(x) and 0.0 <= x <= 16.5 for m in th.msgs for x in m.data)
    assert cols["armed"].last.data is True  # good input kept flowing: no failsafe


@pytest.mark.parametrize("rate_hz", [50.0, 200.0])
def test_rate_and_timing_in_diagnostics(ros, probe, controller_process, rate_hz):
    """The timer runs at rate_hz: the node's own measurement (diagnostics) within 10 % at 50 Hz;
    at 200 Hz only a loose bound (> 100 Hz: other test processes share the 2 cores; the
    benchmark measures it properly)."""
    _, watch, _ = probe
    cols = watch("thrusts", "diag")
    controller_process(rate_hz=rate_hz)
    th = cols["thrusts"]
    assert ros.spin_until(lambda: len(th) >= 10, STARTUP)
    n0, t0 = len(th), time.monotonic()
    ros.spin_for(2.0)
    rate = (len(th) - n0) / (time.monotonic() - t0)
    assert 0.25 * rate_hz < rate < 1.15 * rate_hz, rate  # received by this Python process
    s = status(cols["diag"].last, "control")
    lo = 0.9 * rate_hz if rate_hz <= 50.0 else 100.0
    assert lo < float(s["rate_hz"]) < 1.1 * rate_hz
    assert float(s["period_mean_ms"]) == pytest.approx(1e3 / float(s["rate_hz"]), rel=1e-3)
    assert float(s["nominal_rate_hz"]) == rate_hz
    for key in ("period_p99_ms", "period_error_p99_ms", "compute_mean_ms", "compute_p99_ms"):
        assert math.isfinite(float(s[key]))


def test_gains_reconfigurable_with_validation(ros, probe):
    node, _, _ = probe
    ctrl = make_controller(ros)
    from rclpy.parameter_client import AsyncParameterClient

    pc = AsyncParameterClient(node, "flight_controller")
    assert ros.spin_until(lambda: pc.services_are_ready(), 10.0)

    def set_params(params, atomic=False):
        fut = (pc.set_parameters_atomically if atomic else pc.set_parameters)(params)
        assert ros.spin_until(fut.done, 10.0)
        res = fut.result()
        return [res.result] if atomic else list(res.results)

    before = ctrl.controller.gains
    r = set_params([Parameter("kp_pos", value=[6.0, -1.0, 6.0])])
    assert not r[0].successful and "kp_pos" in r[0].reason
    r = set_params([Parameter("kd_att", value=[1.0, 1.0])])
    assert not r[0].successful
    r = set_params([Parameter("kp_pos", value=[9.0, 9.0, 9.0]),
                    Parameter("failsafe", value="explode")], atomic=True)
    assert not r[0].successful
    r = set_params([Parameter("rate_hz", value=500.0)])
    assert not r[0].successful and "fixed" in r[0].reason
    assert ctrl.controller.gains == before
    assert list(ctrl.get_parameter("kp_pos").value) == list(before.kp_pos)
    r = set_params([Parameter("kp_pos", value=[8.0, 8.0, 7.0]),
                    Parameter("allocation", value="pseudo_inverse")], atomic=True)
    assert r[0].successful
    assert ctrl.controller.gains.kp_pos == (8.0, 8.0, 7.0)
    assert ctrl.controller.allocation_method == "pseudo_inverse"


def test_payload_feed_forward_parameters(ros, probe):
    """payload_mass/offset at run time: wrench_cmd f_z grows by M_obj g, torque by -p x f_obj."""
    node, watch, client = probe
    cols = watch("wrench")
    make_controller(ros)
    FakeSensors(ros)
    assert arm_when_ready(ros, client).success
    wr = cols["wrench"]
    assert ros.spin_until(lambda: len(wr) > 5, 5.0)
    f0 = wr.last.wrench.force.z
    from rclpy.parameter_client import AsyncParameterClient

    pc = AsyncParameterClient(node, "flight_controller")
    assert ros.spin_until(lambda: pc.services_are_ready(), 10.0)
    fut = pc.set_parameters_atomically([Parameter("payload_mass", value=2.0),
                                        Parameter("payload_offset", value=[0.1, -0.2, 0.0])])
    assert ros.spin_until(fut.done, 10.0) and fut.result().result.successful
    n0 = len(wr)
    assert ros.spin_until(lambda: len(wr) > n0 + 5, 5.0)
    w = wr.last.wrench
    assert w.force.z - f0 == pytest.approx(2.0 * G, rel=0.02)
    # tau_ff = -(p x f_obj) with f_obj = (0, 0, -2 g): (-0.2 * 2 g, -0.1 * 2 g, 0)
    assert w.torque.x == pytest.approx(-0.2 * 2.0 * G, abs=0.1)
    assert w.torque.y == pytest.approx(-0.1 * 2.0 * G, abs=0.1)
    bad = pc.set_parameters([Parameter("payload_offset", value=[0.1, math.nan, 0.0])])
    assert ros.spin_until(bad.done, 10.0) and not bad.result().results[0].successful


def test_singular_form_keeps_last_good_allocation_and_reports_error(ros, probe):
    """A form whose w falls below min_manipulability: the allocation keeps the last good Q
    (thrusts stay the hover thrusts) and diagnostics turn ERROR. Arming is refused then."""
    node, watch, client = probe
    cols = watch("thrusts", "diag")
    ctrl = make_controller(ros)
    FakeSensors(ros)
    assert arm_when_ready(ros, client).success
    from rclpy.parameter_client import AsyncParameterClient

    pc = AsyncParameterClient(node, "flight_controller")
    assert ros.spin_until(lambda: pc.services_are_ready(), STARTUP)
    # the octagon's w is 1.68: a threshold of 2.0 makes the measured form "singular"
    fut = pc.set_parameters([Parameter("min_manipulability", value=2.0)])
    assert ros.spin_until(fut.done, 10.0) and fut.result().results[0].successful

    def alloc_error() -> bool:
        return bool(cols["diag"].msgs) and status(cols["diag"].last, "allocation").get(
            "_level") == b"\x02"

    assert ros.spin_until(alloc_error, 10.0)
    s = status(cols["diag"].last, "allocation")
    assert s["singular"] == "True" and "last good Q" in s["_message"]
    assert float(s["manipulability"]) == pytest.approx(1.6849687, rel=1e-6)
    n0 = len(cols["thrusts"])
    assert ros.spin_until(lambda: len(cols["thrusts"]) > n0 + 5, 5.0)
    assert sum(cols["thrusts"].last.data) == pytest.approx(
        MASS * G / math.cos(math.radians(20.0)), rel=0.05)
    assert ctrl.controller.allocator.singular
    assert arm(ros, client, False).success
    res = arm(ros, client)
    assert not res.success and "singular" in res.message
