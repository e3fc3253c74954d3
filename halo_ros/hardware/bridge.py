"""The hardware bridge's behaviour, without ROS: thrust curve, clamps, gates, watchdogs, grippers.

:class:`BridgeCore` is a pure state machine driven with explicit times (``now``: float s, the
node clock in the node, a plain float in tests and lock-step runs): ``on_thrusts`` /
``on_joint_targets`` / ``set_armed`` / ``set_grippers`` / ``command_grippers`` / ``on_message``
/ ``tick`` return the messages to send to the board; ``take_events`` returns what to log once
(link lost / back, a gripper command given up, a board restart). It never reads a clock.
:class:`BridgeRunner` wires a core to a :class:`~halo_ros.hardware.transport.Transport` with a
reader thread and a tick thread; the ROS node only converts messages and publishes.

Backends (:mod:`halo_ros.hardware.backends`): the servos, the motors and the grippers each go to
the backend named by ``servo_backend`` / ``motor_backend`` / ``gripper_backend`` (default: all
on the link board, ``halo_board``); every rule below sits in front of every backend.

Rules:

- Motor command u ∈ [0, 1] per rotor from the thrust T (N) through the calibrated curve
  T(u) = c0 + c1·u + c2·u², T clamped to [thrust_min, thrust_max] first (0 … 16.5 N).
- The safe command (``safe_command``, default 0 = stopped) is sent while disarmed, when no valid
  ``rotor_thrusts`` arrived for ``thrust_timeout`` s (sent on the first tick after the timeout,
  so within timeout + one tick), after a non-finite thrust (counted), and while the board reports
  its ESCs unarmed (they arm after a short run of safe commands, see the emulator). A thrust
  timeout while the last thrusts carried at least :data:`AIRBORNE_FRACTION` of the weight
  (flying: the controller died or starves) sends no motor command at all until fresh thrust
  or a disarm (:attr:`BridgeCore.handover`, counted, one event): the boards' watchdog then
  starts their failsafe descent, which a safe command would end with the motors stopped. A
  non-finite thrust in flight (the same weight rule; a broken controller) is counted and
  ignored as if it had not come: the last thrusts until the timeout, then the handover.
- ``joint_targets`` is the last gate before the servos: a target is refused (counted, with the
  reason) unless it is finite, within the joint range, a closed ring (``target_closure_tol_m``
  / ``_rad``, the planner's tolerance) and within ``target_max_jump`` + servo_speed x the time
  since the previous accepted target (the measured angles for the first). A target further
  than ``target_max_jump`` from the previous one (after a pause in the stream) is refused too
  when the straight servo path to it opens the ring by more than ``target_closure_tol_m``
  (a key form sent at once: octagon to bean opens it by 47 mm on the way).
- While the servos' link is silent (no accepted joint feedback and, for servos on the board
  link, no board message at all for ``servo_hold_after``) the servo setpoint is held (counted,
  one event): the commands are lost too and the servos stand where the last one reached
  them. With feedback back the path goes on from the measured angles, not from where a moving
  setpoint would be (a link loss mid-transformation would otherwise make the servos cut
  straight to it, opening the ring). Feedback alone lost, the board still talking, the path
  goes on (the servos get the commands).
- Board feedback is refused when it is not finite, outside the joint range by more than
  ``joint_state_range_margin``, or its board time stamp does not increase (a replay); only
  accepted measurements ever reach the servo setpoint or ``joint_states``.
- The target sent to the servos follows
  them at most ``joint_speed_fraction`` (0.9) x ``servo_speed`` rad/s (max-norm over the joints;
  the headroom keeps the servos' position loops out of saturation, where each would lag on its
  own and open the ring), starting from the measured angles (:class:`JointPath`). It walks
  through every received target in order, on straight segments (all joints arriving together),
  so it stays on the planner's path of closed forms even when messages arrive late or in a
  burst; jumping to the newest target, or clipping each joint on its own, cuts a chord through
  open forms (a 0.5 s stall of the stream gives a 113 mm ring gap, see test_bridge.py).
  A target that breaks off the stream (further than ``target_max_jump`` from the previous
  one) to within ``target_max_jump`` of the setpoint or the measured angles (the planner
  holding the measured form after a servo fault) restarts the path: the targets still queued
  are dropped and the setpoint goes from where it is to it. Finishing the queue first takes
  the servos of a starved bridge 0.26 rad on toward the old goal and back while the flight
  controller, on stale joint_states, flies the held form (see test_fault_flights.py).
  Interpolation (first-order hold): the last received target is approached at
  |target - setpoint|∞ / T, T the running mean interval of the messages (the servo speed for
  the first message of a stream and while older targets are still queued). So the servos move
  continuously instead of dashing to each 20 Hz step at full speed and waiting (which jerks
  the base link at 20 Hz, breaks the ring closure between steps and makes the flight
  controller's thrusts chatter).
- IMU samples (:class:`~halo_ros.hardware.protocols.messages.ImuSample`, body FLU) are refused
  (counted, ``imu_refusal`` says why in one line) when not finite, when a gyro component
  exceeds ``imu_gyro_range`` or an accel component ``imu_accel_range``, or when their board
  time does not increase; they are withheld while the link is down. An accepted sample is
  stamped in the core's time base: board time + the smallest (receipt - board time) of the
  last ``IMU_STAMP_WINDOW`` s (:class:`BoardClock`: the spacing of the board's samples is
  kept, a stamp is never after the receipt, transport jitter does not reach it).
- Link up ⇔ a board heartbeat arrived within ``heartbeat_timeout`` s. While the link is down no
  motor or joint commands are sent (the board's own watchdog stops the motors) and board joint
  states are not passed on: ``joint_states`` goes stale instead of repeating old angles.
- A servo fault (the board's servo-fault flag, or a fault a servo bus reports: e.g. a
  Dynamixel's overload bit) withholds ``joint_states`` while it lasts (counted, reported once,
  ``servos`` diagnostics ERROR), so the flight controller's joint-timeout failsafe lands. A
  servo backend with its own bus (``dynamixel``) is cycled at ``joint_command_rate`` outside
  the core's lock (:meth:`BridgeCore.on_servo_reading`): its angles are published only when
  every joint was read in that cycle; its bus state changes and joints that stop answering
  are reported once each. Board ``JointState`` is then ignored (counted).
- Grippers (one per ``robot.gripper_links`` entry): a request is sent at once as a numbered
  :class:`~halo_ros.hardware.protocols.messages.GripperCommand` and repeated (same number) every
  ``gripper_retry_period`` until the board's GripperState echoes it, for at most
  ``gripper_command_timeout``; after that or a link loss it is given up, never resent later (a
  command is never replayed as fresh). The board keeps its gripper state when the link is
  lost; the bridge reports the last known one. While armed, ``set_grippers(False)`` is refused
  when any gripper holds (state 2); ``command_grippers`` releases selectively.
- One flight controller at a time (:class:`SourceLock`, when the caller passes each message's
  sender): every ``flight_controller/armed`` and ``rotor_thrusts`` message comes with the GID of
  the publisher that sent it (from the message itself, never guessed from the graph) and the
  node the graph names for that GID. The first arm message from a named publisher locks the
  bridge on that GID; from then on only that GID's arm messages are followed, and
  ``rotor_thrusts`` only from the same node (name and participant, the GID's 12-byte prefix).
  Any other sender, or one the graph does not name yet, is refused: it can neither disarm nor
  command the bridge. An arm message from an unnamed publisher while nothing is locked is kept
  and applied once the graph names it. Each refusal is counted; one line is logged per foreign
  sender (and per other ``flight_controller/armed`` publisher the graph shows), and the
  ``commands`` diagnostics warn with the reason. The lock is released only when the locked
  publisher has left the graph and the motors are safe (disarmed, or no fresh thrust for
  ``thrust_timeout``: the bridge then disarms); only then can a new controller take over.
"""

from __future__ import annotations

import math
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from halo_ros.core.clock import sample_age
from halo_ros.core.config import Config, ConfigError, RobotParams
from halo_ros.core.joints import joint_names, match_joints
from halo_ros.core.model import RobotModel
from halo_ros.core.params import build, param
from halo_ros.core.status import ERROR, OK, STALE, WARN, Status
from halo_ros.hardware.backends import Backends, ServoReading, backend_names, make_backends
from halo_ros.hardware.protocols.base import CodecStats
from halo_ros.hardware.protocols.messages import (
    FLAG_BRIDGE_ARMED,
    FLAG_ESC_ARMED,
    FLAG_SERVO_FAULT,
    FLAG_WATCHDOG_TRIPPED,
    GRIPPER_HOLDING,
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
    Message,
    TimeSync,
)
from halo_ros.hardware.protocols.registry import (
    DEFAULT_PROTOCOL,
    PROTOCOLS,
    describe_protocols,
    uses_serial_link,
)
from halo_ros.hardware.transport import TransportSettings

#: s: joint_targets further apart than this start a new stream (no interpolation period yet).
TARGET_PERIOD_MAX = 0.25
#: A thrust timeout while the last thrusts carry at least this part of the robot's weight
#: stops the motor commands (the boards' failsafe descends) instead of sending the safe
#: command: the boards' own rule (``firmware/pico/halo_failsafe.py``, AIRBORNE_FRACTION).
AIRBORNE_FRACTION = 0.5
#: Fractions of a long joint target jump at which its straight servo path must be closed.
PATH_SAMPLES = (0.25, 0.5, 0.75)
#: s: the IMU stamps' board-to-core offset is the smallest one seen over this window.
IMU_STAMP_WINDOW = 2.0
#: What separates a flight controller's node name from its instance token in a thrust tag.
TAG_SEPARATOR = "#"
#: Hex digits of a GID that name its DDS participant (the 12-byte GUID prefix: every publisher of
#: one process's ROS context shares it; the last 4 bytes, the entity id, tell them apart).
PARTICIPANT_HEX = 24


def thrust_tag(node: str, token: str) -> str:
    """The sender tag a flight controller puts in ``layout.dim[0].label`` of its
    ``rotor_thrusts`` (its fully-qualified node name and a per-process ``token``), for whoever
    reads the stream; the bridge goes by the publisher's GID (:class:`SourceLock`)."""
    return f"{node}{TAG_SEPARATOR}{token}"


