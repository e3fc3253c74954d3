"""The live view's pure core (tools/live_view.py): markers and transforms, with numbers.

Links close the ring within 1 mm for a closed form and have the real link length, thrust
arrows are thrust * arrow_scale long along the model's thrust directions, rotor colours at 0 /
50 / 100 % thrust, guard circles of the guard radius, gripper colours by magnet state, the
grasp form placed with its CoG on the grasp pose, TF composing to the forward kinematics.
"""

import math
from pathlib import Path

import numpy as np
import pytest

from halo_ros.core.config import load_config
from halo_ros.core.model import RobotModel
from halo_ros.core.rotation import quat_from_euler, quat_to_matrix
from halo_ros.planning.planner import key_forms
from halo_ros.tools.live_view import (
    COLOUR_STOPS,
    GRIPPER_COLOURS,
    UNKNOWN_COLOUR,
    Frames,
    LiveInputs,
    Trail,
    VisualizerParams,
    placed_form,
    scene,
    thrust_colour,
    thrust_fraction,
    tracking_errors,
    transforms,
)

CONFIG = Path(__file__).resolve().parent.parent / "config" / "halo.yaml"
FORMS = dict(key_forms(load_config(CONFIG)))
MODEL = RobotModel(load_config(CONFIG).robot)
SCALE = VisualizerParams().arrow_scale
FRAMES = Frames()


def inputs(**kw):
    inp = LiveInputs(Trail(100, 0.0))
    for k, v in kw.items():
        setattr(inp, k, v)
    return inp


def by_ns(markers):
    out = {}
    for m in markers:
        out.setdefault(m.ns, []).append(m)
    return out


@pytest.mark.parametrize("name", sorted(FORMS))
def test_links_close_the_ring_with_the_real_link_length(name):
    q = FORMS[name]
    links = by_ns(scene(MODEL, inputs(q=q), FRAMES, SCALE))["links"][0]
    pts = links.points
    assert links.kind == "LINE_STRIP" and links.frame == FRAMES.base
    assert pts.shape == (MODEL.n + 1, 3)
    assert np.linalg.norm(pts[-1] - pts[0]) < 1e-3  # closed within 1 mm
    np.testing.assert_allclose(np.linalg.norm(np.diff(pts, axis=0), axis=1),
                               MODEL.params.link_length, atol=1e-12)
    assert np.all(pts[:, 2] == 0.0)


def test_an_open_form_does_not_close():
    q = FORMS["octagon"] + np.array([0.2, 0, 0, 0, 0, 0, 0, 0])
    pts = by_ns(scene(MODEL, inputs(q=q), FRAMES, SCALE))["links"][0].points
    assert np.linalg.norm(pts[-1] - pts[0]) > 0.05


def test_thrust_arrows_are_proportional_to_thrust_along_the_rotor_axis():
    q = FORMS["oval"]
    thrusts = np.array([0.0, 1.0, 2.0, 4.0, 8.0, 12.0, 16.0, 16.5])
    arrows = by_ns(scene(MODEL, inputs(q=q, thrusts=thrusts), FRAMES, SCALE))["thrust"]
    assert [a.id for a in arrows] == list(range(MODEL.n))
    start = np.array([a.points[0] for a in arrows])
    vec = np.array([a.points[1] - a.points[0] for a in arrows])
    np.testing.assert_allclose(start, MODEL.rotor_positions(q), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(vec, axis=1), thrusts * SCALE, atol=1e-12)
    dirs = MODEL.thrust_directions(q)
    for v, d, t in zip(vec[1:], dirs[1:], thrusts[1:], strict=True):
        np.testing.assert_allclose(v / np.linalg.norm(v), d, atol=1e-12)
        assert t > 0
    # doubling the scale doubles every arrow
    arrows2 = by_ns(scene(MODEL, inputs(q=q, thrusts=thrusts), FRAMES, 2 * SCALE))["thrust"]
    np.testing.assert_allclose([np.linalg.norm(a.points[1] - a.points[0]) for a in arrows2],
                               2 * thrusts * SCALE, atol=1e-12)


