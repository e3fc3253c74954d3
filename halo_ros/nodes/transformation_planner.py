"""`ros2 run halo_ros transformation_planner`: closed-ring joint targets at 20 Hz to a goal form.

Interface (DESIGN.md §2; all names relative):
- sub ``joint_states`` (sensor_msgs/JointState, names joint1..joint8, matched by name): the
  measured form. The first message sets the commanded form; after that the plan integrates from
  its own commanded form (Eq. 21), the measured one only gives the tracking error. Older than
  ``joint_state_timeout`` s = stale: the planner holds its form (keeps publishing it unchanged).
- sub ``target_form`` (sensor_msgs/JointState, joint1..joint8 by name, or 8 unnamed positions in
  joint order): the goal. Checked first (length and names, joint range shrunk by q_s, closure
  within target_closure_tol_*, circles >= d_s + d_margin, w >= w_s + w_margin); a refused target
  is logged with its reason, reported as an ERROR in ``diagnostics``, and cancels any plan in
  progress: the robot holds its form. An accepted target is projected onto the closed ring.
- pub ``joint_targets`` (sensor_msgs/JointState, joint1..joint8, rad) every 1 / ``rate_hz`` s
  once a form is known; consecutive targets never differ by more than servo_speed / rate_hz.
- pub ``diagnostics``: status ``transformation_planner: plan`` (state idle / moving / reached /
  stalled / blocked / stale / waiting; joint error, closure error, min circle distance, w,
  reached flag, steps, QP time, tracking error) every ``diagnostics_period`` s and on every state
  change, and ``transformation_planner: target`` (OK accepted / ERROR refused + reason).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import fields
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

from halo_ros.core.model import RobotModel
from halo_ros.nodes.common import (
    ERROR,
    OK,
    STREAM_QOS,
    WARN,
    declare_params,
    diagnostic_array,
    diagnostic_status,
    load_node_config,
    run_node,
)
from halo_ros.planning.planner import (
    NODE,
    PlannerParams,
    StepResult,
    TransformationPlanner,
    form_metrics,
)

NODE_DEFAULTS: dict[str, Any] = {
    "joint_state_timeout": 0.5,
    "diagnostics_period": 0.5,
    "tracking_warn": 0.2,
}
SPECS = {
    "rate_hz": ("Hz, QP steps and joint_targets per second", 0.1, 1000.0),
    "joint_state_timeout": ("s without joint_states before the planner holds", 0.01, 60.0),
    "diagnostics_period": ("s between periodic diagnostics", 0.01, 3600.0),
    "tracking_warn": ("rad, |measured - commanded| reported as a warning above", 0.0, 10.0),
    "speed_fraction": ("share of servo_speed / rate_hz the QP step may use", 0.01, 1.0),
    "d_s": ("m, smallest circle surface distance", 0.0, 1.0),
    "w_s": ("smallest manipulability", 0.0, 100.0),
}
#: Reliable, volatile: accepts targets from volatile and transient-local publishers alike.
TARGET_QOS = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)


def joint_names(n: int) -> list[str]:
    """joint1 .. joint<n>."""
    return [f"joint{i + 1}" for i in range(n)]


def joint_vector(msg: JointState, names: list[str]) -> tuple[np.ndarray | None, str]:
    """Positions in ``names`` order from a JointState, or (None, reason).

    Named messages are matched by name (extra joints ignored, each wanted joint exactly once);
    an unnamed message must hold exactly len(names) positions, in order.
    """
    pos = list(msg.position)
    if not msg.name:
        if len(pos) != len(names):
            return None, f"{len(pos)} unnamed positions, expected {len(names)}"
        q = np.asarray(pos, dtype=float)
    else:
        if len(msg.name) != len(pos):
            return None, f"{len(msg.name)} names but {len(pos)} positions"
        index: dict[str, int] = {}
        for k, name in enumerate(msg.name):
            if name in index:
                return None, f"joint {name!r} appears twice"
            index[name] = k
        missing = [n for n in names if n not in index]
        if missing:
            return None, f"missing joints: {', '.join(missing)}"
        q = np.asarray([pos[index[n]] for n in names], dtype=float)
    if not np.all(np.isfinite(q)):
        return None, "non-finite joint angles"
    return q, ""


class TransformationPlannerNode(Node):
    """Thin ROS wrapper of :class:`halo_ros.planning.planner.TransformationPlanner`."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE, **kwargs)
        config = load_node_config(self)
        defaults = {f.name: f.default for f in fields(PlannerParams)} | NODE_DEFAULTS
        values = declare_params(self, defaults, config, SPECS)
        self.model = RobotModel(config.robot)
        self.planner = TransformationPlanner(self.model, PlannerParams.from_mapping(values))
        self.timeout = float(values["joint_state_timeout"])
        self.tracking_warn = float(values["tracking_warn"])
        self.names = joint_names(self.model.n)
        self.measured: np.ndarray | None = None
        self.measured_time = -math.inf
        self.pending: np.ndarray | None = None  # accepted before the first joint_states
        self.last_published: np.ndarray | None = None
        self.last_result: StepResult | None = None
        self.state = "waiting"
        self.target_status = (OK, "no target yet", {})
        self.started = 0.0

        self.pub_targets = self.create_publisher(JointState, "joint_targets", STREAM_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, "diagnostics", 10)
        self.create_subscription(JointState, "joint_states", self._on_joint_states, STREAM_QOS)
        self.create_subscription(JointState, "target_form", self._on_target, TARGET_QOS)
        self.create_timer(1.0 / self.planner.params.rate_hz, self._tick)
        self.create_timer(float(values["diagnostics_period"]), self._publish_diagnostics)
        self.get_logger().info(
            f"planning at {self.planner.params.rate_hz:g} Hz, step <= "
            f"{self.planner.step_max:.4f} rad, d_s {self.planner.params.d_s:g} m, "
            f"w_s {self.planner.params.w_s:g}")

    # --------------------------------------------------------------- inputs
    def _on_joint_states(self, msg: JointState) -> None:
        q, reason = joint_vector(msg, self.names)
        if q is None:
            self.get_logger().warn(f"ignoring joint_states: {reason}",
                                   throttle_duration_sec=5.0)
            return
        self.measured = q
        self.measured_time = time.monotonic()

    def _on_target(self, msg: JointState) -> None:
        q, reason = joint_vector(msg, self.names)
        reasons = [reason] if q is None else self.planner.check_target(q)
        if reasons:
            self._refuse(reasons)
            return
        if self.planner.q is None:  # no form yet: start when the first joint_states arrive
            self.pending = q
            self._accepted("accepted, waiting for joint_states")
            return
        self._start(q)

    def _start(self, q: np.ndarray) -> None:
        reasons = self.planner.set_target(q)
        if reasons:
            self._refuse(reasons)
            return
        self.started = time.monotonic()
        self._accepted(f"accepted: joint error {self.planner.joint_error:.4f} rad, "
                       f"<= {self.planner.step_bound(self.planner.q, self.planner.target)} "
                       f"steps expected")

    def _accepted(self, message: str) -> None:
        self.get_logger().info(f"target {message}")
        self.target_status = (OK, message, {})
        self._publish_diagnostics()

    def _refuse(self, reasons: list[str]) -> None:
        text = "; ".join(reasons)
        self.get_logger().error(f"target refused: {text}")
        self.pending = None
        if self.planner.q is not None:  # cancel any plan in progress: hold the form
            self.planner.reset(self.planner.q)
        self.target_status = (ERROR, f"target refused: {text}", {"reasons": len(reasons)})
        self._publish_diagnostics()

    # ---------------------------------------------------------------- cycle
    def _stale(self) -> bool:
        return time.monotonic() - self.measured_time > self.timeout

    def _tick(self) -> None:
        if self.planner.q is None:
            if self.measured is None or self._stale():
                self._set_state("waiting")
                return
            self.planner.reset(self.measured)
            if self.pending is not None:
                q, self.pending = self.pending, None
                self._start(q)
        if self._stale():
            self._set_state("stale")
        else:
            self.last_result = self.planner.step()
            self._set_state(self.last_result.state)
        self._publish(self.planner.q)

    def _publish(self, q: np.ndarray) -> None:
        if self.last_published is not None:
            jump = float(np.max(np.abs(q - self.last_published)))
            if jump > self.planner.step_max * (1.0 + 1e-9):  # never: the planner checks it
                self.get_logger().error(f"refusing to publish a {jump:.4f} rad jump; holding")
                self.planner.reset(self.last_published)
                q = self.last_published
        msg = JointState()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.name = self.names
        msg.position = [float(v) for v in q]
        self.pub_targets.publish(msg)
        self.last_published = np.array(q, dtype=float)

    def _set_state(self, state: str) -> None:
        if state == self.state:
            return
        previous, self.state = self.state, state
        log = self.get_logger()
        err = self.planner.joint_error
        took = time.monotonic() - self.started
        if state == "reached":
            log.info(f"reached the target: joint error {err:.2e} rad after "
                     f"{self.planner.steps} steps ({took:.2f} s)")
        elif state == "stalled":
            log.warning(f"stopped short of the target: joint error {err:.4f} rad after "
                     f"{self.planner.steps} steps; holding (not reached)")
        elif state == "blocked":
            notes = self.last_result.notes if self.last_result else []
            log.warning(f"step rejected, holding: {'; '.join(notes)}", throttle_duration_sec=2.0)
        elif state == "stale":
            log.warning(f"joint_states stale (> {self.timeout:g} s): holding the form")
        elif previous == "stale":
            log.info("joint_states back: resuming")
        self._publish_diagnostics()

    # ---------------------------------------------------------- diagnostics
    def _plan_values(self) -> dict[str, Any]:
        p = self.planner
        values: dict[str, Any] = {"state": self.state, "reached": p.state == "reached"}
        if p.q is not None:
            m = form_metrics(self.model, p.q, p.pairs)
            values.update({
                "joint_error_rad": p.joint_error if p.target is not None else 0.0,
                "closure_position_m": m.closure_position,
                "closure_heading_rad": m.closure_heading,
                "min_circle_distance_m": m.min_distance,
                "closest_pair": f"{m.min_pair[0]}-{m.min_pair[1]}",
                "manipulability": m.manipulability,
                "steps": p.steps,
            })
        if self.last_result is not None:
            values["qp_ms"] = self.last_result.qp_time * 1e3
        if self.measured is not None and p.q is not None:
            values["tracking_error_rad"] = float(np.max(np.abs(self.measured - p.q)))
        values["joint_states_age_s"] = time.monotonic() - self.measured_time
        return values

    def _plan_level(self, values: dict[str, Any]) -> tuple[bytes, str]:
        msg = {"waiting": "waiting for joint_states", "idle": "holding (no target)",
               "moving": "moving to the target", "reached": "target reached",
               "stalled": "stopped short of the target (not reached)",
               "blocked": "step rejected, holding", "stale": "joint_states stale, holding"}
        level = WARN if self.state in ("waiting", "stalled", "blocked", "stale") else OK
        if values.get("tracking_error_rad", 0.0) > self.tracking_warn:
            level = WARN
            return level, msg[self.state] + "; servos not following the targets"
        return level, msg[self.state]

    def _publish_diagnostics(self) -> None:
        values = self._plan_values()
        level, message = self._plan_level(values)
        t_level, t_message, t_values = self.target_status
        self.pub_diag.publish(diagnostic_array(self, [
            diagnostic_status(self, level, message, values, name="plan"),
            diagnostic_status(self, t_level, t_message, t_values, name="target"),
        ]))


def main(args: list[str] | None = None) -> None:
    """Entry point."""
    sys.exit(run_node(TransformationPlannerNode, args))


if __name__ == "__main__":
    main()
