"""Emulator of HALO's servo and ESC boards, speaking both transports (no rclpy).

Firmware behaviour (:class:`BoardEmulator`), the same whatever physics sits behind it:

- ESC acceptance: a motor command is accepted only with exactly ``n`` finite values in [0, 1];
  anything else is rejected (counted) and the previous outputs are kept. ESCs start unarmed and
  arm after receiving the safe command continuously for ``esc_arm_time`` s; while unarmed a
  non-zero command is rejected and the motors stay at the safe command.
- Command watchdog: no accepted motor command for ``command_timeout`` s → trip counted and
  flagged; with a failsafe (``failsafe``, a model with a ``board_imu``) while the rotors carry
  the robot, the boards fly a controlled descent on their IMU and cut on touchdown, past a tilt
  or a time bound (:mod:`halo_ros.sim.board_failsafe`; a valid motor command ends it); else, and
  after that cut, motors to the safe command, ESCs disarmed (they re-arm as at start).
- Injected faults (``faults``, a :class:`~halo_ros.sim.faults.FaultSchedule` on the emulator's
  clock): a link loss drops every received frame and sends nothing; a feedback loss sends no
  JointState (everything else goes on).
- Joint targets (n finite values) are clamped to the joint range and handed to the model.
- Grippers (``n_grippers``, one per ``robot.gripper_links`` entry): a GripperCommand with
  exactly ``n_grippers`` values 0/1 whose ``command_id`` differs from the last one applied is
  handed to the model (a retransmission, same id, changes nothing); anything else is rejected
  (counted). There is no gripper watchdog: on link loss the magnets keep their state
  (dropping a carried object is the worse failure).
- IMU: a model with ``imu_samples(t)`` (the simulator's world; optional, like
  ``gripper_state``) has its samples sent as ImuSample frames as they fall due, each stamped
  with its own sample time (board µs), so the frame rate is the model's IMU rate (400 Hz by
  default) however often the emulator is stepped (a step sends every sample due by then).
  ``imu_enabled = False`` stops them.
- Feedback: JointState and GripperState at ``feedback_rate``, ActuatorOutputs + EscTelemetry +
  BoardStatus at ``telemetry_rate``, Heartbeat every ``heartbeat_period`` (also at once when a
  new peer first talks), replies to TimeSync requests. ``heartbeat_enabled = False`` stops the
  heartbeat (tests).

Physics is pluggable: anything implementing :class:`BoardModel` (the simulator's world does);
the default :class:`ServoEscModel` moves each servo toward its target at most at the servo speed
(first-order approach, gain ``servo_gain``), spins the rotors with a first-order lag and has
magnets without an object (on → state 1).

Time: every firmware method takes ``now`` (s on the emulator's clock); ``clock`` (injected,
default ``time.monotonic``) is read only by :meth:`BoardEmulator.start`'s loop and by ``step``
without an explicit ``now``. A lock-step run calls ``step(now=t)`` and never starts the thread.

The UDP end (``udpin``) answers only its pinned peer (see :mod:`halo_ros.hardware.transport`):
the first address that sends a bridge heartbeat, greeted at once with the board's heartbeat.

Use in-process (``BoardEmulator(...).start()`` in a thread, or ``step(now)`` from your own loop)
or as a process: ``python -m halo_ros.sim.emulator [--transport mavlink|serial] [--url URL]``.
Defaults match the bridge's: MAVLink 2 on ``udpin:127.0.0.1:14600`` (the bridge sends to it with
``udpout:127.0.0.1:14600``); ``--transport serial`` creates a pty linked at ``/tmp/halo_board``.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Protocol, Self, runtime_checkable

import numpy as np

from halo_ros.core.config import ConfigError, RobotParams, load_config
from halo_ros.core.signals import StopFlag
from halo_ros.hardware.backends import Backends
from halo_ros.hardware.backends.halo_board import BOARD_COMMAND_TIMEOUT
from halo_ros.hardware.bridge import (
    BOARD_ADDRESS,
    BOARD_SERIAL_PORT,
    BridgeCore,
    BridgeEvent,
    BridgeParams,
    FeedbackOut,
    GripperOut,
)
from halo_ros.hardware.protocols.messages import (
    FLAG_ESC_ARMED,
    FLAG_WATCHDOG_TRIPPED,
    ROLE_BOARD,
    ROLE_BRIDGE,
    ActuatorOutputs,
    BoardStatus,
    EscTelemetry,
    GripperCommand,
    GripperState,
    Heartbeat,
    ImuSample,
    JointState,
    JointTargets,
    Message,
    MotorCommand,
    TimeSync,
)
from halo_ros.hardware.protocols.registry import DEFAULT_PROTOCOL, PROTOCOLS, uses_serial_link
from halo_ros.hardware.transport import (
    LinkError,
    MemoryLink,
    PtyLink,
    Transport,
    TransportSettings,
    open_transport,
)
from halo_ros.sim.board_failsafe import (
    HOVER_FILTER,
    DescentFailsafe,
    FailsafeParams,
    FailsafeSetup,
    VerticalEstimator,
    airborne,
)
from halo_ros.sim.faults import NO_FAULTS, FaultSchedule
from halo_ros.sim.imu import BoardImu
from halo_ros.sim.plant import ring_step

DEFAULT_URL = f"udpin:{BOARD_ADDRESS}"
DEFAULT_PTY = BOARD_SERIAL_PORT


@dataclass(frozen=True)
class MotorTelemetry:
    """Per-rotor telemetry: speed rpm, ESC input voltage V, current A."""

    rpm: np.ndarray
    voltage: np.ndarray
    current: np.ndarray


@runtime_checkable
class BoardModel(Protocol):
    """The physics behind the boards. Times ``t`` in s on the emulator's clock (monotonic by
    default). Commands reaching the model were already accepted by the board firmware."""

    def apply_motor_commands(self, cmds: np.ndarray, t: float) -> None:
        """ESC outputs (normalised throttle 0 … 1, rotor order) applied from time ``t``."""

    def apply_joint_targets(self, q: np.ndarray, t: float) -> None:
        """Servo position targets (rad, clamped to the joint range) from time ``t``."""

    def joint_angles(self, t: float) -> np.ndarray:
        """Measured joint angles at ``t`` (rad)."""

    def motor_telemetry(self, t: float) -> MotorTelemetry:
        """ESC telemetry at ``t``."""

    def apply_gripper_command(self, on: np.ndarray, t: float) -> None:
        """Magnets on (True) / off (False), one bool per gripper, from time ``t``."""

    def gripper_state(self, t: float) -> np.ndarray:
        """Per gripper at ``t`` (uint8): 0 off, 1 on, 2 on and holding an object."""


@runtime_checkable
class BoardImuSource(Protocol):
    """A model that gives the boards their IMU estimate (their failsafe descent flies on
    it)."""

    def board_imu(self, t: float) -> BoardImu:
        """The board's IMU estimate at ``t``."""


