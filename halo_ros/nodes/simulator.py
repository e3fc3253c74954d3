"""`ros2 run halo_ros simulator`: the simulated world (plant, mocap, object) behind the boards.

Wiring around :class:`~halo_ros.sim.world.SimWorld` (the core: advanced only by explicit times):

- The boards: a :class:`~halo_ros.sim.emulator.BoardEmulator` whose physics is the world, on the
  bridge's default link (MAVLink 2 on ``udpin:127.0.0.1:14600``; ``transport: serial`` creates a
  pty linked at ``serial_port``), so ``hardware_bridge`` with its defaults talks to it as to the
  real boards, grippers included (the magnets are switched through the bridge's ``grippers/set``
  / ``grippers/command``; the board reports 0 off / 1 on / 2 holding).
- ``odom`` (nav_msgs/Odometry, ``world`` -> ``base_link``, twist in ``base_link``): motion capture
  at ``mocap_rate`` with noise, ``mocap_latency`` and ``mocap_dropout``, stamped with the capture
  time; covariance diagonals = the noise variances.
- ``simulator/object`` (geometry_msgs/PolygonStamped, ``world``, top surface) at ``object_rate``
  and ``simulator/grasped`` (std_msgs/Bool, latched, on change); the grasp state (grasped,
  carried, holding grippers, last grasp event) is in ``diagnostics``. There is no grasp service:
  the magnets are the boards' (see above).
- ``diagnostics``: physics (sim time, lag or pace), mocap, board link, object.

Time (decision):
- ``publish_clock: false`` (default): the physics thread advances the world to the node clock
  (simulated time = node clock - its value at start), so it runs in wall time, or follows a
  ``/clock`` from elsewhere when the simulator itself has ``use_sim_time``. Stamps are node-clock
  times.
- ``publish_clock: true``: the simulator is the time source. Its thread steps the world by
  ``1 / clock_rate`` s, publishes the odom samples due, then ``/clock`` (rosgraph_msgs/Clock,
  starting at 0 = the world's time), paced at ``real_time_factor`` simulated s per wall s
  (``0`` = as fast as possible: for runs whose other nodes keep up or do not need to). When the
  machine cannot keep the pace, the debt beyond ``max_lag`` s is dropped (the run becomes slower
  than real time rather than bursting, counted as ``slips``). Stamps (odom, object) are world
  times; the simulator sets its own ``use_sim_time`` so its diagnostics are stamped the same
  way; the board emulator is stepped in the same loop at each step's time (frames from the
  bridge take effect at the next step, <= 1/clock_rate later; feedback on simulated time at any
  real_time_factor). Every other node runs with
  ``use_sim_time:=true``; ``clock_rate`` must be at least the fastest node timer (the flight
  controller's 200 Hz): 200 Hz by default, one /clock per control cycle (the plant takes its own
  substeps). Every sim-time node wakes on each /clock message (a fraction of a ms of CPU each in
  rclpy), so a faster clock costs every process CPU.
- The clock waits for the nodes it drives (:class:`~halo_ros.sim.clock_gate.ClockGate`,
  ``sync_lead`` / ``sync_timeout``): it does not advance past ``t`` while the newest
  ``wrench_cmd`` stamp (the flight controller's cycle, stamped with its due time) or motor
  command arrival (the bridge's answer to it) is older than ``t - sync_lead``, or the newest
  ``joint_states`` arrival (the bridge's answer to the board feedback) older than one feedback
  period more, so a loaded machine gives a slower run rather than a controller that acts late
  (or skips cycles) in simulated time. ``flight_controller/armed`` false lets ``wrench_cmd`` go
  at once (a disarmed controller sends none); a stream silent for ``sync_timeout`` wall s (a
  hung or dead node) is let go until its next message. Waits and releases are in
  ``diagnostics`` (physics).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from typing import Any

from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point32, PolygonStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Bool

from halo_ros.core.config import ConfigError
from halo_ros.hardware.bridge import ThrustCurve
from halo_ros.hardware.transport import LinkError, PtyLink, open_transport
from halo_ros.nodes.common import (
    ERROR,
    OK,
    WARN,
    SchemaParams,
    diagnostic_array,
    diagnostic_status,
    load_node_config,
    run_node,
    stamp_to_sec,
)
from halo_ros.nodes.interfaces import LATCHED_QOS, publisher, subscription
from halo_ros.sim.clock_gate import ClockGate
from halo_ros.sim.emulator import BoardEmulator, EmulatorParams, board_settings
from halo_ros.sim.world import (
    MocapSample,
    SimulatorParams,
    SimWorld,
    plant_differences,
    world_config,
)

NAME = "simulator"
PARAMS = SimulatorParams


class Simulator(Node):
    """HALO in simulation behind the emulated boards (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NAME, **kwargs)
        self.emulator: BoardEmulator | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        config = load_node_config(self)
        self.params = SchemaParams(self, SimulatorParams, config, on_change=self._on_params)
        p: SimulatorParams = self.params.value
        self.world = SimWorld(config.robot, world_config(p, config),
                              ThrustCurve.from_config(config))
        mc = self.world.config.mocap
        self._pose_cov = [mc.position_noise ** 2] * 3 + [mc.attitude_noise ** 2] * 3
        self._twist_cov = [mc.velocity_noise ** 2] * 3 + [mc.angular_velocity_noise ** 2] * 3
        self.publish_clock = p.publish_clock
        self._rtf = p.real_time_factor
        self._rtf_changed = threading.Event()
        lead = p.sync_lead if p.publish_clock else 0.0
        # joint_states answer the board feedback: one feedback period more than the rest
        self._gate = ClockGate(lead=lead, timeout=p.sync_timeout,
                               leads={"joint_states": lead + 1.0 / p.feedback_rate})
        self._gate_cv = threading.Condition()
        self._motor_heard: float | None = None  # the newest motor command the gate heard, s
        if self._gate.enabled:
            subscription(self, "wrench_cmd", lambda m: self._heard(
                "wrench_cmd", stamp_to_sec(m.header.stamp)))
            subscription(self, "joint_states", lambda m: self._heard(
                "joint_states", self._sim_t))  # an answer to the feedback: its arrival counts
            subscription(self, "flight_controller/armed", self._on_armed)

        self.odom_pub = publisher(self, "odom")
        self.diag_pub = publisher(self, "diagnostics")
        self.clock_pub = self.create_publisher(Clock, "/clock", 10) if self.publish_clock \
            else None
        self.object_pub = self.create_publisher(PolygonStamped, "simulator/object", 10)
        self.grasped_pub = self.create_publisher(Bool, "simulator/grasped", LATCHED_QOS)
        self._grasped: bool | None = None
        self.create_timer(1.0 / p.diagnostics_rate, self._publish_diagnostics)
        if self.world.object is not None:
            if p.object_rate > 0.0:
                self.create_timer(1.0 / p.object_rate, self._publish_object)
            self.create_timer(0.02, self._publish_grasped)

        self._lock = threading.Lock()  # counters shared with the physics thread
        self._odom_count = 0
        self._latency_sum = 0.0
        self._lag_window = 0.0
        self._max_lag = 0.0
        self._slips = 0
        self._window = (time.monotonic(), 0.0, 0)  # wall s, sim s, odom count
        self._sim_t = 0.0  # simulated time published so far (publish_clock)
        self._t0_ns: int | None = None  # node clock at the world's t = 0 (node-clock mode)

        if self.publish_clock:
            self._t0_ns = 0
            self.set_parameters([Parameter("use_sim_time", Parameter.Type.BOOL, True)])
            clock = self._published_time
            loop = self._clock_loop
        else:
            self._sim_now()  # bind t = 0 to the node clock now
            clock = self._sim_now
            loop = self._follow_loop
        self.emulator = self._make_emulator(config, p, clock)
        if not self.publish_clock:
            self.emulator.start()  # its own thread on the node clock; else stepped with /clock
        self._thread = threading.Thread(target=loop, name="sim-physics", daemon=True)
        self._thread.start()
        diffs = plant_differences(p)
        self.get_logger().info(
            f"simulator: boards on {self.emulator.transport.describe()}, odom at "
            f"{mc.rate:g} Hz (latency {mc.latency * 1e3:g} ms), plant at "
            f"{self.world.plant.config.rate_hz:g} Hz, "
            + (f"/clock source at {p.clock_rate:g} Hz x{p.real_time_factor:g}"
               if self.publish_clock else "on the node clock")
            + (", object loaded" if self.world.object is not None else "")
            + ("; plant differs: " + ", ".join(f"{k}={v}" for k, v in diffs) if diffs else ""))

    # ------------------------------------------------------------- set-up
    def _make_emulator(self, config: Any, p: SimulatorParams, clock: Any) -> BoardEmulator:
        robot = config.robot
        params = EmulatorParams.from_robot(robot, feedback_rate=p.feedback_rate,
                                           telemetry_rate=p.telemetry_rate,
                                           command_timeout=p.command_timeout,
                                           esc_arm_time=p.esc_arm_time)
        try:
            link = PtyLink(symlink=p.serial_port) if p.transport == "serial" else None
            settings = board_settings(p.transport, p.mavlink_url, n=robot.n_links,
                                      signing_key=p.signing_key)
            transport = open_transport(settings, link=link)
        except (LinkError, OSError) as exc:
            raise ConfigError(f"simulator: cannot open the board link: {exc}") from exc
        return BoardEmulator(transport, params, model=self.world, clock=clock)

    def _on_params(self, p: SimulatorParams) -> None:
        self._rtf = p.real_time_factor
        self._rtf_changed.set()

    # --------------------------------------------------------------- time
    def _node_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def _sim_now(self) -> float:
        """Simulated time on the node clock, s (0 until the node clock runs)."""
        if self._t0_ns is None:
            now = self._node_ns()
            if now == 0:  # use_sim_time before the first /clock
                return 0.0
            self._t0_ns = now
        return max(0.0, (self._node_ns() - self._t0_ns) * 1e-9)

    @property
    def clock_gate(self) -> ClockGate:
        """The clock gate (inspection; disabled unless publish_clock)."""
        return self._gate

    def _heard(self, name: str, t: float) -> None:
        """A followed stream's message (clock gate) of simulated time ``t``."""
        with self._gate_cv:
            self._gate.heard(name, t)
            self._gate_cv.notify_all()

    def _wait_for_followers(self, t: float) -> float:
        """Hold the clock before ``t`` while a followed node trails it (module doc). The board
        link is served meanwhile (frames take effect at the next step, as always). Returns the
        wall s waited."""
        gate = self._gate
        if not gate.enabled:
            return 0.0
        start = time.monotonic()
        with self._gate_cv:
            first = True
            while not self._stop.is_set():
                held = gate.holding(t, time.monotonic())
                if not held:
                    break
                if first:
                    gate.count_holds(held)
                    first = False
                emu = self.emulator
                # waiting for a motor command: on the board link itself (it wakes at the frame);
                # else on the followed topics' notification
                on_link = emu is not None and "motor_commands" in held
                if not on_link:
                    self._gate_cv.wait(0.002)
                if emu is not None:
                    self._gate_cv.release()
                    try:
                        self._step_emulator(emu, self._sim_t, 0.002 if on_link else 0.0)
                    finally:
                        self._gate_cv.acquire()
            waited = 0.0 if first else time.monotonic() - start
            gate.waited(waited)
        return waited

    def _on_armed(self, msg: Any) -> None:
        """A disarmed controller stops wrench_cmd: the clock gate lets it go at once."""
        if not msg.data:
            with self._gate_cv:
                self._gate.ended("wrench_cmd", self._sim_t)
                self._gate_cv.notify_all()

    def _step_emulator(self, emu: BoardEmulator, now: float, timeout: float = 0.0) -> None:
        """Step the boards at ``now`` (simulated s), waiting up to ``timeout`` wall s for a frame;
        the clock gate hears each new motor command at its arrival (the bridge's answer to the
        controller's cycle)."""
        emu.step(now=now, timeout=timeout)
        t_cmd = emu.last_command_time
        if self._gate.enabled and t_cmd is not None and t_cmd != self._motor_heard:
            self._motor_heard = t_cmd
            self._heard("motor_commands", t_cmd)

    def _published_time(self) -> float:
        return self._sim_t

    def _stamp(self, t: float) -> Time:
        ns = (self._t0_ns or 0) + round(t * 1e9)
        return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    # ------------------------------------------------------------ physics
    def _follow_loop(self) -> None:
        """Node-clock mode: advance the world to the node clock, publish odom when due."""
        world = self.world
        while not self._stop.is_set():
            now = self._sim_now()
            samples = world.take_mocap(now)
            self._note_lag(self._sim_now() - world.time)
            if not self._publish_samples(samples, now):
                return
            wake = min(world.mocap.next_delivery(), now + 0.005)
            self._stop.wait(max(0.0, wake - self._sim_now()))

    def _clock_loop(self) -> None:
        """Time-source mode: fixed steps, odom, /clock, paced at real_time_factor."""
        world = self.world
        h = 1.0 / float(self.params.value.clock_rate)
        max_lag = float(self.params.value.max_lag)
        k = 0
        anchor_wall, anchor_t = time.monotonic(), 0.0
        while not self._stop.is_set():
            k += 1
            t = k * h
            if self._wait_for_followers(t) > 0.0:  # the pace restarts after a wait: no burst
                anchor_wall, anchor_t = time.monotonic(), t - h
            samples = world.take_mocap(t)
            emu = self.emulator
            if emu is not None:
                # the bridge's frames of the last step apply from t; feedback at t
                self._step_emulator(emu, t)
            if not self._publish_samples(samples, t):
                return
            self._sim_t = t
            try:
                assert self.clock_pub is not None
                self.clock_pub.publish(Clock(clock=self._stamp(t)))
            except Exception:  # the context is shut down (Ctrl-C) before destroy_node
                if self.context.ok():
                    raise
                return
            if self._rtf_changed.is_set():
                self._rtf_changed.clear()
                anchor_wall, anchor_t = time.monotonic(), t
            rtf = self._rtf
            if rtf <= 0.0:
                time.sleep(0)  # let the other threads run
                continue
            wait = anchor_wall + (t - anchor_t) / rtf - time.monotonic()
            self._note_lag(max(0.0, -wait) * rtf)
            if wait > 0.0:
                self._stop.wait(wait)
            elif -wait * rtf > max_lag:  # cannot keep the pace: drop the debt
                with self._lock:
                    self._slips += 1
                anchor_wall, anchor_t = time.monotonic(), t

    def _note_lag(self, lag: float) -> None:
        with self._lock:
            self._lag_window = max(self._lag_window, lag)
            self._max_lag = max(self._max_lag, lag)

    def _publish_samples(self, samples: list[MocapSample], now: float) -> bool:
        """Publish odom samples; False once the context is shut down."""
        try:
            for s in samples:
                self._publish_odom(s, now)
        except Exception:  # the context is shut down (Ctrl-C) before destroy_node
            if self.context.ok():
                raise
            return False
        return True

    def _publish_odom(self, s: MocapSample, now: float) -> None:
        msg = Odometry()
        msg.header.stamp = self._stamp(s.t)
        msg.header.frame_id = self.params.value.world_frame
        msg.child_frame_id = self.params.value.base_frame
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

    def _publish_grasped(self) -> None:
        """simulator/grasped on every change (polled at 50 Hz of the node clock)."""
        obj = self.world.object
        held = bool(obj is not None and obj.grasped)
        if held != self._grasped:
            self._grasped = held
            self.grasped_pub.publish(Bool(data=held))

    def _publish_object(self) -> None:
        outline = self.world.object_outline()
        if outline is None:
            return
        msg = PolygonStamped()
        msg.header.stamp = self._stamp(self.world.time)
        msg.header.frame_id = self.params.value.world_frame
        msg.polygon.points = [Point32(x=float(x), y=float(y), z=float(z)) for x, y, z in outline]
        self.object_pub.publish(msg)

    # -------------------------------------------------------- diagnostics
    def _publish_diagnostics(self) -> None:
        st = self.world.status()
        wall = time.monotonic()
        with self._lock:
            w_prev, t_prev, n_prev = self._window
            dt_wall = max(wall - w_prev, 1e-9)
            rate_wall = (self._odom_count - n_prev) / dt_wall
            pace = (st["sim_time"] - t_prev) / dt_wall
            self._window = (wall, st["sim_time"], self._odom_count)
            lag_window, self._lag_window = self._lag_window, 0.0
            latency = self._latency_sum / self._odom_count if self._odom_count else math.nan
            odom_count, max_lag, slips = self._odom_count, self._max_lag, self._slips
        p: SimulatorParams = self.params.value
        finite = all(math.isfinite(float(st[k])) for k in ("base_x", "base_y", "base_z"))
        if not finite:
            level, msg = ERROR, "plant state is not finite"
        elif lag_window > p.max_lag:
            level, msg = WARN, f"physics lags its clock by {lag_window * 1e3:.0f} ms"
        else:
            level, msg = OK, "running"
        physics = {k: st[k] for k in ("sim_time", "steps", "max_catch_up_steps", "base_x",
                                      "base_y", "base_z", "mass", "thrust_sum", "thrust_max",
                                      "motor_commands", "joint_target_msgs")}
        physics.update(lag=lag_window, max_lag=max_lag, real_time_factor=pace,
                       time_source=self.publish_clock, slips=slips, **self._gate_status(),
                       plant_differences=", ".join(f"{k}={v}" for k, v in plant_differences(p))
                       or "none")
        statuses = [diagnostic_status(self, level, msg, physics, "physics")]
        mc = self.world.config.mocap
        sim_rate = rate_wall / pace if pace > 1e-9 else 0.0  # per simulated s
        m_level = OK if odom_count and sim_rate > 0.5 * mc.rate * (1.0 - mc.dropout) else WARN
        statuses.append(diagnostic_status(
            self, m_level, f"odom at {sim_rate:.1f} Hz (simulated time)", {
                "rate": sim_rate, "rate_setting": mc.rate, "latency_setting": mc.latency,
                "dropout_setting": mc.dropout, "dropped": st["mocap_dropped"],
                "mean_latency": latency, "published": odom_count}, "mocap"))
        emu = self.emulator
        if emu is not None:
            with emu.lock:
                board = {"esc_armed": emu.esc_armed, "watchdog_tripped": emu.watchdog_tripped,
                         "accepted": emu.accepted, "rejected": emu.rejected,
                         "watchdog_trips": emu.watchdog_trips,
                         "bridge_heartbeats": emu.bridge_heartbeats,
                         "joint_targets": emu.joint_targets_received,
                         "gripper_commands": st["gripper_commands"],
                         "link": emu.transport.describe()}
            b_level = OK if emu.bridge_heartbeats else WARN
            b_msg = "bridge connected" if emu.bridge_heartbeats else "no bridge heartbeat yet"
            if emu.watchdog_tripped:
                b_level, b_msg = WARN, "motor command watchdog tripped"
            statuses.append(diagnostic_status(self, b_level, b_msg, board, "boards"))
        if self.world.object is not None:
            obj = {k: st[k] for k in ("object_grasped", "object_carried", "magnets_on",
                                      "grippers_holding", "grasps", "releases", "lifts",
                                      "set_downs", "downwash_z", "last_grasp")}
            state = ("carried" if st["object_carried"] else
                     "grasped" if st["object_grasped"] else "resting")
            statuses.append(diagnostic_status(self, OK, f"object {state}", obj, "object"))
        self.diag_pub.publish(diagnostic_array(self, statuses))

    def _gate_status(self) -> dict[str, object]:
        with self._gate_cv:
            return self._gate.status() if self._gate.enabled else {"sync_lead": 0.0}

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