@dataclass(frozen=True)
class Endpoint:
    """A publisher: its GID (32 hex digits, as rmw reports it with each message and the graph
    lists it) and fully-qualified node name ("" while the graph does not name it yet)."""

    gid: str
    node: str = ""

    @property
    def participant(self) -> str:
        """The GID's participant prefix (:data:`PARTICIPANT_HEX`)."""
        return self.gid[:PARTICIPANT_HEX]

    @property
    def known(self) -> bool:
        """The graph names its node."""
        return bool(self.node)

    def describe(self) -> str:
        return f"{self.node or '(not in the graph yet)'} (gid {self.gid})"


def find_endpoint(gid: str, publishers: Sequence[Endpoint]) -> Endpoint:
    """The publisher ``gid`` as ``publishers`` (the graph) names it; unnamed if not there."""
    for e in publishers:
        if e.gid == gid:
            return e
    return Endpoint(gid)


class SourceLock:
    """Which flight controller the bridge follows (see the module docstring's last rule).

    Every message comes with its sender (:class:`Endpoint`: the GID of the publisher that sent
    that very message, and its node as the graph names it). Pure bookkeeping:
    :meth:`armed_sender` / :meth:`thrust_sender` say whether a message is accepted ("" = yes,
    else the one-line reason); :meth:`left` says whether the locked publisher has gone.
    Refusals are counted per kind; :attr:`new_reports` holds the lines to log once (one per
    foreign sender).
    """

    def __init__(self) -> None:
        self.source: Endpoint | None = None   # the flight_controller/armed publisher followed
        self.thrust_source: Endpoint | None = None  # its rotor_thrusts publisher, once seen
        self.armed_refused = 0
        self.thrusts_refused = 0
        self.last_refusal = ""
        self.foreign: tuple[Endpoint, ...] = ()  # other armed publishers at the last look
        #: (GID, arm state) of an arm message from a publisher the graph did not name yet,
        #: kept while no source is locked (:meth:`take_pending`).
        self.pending: tuple[str, bool] | None = None
        self._reported: set[str] = set()
        self.new_reports: list[str] = []

    def _report(self, key: str, line: str) -> None:
        if key not in self._reported:
            self._reported.add(key)
            self.new_reports.append(line)

    def _refuse(self, kind: str, key: str, reason: str) -> str:
        if kind == "armed":
            self.armed_refused += 1
        else:
            self.thrusts_refused += 1
        self.last_refusal = reason
        self._report(key, reason)
        return reason

    def _foreign_armed(self, sender: Endpoint) -> str:
        assert self.source is not None
        return self._refuse("armed", sender.gid,
                            f"flight_controller/armed from {sender.describe()} refused: "
                            f"following {self.source.describe()} only")

    def armed_sender(self, sender: Endpoint, armed: bool) -> str:
        """An arm message from ``sender`` arrived: "" to follow it, else why not.

        Unlocked, the first sender the graph names is locked on (two controllers started
        together: the first one heard is followed, the other refused); a sender it does not
        name yet is kept as :attr:`pending` (not followed: its node is not known). Locked, only
        the locked GID is followed."""
        if self.source is None:
            if not sender.known:
                self.pending = (sender.gid, bool(armed))
                return (f"flight_controller/armed from {sender.describe()}: held until the "
                        f"graph names its node")
            self.source = sender
            held, self.pending = self.pending, None
            if held is not None and held[0] != sender.gid:
                self._foreign_armed(Endpoint(held[0]))
            return ""
        if sender.gid == self.source.gid:
            return ""
        return self._foreign_armed(sender)

    def take_pending(self, publishers: Sequence[Endpoint]) -> tuple[Endpoint, bool] | None:
        """The kept arm message's sender and state once ``publishers`` (the graph) name it and
        no source is locked yet, else None."""
        if self.pending is None or self.source is not None:
            return None
        sender = find_endpoint(self.pending[0], publishers)
        if not sender.known:
            return None
        armed, self.pending = self.pending[1], None
        return sender, armed

    def thrust_sender(self, sender: Endpoint) -> str:
        """``rotor_thrusts`` from ``sender`` arrived (while armed): "" to use them, else why
        not. Used only from the locked controller's node: the same node name and the same
        participant (GID prefix) as the locked ``flight_controller/armed`` publisher."""
        src = self.source
        if src is None:
            return self._refuse("thrusts", sender.gid,
                                f"rotor_thrusts from {sender.describe()} while no flight "
                                f"controller is followed: not used")
        if sender.known and sender.node == src.node and sender.participant == src.participant:
            self.thrust_source = sender
            return ""
        return self._refuse("thrusts", sender.gid,
                            f"rotor_thrusts from {sender.describe()} refused: following "
                            f"{src.node} (participant {src.participant}) only")

    def look(self, publishers: Sequence[Endpoint]) -> bool:
        """A look at the graph's publishers of ``flight_controller/armed``: notes (and reports
        once each) the publishers other than the locked one; True when the locked publisher is
        not among them (it left)."""
        if self.source is None:
            return False
        gid = self.source.gid
        self.foreign = tuple(e for e in publishers if e.gid != gid)
        for e in self.foreign:
            self._report(e.gid, f"second publisher of flight_controller/armed {e.describe()}: "
                                f"its messages are refused, following "
                                f"{self.source.describe()} only")
        return all(e.gid != gid for e in publishers)

    def release(self) -> None:
        """Forget the lock (a new controller may take over)."""
        self.source, self.thrust_source, self.foreign, self.pending = None, None, (), None
        self._reported.clear()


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

    def command(self, thrust: np.ndarray | Sequence[float] | float) -> np.ndarray:
        """ESC commands in [0, 1] for thrusts in N (clamped to the thrust range first), in the
        shape of ``thrust`` (:meth:`commands` per value)."""
        t = np.asarray(thrust, dtype=float)
        return np.array(self.commands(t.reshape(-1).tolist()), dtype=float).reshape(t.shape)

    def commands(self, thrust: Sequence[float]) -> tuple[float, ...]:
        """ESC commands in [0, 1] for thrusts (N) on Python floats (cheaper than numpy for one
        command of a few rotors): each clamped to the thrust range, then u solving
        c0 + c1 u + c2 u^2 = t (0 below c0)."""
        c0, c1, c2 = self.coeffs
        lo, hi = self.thrust_min, self.thrust_max
        out = []
        for v in thrust:
            t = lo if v < lo else min(v, hi)
            dt = t - c0
            if not dt > 0.0:
                dt = 0.0
            disc = c1 * c1 + 4.0 * c2 * dt
            den = c1 + math.sqrt(max(0.0, disc))
            u = 2.0 * dt / den if den > 0.0 else 0.0
            out.append(0.0 if u < 0.0 else min(u, 1.0))
        return tuple(out)


#: host:port of the board end of the default MAVLink link: the bridge sends to it (udpout), the
#: emulated boards listen on it (udpin).
BOARD_ADDRESS = "127.0.0.1:14600"
#: Default serial device of the board link (the emulated boards' pty symlink).
BOARD_SERIAL_PORT = "/tmp/halo_board"


