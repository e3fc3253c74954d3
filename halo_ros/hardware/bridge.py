"""The hardware bridge's behaviour, without ROS: thrust curve, clamps, rate limit, watchdogs.

:class:`BridgeCore` is a pure state machine driven with explicit times (``now``: monotonic s):
``on_thrusts`` / ``on_joint_targets`` / ``set_armed`` / ``on_message`` / ``tick`` return the
messages to send to the board. :class:`BridgeRunner` wires a core to a
:class:`~halo_ros.hardware.transport.Transport`
with a reader thread and a tick thread; the ROS node only
converts messages and publishes.

Rules (DESIGN.md §2, issue 6):

- Motor command u ∈ [0, 1] per rotor from the thrust T (N) through the calibrated curve
  T(u) = c0 + c1·u + c2·u², T clamped to [thrust_min, thrust_max] first (0 … 16.5 N).
- The safe command (``safe_command``, default 0 = stopped) is sent while disarmed, when no valid
  ``rotor_thrusts`` arrived for ``thrust_timeout`` s (sent on the first tick after the timeout,
  so within timeout + one tick), after a non-finite thrust (counted), and while the board reports
  its ESCs unarmed (they arm after a short run of safe commands, see the emulator).
- Joint targets are clamped to [joint_min, joint_max] and the target sent to the servos follows
  them at most ``joint_speed_fraction`` (0.9) x ``servo_speed`` rad/s (max-norm over the joints;
  the headroom keeps the servos' position loops out of saturation, where each would lag on its
  own and open the ring), starting from the measured angles (:class:`JointPath`). It walks
  through every received target in order, on straight segments (all joints arriving together),
  so it stays on the planner's path of closed forms even when messages arrive late or in a
  burst; jumping to the newest target, or clipping each joint on its own, cuts a chord through
  open forms (a 0.5 s stall of the stream gave a 113 mm ring gap, see test_bridge.py).
  Interpolation (first-order hold): the last received target is approached at
  |target - setpoint|∞ / T, T the running mean interval of the messages (the servo speed for
  the first message of a stream and while older targets are still queued). So the servos move
  continuously instead of dashing to each 20 Hz step at full speed and waiting (which jerks
  the base link at 20 Hz, breaks the ring closure between steps and makes the flight
  controller's thrusts chatter).
- Link up ⇔ a board heartbeat arrived within ``heartbeat_timeout`` s. While the link is down no
  motor or joint commands are sent (the board's own watchdog stops the motors) and board joint
  states are not passed on: ``joint_states`` goes stale instead of repeating old angles.
"""

from __future__ import annotations

import math
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from halo_ros.core.config import Config, ConfigError, RobotParams
from halo_ros.hardware.protocols.base import CodecStats
from halo_ros.hardware.protocols.messages import (
    FLAG_BRIDGE_ARMED,
    FLAG_ESC_ARMED,
    FLAG_WATCHDOG_TRIPPED,
    ROLE_BOARD,
    ROLE_BRIDGE,
    ActuatorOutputs,
    BoardStatus,
    EscTelemetry,
    Heartbeat,
    JointState,
    JointTargets,
    Message,
    MotorCommand,
    TimeSync,
)

#: s: joint_targets further apart than this start a new stream (no interpolation period yet).
TARGET_PERIOD_MAX = 0.25

# Diagnostic levels (same values as diagnostic_msgs/DiagnosticStatus).
OK, WARN, ERROR, STALE = 0, 1, 2, 3


