"""`ros2 run halo_ros form_optimizer`: the shape-adaptive grasping form as a ROS service.

Thin wiring of :class:`halo_ros.planning.form_optimizer_core.FormOptimizerCore` (the
latest-outline rule,
vertex bound and cancellation are documented there). Every time is the node clock.

Interface (names relative, types and QoS from :mod:`halo_ros.nodes.interfaces`):
- sub ``form_optimizer/object`` (geometry_msgs/PolygonStamped): the object outline, validated on
  arrival; the latest one (valid or not) is what ``optimize`` works on.
- sub ``joint_states`` (sensor_msgs/JointState, joint1..joint8): the current form, the first
  start when it is a valid closed form (``use_joint_states``). Keep-last 1 and polled when an
  optimisation is asked for (the newest is the one that counts), so its 100 Hz never wakes the
  executor.
- srv ``form_optimizer/optimize`` (std_srvs/Trigger): optimises within ``time_budget`` s;
  success + a one-line summary (CoG distance, gripper margin, iterations, starts, time, object
  mass) or the reason it failed. Never raises. An outline arriving during the run cancels it
  (answer: "outline changed during the optimisation ...").
- pub ``form_optimizer/form`` (sensor_msgs/JointState, rad) and ``form_optimizer/grasp_pose``
  (geometry_msgs/PoseStamped in the outline's frame: position = the solution's robot CoG x, y
  (within ``cog_tolerance`` of the object CoG) at the outline's z; orientation = the base-link
  heading q_psi about z), transient-local, on success.
- pub ``form_optimizer/markers`` (visualization_msgs/MarkerArray): object, links, guards,
  contacts, object and robot CoG of the last result (also of a failed best attempt).
- pub ``diagnostics`` every ``diagnostics_period`` s, also while an optimisation runs.

The node runs on one executor thread (:func:`halo_ros.nodes.common.spin`); the service is a
:class:`~halo_ros.nodes.worker_service.WorkerService`: the executor takes each request, a worker
thread of the node waits for the answer while the optimisation runs in a child process
(:class:`~halo_ros.planning.form_optimizer_core.ProcessRunner`). The executor keeps serving the
outline, ``/clock`` and the diagnostics timer meanwhile, and SIGINT reaches the node (OSQP's own
SIGINT handler would swallow it in a process that solves QPs). Shutdown cancels the run, ends
the child process and waits for the worker before the node is destroyed (a run cut short by
SIGINT, which shuts the context down, gets no answer).
Parameters: :data:`halo_ros.planning.form_optimizer_core.FormOptimizerParams`.
"""

from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np
from geometry_msgs.msg import Point, PolygonStamped, PoseStamped
from rclpy.node import Node
from std_msgs.msg import ColorRGBA
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

from halo_ros.core.geometry import Polygon
from halo_ros.core.model import RobotModel
from halo_ros.nodes.common import (
    SchemaParams,
    load_node_config,
    node_time,
    run_node,
    status_array,
)
from halo_ros.nodes.interfaces import (
    joint_names,
    joint_state,
    joint_vector,
    publisher,
    subscription,
)
from halo_ros.nodes.sender import Newest
from halo_ros.nodes.worker_service import WorkerService
from halo_ros.planning.form_optimizer import FormResult
from halo_ros.planning.form_optimizer_core import (
    NODE,
    FormAnswer,
    FormOptimizerCore,
    FormOptimizerParams,
    GraspPose,
    ProcessRunner,
    object_samples,
)

#: The node's parameter schema.
PARAMS = FormOptimizerParams