def test_rotor_colours_at_0_50_100_percent_thrust():
    p = MODEL.params
    assert (p.thrust_min, p.thrust_max) == (0.0, 16.5)
    thrusts = np.array([0.0, 8.25, 16.5, -1.0, 30.0, 4.125, 12.375, 8.25])
    np.testing.assert_allclose(thrust_fraction(thrusts, p.thrust_min, p.thrust_max),
                               [0, 0.5, 1, 0, 1, 0.25, 0.75, 0.5])
    np.testing.assert_allclose(thrust_colour(0.0), (0.1, 0.3, 1.0, 1.0))   # blue idle
    np.testing.assert_allclose(thrust_colour(0.5), (1.0, 0.85, 0.0, 1.0))  # yellow half
    np.testing.assert_allclose(thrust_colour(1.0), (1.0, 0.0, 0.0, 1.0))   # red at the limit
    np.testing.assert_allclose(thrust_colour(0.25), (0.55, 0.575, 0.5, 1.0))
    assert [f for f, _ in COLOUR_STOPS] == [0.0, 0.5, 1.0]
    rotors = by_ns(scene(MODEL, inputs(q=FORMS["octagon"], thrusts=thrusts), FRAMES,
                         SCALE))["rotors"][0]
    np.testing.assert_allclose(rotors.colors[:3], [(0.1, 0.3, 1.0, 1.0), (1.0, 0.85, 0.0, 1.0),
                                                   (1.0, 0.0, 0.0, 1.0)])
    np.testing.assert_allclose(rotors.colors[3], rotors.colors[0])  # clipped below
    np.testing.assert_allclose(rotors.colors[4], rotors.colors[2])  # clipped above
    # no thrusts yet: rotors drawn in the unknown colour, no arrows
    none = by_ns(scene(MODEL, inputs(q=FORMS["octagon"]), FRAMES, SCALE))
    np.testing.assert_allclose(none["rotors"][0].colors, np.tile(UNKNOWN_COLOUR, (8, 1)))
    assert "thrust" not in none


def test_guards_are_discs_of_the_guard_radius_about_each_rotor():
    q = FORMS["bean"]
    guards = by_ns(scene(MODEL, inputs(q=q), FRAMES, SCALE))["guards"]
    assert [g.id for g in guards] == list(range(MODEL.n))
    assert {g.kind for g in guards} == {"CYLINDER"}
    np.testing.assert_allclose([g.position for g in guards], MODEL.rotor_positions(q),
                               atol=1e-12)
    for g in guards:
        assert g.scale[:2] == (2 * MODEL.params.guard_radius,) * 2 and g.scale[2] < 0.05


def test_grippers_coloured_by_magnet_state_and_cog():
    q = FORMS["octagon"]
    states = np.array([0, 1, 2, 0, 1, 2, 0, 1], dtype=np.uint8)
    m = by_ns(scene(MODEL, inputs(q=q, grippers=states), FRAMES, SCALE))
    g = m["grippers"][0]
    np.testing.assert_allclose(g.points[:, :2], MODEL.gripper_points(q), atol=1e-12)
    np.testing.assert_allclose(g.colors, [GRIPPER_COLOURS[int(s)] for s in states])
    assert len({GRIPPER_COLOURS[s] for s in (0, 1, 2)}) == 3
    np.testing.assert_allclose(m["cog"][0].position, MODEL.cog(q), atol=1e-12)


def test_missing_inputs_leave_their_markers_out():
    assert scene(MODEL, inputs(), FRAMES, SCALE) == []
    m = by_ns(scene(MODEL, inputs(target_form=FORMS["oval"]), FRAMES, SCALE))
    assert set(m) == {"target_form"}
    np.testing.assert_allclose(m["target_form"][0].points[:, :2],
                               MODEL.kinematics(FORMS["oval"]).joints)
    # the goal wins over the interpolated target as the ghost
    m = by_ns(scene(MODEL, inputs(joint_targets=FORMS["bean"]), FRAMES, SCALE))
    np.testing.assert_allclose(m["target_form"][0].points[:, :2],
                               MODEL.kinematics(FORMS["bean"]).joints)


