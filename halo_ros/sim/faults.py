"""Injected faults: which fault strikes when, as a pure schedule queried with the time.

The ``simulator`` parameters ``fault_*`` are flat lists of tuples, several faults per list, times
in s of simulated time since the simulator's start (the world's and the emulated boards' clock):

- ``fault_rotor_loss`` ``[t, rotor, gain, ...]``: from ``t`` the plant's rotor ``rotor``
  (1-based, link order) gives only ``gain`` (0 ... 1) of its commanded thrust (several faults on
  one rotor: the lowest gain of those struck);
- ``fault_servo_stuck`` ``[t, joint, ...]``: from ``t`` servo ``joint`` (1-based) holds the angle
  it has at ``t``, whatever it is told;
- ``fault_odom_loss`` ``[t, duration, ...]``: no motion-capture sample is captured in
  [t, t + duration) (duration 0 = for good); the ground truth goes on;
- ``fault_feedback_loss`` ``[t, duration, ...]``: the boards send no joint feedback
  (JointState); they still obey the commands;
- ``fault_link_loss`` ``[t, duration, ...]``: the board link is silent both ways: the boards
  receive nothing (the frames are lost) and send nothing, as if the bridge had died. Their
  command watchdog then starts the failsafe descent (:mod:`halo_ros.sim.board_failsafe`).

:class:`FaultSchedule` parses and checks them (:meth:`FaultSchedule.from_values`) and answers
"what is in effect at ``now``"; :class:`~halo_ros.sim.world.SimWorld` applies the plant and mocap
faults, :class:`~halo_ros.sim.emulator.BoardEmulator` the feedback and link ones, both from the
same schedule, so a lock-step run and a DDS run see the same faults at the same simulated times.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from halo_ros.core.params import ConfigError

ROTOR_LOSS = "rotor_loss"
SERVO_STUCK = "servo_stuck"
ODOM_LOSS = "odom_loss"
FEEDBACK_LOSS = "feedback_loss"
LINK_LOSS = "link_loss"
#: Fault kind -> the tuple's fields (after ``t``), in parameter order.
FIELDS: dict[str, tuple[str, ...]] = {
    ROTOR_LOSS: ("t", "rotor", "gain"),
    SERVO_STUCK: ("t", "joint"),
    ODOM_LOSS: ("t", "duration"),
    FEEDBACK_LOSS: ("t", "duration"),
    LINK_LOSS: ("t", "duration"),
}
#: The ``simulator`` parameter of each kind.
PARAMS: dict[str, str] = {k: f"fault_{k}" for k in FIELDS}
#: The outage kinds (a duration; 0 = for good).
OUTAGES = (ODOM_LOSS, FEEDBACK_LOSS, LINK_LOSS)


@dataclass(frozen=True)
class Fault:
    """One injected fault: ``kind``, strike time ``t`` s, ``index`` (rotor or joint, 1-based; 0
    for outages), remaining ``gain`` (rotor loss), ``duration`` s (outages; 0 = for good)."""

    kind: str
    t: float
    index: int = 0
    gain: float = 0.0
    duration: float = 0.0

    @property
    def end(self) -> float:
        """When it stops, s (inf: for good; rotor and servo faults never stop)."""
        if self.kind in OUTAGES and self.duration > 0.0:
            return self.t + self.duration
        return math.inf

    @property
    def for_good(self) -> bool:
        return math.isinf(self.end)

    def active(self, now: float) -> bool:
        """In effect at ``now`` (s): t <= now < end."""
        return self.t <= now < self.end

    def describe(self) -> str:
        """One line: what and when (``rotor 3 at 12.00 s, gain 0.00``)."""
        if self.kind == ROTOR_LOSS:
            return f"rotor {self.index} loss at {self.t:.2f} s (gain {self.gain:.2f})"
        if self.kind == SERVO_STUCK:
            return f"servo {self.index} stuck at {self.t:.2f} s"
        what = {ODOM_LOSS: "odom loss", FEEDBACK_LOSS: "joint feedback loss",
                LINK_LOSS: "board link loss"}[self.kind]
        span = "for good" if self.for_good else f"for {self.duration:.2f} s"
        return f"{what} at {self.t:.2f} s {span}"


def _flat(values: Mapping[str, Any] | Any, name: str) -> list[float]:
    v = values.get(name, ()) if isinstance(values, Mapping) else getattr(values, name, ())
    return [float(x) for x in (v or ())]


def parse(kind: str, flat: Sequence[float], n: int | None = None) -> list[Fault]:
    """The faults of one ``fault_*`` list (ConfigError naming ``simulator.fault_*``): length a
    multiple of the tuple size, finite, times >= 0, indices whole and in 1..``n`` (any >= 1
    when ``n`` is None), gains in [0, 1], durations >= 0."""
    key = f"simulator.{PARAMS[kind]}"
    size = len(FIELDS[kind])
    flat = [float(x) for x in flat]
    if len(flat) % size:
        raise ConfigError(f"{key}: needs flat tuples [{', '.join(FIELDS[kind])}, ...], got "
                          f"{len(flat)} numbers")
    out = []
    for i in range(0, len(flat), size):
        row = dict(zip(FIELDS[kind], flat[i:i + size], strict=True))
        if not all(math.isfinite(x) for x in row.values()):
            raise ConfigError(f"{key}: entry {i // size + 1} is not finite: {flat[i:i + size]}")
        if row["t"] < 0.0:
            raise ConfigError(f"{key}: time {row['t']:g} s is negative")
        idx = 0
        for name in ("rotor", "joint"):
            if name in row:
                v = row[name]
                if v != int(v) or v < 1 or (n is not None and v > n):
                    rng = f"1..{n}" if n is not None else ">= 1"
                    raise ConfigError(f"{key}: {name} {v:g} is not in {rng} (1-based)")
                idx = int(v)
        gain = row.get("gain", 0.0)
        if not 0.0 <= gain <= 1.0:
            raise ConfigError(f"{key}: gain {gain:g} is not in [0, 1]")
        duration = row.get("duration", 0.0)
        if duration < 0.0:
            raise ConfigError(f"{key}: duration {duration:g} s is negative (0 = for good)")
        out.append(Fault(kind, row["t"], idx, gain, duration))
    return out


class FaultSchedule:
    """The faults of a run, queried with the simulated time ``now`` (s). No state: every query
    is a function of ``now``; :meth:`changes` lists when anything starts or stops."""

    def __init__(self, faults: Sequence[Fault] = (), n: int = 8) -> None:
        self.n = int(n)
        self.faults: tuple[Fault, ...] = tuple(sorted(faults, key=lambda f: (f.t, f.kind)))
        for f in self.faults:
            if f.kind in (ROTOR_LOSS, SERVO_STUCK) and not 1 <= f.index <= self.n:
                raise ConfigError(f"simulator.{PARAMS[f.kind]}: index {f.index} is not in "
                                  f"1..{self.n}")
        self._times = sorted({f.t for f in self.faults} |
                             {f.end for f in self.faults if math.isfinite(f.end)})
        #: kind -> ((t, end), ...) of its faults (the queries' intervals, computed once)
        self._spans: dict[str, tuple[tuple[float, float], ...]] = {
            kind: tuple((f.t, f.end) for f in self.faults if f.kind == kind) for kind in FIELDS}
        self._any = bool(self.faults)

    @classmethod
    def from_values(cls, values: Mapping[str, Any] | Any, n: int = 8) -> FaultSchedule:
        """From the ``fault_*`` entries of a mapping or of a SimulatorParams, for ``n``
        rotors and joints."""
        faults = [f for kind in FIELDS for f in parse(kind, _flat(values, PARAMS[kind]), n)]
        return cls(faults, n)

    def __bool__(self) -> bool:
        return self._any

    def __len__(self) -> int:
        return len(self.faults)

    def of(self, kind: str) -> tuple[Fault, ...]:
        return tuple(f for f in self.faults if f.kind == kind)

    def changes(self) -> list[float]:
        """Every time (s) at which a fault starts or stops, ascending."""
        return list(self._times)

    def next_change(self, now: float) -> float:
        """The first start or stop strictly after ``now`` (s); inf when none."""
        for t in self._times:
            if t > now:
                return t
        return math.inf

    def _active(self, kind: str, now: float) -> bool:
        for t, end in self._spans[kind]:  # Fault.active
            if t <= now < end:
                return True
        return False

    def rotor_gains(self, now: float) -> np.ndarray:
        """Remaining thrust fraction (n,) per rotor at ``now`` (1 = healthy)."""
        g = np.ones(self.n)
        for f in self.faults:
            if f.kind == ROTOR_LOSS and f.t <= now:
                g[f.index - 1] = min(g[f.index - 1], f.gain)
        return g

    def stuck_joints(self, now: float) -> np.ndarray:
        """Which servos (n,) bool are stuck at ``now``."""
        s = np.zeros(self.n, dtype=bool)
        for f in self.faults:
            if f.kind == SERVO_STUCK and f.t <= now:
                s[f.index - 1] = True
        return s

    def odom_lost(self, now: float) -> bool:
        return self._active(ODOM_LOSS, now)

    def feedback_lost(self, now: float) -> bool:
        return self._active(FEEDBACK_LOSS, now)

    def link_lost(self, now: float) -> bool:
        return self._active(LINK_LOSS, now)

    def events(self, after: float, until: float) -> list[tuple[float, str]]:
        """(time s, line) of each fault start and stop in (``after``, ``until``], in time
        order: what a run reports as it passes them."""
        out = []
        for f in self.faults:
            if after < f.t <= until:
                out.append((f.t, f"fault: {f.describe()}"))
            if after < f.end <= until:
                out.append((f.end, f"fault over: {f.describe()}"))
        return sorted(out, key=lambda e: e[0])

    def lines(self) -> list[str]:
        """One line per fault (:meth:`Fault.describe`), in time order."""
        return [f.describe() for f in self.faults]


#: No faults.
NO_FAULTS = FaultSchedule()
