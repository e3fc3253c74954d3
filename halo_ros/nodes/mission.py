"""`ros2 run halo_ros mission`: the paper's experiments as a sequence of phases, on the robot.

A thin wrapper around :class:`halo_ros.planning.mission_core.MissionCore` (phases, preconditions,
timeouts, abort and pause are there): every 1 / ``rate_hz`` s the core gets the latest inputs and
the node clock (``use_sim_time`` drives it), and the node sends what it asks for.

Interface (all names relative, through :mod:`halo_ros.nodes.interfaces`):
- srv ``mission/start``, ``mission/abort``, ``mission/pause``, ``mission/resume``
  (std_srvs/Trigger): run the configured experiments (``experiments``, object ``object_*``) /
  hold, land where it is and disarm / hold the current setpoint / go on. A refusal (a mission
  running, another mission node of this name in the graph, stale odom or joint_states, the
  controller already armed, ...) is success=false with the reason.
- pub ``mission/phase`` (std_msgs/String, transient-local): the phase now running (``idle``
  before the first start; ``done``; ``aborted``).
- pub ``target_pose`` (CoG setpoint and base heading in the flight controller's
  ``world_frame``) at ``rate_hz`` while a mission runs, ``target_form``,
  ``form_optimizer/object`` (the configured outline, in that frame too),
  ``grippers/command`` (the release), ``diagnostics``.
- sub ``odom``, ``joint_states`` (the newest of each, taken at each step and before a start:
  keep-last 1, polled), ``flight_controller/armed``, ``grippers/state``,
  ``form_optimizer/object`` (the outline when ``object_sample`` is empty),
  ``form_optimizer/form``, ``form_optimizer/grasp_pose`` (an outline or grasp pose in
  another frame than ``world_frame`` is dropped with a warning).
- clients ``flight_controller/arm``, ``form_optimizer/optimize``, ``grippers/set`` and the
  flight controller's parameter service (payload feed-forward: ``payload_mass``,
  ``payload_offset``). A request waits until its service is available; the core's
  ``answer_timeout`` bounds the wait.
"""

from __future__ import annotations

import math
import sys
import threading
from typing import Any

import numpy as np
from geometry_msgs.msg import PolygonStamped, PoseStamped
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.node import Node
from std_msgs.msg import String, UInt8MultiArray
from std_srvs.srv import SetBool, Trigger

from halo_ros.core.rotation import quat_to_matrix
from halo_ros.nodes import interfaces as itf
from halo_ros.nodes.common import (
    SchemaParams,
    flight_frames,
    load_node_config,
    node_time,
    run_node,
    status_array,
    twins,
)
from halo_ros.nodes.sender import Newest
from halo_ros.planning import mission_core as M
from halo_ros.planning.planner import key_forms

NAME = "mission"
PARAMS = M.MissionParams
#: Client of each request kind (service name).
SERVICE_OF = {M.ARM: "flight_controller/arm", M.OPTIMIZE_REQ: "form_optimizer/optimize",
              M.GRIPPERS: "grippers/set", M.PAYLOAD_REQ: "flight_controller/set_parameters"}


