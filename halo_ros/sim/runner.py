"""The closed loop in simulated time: the shipped cores around the simulated world, no DDS.

:class:`ClosedLoop` steps, with explicit times everywhere (integer microseconds of simulated
time, so the schedule is exact and a run is deterministic for a seed):

- the :class:`~halo_ros.sim.world.SimWorld` (plant at ``simulator.rate_hz``, mocap at
  ``simulator.mocap_rate`` with its latency and noise, the object and the grippers);
- with ``simulator.mocap_output: pose``: the poses only, through ``mocap_bridge``'s
  :class:`~halo_ros.core.mocap_filter.MocapFilter` (section ``mocap_bridge``), whose twist the
  flight controller and the mission get; :meth:`ClosedLoop.mocap_errors` compares it with the
  plant's true twist at each sample's stamp;
- the boards, :class:`~halo_ros.sim.emulator.BoardEmulator`, and
  :class:`~halo_ros.hardware.bridge.BridgeCore` (tick at ``hardware_bridge.command_rate``)
  joined by a :class:`~halo_ros.sim.emulator.LockstepLink`: real frames of the ``protocol``
  (default :data:`PROTOCOL`, the plain serial protocol, whose codec costs less per frame than
  pymavlink's and carries the same f32 values; ``protocol=None`` takes ``simulator.transport``);
- :class:`~halo_ros.core.flight_core.FlightCore` at ``flight_controller.rate_hz``;
- :class:`~halo_ros.planning.planner_core.PlannerCore` at ``transformation_planner.rate_hz``;
- the boards' IMU (the world's IMU model, ``simulator.imu_*``, sent over the link and checked
  by the bridge core as on the robot) into
  :meth:`~halo_ros.core.flight_core.FlightCore.imu` (``imu=False``: none);
- with a mission: :class:`~halo_ros.planning.mission_core.MissionCore` at ``mission.rate_hz``
  and :class:`~halo_ros.planning.form_optimizer_core.FormOptimizerCore`, synchronously when the
  mission asks (its wall-time budget set out of reach: only its iteration caps bound it, so the
  answer does not depend on the machine's speed).

Fault reports (:attr:`~halo_ros.core.flight_core.FlightStep.faults`,
:attr:`~halo_ros.planning.planner_core.PlannerStep.fault`) reach the mission through
:attr:`~halo_ros.planning.mission_core.MissionObs.faults` (the ``faults`` topic of the nodes) and
the tap. A test withholds an input from every core (``ClosedLoop.withhold``: ``"odom"``,
``"joint_states"``, ``"imu"``, ``"battery"``) to fly a lost sensor.

The tap also gets ``flight_controller/payload_estimate`` at its rate while armed and, on every
change, ``simulator/grasped`` (the simulator node's topic: the truth the analysis plots the
estimate against).

Every rate, timeout and wire setting comes from the nodes' schemas over the config sections (the
nodes read the same ones). Within one instant the order is: plant (and mocap delivery), boards,
bridge receive, scripts (:meth:`ClosedLoop.every`), flight controller, bridge tick, servo bus
cycle (with Dynamixel servos, at ``hardware_bridge.joint_command_rate``), planner, mission.
Messages between the cores take effect at the next instant they are read, as on the wire.

What the nodes would publish goes to an optional :class:`Tap` (topic names from
:mod:`halo_ros.core.interface_spec`, stamps in simulated ns): the lock-step demo's bag
(:class:`halo_ros.tools.lockstep.BagTap`), with the simulator's ``simulator/ground_truth`` and
``simulator/faults`` (the injected faults as they strike, ``simulator.fault_*``: the world and
the boards apply them, the boards fly their failsafe descent on a link loss).
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from halo_ros.core.config import Config, ConfigError
from halo_ros.core.flight_core import FlightCore, FlightParams, FlightStep
from halo_ros.core.interface_spec import PAYLOAD_ESTIMATE_RATE, TOPICS
from halo_ros.core.joints import joint_names
from halo_ros.core.mocap_filter import MocapBridgeParams, MocapEstimate, MocapFilter
from halo_ros.core.model import RobotModel
from halo_ros.core.params import build
from halo_ros.core.rotation import quat_to_matrix
from halo_ros.core.status import WARN
from halo_ros.hardware.backends import BackendContext, make_backends
from halo_ros.hardware.backends.dynamixel import dynamixel_params
from halo_ros.hardware.bridge import (
    BatteryOut,
    BridgeParams,
    FeedbackOut,
    GripperOut,
    GripperStateGate,
    ImuOut,
)
from halo_ros.planning import mission_core as M
from halo_ros.planning.form_optimizer_core import FormOptimizerCore, FormOptimizerParams
from halo_ros.planning.planner import PlannerParams, key_forms
from halo_ros.planning.planner_core import PlannerCore
from halo_ros.sim.dynamixel_bus import EmulatedBus, InProcessPort, joint_bus
from halo_ros.sim.emulator import LockstepLink, simulator_board_params, simulator_failsafe
from halo_ros.sim.world import (
    SimulatorParams,
    SimWorld,
    simulator_params,
    world_from_config,
)

US = 1_000_000  # microseconds per second
#: The closed loop's default wire protocol (module docstring).
PROTOCOL = "serial"
#: The form optimizer's wall-time budget in the closed loop, s: out of reach, so its iteration
#: caps end it and the answer does not depend on the machine's speed.
FORM_TIME_BUDGET = 600.0


def period_us(rate_hz: float) -> int:
    """The period of ``rate_hz`` in whole microseconds (at least 1)."""
    return max(1, round(US / float(rate_hz)))


def _path(name: str) -> str:
    return TOPICS[name].path


class Tap(Protocol):
    """Receives what the nodes would publish (absolute topic names, stamps in simulated ns)."""

    def odom(self, t_ns: int, stamp_ns: int, pos: np.ndarray, quat: np.ndarray,
             lin: np.ndarray, ang: np.ndarray, topic: str = "/odom") -> None: ...

    def joints(self, topic: str, t_ns: int, q: np.ndarray, qd: np.ndarray | None = None
               ) -> None: ...

    def thrusts(self, t_ns: int, thrusts: np.ndarray, wrench: np.ndarray | None) -> None: ...

    def wrench(self, topic: str, t_ns: int, wrench: np.ndarray) -> None: ...

    def pose(self, topic: str, t_ns: int, pos: np.ndarray, quat: np.ndarray,
             stamp_ns: int | None = None) -> None: ...

    def polygon(self, t_ns: int, outline: np.ndarray, z: float) -> None: ...

    def boolean(self, topic: str, t_ns: int, value: bool) -> None: ...

    def string(self, topic: str, t_ns: int, value: str) -> None: ...

    def uint8s(self, topic: str, t_ns: int, values: np.ndarray) -> None: ...

    def battery(self, t_ns: int, b: BatteryOut) -> None: ...

    def close(self) -> None: ...


@dataclass
class RunResult:
    """How a mission run went: result, simulated / wall / CPU time (s), phases (t, name), the
    log lines and the message counters."""

    completed: bool
    result: str
    sim_time: float
    wall_time: float
    cpu_time: float
    phases: list[tuple[float, str]]
    log: list[str]
    counters: dict[str, int]
    mocap: dict[str, float] = field(default_factory=dict)  # ClosedLoop.mocap_errors()


class _Forms:
    """``form_optimizer/object`` + ``form_optimizer/optimize`` on the form optimizer core."""

    def __init__(self, config: Config) -> None:
        params = build(FormOptimizerParams, config.node_params("form_optimizer"),
                       "form_optimizer")
        self.core = FormOptimizerCore(RobotModel(config.robot),
                                      replace(params, time_budget=FORM_TIME_BUDGET))

    def object(self, now: float, outline: np.ndarray, z: float) -> None:
        self.core.outline(now, np.asarray(outline, float)[:, :2], "world", float(z))

    def optimize(self, now: float, current_q: np.ndarray | None
                 ) -> tuple[bool, str, np.ndarray | None, tuple[np.ndarray, float] | None]:
        """(success, message, form rad, grasp pose ((3,) m, yaw rad)) for the latest outline."""
        if current_q is not None:
            self.core.joint_states(now, current_q)
        a = self.core.optimize(now)
        if not a.publishable or a.grasp is None:
            return False, a.message, None, None
        g = a.grasp
        return True, a.message, np.asarray(a.q, float), (np.array([g.x, g.y, g.z]), g.psi)


class ClosedLoop:
    """The shipped cores around a :class:`SimWorld` on one simulated clock (module docstring).

    ``mission``: the mission's parameters (None = no mission: a script drives the cores through
    :meth:`every`); ``sim_values`` override the ``simulator`` section (``{"seed": 3}``),
    ``flight_values`` the ``flight_controller`` one, ``planner_values`` the
    ``transformation_planner`` one; ``tap`` receives the published messages;
    ``out`` gets the log lines; ``protocol``: the boards' wire protocol, ``"serial"`` or
    ``"mavlink"`` (None = ``simulator.transport``); ``servos``: who serves the joints,
    ``"halo_board"`` (the emulated board) or ``"dynamixel"`` (an emulated Dynamixel bus driven
    by the world's joints, on the in-process SDK port on simulated time, behind the bridge's
    Dynamixel backend; None = ``simulator.servo_bus``); ``imu``: feed the flight core the board
    IMU the bridge receives.
    """

    def __init__(self, config: Config, mission: M.MissionParams | None = None,
                 sim_values: dict[str, Any] | None = None,
                 flight_values: dict[str, Any] | None = None,
                 planner_values: dict[str, Any] | None = None, tap: Tap | None = None,
                 out: Callable[[str], None] | None = None,
                 protocol: str | None = PROTOCOL, servos: str | None = None,
                 imu: bool = True) -> None:
        self.config = config
        robot = config.robot
        self.n = robot.n_links
        self.robot_gravity = robot.gravity
        self.out = out or (lambda s: None)
        self.sim: SimulatorParams = simulator_params(
            {**config.node_params("simulator"), **(sim_values or {})})
        self.world: SimWorld = world_from_config(config, sim_values or {})
        ep = simulator_board_params(self.sim, robot)
        bp = BridgeParams.from_values(robot, config.node_params("hardware_bridge"))
        bp = replace(bp, servo_backend=servos or self.sim.servo_bus)
        #: the emulated Dynamixel bus and its in-process port (servos "dynamixel"), else None
        self.servo_bus: EmulatedBus | None = None
        self.servo_port: InProcessPort | None = None
        port = None
        if bp.servo_backend == "dynamixel":
            dp = dynamixel_params(BackendContext(bp, robot, config.nodes))
            self.servo_bus = joint_bus(self.world, dp.ids, dp.models, dp.offsets, dp.signs,
                                       self.world.clock, baud=dp.baud)
            port = self.servo_port = InProcessPort(self.servo_bus, port_name=dp.port)
        backends = make_backends(bp, robot, config.nodes, port=port)
        self.link = LockstepLink(protocol or self.sim.transport, robot, bridge_params=bp,
                                 params=ep, model=self.world, now=0.0,
                                 signing_key=bp.signing_key, faults=self.world.faults,
                                 failsafe=simulator_failsafe(self.sim, robot, self.world.curve),
                                 backends=backends)
        self.bridge = self.link.core
        self._grip_gate = GripperStateGate(self.bridge.p.gripper_state_period)
        self.board = self.link.emulator
        self.flight_params = build(FlightParams, {**config.node_params("flight_controller"),
                                                  **(flight_values or {})},
                                   "flight_controller")
        self.flight = FlightCore(robot, self.flight_params)
        self.planner = PlannerCore(RobotModel(robot), PlannerParams.from_mapping(
            {**config.node_params("transformation_planner"), **(planner_values or {})}))
        self.mp = mission
        self.mission: M.MissionCore | None = None
        self.forms: _Forms | None = None
        if mission is not None:
            self.forms = _Forms(config)
            self.mission = M.MissionCore(mission, robot, key_forms(config),
                                         M.configured_object(mission, config))
        self.obs = M.MissionObs()
        self.tap = tap
        self.mocap_filter: MocapFilter | None = None
        if self.sim.mocap_output == "pose":
            self.mocap_filter = MocapFilter(build(
                MocapBridgeParams, config.node_params("mocap_bridge"), "mocap_bridge"))
        self._truth: deque[tuple[int, np.ndarray, np.ndarray]] = deque(maxlen=1000)
        self._mocap_err = {"n": 0, "v2": 0.0, "w2": 0.0, "v_max": 0.0, "w_max": 0.0}
        # schedule (microseconds)
        self.p_plant = period_us(self.sim.rate_hz)
        self.p_flight = period_us(self.flight_params.rate_hz)
        self.p_bridge = period_us(self.bridge.p.command_rate)
        self.p_servos = 0 if self.bridge.servos.on_board_link else \
            period_us(self.bridge.p.joint_command_rate)
        self.p_planner = period_us(self.planner.params.rate_hz)
        self.p_mission = period_us(mission.rate_hz) if mission is not None else 0
        self.p_payload = period_us(PAYLOAD_ESTIMATE_RATE)
        self._grasped: bool | None = None
        self.scripts: list[tuple[int, Callable[[ClosedLoop], None]]] = []
        self.now_us = 0
        self.armed = False
        self.q: np.ndarray | None = None
        self.last_flight: FlightStep | None = None
        self.grippers: np.ndarray | None = None  # the boards' latest gripper states
        self.log: list[str] = []
        self.phases: list[tuple[float, str]] = []
        self.counters = {"odom": 0, "joint_states": 0, "thrust_cycles": 0,
                         "joint_targets": 0, "mission_steps": 0, "mocap_poses": 0}
        self._started = False
        self._stop_at: int | None = None
        self._failsafe_seen = 0  # board failsafe log lines printed
        #: inputs withheld from every core (a lost sensor): "odom", "joint_states", "imu"
        self.withhold: set[str] = set()
        self.imu = imu
        self.faults: list[tuple[float, str]] = []  # (s, report) of every fault reported

    # ------------------------------------------------------------------- helpers
    @property
    def now(self) -> float:
        """Simulated time, s."""
        return self.now_us / US

    def _ns(self) -> int:
        return self.now_us * 1000

    def _send(self, msgs: list[Any]) -> None:
        self.link.send(msgs)

    def _print(self, line: str) -> None:
        self.log.append(line)
        self.out(line)

    def every(self, rate_hz: float, fn: Callable[[ClosedLoop], None]) -> None:
        """Call ``fn(loop)`` at ``rate_hz`` (from t = 0), before the flight controller's step of
        that instant: a script's operator (targets, arming, payload, disturbances, logging).
        The rate's period must divide into the schedule's microseconds."""
        self.scripts.append((period_us(rate_hz), fn))

    # ------------------------------------------------------------- core inputs
    def arm(self, on: bool) -> tuple[bool, str]:
        """``flight_controller/arm`` now."""
        return self.flight.arm(self.now, bool(on))

    def target_pose(self, position: np.ndarray, quat_xyzw: np.ndarray) -> str:
        """``target_pose`` now (stamped now): "" or the flight core's refusal."""
        now = self.now
        if self.tap is not None:
            self.tap.pose(_path("target_pose"), self._ns(), position, quat_xyzw)
        return self.flight.target(now, now, np.asarray(position, float),
                                  np.asarray(quat_xyzw, float))

    def target_form(self, q: np.ndarray) -> list[str]:
        """``target_form`` now: [] or the planner's reasons for refusing it."""
        if self.tap is not None:
            self.tap.joints(_path("target_form"), self._ns(), q)
        reasons = list(self.planner.target(self.now, q))
        if reasons:
            self._print(f"[{self.now:7.2f} s] transformation_planner: target refused: "
                        + "; ".join(reasons))
        return reasons

    def set_grippers(self, on: bool) -> tuple[bool, str]:
        """``grippers/set`` now, through the bridge and the boards."""
        reply = self.bridge.set_grippers(bool(on), self.now)
        self._send(reply.messages)
        return reply.ok, reply.reason or ("magnets on" if on else "magnets off")

    def command_grippers(self, values: tuple[int, ...]) -> None:
        """``grippers/command`` now, through the bridge and the boards."""
        if self.tap is not None:
            self.tap.uint8s(_path("grippers/command"), self._ns(),
                            np.asarray(values, dtype=np.uint8))
        reply = self.bridge.command_grippers(list(values), self.now)
        self._send(reply.messages)
        if not reply.ok:
            self._print(f"[{self.now:7.2f} s] grippers/command refused: {reply.reason}")

    # --------------------------------------------------------------------- parts
    def _plant(self) -> None:
        now = self.now
        world = self.world
        samples = world.take_mocap(now)
        if self.mocap_filter is not None:
            vel, w = world.plant.base_twist()
            self._truth.append((self.now_us, vel, w))
        for s in samples:
            if self.mocap_filter is not None:
                self._mocap_pose(s.t, s.position, s.quat)
                continue
            self._odom(s.t, s.position, s.quat, s.linear, s.angular,
                       quat_to_matrix(s.quat).dot(s.linear))
        truth = world.take_ground_truth(now)
        tap = self.tap
        if tap is not None:
            for s in truth:
                tap.odom(self._ns(), round(s.t * 1e9), s.position, s.quat, s.linear,
                         s.angular, _path("simulator/ground_truth"))
        if world.faults:
            for _t, line in world.take_fault_events():
                self._print(f"[{now:7.2f} s] simulator: {line}")
                if tap is not None:
                    tap.string(_path("simulator/faults"), self._ns(), line)
        board = self.board
        board.step(now=now)
        if len(board.failsafe_log) > self._failsafe_seen:
            for t, line in board.failsafe_log[self._failsafe_seen:]:
                self._print(f"[{t:7.2f} s] boards: {line}")
                if tap is not None:
                    tap.string(_path("simulator/faults"), self._ns(), f"boards: {line}")
            self._failsafe_seen = len(board.failsafe_log)

    def _odom(self, stamp: float, pos: np.ndarray, quat: np.ndarray, lin: np.ndarray,
              ang: np.ndarray, v_world: np.ndarray) -> None:
        """``odom`` now (stamped ``stamp`` s) to the flight core, the mission and the tap
        (none while ``odom`` is withheld: a lost sensor)."""
        if "odom" in self.withhold:
            return
        now = self.now
        self.counters["odom"] += 1
        self.flight.odom(now, pos, quat, lin, ang)
        self.obs.odom_time = now
        self.obs.position, self.obs.quat = pos.copy(), quat.copy()
        self.obs.velocity = v_world
        if self.tap is not None:
            self.tap.odom(self._ns(), round(stamp * 1e9), pos, quat, lin, ang)

    def _mocap_pose(self, stamp: float, pos: np.ndarray, quat: np.ndarray) -> None:
        """``mocap/pose`` now: through the bridge's filter to ``odom``."""
        assert self.mocap_filter is not None
        self.counters["mocap_poses"] += 1
        if self.tap is not None:
            self.tap.pose(_path("mocap/pose"), self._ns(), pos, quat, round(stamp * 1e9))
        est = self.mocap_filter.update(stamp, pos, quat)
        if est is None:
            return
        self._score(est)
        self._odom(est.stamp, est.position, est.quat, est.linear, est.angular,
                   est.velocity_world)

    def _score(self, est: MocapEstimate) -> None:
        """Add the estimate's twist error against the plant's at its stamp (while armed)."""
        if not self.armed:
            return
        t_us = round(est.stamp * US)
        truth = next((x for x in reversed(self._truth) if abs(x[0] - t_us) <= self.p_plant // 2),
                     None)
        if truth is None:
            return
        e = self._mocap_err
        dv = float(np.linalg.norm(est.velocity_world - truth[1]))
        dw = float(np.linalg.norm(est.angular - truth[2]))
        e["n"] += 1
        e["v2"] += dv * dv
        e["w2"] += dw * dw
        e["v_max"] = max(e["v_max"], dv)
        e["w_max"] = max(e["w_max"], dw)

    def mocap_errors(self) -> dict[str, float]:
        """With ``mocap_output: pose``, while armed: the filter's twist against the plant's at
        each sample's stamp: samples, velocity error rms / max (m/s, norm of the 3-D error),
        angular velocity error rms / max (rad/s); {} otherwise."""
        e = self._mocap_err
        if not e["n"]:
            return {}
        n = e["n"]
        return {"samples": float(n), "velocity_rms": math.sqrt(e["v2"] / n),
                "velocity_max": e["v_max"], "angular_rms": math.sqrt(e["w2"] / n),
                "angular_max": e["w_max"]}

    def _tap_payload(self) -> None:
        """``flight_controller/payload_estimate`` (while armed) and ``simulator/grasped`` (on
        change) to the tap."""
        assert self.tap is not None
        w = self.flight.payload_wrench()
        if w is not None:
            self.tap.wrench(_path("flight_controller/payload_estimate"), self._ns(), w)
        held = bool(self.world.object is not None and self.world.object.grasped)
        if held != self._grasped:
            self._grasped = held
            self.tap.boolean("/simulator/grasped", self._ns(), held)

    def _bridge_receive(self) -> None:
        now = self.now
        on_message = self.bridge.on_message
        send = self.link.send
        for m in self.link.bridge.receive(0.0):
            fb, replies = on_message(m, now)
            if replies:
                send(replies)
            if isinstance(fb, ImuOut):
                if self.imu and "imu" not in self.withhold:  # (3-tuples of floats)
                    self.flight.imu(now, fb.gyro, fb.accel)
            elif isinstance(fb, GripperOut):
                g = np.asarray(fb.states, dtype=np.uint8)
                self.grippers = g
                self.obs.grippers_time, self.obs.grippers = now, g
                if self.tap is not None and self._grip_gate.due(fb.states, now):
                    self.tap.uint8s(_path("grippers/state"), self._ns(), g)
            elif isinstance(fb, FeedbackOut):
                self._joint_states(fb)
            elif isinstance(fb, BatteryOut):
                if "battery" not in self.withhold:
                    self.flight.battery_voltage(now, fb.voltage, current=fb.current)
                if self.tap is not None:
                    self.tap.battery(self._ns(), fb)

    def _joint_states(self, fb: FeedbackOut) -> None:
        """A measurement the bridge publishes as ``joint_states``, to its consumers now."""
        if "joint_states" in self.withhold:
            return
        now = self.now
        q = np.asarray(fb.positions, float)
        qd = np.asarray(fb.velocities, float)
        self.counters["joint_states"] += 1
        self.q = q
        self.flight.joints(now, q, qd)
        self.planner.joint_states(now, q)
        self.obs.joints_time, self.obs.q = now, q
        if self.tap is not None:
            self.tap.joints(_path("joint_states"), self._ns(), q, qd)

    def _servo_cycle(self) -> None:
        """One cycle of a servo bus with its own I/O (the Dynamixel bus on its in-process
        port, on simulated time), its reading through the bridge core."""
        now = self.now
        if self.servo_port is not None:
            self.servo_port.set_time(now)
        reading = self.bridge.servos.cycle(now, self.bridge.armed)
        if reading is None:
            return
        fb = self.bridge.on_servo_reading(reading, now)
        if fb is not None:
            self._joint_states(fb)

    def _flight_step(self) -> None:
        now = self.now
        out = self.flight.step(now)
        self.last_flight = out
        for e in out.events:
            self._print(f"[{now:7.2f} s] flight_controller: {e}")
        self._faults(out.faults)
        for ev in self.bridge.take_events():
            self._print(f"[{now:7.2f} s] hardware_bridge: {ev.text}")
        if out.armed != self.armed:
            self.armed = out.armed
            self._send(self.bridge.set_armed(out.armed, now))
            self.obs.armed = out.armed
            if self.tap is not None:
                self.tap.boolean(_path("flight_controller/armed"), self._ns(), out.armed)
        self.counters["thrust_cycles"] += 1
        self._send(self.bridge.on_thrusts(out.thrusts, now))  # (read, not kept)
        if self.tap is not None:
            self.tap.thrusts(self._ns(), out.thrusts, out.wrench if out.armed else None)

    def _faults(self, reports: list[str]) -> None:
        for r in reports:
            self.faults.append((self.now, r))
            self.obs.faults.append(r)
            if self.tap is not None:
                self.tap.string(_path("faults"), self._ns(), r)

    def _planner_step(self) -> None:
        now = self.now
        st = self.planner.step(now)
        for e in st.events:
            if e.level >= WARN:
                self._print(f"[{now:7.2f} s] transformation_planner: {e.text}")
        if st.fault:
            self._faults([st.fault])
        if st.joint_targets is None:
            return
        q = np.asarray(st.joint_targets, float)
        self.counters["joint_targets"] += 1
        self.flight.joint_targets(now, q)
        self.bridge.on_joint_targets(joint_names(self.n), list(q), now)
        if self.tap is not None:
            self.tap.joints(_path("joint_targets"), self._ns(), q)

    def _mission_step(self) -> None:
        assert self.mission is not None and self.forms is not None
        now = self.now
        self.counters["mission_steps"] += 1
        cmd = self.mission.step(now, self.obs)
        t_ns = self._ns()
        for line in cmd.log:
            self._print(line)
        for ph in cmd.phases:
            self.phases.append((now, ph))
            if self.tap is not None:
                self.tap.string(_path("mission/phase"), t_ns, ph)
        if cmd.setpoint is not None:
            pos, yaw = cmd.setpoint
            self.target_pose(pos, M.yaw_quat(yaw))
        if cmd.target_form is not None:
            self.target_form(cmd.target_form)
        if cmd.object_outline is not None:
            outline, z = cmd.object_outline
            self.forms.object(now, outline, z)
            if self.tap is not None:
                self.tap.polygon(t_ns, outline, z)
        if cmd.gripper_command is not None:
            self.command_grippers(cmd.gripper_command)
        for r in cmd.requests:
            self.obs.answers.append(self._answer(r))

    def _answer(self, r: M.Request) -> M.Answer:
        assert self.forms is not None
        now = self.now
        if r.kind == M.ARM:
            ok, msg = self.arm(bool(r.value))
            return M.Answer(r.id, ok, msg)
        if r.kind == M.GRIPPERS:
            ok, msg = self.set_grippers(bool(r.value))
            return M.Answer(r.id, ok, msg)
        if r.kind == M.PAYLOAD_REQ:
            mass, offset = r.value
            try:
                self.flight.set_payload(float(mass), np.asarray(offset, float))
            except ValueError as exc:
                return M.Answer(r.id, False, str(exc))
            return M.Answer(r.id, True, f"payload {mass:g} kg")
        if r.kind == M.OPTIMIZE_REQ:
            ok, msg, q, pose = self.forms.optimize(now, self.q)
            if ok and q is not None and pose is not None:
                self.obs.form = (now, q)
                self.obs.grasp_pose = (now, pose[0], pose[1])
                if self.tap is not None:
                    self.tap.joints(_path("form_optimizer/form"), self._ns(), q)
                    self.tap.pose(_path("form_optimizer/grasp_pose"), self._ns(), pose[0],
                                  M.yaw_quat(pose[1]))
            return M.Answer(r.id, ok, msg)
        return M.Answer(r.id, False, f"unknown request {r.kind!r}")

    # ----------------------------------------------------------------------- run
    def _tick_us(self) -> int:
        periods = [self.p_plant, self.p_flight, self.p_bridge, self.p_planner, self.p_payload]
        if self.p_servos:
            periods.append(self.p_servos)
        periods += [p for p, _ in self.scripts]
        if self.p_mission:
            periods.append(self.p_mission)
        return math.gcd(*periods)

    def _schedule(self, t0: int, tick: int, start_us: int | None,
                  on_step: Callable[[ClosedLoop], None] | None) -> list[list[Any]]:
        """[next instant µs, period µs, part] of every part, in the order they run within an
        instant; each part runs at the multiples of its period from ``t0`` µs on that are on
        the grid of ``tick`` µs."""
        def script(fn: Callable[[ClosedLoop], None]) -> Callable[[], None]:
            return lambda: fn(self)

        parts: list[tuple[int, Callable[[], None]]] = [(self.p_plant, self._plant_part)]
        parts += [(p, script(fn)) for p, fn in self.scripts]
        parts += [(self.p_flight, self._flight_step), (self.p_bridge, self._bridge_tick)]
        if self.p_servos:
            parts.append((self.p_servos, self._servo_cycle))
        if self.tap is not None:
            parts.append((self.p_payload, self._tap_payload))
        parts.append((self.p_planner, self._planner_step))
        if self.p_mission:
            parts.append((self.p_mission,
                          lambda: self._mission_tick(self.now_us, start_us, on_step)))
        periods = [(p * tick // math.gcd(p, tick), fn) for p, fn in parts]  # = p on the grid
        return [[-(-t0 // p) * p, p, fn] for p, fn in periods]

    def advance(self, t_end: float, start_at: float | None = None,
                on_step: Callable[[ClosedLoop], None] | None = None) -> None:
        """Step every part on its schedule while simulated time <= ``t_end`` s (the instant
        ``t_end`` included). With a mission, ``start_at`` (s) calls ``mission/start`` at the
        first mission step from then; ``on_step`` is called after every mission step; the run
        stops 0.5 s after the mission ends (the last messages reach the tap).

        Only the instants at which a part is due are visited (the multiples of each period);
        simulated time ends on the first instant of the schedule's grid (the periods' greatest
        common divisor) past the end."""
        tick = self._tick_us()
        end_us = round(t_end * US)
        start_us = None if start_at is None else round(start_at * US)
        t0 = self.now_us
        n_scripts = len(self.scripts)
        sched = self._schedule(t0, tick, start_us, on_step)
        while True:
            t = min([s[0] for s in sched])
            stop = self._stop_at
            if t > end_us or (stop is not None and t >= stop):
                break
            self.now_us = t
            self.link.now = t / US  # the codecs' clock
            for s in sched:
                if s[0] == t:
                    s[2]()
                    s[0] = t + s[1]
            if len(self.scripts) != n_scripts:  # a script added one: from the next instant
                n_scripts = len(self.scripts)
                sched = self._schedule(t + 1, tick, start_us, on_step)
        # the grid's first instant past the end (or at the stop)
        stop = self._stop_at
        k_end = (end_us - t0) // tick + 1 if end_us >= t0 else 0
        k_stop = -(-(stop - t0) // tick) if stop is not None else k_end
        self.now_us = t0 + max(0, min(k_end, k_stop)) * tick
        if self.now_us > t0:
            self.link.now = (self.now_us - tick) / US  # the grid's last instant

    def _plant_part(self) -> None:
        self._plant()
        self._bridge_receive()

    def _bridge_tick(self) -> None:
        self._send(self.bridge.tick(self.now))

    def _mission_tick(self, t: int, start_us: int | None,
                      on_step: Callable[[ClosedLoop], None] | None) -> None:
        assert self.mission is not None
        if not self._started and start_us is not None and t >= start_us:
            ok, msg = self.mission.start(self.now, self.obs)
            self._print(f"[{self.now:7.2f} s] mission/start: {msg}")
            if not ok:
                raise ConfigError(f"closed loop: mission/start refused: {msg}")
            self._started = True
        self._mission_step()
        if on_step is not None:
            on_step(self)
        if self._started and not self.mission.running and self._stop_at is None:
            self._stop_at = t + US // 2

    def run(self, limit: float = 1200.0, settle: float = 1.0,
            clock: Callable[[], float] = time.perf_counter,
            cpu_clock: Callable[[], float] = time.process_time,
            on_step: Callable[[ClosedLoop], None] | None = None) -> RunResult:
        """The mission: started after ``settle`` s of simulated time, stepped until it ends (or
        ``limit`` s), then 0.5 s more. ``on_step`` is called after every mission step (a test's
        operator: ``run.mission.abort(run.now)``...). ``clock`` / ``cpu_clock`` only measure
        the wall and CPU time the run took. The tap is closed at the end."""
        if self.mission is None:
            raise ConfigError("closed loop: run() needs a mission (advance() runs without)")
        wall0, cpu0 = clock(), cpu_clock()
        try:
            self.advance(limit, start_at=settle, on_step=on_step)
        finally:
            if self.tap is not None:
                self.tap.close()
        return RunResult(self.mission.completed, self.mission.result or "timed out",
                         self.now, clock() - wall0, cpu_clock() - cpu0, self.phases, self.log,
                         dict(self.counters), self.mocap_errors())