class ServoEscModel:
    """Default physics: rate-limited first-order servos and first-order rotor speed.

    Servo: dq/dt = servo_gain·(target − q), scaled down uniformly so that no joint exceeds
    servo_speed (the ring is one mechanism, see :func:`halo_ros.sim.plant.ring_step`). Rotor:
    rpm → rpm_max·u with time
    constant ``motor_tau``; current = current_max·u^1.5; voltage = battery − R·Σcurrent.
    Grippers (``n_grippers``, default ``n``): no object, so a magnet on reads 1, off 0.
    """

    def __init__(self, n: int, joint_min: float, joint_max: float, servo_speed: float,
                 q0: np.ndarray | None = None, t0: float = 0.0, servo_gain: float = 20.0,
                 rpm_max: float = 9000.0, motor_tau: float = 0.05, battery_voltage: float = 25.2,
                 resistance: float = 0.01, current_max: float = 25.0,
                 n_grippers: int | None = None) -> None:
        self.n, self.lo, self.hi, self.speed, self.gain = n, joint_min, joint_max, servo_speed, \
            servo_gain
        self.q = np.full(n, 2 * math.pi / n) if q0 is None else np.array(q0, dtype=float)
        self.q = np.clip(self.q, joint_min, joint_max)
        self.target = self.q.copy()
        self.u = np.zeros(n)
        self.rpm = np.zeros(n)
        self.rpm_max, self.tau, self.vbat, self.r, self.imax = rpm_max, motor_tau, \
            battery_voltage, resistance, current_max
        self._t = t0
        self.magnets = np.zeros(n if n_grippers is None else n_grippers, dtype=bool)

    def _advance(self, t: float) -> None:
        dt = t - self._t
        if dt <= 0.0:
            return
        self._t = t
        h_max = 0.005
        steps = max(1, math.ceil(dt / h_max))
        h = dt / steps
        for _ in range(steps):
            self.q = self.q + ring_step(self.gain * (self.target - self.q) * h, self.speed * h)
        self.rpm += (self.rpm_max * self.u - self.rpm) * (1.0 - math.exp(-dt / self.tau))

    def apply_motor_commands(self, cmds: np.ndarray, t: float) -> None:
        self._advance(t)
        self.u = np.clip(np.asarray(cmds, dtype=float), 0.0, 1.0)

    def apply_joint_targets(self, q: np.ndarray, t: float) -> None:
        self._advance(t)
        self.target = np.clip(np.asarray(q, dtype=float), self.lo, self.hi)

    def joint_angles(self, t: float) -> np.ndarray:
        self._advance(t)
        return self.q.copy()

    def motor_telemetry(self, t: float) -> MotorTelemetry:
        self._advance(t)
        current = self.imax * self.u ** 1.5
        voltage = np.full(self.n, self.vbat - self.r * float(current.sum()))
        return MotorTelemetry(self.rpm.copy(), voltage, current)

    def apply_gripper_command(self, on: np.ndarray, t: float) -> None:
        self._advance(t)
        self.magnets = np.asarray(on, dtype=bool).copy()

    def gripper_state(self, t: float) -> np.ndarray:
        self._advance(t)
        return self.magnets.astype(np.uint8)