@dataclass(frozen=True)
class BridgeParams:
    """``hardware_bridge`` parameters: the link, the command stream, the gates. Times in s.

    The robot's numbers (joints, joint range, servo speed, thrust range, grippers) come from the
    robot block (``robot``: not a parameter; :class:`BridgeCore` falls back to the defaults).
    """

    transport: str = param(DEFAULT_PROTOCOL, choices=PROTOCOLS,
                           desc="board wire protocol: " + describe_protocols())
    mavlink_url: str = param(f"udpout:{BOARD_ADDRESS}",
                             desc="MAVLink link: udpout:HOST:PORT[?bind=IP], "
                                  "udpin:HOST:PORT[?peer=H:P], tcp:/tcpin:HOST:PORT, "
                                  "serial:DEVICE:BAUD")
    serial_port: str = param(BOARD_SERIAL_PORT, desc="serial protocol: device or pty path")
    serial_baud: int = param(921600, lo=9600, hi=3000000, unit="baud",
                             desc="serial protocol: baud rate")
    system_id: int = param(1, lo=1, hi=255, desc="MAVLink system id of the bridge")
    component_id: int = param(191, lo=1, hi=255,
                              desc="MAVLink component id of the bridge (191 = ONBOARD_COMPUTER)")
    board_system_id: int = param(1, lo=1, hi=255, desc="MAVLink system id of the board")
    board_component_id: int = param(140, lo=1, hi=255,
                                    desc="MAVLink component id of the board (140 = SERVO1)")
    signing_key: str = param("", desc="MAVLink 2 signing: '' off, 64 hex digits, or a "
                                      "passphrase (SHA-256)")
    actuator_group: int = param(0, lo=0, hi=255,
                                desc="SET_ACTUATOR_CONTROL_TARGET group of the motors")
    thrust_curve: tuple[float, ...] = param(
        [0.0, 1.5, 15.0], length=3, unit="N",
        desc="[c0, c1, c2]: thrust T(u) = c0 + c1 u + c2 u^2, u = ESC command 0..1")
    safe_command: float = param(0.0, lo=0.0, hi=1.0,
                                desc="ESC command while disarmed / on failsafe; must give at "
                                     "most the robot's thrust_min (0 with the default curve)")
    thrust_timeout: float = param(0.1, lo=0.001, hi=10.0, unit="s",
                                  desc="without rotor_thrusts this long: the safe command (in "
                                       "flight, the last thrusts >= half the weight: no "
                                       "command, the boards' failsafe descends)")
    heartbeat_timeout: float = param(3.0, lo=0.1, hi=60.0, unit="s",
                                     desc="without a board heartbeat this long: link down")
    heartbeat_period: float = param(1.0, lo=0.05, hi=10.0, unit="s",
                                    desc="between bridge heartbeats")
    timesync_period: float = param(0.5, lo=0.01, hi=60.0, unit="s",
                                   desc="between round-trip probes")
    command_rate: float = param(100.0, lo=1.0, hi=2000.0, unit="Hz",
                                desc="watchdog / keepalive / joint rate-limiter tick")
    keepalive_period: float = param(0.05, lo=0.001, hi=1.0, unit="s",
                                    desc="the current motor command is resent at least this "
                                         "often")
    joint_command_rate: float = param(50.0, lo=1.0, hi=1000.0, unit="Hz",
                                      desc="joint target commands to the servos")
    gripper_state_period: float = param(0.1, lo=0.0, hi=10.0, unit="s",
                                        desc="grippers/state: every change at once, an "
                                             "unchanged state at least this often (0: every "
                                             "board state)")
    joint_speed_fraction: float = param(0.9, lo=0.01, hi=1.0,
                                        desc="servo setpoint speed limit as a fraction of the "
                                             "servo speed (headroom for the position loop)")
    servo_hold_after: float = param(0.1, lo=0.01, hi=5.0, unit="s",
                                    desc="no joint feedback and (board link servos) no board "
                                         "message this long: the servo setpoint is held")
    joint_state_stale_after: float = param(0.5, lo=0.01, hi=60.0, unit="s",
                                           desc="without board feedback this long: "
                                                "joint_states diagnostics STALE")
    target_closure_tol_m: float = param(1e-3, lo=1e-6, hi=0.1, unit="m",
                                        desc="joint_targets refused when the ring's end is "
                                             "further than this from its base")
    target_closure_tol_rad: float = param(1e-3, lo=1e-6, hi=0.5, unit="rad",
                                          desc="joint_targets refused when the heading sum is "
                                               "further than this from 2 pi")
    target_max_jump: float = param(0.1, lo=0.001, hi=3.2, unit="rad",
                                   desc="a joint target may differ from the previous one (or "
                                        "the measured angles) by this plus servo_speed x the "
                                        "time since; more is refused unless it is within this "
                                        "of the servo setpoint or the measured angles (a break "
                                        "in the stream: the servo path restarts there)")
    joint_state_range_margin: float = param(0.05, lo=0.0, hi=1.0, unit="rad",
                                            desc="board feedback beyond the joint range by "
                                                 "more than this is refused")
    board_restart_silence: float = param(0.5, lo=0.01, hi=60.0, unit="s",
                                         desc="board time stamps must increase; after this "
                                              "long without accepted feedback a new board "
                                              "time base (a restart) is accepted")
    gripper_retry_period: float = param(0.05, lo=0.005, hi=1.0, unit="s",
                                        desc="an unconfirmed gripper command is repeated "
                                             "(same id) this often")
    gripper_command_timeout: float = param(1.0, lo=0.05, hi=10.0, unit="s",
                                           desc="a gripper command not confirmed this long is "
                                                "given up (never sent again)")
    diagnostics_rate: float = param(1.0, lo=0.1, hi=50.0, unit="Hz", desc="diagnostics")
    # the board's IMU -> imu (sensor_msgs/Imu)
    imu_frame: str = param("base_link", desc="imu header frame: where the board's IMU sits")
    imu_gyro_noise: float = param(0.003, lo=0.0, hi=10.0, unit="rad/s",
                                  desc="gyro noise std per sample (imu angular velocity "
                                       "covariance: its square on the diagonal)")
    imu_accel_noise: float = param(0.05, lo=0.0, hi=100.0, unit="m/s^2",
                                   desc="accelerometer noise std per sample (imu linear "
                                        "acceleration covariance: its square on the diagonal)")
    imu_gyro_range: float = param(35.0, lo=0.1, hi=1000.0, unit="rad/s",
                                  desc="IMU samples with a gyro component beyond this are "
                                       "refused (35 rad/s = 2000 deg/s full scale)")
    imu_accel_range: float = param(160.0, lo=1.0, hi=10000.0, unit="m/s^2",
                                   desc="IMU samples with an accel component beyond this are "
                                        "refused (160 m/s^2 = 16 g full scale)")
    imu_stale_after: float = param(0.1, lo=0.001, hi=60.0, unit="s",
                                   desc="without an IMU sample this long (after the first): "
                                        "imu diagnostics STALE")
    servo_backend: str = param("halo_board", choices=backend_names("servos"),
                               desc="the joints' servos: halo_board (the link board) | "
                                    "dynamixel (a Dynamixel bus: the config's dynamixel "
                                    "section, the node's dynamixel.* parameters)")
    motor_backend: str = param("halo_board", choices=backend_names("motors"),
                               desc="the ESCs: halo_board (the link board)")
    gripper_backend: str = param("halo_board", choices=backend_names("grippers"),
                                 desc="the magnets: halo_board (the link board)")
    robot: RobotParams | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        ThrustCurve(tuple(self.thrust_curve))  # one-line ConfigError when it does not increase

    @classmethod
    def from_values(cls, robot: RobotParams, values: dict[str, Any]) -> BridgeParams:
        """Validated parameters from a mapping (halo.yaml section) for ``robot``."""
        return replace(build(cls, values, "hardware_bridge"), robot=robot)

    def transport_settings(self, n: int) -> TransportSettings:
        """The bridge end's transport settings (``n`` actuators per array)."""
        url = (f"serial:{self.serial_port}:{self.serial_baud}"
               if uses_serial_link(self.transport) else self.mavlink_url)
        return TransportSettings(protocol=self.transport, url=url, role=ROLE_BRIDGE, n=n,
                                 system_id=self.system_id, component_id=self.component_id,
                                 peer_system=self.board_system_id,
                                 peer_component=self.board_component_id,
                                 signing_key=self.signing_key,
                                 actuator_group=self.actuator_group)


def check_safe_command(safe: float, curve: ThrustCurve) -> None:
    """ConfigError unless ``safe`` is a stopped motor: 0, or a throttle whose thrust is at most
    the robot's thrust_min (a disarmed bridge must never command thrust)."""
    thrust = float(curve.thrust(safe))
    if safe != 0.0 and thrust > curve.thrust_min + 1e-9:
        raise ConfigError(f"hardware_bridge.safe_command: {safe:g} gives {thrust:.3g} N > "
                          f"thrust_min {curve.thrust_min:g} N; a disarmed bridge must not "
                          f"command thrust")


@dataclass
class BridgeCounters:
    """Event counters of the bridge logic (the codec counts the wire errors)."""

    thrust_msgs: int = 0
    thrust_bad_length: int = 0
    thrust_nonfinite: int = 0
    thrust_clamped: int = 0
    thrust_while_disarmed: int = 0
    thrust_timeouts: int = 0
    thrust_timeout_handovers: int = 0    # timeouts in flight: commands stopped for the boards
    motor_commands_sent: int = 0
    safe_commands_sent: int = 0
    esc_rearm_commands: int = 0
    joint_target_msgs: int = 0
    joint_targets_rejected: int = 0      # every refusal below, plus bad names / lengths / NaN
    joint_targets_out_of_range: int = 0
    joint_targets_open: int = 0          # not a closed ring
    joint_targets_jump: int = 0          # further than the servos can follow
    joint_targets_open_path: int = 0     # a long jump whose straight servo path opens the ring
    servo_holds: int = 0                 # servo setpoint held: the servos' link silent
    joint_targets_no_measurement: int = 0  # before any board feedback
    joint_targets_clamped: int = 0
    joint_commands_sent: int = 0
    joint_states_received: int = 0
    joint_states_passed: int = 0
    joint_states_dropped_link_down: int = 0
    joint_states_bad: int = 0            # wrong length or non-finite
    joint_states_out_of_range: int = 0
    feedback_stale_time: int = 0         # board time stamp not increasing (replay / reorder)
    board_time_resets: int = 0           # a new board time base accepted (board restarted)
    link_ups: int = 0
    link_losses: int = 0
    timesync_replies: int = 0
    gripper_requests: int = 0
    gripper_requests_refused: int = 0    # wrong length / values, link down, holding while armed
    gripper_commands_sent: int = 0       # frames, retransmissions included
    gripper_commands_confirmed: int = 0
    gripper_commands_unconfirmed: int = 0  # given up (timeout or link loss)
    gripper_states_received: int = 0
    gripper_states_bad: int = 0
    imu_received: int = 0
    imu_passed: int = 0
    imu_bad: int = 0                     # not 3 + 3 finite values
    imu_out_of_range: int = 0            # beyond imu_gyro_range / imu_accel_range
    imu_dropped_link_down: int = 0
    joint_states_board_ignored: int = 0  # board JointState while the servos are elsewhere
    joint_states_withheld_servo_fault: int = 0
    servo_readings: int = 0              # cycles of a servo backend with its own bus
    servo_readings_incomplete: int = 0   # a joint not read in that cycle: not published
    servo_readings_unusable: int = 0     # bus closed / refused / lost: not published
    servo_fault_onsets: int = 0
    servo_not_answering_onsets: int = 0
    servo_bus_state_changes: int = 0


@dataclass(frozen=True)
class BridgeEvent:
    """Something the node should log once: ``level`` 'info' | 'warn', at ``time`` (s)."""

    time: float
    level: str
    text: str


@dataclass(frozen=True)
class GripperReply:
    """Answer to a gripper request: accepted or the reason why not; ``messages`` to send."""

    ok: bool
    reason: str
    messages: list[Message]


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
    """A fresh joint measurement to publish (rad, rad/s), received at ``received`` (core s)."""

    positions: tuple[float, ...]
    velocities: tuple[float, ...]
    board_time_us: int
    received: float


@dataclass
class GripperOut:
    """A fresh gripper state to publish (0 off, 1 on, 2 holding, gripper order), received at
    ``received`` (core s); ``command_id``: the last command the board applied."""

    states: tuple[int, ...]
    board_time_us: int
    command_id: int
    received: float


@dataclass
class BatteryOut:
    """The flight pack from one ESC telemetry frame, to publish on ``battery``: ``voltage`` V
    (the mean input voltage of the ESCs that measure one: finite and positive; NaN when none
    does), ``current`` A (the sum of the finite currents; NaN when none), received at
    ``received`` (core s)."""

    voltage: float
    current: float
    board_time_us: int
    received: float

    @classmethod
    def of(cls, msg: EscTelemetry, now: float) -> BatteryOut:
        """The pack of ``msg`` received at ``now`` (s)."""
        volts = [v for v in msg.voltage if math.isfinite(v) and v > 0.0]
        amps = [a for a in msg.current if math.isfinite(a)]
        return cls(sum(volts) / len(volts) if volts else math.nan,
                   math.fsum(amps) if amps else math.nan, msg.time_us, now)


#: sensor_msgs/BatteryState constants: POWER_SUPPLY_STATUS_DISCHARGING, _HEALTH_UNKNOWN,
#: _TECHNOLOGY_LIPO
BATTERY_STATUS, BATTERY_HEALTH, BATTERY_TECHNOLOGY = 2, 0, 3