def test_target_object_grasp_form_and_trail_in_their_frames():
    tp = np.array([1.0, -0.5, 1.2])
    tq = quat_from_euler(0.0, 0.0, math.pi / 2)
    outline = np.array([[1.0, 0.0], [2.0, 0.0], [2.0, 1.0]])
    gp = np.array([1.4, 0.3, 0.3])
    inp = inputs(target=(tp, tq), outline=(outline, "obj", 0.05), form=FORMS["oval"],
                 grasp=(gp, 0.7, "world"))
    for x in np.linspace(0.0, 1.0, 11):
        inp.odom([x, 0.0, 1.0], [0, 0, 0, 1])
    m = by_ns(scene(MODEL, inp, FRAMES, SCALE))
    arrow = m["target"][0]
    assert arrow.frame == "world"
    np.testing.assert_allclose(arrow.points[0], tp)
    np.testing.assert_allclose(arrow.points[1] - tp, [0.0, 0.3, 0.0], atol=1e-12)
    obj = m["object"][0]
    assert obj.frame == "obj"
    np.testing.assert_allclose(obj.points, [[1, 0, .05], [2, 0, .05], [2, 1, .05], [1, 0, .05]])
    grasp = m["grasp_form"][0].points
    kin_cog = MODEL.link_masses @ (0.5 * (grasp[:-1, :2] + grasp[1:, :2])) / MODEL.mass
    np.testing.assert_allclose(kin_cog, gp[:2], atol=1e-12)  # its CoG on the grasp pose
    heading = math.atan2(*(grasp[1, 1::-1] - grasp[0, 1::-1]))
    assert heading == pytest.approx(0.7)
    np.testing.assert_allclose(m["trail"][0].points[:, 0], np.linspace(0.0, 1.0, 11))
    assert "phase" not in m  # no phase received yet
    inp.phase = "hover"
    text = by_ns(scene(MODEL, inp, FRAMES, SCALE))["phase"][0]
    assert text.text == "hover" and text.frame == "world"
    np.testing.assert_allclose(text.position, [1.0, 0.0, 1.6])


def test_trail_keeps_the_last_points_a_step_apart():
    t = Trail(5, 0.1)
    for x in np.arange(0.0, 1.0, 0.01):
        t.add([x, 0.0, 0.0])
    xs = t.array()[:, 0]
    assert len(xs) == 5
    assert np.all(np.diff(xs) >= 0.1 - 1e-12) and xs[-1] > 0.85


def test_odom_with_a_bad_quaternion_is_dropped():
    inp = inputs()
    assert not inp.odom([0, 0, 1], [0, 0, 0, 0.5])
    assert not inp.odom([np.nan, 0, 1], [0, 0, 0, 1])
    assert inp.position is None and len(inp.trail.points) == 0
    assert inp.odom([0, 0, 1], [0, 0, 0, 1.02])
    np.testing.assert_allclose(np.linalg.norm(inp.quat), 1.0)


@pytest.mark.parametrize("seed", range(4))
def test_transforms_compose_to_the_forward_kinematics(seed):
    rng = np.random.default_rng(seed)
    q = MODEL.regular_polygon() + rng.uniform(-0.3, 0.3, MODEL.n)
    pos = rng.uniform(-2, 2, 3)
    quat = quat_from_euler(*rng.uniform(-0.4, 0.4, 2), rng.uniform(-3, 3))
    tfs = transforms(MODEL, pos, quat, q, FRAMES)
    assert [(t.parent, t.child) for t in tfs] == [("world", "base_link")] + [
        ("base_link", f"link{i}") for i in range(1, MODEL.n + 1)]
    R_wb = quat_to_matrix(np.array(tfs[0].rotation))
    p_wb = np.array(tfs[0].translation)
    np.testing.assert_allclose(p_wb, pos)
    kin = MODEL.kinematics(q)
    L = MODEL.params.link_length
    for i, t in enumerate(tfs[1:]):
        R_bl = quat_to_matrix(np.array(t.rotation))
        p_bl = np.array(t.translation)
        for s, body in ((0.0, kin.joints[i]), (L, kin.joints[i + 1]), (L / 2, kin.rotors[i])):
            world = p_wb + R_wb @ (p_bl + R_bl @ np.array([s, 0.0, 0.0]))
            expect = pos + quat_to_matrix(quat) @ np.array([*body, 0.0])
            np.testing.assert_allclose(world, expect, atol=1e-12)
    assert transforms(MODEL, None, None, None, FRAMES) == []
    assert len(transforms(MODEL, pos, quat, None, FRAMES)) == 1