@dataclass(frozen=True)
class EmulatorParams:
    """Board firmware settings. Times in s, rates in Hz."""

    n: int = 8
    joint_min: float = -math.pi / 2
    joint_max: float = math.pi / 2
    servo_speed: float = 1.0
    safe_command: float = 0.0
    command_timeout: float = BOARD_COMMAND_TIMEOUT
    esc_arm_time: float = 0.1
    heartbeat_period: float = 1.0
    feedback_rate: float = 100.0
    telemetry_rate: float = 10.0
    n_grippers: int = 8

    @classmethod
    def from_robot(cls, robot: RobotParams, **changes: float) -> EmulatorParams:
        return replace(cls(n=robot.n_links, joint_min=robot.joint_min,
                           joint_max=robot.joint_max, servo_speed=robot.servo_speed,
                           n_grippers=len(robot.gripper_links)), **changes)


def board_settings(protocol: str = DEFAULT_PROTOCOL, url: str = DEFAULT_URL, n: int = 8,
                   signing_key: str = "", system_id: int = 1, component_id: int = 140,
                   bridge_system: int | None = 1, bridge_component: int | None = 191
                   ) -> TransportSettings:
    """Transport settings of the board end (MAVLink ids: board 1/140 = MAV_COMP_ID_SERVO1, bridge
    1/191 = MAV_COMP_ID_ONBOARD_COMPUTER)."""
    return TransportSettings(protocol=protocol, url=url, role=ROLE_BOARD, n=n,
                             system_id=system_id, component_id=component_id,
                             peer_system=bridge_system, peer_component=bridge_component,
                             signing_key=signing_key)


@dataclass(frozen=True)
class ReceivedCommand:
    """A motor command as the board received it (``t``: emulator clock s)."""

    t: float
    commands: tuple[float, ...]
    accepted: bool


