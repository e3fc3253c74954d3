"""form_optimizer node over real DDS: outline in, Trigger service, latched form + grasp pose."""

import math
import os
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

from geometry_msgs.msg import Point32, PolygonStamped, PoseStamped
from harness import start_process, stop_process
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from halo_ros.core.config import load_config
from halo_ros.nodes.common import LATCHED_QOS
from halo_ros.nodes.form_optimizer import FormOptimizerNode

ROOT = Path(__file__).resolve().parent.parent
ENV = {"PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", ""))
                                     if p)}
ROBOT = load_config().robot
RECT = [(0.0, 0.0), (2.2, 0.0), (2.2, 1.0), (0.0, 1.0)]


class Client:
    """Test-side node: outline publisher, service client, result subscribers."""

    def __init__(self, ros, name="fo_client"):
        self.ros = ros
        self.node = ros.node(name)
        self.pub = self.node.create_publisher(PolygonStamped, "form_optimizer/object", 10)
        self.cli = self.node.create_client(Trigger, "form_optimizer/optimize")
        self.forms = ros.subscribe(self.node, JointState, "form_optimizer/form", LATCHED_QOS)
        self.poses = ros.subscribe(self.node, PoseStamped, "form_optimizer/grasp_pose",
                                   LATCHED_QOS)
        self.markers = ros.subscribe(self.node, MarkerArray, "form_optimizer/markers",
                                     LATCHED_QOS)

    def send(self, server, points, frame="object", z=0.0):
        """Publish an outline and wait until the server node has taken it."""
        assert self.ros.spin_until(lambda: self.pub.get_subscription_count() >= 1, 10.0)
        before = server._outline
        msg = PolygonStamped()
        msg.header.frame_id = frame
        msg.polygon.points = [Point32(x=float(x), y=float(y), z=float(z)) for x, y in points]
        self.pub.publish(msg)
        assert self.ros.spin_until(lambda: server._outline is not before, 10.0)

    def optimize(self):
        res = self.ros.call(self.cli, Trigger.Request(), timeout=30.0)
        assert res is not None, "no service response"
        return res


@pytest.fixture
def server(ros):
    return ros.add(FormOptimizerNode(context=ros.context))


@pytest.fixture
def client(ros, server):
    return Client(ros)


def own_cog_and_grippers(q, pose):
    """Robot CoG and gripper points (object frame) from first principles."""
    L = ROBOT.link_length
    th = np.concatenate([[0.0], np.cumsum(q)])[:-1]
    steps = L * np.stack([np.cos(th), np.sin(th)], axis=1)
    body = np.vstack([[0.0, 0.0], np.cumsum(steps, axis=0)])
    mids = body[:-1] + 0.5 * steps
    c, s = math.cos(pose[2]), math.sin(pose[2])
    R = np.array([[c, -s], [s, c]])
    grips = [body[k - 1] + (body[k] - body[k - 1]) * (o / L)
             for k, o in zip(ROBOT.gripper_links, ROBOT.gripper_offsets, strict=True)]
    return mids.mean(axis=0), np.array(grips) @ R.T + pose[:2], body


def test_no_outline_yet_is_refused(ros, client):
    res = client.optimize()
    assert res.success is False and "no outline yet" in res.message
    assert len(client.forms) == 0


def test_rectangle_converges_and_results_are_latched(ros, server, client):
    client.send(server, RECT, frame="table", z=0.3)
    res = client.optimize()
    assert res.success, res.message
    for word in ("converged", "CoG distance", "iterations", "ms", "object mass 1.25 kg"):
        assert word in res.message
    assert ros.spin_until(lambda: len(client.forms) and len(client.poses)
                          and len(client.markers), 10.0)
    form, pose = client.forms.last, client.poses.last
    assert list(form.name) == [f"joint{k}" for k in range(1, 9)]
    q = np.array(form.position)
    assert np.all(np.abs(q) <= math.pi / 2 + 1e-9)
    # Grasp pose: where the robot CoG goes (the solution's, within 5 mm of the rectangle's
    # centroid, at the outline's z) and the base heading. From it and the form alone the grasp
    # must be reconstructible, with the margin the optimizer verified.
    assert pose.header.frame_id == "table"
    p = pose.pose.position
    assert math.hypot(p.x - 1.1, p.y - 0.5) < 5e-3 and p.z == pytest.approx(0.3, abs=1e-6)
    o = pose.pose.orientation
    assert o.x == 0.0 and o.y == 0.0 and o.z**2 + o.w**2 == pytest.approx(1.0)
    psi = 2.0 * math.atan2(o.z, o.w)
    cog_body, _, body = own_cog_and_grippers(q, np.zeros(3))
    assert np.linalg.norm(body[-1]) < 1e-3  # the ring closes
    c, s = math.cos(psi), math.sin(psi)
    base_xy = np.array([p.x, p.y]) - np.array([[c, -s], [s, c]]) @ cog_body
    _, grips, _ = own_cog_and_grippers(q, np.array([*base_xy, psi]))
    v = np.array(RECT)
    margin = np.min(np.minimum.reduce([grips[:, 0] - v[:, 0].min(), v[:, 0].max() - grips[:, 0],
                                       grips[:, 1] - v[:, 1].min(), v[:, 1].max() - grips[:, 1]]))
    assert margin >= 0.03 - 1e-6  # d_s: the pose is the solution's robot CoG
    # Markers for RViz: object, links, guards, contacts, CoGs, in the outline's frame.
    ns = {m.ns for m in client.markers.last.markers if m.ns}
    assert {"object", "links", "guards", "contacts", "cog"} <= ns
    assert all(m.header.frame_id == "table" for m in client.markers.last.markers if m.ns)
    # A late subscriber still gets the (transient-local) result.
    late = ros.node("late_listener")
    late_forms = ros.subscribe(late, JointState, "form_optimizer/form", LATCHED_QOS)
    late_poses = ros.subscribe(late, PoseStamped, "form_optimizer/grasp_pose", LATCHED_QOS)
    assert ros.spin_until(lambda: len(late_forms) and len(late_poses), 10.0)
    assert list(late_forms.last.position) == list(form.position)