def test_tracking_errors_against_the_target():
    q = FORMS["octagon"]
    pos = np.array([0.2, -0.1, 1.0])
    quat = quat_from_euler(0.0, 0.0, 0.3)
    cog = pos + quat_to_matrix(quat) @ MODEL.cog(q)
    inp = inputs(q=q, target=(cog + np.array([0.3, 0.0, -0.4]), quat_from_euler(0, 0, 0.1)))
    inp.odom(pos, quat)
    e_pos, e_att = tracking_errors(MODEL, inp)
    assert e_pos == pytest.approx(0.5, abs=1e-12)
    assert e_att == pytest.approx(0.2, abs=1e-9)
    assert tracking_errors(MODEL, inputs(q=q)) is None


def test_placed_form_puts_the_cog_on_the_pose():
    q = FORMS["bean"]
    joints = placed_form(MODEL, q, [0.5, -0.2], -1.0)
    kin = MODEL.kinematics(q)
    np.testing.assert_allclose(np.linalg.norm(np.diff(joints, axis=0), axis=1),
                               np.linalg.norm(np.diff(kin.joints, axis=0), axis=1))
    mid = 0.5 * (joints[:-1] + joints[1:])
    np.testing.assert_allclose(MODEL.link_masses @ mid / MODEL.mass, [0.5, -0.2], atol=1e-12)


def test_the_rviz_config_and_the_foxglove_layout_name_table_topics():
    import json
    import re

    import yaml

    from halo_ros.core.interface_spec import TOPICS

    root = CONFIG.parent.parent
    paths = {t.path for t in TOPICS.values()}
    rviz = yaml.safe_load((root / "rviz" / "halo.rviz").read_text())
    manager = rviz["Visualization Manager"]
    assert manager["Global Options"]["Fixed Frame"] == FRAMES.world
    displays = {d["Class"]: d for d in manager["Displays"]}
    assert "rviz_default_plugins/TF" in displays
    markers = [d["Topic"]["Value"] for d in manager["Displays"]
               if d["Class"] == "rviz_default_plugins/MarkerArray"]
    assert "/visualizer/markers" in markers and set(markers) <= paths
    layout = json.loads((root / "foxglove" / "halo_layout.json").read_text())
    text = json.dumps(layout["configById"])
    used = set(re.findall(r'"(/[a-z_/]+)(?:\.[^"]*)?"', text)) - {"/move_base_simple/goal",
                                                                "/clicked_point", "/initialpose"}
    assert {"/visualizer/markers", "/visualizer/tracking_error", "/rotor_thrusts",
            "/mission/phase", "/diagnostics"} <= used
    assert used <= paths, used - paths
    assert layout["configById"]["3D!halo"]["followTf"] == FRAMES.base


def _every_marker_kind():
    """Inputs that make every marker of the scene (and a phase text with a non-ASCII char)."""
    q = FORMS["oval"]
    inp = inputs(q=q, thrusts=np.linspace(2.0, 14.0, 8),
                 grippers=np.array([0, 1, 2, 0, 1, 2, 0, 1], dtype=np.uint8),
                 target=(np.array([0.1, 0.2, 1.0]), quat_from_euler(0.0, 0.0, 0.4)),
                 target_form=FORMS["bean"], form=FORMS["bean"],
                 outline=(np.array([[1.0, 0.0], [2.0, 0.0], [2.0, 1.0]]), "obj", 0.05),
                 grasp=(np.array([1.4, 0.3, 0.3]), 0.7, "world"), phase="grasp: descend ✓")
    for x in np.linspace(0.0, 1.0, 7):
        inp.odom([x, 0.5 * x, 1.0], quat_from_euler(0.0, 0.1, x))
    return inp