def battery_fields(b: BatteryOut) -> dict[str, Any]:
    """The fields of the ``battery`` message (sensor_msgs/BatteryState, header aside) for
    ``b``: voltage and current, what the ESC telemetry does not give NaN, ``present`` true."""
    nan = math.nan
    return {"voltage": b.voltage, "temperature": nan, "current": b.current, "charge": nan,
            "capacity": nan, "design_capacity": nan, "percentage": nan,
            "power_supply_status": BATTERY_STATUS, "power_supply_health": BATTERY_HEALTH,
            "power_supply_technology": BATTERY_TECHNOLOGY, "present": True,
            "cell_voltage": [], "cell_temperature": [], "location": "", "serial_number": ""}


class GripperStateGate:
    """Which gripper states go out on ``grippers/state``: a change at once, an unchanged state
    once ``period`` s (core time) after the last one sent; ``period`` 0: every one."""

    def __init__(self, period: float) -> None:
        self.period = period
        self._last: tuple[int, ...] | None = None
        self._sent = -math.inf

    def due(self, states: tuple[int, ...], now: float) -> bool:
        """Send ``states`` received at ``now`` (s)? True notes it as sent."""
        if states == self._last and now - self._sent < self.period - 1e-6:  # float jitter
            return False
        self._last, self._sent = states, now
        return True


@dataclass
class ImuOut:
    """A fresh IMU sample to publish: ``gyro`` rad/s and ``accel`` m/s^2 (specific force), body
    FLU; ``stamp`` its sample time in the core's time base (s, :class:`BoardClock`),
    ``received`` the receipt (core s), ``board_time_us`` the board's time of the sample."""

    gyro: tuple[float, float, float]
    accel: tuple[float, float, float]
    board_time_us: int
    stamp: float
    received: float


class BoardClock:
    """Board time (µs) to the core's time (s): board s + the smallest (receipt - board s) of
    the samples received in the last ``window`` s (a sliding-window minimum: the least delayed
    sample's offset, followed as the board's clock drifts). Never later than the receipt."""

    def __init__(self, window: float = IMU_STAMP_WINDOW) -> None:
        self.window = float(window)
        self._mins: deque[tuple[float, float]] = deque()  # (received, offset), offsets rising

    def reset(self) -> None:
        """Forget the offsets (a new board time base)."""
        self._mins.clear()

    def stamp(self, board_us: int, now: float) -> float:
        """The core time (s) of the board time ``board_us`` received at ``now`` (s)."""
        board = board_us * 1e-6
        off = now - board
        q = self._mins
        while q and q[-1][1] >= off:
            q.pop()
        q.append((now, off))
        while q[0][0] < now - self.window:
            q.popleft()
        return board + q[0][1]


