"""form_optimizer over DDS (smoke): optimize over the service with latched results, a refusal
answered, a long optimisation that keeps diagnostics flowing, is cancelled by a newer
outline and stops on SIGINT, and a clean stop on simulated time as the demo stops it.

The service rules (latest outline, vertex bound, cancellation) are asserted on FormOptimizerCore
(test_form_optimizer_core.py); here only events are waited for, with bounds far above the nominal.
"""

import math
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

#: One worker runs the tests of the group 'processes' in turn (see .ci/run-tests.sh): at most two
#: process/DDS tests run at once, one per group.
pytestmark = pytest.mark.xdist_group("processes")

pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Point32, PolygonStamped, PoseStamped
from harness import node_process, stop_process
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from halo_ros.core.config import load_config
from halo_ros.nodes.form_optimizer import FormOptimizerNode
from halo_ros.nodes.interfaces import TOPICS
from halo_ros.sim.world import SimulatorParams

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "halo.yaml"
ENV = {"PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", ""))
                                     if p)}
ROBOT = load_config(CONFIG).robot
RECT = [(0.0, 0.0), (2.2, 0.0), (2.2, 1.0), (0.0, 1.0)]
TIGHT = [(0.0, 0.0), (1.05, 0.0), (1.05, 1.05), (0.0, 1.05)]
# No form fits TIGHT (it passes the necessary checks): with the budgets far out and no early
# give-up the search runs until stopped; RECT still converges in a few iterations.
ENDLESS = ["-p", "time_budget:=600.0", "-p", "max_iterations:=100000",
           "-p", "stall_iterations:=100000", "-p", "max_starts:=1000",
           "-p", "give_up_shortfall:=0.0", "-p", "diagnostics_period:=0.2"]
#: What a clean stop never prints: Python tracebacks (also those "ignored" at exit), rclpy's
#: report of a callback's exception nobody retrieved, rcl's failed rosout publication.
UNCLEAN = ("Traceback", "Exception ignored", "exception was never retrieved", "Destroyable",
           "Failed to publish")


class Client:
    """Test-side node: outline publisher, service client, result subscribers."""

    def __init__(self, ros, name="fo_client"):
        self.ros = ros
        self.node = ros.node(name)
        self.pub = self.node.create_publisher(PolygonStamped, "form_optimizer/object", 10)
        self.cli = self.node.create_client(Trigger, "form_optimizer/optimize")
        latched = TOPICS["form_optimizer/form"].sub_qos()
        self.forms = ros.subscribe(self.node, JointState, "form_optimizer/form", latched)
        self.poses = ros.subscribe(self.node, PoseStamped, "form_optimizer/grasp_pose", latched)
        self.markers = ros.subscribe(self.node, MarkerArray, "form_optimizer/markers", latched)
        self.diags = ros.subscribe(self.node, DiagnosticArray, "diagnostics")

    def publish(self, points, frame="object", z=0.0):
        assert self.ros.spin_until(lambda: self.pub.get_subscription_count() >= 1, 60.0)
        msg = PolygonStamped()
        msg.header.frame_id = frame
        msg.polygon.points = [Point32(x=float(x), y=float(y), z=float(z)) for x, y in points]
        self.pub.publish(msg)

    def send(self, server, points, frame="object", z=0.0):
        """Publish an outline and wait until the in-process server has taken it."""
        before = server.core.latest
        self.publish(points, frame, z)
        assert self.ros.spin_until(lambda: server.core.latest is not before, 60.0)

    def optimize(self):
        res = self.ros.call(self.cli, Trigger.Request(), timeout=120.0)
        assert res is not None, "no service response"
        return res

    def status(self):
        """(message, values) of the latest form_optimizer diagnostics."""
        for msg in reversed(self.diags.msgs):
            for st in msg.status:
                if st.name == "form_optimizer: status":
                    return st.message, {kv.key: kv.value for kv in st.values}
        return "", {}