def _marker_array(specs, sec, nanosec):
    """The MarkerArray message of a DELETEALL then ``specs``, field by field (the reference)."""
    from geometry_msgs.msg import Point
    from std_msgs.msg import ColorRGBA
    from visualization_msgs.msg import Marker, MarkerArray

    out = MarkerArray(markers=[Marker(action=Marker.DELETEALL)])
    for s in specs:
        m = Marker(ns=s.ns, id=s.id, type=getattr(Marker, s.kind), action=Marker.ADD,
                   frame_locked=True, text=s.text)
        m.header.frame_id, m.header.stamp.sec, m.header.stamp.nanosec = s.frame, sec, nanosec
        p, o = m.pose.position, m.pose.orientation
        p.x, p.y, p.z = s.position
        o.x, o.y, o.z, o.w = s.orientation
        m.scale.x, m.scale.y, m.scale.z = s.scale
        m.color = ColorRGBA(r=s.color[0], g=s.color[1], b=s.color[2], a=s.color[3])
        m.points = [Point(x=x, y=y, z=z) for x, y, z in s.points.tolist()]
        m.colors = [ColorRGBA(r=r, g=g, b=b, a=a)
                    for r, g, b, a in ([] if s.colors is None else s.colors.tolist())]
        out.markers.append(m)
    return out


def test_the_serialized_marker_array_is_the_middlewares():
    pytest.importorskip("rclpy")
    from rclpy.serialization import deserialize_message, serialize_message
    from visualization_msgs.msg import Marker, MarkerArray

    from halo_ros.tools.live_view import MARKER_TYPES, marker_array_cdr

    assert all(getattr(Marker, k) == v for k, v in MARKER_TYPES.items())
    specs = scene(MODEL, _every_marker_kind(), FRAMES, SCALE)
    assert len({m.kind for m in specs}) == 6 and len(specs) == 27
    ours = marker_array_cdr(specs, 1_700_000_000, 123_456_789)
    theirs = serialize_message(_marker_array(specs, 1_700_000_000, 123_456_789))
    got = deserialize_message(ours, MarkerArray)
    assert got == deserialize_message(theirs, MarkerArray)
    assert got.markers[-1].text == "grasp: descend ✓" and len(got.markers[-2].points) == 7
    # a guard that can fail: one point moved, or one stamp changed, is seen
    specs[0].points = specs[0].points + [0.0, 0.0, 1e-9]
    assert deserialize_message(marker_array_cdr(specs, 1_700_000_000, 123_456_789),
                               MarkerArray) != got
    assert deserialize_message(marker_array_cdr([], 1, 2), MarkerArray).markers == [
        Marker(action=Marker.DELETEALL)]


def test_the_serialized_float64_array_decodes_to_the_values():
    pytest.importorskip("rclpy")
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import Float64MultiArray

    from halo_ros.tools.cdr import float64_array_cdr, read_float64_array

    for values in ([], [0.25], [0.031, 0.0017], list(np.linspace(-1.0, 1.0, 9))):
        got = deserialize_message(float64_array_cdr(values), Float64MultiArray)
        assert got == deserialize_message(serialize_message(Float64MultiArray(data=values)),
                                          Float64MultiArray), values
        assert read_float64_array(float64_array_cdr(values)).tolist() == values


def test_the_serialized_tf_message_decodes_to_the_transforms():
    from halo_ros.tools.bags import jazzy_typestore
    from halo_ros.tools.live_view import tf_message_cdr

    inp = _every_marker_kind()
    tfs = transforms(MODEL, inp.position, inp.quat, inp.q, FRAMES)
    data = tf_message_cdr(tfs, 42, 7)
    msg = jazzy_typestore().deserialize_cdr(data, "tf2_msgs/msg/TFMessage")
    assert len(msg.transforms) == len(tfs) == 9
    for m, t in zip(msg.transforms, tfs, strict=True):
        assert (m.header.frame_id, m.child_frame_id) == (t.parent, t.child)
        assert (m.header.stamp.sec, m.header.stamp.nanosec) == (42, 7)
        tr, ro = m.transform.translation, m.transform.rotation
        assert (tr.x, tr.y, tr.z) == t.translation and (ro.x, ro.y, ro.z, ro.w) == t.rotation
    try:
        from rclpy.serialization import deserialize_message
        from tf2_msgs.msg import TFMessage
    except ImportError:  # apt ros-jazzy-tf2-msgs: not among the pip ROS wheels
        return
    assert deserialize_message(data, TFMessage).transforms[3].child_frame_id == "link3"