def _yaw_quaternion(psi: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by psi rad about z."""
    return 0.0, 0.0, math.sin(0.5 * psi), math.cos(0.5 * psi)


class FormOptimizerNode(Node):
    """ROS wrapper of :class:`FormOptimizerCore`."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE, **kwargs)
        cfg = load_node_config(self)
        self.params = SchemaParams(self, PARAMS, cfg, on_change=self._on_params)
        p = self.params.value
        self.model = RobotModel(cfg.robot)
        self.names = joint_names(self.model.n)
        self.core = FormOptimizerCore(self.model, p, object_samples(cfg),
                                outline_topic=self.resolve_topic_name(f"{NODE}/object"),
                                runner=ProcessRunner())
        self.context.on_shutdown(self.core.close)

        self.form_pub = publisher(self, f"{NODE}/form")
        self.pose_pub = publisher(self, f"{NODE}/grasp_pose")
        self.marker_pub = publisher(self, f"{NODE}/markers")
        self.diag_pub = publisher(self, "diagnostics")
        subscription(self, f"{NODE}/object", self._on_object)
        # polled: only the newest matters, when a run starts
        self._joints = Newest(self, "joint_states") if p.use_joint_states else None
        # answered on its own thread: the executor serves the inputs while a run waits
        self._optimize = WorkerService(self, f"{NODE}/optimize", self._on_optimize)
        if p.diagnostics_period > 0.0:
            self.create_timer(p.diagnostics_period, self._publish_diagnostics)
        if p.initial_object:
            self.core.load_sample(node_time(self), p.initial_object, p.initial_object_frame)
        self.get_logger().info(f"ready: {len(self.core.samples)} sample outlines, "
                               f"initial object {p.initial_object or '(none)'}")

    def _on_params(self, params: Any) -> None:
        self.core.set_params(params)

    def destroy_node(self) -> None:
        """Cancel a running optimisation, let the service worker send its answer, then free
        the node (nothing is sent through a destroyed handle)."""
        self.core.close()
        self._optimize.destroy()
        if self._joints is not None:
            self._joints.destroy()
        super().destroy_node()

    # ---------------------------------------------------------------- inputs
    def _on_object(self, msg: PolygonStamped) -> None:
        pts = msg.polygon.points
        zs = [p.z for p in pts]
        z = float(np.mean(zs)) if zs and all(math.isfinite(v) for v in zs) else 0.0
        err = self.core.outline(node_time(self), [(p.x, p.y) for p in pts], msg.header.frame_id, z)
        if err:
            self.get_logger().warn(f"outline rejected: {err}")

    def _take_joints(self) -> None:
        """The newest joint_states waiting (keep-last 1) to the core, when it is valid."""
        newest = self._joints.take() if self._joints is not None else None
        if newest is not None:
            q, _ = joint_vector(newest, self.names)
            if q is not None:
                self.core.joint_states(node_time(self), q)

    # ---------------------------------------------------------------- service
    def _on_optimize(self, request: Trigger.Request, response: Trigger.Response
                     ) -> Trigger.Response:
        try:
            self._take_joints()
            answer = self.core.optimize(node_time(self))
            self._publish(answer)
            response.success, response.message = answer.success, answer.message
        except Exception as exc:  # noqa: BLE001 - the service must always answer
            response.success, response.message = False, f"internal error: {exc!r}"
        if not self.context.ok():  # stopped (the context is shut down): nothing to log to
            return response
        if response.success:
            self.get_logger().info(response.message)
        else:
            self.get_logger().warn(response.message)
        return response

    def _publish(self, answer: FormAnswer) -> None:
        stamp = self.get_clock().now().to_msg()
        if answer.publishable:
            self.form_pub.publish(joint_state(self.names, answer.q, stamp))
            self.pose_pub.publish(self._pose_msg(answer.grasp, stamp))
        if answer.result is not None and not answer.superseded and answer.outline is not None:
            o = answer.outline
            self.marker_pub.publish(self._markers(o.polygon, answer.result, o.frame_id, o.z,
                                                  stamp))

    # ---------------------------------------------------------------- outputs
    @staticmethod
    def _pose_msg(grasp: GraspPose, stamp: Any) -> PoseStamped:
        msg = PoseStamped()
        msg.header.stamp = stamp
        msg.header.frame_id = grasp.frame_id
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = grasp.x, grasp.y, grasp.z
        qx, qy, qz, qw = _yaw_quaternion(grasp.psi)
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
        self.diag_pub.publish(status_array(self, self.core.diagnostics(node_time(self))))


def main(args: list[str] | None = None) -> None:
    """Entry point: one executor thread and the service's worker thread."""
    sys.exit(run_node(FormOptimizerNode, args))


if __name__ == "__main__":
    main()
