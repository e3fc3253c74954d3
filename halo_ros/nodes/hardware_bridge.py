"""`ros2 run halo_ros hardware_bridge`: thrusts and joint targets to the boards, feedback back.

Subscribes ``rotor_thrusts`` (std_msgs/Float64MultiArray, N, link order), ``joint_targets``
(sensor_msgs/JointState, joint1…jointN) and ``flight_controller/armed`` (std_msgs/Bool, latched);
publishes ``joint_states`` (only fresh board measurements, stamped on receipt) and
``diagnostics``. The behaviour lives in :mod:`halo_ros.hardware.bridge`, the wire in
:mod:`halo_ros.hardware.transport`; this node converts messages and declares parameters.
"""

from __future__ import annotations

import sys
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.qos import QoSProfile
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64MultiArray

from halo_ros.core.config import ConfigError
from halo_ros.hardware.bridge import BridgeCore, BridgeParams, BridgeRunner, FeedbackOut
from halo_ros.hardware.protocols.messages import ROLE_BRIDGE
from halo_ros.hardware.transport import LinkError, TransportSettings, open_transport
from halo_ros.nodes.common import (
    ERROR,
    LATCHED_QOS,
    OK,
    STALE,
    STREAM_QOS,
    WARN,
    declare_params,
    diagnostic_array,
    diagnostic_status,
    load_node_config,
    run_node,
)

NAME = "hardware_bridge"
_LEVELS = {0: OK, 1: WARN, 2: ERROR, 3: STALE}

DEFAULTS: dict[str, Any] = {
    "transport": "mavlink",
    "mavlink_url": "udpout:127.0.0.1:14600",
    "serial_port": "/tmp/halo_board",
    "serial_baud": 921600,
    "system_id": 1,
    "component_id": 191,
    "board_system_id": 1,
    "board_component_id": 140,
    "signing_key": "",
    "actuator_group": 0,
    "thrust_curve": [0.0, 1.5, 15.0],
    "safe_command": 0.0,
    "thrust_timeout": 0.1,
    "heartbeat_timeout": 3.0,
    "heartbeat_period": 1.0,
    "timesync_period": 0.5,
    "command_rate": 100.0,
    "keepalive_period": 0.05,
    "joint_command_rate": 50.0,
    "joint_speed_fraction": 0.9,
    "joint_state_stale_after": 0.5,
    "diagnostics_rate": 1.0,
}

SPECS: dict[str, tuple[str, float | None, float | None]] = {
    "transport": ("wire protocol: mavlink | serial", None, None),
    "mavlink_url": ("MAVLink link: udpin:/udpout:/tcp:/tcpin:HOST:PORT or serial:DEVICE:BAUD",
                    None, None),
    "serial_port": ("serial protocol: device or pty path", None, None),
    "serial_baud": ("serial protocol: baud rate", 9600, 3000000),
    "system_id": ("MAVLink system id of the bridge", 1, 255),
    "component_id": ("MAVLink component id of the bridge (191 = ONBOARD_COMPUTER)", 1, 255),
    "board_system_id": ("MAVLink system id of the board", 1, 255),
    "board_component_id": ("MAVLink component id of the board (140 = SERVO1)", 1, 255),
    "signing_key": ("MAVLink 2 signing: '' off, 64 hex digits, or a passphrase", None, None),
    "actuator_group": ("SET_ACTUATOR_CONTROL_TARGET group of the motors", 0, 255),
    "thrust_curve": ("[c0, c1, c2]: thrust T(u) = c0 + c1 u + c2 u^2 in N, u in [0, 1]",
                     None, None),
    "safe_command": ("ESC command while disarmed / on failsafe, 0..1", 0.0, 1.0),
    "thrust_timeout": ("s without rotor_thrusts before the safe command", 0.001, 10.0),
    "heartbeat_timeout": ("s without a board heartbeat before the link is down", 0.1, 60.0),
    "heartbeat_period": ("s between bridge heartbeats", 0.05, 10.0),
    "timesync_period": ("s between round-trip probes", 0.01, 60.0),
    "command_rate": ("Hz of the watchdog / rate-limiter tick", 1.0, 2000.0),
    "keepalive_period": ("s: resend the current motor command at least this often",
                         0.001, 1.0),
    "joint_command_rate": ("Hz of joint target commands to the servos", 1.0, 1000.0),
    "joint_speed_fraction": ("servo setpoint speed limit as a fraction of the servo speed "
                             + "(headroom for the servos' position loop)", 0.01, 1.0),
    "joint_state_stale_after": ("s without board feedback before joint_states is stale",
                                0.01, 60.0),
    "diagnostics_rate": ("Hz of diagnostics", 0.1, 50.0),
}