class JointPath:
    """Servo setpoint (rad) following the received joint targets in order at most ``speed``
    rad/s in the max-norm, on straight segments between them (see the module docstring).

    ``add`` queues a target (receipt time ``now``, s); ``advance(now)`` moves the setpoint by
    the time since the last call, at most ``max_step`` s of motion per call (a stalled caller
    resumes along the path, it does not jump). At most ``max_queue`` targets wait; beyond that
    the oldest is dropped (the setpoint then cuts straight to the next one). ``add(...,
    restart=True)`` drops the targets still queued first: the stream broke off (the planner
    holds the measured form) and the setpoint goes from where it is straight to the new
    target instead of finishing the old path and coming back."""

    def __init__(self, speed: float, max_step: float, max_queue: int = 100) -> None:
        self.speed, self.max_step = float(speed), float(max_step)
        self.setpoint: np.ndarray | None = None
        self._time: float | None = None
        self._queue: deque[np.ndarray] = deque(maxlen=max_queue)
        self._head_speed = 0.0              # rad/s (max-norm) toward the queue's head
        self._last_add: float | None = None
        self.period: float | None = None    # running mean interval between targets, s
        self.dropped = 0                    # targets dropped from a full queue
        self.restarts = 0                   # restarts that dropped queued targets

    @property
    def queued(self) -> int:
        """Targets not reached yet."""
        return len(self._queue)

    def start(self, q: np.ndarray, now: float) -> None:
        """Begin at ``q`` (rad), the measured angles, with no targets queued."""
        self.setpoint = np.array(q, dtype=float)
        self._time = now
        self._queue.clear()

    def add(self, target: np.ndarray, now: float, restart: bool = False) -> None:
        """Queue a target received at ``now`` (after :meth:`start`); ``restart``: drop the
        queued targets first. The setpoint moves only in :meth:`advance` (the tick that sends
        it): moved here, from the message callback, it ran ahead of a stalled tick and the
        servos then cut straight to it."""
        if restart:
            self.restarts += 1 if self._queue else 0
            self._queue.clear()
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

    def hold(self, now: float) -> np.ndarray | None:
        """Stay where the setpoint is at ``now`` (the time up to ``now`` is not moved later);
        the queue is kept. Returns the setpoint (rad) or None."""
        if self._time is not None:
            self._time = now
        return self.setpoint

    def resume(self, q: np.ndarray, now: float) -> None:
        """Go on from ``q`` (rad, the measured angles) at ``now`` toward the queued targets
        (after :meth:`hold`: the servos may have stopped short of the held setpoint)."""
        if self.setpoint is None:
            return
        self.setpoint = np.array(q, dtype=float)
        self._time = now
        self._head_speed = self._speed_to_head()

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
    """The bridge state machine (see the module docstring). Not thread-safe: lock around it.

    ``now`` everywhere is the core's time in s (the node clock; any monotonic float in tests).
    """

    def __init__(self, params: BridgeParams | None = None, now: float = 0.0,
                 robot: RobotParams | None = None, backends: Backends | None = None) -> None:
        """``backends``: the servo, motor and gripper backends (default: those named by
        ``params``, :func:`~halo_ros.hardware.backends.make_backends`)."""
        params = params or BridgeParams()
        robot = robot or params.robot or RobotParams()
        self.p, self.robot = params, robot
        self.backends = backends or make_backends(params, robot)
        self.servos = self.backends.servos
        self.motors = self.backends.motors
        self.grippers = self.backends.grippers
        if params.keepalive_period >= self.motors.command_timeout:
            raise ConfigError(f"hardware_bridge.keepalive_period: {params.keepalive_period:g} s "
                              f"is not shorter than the {self.motors.name} motors' watchdog "
                              f"({self.motors.command_timeout:g} s): the motors would stop "
                              f"between keepalives")
        self.n = robot.n_links
        self.joint_names = tuple(joint_names(self.n))
        self.joint_min, self.joint_max = robot.joint_min, robot.joint_max
        self.servo_speed = robot.servo_speed
        self.curve = ThrustCurve(tuple(params.thrust_curve), robot.thrust_min, robot.thrust_max)
        check_safe_command(params.safe_command, self.curve)
        self.model = RobotModel(robot)
        self.n_grippers = len(robot.gripper_links)
        self.c = BridgeCounters()
        self.armed = False
        self._thrust: tuple[float, ...] | None = None  # last valid, clamped thrusts, N
        #: (thrusts, curve, their ESC commands) of the last :meth:`motor_command` conversion
        self._cmd_of: tuple[Any, Any, tuple[float, ...]] = (None, None, ())
        self._thrust_time = -math.inf
        self._thrust_fresh = False
        self._last_cmd: tuple[float, ...] | None = None
        self._last_cmd_time = -math.inf
        self._target: np.ndarray | None = None       # last accepted joint targets, rad
        self._target_time = -math.inf
        self.last_refusal = ""                       # why the latest input was refused
        self.lock = SourceLock()                     # the flight controller followed
        # at most two ticks of motion per tick: after a stalled tick the setpoint resumes along
        # the path instead of jumping ahead of the servos
        self._path = JointPath(self.servo_speed * params.joint_speed_fraction,
                               2.0 / params.command_rate)
        #: s: since when the servo setpoint is held, the servos' link silent (None: moving)
        self.servo_held_since: float | None = None
        self.board_rx_time: float | None = None      # the newest board message, s
        self._next_joint = now
        self._next_hb = now
        self._next_sync = now
        self.board_hb_time: float | None = None
        self.board_flags: int | None = None
        self.board_status: BoardStatus | None = None
        self.link_up = False
        self.link_down_at: float | None = None       # latest up → down transition, s
        self.measured: tuple[float, ...] | None = None
        self.measured_time: float | None = None
        self._board_time: dict[type, tuple[int, float]] = {}  # last board µs, received at
        self.outputs: ActuatorOutputs | None = None
        self.esc: EscTelemetry | None = None
        self.esc_time: float | None = None
        self.rtt: deque[float] = deque(maxlen=50)    # round-trip times, s
        self._last_errors = (0, 0)                   # (dropped, seq_gaps) at the last report
        self._timeout_pending = False
        #: a thrust timeout while the rotors carried the robot: no motor commands until fresh
        #: thrust or a disarm (the boards' failsafe descent has the motors)
        self.handover = False
        self._weight = self.model.mass * robot.gravity  # N
        #: (last thrust received, safe command sent) of the latest thrust timeout, s
        self.timeout_safe_sent: tuple[float, float] | None = None
        self.started = now
        self._events: list[BridgeEvent] = []
        # grippers
        self._grip_id = 0
        self._grip_pending: GripperCommand | None = None
        self._grip_issued = -math.inf
        self._grip_next_send = -math.inf
        self.gripper_states: tuple[int, ...] | None = None  # last board report
        self.gripper_time: float | None = None              # received at, s
        self.gripper_command_id = 0                         # last id the board applied
        self.gripper_latency: float | None = None           # request → confirmation, s
        # IMU
        self.imu_clock = BoardClock()
        self.imu_time: float | None = None                  # last accepted sample received at
        self.imu_refusal = ""                               # why the latest sample was refused
        # servos: faults and the state of a servo backend with its own bus
        self.servo_fault = ""                       # '' or why joint_states are withheld
        self.servo_state = "board link" if self.servos.on_board_link else "not started"
        self.servo_reason = ""
        self.servo_reading: ServoReading | None = None
        self._servo_silent: set[int] = set()        # joints not answering (0-based)

    # ------------------------------------------------------------------ events
    def take_events(self) -> list[BridgeEvent]:
        """Events since the last call (link lost / back, ...), oldest first: log each once."""
        out, self._events = self._events, []
        return out

    def _event(self, now: float, level: str, text: str) -> None:
        self._events.append(BridgeEvent(now, level, text))

    def _refuse(self, counter: str, reason: str) -> bool:
        setattr(self.c, counter, getattr(self.c, counter) + 1)
        self.last_refusal = reason
        return False

    # ------------------------------------------------------------------ inputs
    def _take_lock_reports(self, now: float) -> None:
        for line in self.lock.new_reports:
            self._event(now, "warn", line)
        self.lock.new_reports.clear()

    def set_armed(self, armed: bool, now: float,
                  sender: Endpoint | None = None) -> list[Message]:
        """Follow the flight controller's arm state; disarming sends the safe command at once.

        ``sender``: the publisher of this message (its GID from the message, its node from the
        graph; None: no source check). Refused unless the :class:`SourceLock` follows it; a
        message from a publisher the graph does not name yet is kept and applied by
        :meth:`graph` once it does (if no other controller locked meanwhile)."""
        if sender is not None:
            why = self.lock.armed_sender(sender, armed)
            self._take_lock_reports(now)
            if why:
                self.last_refusal = why
                return []
        changed = bool(armed) != self.armed
        self.armed = bool(armed)
        if changed:
            if not self.armed:
                self._thrust = None
                self.handover = False  # a disarm: the safe command, also to descending boards
            return self._motor_out(now, force=True)
        return []

    def graph(self, now: float, publishers: Sequence[Endpoint]) -> list[Message]:
        """A look at the graph's publishers of ``flight_controller/armed`` (the node polls it):
        reports the other publishers once each, releases the lock once the locked publisher
        has gone and the motors are safe (disarming the bridge if the thrusts have timed out),
        and applies an arm state kept from a publisher the graph now names. Returns the
        messages to send."""
        out: list[Message] = []
        pubs = tuple(publishers)
        self._check_thrust_timeout(now)  # (before a tick saw it: the same rule)
        if self.lock.look(pubs) and not (self.armed and self.thrust_fresh(now)):
            gone = self.lock.source.describe()  # type: ignore[union-attr]
            was_armed = self.armed
            if self.handover:  # disarmed without the safe command: the boards keep descending
                self.armed, self._thrust = False, None
            elif was_armed:
                out += self.set_armed(False, now)
            self.lock.release()
            self._event(now, "warn" if was_armed else "info",
                        f"command lock released: {gone} left the graph"
                        + (" while armed; no thrusts for thrust_timeout, disarmed"
                           if was_armed else "")
                        + (" (the boards' failsafe has the motors)" if self.handover else ""))
        self._take_lock_reports(now)
        held = self.lock.take_pending(pubs)
        if held is not None:
            out += self.set_armed(held[1], now, held[0])
        return out

    def on_thrusts(self, thrusts: Sequence[float], now: float,
                   sender: Endpoint | None = None) -> list[Message]:
        """A ``rotor_thrusts`` message (N, link order): the motor command to send, if any.

        ``sender``: its publisher (GID from the message, node from the graph; None: no source
        check). While armed, a sender the :class:`SourceLock` does not follow is refused
        (counted, nothing sent)."""
        self.c.thrust_msgs += 1
        if sender is not None and self.armed:
            why = self.lock.thrust_sender(sender)
            self._take_lock_reports(now)
            if why:
                self.last_refusal = why
                return []
        values = np.asarray(thrusts, dtype=float)
        if values.shape != (self.n,):
            self.c.thrust_bad_length += 1
            return []
        vals = values.tolist()  # the checks on Python floats (cheaper for a few rotors)
        if not all(map(math.isfinite, vals)):
            self.c.thrust_nonfinite += 1
            if self.armed and self._airborne():
                # a broken controller in the air: as no message (the last thrusts until
                # thrust_timeout, then the handover to the boards' failsafe descent)
                self.last_refusal = "non-finite rotor_thrusts in flight: ignored"
                return []
            self.last_refusal = "non-finite rotor_thrusts: the safe command"
            self._thrust = None
            self._thrust_time = -math.inf
            return self._motor_out(now, force=True)
        if not self.armed:  # never stored: arming must not send what came while disarmed
            self.c.thrust_while_disarmed += 1
            self._thrust = None
            return self._motor_out(now, force=True)
        lo, hi = self.curve.thrust_min, self.curve.thrust_max
        clamped = tuple([lo if v < lo else min(v, hi) for v in vals])
        if clamped != tuple(vals):
            self.c.thrust_clamped += 1
        self._thrust = clamped
        self._thrust_time = now
        self._thrust_fresh = True
        self.handover = False
        return self._motor_out(now, force=True)

    def on_joint_targets(self, names: Sequence[str], positions: Sequence[float],
                         now: float) -> bool:
        """A ``joint_targets`` message: all joints by name (or, without names, in order).

        The last gate before the servos: refused (False, counted, ``last_refusal`` says why)
        unless every angle is finite and within the joint range (1e-6 rad slack, clamped; a joint
        measured outside it may be held there or moved back, not further out), the
        ring is closed within ``target_closure_tol_m`` / ``_rad`` and no joint is further than
        ``target_max_jump`` + servo_speed x (time since the previous target) from the previous
        accepted target (from the measured angles for the first one); further than
        ``target_max_jump``, the straight servo path to it must stay closed within
        ``target_closure_tol_m`` too. A target further than
        ``target_max_jump`` from the previous one but within it of the servo setpoint or the
        measured angles is a break in the stream: accepted, and the servo path restarts at the
        setpoint toward it (:meth:`JointPath.add` with ``restart``)."""
        self.c.joint_target_msgs += 1
        q, reason = match_joints(names, positions, self.joint_names)
        if q is None:
            return self._refuse("joint_targets_rejected", reason)
        lo, hi = self._target_bounds()
        if np.any(q < lo - 1e-6) or np.any(q > hi + 1e-6):
            self.c.joint_targets_rejected += 1
            return self._refuse("joint_targets_out_of_range",
                                f"outside the joint range [{self.joint_min:.4g}, "
                                f"{self.joint_max:.4g}] rad (and further out than the measured "
                                f"angles)")
        r = self.model.closure_residual(q)
        gap, heading = float(np.hypot(r[0], r[1])), abs(float(r[2]))
        if gap > self.p.target_closure_tol_m or heading > self.p.target_closure_tol_rad:
            self.c.joint_targets_rejected += 1
            return self._refuse("joint_targets_open",
                                f"ring not closed: gap {gap * 1e3:.3g} mm, heading "
                                f"{heading:.3g} rad")
        if self._target is not None:
            ref = self._target
            allowed = self.p.target_max_jump + self.servo_speed * max(now - self._target_time,
                                                                      0.0)
        elif self.measured is not None:
            ref, allowed = np.asarray(self.measured, dtype=float), self.p.target_max_jump
        else:
            self.c.joint_targets_rejected += 1
            return self._refuse("joint_targets_no_measurement",
                                "no measured joint angles yet: a first target is only followed "
                                "from where the servos are")
        jump = float(np.max(np.abs(q - ref)))
        # a break in the stream (further than target_max_jump from the previous target) to
        # within target_max_jump of the servo setpoint or the measured angles: the planner
        # holding the measured form; the path restarts there (the old queue is dropped)
        restart = False
        if self._target is not None and jump > self.p.target_max_jump:
            near = [x for x in (self._path.setpoint, self.measured) if x is not None]
            restart = any(float(np.max(np.abs(q - np.asarray(x, dtype=float))))
                          <= self.p.target_max_jump for x in near)
        if jump > allowed and not restart:
            self.c.joint_targets_rejected += 1
            return self._refuse("joint_targets_jump",
                                f"jump of {jump:.3g} rad > {allowed:.3g} rad the servos "
                                f"can follow")
        if jump > self.p.target_max_jump and not restart:
            # the servos walk the straight line from the previous target: longer than a step
            # (after a pause in the stream) it may cut through open forms
            gap = self._path_gap(ref, q)
            if gap > self.p.target_closure_tol_m:
                self.c.joint_targets_rejected += 1
                return self._refuse("joint_targets_open_path",
                                    f"the servo path to it opens the ring by {gap * 1e3:.3g} mm "
                                    f"> target_closure_tol_m (a jump of {jump:.3g} rad from "
                                    f"the previous target: send the closed forms between)")
        target = np.clip(q, lo, hi)
        if np.any(target != q):
            self.c.joint_targets_clamped += 1
        self._target, self._target_time = target, now
        if self._path.setpoint is None:
            start = self.measured if self.measured is not None else target
            self._path.start(np.clip(np.asarray(start, dtype=float), lo, hi), now)
        self._path.add(target, now, restart=restart)
        return True

    def _target_bounds(self) -> tuple[Any, Any]:
        """The range a joint target may take (rad): the joint range, widened per joint to the
        measured angle where a servo stands outside it (accepted feedback may be up to
        ``joint_state_range_margin`` out): holding a joint there, or moving it back in, is
        allowed; moving it further out is not."""
        if self.measured is None:
            return self.joint_min, self.joint_max
        m = np.asarray(self.measured, dtype=float)
        return np.minimum(self.joint_min, m), np.maximum(self.joint_max, m)

    def _path_gap(self, a: np.ndarray, b: np.ndarray) -> float:
        """The largest ring gap (m) on the straight joint path from ``a`` to ``b`` (rad),
        at :data:`PATH_SAMPLES` points: between two closed forms it bulges about its middle
        (up to ~50 mm/rad^2 x jump^2)."""
        d = b - a
        return max(float(np.hypot(*self.model.closure_residual(a + s * d)[:2]))
                   for s in PATH_SAMPLES)

    # ------------------------------------------------------------------ grippers
    def set_grippers(self, on: bool, now: float) -> GripperReply:
        """``grippers/set``: all magnets on or off. While armed, switching off grippers that
        hold an object is refused (release through :meth:`command_grippers`)."""
        if not on and self.armed and self.gripper_states is not None:
            holding = [i + 1 for i, s in enumerate(self.gripper_states) if s == GRIPPER_HOLDING]
            if holding:
                self.c.gripper_requests += 1
                return self._grip_refuse(
                    f"armed and gripper(s) {', '.join(map(str, holding))} hold an object: "
                    f"release through grippers/command")
        return self.command_grippers([1 if on else 0] * self.n_grippers, now, _counted=False)

    def command_grippers(self, values: Sequence[int], now: float,
                         _counted: bool = True) -> GripperReply:
        """``grippers/command``: one value per gripper, 0 off / 1 on. Sent at once and repeated
        (same id) every ``gripper_retry_period`` until the board's state confirms it, for at
        most ``gripper_command_timeout``; never sent again after that or after a link loss."""
        self.c.gripper_requests += 1
        vals = list(values)
        if len(vals) != self.n_grippers:
            return self._grip_refuse(f"need {self.n_grippers} values (one per gripper), "
                                     f"got {len(vals)}")
        if any(v not in (0, 1) for v in vals):
            return self._grip_refuse(f"values must be 0 (off) or 1 (on), got {vals}")
        if not self.link_up:
            return self._grip_refuse("board link down: gripper command not sent")
        self._grip_id = self._grip_id % 0xFFFFFFFF + 1
        self._grip_pending = GripperCommand(self._grip_id, tuple(int(v) for v in vals))
        self._grip_issued = now
        return GripperReply(True, "", self._send_grippers(now))

    def _grip_refuse(self, reason: str) -> GripperReply:
        self.c.gripper_requests_refused += 1
        self.last_refusal = reason
        return GripperReply(False, reason, [])

    def _send_grippers(self, now: float) -> list[Message]:
        if self._grip_pending is None or not self.link_up:
            return []
        self._grip_next_send = now + self.p.gripper_retry_period
        self.c.gripper_commands_sent += 1
        return self.grippers.command(now, self._grip_pending)

    def _gripper_tick(self, now: float) -> list[Message]:
        cmd = self._grip_pending
        if cmd is None:
            return []
        if not self.link_up or now - self._grip_issued > self.p.gripper_command_timeout:
            self._grip_pending = None
            self.c.gripper_commands_unconfirmed += 1
            why = "link down" if not self.link_up else \
                f"no confirmation within {self.p.gripper_command_timeout:g} s"
            self._event(now, "warn", f"gripper command {cmd.command_id} {list(cmd.on)} given "
                                     f"up ({why}); it will not be resent")
            return []
        if now >= self._grip_next_send:
            return self._send_grippers(now)
        return []

    def _on_gripper_state(self, msg: GripperState, now: float) -> GripperOut | None:
        self.c.gripper_states_received += 1
        if len(msg.states) != self.n_grippers or any(v not in (0, 1, 2) for v in msg.states):
            self.c.gripper_states_bad += 1
            return None
        if not self._board_time_ok(GripperState, msg.time_us, now):
            return None
        self.gripper_states, self.gripper_time = tuple(msg.states), now
        self.gripper_command_id = msg.command_id
        cmd = self._grip_pending
        if cmd is not None and msg.command_id == cmd.command_id and \
                all((s > 0) == bool(o) for s, o in zip(msg.states, cmd.on, strict=True)):
            self._grip_pending = None
            self.c.gripper_commands_confirmed += 1
            self.gripper_latency = now - self._grip_issued
        if not self.link_up:
            return None
        return GripperOut(self.gripper_states, msg.time_us, msg.command_id, now)

    @property
    def gripper_pending(self) -> GripperCommand | None:
        """The gripper command sent but not confirmed yet."""
        return self._grip_pending

    # ------------------------------------------------------------------ board messages
    def _board_time_ok(self, kind: type, time_us: int, now: float) -> bool:
        """Board time stamps of each feedback kind must increase (a replayed or reordered frame
        is refused); after ``board_restart_silence`` s without accepted feedback of that kind
        a new time base is accepted (the board restarted)."""
        last = self._board_time.get(kind)
        if last is not None and time_us <= last[0]:
            if now - last[1] < self.p.board_restart_silence:
                self.c.feedback_stale_time += 1
                return False
            self.c.board_time_resets += 1
            self._event(now, "warn", f"board time went back ({last[0]} -> {time_us} us) after "
                                     f"{now - last[1]:.2f} s of silence: new time base "
                                     f"accepted (board restarted)")
        self._board_time[kind] = (time_us, now)
        return True

    def on_message(self, msg: Message, now: float
                   ) -> tuple[FeedbackOut | GripperOut | ImuOut | BatteryOut | None,
                              list[Message]]:
        """A message from the board: (fresh feedback to publish or None, replies to send)."""
        self.board_rx_time = now
        if type(msg) is ImuSample:  # the most frequent message, looked at first
            return self._on_imu(msg, now), []
        replies: list[Message] = []
        if isinstance(msg, Heartbeat):
            if msg.role == ROLE_BOARD:
                self.board_hb_time = now
                self.board_flags = msg.flags
                self._update_link(now)
                self._board_servo_flag(msg.flags, now)
        elif isinstance(msg, JointState):
            if not self.servos.on_board_link:
                self.c.joint_states_board_ignored += 1
                return None, replies
            return self._on_joint_state(msg, now), replies
        elif isinstance(msg, GripperState):
            return self._on_gripper_state(msg, now), replies
        elif isinstance(msg, ImuSample):
            return self._on_imu(msg, now), replies
        elif isinstance(msg, BoardStatus):
            self.board_status = msg
            self.board_flags = msg.flags
            self._board_servo_flag(msg.flags, now)
        elif isinstance(msg, ActuatorOutputs):
            self.outputs = msg
        elif isinstance(msg, EscTelemetry):
            self.esc = msg
            self.esc_time = now
            return BatteryOut.of(msg, now), replies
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

    def _on_imu(self, msg: ImuSample, now: float) -> ImuOut | None:
        c = self.c
        c.imu_received += 1
        gyro, accel = msg.gyro, msg.accel
        vals = (*gyro, *accel)
        if len(gyro) != 3 or len(accel) != 3 or not all(map(math.isfinite, vals)):
            c.imu_bad += 1
            self.imu_refusal = f"IMU sample at board {msg.time_us} us not 3 + 3 finite " \
                               f"values: gyro {list(msg.gyro)}, accel {list(msg.accel)}"
            return None
        g = max(map(abs, gyro))
        a = max(map(abs, accel))
        if g > self.p.imu_gyro_range or a > self.p.imu_accel_range:
            c.imu_out_of_range += 1
            self.imu_refusal = (f"IMU sample at board {msg.time_us} us beyond the range: "
                                f"|gyro| {g:.4g} rad/s (max {self.p.imu_gyro_range:g}), "
                                f"|accel| {a:.4g} m/s^2 (max {self.p.imu_accel_range:g})")
            return None
        last = self._board_time.get(ImuSample)
        if last is not None and msg.time_us > last[0]:  # the usual case: a later sample
            self._board_time[ImuSample] = (msg.time_us, now)
        elif not self._board_time_ok(ImuSample, msg.time_us, now):
            self.imu_refusal = (f"IMU sample at board {msg.time_us} us not after the last "
                                f"one ({last[0] if last else '-'} us)")
            return None
        elif last is not None:  # msg.time_us <= last[0], accepted: a new board time base
            self.imu_clock.reset()
        stamp = self.imu_clock.stamp(msg.time_us, now)
        self.imu_time = now
        if not self.link_up:
            c.imu_dropped_link_down += 1
            return None
        c.imu_passed += 1
        return ImuOut(tuple(gyro), tuple(accel), msg.time_us, stamp, now)

    def _on_joint_state(self, msg: JointState, now: float) -> FeedbackOut | None:
        self.c.joint_states_received += 1
        if len(msg.positions) != self.n or len(msg.velocities) != self.n or \
                not all(math.isfinite(v) for v in msg.positions + msg.velocities):
            self.c.joint_states_bad += 1
            return None
        margin = self.p.joint_state_range_margin
        if any(v < self.joint_min - margin or v > self.joint_max + margin
               for v in msg.positions):
            self.c.joint_states_out_of_range += 1
            return None
        if not self._board_time_ok(JointState, msg.time_us, now):
            return None
        self.measured = msg.positions
        self.measured_time = now
        self._update_link(now)
        if not self.link_up:
            self.c.joint_states_dropped_link_down += 1
            return None
        if self.servo_fault:
            self.c.joint_states_withheld_servo_fault += 1
            return None
        self.c.joint_states_passed += 1
        return FeedbackOut(msg.positions, msg.velocities, msg.time_us, now)

    # ------------------------------------------------------------------ servo faults
    def _set_servo_fault(self, reason: str, now: float) -> None:
        """Servo fault on ('' = cleared): while on, joint_states are withheld (the flight
        controller's joint_timeout failsafe lands), the ``servos`` diagnostics are ERROR."""
        if reason and not self.servo_fault:
            self.c.servo_fault_onsets += 1
            self._event(now, "warn", f"servo fault: {reason}; joint_states withheld (the "
                                     f"flight controller's joint failsafe lands)")
        elif not reason and self.servo_fault:
            self._event(now, "info", f"servo fault cleared (was: {self.servo_fault})")
        self.servo_fault = reason

    def _board_servo_flag(self, flags: int, now: float) -> None:
        if self.servos.on_board_link:
            self._set_servo_fault("the link board reports a servo fault"
                                  if flags & FLAG_SERVO_FAULT else "", now)

    def on_servo_reading(self, r: ServoReading, now: float) -> FeedbackOut | None:
        """One cycle of a servo backend with its own bus: faults, bus state and joints not
        answering are reported (events once per change, counters, diagnostics); the angles
        pass the same checks as board feedback (all joints read this cycle, finite, within
        the joint range + margin) and are published only while no servo has a fault."""
        self.c.servo_readings += 1
        self.servo_reading = r
        if r.state != self.servo_state:
            self.c.servo_bus_state_changes += 1
            level = "info" if r.usable else "warn"
            self._event(now, level, f"servo bus {r.state}" + (f": {r.reason}" if r.reason
                                                               else ""))
            self.servo_state = r.state
        self.servo_reason = r.reason
        silent = {j for j, ok in enumerate(r.answering) if not ok} if r.usable else set()
        for j in sorted(silent - self._servo_silent):
            self.c.servo_not_answering_onsets += 1
            self._event(now, "warn", f"servo of joint {j + 1} not answering")
        for j in sorted(self._servo_silent - silent):
            self._event(now, "info", f"servo of joint {j + 1} answers again")
        self._servo_silent = silent
        faults = [f"joint {j + 1}: {why}" for j, why in enumerate(r.faults) if why]
        self._set_servo_fault("; ".join(faults), now)
        if not r.usable:
            self.c.servo_readings_unusable += 1
            return None
        if len(r.fresh) != self.n or not all(r.fresh):
            self.c.servo_readings_incomplete += 1
            return None
        if len(r.positions) != self.n or len(r.velocities) != self.n or \
                not all(math.isfinite(v) for v in r.positions + r.velocities):
            self.c.joint_states_bad += 1
            return None
        margin = self.p.joint_state_range_margin
        if any(v < self.joint_min - margin or v > self.joint_max + margin
               for v in r.positions):
            self.c.joint_states_out_of_range += 1
            return None
        if self.measured_time is not None and r.time <= self.measured_time:
            self.c.feedback_stale_time += 1
            return None
        self.measured, self.measured_time = r.positions, r.time
        if self.servo_fault:
            self.c.joint_states_withheld_servo_fault += 1
            return None
        self.c.joint_states_passed += 1
        return FeedbackOut(r.positions, r.velocities, round(r.time * 1e6), now)

    def _servos_status(self, now: float) -> Status:
        """The ``servos`` diagnostics: backend, bus state, faults, joints not answering."""
        vals: dict[str, Any] = {"backend": self.servos.name, "describe": self.servos.describe(),
                                "state": self.servo_state, "reason": self.servo_reason or "none",
                                "fault": self.servo_fault or "none",
                                "not_answering": " ".join(str(j + 1)
                                                          for j in sorted(self._servo_silent))
                                or "none"}
        r = self.servo_reading
        if r is not None:
            vals.update({f"bus_{k}": v for k, v in r.counters.items()})
        if self.servo_fault:
            return Status(ERROR, "servos", f"servo fault: {self.servo_fault}", vals)
        if self.servos.on_board_link:
            return Status(OK if self.link_up else STALE, "servos",
                          "on the link board" if self.link_up else "link down", vals)
        if r is None or not r.usable:
            return Status(ERROR, "servos", f"servo bus {self.servo_state}"
                          + (f": {self.servo_reason}" if self.servo_reason else ""), vals)
        if self._servo_silent:
            return Status(ERROR, "servos", f"joints {vals['not_answering']} not answering",
                          vals)
        if r.state != "running":
            return Status(WARN, "servos", f"servo bus {r.state}: {r.reason}", vals)
        return Status(OK, "servos", "servo bus running", vals)

    # ------------------------------------------------------------------ periodic
    def tick(self, now: float) -> list[Message]:
        """Watchdogs, heartbeat, timesync, keepalive, gripper retries, the joint rate limiter."""
        out: list[Message] = []
        self._update_link(now)
        if now >= self._next_hb:
            out.append(Heartbeat(ROLE_BRIDGE, FLAG_BRIDGE_ARMED if self.armed else 0))
            self._next_hb = max(self._next_hb + self.p.heartbeat_period, now)
        if now >= self._next_sync:
            out.append(TimeSync(remote_ns=0, origin_ns=max(1, int(now * 1e9))))
            self._next_sync = max(self._next_sync + self.p.timesync_period, now)
        self._check_thrust_timeout(now)
        out.extend(self._motor_out(now, force=False))
        out.extend(self._gripper_tick(now))
        setpoint = self._servo_setpoint(now)
        if now >= self._next_joint:
            self._next_joint = max(self._next_joint + 1.0 / self.p.joint_command_rate, now)
            if setpoint is not None and (self.link_up or not self.servos.on_board_link):
                out.extend(self.servos.command(now, tuple(setpoint.tolist())))
                self.c.joint_commands_sent += 1
        return out

    def _servo_setpoint(self, now: float) -> np.ndarray | None:
        """The servo setpoint at ``now``: along the path, but held where it is (counted, one
        event) while the servos' link is silent: no accepted joint feedback and, for servos on
        the board link, no board message at all for ``servo_hold_after``. The commands are lost
        then too and the servos stand where the last one reached them; with feedback back the
        path goes on from the measured angles, so they do not cut straight to where a moving
        setpoint would be. (Feedback alone lost, the board still talking: the servos get the
        commands and the path goes on.)"""
        hold = self.p.servo_hold_after
        fed = self.measured_time is not None and now - self.measured_time <= hold
        silent = not fed and (not self.servos.on_board_link or self.board_rx_time is None
                              or now - self.board_rx_time > hold)
        if not silent:
            if self.servo_held_since is not None and fed:
                lo, hi = self._target_bounds()
                self._path.resume(np.clip(np.asarray(self.measured, dtype=float), lo, hi), now)
                self._event(now, "info", f"joint feedback back after "
                                         f"{now - self.servo_held_since:.2f} s: the servo path "
                                         f"goes on from the measured angles")
                self.servo_held_since = None
            return self._path.advance(now)
        if self.servo_held_since is None and self._path.setpoint is not None:
            self.servo_held_since = now
            self.c.servo_holds += 1
            self._event(now, "warn", f"servo link silent for servo_hold_after {hold:g} s (no "
                                     f"joint feedback): servo setpoint held "
                                     f"({self._path.queued} targets queued)")
        return self._path.hold(now)

    def _check_thrust_timeout(self, now: float) -> None:
        """Once per stop of the armed thrust stream (``thrust_timeout`` without
        ``rotor_thrusts``): the safe command, or, while the last thrusts carried the robot (at
        least :data:`AIRBORNE_FRACTION` of its weight), no motor command at all
        (:attr:`handover`): the safe command would keep the boards' watchdog fed and stop the
        motors in the air; without commands the boards' failsafe descent lands the robot."""
        if not (self._thrust_fresh and now - self._thrust_time > self.p.thrust_timeout):
            return
        self._thrust_fresh = False
        if not self.armed:
            return
        self.c.thrust_timeouts += 1
        if not self._airborne():
            self._timeout_pending = True
            return
        carried = sum(self._thrust or ())  # (for the event)
        self.handover = True
        self.c.thrust_timeout_handovers += 1
        self._event(now, "warn", f"no rotor_thrusts for thrust_timeout {self.p.thrust_timeout:g} "
                                 f"s while the rotors carried the robot ({carried:.0f} N of its "
                                 f"{self._weight:.0f} N weight): motor commands stopped, the "
                                 f"boards' failsafe descent lands it")

    # ------------------------------------------------------------------ state
    def _airborne(self) -> bool:
        """The last accepted thrusts carry at least :data:`AIRBORNE_FRACTION` of the weight."""
        return sum(self._thrust or ()) >= AIRBORNE_FRACTION * self._weight

    def thrust_fresh(self, now: float) -> bool:
        return (self._thrust is not None
                and sample_age(now, self._thrust_time) <= self.p.thrust_timeout)

    def motor_command(self, now: float) -> tuple[float, ...] | None:
        """The command the motors should get now, or None while the link is down or the
        boards' failsafe has the motors (:attr:`handover`)."""
        if not self.link_up or self.handover:
            return None
        safe = (self.p.safe_command,) * self.n
        if not self.armed or not self.thrust_fresh(now):
            return safe
        if self.board_flags is None or not self.board_flags & FLAG_ESC_ARMED:
            return safe
        thrust, curve = self._thrust, self.curve
        last = self._cmd_of
        if last[0] is thrust and last[1] is curve:  # the same setpoint: its commands (a tick)
            return last[2]
        cmd = curve.commands(thrust)  # type: ignore[arg-type]
        self._cmd_of = (thrust, curve, cmd)
        return cmd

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
        return self.motors.command(now, cmd)

    def _update_link(self, now: float) -> None:
        up = sample_age(now, self.board_hb_time) <= self.p.heartbeat_timeout
        if up and not self.link_up:
            self.c.link_ups += 1
            if self.link_down_at is None:
                self._event(now, "info", "board link up")
            else:
                self._event(now, "info", f"board link back after "
                                         f"{now - self.link_down_at:.1f} s down")
        elif self.link_up and not up:
            self.c.link_losses += 1
            self.link_down_at = now
            grip = "" if self.gripper_states is None else \
                f"; the board keeps its grippers at {list(self.gripper_states)}"
            self._event(now, "warn", f"board link lost: no board heartbeat for "
                                     f"{self.p.heartbeat_timeout:g} s; motor and joint "
                                     f"commands stopped{grip}")
        self.link_up = up

    @property
    def setpoint(self) -> np.ndarray | None:
        """The rate-limited joint target last computed (rad)."""
        sp = self._path.setpoint
        return None if sp is None else sp.copy()

    def joint_states_fresh(self, now: float) -> bool:
        link = self.link_up if self.servos.on_board_link else \
            self.servo_reading is not None and self.servo_reading.usable
        return (link and self.measured_time is not None
                and sample_age(now, self.measured_time) <= self.p.joint_state_stale_after)

    # ------------------------------------------------------------------ diagnostics
    def diagnostics(self, now: float, stats: CodecStats, tx_errors: int, rx_rate: float,
                    tx_rate: float, transport: str) -> list[Status]:
        """Statuses: link, commands, joint_states, servos, grippers, imu, motor k."""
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
            link = Status(ERROR, "link", "board heartbeat lost" if hb_age is not None
                          else "no board heartbeat yet", link_vals)
        elif (stats.dropped, stats.seq_gaps) != self._last_errors:
            msg = (f"link up, {stats.dropped - self._last_errors[0]} frames dropped and "
                   f"{stats.seq_gaps - self._last_errors[1]} missing since the last report")
            link = Status(WARN, "link", msg, link_vals)
        else:
            link = Status(OK, "link", "link up", link_vals)
        cmd = self.motor_command(now)
        fresh = self.thrust_fresh(now)
        cmd_vals: dict[str, Any] = {
            "armed": self.armed, "thrust_fresh": fresh,
            "esc_armed": bool(self.board_flags and self.board_flags & FLAG_ESC_ARMED),
            "board_watchdog_tripped": bool(self.board_flags
                                           and self.board_flags & FLAG_WATCHDOG_TRIPPED),
            "safe_command": self.p.safe_command,
            **vars(c),
            "joint_path_queued": self._path.queued, "joint_path_dropped": self._path.dropped,
            "joint_path_restarts": self._path.restarts,
            "last_refusal": self.last_refusal or "none",
            "command_source": self.lock.source.describe() if self.lock.source else "none",
            "thrust_source": (self.lock.thrust_source.describe()
                              if self.lock.thrust_source else "none"),
            "armed_refused_foreign": self.lock.armed_refused,
            "thrusts_refused_foreign": self.lock.thrusts_refused,
        }
        if self.handover and self.link_up:
            cmds = Status(ERROR, "commands", "no rotor_thrusts in flight: motor commands stopped, "
                                             "the boards' failsafe descends", cmd_vals)
        elif cmd is None:
            cmds = Status(ERROR, "commands", "commands stopped: link down", cmd_vals)
        elif not self.armed:
            cmds = Status(OK, "commands", "disarmed: motors safe", cmd_vals)
        elif not fresh:
            cmds = Status(WARN, "commands",
                          "no rotor_thrusts within thrust_timeout: motors safe", cmd_vals)
        else:
            cmds = Status(OK, "commands", "armed, thrust stream fresh", cmd_vals)
        if cmd is not None and self.lock.foreign and self.lock.source is not None:
            cmds = Status(WARN, "commands", self.lock.last_refusal or
                          f"other publishers of flight_controller/armed refused: following "
                          f"{self.lock.source.describe()} only", cmd_vals)
        age = None if self.measured_time is None else now - self.measured_time
        js_vals: dict[str, Any] = {"age_s": float(age) if age is not None else "never",
                                   "published": c.joint_states_passed,
                                   "withheld_link_down": c.joint_states_dropped_link_down,
                                   "refused_bad": c.joint_states_bad,
                                   "refused_out_of_range": c.joint_states_out_of_range,
                                   "refused_stale_board_time": c.feedback_stale_time}
        if self.joint_states_fresh(now):
            js = Status(OK, "joint_states", "fresh", js_vals)
        else:
            js = Status(STALE, "joint_states", "stale: no fresh board measurement", js_vals)
        self._last_errors = (stats.dropped, stats.seq_gaps)
        out = [link, cmds, js, self._servos_status(now), self._gripper_status(now),
               self._imu_status(now)]
        for i in range(self.n):
            vals: dict[str, Any] = {
                "command": float(self._last_cmd[i]) if self._last_cmd else "n/a"}
            if self.outputs is not None and i < len(self.outputs.outputs):
                vals["output"] = float(self.outputs.outputs[i])
            level, message = STALE, "no telemetry"
            if self.esc is not None and i < len(self.esc.rpm):
                vals.update(rpm=float(self.esc.rpm[i]), voltage_v=float(self.esc.voltage[i]),
                            current_a=float(self.esc.current[i]))
                level, message = (OK, "telemetry") if self.link_up else (STALE, "link down")
            out.append(Status(level, f"motor {i + 1}", message, vals))
        return out

    def _imu_status(self, now: float) -> Status:
        c = self.c
        vals: dict[str, Any] = {
            "age_s": float(now - self.imu_time) if self.imu_time is not None else "never",
            "received": c.imu_received, "published": c.imu_passed,
            "refused_bad": c.imu_bad, "refused_out_of_range": c.imu_out_of_range,
            "withheld_link_down": c.imu_dropped_link_down,
            "last_refusal": self.imu_refusal or "none",
        }
        if self.imu_time is None:
            return Status(OK, "imu", "no IMU samples from the board (none fitted?)", vals)
        if sample_age(now, self.imu_time) > self.p.imu_stale_after or not self.link_up:
            return Status(STALE, "imu", "stale: no fresh IMU sample", vals)
        return Status(OK, "imu", "fresh", vals)

    def _gripper_status(self, now: float) -> Status:
        states = self.gripper_states
        pending = self._grip_pending
        vals: dict[str, Any] = {
            "state": "never reported" if states is None else " ".join(map(str, states)),
            "state_age_s": float(now - self.gripper_time) if self.gripper_time is not None
            else "never",
            "board_command_id": self.gripper_command_id,
            "pending": "none" if pending is None else
            f"{pending.command_id}: {' '.join(map(str, pending.on))}",
            "last_latency_ms": float(self.gripper_latency * 1e3)
            if self.gripper_latency is not None else "n/a",
            "holding": 0 if states is None else sum(s == GRIPPER_HOLDING for s in states),
        }
        for k in ("gripper_requests", "gripper_requests_refused", "gripper_commands_sent",
                  "gripper_commands_confirmed", "gripper_commands_unconfirmed",
                  "gripper_states_received", "gripper_states_bad"):
            vals[k] = getattr(self.c, k)
        if states is None:
            return Status(STALE, "grippers", "no gripper state from the board yet", vals)
        if not self.link_up:
            return Status(WARN, "grippers", f"link down: the board keeps its last gripper "
                                            f"state {list(states)}", vals)
        if pending is not None and now - self._grip_issued > 0.1:
            return Status(WARN, "grippers", "gripper command not confirmed yet", vals)
        return Status(OK, "grippers", f"state {list(states)}", vals)


