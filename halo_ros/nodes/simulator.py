"""`ros2 run halo_ros simulator`: the plant behind the board emulator, a mocap `odom`, the grasp.

- The boards: a :class:`~halo_ros.sim.emulator.BoardEmulator` whose physics is the plant
  (:class:`~halo_ros.sim.world.SimWorld`), on the bridge's default link (MAVLink 2 on
  ``udpin:127.0.0.1:14600``; ``transport: serial`` creates a pty linked at ``serial_port``), so
  ``hardware_bridge`` with its defaults talks to it as to the real boards.
- ``odom`` (nav_msgs/Odometry, ``world`` -> ``base_link``, twist in ``base_link``): motion capture
  at ``mocap_rate`` with noise and ``mocap_latency``, stamped with the capture time; covariance
  diagonals = the noise variances; linear velocity = the mean over the capture period.
- Servos: a first-order position loop (``servo_time_constant``) before the rate limit.
- ``/clock`` (rosgraph_msgs/Clock) at ``clock_rate`` when ``publish_clock`` is true: simulated
  time since the start; stamps then use that time base (nodes may run with use_sim_time).
  The simulation itself always runs in real time (the bridge's watchdogs are wall-clock).
- ``simulator/grasp`` (std_srvs/SetBool): true attaches the object when the grippers are over it
  at the grasp height (success false + the reason otherwise), false releases it.
  ``simulator/grasped`` (std_msgs/Bool, latched) and ``simulator/object``
  (geometry_msgs/PolygonStamped, ``world``, top surface) show its state.
- ``diagnostics``: physics (sim time, lag), mocap, board link, object.

A physics thread advances the plant in real time and publishes ``odom`` when each sample is due;
the emulator runs in its own thread; the executor serves the grasp service and timers.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Point32, PolygonStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Bool
from std_srvs.srv import SetBool

from halo_ros.core.config import ConfigError
from halo_ros.hardware.transport import LinkError, PtyLink, open_transport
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
from halo_ros.sim.emulator import (
    DEFAULT_PTY,
    DEFAULT_URL,
    BoardEmulator,
    EmulatorParams,
    board_settings,
)
from halo_ros.sim.world import WORLD_DEFAULTS, MocapSample, SimWorld, world_from_config

NAME = "simulator"

DEFAULTS: dict[str, Any] = {
    "transport": "mavlink",
    "mavlink_url": DEFAULT_URL,
    "serial_port": DEFAULT_PTY,
    "signing_key": "",
    "feedback_rate": 100.0,
    "telemetry_rate": 10.0,
    "command_timeout": 0.3,
    "esc_arm_time": 0.1,
    **WORLD_DEFAULTS,
    "publish_clock": False,
    "clock_rate": 100.0,
    "object_rate": 5.0,
    "world_frame": "world",
    "base_frame": "base_link",
    "diagnostics_rate": 1.0,
    "max_lag": 0.05,
}

SPECS: dict[str, tuple[str, float | None, float | None]] = {
    "transport": ("board link protocol: mavlink | serial", None, None),
    "mavlink_url": ("board end of the MAVLink link (the bridge sends to it)", None, None),
    "serial_port": ("serial protocol: symlink created to the emulator's pty", None, None),
    "signing_key": ("MAVLink 2 signing: '' off, 64 hex digits, or a passphrase", None, None),
    "feedback_rate": ("Hz of board joint feedback", 1.0, 1000.0),
    "telemetry_rate": ("Hz of ESC telemetry / board status", 0.1, 100.0),
    "command_timeout": ("s without a motor command before the board stops the motors",
                        0.01, 10.0),
    "esc_arm_time": ("s of safe commands before the ESCs arm", 0.0, 10.0),
    "rate_hz": ("plant integration rate, Hz (RK4, >= 500)", 500.0, 20000.0),
    "rotor_time_constant": ("s, first-order rotor lag (0 = none)", 0.0, 1.0),
    "thrust_noise_rel": ("relative thrust noise std", 0.0, 1.0),
    "thrust_noise_abs": ("additive thrust noise std, N", 0.0, 10.0),
    "seed": ("noise seed (mocap uses seed + 1)", 0, 2**31 - 1),
    "ground": ("simulate the ground plane", None, None),
    "ground_z": ("m, ground height", -100.0, 100.0),
    "initial_position": ("[x, y, z] m, base link at start (world)", None, None),
    "initial_yaw": ("rad, base link yaw at start", -math.pi, math.pi),
    "initial_form": ("joint angles at start, rad ([] = regular polygon)", None, None),
    "servo_time_constant": ("s, servo position loop as a first-order lag (0 = ideal)", 0.0, 1.0),
    "mocap_rate": ("Hz of odom", 1.0, 1000.0),
    "mocap_latency": ("s from capture to publication", 0.0, 1.0),
    "mocap_position_noise": ("m, position noise std", 0.0, 1.0),
    "mocap_attitude_noise": ("rad, attitude noise std (rotation vector)", 0.0, 1.0),
    "mocap_velocity_noise": ("m/s, linear velocity noise std", 0.0, 10.0),
    "mocap_angular_velocity_noise": ("rad/s, angular velocity noise std", 0.0, 10.0),
    "object_sample": ("form_optimizer sample outline of the object ('' = none)", None, None),
    "object_outline": ("flat [x0, y0, ...] m, overrides object_sample", None, None),
    "object_position": ("[x, y] m, world position of the outline's origin", None, None),
    "object_yaw": ("rad, world yaw of the outline", -math.pi, math.pi),
    "object_mass": ("kg", 0.001, 1000.0),
    "object_cog": ("[x, y] m in the outline frame ([] = area centroid)", None, None),
    "object_height": ("m, object thickness", 0.0, 10.0),
    "grasp_height": ("m, nominal gripper height above the object's top to grasp", 0.0, 10.0),
    "grasp_height_tolerance": ("m, allowed deviation from grasp_height", 0.0, 10.0),
    "grasp_inside_margin": ("m, every gripper at least this far inside the outline",
                            -1.0, 1.0),
    "lift_hysteresis": ("m above the grasp height before the object hangs free", 0.0, 1.0),
    "publish_clock": ("publish /clock (simulated time since the start)", None, None),
    "clock_rate": ("Hz of /clock", 1.0, 1000.0),
    "object_rate": ("Hz of simulator/object (0 = never)", 0.0, 100.0),
    "world_frame": ("odom header frame", None, None),
    "base_frame": ("odom child frame", None, None),
    "diagnostics_rate": ("Hz of diagnostics", 0.1, 50.0),
    "max_lag": ("s the physics may lag the clock before diagnostics warn", 0.001, 10.0),
}


def declare_all(node: Node, defaults: dict[str, Any], config: Any,
                specs: dict[str, tuple[str, float | None, float | None]]) -> dict[str, Any]:
    """:func:`declare_params`, but list parameters that are empty in halo.yaml are declared as
    typed double arrays (an untyped ``[]`` could not be overridden); unset means ``[]``."""
    yaml_values = config.node_params(node.get_name())
    empty = [k for k, d in defaults.items()
             if isinstance(yaml_values.get(k, d), list) and not yaml_values.get(k, d)]
    values = declare_params(node, {k: d for k, d in defaults.items() if k not in empty},
                            config, specs)
    for k in empty:
        desc = ParameterDescriptor(description=specs.get(k, ("",))[0])
        values[k] = list(node.declare_parameter(k, Parameter.Type.DOUBLE_ARRAY, desc).value
                         or [])
    return values


class Simulator(Node):
    """HALO in simulation behind the emulated boards (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NAME, **kwargs)
        self.emulator: BoardEmulator | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        config = load_node_config(self)
        v = declare_all(self, DEFAULTS, config, SPECS)
        self.values = v
        self.world: SimWorld = world_from_config(config, {k: v[k] for k in WORLD_DEFAULTS})
        cov = self.world.config.mocap
        self._pose_cov = [cov.position_noise ** 2] * 3 + [cov.attitude_noise ** 2] * 3
        self._twist_cov = [cov.velocity_noise ** 2] * 3 + [cov.angular_velocity_noise ** 2] * 3
        self.world_frame, self.base_frame = str(v["world_frame"]), str(v["base_frame"])
        self.publish_clock = bool(v["publish_clock"])
        self._clock_period = 1.0 / float(v["clock_rate"])
        self.max_lag = float(v["max_lag"])

        self.odom_pub = self.create_publisher(Odometry, "odom", STREAM_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, "diagnostics", 10)
        self.clock_pub = self.create_publisher(Clock, "/clock", 10) if self.publish_clock \
            else None
        self.grasped_pub = self.create_publisher(Bool, "simulator/grasped", LATCHED_QOS)
        self.object_pub = self.create_publisher(PolygonStamped, "simulator/object", 10)
        self.create_service(SetBool, "simulator/grasp", self._on_grasp)
        self.create_timer(1.0 / float(v["diagnostics_rate"]), self._publish_diagnostics)
        if self.world.object is not None and float(v["object_rate"]) > 0.0:
            self.create_timer(1.0 / float(v["object_rate"]), self._publish_object)

        self._lock = threading.Lock()  # odom/clock counters
        self._odom_count = 0
        self._odom_window: tuple[float, int] = (time.monotonic(), 0)
        self._max_lag = 0.0
        self._lag_window = 0.0
        self._latency_sum = 0.0

        # Start: bind the simulated clock to wall time, then the boards and physics.
        self.world.bind_clock(time.monotonic)
        self._stamp0_ns = 0 if self.publish_clock else self.get_clock().now().nanoseconds
        self.emulator = self._make_emulator(config, v)
        self.emulator.start()
        self._publish_grasped()
        self._thread = threading.Thread(target=self._physics_loop, name="sim-physics",
                                        daemon=True)
        self._thread.start()
        self.get_logger().info(
            f"simulator: boards on {self.emulator.transport.describe()}, odom at "
            f"{cov.rate:g} Hz (latency {cov.latency * 1e3:g} ms), plant at "
            f"{self.world.plant.config.rate_hz:g} Hz"
            + (", object loaded" if self.world.object is not None else ""))

    # ------------------------------------------------------------- set-up
    def _make_emulator(self, config: Any, v: dict[str, Any]) -> BoardEmulator:
        robot = config.robot
        params = EmulatorParams.from_robot(robot, feedback_rate=float(v["feedback_rate"]),
                                           telemetry_rate=float(v["telemetry_rate"]),
                                           command_timeout=float(v["command_timeout"]),
                                           esc_arm_time=float(v["esc_arm_time"]))
        protocol = str(v["transport"])
        if protocol not in ("mavlink", "serial"):
            raise ConfigError(f"simulator.transport: must be 'mavlink' or 'serial', "
                              f"got {protocol!r}")
        try:
            link = PtyLink(symlink=str(v["serial_port"])) if protocol == "serial" else None
            settings = board_settings(protocol, str(v["mavlink_url"]), n=robot.n_links,
                                      signing_key=str(v["signing_key"]))
            transport = open_transport(settings, link=link)
        except (LinkError, OSError) as exc:
            raise ConfigError(f"simulator: cannot open the board link: {exc}") from exc
        return BoardEmulator(transport, params, model=self.world, clock=self.world.clock)

    # ------------------------------------------------------------ physics
    def _physics_loop(self) -> None:
        world = self.world
        next_clock = 0.0
        last_clock = -math.inf
        while not self._stop.is_set():
            now = world.clock()
            samples = world.take_mocap(now)
            lag = world.clock() - world.time
            with self._lock:
                self._lag_window = max(self._lag_window, lag)
                self._max_lag = max(self._max_lag, lag)
            try:
                for s in samples:
                    self._publish_odom(s, now)
                if self.clock_pub is not None and now >= next_clock and world.time > last_clock:
                    last_clock = world.time  # /clock never repeats or goes back
                    self.clock_pub.publish(Clock(clock=self._stamp(last_clock)))
                    next_clock = max(next_clock + self._clock_period, now)
            except Exception:  # the context is shut down (Ctrl-C) before destroy_node
                if self.context.ok():
                    raise
                return
            wake = min(world.mocap.next_delivery(),
                       next_clock if self.clock_pub is not None else math.inf,
                       now + 0.005)
            self._stop.wait(max(0.0, wake - world.clock()))

    def _stamp(self, t: float) -> Any:
        from builtin_interfaces.msg import Time

        ns = self._stamp0_ns + round(t * 1e9)
        return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    def _publish_odom(self, s: MocapSample, now: float) -> None:
        msg = Odometry()
        msg.header.stamp = self._stamp(s.t)
        msg.header.frame_id = self.world_frame
        msg.child_frame_id = self.base_frame
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        p.x, p.y, p.z = (float(x) for x in s.position)
        q.x, q.y, q.z, q.w = (float(x) for x in s.quat)
        tw = msg.twist.twist
        tw.linear.x, tw.linear.y, tw.linear.z = (float(x) for x in s.linear)
        tw.angular.x, tw.angular.y, tw.angular.z = (float(x) for x in s.angular)
        pc = [0.0] * 36
        tc = [0.0] * 36
        for i in range(6):
            pc[7 * i] = self._pose_cov[i]
            tc[7 * i] = self._twist_cov[i]
        msg.pose.covariance = pc
        msg.twist.covariance = tc
        self.odom_pub.publish(msg)
        with self._lock:
            self._odom_count += 1
            self._latency_sum += now - s.t

    # -------------------------------------------------------------- grasp
    def _on_grasp(self, request: SetBool.Request, response: SetBool.Response
                  ) -> SetBool.Response:
        res = self.world.grasp(bool(request.data))
        response.success = res.success
        response.message = res.message
        self.get_logger().info(f"grasp({bool(request.data)}): {res.message}")
        self._publish_grasped()
        self._publish_object()
        return response

    def _publish_grasped(self) -> None:
        obj = self.world.object
        self.grasped_pub.publish(Bool(data=bool(obj is not None and obj.grasped)))

    def _publish_object(self) -> None:
        outline = self.world.object_outline()
        if outline is None:
            return
        msg = PolygonStamped()
        msg.header.stamp = self._stamp(self.world.time)
        msg.header.frame_id = self.world_frame
        msg.polygon.points = [Point32(x=float(x), y=float(y), z=float(z)) for x, y, z in outline]
        self.object_pub.publish(msg)

    # -------------------------------------------------------- diagnostics
    def _publish_diagnostics(self) -> None:
        st = self.world.status()
        now = time.monotonic()
        with self._lock:
            t_prev, n_prev = self._odom_window
            rate = (self._odom_count - n_prev) / max(now - t_prev, 1e-9)
            self._odom_window = (now, self._odom_count)
            lag_window, self._lag_window = self._lag_window, 0.0
            latency = self._latency_sum / self._odom_count if self._odom_count else math.nan
            odom_count, max_lag = self._odom_count, self._max_lag
        finite = all(math.isfinite(float(st[k])) for k in ("base_x", "base_y", "base_z"))
        if not finite:
            level, msg = ERROR, "plant state is not finite"
        elif lag_window > self.max_lag:
            level, msg = WARN, f"physics lags the clock by {lag_window * 1e3:.0f} ms"
        else:
            level, msg = OK, "running"
        physics = {k: st[k] for k in ("sim_time", "steps", "max_catch_up_steps", "base_x",
                                      "base_y", "base_z", "mass", "thrust_sum", "thrust_max",
                                      "motor_commands", "joint_target_msgs")}
        physics.update(lag=lag_window, max_lag=max_lag)
        statuses = [diagnostic_status(self, level, msg, physics, "physics")]
        mocap = self.world.config.mocap
        m_level = OK if odom_count and rate > 0.5 * mocap.rate else WARN
        statuses.append(diagnostic_status(
            self, m_level, f"odom at {rate:.1f} Hz", {
                "rate": rate, "rate_setting": mocap.rate, "latency_setting": mocap.latency,
                "mean_latency": latency, "published": odom_count}, "mocap"))
        emu = self.emulator
        if emu is not None:
            with emu.lock:
                board = {"esc_armed": emu.esc_armed, "watchdog_tripped": emu.watchdog_tripped,
                         "accepted": emu.accepted, "rejected": emu.rejected,
                         "watchdog_trips": emu.watchdog_trips,
                         "bridge_heartbeats": emu.bridge_heartbeats,
                         "joint_targets": emu.joint_targets_received,
                         "link": emu.transport.describe()}
            b_level = OK if emu.bridge_heartbeats else WARN
            b_msg = "bridge connected" if emu.bridge_heartbeats else "no bridge heartbeat yet"
            if emu.watchdog_tripped:
                b_level, b_msg = WARN, "motor command watchdog tripped"
            statuses.append(diagnostic_status(self, b_level, b_msg, board, "boards"))
        if self.world.object is not None:
            obj = {k: st[k] for k in ("object_grasped", "object_carried", "grasps",
                                      "grasp_refusals", "releases", "lifts", "set_downs",
                                      "last_grasp")}
            state = ("carried" if st["object_carried"] else
                     "grasped" if st["object_grasped"] else "resting")
            statuses.append(diagnostic_status(self, OK, f"object {state}", obj, "object"))
        self.diag_pub.publish(diagnostic_array(self, statuses))

    def destroy_node(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self.emulator is not None:
            self.emulator.stop()
            self.emulator = None
        super().destroy_node()


def main() -> None:
    """Entry point."""
    sys.exit(run_node(Simulator))


if __name__ == "__main__":
    main()
