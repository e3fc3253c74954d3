"""`ros2 run halo_ros flight_controller`: fully-actuated control + allocation at a fixed rate.

A thin node around :class:`halo_ros.core.flight_core.FlightCore` (arming, input rules, flight
envelope, failsafe and the PID + allocation live there; its module docstring states the rules).
This node declares the parameters of :class:`~halo_ros.core.flight_core.FlightParams`, converts
messages, calls ``core.step(now)`` on its timer with the node clock (``use_sim_time`` drives it),
publishes what the step returns and logs the core's events once.

Interface (names relative, types and QoS from :mod:`halo_ros.nodes.interfaces`):
- sub ``odom`` (nav_msgs/Odometry): pose of ``base_link`` in ``world`` (frame ids must be
  ``world_frame`` / ``base_frame``), twist in the child frame, as nav_msgs specifies.
- sub ``joint_states`` (sensor_msgs/JointState): joint1..jointN by name (each exactly once),
  rad; velocities, when present and valid, carry the angles over a late sample. The newest one
  is taken at the start of each cycle (keep-last 1, polled: 100 Hz into a 200 Hz loop).
- sub ``target_pose`` (geometry_msgs/PoseStamped, frame ``world_frame``): desired CoG position
  and base-link attitude. At arming the target resets to "hold here": send targets after arming.
- sub ``joint_targets`` (sensor_msgs/JointState): the planner's targets, the newest taken at
  each cycle (keep-last 1, polled: a burst costs one message a cycle); without joint_states
  the form is extrapolated toward them (``FlightCore.joint_targets``).
- sub ``battery`` (sensor_msgs/BatteryState): the flight pack's voltage, taken at each cycle
  with its publisher's GID; filtered per publisher, the lowest fresh one judged per cell of
  ``robot.battery_cells`` (low: arming refused; critical in flight: land).
- pub ``faults`` (std_msgs/String): one report per detected fault (rotor loss, take-off refused,
  lost joint feedback, lost odom, a stopped target stream, a critical battery),
  ``<kind>: <detected>: <done>``.
- pub ``rotor_thrusts`` (std_msgs/Float64MultiArray): N per rotor, link order, every cycle; all
  zeros while disarmed, landed, cut or crashed. ``layout.dim[0]`` (label, size N, stride N)
  carries this process's sender tag ``<node>#<8 hex>``, a label for readers (the bridge
  identifies a sender by its publisher GID).
- pub ``wrench_cmd`` (geometry_msgs/WrenchStamped) while armed: the desired wrench at the CoG in
  ``base_link`` axes (header.frame_id = ``base_frame``; the reference point is the CoG;
  header.stamp = the cycle's due time on the node clock, which the simulator's clock gate
  follows).
- pub ``flight_controller/payload_estimate`` (geometry_msgs/WrenchStamped, frame
  ``base_frame``, at the ring CoG) while armed at ``PAYLOAD_RATE``: the online estimate of the
  carried object's weight, force = R^T (-m g z), torque = p x force (m, p: the estimate); zero
  without a grasp (no payload mass set).
- pub ``flight_controller/armed`` (std_msgs/Bool, transient-local): the arm state.
- srv ``flight_controller/arm`` (std_srvs/SetBool): request queue 100 deep (the default 10
  dropped requests beyond it unanswered), its own callback group, served after the callbacks
  queued before it (see ``THREADS``); disarming always succeeds and publishes zero thrust at
  once. Arming is refused (the reply and the log say why) while another node of this name and
  namespace is in the graph: the node keeps running disarmed (it does not exit).
- srv ``flight_controller/land`` (std_srvs/Trigger): land where it is now (the failsafe's
  landing: level, ``land_speed``, disarm at touchdown), whatever ``target_pose`` says;
  refused while disarmed (``FlightCore.land``).
- pub ``diagnostics``: control (rate, period, compute time, mode), allocation, inputs (ages,
  refusals by reason), failsafe, disturbance observer (estimated force/torque, held or not),
  payload estimate (mass kg, offset m, active, frozen).

Parameters marked run-time in the schema (gains, allocation, failsafe, timeouts, envelope,
payload, disturbance observer, acceleration feed-forward) can be set while running; a bad
value is refused with the reason and nothing changes.
``rate_hz``, frames, ``diagnostics_rate`` and ``config_file`` are fixed at start-up.
"""