class BoardEmulator:
    """Board firmware on a transport (see the module docstring)."""

    def __init__(self, transport: Transport, params: EmulatorParams | None = None,
                 model: BoardModel | None = None, clock: Callable[[], float] = time.monotonic,
                 record: int = 100000, now: float | None = None,
                 faults: FaultSchedule | None = None,
                 failsafe: FailsafeSetup | None = None) -> None:
        """``now``: the start time (default: one ``clock`` reading); ``faults``: injected link /
        feedback faults on the emulator's clock; ``failsafe``: the descent on link loss (None:
        the watchdog cuts the motors)."""
        self.transport = transport
        self.p = params or EmulatorParams()
        self.clock = clock
        now = clock() if now is None else float(now)
        self.model: BoardModel = model or ServoEscModel(self.p.n, self.p.joint_min,
                                                        self.p.joint_max, self.p.servo_speed,
                                                        t0=now, n_grippers=self.p.n_grippers)
        self.t0 = now
        self.heartbeat_enabled = True
        self.feedback_enabled = True
        self.imu_enabled = True
        self.imu_sent = 0
        self._imu_samples = getattr(self.model, "imu_samples", None)
        self._imu_next = getattr(self.model, "next_imu_delivery", None)
        self._imu_due = -math.inf  # the model's next IMU delivery (-inf: ask at every tick)
        self.lock = threading.RLock()
        self.outputs = np.full(self.p.n, self.p.safe_command)
        self.esc_armed = False
        self.watchdog_tripped = False
        self.accepted = 0
        self.rejected = 0
        self.watchdog_trips = 0
        self.joint_targets_received = 0
        self.joint_targets_rejected = 0
        self.last_joint_targets: tuple[float, ...] | None = None
        self.bridge_heartbeats = 0
        self.last_bridge_heartbeat: float | None = None
        self.bridge_flags = 0
        self.heartbeats_sent = 0
        self.last_heartbeat_sent: float | None = None
        self.commands: deque[ReceivedCommand] = deque(maxlen=record)
        self.feedback_log: deque[tuple[float, tuple[float, ...]]] = deque(maxlen=record)
        self._safe_since: float | None = None
        self._last_cmd: float | None = None
        self._next_hb = now
        self._next_fb = now
        self._next_tm = now
        self._prev_q: tuple[float, np.ndarray] | None = None
        self._peer_seen = False
        self.gripper_command_id = 0          # last gripper command applied
        self.gripper_commands_received = 0
        self.gripper_commands_rejected = 0
        self.gripper_commands_applied = 0
        self._grippers_fallback = np.zeros(self.p.n_grippers, dtype=bool)
        # faults and the failsafe descent
        self.faults = faults or NO_FAULTS
        self.failsafe = failsafe
        self.frames_lost = 0                 # received during a link loss (dropped)
        self._hover: list[float] | None = None  # filtered thrust of the accepted commands, N
        self._hover_t: float | None = None
        self.descent: DescentFailsafe | None = None
        self.vertical = VerticalEstimator()  # the board's vertical velocity (failsafe)
        self._next_imu = now
        self.failsafe_descents = 0
        self.failsafe_log: list[tuple[float, str]] = []  # (board time s, what happened)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.model.apply_motor_commands(self.outputs.copy(), now)

    # ------------------------------------------------------------------ running
    def start(self) -> BoardEmulator:
        """Run in a background thread until :meth:`stop`."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="board-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self, close: bool = True) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if close:
            self.transport.close()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _loop(self) -> None:
        while not self._stop.is_set():
            now = self.clock()
            due = min(self._next_fb, self._next_tm, self._next_hb)
            if self._imu_next is not None and self.imu_enabled:
                due = min(due, self._imu_next())
            wait = max(0.0, due - now)
            self.step(timeout=min(wait, 0.05))

    def step(self, now: float | None = None, timeout: float = 0.0) -> None:
        """Receive (waiting up to ``timeout`` s), handle every message, then run :meth:`tick`."""
        msgs = self.transport.receive(timeout)
        t = self.clock() if now is None else now
        with self.lock:
            if msgs and self.faults and self.faults.link_lost(t):
                self.frames_lost += len(msgs)
                msgs = []
            for m in msgs:
                self.handle(m, t)
            self.tick(t)

    def uptime_us(self, now: float) -> int:
        """Board time (µs since start) at ``now``."""
        return int((now - self.t0) * 1e6)

    def gripper_state(self, now: float) -> np.ndarray:
        """The gripper states the board reports (uint8 0/1/2) at ``now``. A model without
        gripper sensing (no ``gripper_state``) reads back the magnet switches (on → 1)."""
        fn = getattr(self.model, "gripper_state", None)
        if fn is None:
            return self._grippers_fallback.astype(np.uint8)
        return np.asarray(fn(now), dtype=np.uint8)

    # ------------------------------------------------------------------ firmware
    def handle(self, msg: Message, now: float) -> None:
        """Process one message from the bridge."""
        if not self._peer_seen:
            self._peer_seen = True
            self._next_hb = now  # greet a new peer at once
        if isinstance(msg, MotorCommand):
            self._motor_command(msg.commands, now)
        elif isinstance(msg, JointTargets):
            q = np.asarray(msg.positions, dtype=float)
            self.joint_targets_received += 1
            if q.shape != (self.p.n,) or not np.isfinite(q).all():
                self.joint_targets_rejected += 1
                return
            q = np.clip(q, self.p.joint_min, self.p.joint_max)
            self.last_joint_targets = tuple(float(v) for v in q)
            self.model.apply_joint_targets(q, now)
        elif isinstance(msg, GripperCommand):
            self._gripper_command(msg, now)
        elif isinstance(msg, Heartbeat):
            if msg.role == ROLE_BRIDGE:
                self.bridge_heartbeats += 1
                self.last_bridge_heartbeat = now
                self.bridge_flags = msg.flags
        elif isinstance(msg, TimeSync) and msg.is_request:
            self.transport.send(TimeSync(remote_ns=max(1, int(now * 1e9)),
                                         origin_ns=msg.origin_ns))

    def _gripper_command(self, msg: GripperCommand, now: float) -> None:
        self.gripper_commands_received += 1
        on = np.asarray(msg.on, dtype=int)
        if on.shape != (self.p.n_grippers,) or not np.all((on == 0) | (on == 1)):
            self.gripper_commands_rejected += 1
            return
        if msg.command_id == self.gripper_command_id:
            return  # a retransmission of the command already applied
        self.gripper_command_id = msg.command_id
        self.gripper_commands_applied += 1
        fn = getattr(self.model, "apply_gripper_command", None)
        if fn is None:
            self._grippers_fallback = on.astype(bool)
        else:
            fn(on.astype(bool), now)

    def _motor_command(self, cmds: tuple[float, ...], now: float) -> None:
        u = np.asarray(cmds, dtype=float)
        vals = u.tolist()  # the checks on Python floats (cheaper for a few rotors)
        valid = u.shape == (self.p.n,) and all(map(math.isfinite, vals)) and \
            min(vals) >= 0.0 and max(vals) <= 1.0
        if not valid:
            self.rejected += 1
            self.commands.append(ReceivedCommand(now, tuple(cmds), False))
            return
        self._last_cmd = now
        self.watchdog_tripped = False
        sc = self.p.safe_command
        safe = vals.count(sc) == len(vals)
        if not self.esc_armed:
            if safe:
                if self._safe_since is None:
                    self._safe_since = now
                if now - self._safe_since >= self.p.esc_arm_time:
                    self.esc_armed = True
            else:
                self._safe_since = None
        accepted = self.esc_armed or safe
        if accepted:
            self.accepted += 1
            self.outputs = u.copy()
            if self.descent is not None:
                self._end_descent(now, "a motor command: the flight controller has it again")
            if self.failsafe is not None:
                self._filter_hover(vals, now)
        else:
            self.rejected += 1
            self.outputs = np.full(self.p.n, self.p.safe_command)
        self.commands.append(ReceivedCommand(now, tuple(vals), accepted))
        self.model.apply_motor_commands(self.outputs.copy(), now)

    @property
    def last_command_time(self) -> float | None:
        """Board time (s) of the newest valid motor command, None before the first."""
        return self._last_cmd

    @property
    def flags(self) -> int:
        return (FLAG_ESC_ARMED if self.esc_armed else 0) | \
            (FLAG_WATCHDOG_TRIPPED if self.watchdog_tripped else 0)

    # ------------------------------------------------------------ failsafe descent
    def _filter_hover(self, u: list[float], now: float) -> None:
        """The hover estimate: first-order filter of the accepted commands' thrust (``u``: the
        valid command's values)."""
        assert self.failsafe is not None
        c0, c1, c2 = self.failsafe.curve.coeffs  # its thrust(u) of a valid u, on Python floats
        thrust = [c0 + x * (c1 + c2 * x) for x in
                  (max(0.0, v) for v in u)]  # (the clip: -0.0 gives 0.0)
        if self._hover is None or self._hover_t is None:
            self._hover = thrust
        else:
            a = 1.0 - math.exp(-max(0.0, now - self._hover_t) / HOVER_FILTER)
            self._hover = [h + a * (t - h) for h, t in zip(self._hover, thrust, strict=True)]
        self._hover_t = now

    @property
    def hover(self) -> np.ndarray | None:
        """The hover estimate (n,) N: the filtered thrust of the accepted commands (None
        before the first)."""
        return None if self._hover is None else np.array(self._hover)

    def _start_descent(self, now: float) -> bool:
        """Take over with the failsafe descent at the watchdog trip; False: cut instead."""
        fs = self.failsafe
        imu = getattr(self.model, "board_imu", None)
        hover = self.hover
        if fs is None or not fs.params.enabled or imu is None or hover is None or \
                not self.esc_armed or not airborne(hover, fs.robot):
            return False
        q = np.asarray(self.model.joint_angles(now), dtype=float)
        reading = imu(now)
        v0 = self.vertical.update(now, reading.vz)
        self.vertical.hold()
        self.descent = DescentFailsafe(fs.params, fs.robot, fs.curve, now, hover, q,
                                       reading, v0)
        self.failsafe_descents += 1
        self._failsafe_note(now, f"failsafe descent from hover thrust "
                                 f"{float(np.sum(hover)):.1f} N")
        return True

    def _failsafe_note(self, now: float, text: str) -> None:
        self.failsafe_log.append((now, text))

    def _end_descent(self, now: float, why: str) -> None:
        assert self.descent is not None
        self.vertical.hold(False)
        self._failsafe_note(now, f"failsafe descent ended: {why} (max tilt "
                                 f"{math.degrees(self.descent.max_tilt_seen):.1f} deg)")
        self.descent = None

    def _cut(self, now: float) -> None:
        """Motors to the safe command, ESCs disarmed (they re-arm as at start)."""
        self.esc_armed = False
        self._safe_since = None
        self.outputs = np.full(self.p.n, self.p.safe_command)
        self.model.apply_motor_commands(self.outputs.copy(), now)

    def _fly_descent(self, now: float) -> None:
        assert self.descent is not None
        cmds = self.descent.commands(now, self.model.board_imu(now))  # type: ignore[attr-defined]
        if cmds is None:
            self._end_descent(now, f"cut: {self.descent.reason}")
            self._cut(now)
            return
        self.outputs = cmds
        self.model.apply_motor_commands(cmds.copy(), now)

    def tick(self, now: float) -> None:
        """Watchdog (and the failsafe descent) and scheduled transmissions."""
        if self._last_cmd is not None and not self.watchdog_tripped and \
                now - self._last_cmd > self.p.command_timeout:
            self.watchdog_tripped = True
            self.watchdog_trips += 1
            if not self._start_descent(now):
                self._cut(now)
        if self.descent is not None:
            self._fly_descent(now)
        elif self.failsafe is not None and now >= self._next_imu:
            imu = getattr(self.model, "board_imu", None)
            if imu is not None:  # the board's vertical velocity, kept up at the feedback rate
                self.vertical.update(now, imu(now).vz)
            self._next_imu = max(self._next_imu + 1.0 / self.p.feedback_rate, now)
        faults = self.faults
        if faults and faults.link_lost(now):  # the schedule goes on; nothing leaves the board
            for attr, period in (("_next_hb", self.p.heartbeat_period),
                                 ("_next_fb", 1.0 / self.p.feedback_rate),
                                 ("_next_tm", 1.0 / self.p.telemetry_rate)):
                if now >= getattr(self, attr):
                    setattr(self, attr, max(getattr(self, attr) + period, now))
            return
        imu = (self._imu_samples is not None and self.imu_enabled
               and not self._imu_due > now + 1e-9)
        if not (imu or now >= self._next_hb or now >= self._next_fb or now >= self._next_tm):
            return  # nothing due
        t_us = int((now - self.t0) * 1e6)
        if now >= self._next_hb:
            self._next_hb = max(self._next_hb + self.p.heartbeat_period, now)
            if self.heartbeat_enabled:
                self.transport.send(Heartbeat(ROLE_BOARD, self.flags))
                self.heartbeats_sent += 1
                self.last_heartbeat_sent = now
        if now >= self._next_fb:
            self._next_fb = max(self._next_fb + 1.0 / self.p.feedback_rate, now)
            if self.feedback_enabled:
                if not (faults and faults.feedback_lost(now)):
                    q = np.asarray(self.model.joint_angles(now), dtype=float)
                    prev = self._prev_q
                    qd = (q - prev[1]) / (now - prev[0]) if prev is not None and \
                        now > prev[0] else np.zeros(q.shape)
                    self._prev_q = (now, q)
                    pos = tuple(q.tolist())  # Python floats (as float(v) of each)
                    self.feedback_log.append((now, pos))  # (send time, angles)
                    self.transport.send(JointState(t_us, pos, tuple(qd.tolist())))
                grip = self.gripper_state(now)
                self.transport.send(GripperState(t_us, self.gripper_command_id,
                                                 tuple(grip.tolist())))
        if imu:
            for r in self._imu_samples(now):  # type: ignore[misc]
                if r.t < self.t0:
                    continue  # sampled before the board started
                self.transport.send(ImuSample(round((r.t - self.t0) * 1e6), r.gyro, r.accel))
                self.imu_sent += 1
            if self._imu_next is not None:  # none is delivered before then
                self._imu_due = self._imu_next()
        if now >= self._next_tm:
            self._next_tm = max(self._next_tm + 1.0 / self.p.telemetry_rate, now)
            tm = self.model.motor_telemetry(now)
            self.transport.send(ActuatorOutputs(t_us, tuple(float(v) for v in self.outputs)))
            self.transport.send(EscTelemetry(t_us, tuple(float(v) for v in tm.rpm),
                                             tuple(float(v) for v in tm.voltage),
                                             tuple(float(v) for v in tm.current)))
            st = self.transport.stats
            self.transport.send(BoardStatus(t_us, self.flags, self.accepted, self.rejected,
                                            st.dropped, self.watchdog_trips))

    def last_command(self) -> ReceivedCommand | None:
        with self.lock:
            return self.commands[-1] if self.commands else None


