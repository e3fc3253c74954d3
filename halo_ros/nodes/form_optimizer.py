"""`ros2 run halo_ros form_optimizer`: the shape-adaptive grasping form as a ROS service.

Interface (DESIGN.md §2; all names relative):
- sub ``form_optimizer/object`` (geometry_msgs/PolygonStamped): the object outline, validated on
  arrival; the latest one (valid or not) is what ``optimize`` works on.
- sub ``joint_states`` (sensor_msgs/JointState, names joint1..joint8): the current form, the first
  start when it is a valid closed form (``use_joint_states``).
- srv ``form_optimizer/optimize`` (std_srvs/Trigger): runs :class:`halo_ros.planning.form_opt.
  FormOptimizer` within ``time_budget`` s; success + a one-line summary (CoG distance, iterations,
  time, object mass) or the reason it failed. Never raises: a bad outline, no outline, an invalid
  parameter or an exhausted budget is success=false with the reason.
- pub ``form_optimizer/form`` (sensor_msgs/JointState, joint1..joint8, rad) and
  ``form_optimizer/grasp_pose`` (geometry_msgs/PoseStamped in the outline's frame: position =
  where the robot CoG must be = the solution's robot CoG x, y (``FormResult.grasp_position``,
  within ``cog_tolerance`` of the object CoG) at the outline's z; orientation = the base-link
  heading q_psi about z), both transient-local, on success only.
- pub ``form_optimizer/markers`` (visualization_msgs/MarkerArray, transient-local): object,
  links, guards, contacts (grippers), object and robot CoG, of the last result (also of a failed
  best attempt, so one can see why).
- pub ``diagnostics``.

The optimizer parameters are re-read at every call, so ``ros2 param set`` takes effect on the
next ``optimize``. The service runs in its own callback group: with the multi-threaded executor
the outline and joint-state subscriptions keep being served during an optimisation.
"""

from __future__ import annotations

import math
import sys
import threading
from dataclasses import fields
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Point, PolygonStamped, PoseStamped
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.exceptions import ParameterUninitializedException
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import ColorRGBA
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

from halo_ros.core.config import ConfigError
from halo_ros.core.geometry import Polygon, PolygonError
from halo_ros.core.model import RobotModel
from halo_ros.nodes.common import (
    ERROR,
    LATCHED_QOS,
    OK,
    STREAM_QOS,
    WARN,
    declare_params,
    diagnostic_array,
    diagnostic_status,
    load_node_config,
    run_node,
)
from halo_ros.planning.form_opt import FormOptimizer, FormParams, FormResult, sample_objects

NAME = "form_optimizer"
NODE_DEFAULTS: dict[str, Any] = {
    "object_mass": 1.25,
    "use_joint_states": True,
    "initial_object": "",
    "initial_object_frame": "world",
    "diagnostics_period": 1.0,
}
SPECS = {
    "object_mass": ("kg, the object's mass (reported with the result)", 0.0, 1000.0),
    "time_budget": ("s, wall-time budget of one optimisation", 1e-3, 600.0),
    "max_iterations": ("iteration budget per start", 1, 100000),
    "cog_tolerance": ("m, converged when the 2-D CoG distance is below", 1e-5, 1.0),
    "contact_d_s": ("m, every gripper at least this far inside the outline", 0.0, 1.0),
    "diagnostics_period": ("s between diagnostics (0 = none)", 0.0, 3600.0),
}


def _form_defaults() -> dict[str, Any]:
    base = FormParams()
    out: dict[str, Any] = {}
    for f in fields(FormParams):
        v = getattr(base, f.name)
        out[f.name] = [float(x) for x in v] if isinstance(v, tuple) else v
    return out


