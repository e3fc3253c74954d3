"""`ros2 run halo_ros simulator`: the simulated world (plant, mocap, object) behind the boards.

Wiring (``docs/simulation.md``) of :class:`~halo_ros.sim.world.SimWorld` (the world),
:class:`~halo_ros.sim.emulator.BoardEmulator` (the boards on the bridge's default link:
MAVLink 2 on ``udpin:127.0.0.1:14600``, or a pty at ``serial_port`` with ``transport: serial``;
the magnets are switched through the bridge), :class:`~halo_ros.sim.pacer.Pacer` (real-time
pacing), :class:`~halo_ros.sim.clock_gate.GatedBoards` (the clock waits for the nodes it
drives) and :mod:`halo_ros.sim.health` (the diagnostics' levels).

Publishes ``odom`` (mocap at ``mocap_rate``, stamped with the capture time, ``world`` ->
``base_link``, covariance diagonals = the noise variances; with ``mocap_output: pose``
``mocap/pose`` instead, geometry_msgs/PoseStamped, as a real mocap driver: ``mocap_bridge``
makes ``odom`` of it), ``simulator/ground_truth`` (the
plant's true state at every capture time, also while mocap is lost; zero covariance; for the
analysis only), ``simulator/faults`` (each injected ``fault_*`` as it strikes and ends; the
world and the boards apply them, :mod:`halo_ros.sim.faults`), ``simulator/object`` (the object's
top outline in ``world``), ``simulator/grasped`` (latched, on change), ``diagnostics``
(physics, mocap, boards, object) and, with ``publish_clock: true``, ``/clock``.

Time: ``publish_clock: false``: the world follows the node clock (wall time, or a ``/clock``
from elsewhere with ``use_sim_time``). ``publish_clock: true``: the simulator is the time
source: steps of ``1 / clock_rate`` s (odom, the boards, ``/clock`` from 0) paced at
``real_time_factor``, held while ``wrench_cmd``, the bridge's motor commands or
``joint_states`` trail the clock by more than ``sync_lead`` (``joint_states``: one feedback
period more); ``flight_controller/armed`` false lets ``wrench_cmd`` go at once.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from typing import Any

from builtin_interfaces.msg import Time
from geometry_msgs.msg import PolygonStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Bool, String

from halo_ros.hardware.bridge import ThrustCurve
from halo_ros.nodes import interfaces as itf
from halo_ros.nodes.common import (
    SchemaParams,
    load_node_config,
    run_node,
    stamp_to_sec,
    status_array,
)
from halo_ros.sim import health
from halo_ros.sim.clock_gate import ClockGate, GatedBoards
from halo_ros.sim.dynamixel_bus import simulator_servo_bus
from halo_ros.sim.emulator import BoardEmulator, simulator_boards
from halo_ros.sim.pacer import Pacer
from halo_ros.sim.world import (
    MocapSample,
    SimulatorParams,
    SimWorld,
    plant_differences,
    world_config,
)

NAME = "simulator"
#: s: the interpreter's thread switch interval while the simulator serves a Dynamixel bus.
BUS_SWITCH_INTERVAL = 0.001
PARAMS = SimulatorParams


class Simulator(Node):
    """HALO in simulation behind the emulated boards (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NAME, **kwargs)
        self.emulator: BoardEmulator | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._rates: queue.SimpleQueue[float] = queue.SimpleQueue()  # new real_time_factors
        config = load_node_config(self)
        self.params = SchemaParams(self, SimulatorParams, config,
                                   on_change=lambda v: self._rates.put(v.real_time_factor))
        p: SimulatorParams = self.params.value
        self.world = SimWorld(config.robot, world_config(p, config),
                              ThrustCurve.from_config(config))
        mc = self.world.config.mocap
        self._pose_var = [mc.position_noise ** 2] * 3 + [mc.attitude_noise ** 2] * 3
        self._twist_var = [mc.velocity_noise ** 2] * 3 + [mc.angular_velocity_noise ** 2] * 3
        self.publish_clock = p.publish_clock
        self.meter = health.Meter(wall=time.monotonic())
        self.pacer = Pacer(p.real_time_factor, p.max_lag)
        lead = p.sync_lead if p.publish_clock else 0.0
        self.sync = GatedBoards(ClockGate(lead=lead, timeout=p.sync_timeout,
                                          leads={"joint_states": lead + 1.0 / p.feedback_rate}))
        self._t0_ns: int | None = 0 if self.publish_clock else None  # node clock at t = 0
        if self.sync.gate.enabled:
            itf.subscription(self, "wrench_cmd", lambda m: self.sync.heard(
                "wrench_cmd", stamp_to_sec(m.header.stamp)))
            itf.subscription(self, "joint_states", lambda m: self.sync.heard(
                "joint_states"))  # an answer to the feedback: its arrival counts
            itf.subscription(self, "flight_controller/armed", lambda m: None if m.data else
                             self.sync.ended("wrench_cmd"))  # disarmed: it sends none
        self.pose_only = p.mocap_output == "pose"
        self.odom_pub = itf.publisher(self, "mocap/pose" if self.pose_only else "odom")
        self.truth_pub = itf.publisher(self, "simulator/ground_truth")
        self.faults_pub = itf.publisher(self, "simulator/faults")
        self._zero6 = [0.0] * 6
        self._failsafe_seen = 0  # board failsafe lines published
        self.diag_pub = itf.publisher(self, "diagnostics")
        self.clock_pub = self.create_publisher(Clock, "/clock", 10) if self.publish_clock \
            else None
        self.object_pub = self.create_publisher(PolygonStamped, "simulator/object", 10)
        self.grasped_pub = self.create_publisher(Bool, "simulator/grasped", itf.LATCHED_QOS)
        self._grasped: bool | None = None
        self.create_timer(1.0 / p.diagnostics_rate, self._publish_diagnostics)
        if self.world.object is not None:
            if p.object_rate > 0.0:
                self.create_timer(1.0 / p.object_rate, self._publish_object)
            self.create_timer(0.02, self._publish_grasped)
        if self.publish_clock:  # the boards are stepped with /clock
            self.set_parameters([Parameter("use_sim_time", Parameter.Type.BOOL, True)])
            self.emulator = self.sync.boards = simulator_boards(
                p, config.robot, self.world, lambda: self.sync.t, self.world.faults,
                self.world.curve)
        else:  # the boards on their own thread on the node clock; t = 0 bound to it now
            self._sim_now()
            self.emulator = simulator_boards(p, config.robot, self.world, self._sim_now,
                                             self.world.faults, self.world.curve)
            self.emulator.start()
        # servo_bus: dynamixel, on the boards' clock
        self.servo_bus = simulator_servo_bus(p, config, self.world, self.emulator.clock)
        if self.servo_bus is not None:
            # the bus thread answers within the driver's read timeout (ms) only if it gets the
            # interpreter soon after its pty wakes it: switch threads every 1 ms, not 5 ms
            sys.setswitchinterval(BUS_SWITCH_INTERVAL)
            self.servo_bus.start()
            self.get_logger().info(f"Dynamixel bus of {len(self.servo_bus.bus.servos)} servos "
                                   f"on {self.servo_bus.path} ({self.servo_bus.slave_path})")
        self._thread = threading.Thread(
            target=self._clock_loop if self.publish_clock else self._follow_loop,
            name="sim-physics", daemon=True)
        self._thread.start()
        self.get_logger().info(health.startup_line(
            self.world, self.emulator.transport.describe(), p, plant_differences(p)))

    @property
    def clock_gate(self) -> ClockGate:
        """The clock gate (inspection; disabled unless publish_clock)."""
        return self.sync.gate

    def _sim_now(self) -> float:
        """Simulated time on the node clock, s (0 until the node clock runs)."""
        now = self.get_clock().now().nanoseconds
        if self._t0_ns is None:
            if now == 0:  # use_sim_time before the first /clock
                return 0.0
            self._t0_ns = now
        return max(0.0, (now - self._t0_ns) * 1e-9)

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
            self.meter.lag(self._sim_now() - world.time)
            if not self._publish(self._publish_odom, samples, now):
                return
            self._stop.wait(max(0.0, min(world.mocap.next_delivery(), now + 0.005)
                                - self._sim_now()))

    def _clock_loop(self) -> None:
        """Time-source mode: fixed steps, each held by the gate, stepped, paced (Pacer.run);
        a step on time or late yields the GIL only (sleep(0))."""
        self.pacer.run(1.0 / float(self.params.value.clock_rate), self._clock_step,
                       time.monotonic,
                       lambda s: self._stop.wait(s) if s > 0.0 else time.sleep(0),
                       lambda t: self.sync.hold(t, time.monotonic, self._stop.is_set),
                       lambda: None if self._rates.empty() else self._rates.get(),
                       self._stop.is_set, self.meter.lag)

    def _clock_step(self, t: float) -> bool:
        """One step to ``t``: odom due, the boards (the bridge's frames of the last step apply
        from ``t``), /clock. False once the context is shut down."""
        samples = self.world.take_mocap(t)
        self.sync.step(t)
        if not self._publish(self._publish_step, samples, t):
            return False
        self.sync.t = t
        return True

    def _publish(self, send: Any, *args: Any) -> bool:
        """``send(*args)``; False once the context is shut down (Ctrl-C before destroy_node)."""
        try:
            send(*args)
        except Exception:
            if self.context.ok():
                raise
            return False
        return True

    def _publish_odom(self, samples: list[MocapSample], now: float) -> None:
        p = self.params.value
        for s in samples:
            if self.pose_only:
                self.odom_pub.publish(itf.pose_stamped(self._stamp(s.t), p.world_frame,
                                                       s.position, s.quat))
            else:
                self.odom_pub.publish(itf.odometry(self._stamp(s.t), p.world_frame,
                                                   p.base_frame, s.position, s.quat, s.linear,
                                                   s.angular, self._pose_var, self._twist_var))
            self.meter.odom(now - s.t)
        for s in self.world.take_ground_truth(now):
            self.truth_pub.publish(itf.odometry(self._stamp(s.t), p.world_frame, p.base_frame,
                                                s.position, s.quat, s.linear, s.angular,
                                                self._zero6, self._zero6))
        for t, line in self.world.take_fault_events():
            self.faults_pub.publish(String(data=line))
            self.get_logger().warning(f"t={t:.2f} s: {line}")
        emu = self.emulator
        if emu is not None and len(emu.failsafe_log) > self._failsafe_seen:
            with emu.lock:
                lines = emu.failsafe_log[self._failsafe_seen:]
                self._failsafe_seen = len(emu.failsafe_log)
            for t, line in lines:
                self.faults_pub.publish(String(data=f"boards: {line}"))
                self.get_logger().warning(f"t={t:.2f} s: boards: {line}")

    def _publish_step(self, samples: list[MocapSample], t: float) -> None:
        self._publish_odom(samples, t)
        self.clock_pub.publish(Clock(clock=self._stamp(t)))

    def _publish_grasped(self) -> None:
        """simulator/grasped on every change (polled at 50 Hz of the node clock)."""
        held = bool(self.world.object is not None and self.world.object.grasped)
        if held != self._grasped:
            self._grasped = held
            self.grasped_pub.publish(Bool(data=held))

    def _publish_object(self) -> None:
        outline = self.world.object_outline()
        if outline is None:
            return
        self.object_pub.publish(itf.polygon(self._stamp(self.world.time),
                                            self.params.value.world_frame, outline))

    def _publish_diagnostics(self) -> None:
        st = self.world.status()
        p: SimulatorParams = self.params.value
        r = self.meter.take(time.monotonic(), st["sim_time"])
        extra = {"time_source": self.publish_clock, "slips": self.pacer.slips,
                 **self.sync.status(), "plant_differences": ", ".join(
                     f"{k}={v}" for k, v in plant_differences(p)) or "none"}
        self.diag_pub.publish(status_array(
            self, health.statuses(self.world, st, r, p.max_lag, extra, self.emulator)))

    def destroy_node(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self.emulator is not None:
            self.emulator.stop()
            self.emulator = None
        if getattr(self, "servo_bus", None) is not None:
            self.servo_bus.unplug()
            self.servo_bus = None
        super().destroy_node()


def main() -> None:
    """Entry point."""
    sys.exit(run_node(Simulator))


if __name__ == "__main__":
    main()