@pytest.fixture
def server(ros):
    return ros.add(FormOptimizerNode(
        context=ros.context, parameter_overrides=[
            Parameter("config_file", value=str(CONFIG)),
            Parameter("time_budget", value=120.0)]))  # the iteration caps end it, not the load


@pytest.fixture
def client(ros, server):
    return Client(ros)


def test_optimize_over_the_service_latches_form_pose_and_markers(ros, server, client):
    res = client.optimize()
    assert res.success is False and "no outline yet" in res.message
    client.send(server, [(0, 0), (2, 2), (2, 0), (0, 1)])
    res = client.optimize()
    assert res.success is False and "bad outline" in res.message
    assert "self-intersecting" in res.message
    results = server.set_parameters([Parameter("object_cog", value=[1.0, 0.45]),
                                     Parameter("object_mass", value=2.5)])  # at run time
    assert all(r.successful for r in results), results
    refused = server.set_parameters([Parameter("object_cog", value=[1.0, 0.45, 0.0])])
    assert not refused[0].successful and "object_cog" in refused[0].reason
    client.send(server, RECT, frame="table", z=0.3)
    res = client.optimize()
    assert res.success, res.message
    for word in ("converged", "CoG distance", "iterations", "object mass 2.5 kg"):
        assert word in res.message
    assert ros.spin_until(lambda: len(client.forms) and len(client.poses)
                          and len(client.markers), 60.0)
    form, pose = client.forms.last, client.poses.last
    assert list(form.name) == [f"joint{k}" for k in range(1, 9)] and len(client.forms) == 1
    q = np.array(form.position)
    assert np.all(np.abs(q) <= math.pi / 2 + 1e-9)
    assert pose.header.frame_id == "table"
    p = pose.pose.position
    # The solution's robot CoG: within 5 mm (cog_tolerance) of the given object CoG.
    assert math.hypot(p.x - 1.0, p.y - 0.45) < 5e-3 and p.z == pytest.approx(0.3, abs=1e-6)
    o = pose.pose.orientation
    assert o.x == 0.0 and o.y == 0.0 and o.z**2 + o.w**2 == pytest.approx(1.0)
    ns = {m.ns for m in client.markers.last.markers if m.ns}
    assert {"object", "links", "guards", "contacts", "cog"} <= ns
    late = ros.node("late_listener")  # transient-local: a late subscriber gets the result
    late_forms = ros.subscribe(late, JointState, "form_optimizer/form",
                               TOPICS["form_optimizer/form"].sub_qos())
    assert ros.spin_until(lambda: len(late_forms), 60.0)
    assert list(late_forms.last.position) == list(form.position)


@pytest.mark.slow
def test_a_long_optimisation_keeps_the_node_responsive_and_stoppable(ros):
    """Own process: diagnostics flow during the run, a newer outline cancels it (the answer
    says so), and SIGINT during the next run ends the process cleanly."""
    with node_process(["-m", "halo_ros.nodes.form_optimizer", "--ros-args",
                       "-p", f"config_file:={CONFIG}", *ENDLESS], **ENV) as proc:
        client = Client(ros, "exe_client")
        client.publish(TIGHT)
        assert ros.spin_until(lambda: client.status()[1].get("outline_seq") == "1", 60.0)
        assert ros.spin_until(lambda: client.cli.service_is_ready(), 60.0)
        future = client.cli.call_async(Trigger.Request())
        assert ros.spin_until(lambda: client.status()[0] == "optimising outline #1", 60.0)
        n = len(client.diags)
        assert ros.spin_until(lambda: len(client.diags) >= n + 3, 60.0)  # still publishing
        assert client.status()[0] == "optimising outline #1" and not future.done()
        client.publish(TIGHT[::-1])  # newer outline: the run is cancelled, its answer says why
        assert ros.spin_until(future.done, 60.0)
        res = future.result()
        assert res.success is False and "outline changed during the optimisation" in res.message
        assert len(client.forms) == 0
        second = client.cli.call_async(Trigger.Request())  # endless again, on the new outline
        assert ros.spin_until(lambda: client.status()[0] == "optimising outline #2", 60.0)
        code, _out, err = stop_process(proc, timeout=5.0)  # nominal < 1 s
        assert not second.done() or not second.result().success
    assert code == 0, err