class MissionNode(Node):
    """ROS wrapper of :class:`MissionCore` (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NAME, **kwargs)
        config = load_node_config(self)
        self.params = SchemaParams(self, PARAMS, config)
        p = self.params.value
        self.core = M.MissionCore(p, config.robot, key_forms(config),
                                  M.configured_object(p, config))
        self.names = itf.joint_names(config.robot.n_links)
        self.world_frame, _ = flight_frames(config)
        self.lock = threading.Lock()
        self.obs = M.MissionObs()
        self._queued: list[M.Request] = []  # waiting for their service to be available
        self.last_phase = ""

        self.phase_pub = itf.publisher(self, "mission/phase")
        self.target_pub = itf.publisher(self, "target_pose")
        self.form_pub = itf.publisher(self, "target_form")
        self.object_pub = itf.publisher(self, "form_optimizer/object")
        self.gripper_pub = itf.publisher(self, "grippers/command")
        self.diag_pub = itf.publisher(self, "diagnostics")
        # 100 Hz inputs of a 25 Hz step: the newest of each, taken when the core needs it
        self._odom_in, self._joints_in = Newest(self, "odom"), Newest(self, "joint_states")
        itf.subscription(self, "flight_controller/armed", self._on_armed)
        itf.subscription(self, "faults", self._on_fault)
        itf.subscription(self, "grippers/state", self._on_grippers)
        itf.subscription(self, "form_optimizer/object", self._on_outline)
        itf.subscription(self, "form_optimizer/form", self._on_form)
        itf.subscription(self, "form_optimizer/grasp_pose", self._on_grasp_pose)
        self.clients_ = {
            M.ARM: itf.client(self, SERVICE_OF[M.ARM]),
            M.OPTIMIZE_REQ: itf.client(self, SERVICE_OF[M.OPTIMIZE_REQ]),
            M.GRIPPERS: itf.client(self, SERVICE_OF[M.GRIPPERS]),
            M.PAYLOAD_REQ: self.create_client(SetParameters, SERVICE_OF[M.PAYLOAD_REQ]),
        }
        for name, cb in (("mission/start", self._on_start), ("mission/abort", self._on_abort),
                         ("mission/pause", self._on_pause),
                         ("mission/resume", self._on_resume)):
            itf.service(self, name, cb)
        self._publish_phase([M.IDLE])
        self.create_timer(1.0 / p.rate_hz, self._step)
        self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info(
            f"mission ready: experiments {', '.join(p.experiments) or '(none)'}, object "
            f"{p.object_sample or 'from form_optimizer/object'}")

    # ---------------------------------------------------------------- inputs
    def destroy_node(self) -> None:
        self._odom_in.destroy()
        self._joints_in.destroy()
        super().destroy_node()

    def _take_inputs(self, now: float) -> None:
        """The newest odom and joint_states since the last take into the observation (caller
        holds the lock), stamped ``now`` (the node clock)."""
        odom = self._odom_in.take()
        if odom is not None:
            self._read_odom(odom, now)
        joints = self._joints_in.take()
        if joints is not None:
            q, _ = itf.joint_vector(joints, self.names)
            if q is not None:
                self.obs.joints_time, self.obs.q = now, q

    def _read_odom(self, msg: Any, now: float) -> None:
        """A finite, unit-quaternion odom into the observation (anything else is refused: the
        previous sample stays): position (world), unit quaternion, velocity in world (the
        message's twist is in base_link)."""
        p, o, v = msg.pose.pose.position, msg.pose.pose.orientation, msg.twist.twist.linear
        values = (p.x, p.y, p.z, o.x, o.y, o.z, o.w, v.x, v.y, v.z)
        n = math.sqrt(o.x * o.x + o.y * o.y + o.z * o.z + o.w * o.w)
        if not (all(map(math.isfinite, values)) and 0.9 < n < 1.1):
            return
        quat = np.array(values[3:7]) / n
        self.obs.odom_time, self.obs.position, self.obs.quat = now, np.array(values[:3]), quat
        self.obs.velocity = quat_to_matrix(quat) @ np.array(values[7:10])

    def _on_armed(self, msg: Any) -> None:
        with self.lock:
            self.obs.armed = bool(msg.data)

    def _on_fault(self, msg: Any) -> None:
        with self.lock:
            self.obs.faults.append(str(msg.data))

    def _on_grippers(self, msg: Any) -> None:
        with self.lock:
            self.obs.grippers_time = node_time(self)
            self.obs.grippers = np.frombuffer(bytes(msg.data), dtype=np.uint8).copy()

    def _in_world(self, topic: str, msg: Any) -> bool:
        """True when ``msg`` is in ``world_frame``: the mission flies in world coordinates, and
        an outline or grasp pose in another frame is dropped (one warning per 10 s)."""
        if msg.header.frame_id == self.world_frame:
            return True
        self.get_logger().warning(f"{topic}: frame_id {msg.header.frame_id!r} is not "
                                  f"{self.world_frame!r}: ignored", throttle_duration_sec=10.0)
        return False

    def _on_outline(self, msg: Any) -> None:
        if not self._in_world("form_optimizer/object", msg):
            return
        pts = np.array([[pt.x, pt.y] for pt in msg.polygon.points], dtype=float).reshape(-1, 2)
        zs = [pt.z for pt in msg.polygon.points]
        z = float(np.mean(zs)) if zs else 0.0
        with self.lock:
            self.obs.outline = (node_time(self), pts, z)

    def _on_form(self, msg: Any) -> None:
        q, _ = itf.joint_vector(msg, self.names)
        if q is not None:
            with self.lock:
                self.obs.form = (node_time(self), q)

    def _on_grasp_pose(self, msg: Any) -> None:
        if not self._in_world("form_optimizer/grasp_pose", msg):
            return
        p, o = msg.pose.position, msg.pose.orientation
        yaw = M.wrap_angle(2.0 * math.atan2(o.z, o.w))
        with self.lock:
            self.obs.grasp_pose = (node_time(self), np.array([p.x, p.y, p.z]), yaw)

    # ---------------------------------------------------------------- operator
    def _operator(self, response: Any, ok: bool, msg: str, what: str) -> Any:
        response.success, response.message = ok, msg
        if ok:  # one severity per logger call site (rclpy)
            self.get_logger().info(f"{what}: {msg}")
        else:
            self.get_logger().warn(f"{what}: {msg}")
        return response

    def _on_start(self, request: Trigger.Request, response: Trigger.Response) -> Any:
        with self.lock:
            now = node_time(self)
            self._take_inputs(now)
            ok, msg = self.core.start(now, self.obs, twins(self))
        return self._operator(response, ok, msg, "mission/start")

    def _on_abort(self, request: Trigger.Request, response: Trigger.Response) -> Any:
        with self.lock:
            ok, msg = self.core.abort(node_time(self))
        return self._operator(response, ok, msg, "mission/abort")

    def _on_pause(self, request: Trigger.Request, response: Trigger.Response) -> Any:
        with self.lock:
            ok, msg = self.core.pause(node_time(self))
        return self._operator(response, ok, msg, "mission/pause")

    def _on_resume(self, request: Trigger.Request, response: Trigger.Response) -> Any:
        with self.lock:
            ok, msg = self.core.resume(node_time(self))
        return self._operator(response, ok, msg, "mission/resume")

    # -------------------------------------------------------------------- step
    def _step(self) -> None:
        now = node_time(self)
        with self.lock:
            self._take_inputs(now)
            cmd = self.core.step(now, self.obs)
            flying = self.core.running or self.core.aborting
        for line in cmd.log:
            self.get_logger().info(line)
        self._publish_phase(cmd.phases)
        stamp = self.get_clock().now().to_msg()
        if cmd.setpoint is not None and flying:
            self.target_pub.publish(self._setpoint_msg(stamp, *cmd.setpoint))
        if cmd.target_form is not None:
            self.form_pub.publish(itf.joint_state(self.names, cmd.target_form, stamp))
        if cmd.object_outline is not None:
            self.object_pub.publish(self._outline_msg(stamp, *cmd.object_outline))
        if cmd.gripper_command is not None:
            self.gripper_pub.publish(UInt8MultiArray(data=[int(v) for v in
                                                           cmd.gripper_command]))
        self._queued.extend(cmd.requests)
        self._send_requests()
        if any(p.startswith(M.ABORTED) for p in cmd.phases):
            self._publish_diagnostics()

    def _setpoint_msg(self, stamp: Any, pos: Any, yaw: float) -> PoseStamped:
        """target_pose: CoG position ``pos`` (m) and base heading ``yaw`` (rad) in the flight
        controller's ``world_frame`` (any other frame it refuses)."""
        return itf.pose_stamped(stamp, self.world_frame, pos, M.yaw_quat(yaw))

    def _outline_msg(self, stamp: Any, outline: Any, z: float) -> PolygonStamped:
        """form_optimizer/object: the outline's (n, 2) xy (m) at height ``z`` in
        ``world_frame``, so the grasp pose comes back in the frame the mission flies in."""
        return itf.polygon(stamp, self.world_frame, [(x, y, z) for x, y in outline])

    def _publish_phase(self, phases: list[str]) -> None:
        for ph in phases:
            self.phase_pub.publish(String(data=ph))
            self.last_phase = ph

    def _send_requests(self) -> None:
        waiting = []
        for r in self._queued:
            cli = self.clients_[r.kind]
            if not cli.service_is_ready():
                waiting.append(r)
                continue
            fut = cli.call_async(self._request_msg(r))
            fut.add_done_callback(lambda f, r=r: self._answered(r, f))
        self._queued = waiting

    @staticmethod
    def _request_msg(r: M.Request) -> Any:
        if r.kind in (M.ARM, M.GRIPPERS):
            return SetBool.Request(data=bool(r.value))
        if r.kind == M.OPTIMIZE_REQ:
            return Trigger.Request()
        mass, offset = r.value
        req = SetParameters.Request()
        req.parameters = [
            ParameterMsg(name="payload_mass", value=ParameterValue(
                type=ParameterType.PARAMETER_DOUBLE, double_value=float(mass))),
            ParameterMsg(name="payload_offset", value=ParameterValue(
                type=ParameterType.PARAMETER_DOUBLE_ARRAY,
                double_array_value=[float(v) for v in offset])),
        ]
        return req

    def _answered(self, r: M.Request, fut: Any) -> None:
        try:
            res = fut.result()
        except Exception as exc:  # noqa: BLE001 - the service failed: the mission decides
            answer = M.Answer(r.id, False, f"{SERVICE_OF[r.kind]} failed: {exc}")
        else:
            if r.kind == M.PAYLOAD_REQ:
                bad = [x.reason for x in res.results if not x.successful]
                answer = M.Answer(r.id, not bad, bad[0] if bad else "payload set")
            else:
                answer = M.Answer(r.id, bool(res.success), str(res.message))
        with self.lock:
            self.obs.answers.append(answer)

    def _publish_diagnostics(self) -> None:
        with self.lock:
            statuses = self.core.diagnostics(node_time(self))
        self.diag_pub.publish(status_array(self, statuses))


def main(args: list[str] | None = None) -> None:
    """Entry point."""
    sys.exit(run_node(MissionNode, args))


if __name__ == "__main__":
    main()
