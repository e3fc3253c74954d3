"""Hardware backends behind the bridge's gates: servo buses, motor outputs, grippers.

The bridge core (:class:`~halo_ros.hardware.bridge.BridgeCore`) keeps every gate in front of
every backend: the joint-target gate (finite, in range, closed ring, no jump), the joint path,
the thrust curve and clamps, arming, the thrust timeout, link supervision, MAVLink signing and
the single-controller lock. A backend only ever receives what passed them, and its feedback
goes through the core's checks (finite, in range, increasing time) before anything is
published. Three functions, each chosen by a bridge parameter (a name in a registry below):

- servos (``servo_backend``, :data:`SERVO_BACKENDS`): joint targets in (rad, joint order, the
  core's setpoint); positions (rad), velocities (rad/s) and faults out (:class:`ServoBackend`,
  :class:`ServoReading`);
- motors (``motor_backend``, :data:`MOTOR_BACKENDS`): ESC commands in ([0, 1] per rotor, after
  the thrust curve and every gate); the arming state comes back from the hardware, and the
  watchdog contract holds: the hardware stops the motors within ``command_timeout`` s of the
  last valid command whatever the computer does (:class:`MotorBackend`);
- grippers (``gripper_backend``, :data:`GRIPPER_BACKENDS`): magnets on/off in (numbered
  commands, repeated by the core until confirmed); the state (0 off, 1 on, 2 holding) comes
  back (:class:`GripperBackend`).

Several run at once: e.g. Dynamixel servos on their own bus and the link board for the ESCs
and the magnets. A backend on the board link (``on_board_link``) turns its inputs into board
messages that the bridge sends on its transport, and its feedback arrives as board messages
(the core checks them); any other backend does its own I/O in ``cycle``, which the bridge
calls from its own thread (the node) or from the lock-step loop, never under the core's lock.

Adding a backend: one module in this package with a factory ``(BackendContext) -> backend``,
and one entry in the registry of its function.

Modules:

- ``halo_board``: the project's link boards over MAVLink 2 or the serial protocol (servos,
  motors and grippers).
- ``dynamixel``: Dynamixel X-series servos on a Protocol 2.0 bus
  (:class:`~halo_ros.hardware.dynamixel.DynamixelBus`).

May import: ``halo_ros.core`` and ``halo_ros.hardware`` (never the bridge, which imports this);
no rclpy, no clock.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from halo_ros.core.config import ConfigError, RobotParams
from halo_ros.hardware.protocols.messages import GripperCommand, Message

#: Servo bus states (the Dynamixel driver's; a board-link bus is "running" while the link is up).
RUNNING, WAITING = "running", "waiting"


@dataclass(frozen=True)
class ServoReading:
    """One cycle of a servo backend at ``time`` (s, the core's time), joint order.

    ``positions`` rad, ``velocities`` rad/s (the last good values; nan before the first);
    ``fresh``: read in this cycle; ``faults``: per joint '' or the one-line reason of a
    hardware fault; ``answering``: False after the backend's missed-reply limit; ``state``:
    the bus (``running``: torque on; ``waiting``: read, torque off; anything else: not usable)
    with ``reason``; ``counters``: the backend's own counters for the diagnostics."""

    time: float
    state: str
    reason: str
    positions: tuple[float, ...]
    velocities: tuple[float, ...]
    fresh: tuple[bool, ...]
    faults: tuple[str, ...]
    answering: tuple[bool, ...]
    counters: Mapping[str, int] = field(default_factory=dict)

    @property
    def usable(self) -> bool:
        """The bus is up (torque on, or read with torque off)."""
        return self.state in (RUNNING, WAITING)


@runtime_checkable
class ServoBackend(Protocol):
    """The joints' servos. ``command`` gets the core's setpoint (rad, joint order, after every
    gate) and returns board messages to send (empty for a backend with its own I/O);
    ``cycle(now, armed)`` runs one bus cycle with the latest setpoint and returns the reading
    (None for a board-link backend: its readings arrive as board ``JointState``)."""

    name: str
    on_board_link: bool

    def command(self, now: float, targets: tuple[float, ...]) -> list[Message]: ...

    def cycle(self, now: float, armed: bool) -> ServoReading | None: ...

    def describe(self) -> str: ...

    def close(self) -> None: ...


@runtime_checkable
class MotorBackend(Protocol):
    """The ESCs. ``command`` gets the commands in [0, 1] (rotor order) the core decided (the
    safe command while disarmed or on a timeout) and returns board messages to send.
    ``command_timeout`` (s): the hardware's watchdog stops the motors this long after the last
    valid command, whatever the computer does (the core's keepalive must be shorter)."""

    name: str
    on_board_link: bool
    command_timeout: float

    def command(self, now: float, commands: tuple[float, ...]) -> list[Message]: ...


@runtime_checkable
class GripperBackend(Protocol):
    """The magnets. ``command`` gets a numbered command (the core repeats it, same number,
    until a state echoes it) and returns board messages to send; the state comes back as
    board ``GripperState`` (0 off, 1 on, 2 holding)."""

    name: str
    on_board_link: bool

    def command(self, now: float, cmd: GripperCommand) -> list[Message]: ...


@dataclass(frozen=True)
class BackendContext:
    """What a backend factory gets: the bridge's parameters (``params``, a
    :class:`~halo_ros.hardware.bridge.BridgeParams`), the robot, the config file's sections
    (``sections``: name -> values, e.g. ``dynamixel``) and an injected port for a bus
    (``port``: e.g. the in-process SDK port of a lock-step run; None: the real device)."""

    params: Any
    robot: RobotParams
    sections: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    port: Any = None


ServoFactory = Callable[[BackendContext], ServoBackend]
MotorFactory = Callable[[BackendContext], MotorBackend]
GripperFactory = Callable[[BackendContext], GripperBackend]


def _dynamixel_servos(ctx: BackendContext) -> ServoBackend:
    # at bridge start-up only; the backend module imports this registry
    from halo_ros.hardware.backends.dynamixel import dynamixel_servos  # import ok

    return dynamixel_servos(ctx)


def _board(kind: str) -> Callable[[BackendContext], Any]:
    def make(ctx: BackendContext) -> Any:
        # at bridge start-up only; the backend module imports this registry
        from halo_ros.hardware.backends import halo_board  # import ok

        return getattr(halo_board, kind)(ctx)
    make.__name__ = f"halo_board_{kind}"
    return make


#: Servo backend name -> factory (``hardware_bridge.servo_backend``).
SERVO_BACKENDS: dict[str, ServoFactory] = {
    "halo_board": _board("servos"),
    "dynamixel": _dynamixel_servos,
}
#: Motor backend name -> factory (``hardware_bridge.motor_backend``).
MOTOR_BACKENDS: dict[str, MotorFactory] = {
    "halo_board": _board("motors"),
}
#: Gripper backend name -> factory (``hardware_bridge.gripper_backend``).
GRIPPER_BACKENDS: dict[str, GripperFactory] = {
    "halo_board": _board("grippers"),
}
#: Function -> (its bridge parameter, its registry).
REGISTRIES: dict[str, tuple[str, Mapping[str, Callable[[BackendContext], Any]]]] = {
    "servos": ("servo_backend", SERVO_BACKENDS),
    "motors": ("motor_backend", MOTOR_BACKENDS),
    "grippers": ("gripper_backend", GRIPPER_BACKENDS),
}


@dataclass
class Backends:
    """The backends of one bridge, one per function."""

    servos: ServoBackend
    motors: MotorBackend
    grippers: GripperBackend

    @property
    def on_board_link(self) -> bool:
        """Does any function use the board link (so its heartbeat is supervised)?"""
        return any(b.on_board_link for b in (self.servos, self.motors, self.grippers))

    def names(self) -> dict[str, str]:
        return {"servos": self.servos.name, "motors": self.motors.name,
                "grippers": self.grippers.name}

    def close(self) -> None:
        self.servos.close()


def make_backends(params: Any, robot: RobotParams,
                  sections: Mapping[str, Mapping[str, Any]] | None = None,
                  port: Any = None) -> Backends:
    """The backends named by ``params`` (``servo_backend``, ``motor_backend``,
    ``gripper_backend``), built by their registries' factories. ConfigError on an unknown
    name or when a factory refuses (e.g. its parameters)."""
    ctx = BackendContext(params, robot, dict(sections or {}), port)
    built: dict[str, Any] = {}
    for function, (pname, registry) in REGISTRIES.items():
        name = getattr(params, pname)
        if name not in registry:
            raise ConfigError(f"hardware_bridge.{pname}: unknown backend {name!r} (known: "
                              f"{', '.join(registry)})")
        built[function] = registry[name](ctx)
    return Backends(**built)


def backend_names(function: str) -> tuple[str, ...]:
    """The backend names of ``function`` (``servos`` / ``motors`` / ``grippers``)."""
    return tuple(REGISTRIES[function][1])


def joint_tuple(values: Sequence[float]) -> tuple[float, ...]:
    """Python floats of a joint vector."""
    return tuple(float(v) for v in values)