from __future__ import annotations

import math
import secrets
import threading
import time
from typing import Any

import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from std_msgs.msg import Bool, String

from halo_ros.core.flight_core import FlightCore, FlightParams, FlightStep
from halo_ros.core.interface_spec import PAYLOAD_ESTIMATE_RATE
from halo_ros.hardware.bridge import thrust_tag
from halo_ros.nodes import interfaces as ifc
from halo_ros.nodes.common import (
    SchemaParams,
    load_node_config,
    node_time,
    run_node,
    scheduled_call_time,
    stamp_to_sec,
    status_array,
    twins,
)
from halo_ros.nodes.sender import Newest, SenderSubscription
from halo_ros.tools.cdr import NS_PER_S, Float64ArrayCdr, WrenchStampedCdr

NAME = "flight_controller"
PARAMS = FlightParams
#: Executor threads. The control timer, the inputs and the arm service each have a callback
#: group of their own (a multi-threaded executor runs them in parallel; the core is under a
#: lock), but the node runs single-threaded: rclpy's MultiThreadedExecutor cost the 200 Hz loop
#: a third of its rate under load (142 vs 199 Hz achieved, p99 period error 30 vs 3.7 ms, load
#: average 8 on 2 cores), and the single-threaded executor (:func:`~halo_ros.nodes.common.spin`)
#: cannot starve the service either: it runs the ready entities in the order the middleware
#: reported them, so a pending request waits only for the callbacks queued before it.
THREADS = 1
#: Hz of ``flight_controller/payload_estimate`` while armed.
PAYLOAD_RATE = PAYLOAD_ESTIMATE_RATE


def _xyz(v: Any) -> list[float]:
    return [v.x, v.y, v.z]


def joint_velocities(msg: Any, names: list[str]) -> np.ndarray | None:
    """Velocities (rad/s) in ``names`` order when the JointState carries one per joint."""
    vel = list(msg.velocity)
    if not vel:
        return None
    if not msg.name:
        return np.asarray(vel, dtype=float) if len(vel) == len(names) else None
    if len(vel) != len(msg.name):
        return None
    index = {n: k for k, n in enumerate(msg.name)}
    return np.asarray([vel[index[n]] for n in names], dtype=float)


