"""`ros2 run halo_ros hardware_bridge`: thrusts, joint targets and grippers to the boards.

Subscribes ``rotor_thrusts``, ``joint_targets``, ``flight_controller/armed`` and
``grippers/command``; serves ``grippers/set``; publishes ``joint_states`` (only fresh, accepted
board measurements, stamped on receipt), ``grippers/state`` (each board report, at the board's
feedback rate), ``imu`` (sensor_msgs/Imu in ``imu_frame``, each accepted board IMU sample,
stamped with its sample time in the node clock's time base: no orientation, so
orientation_covariance[0] = -1 (REP 145); the angular velocity and linear acceleration
covariances are diagonal, ``imu_gyro_noise``^2 and ``imu_accel_noise``^2), ``battery``
(sensor_msgs/BatteryState at each ESC telemetry frame: the ESCs' mean input voltage and summed
current, stamped on receipt) and ``diagnostics``. Names, types and QoS come from
:mod:`halo_ros.nodes.interfaces`, the parameters from
:class:`~halo_ros.hardware.bridge.BridgeParams` (``PARAMS``), the behaviour from
:class:`~halo_ros.hardware.bridge.BridgeCore`.

Clocks: the core's time is the node clock (``use_sim_time`` drives the watchdogs, the thrust
timeout and the gripper retries); the board-link threads (reads, the tick thread's pacing,
reconnects, MAVLink signing timestamps) run on the wall clock, as real I/O must. The core's
events (link lost / back, a gripper command given up, a board restart, a refused second
command source) are logged once each.

Servo backend: the config's ``dynamixel`` section is declared as read-only parameters
``dynamixel.<name>`` (port, ids, offsets, ...), read by the ``dynamixel`` servo backend.

Command source: ``flight_controller/armed`` and ``rotor_thrusts`` are taken with the GID of the
publisher of each message (:mod:`halo_ros.nodes.sender`), which the graph names
(``get_publishers_info_by_topic``: asked for each arm message, for the thrusts every
``GRAPH_PERIOD`` s and when a GID is new); the core gets each message's sender as an
:class:`~halo_ros.hardware.bridge.Endpoint` and the
:class:`~halo_ros.hardware.bridge.SourceLock` rule decides. The graph's publishers of
``flight_controller/armed`` are also passed every ``GRAPH_PERIOD`` s (other publishers are
reported, the lock released once its publisher left).
"""

from __future__ import annotations

import sys
from functools import partial
from typing import Any

from rclpy.node import Node
from sensor_msgs.msg import BatteryState, Imu
from std_msgs.msg import UInt8MultiArray

from halo_ros.core.config import ConfigError
from halo_ros.core.params import as_values, build, specs
from halo_ros.hardware.backends import make_backends
from halo_ros.hardware.backends.dynamixel import SECTION
from halo_ros.hardware.bridge import (
    BatteryOut,
    BridgeCore,
    BridgeEvent,
    BridgeParams,
    BridgeRunner,
    Endpoint,
    FeedbackOut,
    GripperOut,
    GripperStateGate,
    ImuOut,
    battery_fields,
    find_endpoint,
)
from halo_ros.hardware.dynamixel import DynamixelParams
from halo_ros.hardware.transport import LinkError, open_transport
from halo_ros.nodes import interfaces as itf
from halo_ros.nodes import sender
from halo_ros.nodes.common import (
    SchemaParams,
    _descriptor,
    load_node_config,
    node_time,
    run_node,
    status_array,
)
from halo_ros.tools.cdr import NS_PER_S, ImuCdr, JointStateCdr

NAME = "hardware_bridge"
#: s between looks at the graph's publishers of flight_controller/armed and rotor_thrusts.
GRAPH_PERIOD = 0.25
#: The node name the graph gives an endpoint whose node it does not know yet (rmw_dds_common).
UNKNOWN_NODE = "_NODE_NAME_UNKNOWN_"
#: The parameter schema of this node (one source: defaults, ranges, descriptions).
PARAMS = BridgeParams