@dataclass(frozen=True)
class ThrustCurve:
    """Calibrated rotor thrust vs ESC command: T(u) = c0 + c1·u + c2·u² in N, u ∈ [0, 1].

    Must increase on [0, 1] (c1 ≥ 0 and c1 + 2·c2 > 0). Default (assumed): T(1) = 16.5 N.
    """

    coeffs: tuple[float, float, float] = (0.0, 1.5, 15.0)
    thrust_min: float = 0.0
    thrust_max: float = 16.5

    def __post_init__(self) -> None:
        if len(self.coeffs) != 3 or not all(math.isfinite(c) for c in self.coeffs):
            raise ConfigError(f"hardware_bridge.thrust_curve: need 3 finite numbers [c0, c1, c2],"
                              f" got {list(self.coeffs)}")
        _, c1, c2 = self.coeffs
        if c1 < 0.0 or c1 + 2.0 * c2 <= 0.0:
            raise ConfigError(f"hardware_bridge.thrust_curve: T(u) must increase on [0, 1] "
                              f"(c1 >= 0, c1 + 2 c2 > 0), got {list(self.coeffs)}")

    @classmethod
    def from_config(cls, config: Config) -> ThrustCurve:
        """The curve in ``hardware_bridge.thrust_curve`` with the robot's thrust range (the
        simulator uses this to turn commands back into thrust)."""
        coeffs = config.node_params("hardware_bridge").get("thrust_curve", cls.coeffs)
        return cls(tuple(float(c) for c in coeffs), config.robot.thrust_min,
                   config.robot.thrust_max)

    def thrust(self, u: np.ndarray | float) -> np.ndarray:
        """Thrust in N of commands ``u`` (clipped to [0, 1])."""
        c0, c1, c2 = self.coeffs
        u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
        return c0 + u * (c1 + c2 * u)

    def command(self, thrust: np.ndarray | Sequence[float]) -> np.ndarray:
        """ESC commands in [0, 1] for thrusts in N (clamped to the thrust range first)."""
        c0, c1, c2 = self.coeffs
        t = np.clip(np.asarray(thrust, dtype=float), self.thrust_min, self.thrust_max)
        dt = np.maximum(t - c0, 0.0)
        den = c1 + np.sqrt(np.maximum(c1 * c1 + 4.0 * c2 * dt, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.where(den > 0.0, 2.0 * dt / np.where(den > 0.0, den, 1.0), 0.0)
        return np.clip(u, 0.0, 1.0)


@dataclass(frozen=True)
class BridgeParams:
    """Bridge behaviour parameters (``hardware_bridge`` section of halo.yaml). Times in s."""

    n: int = 8
    joint_min: float = -math.pi / 2
    joint_max: float = math.pi / 2
    servo_speed: float = 1.0                  # rad/s
    curve: ThrustCurve = field(default_factory=ThrustCurve)
    safe_command: float = 0.0
    thrust_timeout: float = 0.1
    heartbeat_timeout: float = 3.0
    heartbeat_period: float = 1.0
    timesync_period: float = 0.5
    command_rate: float = 100.0               # Hz: watchdog, rate limiter and keepalive tick
    keepalive_period: float = 0.05            # resend the current motor command at least this often
    joint_command_rate: float = 50.0          # Hz
    joint_speed_fraction: float = 0.9         # setpoint speed limit, fraction of servo_speed
    joint_state_stale_after: float = 0.5
    joint_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.joint_names:
            object.__setattr__(self, "joint_names",
                               tuple(f"joint{i + 1}" for i in range(self.n)))
        for name in ("thrust_timeout", "heartbeat_timeout", "heartbeat_period", "timesync_period",
                     "command_rate", "keepalive_period", "joint_command_rate",
                     "joint_state_stale_after", "servo_speed"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"hardware_bridge.{name}: must be > 0, got {v!r}")
        if not 0.0 <= self.safe_command <= 1.0:
            raise ConfigError(f"hardware_bridge.safe_command: must be in [0, 1], "
                              f"got {self.safe_command}")
        if not 0.0 < self.joint_speed_fraction <= 1.0:
            raise ConfigError(f"hardware_bridge.joint_speed_fraction: must be in (0, 1], "
                              f"got {self.joint_speed_fraction}")

    @classmethod
    def from_values(cls, robot: RobotParams, values: dict[str, Any]) -> BridgeParams:
        """Build from the robot and a parameter dict (halo.yaml section or declared params)."""
        d = cls()
        curve = ThrustCurve(tuple(float(c) for c in values.get("thrust_curve", d.curve.coeffs)),
                            robot.thrust_min, robot.thrust_max)
        kw: dict[str, Any] = {}
        for name in ("safe_command", "thrust_timeout", "heartbeat_timeout", "heartbeat_period",
                     "timesync_period", "command_rate", "keepalive_period", "joint_command_rate",
                     "joint_speed_fraction", "joint_state_stale_after"):
            kw[name] = float(values.get(name, getattr(d, name)))
        return cls(n=robot.n_links, joint_min=robot.joint_min, joint_max=robot.joint_max,
                   servo_speed=robot.servo_speed, curve=curve, **kw)


@dataclass
class BridgeCounters:
    """Event counters of the bridge logic (the codec counts the wire errors)."""

    thrust_msgs: int = 0
    thrust_bad_length: int = 0
    thrust_nonfinite: int = 0
    thrust_clamped: int = 0
    thrust_timeouts: int = 0
    motor_commands_sent: int = 0
    safe_commands_sent: int = 0
    esc_rearm_commands: int = 0
    joint_target_msgs: int = 0
    joint_targets_rejected: int = 0
    joint_targets_clamped: int = 0
    joint_commands_sent: int = 0
    joint_states_received: int = 0
    joint_states_passed: int = 0
    joint_states_dropped_link_down: int = 0
    joint_states_bad: int = 0
    link_ups: int = 0
    link_losses: int = 0
    timesync_replies: int = 0


class RateMeter:
    """Rate of a counter between successive ``rate`` calls (Hz)."""

    def __init__(self) -> None:
        self._last: tuple[float, int] | None = None

    def rate(self, now: float, count: int) -> float:
        last, self._last = self._last, (now, count)
        if last is None or now <= last[0]:
            return 0.0
        return (count - last[1]) / (now - last[0])


@dataclass
class FeedbackOut:
    """A fresh joint measurement to publish (rad, rad/s), received at ``received`` (monotonic s)."""

    positions: tuple[float, ...]
    velocities: tuple[float, ...]
    board_time_us: int
    received: float


class JointPath:
    """Servo setpoint (rad) following the received joint targets in order at most ``speed``
    rad/s in the max-norm, on straight segments between them (see the module docstring).

    ``add`` queues a target (receipt time ``now``, s); ``advance(now)`` moves the setpoint by
    the time since the last call, at most ``max_step`` s of motion per call (a stalled caller
    resumes along the path, it does not jump). At most ``max_queue`` targets wait; beyond that
    the oldest is dropped (the setpoint then cuts straight to the next one)."""

    def __init__(self, speed: float, max_step: float, max_queue: int = 100) -> None:
        self.speed, self.max_step = float(speed), float(max_step)
        self.setpoint: np.ndarray | None = None
        self._time: float | None = None
        self._queue: deque[np.ndarray] = deque(maxlen=max_queue)
        self._head_speed = 0.0              # rad/s (max-norm) toward the queue's head
        self._last_add: float | None = None
        self.period: float | None = None    # running mean interval between targets, s
        self.dropped = 0                    # targets dropped from a full queue

    @property
    def queued(self) -> int:
        """Targets not reached yet."""
        return len(self._queue)

    def start(self, q: np.ndarray, now: float) -> None:
        """Begin at ``q`` (rad), the measured angles, with no targets queued."""
        self.setpoint = np.array(q, dtype=float)
        self._time = now
        self._queue.clear()

    def add(self, target: np.ndarray, now: float) -> None:
        """Queue a target received at ``now`` (after :meth:`start`). The setpoint moves only
        in :meth:`advance` (the tick that sends it): moved here, from the message callback,
        it ran ahead of a stalled tick and the servos then cut straight to it."""
        last, self._last_add = self._last_add, now
        if last is not None and 0.0 < now - last <= TARGET_PERIOD_MAX:
            dt = now - last
            self.period = dt if self.period is None else self.period + 0.2 * (dt - self.period)
        elif last is not None and now - last > TARGET_PERIOD_MAX:
            self.period = None  # a new stream: start at the servo speed
        if len(self._queue) == self._queue.maxlen:
            self._queue.popleft()  # overflow: drop the oldest, catch up toward the next
            self.dropped += 1
            self._head_speed = self.speed
        self._queue.append(np.array(target, dtype=float))
        if len(self._queue) == 1:
            self._head_speed = self._speed_to_head()

    def _speed_to_head(self) -> float:
        if not self._queue or self.setpoint is None:
            return 0.0
        if self.period is None or len(self._queue) > 1:
            return self.speed  # catching up, or no interval known yet
        d = float(np.max(np.abs(self._queue[0] - self.setpoint)))
        return min(d / self.period, self.speed)

    def advance(self, now: float) -> np.ndarray | None:
        """Move along the queued targets up to ``now``; returns the setpoint (rad) or None."""
        if self.setpoint is None or self._time is None:
            return None
        left = min(max(now - self._time, 0.0), self.max_step)
        self._time = now
        while self._queue and left > 0.0:
            seg = self._queue[0] - self.setpoint
            d = float(np.max(np.abs(seg)))
            v = self._head_speed if d > 0.0 else math.inf
            if v <= 0.0:
                break
            if d <= v * left:  # the head is reached: on to the next target
                self.setpoint = self._queue.popleft()
                left -= d / v
                self._head_speed = self._speed_to_head()
            else:
                self.setpoint = self.setpoint + seg * (v * left / d)
                left = 0.0
        return self.setpoint


class BridgeCore:
    """The bridge state machine (see the module docstring). Not thread-safe: lock around it."""

    def __init__(self, params: BridgeParams, now: float) -> None:
        self.p = params
        self.c = BridgeCounters()
        self.armed = False
        self._thrust: np.ndarray | None = None       # last valid, clamped thrusts, N
        self._thrust_time = -math.inf
        self._thrust_fresh = False
        self._last_cmd: tuple[float, ...] | None = None
        self._last_cmd_time = -math.inf
        self._target: np.ndarray | None = None       # last clamped joint targets, rad
        # at most two ticks of motion per tick: after a stalled tick the setpoint resumes along
        # the path instead of jumping ahead of the servos
        self._path = JointPath(params.servo_speed * params.joint_speed_fraction,
                               2.0 / params.command_rate)
        self._next_joint = now
        self._next_hb = now
        self._next_sync = now
        self._tick_period = 1.0 / params.command_rate
        self.board_hb_time: float | None = None
        self.board_flags: int | None = None
        self.board_status: BoardStatus | None = None
        self.link_up = False
        self.link_down_at: float | None = None       # latest up → down transition, monotonic s
        self.measured: tuple[float, ...] | None = None
        self.measured_time: float | None = None
        self.outputs: ActuatorOutputs | None = None
        self.esc: EscTelemetry | None = None
        self.esc_time: float | None = None
        self.rtt = deque(maxlen=50)                  # round-trip times, s
        self._last_errors = (0, 0)                   # (dropped, seq_gaps) at the last report
        self._timeout_pending = False
        #: (last thrust received, safe command sent) of the latest thrust timeout, monotonic s
        self.timeout_safe_sent: tuple[float, float] | None = None
        self.started = now

    # ------------------------------------------------------------------ inputs
    def set_armed(self, armed: bool, now: float) -> list[Message]:
        """Follow the flight controller's arm state; disarming sends the safe command at once."""
        changed = bool(armed) != self.armed
        self.armed = bool(armed)
        if changed:
            if not self.armed:
                self._thrust = None
            return self._motor_out(now, force=True)
        return []

    def on_thrusts(self, thrusts: Sequence[float], now: float) -> list[Message]:
        """A ``rotor_thrusts`` message (N, link order): the motor command to send, if any."""
        self.c.thrust_msgs += 1
        values = np.asarray(thrusts, dtype=float)
        if values.shape != (self.p.n,):
            self.c.thrust_bad_length += 1
            return []
        if not np.all(np.isfinite(values)):
            self.c.thrust_nonfinite += 1
            self._thrust = None
            self._thrust_time = -math.inf
            return self._motor_out(now, force=True)
        clamped = np.clip(values, self.p.curve.thrust_min, self.p.curve.thrust_max)
        if np.any(clamped != values):
            self.c.thrust_clamped += 1
        self._thrust = clamped
        self._thrust_time = now
        self._thrust_fresh = True
        return self._motor_out(now, force=True)

    def on_joint_targets(self, names: Sequence[str], positions: Sequence[float],
                         now: float) -> bool:
        """A ``joint_targets`` message: all joints by name (or, without names, in order)."""
        self.c.joint_target_msgs += 1
        pos = list(positions)
        if names:
            index = {nm: i for i, nm in enumerate(names)}
            if len(index) != len(names) or len(pos) != len(names) or \
                    any(nm not in index for nm in self.p.joint_names):
                self.c.joint_targets_rejected += 1
                return False
            pos = [pos[index[nm]] for nm in self.p.joint_names]
        if len(pos) != self.p.n or not all(math.isfinite(v) for v in pos):
            self.c.joint_targets_rejected += 1
            return False
        q = np.asarray(pos, dtype=float)
        target = np.clip(q, self.p.joint_min, self.p.joint_max)
        if np.any(target != q):
            self.c.joint_targets_clamped += 1
        self._target = target
        if self._path.setpoint is None:
            start = self.measured if self.measured is not None else target
            self._path.start(np.clip(np.asarray(start, dtype=float), self.p.joint_min,
                                     self.p.joint_max), now)
        self._path.add(target, now)
        return True

    def on_message(self, msg: Message, now: float) -> tuple[FeedbackOut | None, list[Message]]:
        """A message from the board: (fresh feedback to publish or None, replies to send)."""
        replies: list[Message] = []
        if isinstance(msg, Heartbeat):
            if msg.role == ROLE_BOARD:
                self.board_hb_time = now
                self.board_flags = msg.flags
                self._update_link(now)
        elif isinstance(msg, JointState):
            self.c.joint_states_received += 1
            if len(msg.positions) != self.p.n or len(msg.velocities) != self.p.n:
                self.c.joint_states_bad += 1
                return None, replies
            self.measured = msg.positions
            self.measured_time = now
            self._update_link(now)
            if not self.link_up:
                self.c.joint_states_dropped_link_down += 1
                return None, replies
            self.c.joint_states_passed += 1
            return FeedbackOut(msg.positions, msg.velocities, msg.time_us, now), replies
        elif isinstance(msg, BoardStatus):
            self.board_status = msg
            self.board_flags = msg.flags
        elif isinstance(msg, ActuatorOutputs):
            self.outputs = msg
        elif isinstance(msg, EscTelemetry):
            self.esc = msg
            self.esc_time = now
        elif isinstance(msg, TimeSync):
            if msg.is_request:
                replies.append(TimeSync(remote_ns=max(1, int(now * 1e9)),
                                        origin_ns=msg.origin_ns))
                self.c.timesync_replies += 1
            else:
                rtt = now - msg.origin_ns * 1e-9
                if 0.0 <= rtt < 10.0:
                    self.rtt.append(rtt)
        return None, replies

    # ------------------------------------------------------------------ periodic
    def tick(self, now: float) -> list[Message]:
        """Watchdogs, heartbeat, timesync, keepalive and the joint rate limiter."""
        out: list[Message] = []
        self._update_link(now)
        if now >= self._next_hb:
            out.append(Heartbeat(ROLE_BRIDGE, FLAG_BRIDGE_ARMED if self.armed else 0))
            self._next_hb = max(self._next_hb + self.p.heartbeat_period, now)
        if now >= self._next_sync:
            out.append(TimeSync(remote_ns=0, origin_ns=int(now * 1e9)))
            self._next_sync = max(self._next_sync + self.p.timesync_period, now)
        if self._thrust_fresh and now - self._thrust_time > self.p.thrust_timeout:
            self._thrust_fresh = False
            if self.armed:
                self.c.thrust_timeouts += 1
                self._timeout_pending = True
        out.extend(self._motor_out(now, force=False))
        setpoint = self._path.advance(now)
        if now >= self._next_joint:
            self._next_joint = max(self._next_joint + 1.0 / self.p.joint_command_rate, now)
            if self.link_up and setpoint is not None:
                out.append(JointTargets(tuple(float(v) for v in setpoint)))
                self.c.joint_commands_sent += 1
        return out

    # ------------------------------------------------------------------ state
    def thrust_fresh(self, now: float) -> bool:
        return self._thrust is not None and now - self._thrust_time <= self.p.thrust_timeout

    def motor_command(self, now: float) -> tuple[float, ...] | None:
        """The command the motors should get now, or None while the link is down."""
        if not self.link_up:
            return None
        safe = (self.p.safe_command,) * self.p.n
        if not self.armed or not self.thrust_fresh(now):
            return safe
        if self.board_flags is None or not self.board_flags & FLAG_ESC_ARMED:
            return safe
        return tuple(float(u) for u in self.p.curve.command(self._thrust))

    def _motor_out(self, now: float, force: bool) -> list[Message]:
        cmd = self.motor_command(now)
        if cmd is None:
            return []
        if not force and cmd == self._last_cmd and \
                now - self._last_cmd_time < self.p.keepalive_period:
            return []
        self._last_cmd, self._last_cmd_time = cmd, now
        self.c.motor_commands_sent += 1
        if all(u == self.p.safe_command for u in cmd):
            self.c.safe_commands_sent += 1
            if self._timeout_pending:
                self._timeout_pending = False
                self.timeout_safe_sent = (self._thrust_time, now)
            if self.armed and self.thrust_fresh(now):
                self.c.esc_rearm_commands += 1
        return [MotorCommand(cmd)]

    def _update_link(self, now: float) -> None:
        up = self.board_hb_time is not None and now - self.board_hb_time <= \
            self.p.heartbeat_timeout
        if up and not self.link_up:
            self.c.link_ups += 1
        elif self.link_up and not up:
            self.c.link_losses += 1
            self.link_down_at = now
        self.link_up = up

    @property
    def setpoint(self) -> np.ndarray | None:
        """The rate-limited joint target last computed (rad)."""
        sp = self._path.setpoint
        return None if sp is None else sp.copy()

    def joint_states_fresh(self, now: float) -> bool:
        return (self.link_up and self.measured_time is not None
                and now - self.measured_time <= self.p.joint_state_stale_after)

    # ------------------------------------------------------------------ diagnostics
    def diagnostics(self, now: float, stats: CodecStats, tx_errors: int, rx_rate: float,
                    tx_rate: float, transport: str) -> list[tuple[int, str, str, dict[str, Any]]]:
        """(level, name, message, values) per status: link, commands, joint_states, motor k."""
        c = self.c
        hb_age = None if self.board_hb_time is None else now - self.board_hb_time
        rtt = list(self.rtt)
        link_vals: dict[str, Any] = {
            "transport": transport,
            "link": "up" if self.link_up else "down",
            "board_heartbeat_age_s": float(hb_age) if hb_age is not None else "never",
            "rx_rate_hz": float(rx_rate), "tx_rate_hz": float(tx_rate),
            **stats.as_dict(), "tx_errors": tx_errors,
            "rtt_last_ms": float(rtt[-1] * 1e3) if rtt else "n/a",
            "rtt_median_ms": float(statistics.median(rtt) * 1e3) if rtt else "n/a",
            "rtt_max_ms": float(max(rtt) * 1e3) if rtt else "n/a",
            "link_ups": c.link_ups, "link_losses": c.link_losses,
        }
        if self.board_status is not None:
            b = self.board_status
            link_vals.update(board_flags=b.flags, board_commands_accepted=b.commands_accepted,
                             board_commands_rejected=b.commands_rejected,
                             board_rx_errors=b.rx_errors, board_watchdog_trips=b.watchdog_trips)
        if not self.link_up:
            link = (ERROR, "link", "board heartbeat lost" if hb_age is not None
                    else "no board heartbeat yet", link_vals)
        elif (stats.dropped, stats.seq_gaps) != self._last_errors:
            msg = (f"link up, {stats.dropped - self._last_errors[0]} frames dropped and "
                   f"{stats.seq_gaps - self._last_errors[1]} missing since the last report")
            link = (WARN, "link", msg, link_vals)
        else:
            link = (OK, "link", "link up", link_vals)
        cmd = self.motor_command(now)
        fresh = self.thrust_fresh(now)
        cmd_vals: dict[str, Any] = {
            "armed": self.armed, "thrust_fresh": fresh,
            "esc_armed": bool(self.board_flags and self.board_flags & FLAG_ESC_ARMED),
            "board_watchdog_tripped": bool(self.board_flags
                                           and self.board_flags & FLAG_WATCHDOG_TRIPPED),
            **vars(c),
            "joint_path_queued": self._path.queued, "joint_path_dropped": self._path.dropped,
        }
        if cmd is None:
            cmds = (ERROR, "commands", "commands stopped: link down", cmd_vals)
        elif not self.armed:
            cmds = (OK, "commands", "disarmed: motors safe", cmd_vals)
        elif not fresh:
            cmds = (WARN, "commands", "no rotor_thrusts within thrust_timeout: motors safe",
                    cmd_vals)
        else:
            cmds = (OK, "commands", "armed, thrust stream fresh", cmd_vals)
        age = None if self.measured_time is None else now - self.measured_time
        js_vals: dict[str, Any] = {"age_s": float(age) if age is not None else "never",
                                   "published": c.joint_states_passed,
                                   "withheld_link_down": c.joint_states_dropped_link_down}
        if self.joint_states_fresh(now):
            js = (OK, "joint_states", "fresh", js_vals)
        else:
            js = (STALE, "joint_states", "stale: no fresh board measurement", js_vals)
        self._last_errors = (stats.dropped, stats.seq_gaps)
        out = [link, cmds, js]
        for i in range(self.p.n):
            vals: dict[str, Any] = {
                "command": float(self._last_cmd[i]) if self._last_cmd else "n/a"}
            if self.outputs is not None and i < len(self.outputs.outputs):
                vals["output"] = float(self.outputs.outputs[i])
            level, message = STALE, "no telemetry"
            if self.esc is not None and i < len(self.esc.rpm):
                vals.update(rpm=float(self.esc.rpm[i]), voltage_v=float(self.esc.voltage[i]),
                            current_a=float(self.esc.current[i]))
                level, message = (OK, "telemetry") if self.link_up else (STALE, "link down")
            out.append((level, f"motor {i + 1}", message, vals))
        return out


class BridgeRunner:
    """A :class:`BridgeCore` on a transport: a reader thread (board → ``on_feedback``) and a tick
    thread at ``command_rate``. Thread-safe entry points for the node's callbacks."""

    def __init__(self, core: BridgeCore, transport: Any,
                 on_feedback: Callable[[FeedbackOut], None] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.core, self.transport, self.clock = core, transport, clock
        self.on_feedback = on_feedback
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._rx_meter, self._tx_meter = RateMeter(), RateMeter()
        self.feedback_errors = 0

    def start(self) -> None:
        for target, name in ((self._read_loop, "bridge-rx"), (self._tick_loop, "bridge-tick")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        self.transport.close()

    def _send(self, msgs: list[Message]) -> None:
        for m in msgs:
            self.transport.send(m)

    def thrusts(self, values: Sequence[float]) -> None:
        with self._lock:
            self._send(self.core.on_thrusts(values, self.clock()))

    def joint_targets(self, names: Sequence[str], positions: Sequence[float]) -> bool:
        with self._lock:
            return self.core.on_joint_targets(names, positions, self.clock())

    def set_armed(self, armed: bool) -> None:
        with self._lock:
            self._send(self.core.set_armed(armed, self.clock()))

    def tick(self) -> None:
        with self._lock:
            self._send(self.core.tick(self.clock()))

    def diagnostics(self) -> list[tuple[int, str, str, dict[str, Any]]]:
        with self._lock:
            now = self.clock()
            st = self.transport.stats
            return self.core.diagnostics(now, st, self.transport.tx_errors,
                                         self._rx_meter.rate(now, st.rx_frames),
                                         self._tx_meter.rate(now, st.tx_frames),
                                         self.transport.describe())

    def _read_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msgs = self.transport.receive(0.05)
            except Exception:  # noqa: BLE001 - a link failure must not kill the reader
                time.sleep(0.05)
                continue
            for m in msgs:
                with self._lock:
                    fb, replies = self.core.on_message(m, self.clock())
                    self._send(replies)
                if fb is not None and self.on_feedback is not None:
                    try:
                        self.on_feedback(fb)
                    except Exception:  # noqa: BLE001 - e.g. publishing during shutdown
                        self.feedback_errors += 1

    def _tick_loop(self) -> None:
        period = 1.0 / self.core.p.command_rate
        next_t = time.monotonic()
        while not self._stop.is_set():
            self.tick()
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -5 * period:  # fell far behind (stall): do not burst to catch up
                next_t = time.monotonic()
                delay = 0.0
            self._stop.wait(max(0.0, delay))