class LockstepLink:
    """A :class:`~halo_ros.hardware.bridge.BridgeCore` and a :class:`BoardEmulator` joined by
    real wire bytes over a :class:`~halo_ros.hardware.transport.MemoryLink`, stepped with
    explicit times: no threads, no clock (a lock-step run, or a test on a fake clock).

    ``step(now)`` runs the bridge tick, sends its messages, steps the board, then feeds every
    board message to the core and returns what the node would publish (FeedbackOut /
    GripperOut). Inputs go through the core with the same ``now`` and :meth:`send` (e.g.
    ``link.send(link.core.set_grippers(True, now).messages)``). The codecs' clocks are the
    lock-step time (the MAVLink signing wall clock is ``wall0`` + that time).
    """

    def __init__(self, protocol: str = DEFAULT_PROTOCOL, robot: RobotParams | None = None,
                 bridge_params: BridgeParams | None = None,
                 params: EmulatorParams | None = None, model: BoardModel | None = None,
                 now: float = 0.0, signing_key: str = "", wall0: float = 1.8e9,
                 faults: FaultSchedule | None = None,
                 failsafe: FailsafeSetup | None = None,
                 backends: Backends | None = None) -> None:
        """``backends``: the bridge core's backends (default: those its parameters name)."""
        robot = robot or RobotParams()
        self.now = float(now)
        clock = self._clock
        wall = self._wall = lambda: wall0 + self.now
        bp = replace(bridge_params or BridgeParams(), transport=protocol,
                     signing_key=signing_key)
        self.core = BridgeCore(bp, self.now, robot=robot, backends=backends)
        a, b = MemoryLink.pair()
        self.bridge = open_transport(bp.transport_settings(robot.n_links), link=b, clock=clock,
                                     wall_clock=wall)
        board = open_transport(board_settings(protocol, "memory", n=robot.n_links,
                                              signing_key=signing_key),
                               link=a, clock=clock, wall_clock=wall)
        self.emulator = BoardEmulator(board, params or EmulatorParams.from_robot(robot),
                                      model=model, clock=clock, now=self.now, faults=faults,
                                      failsafe=failsafe)
        self.events: list[BridgeEvent] = []

    def _clock(self) -> float:
        return self.now

    def send(self, msgs: list[Message]) -> None:
        """Bridge → board messages (from a core input called with the current time)."""
        for m in msgs:
            self.bridge.send(m)

    def step(self, now: float) -> list[FeedbackOut | GripperOut]:
        """Advance to ``now`` (s): bridge tick, board step, board messages into the core."""
        self.now = float(now)
        self.send(self.core.tick(self.now))
        self.emulator.step(now=self.now)
        outs: list[FeedbackOut | GripperOut] = []
        for m in self.bridge.receive(0.0):
            out, replies = self.core.on_message(m, self.now)
            self.send(replies)
            if out is not None:
                outs.append(out)
        self.events.extend(self.core.take_events())
        return outs