def transport_settings(values: dict[str, Any], n: int) -> TransportSettings:
    """The bridge end's transport settings from its parameters."""
    protocol = values["transport"]
    if protocol == "mavlink":
        url = values["mavlink_url"]
    elif protocol == "serial":
        url = f"serial:{values['serial_port']}:{int(values['serial_baud'])}"
    else:
        raise ConfigError(f"hardware_bridge.transport: must be 'mavlink' or 'serial', "
                          f"got {protocol!r}")
    return TransportSettings(protocol=protocol, url=url, role=ROLE_BRIDGE, n=n,
                             system_id=int(values["system_id"]),
                             component_id=int(values["component_id"]),
                             peer_system=int(values["board_system_id"]),
                             peer_component=int(values["board_component_id"]),
                             signing_key=str(values["signing_key"]),
                             actuator_group=int(values["actuator_group"]))


class HardwareBridge(Node):
    """The only node that touches hardware (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NAME, **kwargs)
        self.runner: BridgeRunner | None = None
        config = load_node_config(self)
        values = declare_params(self, DEFAULTS, config, SPECS)
        params = BridgeParams.from_values(config.robot, values)
        settings = transport_settings(values, params.n)
        try:
            self.transport = open_transport(settings)
        except (LinkError, OSError) as exc:
            raise ConfigError(f"hardware_bridge: cannot open {settings.url!r}: {exc}") from exc
        self.joint_names = list(params.joint_names)
        self.core = BridgeCore(params, time.monotonic())
        self.js_pub = self.create_publisher(JointState, "joint_states", STREAM_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, "diagnostics", 10)
        # 0.5 s of 200 Hz thrusts: a briefly starved bridge catches up instead of losing
        # setpoints (the newest is processed last; freshness is judged on receipt)
        self.create_subscription(Float64MultiArray, "rotor_thrusts", self._on_thrusts,
                                 QoSProfile(depth=100))
        self.create_subscription(JointState, "joint_targets", self._on_joint_targets, STREAM_QOS)
        self.create_subscription(Bool, "flight_controller/armed", self._on_armed, LATCHED_QOS)
        self.create_timer(1.0 / float(values["diagnostics_rate"]), self._publish_diagnostics)
        self.runner = BridgeRunner(self.core, self.transport, on_feedback=self._publish_joint_state)
        self.runner.start()
        self.get_logger().info(f"hardware bridge on {self.transport.describe()}")

    def _on_thrusts(self, msg: Float64MultiArray) -> None:
        self.runner.thrusts(list(msg.data))

    def _on_joint_targets(self, msg: JointState) -> None:
        self.runner.joint_targets(list(msg.name), list(msg.position))

    def _on_armed(self, msg: Bool) -> None:
        self.runner.set_armed(bool(msg.data))

    def _publish_joint_state(self, fb: FeedbackOut) -> None:
        if not self.context.ok():  # shutting down: the reader thread outlives the context
            return
        msg = JointState()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.name = self.joint_names
        msg.position = list(fb.positions)
        msg.velocity = list(fb.velocities)
        self.js_pub.publish(msg)

    def _publish_diagnostics(self) -> None:
        statuses = [diagnostic_status(self, _LEVELS[level], message, values, name)
                    for level, name, message, values in self.runner.diagnostics()]
        self.diag_pub.publish(diagnostic_array(self, statuses))

    def destroy_node(self) -> None:
        if self.runner is not None:
            self.runner.stop()
            self.runner = None
        super().destroy_node()


def main() -> None:
    """Entry point."""
    sys.exit(run_node(HardwareBridge))


if __name__ == "__main__":
    main()