class BridgeRunner:
    """A :class:`BridgeCore` on a transport: a reader thread (board → ``on_feedback`` /
    ``on_grippers`` / ``on_imu``) and a tick thread at ``command_rate``; thread-safe entry
    points for the node's callbacks, ``on_event`` for the core's events.

    Clocks: ``clock`` gives the core's time (the node passes the ROS node clock, so
    ``use_sim_time`` drives the watchdogs); ``pace`` (monotonic, wall) only paces the tick thread
    and the reads, which are real I/O and wall-clock by nature. Nothing here calls a clock
    directly.
    """

    def __init__(self, core: BridgeCore, transport: Any,
                 on_feedback: Callable[[FeedbackOut], None] | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 on_grippers: Callable[[GripperOut], None] | None = None,
                 on_event: Callable[[BridgeEvent], None] | None = None,
                 pace: Callable[[], float] = time.monotonic,
                 on_imu: Callable[[ImuOut], None] | None = None,
                 on_battery: Callable[[BatteryOut], None] | None = None) -> None:
        self.core, self.transport, self.clock, self.pace = core, transport, clock, pace
        self.on_feedback, self.on_grippers, self.on_event = on_feedback, on_grippers, on_event
        self.on_imu, self.on_battery = on_imu, on_battery
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._rx_meter, self._tx_meter = RateMeter(), RateMeter()
        self.feedback_errors = 0

    def start(self) -> None:
        loops = [(self._read_loop, "bridge-rx"), (self._tick_loop, "bridge-tick")]
        if not self.core.servos.on_board_link:
            loops.append((self._servo_loop, "bridge-servos"))
        for target, name in loops:
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        self.transport.close()
        self.core.backends.close()

    def _send(self, msgs: list[Message]) -> None:
        for m in msgs:
            self.transport.send(m)

    def thrusts(self, values: Sequence[float], sender: Endpoint | None = None) -> None:
        with self._lock:
            self._send(self.core.on_thrusts(values, self.clock(), sender))
            events = self.core.take_events()
        self._emit(events)

    def graph(self, publishers: Sequence[Endpoint]) -> None:
        with self._lock:
            self._send(self.core.graph(self.clock(), publishers))
            events = self.core.take_events()
        self._emit(events)

    def joint_targets(self, names: Sequence[str], positions: Sequence[float]) -> bool:
        with self._lock:
            return self.core.on_joint_targets(names, positions, self.clock())

    def set_armed(self, armed: bool, sender: Endpoint | None = None) -> None:
        with self._lock:
            self._send(self.core.set_armed(armed, self.clock(), sender))
            events = self.core.take_events()
        self._emit(events)

    def set_grippers(self, on: bool) -> GripperReply:
        with self._lock:
            reply = self.core.set_grippers(on, self.clock())
            self._send(reply.messages)
            return reply

    def command_grippers(self, values: Sequence[int]) -> GripperReply:
        with self._lock:
            reply = self.core.command_grippers(values, self.clock())
            self._send(reply.messages)
            return reply

    def tick(self) -> None:
        with self._lock:
            self._send(self.core.tick(self.clock()))
            events = self.core.take_events()
        self._emit(events)

    def _emit(self, events: list[BridgeEvent]) -> None:
        if self.on_event is None:
            return
        for e in events:
            try:
                self.on_event(e)
            except Exception:  # noqa: BLE001 - e.g. logging during shutdown
                self.feedback_errors += 1

    def diagnostics(self) -> list[Status]:
        with self._lock:
            now, wall = self.clock(), self.pace()
            st = self.transport.stats
            return self.core.diagnostics(now, st, self.transport.tx_errors,
                                         self._rx_meter.rate(wall, st.rx_frames),
                                         self._tx_meter.rate(wall, st.tx_frames),
                                         self.transport.describe())

    def _read_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msgs = self.transport.receive(0.05)
            except Exception:  # noqa: BLE001 - a link failure must not kill the reader
                self._stop.wait(0.05)
                continue
            for m in msgs:
                with self._lock:
                    out, replies = self.core.on_message(m, self.clock())
                    self._send(replies)
                    events = self.core.take_events()
                self._emit(events)
                callback = (self.on_feedback if isinstance(out, FeedbackOut)
                            else self.on_grippers if isinstance(out, GripperOut)
                            else self.on_imu if isinstance(out, ImuOut)
                            else self.on_battery if isinstance(out, BatteryOut) else None)
                if out is not None and callback is not None:
                    try:
                        callback(out)
                    except Exception:  # noqa: BLE001 - e.g. publishing during shutdown
                        self.feedback_errors += 1

    def servo_cycle(self) -> None:
        """One cycle of a servo backend with its own bus: the bus I/O outside the lock, the
        reading into the core under it, a fresh measurement to ``on_feedback``."""
        with self._lock:
            armed = self.core.armed
        reading = self.core.servos.cycle(self.clock(), armed)
        if reading is None:
            return
        with self._lock:
            out = self.core.on_servo_reading(reading, self.clock())
            events = self.core.take_events()
        self._emit(events)
        if out is not None and self.on_feedback is not None:
            try:
                self.on_feedback(out)
            except Exception:  # noqa: BLE001 - e.g. publishing during shutdown
                self.feedback_errors += 1

    def _servo_loop(self) -> None:
        period = 1.0 / self.core.p.joint_command_rate
        next_t = self.pace()
        while not self._stop.is_set():
            try:
                self.servo_cycle()
            except Exception as exc:  # noqa: BLE001 - a bus failure must not kill the loop
                self.feedback_errors += 1
                self._emit([BridgeEvent(self.clock(), "warn", f"servo cycle failed: {exc}")])
            next_t += period
            delay = next_t - self.pace()
            if delay < -5 * period:
                next_t = self.pace()
                delay = 0.0
            self._stop.wait(max(0.0, delay))

    def _tick_loop(self) -> None:
        period = 1.0 / self.core.p.command_rate
        next_t = self.pace()
        while not self._stop.is_set():
            self.tick()
            next_t += period
            delay = next_t - self.pace()
            if delay < -5 * period:  # fell far behind (stall): do not burst to catch up
                next_t = self.pace()
                delay = 0.0
            self._stop.wait(max(0.0, delay))