def make_emulator(protocol: str = DEFAULT_PROTOCOL, url: str | None = None, pty: str | None = None,
                  robot: RobotParams | None = None, params: EmulatorParams | None = None,
                  model: BoardModel | None = None, signing_key: str = "",
                  clock: Callable[[], float] = time.monotonic,
                  **settings: int) -> BoardEmulator:
    """An emulator with its transport, on ``clock`` (s). MAVLink: ``url`` (default
    udpin:127.0.0.1:14600). Serial: ``url`` (a device / fd: link) or else a new pty linked at
    ``pty`` (default /tmp/halo_board; the link path is ``emulator.transport.link.slave_path``)."""
    robot = robot or RobotParams()
    params = params or EmulatorParams.from_robot(robot)
    link = None
    if url is None and uses_serial_link(protocol):
        link = PtyLink(symlink=pty if pty is not None else DEFAULT_PTY)
    s = board_settings(protocol, url or DEFAULT_URL, n=params.n, signing_key=signing_key,
                       **settings)
    return BoardEmulator(open_transport(s, link=link), params, model=model, clock=clock)


def simulator_board_params(p: Any, robot: RobotParams) -> EmulatorParams:
    """The simulated boards' firmware settings from ``p``, a
    :class:`~halo_ros.sim.world.SimulatorParams` (rates, watchdog, arming)."""
    return EmulatorParams.from_robot(robot, feedback_rate=p.feedback_rate,
                                     telemetry_rate=p.telemetry_rate,
                                     command_timeout=p.command_timeout,
                                     esc_arm_time=p.esc_arm_time)


