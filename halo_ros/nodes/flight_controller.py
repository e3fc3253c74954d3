"""`ros2 run halo_ros flight_controller`: fully-actuated control + allocation at a fixed rate.

A thin wrapper around :class:`halo_ros.core.control.FlightController` (the core, usable in-process).

Interface (DESIGN.md §2; all names relative):
- sub ``odom`` (nav_msgs/Odometry): pose of ``base_link`` in ``world`` (header.frame_id must be
  ``world_frame``, child_frame_id ``base_frame``); twist in the child frame (``base_link``), as
  nav_msgs specifies. Best-effort QoS (accepts reliable and best-effort publishers).
- sub ``joint_states`` (sensor_msgs/JointState): joint1..jointN by name, rad. Best-effort QoS.
  With valid velocities, they give the CoG's rate of the moving form (J_CoG qdot) and the
  angles are carried forward along them by the sample's age (at most JOINT_PREDICTION_MAX).
- sub ``target_pose`` (geometry_msgs/PoseStamped, frame ``world_frame``): desired CoG position
  and base-link attitude in ``world``. At arming the target resets to "hold here" (measured CoG,
  measured yaw, level): send targets after arming. A streamed target (successive messages
  at most 0.25 s apart) gets a velocity feed-forward from the differences of its positions on
  its header stamps (receipt time if unstamped); a jump faster than ``target_velocity_max`` is a
  step (no feed-forward), and a held target has none.
- pub ``rotor_thrusts`` (std_msgs/Float64MultiArray): N per rotor, link order, every cycle; all
  zeros while disarmed, landed or cut.
- pub ``wrench_cmd`` (geometry_msgs/WrenchStamped) while armed: the desired wrench at the CoG,
  expressed in ``base_link`` axes (header.frame_id = ``base_frame``; the reference point is the
  CoG, not the base_link origin).
- pub ``flight_controller/armed`` (std_msgs/Bool, transient-local): the arm state.
- srv ``flight_controller/arm`` (std_srvs/SetBool): arming needs fresh odom and joint states and
  a non-singular form; disarming always succeeds.
- pub ``diagnostics``: control (rate, period mean/p99, compute time, mode, failsafe), allocation
  (method, saturated rotors, unallocated wrench, manipulability, singular = ERROR), inputs
  (ages, rejected-message counts).

Bad input: non-finite values, a zero quaternion, wrong frame ids, missing joint names or joints
far outside the range are rejected and counted. Stale input while armed (odom or joint states
older than ``odom_timeout`` / ``joint_timeout``, receipt time) starts the failsafe in the first
cycle past the deadline, logged once and latched until disarm: ``cut`` = zero thrust and disarm;
``land`` = closed-loop descent at ``land_speed`` while the pose is fresh (last good joints), else
open-loop dead-reckoned descent along the last good attitude; on touchdown it disarms.

Gains, allocation method, failsafe, timeouts and payload feed-forward (``payload_mass``,
``payload_offset`` [x, y, z] in the CoG frame) can be set at run time; a bad value is refused and
nothing changes. ``rate_hz``, frames and ``config_file`` are fixed at start-up.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, WrenchStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64MultiArray
from std_srvs.srv import SetBool

from halo_ros.core.allocation import METHODS
from halo_ros.core.config import ConfigError
from halo_ros.core.control import (
    VEC3_GAINS,
    ControlOutput,
    FlightController,
    Gains,
    Measurement,
    TargetVelocity,
)
from halo_ros.core.rotation import quat_to_matrix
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

NAME = "flight_controller"
SENSOR_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
FAILSAFES = ("land", "cut")
_G = Gains()
SCALARS: dict[str, Any] = {
    "rate_hz": 200.0,
    "allocation": "bounded",
    "min_manipulability": 0.1,
    "odom_timeout": 0.1,
    "joint_timeout": 0.1,
    "failsafe": "land",
    "land_speed": 0.3,
    "land_accel": 1.0,
    "touchdown_height": 0.05,
    "ground_z": 0.0,
    "max_accel": _G.max_accel,
    "max_ang_accel": _G.max_ang_accel,
    "i_zone_pos": _G.i_zone_pos,
    "i_zone_att": _G.i_zone_att,
    "payload_mass": 0.0,
    "target_velocity_max": 1.0,
    "joint_tolerance": 0.1,
    "world_frame": "world",
    "base_frame": "base_link",
    "diagnostics_rate": 1.0,
}
ARRAYS: dict[str, list[float]] = {name: list(getattr(_G, name)) for name in VEC3_GAINS}
ARRAYS["payload_offset"] = [0.0, 0.0, 0.0]
SPECS = {
    "rate_hz": ("Hz, control loop rate (fixed at start-up)", 1.0, 2000.0),
    "allocation": ("bounded | pseudo_inverse", None, None),
    "min_manipulability": ("w = sqrt(det(Q Q^T)) below this = singular form: keep the last "
                           + "good Q, diagnostics ERROR", 0.0, 100.0),
    "odom_timeout": ("s, odom older than this (while armed) starts the failsafe", 0.001, 10.0),
    "joint_timeout": ("s, joint_states older than this (while armed) start the failsafe",
                      0.001, 10.0),
    "failsafe": ("land | cut", None, None),
    "land_speed": ("m/s, failsafe descent speed", 0.01, 5.0),
    "land_accel": ("m/s^2, open-loop failsafe: acceleration to the descent speed", 0.01, 10.0),
    "touchdown_height": ("m, CoG height above ground_z counted as touched down", 0.0, 1.0),
    "ground_z": ("m, world height of the ground (failsafe landing)", -1000.0, 1000.0),
    "max_accel": ("m/s^2, clamp of the position P+D term per axis", 0.01, 50.0),
    "max_ang_accel": ("rad/s^2, clamp of the attitude P+D term per axis", 0.01, 1000.0),
    "i_zone_pos": ("m, position error clipped to +-this before integration", 1e-4, 10.0),
    "i_zone_att": ("rad, attitude error clipped to +-this before integration", 1e-4, 3.2),
    "payload_mass": ("kg, payload feed-forward mass (0 = off, Eq. 22-23)", 0.0, 100.0),
    "target_velocity_max": ("m/s, velocity feed-forward of a streamed target_pose (finite "
                            + "differences on its stamps); faster jumps are steps (0 = off)",
                            0.0, 20.0),
    "joint_tolerance": ("rad, joint_states beyond the joint range by more are rejected",
                        0.0, 3.2),
    "world_frame": ("odom/target_pose header frame (fixed)", None, None),
    "base_frame": ("odom child frame, wrench_cmd frame (fixed)", None, None),
    "diagnostics_rate": ("Hz of diagnostics (0 = none)", 0.0, 100.0),
}
ARRAY_DOCS = {
    "kp_pos": "position P gain per axis x, y, z (world), 1/s^2",
    "ki_pos": "position I gain per axis, 1/s^3",
    "kd_pos": "position D gain per axis, 1/s",
    "kp_att": "attitude P gain per body axis, 1/s^2",
    "ki_att": "attitude I gain per body axis, 1/s^3",
    "kd_att": "attitude D gain per body axis, 1/s",
    "i_max_pos": "clamp of the position integral term per axis, m/s^2",
    "i_max_att": "clamp of the attitude integral term per axis, rad/s^2",
    "payload_offset": "payload CoG [x, y, z] from the ring CoG, CoG frame (base_link axes), m",
}
FIXED = ("rate_hz", "world_frame", "base_frame", "config_file", "diagnostics_rate")
WINDOW = 2000  # timing samples kept for mean / p99
#: s: joint states are extrapolated along their measured velocities by their age, at most this
#: (joint_states come at ~100 Hz; under load a sample can be 0.1-0.3 s late while the ring moves).
JOINT_PREDICTION_MAX = 0.15


class InputError(ValueError):
    """A message that is rejected (non-finite, wrong frame, wrong names...)."""


def _float_list(value: Any) -> list[float]:
    """A parameter array (list, tuple, array.array, ndarray) as a list of floats."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
        raise TypeError(f"expected a list of numbers, got {value!r}")
    return [float(x) for x in value]