def test_the_scene_shares_one_frame_of_derived_data():
    from halo_ros.tools.live_view import FrameData, thrust_colours

    inp = _every_marker_kind()
    data = FrameData(MODEL, inp)
    with_data = scene(MODEL, inp, FRAMES, SCALE, data)
    assert data.__dict__.keys() >= {"kin", "fraction", "rotor_colours", "grippers", "cog",
                                    "ghost_joints", "grasp_joints"}
    for a, b in zip(with_data, scene(MODEL, inp, FRAMES, SCALE), strict=True):
        assert (a.ns, a.id, a.kind, a.color) == (b.ns, b.id, b.kind, b.color)
        np.testing.assert_array_equal(a.points, b.points)
    assert data.errors == tracking_errors(MODEL, inp)
    fr = np.linspace(-0.5, 1.5, 41)
    np.testing.assert_allclose(thrust_colours(fr), [thrust_colour(f) for f in fr])


def test_the_forms_are_kept_from_frame_to_frame_until_replaced():
    """With one memo, the ghost and the placed grasp form are derived once per message: the
    same arrays while the inputs are the same objects, the new forms' when replaced."""
    from halo_ros.tools.live_view import FrameData

    inp = _every_marker_kind()
    memo: dict = {}
    first = FrameData(MODEL, inp, memo)
    ghost, grasp = first.ghost_joints, first.grasp_joints
    again = FrameData(MODEL, inp, memo)
    assert again.ghost_joints is ghost and again.grasp_joints is grasp
    other = FORMS["oval"]
    inp.target_form = np.array(other)
    inp.grasp = (inp.grasp[0] + [0.1, 0.0, 0.0], *inp.grasp[1:])
    new = FrameData(MODEL, inp, memo)
    np.testing.assert_allclose(new.ghost_joints, MODEL.kinematics(other).joints)
    np.testing.assert_allclose(new.grasp_joints, FrameData(MODEL, inp).grasp_joints)
    np.testing.assert_allclose(new.grasp_joints[:, 0] - grasp[:, 0], 0.1, atol=1e-12)


def _serialized(msg):
    """``msg``'s bytes as the middleware sends them."""
    from rclpy.serialization import serialize_message

    return serialize_message(msg)


def test_the_input_readers_take_the_fields_from_the_bytes():
    pytest.importorskip("rclpy")
    from geometry_msgs.msg import Point32, PolygonStamped, PoseStamped
    from nav_msgs.msg import Odometry
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String, UInt8MultiArray

    from halo_ros.nodes.interfaces import joint_state, odometry
    from halo_ros.tools import cdr

    raw = _serialized
    stamp = Odometry().header.stamp
    stamp.sec, stamp.nanosec = 9, 5
    quat = quat_from_euler(0.1, -0.2, 2.5)
    odom = odometry(stamp, "world", "base_link", [1.5, -2.25, 0.75], quat, [0.1] * 3, [0.2] * 3,
                    [1e-4] * 6, [1e-3] * 6)
    frame, child, p, qu = cdr.read_odometry_pose(raw(odom))
    assert (frame, child) == ("world", "base_link")
    assert p.tolist() == [1.5, -2.25, 0.75] and qu.tolist() == list(quat)
    names = ["joint3", "joint1", "jöint2"]
    js = joint_state(names, [0.5, -1.0, 2.0], stamp, velocity=[9.0] * 3)
    got_names, q = cdr.read_joint_state(raw(js))
    assert got_names == names and q.tolist() == [0.5, -1.0, 2.0]
    arr = Float64MultiArray(data=[0.0, 8.25, 16.5, -1.0])
    arr.layout.dim = [MultiArrayDimension(label="rotor", size=4, stride=4)]
    assert cdr.read_float64_array(raw(arr)).tolist() == [0.0, 8.25, 16.5, -1.0]
    assert cdr.read_float64_array(raw(Float64MultiArray())).tolist() == []
    assert cdr.read_uint8_array(raw(UInt8MultiArray(data=[0, 1, 2, 255]))).tolist() == [
        0, 1, 2, 255]
    pose = PoseStamped()
    pose.header.frame_id = "map"
    pose.pose.position.x, pose.pose.position.z = -0.5, 1.25
    pose.pose.orientation.z, pose.pose.orientation.w = 0.6, 0.8
    frame, p, qu = cdr.read_pose_stamped(raw(pose))
    assert frame == "map" and p.tolist() == [-0.5, 0.0, 1.25] and qu.tolist() == [0, 0, .6, .8]
    poly = PolygonStamped()
    poly.header.frame_id = "obj"
    poly.polygon.points = [Point32(x=1.0, y=0.5, z=0.25), Point32(x=-2.0, y=3.0, z=0.0)]
    frame, pts = cdr.read_polygon_stamped(raw(poly))
    assert frame == "obj" and pts.tolist() == [[1.0, 0.5, 0.25], [-2.0, 3.0, 0.0]]
    assert cdr.read_string(raw(String(data="takeoff → hover"))) == "takeoff → hover"