def simulator_failsafe(p: Any, robot: RobotParams, curve: Any) -> FailsafeSetup | None:
    """The simulated boards' failsafe from ``p``'s ``failsafe_*`` (None when
    ``failsafe_descent_speed`` is 0), with the robot and the ESC thrust ``curve``."""
    params = FailsafeParams(descent_speed=p.failsafe_descent_speed,
                            ramp_time=p.failsafe_ramp_time, max_tilt=p.failsafe_max_tilt,
                            max_time=p.failsafe_max_time)
    return FailsafeSetup(params, robot, curve) if params.enabled else None


def simulator_boards(p: Any, robot: RobotParams, model: BoardModel,
                     clock: Callable[[], float], faults: FaultSchedule | None = None,
                     curve: Any = None) -> BoardEmulator:
    """The simulator's boards: ``p`` a :class:`~halo_ros.sim.world.SimulatorParams` (its
    ``transport``, ``mavlink_url`` / ``serial_port`` (a new pty), ``signing_key``, board
    rates and failsafe), on ``clock`` (s), with the injected ``faults`` and the ESC thrust
    ``curve`` (the failsafe's; None = no failsafe). ConfigError when the link cannot be
    opened."""
    params = simulator_board_params(p, robot)
    url = None if uses_serial_link(p.transport) else p.mavlink_url
    try:
        emu = make_emulator(p.transport, url, p.serial_port, robot, params, model,
                            p.signing_key, clock)
    except (LinkError, OSError) as exc:
        raise ConfigError(f"simulator: cannot open the board link: {exc}") from exc
    emu.faults = faults or NO_FAULTS
    emu.failsafe = simulator_failsafe(p, robot, curve) if curve is not None else None
    return emu