class HardwareBridge(Node):
    """The only node that touches hardware (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NAME, **kwargs)
        self.runner: BridgeRunner | None = None
        config = load_node_config(self)
        self.bus_values = self._declare_bus_params(config)  # before the unknown-name check
        self.params = SchemaParams(self, BridgeParams, config)
        params: BridgeParams = self.params.value
        robot = config.robot
        sections = {**config.nodes, SECTION: self.bus_values}
        self.core = BridgeCore(params, node_time(self), robot=robot,
                               backends=make_backends(params, robot, sections))
        settings = params.transport_settings(robot.n_links)
        try:
            self.transport = open_transport(settings)
        except (LinkError, OSError) as exc:
            raise ConfigError(f"hardware_bridge: cannot open {settings.url!r}: {exc}") from exc
        self.joint_names = itf.joint_names(robot.n_links)
        self.js_pub = itf.publisher(self, "joint_states")
        self.grip_pub = itf.publisher(self, "grippers/state")
        self._grip_gate = GripperStateGate(params.gripper_state_period)
        self.diag_pub = itf.publisher(self, "diagnostics")
        self.imu_pub = itf.publisher(self, "imu")
        self.battery_pub = itf.publisher(self, "battery")
        self._imu_cdr = ImuCdr(imu_template(params))   # published as bytes (hot: >= 400 Hz)
        self._joints_cdr = JointStateCdr(self.joint_names)
        self._sender_subs = [sender.subscription(self, "rotor_thrusts", self._on_thrusts),
                             sender.subscription(self, "flight_controller/armed", self._on_armed)]
        self._thrust_topic, self._armed_topic = (s.topic_name for s in self._sender_subs)
        self._thrust_senders: dict[str, Endpoint] = {}  # GID -> publisher of rotor_thrusts
        itf.subscription(self, "joint_targets", self._on_joint_targets)
        itf.subscription(self, "grippers/command", self._on_gripper_command)
        itf.service(self, "grippers/set", self._on_gripper_set)
        self.create_timer(1.0 / params.diagnostics_rate, self._publish_diagnostics)
        self.create_timer(GRAPH_PERIOD, self._check_graph)
        self.runner = BridgeRunner(self.core, self.transport, on_feedback=self._publish_joints,
                                   clock=partial(node_time, self),
                                   on_grippers=self._publish_grippers, on_event=self._log_event,
                                   on_imu=self._publish_imu, on_battery=self._publish_battery)
        self.runner.start()
        self.get_logger().info(f"hardware bridge on {self.transport.describe()}, "
                               f"{self.core.n_grippers} grippers")

    def _declare_bus_params(self, config: Any) -> dict[str, Any]:
        """The config's ``dynamixel`` section as read-only ROS parameters ``dynamixel.<name>``
        (:class:`~halo_ros.hardware.dynamixel.DynamixelParams`; ``-p dynamixel.port:=...``);
        their values, for the Dynamixel servo backend."""
        values = as_values(build(DynamixelParams, config.node_params(SECTION), SECTION))
        for name, spec in specs(DynamixelParams).items():
            self.declare_parameter(f"{SECTION}.{name}", values[name], _descriptor(spec))
        return {n: self.get_parameter(f"{SECTION}.{n}").value for n in values}

    # ------------------------------------------------------------------ inputs
    def publishers(self, topic: str) -> list[Endpoint]:
        """The graph's publishers of ``topic`` (resolved name): GID hex and node ("" where the
        graph does not name the node yet)."""
        out = []
        for i in self.get_publishers_info_by_topic(topic):
            ns = i.node_namespace.rstrip("/")
            node = "" if i.node_name == UNKNOWN_NODE else f"{ns}/{i.node_name}"
            out.append(Endpoint(bytes(i.endpoint_gid).hex(), node))
        return out

    def armed_publishers(self) -> list[Endpoint]:
        """The graph's publishers of ``flight_controller/armed``."""
        return self.publishers(self._armed_topic)

    def _refresh_thrust_senders(self) -> None:
        self._thrust_senders = {e.gid: e for e in self.publishers(self._thrust_topic)}

    def _thrust_sender(self, gid: str) -> Endpoint:
        e = self._thrust_senders.get(gid)
        if e is None or not e.known:  # a new publisher: ask the graph now
            self._refresh_thrust_senders()
            e = self._thrust_senders.get(gid, Endpoint(gid))
        return e

    def _on_thrusts(self, msg: Any, gid: str) -> None:
        self.runner.thrusts(list(msg.data), self._thrust_sender(gid))

    def _on_joint_targets(self, msg: Any) -> None:
        self.runner.joint_targets(list(msg.name), list(msg.position))

    def _on_armed(self, msg: Any, gid: str) -> None:
        self.runner.set_armed(bool(msg.data), find_endpoint(gid, self.armed_publishers()))

    def _check_graph(self) -> None:
        self._refresh_thrust_senders()
        self.runner.graph(self.armed_publishers())

    def _on_gripper_command(self, msg: UInt8MultiArray) -> None:
        reply = self.runner.command_grippers([int(v) for v in bytes(msg.data)])
        if not reply.ok:
            self.get_logger().warning(f"grippers/command refused: {reply.reason}",
                                      throttle_duration_sec=1.0)

    def _on_gripper_set(self, request: Any, response: Any) -> Any:
        reply = self.runner.set_grippers(bool(request.data))
        response.success = reply.ok
        response.message = ("all grippers " + ("on" if request.data else "off") + " sent"
                            if reply.ok else reply.reason)
        if not reply.ok:
            self.get_logger().warning(f"grippers/set refused: {reply.reason}")
        return response

    # ------------------------------------------------------------------ outputs
    def _publish_joints(self, fb: FeedbackOut) -> None:
        if not self.context.ok():  # shutting down: the reader thread outlives the context
            return
        sec, nanosec = divmod(self.get_clock().now().nanoseconds, NS_PER_S)
        self.js_pub.publish(self._joints_cdr.pack(sec, nanosec, fb.positions, fb.velocities))

    def _publish_grippers(self, g: GripperOut) -> None:
        if not self.context.ok() or not self._grip_gate.due(g.states, g.received):
            return
        msg = UInt8MultiArray()
        msg.data = bytes(g.states)
        self.grip_pub.publish(msg)

    def _publish_imu(self, s: ImuOut) -> None:
        if not self.context.ok():
            return
        sec, nanosec = divmod(round(s.stamp * 1e9), NS_PER_S)
        self.imu_pub.publish(self._imu_cdr.pack(sec, nanosec, s.gyro, s.accel))

    def _publish_battery(self, b: BatteryOut) -> None:
        if not self.context.ok():
            return
        msg = BatteryState(**battery_fields(b))
        msg.header.stamp = self.get_clock().now().to_msg()
        self.battery_pub.publish(msg)

    def _log_event(self, e: BridgeEvent) -> None:
        # one call site per severity: rclpy refuses a call site that changes its severity
        if e.level == "warn":
            self.get_logger().warning(e.text)
        else:
            self.get_logger().info(e.text)

    def _publish_diagnostics(self) -> None:
        self.diag_pub.publish(status_array(self, self.runner.diagnostics()))

    def destroy_node(self) -> None:
        if self.runner is not None:
            self.runner.stop()
            self.runner = None
        for sub in getattr(self, "_sender_subs", ()):
            sub.destroy()
        super().destroy_node()


def imu_template(p: BridgeParams) -> Imu:
    """An ``imu`` message with what every sample shares: the frame, no orientation
    (orientation_covariance[0] = -1, REP 145) and the diagonal covariances of the configured
    noise (rad^2/s^2, m^2/s^4)."""
    msg = Imu()
    msg.header.frame_id = p.imu_frame
    msg.orientation.w = 1.0
    msg.orientation_covariance = [-1.0] + [0.0] * 8
    g, a = p.imu_gyro_noise ** 2, p.imu_accel_noise ** 2
    msg.angular_velocity_covariance = [g, 0.0, 0.0, 0.0, g, 0.0, 0.0, 0.0, g]
    msg.linear_acceleration_covariance = [a, 0.0, 0.0, 0.0, a, 0.0, 0.0, 0.0, a]
    return msg


def main() -> None:
    """Entry point."""
    sys.exit(run_node(HardwareBridge))


if __name__ == "__main__":
    main()