def test_the_newest_joint_states_is_taken_when_a_run_starts(ros, server, client):
    """joint_states is polled (keep-last 1), not a callback at its 100 Hz: what the core gets
    at the start of a run is the newest published form, not an older one."""
    from halo_ros.core.config import load_config as load
    from halo_ros.planning.planner import key_forms

    forms = dict(key_forms(load(CONFIG)))
    names = [f"joint{i + 1}" for i in range(ROBOT.n_links)]
    pub = client.node.create_publisher(JointState, "joint_states", 10)
    assert ros.spin_until(lambda: server._joints.get_publisher_count() >= 1, 60.0)
    pub.publish(JointState(name=names, position=[float(v) for v in forms["octagon"]]))

    def newest_is_oval() -> bool:
        server._take_joints()
        pub.publish(JointState(name=names, position=[float(v) for v in forms["oval"]]))
        q = server.core._current_q
        return q is not None and np.allclose(q, forms["oval"], atol=1e-12)

    assert ros.spin_until(newest_is_oval, 30.0)
    client.send(server, RECT)
    assert client.optimize().success


class SimulatedInputs:
    """/clock in steps of 1 / the simulator's ``clock_rate`` paced at that rate (the demo's
    --sim-time clock) and the octagon on joint_states every second step, from a thread."""

    def __init__(self, node):
        self.rate = SimulatorParams().clock_rate  # Hz
        self.clock = node.create_publisher(Clock, "/clock", 10)
        self.joints = node.create_publisher(JointState, "joint_states", 10)
        self._run = True
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        names = [f"joint{i + 1}" for i in range(ROBOT.n_links)]
        step, k = round(1e9 / self.rate), 0
        while self._run:
            k += 1
            msg = Clock()
            msg.clock.sec, msg.clock.nanosec = divmod(k * step, 10**9)
            self.clock.publish(msg)
            if k % 2 == 0:
                self.joints.publish(JointState(name=names, position=[math.pi / 4] * len(names)))
            time.sleep(step * 1e-9)  # pacing of the simulated clock (not a wait for an event)

    def stop(self) -> None:
        self._run = False
        self._thread.join(timeout=5.0)


def test_stopped_as_the_demo_stops_it_the_node_exits_cleanly(ros):
    """On simulated time with /clock and joint_states flowing (demo --sim-time): a run
    answered, then an endless one started; one SIGINT (the demo's stop) ends the process with
    code 0 well within the demo's 10 s, and nothing on stderr is a traceback or an rclpy
    "exception was never retrieved" (a callback still running when the node was destroyed)."""
    client = Client(ros, "stop_client")
    inputs = SimulatedInputs(client.node)
    ros.on_close(inputs.stop)
    with node_process(["-m", "halo_ros.nodes.form_optimizer", "--ros-args",
                       "-p", f"config_file:={CONFIG}", "-p", "use_sim_time:=true", *ENDLESS],
                      **ENV) as proc:
        client.publish(RECT)
        assert ros.spin_until(lambda: client.status()[1].get("outline_seq") == "1", 60.0)
        res = client.optimize()
        assert res.success, res.message
        client.publish(TIGHT)
        assert ros.spin_until(lambda: client.status()[1].get("outline_seq") == "2", 60.0)
        running = client.cli.call_async(Trigger.Request())
        assert ros.spin_until(lambda: client.status()[0] == "optimising outline #2", 60.0)
        t0 = time.monotonic()
        code, _out, err = stop_process(proc, timeout=10.0)
        took = time.monotonic() - t0
    assert code == 0, err
    assert took < 5.0, took  # nominal < 1 s
    assert [line for line in err.splitlines() if any(w in line for w in UNCLEAN)] == [], err
    assert not running.done() or not running.result().success
