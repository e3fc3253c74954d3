"""Dynamixel servos as the bridge's servo backend (``DynamixelBus``).

Parameters: the ``dynamixel`` section of ``BackendContext.sections`` (``DynamixelParams``:
port, ids, offsets, signs, models, baud, ...): the config file's, or in the node its
``dynamixel.*`` ROS parameters (declared from that section). A bad section (unknown model,
duplicated id, wrong count) is refused when the bridge starts (ConfigError). An id that does
not answer, or answers as another model, is refused by the bus at start-up (state
``refused`` with the reason, retried every ``reopen_period``): nothing moves.

``command`` keeps the core's setpoint; ``cycle`` runs one bus cycle (sync write of the goals,
sync read of the feedback, the torque rule) and returns a :class:`~halo_ros.hardware.backends.
ServoReading`; its first call puts the calling thread (the bridge's ``bridge-servos``) under
SCHED_FIFO when ``realtime_priority`` > 0 (a refusal is in that reading's reason). A port
injected by the caller (``BackendContext.port``, e.g. the emulator's in-process port on virtual
time) replaces the SDK's ``PortHandler``.
"""

from __future__ import annotations

from dataclasses import asdict, replace
from typing import Any

from halo_ros.hardware.backends import BackendContext, ServoReading
from halo_ros.hardware.dynamixel import (
    DynamixelBus,
    DynamixelFeedback,
    DynamixelParams,
    set_thread_realtime,
)
from halo_ros.hardware.protocols.messages import Message

NAME = "dynamixel"
#: The config file's section of the servo bus.
SECTION = "dynamixel"


def dynamixel_params(ctx: BackendContext) -> DynamixelParams:
    """The bus parameters: the ``dynamixel`` section, validated for the robot."""
    return DynamixelParams.from_values(ctx.robot, ctx.sections.get(SECTION, {}))


def reading_of(fb: DynamixelFeedback) -> ServoReading:
    """A :class:`ServoReading` of the driver's feedback."""
    return ServoReading(
        time=fb.time, state=fb.state, reason=fb.reason,
        positions=tuple(fb.position.tolist()), velocities=tuple(fb.velocity.tolist()),
        fresh=tuple(bool(v) for v in fb.fresh),
        faults=tuple(r if f else "" for f, r in zip(fb.fault, fb.fault_reason, strict=True)),
        answering=tuple(bool(v) for v in fb.answering), counters=asdict(fb.counters))


class DynamixelServos:
    """The joints' Dynamixel bus (module docstring). Not thread-safe beyond ``command`` (an
    atomic store) racing one ``cycle`` caller."""

    name = NAME
    on_board_link = False

    def __init__(self, params: DynamixelParams, port: Any = None) -> None:
        self.p = params
        self.bus = DynamixelBus(params, port)
        self._targets: tuple[float, ...] | None = None
        self.last: DynamixelFeedback | None = None
        #: '' or why the cycling thread's SCHED_FIFO was refused (None: not applied yet)
        self.realtime_refused: str | None = None

    def command(self, now: float, targets: tuple[float, ...]) -> list[Message]:
        self._targets = targets
        return []

    def cycle(self, now: float, armed: bool) -> ServoReading:
        first = self.realtime_refused is None
        if first:
            self.realtime_refused = set_thread_realtime(self.p.realtime_priority)
        fb = self.bus.step(now, self._targets, armed)
        self.last = fb
        reading = reading_of(fb)
        if first and self.realtime_refused:
            reading = replace(reading, reason="; ".join(
                r for r in (reading.reason, self.realtime_refused) if r))
        return reading

    def describe(self) -> str:
        rt = f", SCHED_FIFO {self.p.realtime_priority}" if self.p.realtime_priority else ""
        return (f"Dynamixel bus {self.p.port} at {self.p.baud} baud, ids "
                f"{list(self.bus.ids)}{rt}")

    def close(self) -> None:
        self.bus.close()


def dynamixel_servos(ctx: BackendContext) -> DynamixelServos:
    return DynamixelServos(dynamixel_params(ctx), ctx.port)