BAD = [
    ("two vertices", [(0, 0), (1, 0)], "at least 3 vertices"),
    ("NaN", [(0, 0), (2, 0), (math.nan, 1), (0, 1)], "NaN"),
    ("inf", [(0, 0), (2, 0), (math.inf, 1), (0, 1)], "NaN or infinite"),
    ("zero area", [(0, 0), (1, 0), (2, 0), (3, 0)], "zero area"),
    ("self-intersecting", [(0, 0), (2, 0), (0.5, 1.5), (1.8, 1.2)], "self-intersecting"),
    ("too small", [(0, 0), (0.4, 0), (0.4, 0.4), (0, 0.4)], "0.40 m wide at its narrowest"),
    ("too thin", [(0, 0), (3, 0), (3, 0.04), (0, 0.04)], "0.04 m wide at its narrowest"),
]


def test_every_bad_outline_is_refused_and_the_node_keeps_answering(ros, server, client):
    for label, pts, words in BAD:
        client.send(server, pts)
        res = client.optimize()
        assert res.success is False, label
        assert words in res.message, (label, res.message)
    assert len(client.forms) == 0 and len(client.poses) == 0
    # Still alive and working.
    client.send(server, RECT)
    res = client.optimize()
    assert res.success, res.message
    assert ros.spin_until(lambda: len(client.forms) == 1, 10.0)


def test_exhausted_budgets_are_reported(ros, server, client):
    client.send(server, RECT)
    server.set_parameters([Parameter("max_iterations", value=1)])
    res = client.optimize()
    assert res.success is False and "iteration budget (1 per start) exhausted" in res.message
    server.set_parameters([Parameter("max_iterations", value=300),
                           Parameter("time_budget", value=0.002)])
    res = client.optimize()
    assert res.success is False and "time budget 0.002 s exhausted" in res.message
    server.set_parameters([Parameter("time_budget", value=3.0),
                           Parameter("contact_alpha", value=-1.0)])
    res = client.optimize()
    assert res.success is False and "invalid parameter" in res.message
    server.set_parameters([Parameter("contact_alpha", value=0.01)])
    assert client.optimize().success
    assert len(client.forms) <= 1


def test_given_cog_and_mass_parameters(ros, server, client):
    server.set_parameters([Parameter("object_cog", value=[1.0, 0.45]),
                           Parameter("object_mass", value=2.5)])
    client.send(server, RECT)
    res = client.optimize()
    assert res.success, res.message
    assert "object mass 2.5 kg" in res.message
    assert ros.spin_until(lambda: len(client.poses) >= 1, 10.0)
    p = client.poses.last.pose.position
    assert math.hypot(p.x - 1.0, p.y - 0.45) < 5e-3


def test_current_joint_states_are_the_first_start(ros, server, client):
    client.send(server, RECT)
    first = client.optimize()
    assert first.success
    assert ros.spin_until(lambda: len(client.forms) >= 1, 10.0)
    q = list(client.forms.last.position)
    js_pub = client.node.create_publisher(JointState, "joint_states", 10)
    assert ros.spin_until(lambda: js_pub.get_subscription_count() >= 1, 10.0)
    msg = JointState(name=[f"joint{k}" for k in range(8, 0, -1)], position=q[::-1])
    js_pub.publish(msg)  # reversed order: the node must map by name
    assert ros.spin_until(lambda: server._current_q is not None, 10.0)
    assert np.allclose(server._current_q, q)
    again = client.optimize()
    assert again.success and "1 start(s)" in again.message


def test_executable_answers_with_a_sample_outline(ros):
    proc = start_process(["-m", "halo_ros.nodes.form_optimizer", "--ros-args",
                          "-p", "initial_object:=demo", "-p", "initial_object_frame:=map"],
                         **ENV)
    try:
        client = Client(ros, "exe_client")
        res = ros.call(client.cli, Trigger.Request(), timeout=30.0)
        assert res is not None and res.success, res
        assert ros.spin_until(lambda: len(client.poses) >= 1, 10.0)
        assert client.poses.last.header.frame_id == "map"
    finally:
        code, _out, err = stop_process(proc)
    assert code == 0, err
