"""`ros2 run halo_ros transformation_planner`: closed-ring joint targets at 20 Hz to a goal form.

Thin wiring of :class:`halo_ros.planning.planner_core.PlannerCore` (states, target checks and
staleness are documented there). Every time is the node clock, so ``use_sim_time`` drives it.

Interface (names relative, types and QoS from :mod:`halo_ros.nodes.interfaces`):
- sub ``joint_states`` (sensor_msgs/JointState, joint1..joint8 by name): the measured form,
  the newest one taken at each tick and before a target is planned (keep-last 1, polled).
- sub ``target_form`` (sensor_msgs/JointState, joint1..joint8 by name, or 8 unnamed positions in
  joint order): the goal; a refused one is logged with its reason, reported as an ERROR in
  ``diagnostics`` and cancels any plan in progress.
- sub ``flight_controller/armed`` (std_msgs/Bool, latched): while the latest says armed, a
  run-time change of a parameter other than ``tracking_warn`` (the servo-fault bounds, the
  joint_states timeout) is refused with the reason, as the flight controller's are.
- pub ``joint_targets`` (sensor_msgs/JointState, joint1..joint8, rad) every 1 / ``rate_hz`` s
  once a form is known (also while stale: the held form).
- pub ``faults`` (std_msgs/String): a stuck or lagging servo (``servo_fault: ...``), once.
- pub ``diagnostics``: ``transformation_planner: plan`` and ``transformation_planner: target``
  every ``diagnostics_period`` s and at once on a state change or a target.
Parameters: :class:`halo_ros.planning.planner.PlannerParams` (section ``transformation_planner``).
"""

from __future__ import annotations

import signal
import sys
from typing import Any

from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from halo_ros.core.model import RobotModel
from halo_ros.core.status import ERROR, WARN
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
from halo_ros.planning.planner import NODE, PlannerParams
from halo_ros.planning.planner_core import Event, PlannerCore

#: The node's parameter schema.
PARAMS = PlannerParams
#: OSQP's status of a solve cut short by SIGINT: OSQP's own handler took the signal, so the node
#: raises it again (else a Ctrl-C during one of the ~1 ms solves would be lost).
OSQP_INTERRUPTED = "interrupted"


class TransformationPlannerNode(Node):
    """ROS wrapper of :class:`PlannerCore`: messages in, the core on a timer, messages out."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE, **kwargs)
        config = load_node_config(self)
        self._armed = False  # the latest flight_controller/armed: gates run-time changes
        self.params = SchemaParams(self, PARAMS, config, on_change=self._on_params,
                                   armed=lambda: self._armed)
        self.model = RobotModel(config.robot)
        self.core = PlannerCore(self.model, self.params.value)
        self.names = joint_names(self.model.n)
        p = self.core.params
        self.pub_targets = publisher(self, "joint_targets")
        self.pub_diag = publisher(self, "diagnostics")
        self.pub_faults = publisher(self, "faults")
        self._joints = Newest(self, "joint_states")  # the newest, taken at each tick
        subscription(self, "target_form", self._on_target)
        subscription(self, "flight_controller/armed", self._on_armed)
        self.create_timer(1.0 / p.rate_hz, self._tick)
        self.create_timer(p.diagnostics_period, self._publish_diagnostics)
        self.get_logger().info(
            f"planning at {p.rate_hz:g} Hz, step <= {self.core.planner.step_max:.4f} rad, "
            f"d_s {p.d_s:g} m, w_s {p.w_s:g}")

    @property
    def state(self) -> str:
        """The core's state (see PlannerCore)."""
        return self.core.state

    @property
    def planner(self) -> Any:
        """The core's TransformationPlanner."""
        return self.core.planner

    def _on_params(self, params: PlannerParams) -> None:
        self.core.set_params(params)

    def _on_armed(self, msg: Any) -> None:
        self._armed = bool(msg.data)

    # --------------------------------------------------------------- inputs
    def destroy_node(self) -> None:
        self._joints.destroy()
        super().destroy_node()

    def _take_joints(self) -> None:
        """The newest joint_states (100 Hz) that came since the last take to the core."""
        msg = self._joints.take()
        if msg is not None:
            self._on_joint_states(msg)

    def _on_joint_states(self, msg: JointState) -> None:
        q, reason = joint_vector(msg, self.names)
        if q is None:
            self.get_logger().warn(f"ignoring joint_states: {reason}",
                                   throttle_duration_sec=5.0)
            return
        self.core.joint_states(node_time(self), q)

    def _on_target(self, msg: JointState) -> None:
        self._take_joints()   # a plan starts from the newest measured form
        q, reason = joint_vector(msg, self.names)
        self.core.target(node_time(self), q, reason)
        self._log(self.core.take_events())
        self._publish_diagnostics()

    # ---------------------------------------------------------------- cycle
    def _tick(self) -> None:
        self._take_joints()
        out = self.core.step(node_time(self))
        if out.result is not None and out.result.qp_status == OSQP_INTERRUPTED:
            signal.raise_signal(signal.SIGINT)  # OSQP swallowed a Ctrl-C during its solve
        self._log(out.events)
        if out.fault:
            self.pub_faults.publish(String(data=out.fault))
        if out.joint_targets is not None:
            self.pub_targets.publish(joint_state(self.names, out.joint_targets,
                                                 self.get_clock().now().to_msg()))
        if out.changed:
            self._publish_diagnostics()

    def _log(self, events: list[Event]) -> None:
        log = self.get_logger()
        for e in events:
            if e.level >= ERROR:
                log.error(e.text)
            elif e.level == WARN:
                log.warning(e.text)
            else:
                log.info(e.text)

    def _publish_diagnostics(self) -> None:
        self.pub_diag.publish(status_array(self, self.core.diagnostics(node_time(self))))


def main(args: list[str] | None = None) -> None:
    """Entry point."""
    sys.exit(run_node(TransformationPlannerNode, args))


if __name__ == "__main__":
    main()