class FlightControllerNode(Node):
    """ROS wiring of :class:`FlightCore`: parameters, QoS, timer, conversions."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NAME, **kwargs)
        config = load_node_config(self)
        self.robot = config.robot
        self.joint_names = ifc.joint_names(self.robot.n_links)
        self._lock = threading.Lock()
        self.core: FlightCore | None = None
        self.params = SchemaParams(self, FlightParams, config, on_change=self._on_params,
                                   armed=lambda: self.core is not None and self.core.armed)
        p = self.params.value
        self.core = FlightCore(self.robot, p)
        self._t_last: float | None = None
        self._armed_sent: bool | None = None

        self.thrust_pub = ifc.publisher(self, "rotor_thrusts")
        n = self.robot.n_links
        # rotor_thrusts and wrench_cmd (200 Hz) are published as bytes (tools.cdr writers)
        self._thrust_cdr = Float64ArrayCdr(
            [(thrust_tag(self.get_fully_qualified_name(), secrets.token_hex(4)), n, n)], n)
        self._wrench_cdr: tuple[str, WrenchStampedCdr] | None = None   # (frame, writer)
        self.wrench_pub = ifc.publisher(self, "wrench_cmd")
        self.armed_pub = ifc.publisher(self, "flight_controller/armed")
        self.payload_pub = ifc.publisher(self, "flight_controller/payload_estimate")
        self.diag_pub = ifc.publisher(self, "diagnostics")
        self.faults_pub = ifc.publisher(self, "faults")
        inputs = MutuallyExclusiveCallbackGroup()
        ifc.subscription(self, "odom", self._on_odom, callback_group=inputs)
        self._joints_in = Newest(self, "joint_states")   # 100 Hz: the newest, at each cycle
        ifc.subscription(self, "imu", self._on_imu, callback_group=inputs)
        ifc.subscription(self, "target_pose", self._on_target, callback_group=inputs)
        # 10 Hz, polled at each cycle with each sample's publisher (one filter per publisher)
        bt = ifc.TOPICS["battery"]
        self._battery_in = SenderSubscription(self, bt.type, bt.spec.name, bt.sub_qos(), None)
        # 20 Hz from the planner: the newest, at each cycle (a flood costs one message a cycle)
        self._joint_targets_in = Newest(self, "joint_targets")
        ifc.service(self, "flight_controller/arm", self._on_arm,
                    callback_group=MutuallyExclusiveCallbackGroup())
        ifc.service(self, "flight_controller/land", self._on_land,
                    callback_group=MutuallyExclusiveCallbackGroup())
        self._publish_armed()
        self.timer = self.create_timer(1.0 / p.rate_hz, self._cycle,
                                       callback_group=MutuallyExclusiveCallbackGroup())
        self.create_timer(1.0 / PAYLOAD_RATE, self._publish_payload,
                          callback_group=MutuallyExclusiveCallbackGroup())
        if p.diagnostics_rate > 0.0:
            self.create_timer(1.0 / p.diagnostics_rate, self._publish_diagnostics,
                              callback_group=MutuallyExclusiveCallbackGroup())
        self.get_logger().info(f"flight controller at {p.rate_hz:.0f} Hz, allocation "
                               f"{p.allocation}, failsafe {p.failsafe}")

    @property
    def controller(self) -> Any:
        """The PID + allocation core inside (for inspection)."""
        return self.core.controller

    def _on_params(self, params: FlightParams) -> None:
        with self._lock:
            self.core.set_params(params)

    # ---------------------------------------------------------------- inputs
    def _on_odom(self, msg: Any) -> None:
        now = node_time(self)
        pose, tw = msg.pose.pose, msg.twist.twist
        o = pose.orientation
        with self._lock:
            self.core.odom(now, _xyz(pose.position), [o.x, o.y, o.z, o.w], _xyz(tw.linear),
                           _xyz(tw.angular), msg.header.frame_id, msg.child_frame_id)

    def _on_imu(self, msg: Any) -> None:
        now = node_time(self)
        with self._lock:
            self.core.imu(now, _xyz(msg.angular_velocity), _xyz(msg.linear_acceleration))

    def _on_battery(self, msg: Any, gid: str) -> None:
        now = node_time(self)
        with self._lock:
            self.core.battery_voltage(now, msg.voltage, gid, msg.current)

    def _on_joints(self, msg: Any) -> None:
        now = node_time(self)
        q, reason = ifc.joint_vector(msg, self.joint_names)
        with self._lock:
            if q is None:
                category = "non-finite" if "non-finite" in reason else "names"
                self.core.refuse(now, "joint_states", category, reason)
                return
            self.core.joints(now, q, joint_velocities(msg, self.joint_names))

    def _on_joint_targets(self, msg: Any) -> None:
        now = node_time(self)
        q, reason = ifc.joint_vector(msg, self.joint_names)
        with self._lock:
            if q is None:
                self.core.refuse(now, "joint_targets", "names", reason)
                return
            self.core.joint_targets(now, q)

    def _on_target(self, msg: Any) -> None:
        now = node_time(self)
        st = msg.header.stamp
        stamp = stamp_to_sec(st) if (st.sec or st.nanosec) else None
        o = msg.pose.orientation
        with self._lock:
            self.core.target(now, stamp, _xyz(msg.pose.position), [o.x, o.y, o.z, o.w],
                             msg.header.frame_id)

    # ------------------------------------------------------------------- arm
    def twins(self) -> list[str]:
        """Other nodes in the graph with this node's name and namespace (fully qualified)."""
        return twins(self)

    def _on_arm(self, request: Any, response: Any) -> Any:
        twins = self.twins() if request.data else []
        with self._lock:
            ok, message = self.core.arm(node_time(self), bool(request.data), twins)
            if not self.core.armed:
                self._publish_zero()
            self._publish_armed()
        response.success, response.message = ok, message
        return response

    def _on_land(self, request: Any, response: Any) -> Any:
        with self._lock:
            response.success, response.message = self.core.land(node_time(self))
        if not response.success:
            self.get_logger().warning(f"land refused: {response.message}")
        return response

    def _publish_armed(self) -> None:
        armed = self.core.armed
        if armed != self._armed_sent:
            self.armed_pub.publish(Bool(data=armed))
            self._armed_sent = armed

    def _thrust_msg(self, thrusts: Any) -> bytes:
        """``rotor_thrusts`` (N, link order) tagged with this controller's :func:`thrust_tag`
        in its layout's label (for readers; the bridge identifies a sender by its publisher
        GID), serialized."""
        return self._thrust_cdr.pack(thrusts)

    def _publish_zero(self) -> None:
        self.thrust_pub.publish(self._thrust_msg([0.0] * self.robot.n_links))

    # ----------------------------------------------------------------- cycle
    def destroy_node(self) -> None:
        self._joints_in.destroy()
        self._joint_targets_in.destroy()
        self._battery_in.destroy()
        super().destroy_node()

    def _cycle(self) -> None:
        start = time.perf_counter()
        targets = self._joint_targets_in.take()
        if targets is not None:
            self._on_joint_targets(targets)
        joints = self._joints_in.take()
        if joints is not None:
            self._on_joints(joints)
        while (battery := self._battery_in.take()) is not None:
            self._on_battery(*battery)
        now = node_time(self)
        due = scheduled_call_time(self, self.timer)
        with self._lock:
            period = now - self._t_last if self._t_last is not None else math.nan
            self._t_last = now
            step = self.core.step(now)
            self._publish(step, due.nanoseconds)
            self._publish_armed()
            self.core.record_timing(period, time.perf_counter() - start)
        self._log(step.events)
        for f in step.faults:
            self.faults_pub.publish(String(data=f))

    def _publish(self, step: FlightStep, stamp_ns: int) -> None:
        """Publish one cycle's outputs; ``wrench_cmd`` stamped with the cycle's due time (ns
        of the node clock)."""
        self.thrust_pub.publish(self._thrust_msg(step.thrusts))
        if step.wrench is None or not step.armed:
            return
        self.wrench_pub.publish(self._wrench_bytes(step.wrench, stamp_ns))

    def _publish_payload(self) -> None:
        with self._lock:
            w = self.core.payload_wrench()
        if w is None:
            return
        self.payload_pub.publish(self._wrench_bytes(w, self.get_clock().now().nanoseconds))

    def _wrench_bytes(self, w: Any, stamp_ns: int) -> bytes:
        """A WrenchStamped of ``w`` (force N, torque N m at the CoG) in ``base_frame``, stamped
        ``stamp_ns`` (node clock), serialized."""
        frame = self.core.params.base_frame
        if self._wrench_cdr is None or self._wrench_cdr[0] != frame:
            self._wrench_cdr = (frame, WrenchStampedCdr(frame))
        sec, nanosec = divmod(stamp_ns, NS_PER_S)
        return self._wrench_cdr[1].pack(sec, nanosec, w)

    def _log(self, events: list[str]) -> None:
        log = self.get_logger()
        urgent = False
        for e in events:
            if e.startswith(("failsafe ", "take-off refused", "rotor ")) or "crash" in e:
                log.error(e)
                urgent = True
            elif e.startswith(("refused", "arming refused")):
                log.warning(e)
            else:
                log.info(e)
        if urgent:
            self._publish_diagnostics()

    def _publish_diagnostics(self) -> None:
        with self._lock:
            statuses = self.core.diagnostics(node_time(self))
        self.diag_pub.publish(status_array(self, statuses))


def main(args: list[str] | None = None) -> None:
    """Entry point."""
    raise SystemExit(run_node(FlightControllerNode, args, threads=THREADS))


if __name__ == "__main__":
    main()