def main(argv: list[str] | None = None) -> int:
    """``python -m halo_ros.sim.emulator``: run a board emulator until SIGINT/SIGTERM."""
    ap = argparse.ArgumentParser(description="HALO servo/ESC board emulator")
    ap.add_argument("--transport", choices=PROTOCOLS, default=DEFAULT_PROTOCOL)
    ap.add_argument("--url", default=None, help=f"link URL (MAVLink default {DEFAULT_URL}; "
                    "serial default: a new pty)")
    ap.add_argument("--pty", default=DEFAULT_PTY, help="serial: symlink to the new pty's slave")
    ap.add_argument("--config", default=None, help="halo.yaml (default: the installed one)")
    ap.add_argument("--signing-key", default="", help="MAVLink 2 signing key or passphrase")
    ap.add_argument("--feedback-rate", type=float, default=EmulatorParams.feedback_rate)
    ap.add_argument("--telemetry-rate", type=float, default=EmulatorParams.telemetry_rate)
    ap.add_argument("--command-timeout", type=float, default=EmulatorParams.command_timeout)
    ap.add_argument("--no-heartbeat", action="store_true", help="never send heartbeats")
    args = ap.parse_args(argv)
    try:
        robot = load_config(args.config).robot
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    params = EmulatorParams.from_robot(robot, feedback_rate=args.feedback_rate,
                                       telemetry_rate=args.telemetry_rate,
                                       command_timeout=args.command_timeout)
    try:
        emu = make_emulator(args.transport, args.url, args.pty, robot, params,
                            signing_key=args.signing_key)
    except OSError as exc:
        print(f"halo board emulator: cannot open the link: {exc}", file=sys.stderr)
        return 1
    emu.heartbeat_enabled = not args.no_heartbeat
    stop = StopFlag()
    stop.install()
    emu.start()
    print(f"halo board emulator: {emu.transport.describe()}", flush=True)
    try:
        while not stop.wait(0.2):
            pass
    finally:
        emu.stop()
        print(f"halo board emulator: accepted {emu.accepted} rejected {emu.rejected} "
              f"watchdog trips {emu.watchdog_trips}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