def _finite(values: list[float], what: str) -> np.ndarray:
    a = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(a)):
        raise InputError(f"{what}: non-finite value")
    return a


def _quat(o: Any, what: str) -> np.ndarray:
    q = _finite([o.x, o.y, o.z, o.w], what)
    n = float(np.linalg.norm(q))
    if not 0.9 < n < 1.1:
        raise InputError(f"{what}: quaternion norm {n:.3g} is not 1")
    return q / n


class FlightControllerNode(Node):
    """ROS wrapper of :class:`FlightController`: parameters, QoS, timer, conversions."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NAME, **kwargs)
        config = load_node_config(self)
        self.robot = config.robot
        self.n = self.robot.n_links
        self.joint_names = [f"joint{i + 1}" for i in range(self.n)]
        self.values = declare_params(self, SCALARS, config, SPECS)
        yaml_values = config.node_params(NAME)
        for name, default in ARRAYS.items():
            raw = yaml_values.get(name, default)
            value = [float(v) for v in raw] if isinstance(raw, (list, tuple)) else raw
            declared = self.declare_parameter(
                name, value, ParameterDescriptor(description=ARRAY_DOCS[name])).value
            self.values[name] = _float_list(declared)
        try:
            self._check(self.values)
            self.controller = FlightController(
                self.robot, self._gains(self.values), self.values["allocation"],
                self.values["min_manipulability"], self.values["land_speed"],
                self.values["land_accel"], self.values["ground_z"],
                self.values["touchdown_height"])
            self.controller.set_payload(self.values["payload_mass"],
                                        self.values["payload_offset"])
        except ValueError as exc:
            raise ConfigError(f"{NAME}: {exc}") from exc
        self.period = 1.0 / float(self.values["rate_hz"])
        self.world_frame = str(self.values["world_frame"])
        self.base_frame = str(self.values["base_frame"])
        self._lock = threading.RLock()
        self.target_velocity = TargetVelocity(float(self.values["target_velocity_max"]))
        self.armed = False
        self.failsafe_active = ""  # "" or the reason
        self.failsafe_overrun = math.nan  # s between the deadline and the failsafe start
        self.failsafe_first_cycle = False  # started in the first cycle past the deadline
        self._odom: tuple[float, Measurement] | None = None  # (receipt time, pose/twist)
        self._joints: tuple[float, np.ndarray, np.ndarray | None] | None = None
        self.rejected = {"odom": 0, "joint_states": 0, "target_pose": 0}
        self.last_reject = {"odom": "", "joint_states": "", "target_pose": ""}
        self._periods: deque[float] = deque(maxlen=WINDOW)
        self._compute: deque[float] = deque(maxlen=WINDOW)
        self._t_last_cycle: float | None = None
        self.cycles = 0
        self._last_out: ControlOutput | None = None
        self._infeasible_cycles = 0

        self.thrust_pub = self.create_publisher(Float64MultiArray, "rotor_thrusts", STREAM_QOS)
        self.wrench_pub = self.create_publisher(WrenchStamped, "wrench_cmd", STREAM_QOS)
        self.armed_pub = self.create_publisher(Bool, "flight_controller/armed", LATCHED_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, "diagnostics", 10)
        # Inputs in their own group (state shared with the cycle is under self._lock): in a
        # multi-threaded executor the busy control timer cannot starve them.
        inputs = MutuallyExclusiveCallbackGroup()
        self.create_subscription(Odometry, "odom", self._on_odom, SENSOR_QOS,
                                 callback_group=inputs)
        self.create_subscription(JointState, "joint_states", self._on_joints, SENSOR_QOS,
                                 callback_group=inputs)
        self.create_subscription(PoseStamped, "target_pose", self._on_target, STREAM_QOS,
                                 callback_group=inputs)
        self.create_service(SetBool, "flight_controller/arm", self._on_arm,
                            callback_group=MutuallyExclusiveCallbackGroup())
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._publish_armed()
        self.timer = self.create_timer(self.period, self._cycle)
        rate = float(self.values["diagnostics_rate"])
        if rate > 0.0:
            self.create_timer(1.0 / rate, self._publish_diagnostics)
        self.get_logger().info(
            f"flight controller at {self.values['rate_hz']:.0f} Hz, allocation "
            f"{self.values['allocation']}, failsafe {self.values['failsafe']}")

    # ------------------------------------------------------------ parameters
    @staticmethod
    def _gains(v: dict[str, Any]) -> Gains:
        return Gains(**{k: tuple(v[k]) for k in VEC3_GAINS},
                     max_accel=float(v["max_accel"]), max_ang_accel=float(v["max_ang_accel"]),
                     i_zone_pos=float(v["i_zone_pos"]), i_zone_att=float(v["i_zone_att"]))

    @classmethod
    def _check(cls, v: dict[str, Any]) -> None:
        """Validate a full parameter set (ValueError names the parameter)."""
        cls._gains(v)
        if v["allocation"] not in METHODS:
            raise ValueError(f"allocation must be one of {METHODS}, got {v['allocation']!r}")
        if v["failsafe"] not in FAILSAFES:
            raise ValueError(f"failsafe must be one of {FAILSAFES}, got {v['failsafe']!r}")
        off = v["payload_offset"]
        if not isinstance(off, (list, tuple)) or len(off) != 3 \
                or not all(isinstance(x, float) and math.isfinite(x) for x in off):
            raise ValueError(f"payload_offset needs 3 finite floats, got {off!r}")
        for name in ("odom_timeout", "joint_timeout", "land_speed", "land_accel"):
            if not (isinstance(v[name], float) and math.isfinite(v[name]) and v[name] > 0.0):
                raise ValueError(f"{name} must be a finite number > 0, got {v[name]!r}")
        for name in ("payload_mass", "min_manipulability", "touchdown_height",
                     "joint_tolerance", "target_velocity_max"):
            if not (isinstance(v[name], float) and math.isfinite(v[name]) and v[name] >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v[name]!r}")

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        candidate = dict(self.values)
        for p in params:
            if p.name in FIXED and self.has_parameter(p.name) \
                    and p.value != self.get_parameter(p.name).value:
                return SetParametersResult(successful=False,
                                           reason=f"{p.name} is fixed at start-up")
            value = p.value
            if p.name in ARRAYS:
                try:
                    value = _float_list(value)
                except (TypeError, ValueError):
                    return SetParametersResult(successful=False,
                                               reason=f"{p.name}: needs a list of 3 numbers")
            elif isinstance(value, int) and not isinstance(value, bool) \
                    and isinstance(SCALARS.get(p.name), float):
                value = float(value)
            candidate[p.name] = value
        try:
            self._check(candidate)
            gains = self._gains(candidate)
        except (ValueError, TypeError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        with self._lock:
            c = self.controller
            c.set_gains(gains)
            c.allocation_method = candidate["allocation"]
            c.allocator.min_manipulability = float(candidate["min_manipulability"])
            c.land_speed = float(candidate["land_speed"])
            c.land_accel = float(candidate["land_accel"])
            c.ground_z = float(candidate["ground_z"])
            c.touchdown_height = float(candidate["touchdown_height"])
            c.set_payload(float(candidate["payload_mass"]), candidate["payload_offset"])
            self.target_velocity.max_speed = float(candidate["target_velocity_max"])
            self.values = candidate
        return SetParametersResult(successful=True)

    # ---------------------------------------------------------------- inputs
    def _reject(self, what: str, reason: str) -> None:
        with self._lock:
            self.rejected[what] += 1
            self.last_reject[what] = reason

    def _on_odom(self, msg: Odometry) -> None:
        now = time.monotonic()
        try:
            if msg.header.frame_id != self.world_frame:
                raise InputError(f"frame_id {msg.header.frame_id!r} != {self.world_frame!r}")
            if msg.child_frame_id != self.base_frame:
                raise InputError(f"child_frame_id {msg.child_frame_id!r} != "
                                 f"{self.base_frame!r}")
            p = msg.pose.pose.position
            pos = _finite([p.x, p.y, p.z], "position")
            quat = _quat(msg.pose.pose.orientation, "orientation")
            lin = msg.twist.twist.linear
            ang = msg.twist.twist.angular
            v_body = _finite([lin.x, lin.y, lin.z], "linear velocity")
            omega = _finite([ang.x, ang.y, ang.z], "angular velocity")
        except InputError as exc:
            self._reject("odom", str(exc))
            return
        v_world = quat_to_matrix(quat) @ v_body  # nav_msgs: twist in the child frame
        with self._lock:
            self._odom = (now, Measurement(pos, quat, v_world, omega, np.zeros(self.n)))

    def _on_joints(self, msg: JointState) -> None:
        now = time.monotonic()
        try:
            index = {name: i for i, name in enumerate(msg.name)}
            missing = [j for j in self.joint_names if j not in index]
            if missing or len(msg.position) != len(msg.name):
                raise InputError(f"missing joints {missing}" if missing
                                 else "name/position lengths differ")
            q = _finite([msg.position[index[j]] for j in self.joint_names], "position")
            qd = None  # measured joint velocities, when the message has valid ones
            if len(msg.velocity) == len(msg.name):
                v = np.array([msg.velocity[index[j]] for j in self.joint_names], dtype=float)
                qd = v if np.all(np.isfinite(v)) else None
            tol = float(self.values["joint_tolerance"])
            if np.any(q < self.robot.joint_min - tol) or np.any(q > self.robot.joint_max + tol):
                raise InputError("joint angle outside the joint range")
        except InputError as exc:
            self._reject("joint_states", str(exc))
            return
        with self._lock:
            self._joints = (now, q, qd)

    def _on_target(self, msg: PoseStamped) -> None:
        try:
            if msg.header.frame_id != self.world_frame:
                raise InputError(f"frame_id {msg.header.frame_id!r} != {self.world_frame!r}")
            p = msg.pose.position
            pos = _finite([p.x, p.y, p.z], "position")
            quat = _quat(msg.pose.orientation, "orientation")
        except InputError as exc:
            self._reject("target_pose", str(exc))
            return
        now = time.monotonic()
        st = msg.header.stamp
        stamp = st.sec + 1e-9 * st.nanosec if (st.sec or st.nanosec) else now
        with self._lock:
            self.target_velocity.update(stamp, now, pos)
            self.controller.set_target(pos, quat)  # its velocity is set every cycle (_control)

    def _measurement(self) -> Measurement | None:
        if self._odom is None or self._joints is None:
            return None
        m = self._odom[1]
        t_joints, q, qd = self._joints
        if qd is not None:  # carry the joints over a late sample along the measured velocities
            age = min(max(time.monotonic() - t_joints, 0.0), JOINT_PREDICTION_MAX)
            q = np.clip(q + qd * age, self.robot.joint_min, self.robot.joint_max)
        return Measurement(m.position, m.quat, m.velocity, m.omega, q, qd)

    def _ages(self, now: float) -> tuple[float, float]:
        odom_age = now - self._odom[0] if self._odom else math.inf
        joint_age = now - self._joints[0] if self._joints else math.inf
        return odom_age, joint_age

    # ------------------------------------------------------------------- arm
    def _on_arm(self, request: SetBool.Request, response: SetBool.Response) -> SetBool.Response:
        with self._lock:
            if not request.data:
                was = self.armed
                self._disarm("disarm requested")
                self.failsafe_active = ""  # acknowledged (an automatic disarm keeps it shown)
                response.success = True
                response.message = "disarmed" if was else "already disarmed"
                return response
            if self.armed:
                response.success = True
                response.message = "already armed"
                return response
            now = time.monotonic()
            odom_age, joint_age = self._ages(now)
            meas = self._measurement()
            reason = ""
            if odom_age > self.values["odom_timeout"]:
                reason = f"odom is stale or missing (age {odom_age:.3g} s)"
            elif joint_age > self.values["joint_timeout"]:
                reason = f"joint_states are stale or missing (age {joint_age:.3g} s)"
            else:
                self.controller.reset()
                self.controller.hold_here(meas)  # type: ignore[arg-type]
                if self.controller.allocator.singular:
                    reason = (f"singular form: w = {self.controller.allocator.manipulability:.3g}"
                              f" < {self.values['min_manipulability']}")
            if reason:
                response.success = False
                response.message = f"refused: {reason}"
                self.get_logger().warn(f"arming refused: {reason}")
                return response
            self.armed = True
            self.failsafe_active = ""
            self._publish_armed()
            response.success = True
            response.message = "armed"
            self.get_logger().info("armed: holding the current pose")
            return response

    def _disarm(self, why: str) -> None:
        was = self.armed
        self.armed = False
        self.controller.reset()
        self._publish_zero()
        self._publish_armed()
        if was:
            self.get_logger().info(f"disarmed: {why}")

    def _publish_armed(self) -> None:
        self.armed_pub.publish(Bool(data=self.armed))

    # ----------------------------------------------------------------- cycle
    def _cycle(self) -> None:
        start = time.monotonic()
        if self._t_last_cycle is not None:
            self._periods.append(start - self._t_last_cycle)
        self._t_last_cycle = start
        with self._lock:
            try:
                self.cycles += 1
                if not self.armed:
                    self._publish_zero()
                    return
                out = self._control(start)
                if out is None:
                    return
                self._publish(out)
                self._last_out = out
                if out.allocation is not None and not out.allocation.feasible:
                    self._infeasible_cycles += 1
                if out.mode == "landed":
                    self.get_logger().info("failsafe landing: touched down")
                    self._disarm("landed")
            finally:
                self._compute.append(time.monotonic() - start)

    def _control(self, now: float) -> ControlOutput | None:
        odom_age, joint_age = self._ages(now)
        stale_odom = odom_age > self.values["odom_timeout"]
        stale_joints = joint_age > self.values["joint_timeout"]
        if (stale_odom or stale_joints) and not self.failsafe_active:
            what = "odom" if stale_odom else "joint_states"
            age = odom_age if stale_odom else joint_age
            timeout = self.values["odom_timeout" if stale_odom else "joint_timeout"]
            self.failsafe_overrun = age - timeout  # s past the deadline when it started
            # the check runs every cycle: the previous cycle came before the deadline
            prev = self._periods[-1] if self._periods else math.inf
            self.failsafe_first_cycle = bool(self.failsafe_overrun < prev)
            self.failsafe_active = f"{what} stale ({age:.3f} s)"
            self.get_logger().error(f"failsafe {self.values['failsafe']}: {self.failsafe_active}")
            self._publish_diagnostics()
        meas = self._measurement()
        c = self.controller
        if self.failsafe_active:
            if self.values["failsafe"] == "cut":
                self._disarm(f"failsafe cut: {self.failsafe_active}")
                return None
            if not stale_odom and meas is not None:
                c.begin_landing(now, meas)
                return c.compute(now, meas)
            return c.compute_open_loop(now)
        c.target_velocity = self.target_velocity.velocity(now)  # zero once the target is held
        return c.compute(now, meas)  # type: ignore[arg-type]

    def _publish_zero(self) -> None:
        self.thrust_pub.publish(Float64MultiArray(data=[0.0] * self.n))

    def _publish(self, out: ControlOutput) -> None:
        self.thrust_pub.publish(Float64MultiArray(data=[float(u) for u in out.thrusts]))
        msg = WrenchStamped()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = self.base_frame
        f, t = out.wrench[:3], out.wrench[3:]
        msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z = (float(x) for x in f)
        msg.wrench.torque.x, msg.wrench.torque.y, msg.wrench.torque.z = (float(x) for x in t)
        self.wrench_pub.publish(msg)

    # ----------------------------------------------------------- diagnostics
    def timing(self) -> dict[str, float]:
        """Measured period (mean, p99, p99 error vs nominal) and compute time, ms."""
        per = np.array(self._periods) if self._periods else np.array([math.nan])
        comp = np.array(self._compute) if self._compute else np.array([math.nan])
        err = np.abs(per - self.period)
        return {
            "rate_hz": 1.0 / float(np.mean(per)) if self._periods else math.nan,
            "period_mean_ms": 1e3 * float(np.mean(per)),
            "period_median_ms": 1e3 * float(np.median(per)),
            "period_p99_ms": 1e3 * float(np.percentile(per, 99)),
            "period_error_median_ms": 1e3 * float(np.median(err)),
            "period_error_p99_ms": 1e3 * float(np.percentile(err, 99)),
            "compute_mean_ms": 1e3 * float(np.mean(comp)),
            "compute_median_ms": 1e3 * float(np.median(comp)),
            "compute_p99_ms": 1e3 * float(np.percentile(comp, 99)),
            "compute_max_ms": 1e3 * float(np.max(comp)),
            "timing_samples": len(self._periods),
        }

    def _publish_diagnostics(self) -> None:
        with self._lock:
            now = time.monotonic()
            odom_age, joint_age = self._ages(now)
            c = self.controller
            out = self._last_out
            timing = self.timing()
            mode = c.mode if self.armed else "disarmed"
            level = ERROR if self.failsafe_active else OK
            msg = (f"failsafe {self.values['failsafe']}: {self.failsafe_active}"
                   if self.failsafe_active else f"{mode} at {timing['rate_hz']:.1f} Hz")
            control = diagnostic_status(self, level, msg, {
                "armed": self.armed, "mode": mode, "failsafe": self.failsafe_active or "none",
                "failsafe_overrun_ms": 1e3 * self.failsafe_overrun,
                "failsafe_first_cycle": self.failsafe_first_cycle,
                **timing, "nominal_rate_hz": float(self.values["rate_hz"]),
                "cycles": self.cycles,
                "position_error_m": float(np.linalg.norm(out.position_error)) if out else 0.0,
                "attitude_error_rad": float(np.linalg.norm(out.attitude_error)) if out else 0.0,
            }, "control")
            alloc = out.allocation if out is not None else None
            singular = c.allocator.singular and math.isfinite(c.allocator.manipulability)
            a_level = ERROR if singular else (WARN if alloc is not None and not alloc.feasible
                                              else OK)
            a_msg = (f"singular form: w = {c.allocator.manipulability:.3g} < "
                     f"{c.allocator.min_manipulability}, using the last good Q" if singular
                     else "wrench not allocated" if a_level == WARN else "ok")
            un = alloc.unallocated if alloc is not None else np.zeros(6)
            allocation = diagnostic_status(self, a_level, a_msg, {
                "method": c.allocation_method,
                "manipulability": float(c.allocator.manipulability),
                "min_manipulability": c.allocator.min_manipulability,
                "singular": bool(singular),
                "saturated_rotors": (",".join(str(i + 1) for i in alloc.saturated_indices)
                                     if alloc is not None else ""),
                "unallocated_norm": float(np.linalg.norm(un)),
                **{f"unallocated_{k}": float(x) for k, x in
                   zip(("fx", "fy", "fz", "tx", "ty", "tz"), un, strict=True)},
                "infeasible_cycles": self._infeasible_cycles,
                "payload_mass": c.payload.mass,
            }, "allocation")
            stale = odom_age > self.values["odom_timeout"] or \
                joint_age > self.values["joint_timeout"]
            i_level = WARN if stale or any(self.rejected.values()) else OK
            inputs = diagnostic_status(self, i_level, "stale input" if stale else
                                       "rejected messages" if i_level == WARN else "ok", {
                "odom_age_s": odom_age, "joint_age_s": joint_age,
                **{f"rejected_{k}": v for k, v in self.rejected.items()},
                **{f"last_reject_{k}": v for k, v in self.last_reject.items() if v},
            }, "inputs")
            self.diag_pub.publish(diagnostic_array(self, [control, allocation, inputs]))


def main(args: list[str] | None = None) -> None:
    """Entry point."""
    raise SystemExit(run_node(FlightControllerNode, args))


if __name__ == "__main__":
    main()
