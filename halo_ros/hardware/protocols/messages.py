"""The messages the bridge and the boards exchange, independent of the wire protocol.

Both codecs (:mod:`.mavlink` and :mod:`.serialframe`) encode
exactly these dataclasses, so the bridge, the emulator and the tests never see protocol details.
Arrays are in link / joint order (index 0 = link 1 / joint 1). Units: rad, rad/s, rpm, V, A;
motor commands are normalised ESC throttle in 0 … 1 (0 = safe / stopped).
"""

from __future__ import annotations

from dataclasses import dataclass

#: Heartbeat roles.
ROLE_BRIDGE = 0
ROLE_BOARD = 1

#: Board state bits (HALO_BOARD_FLAGS in halo.xml; same bits in the serial protocol).
FLAG_ESC_ARMED = 1
FLAG_WATCHDOG_TRIPPED = 2
FLAG_SERVO_FAULT = 4
#: Bridge heartbeat bit: the bridge follows an armed flight controller.
FLAG_BRIDGE_ARMED = 1

#: Most actuators one message carries (MAVLink arrays are float[8]; serial uses the same limit).
MAX_ACTUATORS = 8
#: Most grippers one message carries (MAVLink arrays are uint8_t[16]; serial: the same limit).
MAX_GRIPPERS = 16

#: Gripper states reported by the board (``GripperState.states``).
GRIPPER_OFF = 0
GRIPPER_ON = 1
GRIPPER_HOLDING = 2


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """1 Hz liveness message, both directions. ``flags``: FLAG_* bits of the sender."""

    role: int
    flags: int = 0


@dataclass(frozen=True, slots=True)
class MotorCommand:
    """Normalised ESC commands (0 … 1) for every rotor, rotor 1 first (bridge → board)."""

    commands: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class JointTargets:
    """Servo position targets in rad, joint 1 first (bridge → board)."""

    positions: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class JointState:
    """Measured joint angles (rad) and rates (rad/s); ``time_us``: board time (board → bridge)."""

    time_us: int
    positions: tuple[float, ...]
    velocities: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class ActuatorOutputs:
    """The motor commands the ESCs are actually applying (0 … 1) (board → bridge)."""

    time_us: int
    outputs: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class EscTelemetry:
    """Per-rotor ESC telemetry: speed rpm, input voltage V, current A (board → bridge)."""

    time_us: int
    rpm: tuple[float, ...]
    voltage: tuple[float, ...]
    current: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class BoardStatus:
    """Board state bits (FLAG_*) and counters (board → bridge)."""

    time_us: int
    flags: int
    commands_accepted: int
    commands_rejected: int
    rx_errors: int
    watchdog_trips: int


@dataclass(frozen=True, slots=True)
class TimeSync:
    """Round-trip probe. Request: ``remote_ns == 0``, ``origin_ns`` = sender clock (ns).

    Reply: ``origin_ns`` echoed unchanged, ``remote_ns`` = the replier's clock (ns, > 0).
    """

    remote_ns: int
    origin_ns: int

    @property
    def is_request(self) -> bool:
        return self.remote_ns == 0


@dataclass(frozen=True, slots=True)
class GripperCommand:
    """Magnet gripper switches, gripper 1 first: 1 on, 0 off (bridge → board).

    ``command_id`` (u32, > 0) numbers the commands of one bridge run: the board applies a
    command only when its id differs from the last one applied (a retransmission of the same
    command is idempotent) and echoes the id in :class:`GripperState`.
    """

    command_id: int
    on: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class GripperState:
    """Per gripper: 0 off, 1 on, 2 on and holding (contact/current sense); ``time_us``: board
    time; ``command_id``: the last gripper command applied (0 = none yet) (board → bridge)."""

    time_us: int
    command_id: int
    states: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One inertial measurement of the board's IMU (board → bridge): ``time_us`` board time of
    the sample (µs since boot); ``gyro`` angular rate (rad/s) and ``accel`` specific force
    (m/s², reads +g on z at rest level), both in body axes x forward, y left, z up (FLU, the
    ``base_link`` axes the IMU is mounted in)."""

    time_us: int
    gyro: tuple[float, float, float]
    accel: tuple[float, float, float]


Message = (Heartbeat | MotorCommand | JointTargets | JointState | ActuatorOutputs | EscTelemetry
           | BoardStatus | TimeSync | GripperCommand | GripperState | ImuSample)