def _yaw_quaternion(psi: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by psi rad about z."""
    return 0.0, 0.0, math.sin(0.5 * psi), math.cos(0.5 * psi)


class FormOptimizerNode(Node):
    """Thin ROS wrapper of :class:`halo_ros.planning.form_opt.FormOptimizer`."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NAME, **kwargs)
        cfg = load_node_config(self)
        node_cfg = cfg.node_params(NAME)
        self.form_names = list(FormParams.__dataclass_fields__)
        self.values = declare_params(self, {**_form_defaults(), **NODE_DEFAULTS}, cfg, SPECS)
        cog = node_cfg.get("object_cog") or []
        desc = ParameterDescriptor(description="[x, y] m object CoG in the outline frame; "
                                               "empty/unset = area centroid")
        if cog:
            self.declare_parameter("object_cog", [float(c) for c in cog], desc)
        else:
            self.declare_parameter("object_cog", Parameter.Type.DOUBLE_ARRAY, desc)
        self.model = RobotModel(cfg.robot)
        try:
            FormParams.from_dict(self.values)
            self.samples = sample_objects(node_cfg)
        except (ValueError, PolygonError) as exc:
            raise ConfigError(f"{NAME}: {exc}") from exc
        self._lock = threading.Lock()
        self._outline: tuple[Polygon | None, str, str, float] | None = None  # poly, err, frame, z
        self._current_q: np.ndarray | None = None
        self._last: FormResult | None = None
        self._last_message = "no optimisation yet"
        self._calls = 0

        self.form_pub = self.create_publisher(JointState, f"{NAME}/form", LATCHED_QOS)
        self.pose_pub = self.create_publisher(PoseStamped, f"{NAME}/grasp_pose", LATCHED_QOS)
        self.marker_pub = self.create_publisher(MarkerArray, f"{NAME}/markers", LATCHED_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, "diagnostics", 10)
        subs = MutuallyExclusiveCallbackGroup()
        self.create_subscription(PolygonStamped, f"{NAME}/object", self._on_object, 10,
                                 callback_group=subs)
        if self.values["use_joint_states"]:
            self.create_subscription(JointState, "joint_states", self._on_joints, STREAM_QOS,
                                     callback_group=subs)
        self.create_service(Trigger, f"{NAME}/optimize", self._on_optimize,
                            callback_group=MutuallyExclusiveCallbackGroup())
        period = float(self.values["diagnostics_period"])
        if period > 0.0:
            self.create_timer(period, self._publish_diagnostics, callback_group=subs)
        name = str(self.values["initial_object"])
        if name:
            if name not in self.samples:
                raise ConfigError(f"{NAME}: initial_object {name!r} is not a sample "
                                  f"({', '.join(self.samples)})")
            self._outline = (self.samples[name], "", str(self.values["initial_object_frame"]),
                             0.0)
        self.get_logger().info(f"ready: {len(self.samples)} sample outlines, "
                               f"initial object {name or '(none)'}")

    # ---------------------------------------------------------------- inputs
    def _on_object(self, msg: PolygonStamped) -> None:
        pts = [(p.x, p.y) for p in msg.polygon.points]
        zs = [p.z for p in msg.polygon.points]
        z = float(np.mean(zs)) if zs and all(math.isfinite(v) for v in zs) else 0.0
        try:
            poly: Polygon | None = Polygon.from_points(pts)
            err = ""
        except PolygonError as exc:
            poly, err = None, str(exc)
            self.get_logger().warn(f"outline rejected: {err}")
        with self._lock:
            self._outline = (poly, err, msg.header.frame_id, z)

    def _on_joints(self, msg: JointState) -> None:
        n = self.model.n
        index = {name: i for i, name in enumerate(msg.name)}
        try:
            q = np.array([msg.position[index[f"joint{k + 1}"]] for k in range(n)], dtype=float)
        except (KeyError, IndexError):
            return
        with self._lock:
            self._current_q = q

    # ---------------------------------------------------------------- service
    def _form_params(self) -> tuple[FormParams, float, np.ndarray | None]:
        """Current optimizer parameters, object mass (kg) and object CoG (or None)."""
        vals = {k: self.get_parameter(k).value for k in self.form_names}
        params = FormParams.from_dict(vals)
        mass = float(self.get_parameter("object_mass").value)
        if not (math.isfinite(mass) and mass >= 0.0):
            raise ValueError(f"object_mass must be finite and >= 0, got {mass}")
        try:
            cog_v = self.get_parameter("object_cog").value
        except ParameterUninitializedException:  # declared without a value: area centroid
            cog_v = None
        cog = None
        if cog_v is not None and len(cog_v) > 0:
            if len(cog_v) != 2:
                raise ValueError(f"object_cog must be [x, y] or empty, got {list(cog_v)}")
            cog = np.asarray(cog_v, dtype=float)
        return params, mass, cog

    def _on_optimize(self, request: Trigger.Request, response: Trigger.Response
                     ) -> Trigger.Response:
        self._calls += 1
        try:
            response.success, response.message = self._optimize()
        except Exception as exc:  # noqa: BLE001 - the service must always answer
            response.success, response.message = False, f"internal error: {exc!r}"
            self.get_logger().error(response.message)
        self._last_message = response.message
        return response

    def _optimize(self) -> tuple[bool, str]:
        with self._lock:
            outline, current = self._outline, self._current_q
        if outline is None:
            topic = self.resolve_topic_name(f"{NAME}/object")
            return False, f"no outline yet: publish a geometry_msgs/PolygonStamped on {topic}"
        poly, err, frame, z = outline
        if poly is None:
            return False, f"bad outline: {err}"
        try:
            params, mass, cog = self._form_params()
        except ValueError as exc:
            return False, f"invalid parameter: {exc}"
        res = FormOptimizer(self.model, params).optimize(poly, cog, initial_q=current)
        self._last = res
        stamp = self.get_clock().now().to_msg()
        if res.success:
            self.form_pub.publish(self._form_msg(res, stamp))
            self.pose_pub.publish(self._pose_msg(res, frame, z, stamp))
        self.marker_pub.publish(self._markers(poly, res, frame, z, stamp))
        msg = f"{res.summary()}; object mass {mass:g} kg"
        if res.success:
            self.get_logger().info(msg)
        else:
            self.get_logger().warn(msg)
        return res.success, msg

    # ---------------------------------------------------------------- outputs
    def _form_msg(self, res: FormResult, stamp: Any) -> JointState:
        msg = JointState()
        msg.header.stamp = stamp
        msg.name = [f"joint{k + 1}" for k in range(self.model.n)]
        msg.position = [float(v) for v in res.q]
        return msg

    @staticmethod
    def _pose_msg(res: FormResult, frame: str, z: float, stamp: Any) -> PoseStamped:
        msg = PoseStamped()
        msg.header.stamp = stamp
        msg.header.frame_id = frame
        msg.pose.position.x = float(res.grasp_position[0])  # the solution's robot CoG
        msg.pose.position.y = float(res.grasp_position[1])
        msg.pose.position.z = float(z)
        qx, qy, qz, qw = _yaw_quaternion(float(res.pose[2]))
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = qx, qy, qz, qw
        return msg

    def _markers(self, poly: Polygon, res: FormResult, frame: str, z: float, stamp: Any
                 ) -> MarkerArray:
        m = self.model
        kin = m.kinematics(res.q)
        joints = m.to_world(res.pose, kin.joints)
        rotors = m.to_world(res.pose, kin.rotors)
        grippers = m.to_world(res.pose, m.gripper_points(res.q, kin))
        out = MarkerArray()
        clear = Marker()
        clear.action = Marker.DELETEALL
        out.markers.append(clear)

        def marker(ns: str, mid: int, kind: int, rgba: tuple[float, ...], scale: float,
                   pts: np.ndarray | None = None) -> Marker:
            mk = Marker()
            mk.header.frame_id = frame
            mk.header.stamp = stamp
            mk.ns, mk.id, mk.type, mk.action = ns, mid, kind, Marker.ADD
            mk.pose.orientation.w = 1.0
            mk.scale.x = mk.scale.y = mk.scale.z = scale
            mk.color = ColorRGBA(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])
            if pts is not None:
                mk.points = [Point(x=float(x), y=float(y), z=z) for x, y in pts]
            out.markers.append(mk)
            return mk

        outline = np.vstack([poly.vertices, poly.vertices[:1]])
        marker("object", 0, Marker.LINE_STRIP, (0.9, 0.1, 0.1, 1.0), 0.02, outline)
        ok = res.success
        marker("links", 0, Marker.LINE_STRIP, (0.1, 0.1, 0.1, 1.0) if ok else (0.6, 0.3, 0.0, 1.0),
               0.03, joints)
        for i, c in enumerate(rotors):
            g = marker("guards", i, Marker.CYLINDER, (0.4, 0.6, 0.9, 0.35),
                       2.0 * m.params.guard_radius)
            g.scale.z = 0.01
            g.pose.position.x, g.pose.position.y, g.pose.position.z = float(c[0]), float(c[1]), z
        marker("contacts", 0, Marker.SPHERE_LIST, (1.0, 0.85, 0.0, 1.0), 0.06, grippers)
        marker("cog", 0, Marker.SPHERE_LIST, (0.4, 0.0, 0.0, 1.0), 0.05, res.object_cog[None])
        marker("cog", 1, Marker.SPHERE_LIST, (0.0, 0.2, 0.9, 1.0), 0.04, res.robot_cog[None])
        return out

    def _publish_diagnostics(self) -> None:
        with self._lock:
            outline = self._outline
        res = self._last
        values: dict[str, Any] = {"optimisations": self._calls,
                                  "object_mass_kg": float(self.get_parameter("object_mass").value)}
        if outline is None:
            level, text = WARN, "no outline yet"
        elif outline[0] is None:
            level, text = ERROR, f"bad outline: {outline[1]}"
        else:
            values["outline_vertices"] = len(outline[0].vertices)
            values["outline_area_m2"] = float(outline[0].area)
            level, text = OK, "ready"
        if res is not None:
            values.update({"converged": res.success, "cog_distance_m": res.cog_distance,
                           "iterations": res.iterations, "time_s": res.elapsed})
            if not res.success and level == OK:
                level, text = WARN, "last optimisation failed"
        values["last_result"] = self._last_message
        self.diag_pub.publish(diagnostic_array(self, [diagnostic_status(self, level, text,
                                                                        values)]))


def main(args: list[str] | None = None) -> None:
    """Entry point: spin with two threads (service + subscriptions)."""
    sys.exit(run_node(FormOptimizerNode, args, threads=2))


if __name__ == "__main__":
    main()