def test_the_input_readers_read_big_endian_bytes_too():
    from halo_ros.tools import cdr
    from halo_ros.tools.bags import jazzy_typestore

    ts = jazzy_typestore()
    T = ts.types
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=3, nanosec=4),
                                      frame_id="map")

    def big(msg):
        data = bytes(ts.serialize_cdr(msg, msg.__msgtype__, little_endian=False))
        assert data[:2] == b"\x00\x00"  # big-endian encapsulation
        return data

    empty = np.zeros(0)
    js = T["sensor_msgs/msg/JointState"](header=header, name=["joint1", "jöint2"],
                                         position=np.array([0.5, -1.0]), velocity=empty,
                                         effort=empty)
    assert cdr.read_joint_state(big(js))[0] == ["joint1", "jöint2"]
    assert cdr.read_joint_state(big(js))[1].tolist() == [0.5, -1.0]
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=1.0, y=-2.0, z=0.5),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.6, w=0.8))
    frame, p, qu = cdr.read_pose_stamped(big(T["geometry_msgs/msg/PoseStamped"](
        header=header, pose=pose)))
    assert frame == "map" and p.tolist() == [1.0, -2.0, 0.5] and qu.tolist() == [0, 0, .6, .8]
    dim = T["std_msgs/msg/MultiArrayDimension"](label="rotor", size=2, stride=2)
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[dim], data_offset=0)
    arr = T["std_msgs/msg/Float64MultiArray"](layout=layout, data=np.array([8.25, -1.0]))
    assert cdr.read_float64_array(big(arr)).tolist() == [8.25, -1.0]
    pt = T["geometry_msgs/msg/Point32"]
    poly = T["geometry_msgs/msg/PolygonStamped"](
        header=header, polygon=T["geometry_msgs/msg/Polygon"](points=[pt(x=1.0, y=0.5, z=0.25)]))
    assert cdr.read_polygon_stamped(big(poly))[1].tolist() == [[1.0, 0.5, 0.25]]
    assert cdr.read_string(big(T["std_msgs/msg/String"](data="hover"))) == "hover"


def test_bytes_that_are_not_the_message_raise():
    pytest.importorskip("rclpy")
    from sensor_msgs.msg import JointState

    from halo_ros.tools import cdr

    data = _serialized(JointState(name=["joint1", "joint2"], position=[0.1, 0.2]))
    assert cdr.read_joint_state(data)[1].tolist() == [0.1, 0.2]
    huge = data[:20] + b"\xff\xff\xff\x7f" + data[24:]  # names count past the end
    for bad in (data[:60], data[:30], b"", b"\x01\x00\x00\x00" + data[4:], huge):
        with pytest.raises(cdr.CdrError):
            cdr.read_joint_state(bad)
