"""The demo's mission script, without ROS: parameters, phases, setpoint trajectories, figures.

The demo (:mod:`halo_ros.nodes.demo`) flies the paper's two experiments (Sec. V) in one mission:

1. ``takeoff`` to ``hover_height`` (CoG, m) and ``hover``;
2. ``transform: <form> (k/N)`` through the key forms of the ``key_forms`` section
   (first = last), holding each ``key_form_hold`` s;
3. ``optimize form`` for the object outline (form_optimizer), ``transform: grasp form``,
   ``fly to object`` (CoG over the object's CoG, base heading from the optimiser), ``descend``
   to the grasp height, ``grasp`` (simulator/grasp), payload feed-forward on, ``lift``,
   ``hover with object`` (``object_hover`` s), ``put down`` (feed-forward off once the object
   rests), ``release``,
   ``return`` to the take-off point, ``land``, ``disarm``.

Setpoints move along minimum-jerk segments (position and yaw together) whose duration keeps
the peak speeds within ``cruise_speed`` / ``vertical_speed`` / ``yaw_rate``.

Figures, from :func:`halo_ros.tools.analysis.phase_table` of the recorded bag:

- transformation: over every ``transform…`` phase, max |CoG - target| <= 0.10 m and max
  |yaw error| <= 3 deg;
- hover with the object: max |z error| <= 0.02 m after ``hover_settle`` (5 s) into the phase,
  and stable: max |CoG - target| <= ``hover_max_position_error`` and max roll/pitch error
  <= ``hover_max_tilt`` over the whole phase, which lasts at least ``object_hover`` s;
- the mission completed (every phase ended within its timeout).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from halo_ros.core.config import ConfigError
from halo_ros.tools.analysis import PhaseStats

TAKEOFF = "takeoff"
HOVER = "hover"
TRANSFORM = "transform"
OPTIMIZE = "optimize form"
GRASP_FORM = "transform: grasp form"
FLY_TO_OBJECT = "fly to object"
DESCEND = "descend"
GRASP = "grasp"
LIFT = "lift"
HOVER_OBJECT = "hover with object"
PUT_DOWN = "put down"
RELEASE = "release"
RETURN = "return"
LAND = "land"
DISARM = "disarm"


def key_form_phase(name: str, k: int, total: int) -> str:
    """Phase name of the k-th (1-based) key-form transformation."""
    return f"{TRANSFORM}: {name} ({k}/{total})"


@dataclass(frozen=True)
class MissionParams:
    """The ``demo`` section of halo.yaml. m, s, rad; ``short_*`` replace their namesakes with
    ``--short``."""

    hover_height: float = 1.0  # m, CoG height of every hover
    cruise_speed: float = 0.4  # m/s, peak horizontal setpoint speed
    vertical_speed: float = 0.3  # m/s, peak vertical setpoint speed
    yaw_rate: float = 0.4  # rad/s, peak setpoint yaw rate
    settle: float = 2.0  # s held after each move
    key_form_hold: float = 1.0  # s held in each key form
    form_tolerance: float = 0.01  # rad, max |measured - goal| joint error = form reached
    grasp_position_tolerance: float = 0.015  # m, CoG xy error before asking for the grasp
    grasp_yaw_tolerance: float = 0.02  # rad
    grasp_retry: float = 5.0  # s during which a refused grasp is retried
    putdown_depth: float = 0.02  # m below the grasp height when putting the object down
    object_hover: float = 12.0  # s, hover with the object (>= 10 s)
    land_depth: float = 0.05  # m below the ground the landing setpoint ends
    landed_speed: float = 0.05  # m/s, below this (and near the ground) = landed
    phase_timeout: float = 60.0  # s, longest wait for a phase to complete
    startup_timeout: float = 60.0  # s, for every node to come up
    steady_time: float = 2.0  # s of odom + joint_states without a gap > steady_gap before arming
    steady_gap: float = 0.1  # s
    feed_forward: bool = True  # payload feed-forward while the object is grasped
    controller_input_timeout: float = 0.5  # s, flight_controller odom/joint timeouts in the demo
    planner_speed_fraction: float = 0.0  # transformation_planner speed_fraction (0 = its own)
    bridge_thrust_timeout: float = 0.3  # s, hardware_bridge thrust_timeout in the demo
    background_nice: float = 5.0  # niceness of the recorder, planner, optimizer and demo node
    # --short
    short_settle: float = 1.0
    short_key_form_hold: float = 0.3
    short_object_hover: float = 8.0
    # figures
    transform_max_position_error: float = 0.10  # m
    transform_max_yaw_error: float = math.radians(3.0)  # rad
    hover_settle: float = 5.0  # s into "hover with object" before the z figure counts
    hover_max_z_error: float = 0.02  # m
    hover_max_position_error: float = 0.10  # m, "stable"
    hover_max_tilt: float = math.radians(5.0)  # rad, roll/pitch error, "stable"

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "feed_forward":
                if not isinstance(v, bool):
                    raise ConfigError(f"demo.{f.name}: must be a bool, got {v!r}")
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0.0:
                raise ConfigError(f"demo.{f.name}: must be a finite number >= 0, got {v!r}")
        for name in ("cruise_speed", "vertical_speed", "yaw_rate", "hover_height",
                     "form_tolerance", "phase_timeout", "startup_timeout"):
            if getattr(self, name) <= 0.0:
                raise ConfigError(f"demo.{name}: must be > 0")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> MissionParams:
        """Build from the ``demo`` section; unknown keys raise ConfigError."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"demo.{unknown[0]}: unknown key (known: {', '.join(sorted(known))})")
        kw = {k: (bool(v) if k == "feed_forward" else float(v)) for k, v in values.items()}
        return cls(**kw)

    def shortened(self) -> MissionParams:
        """The ``--short`` variant: shorter holds and hover with the object."""
        return replace(self, settle=self.short_settle, key_form_hold=self.short_key_form_hold,
                       object_hover=self.short_object_hover)


# ---------------------------------------------------------------------------- setpoints
def wrap_angle(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


def min_jerk(s: float) -> float:
    """Minimum-jerk profile 10 s^3 - 15 s^4 + 6 s^5 on s in [0, 1] (clamped)."""
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


#: Peak of d/ds of the minimum-jerk profile.
MIN_JERK_PEAK = 1.875


@dataclass(frozen=True)
class Segment:
    """A minimum-jerk move of the CoG setpoint (world, m) and the base yaw (rad) starting at
    ``t0`` (s, any clock)."""

    t0: float
    p0: np.ndarray
    p1: np.ndarray
    yaw0: float
    yaw1: float  # unwrapped end (yaw0 + shortest turn)
    duration: float

    @classmethod
    def plan(cls, t0: float, p0: np.ndarray, yaw0: float, p1: np.ndarray, yaw1: float,
             params: MissionParams, min_duration: float = 0.2) -> Segment:
        """The fastest segment respecting the peak speeds of ``params``."""
        p0, p1 = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
        d = p1 - p0
        dyaw = wrap_angle(yaw1 - yaw0)
        T = MIN_JERK_PEAK * max(float(np.hypot(d[0], d[1])) / params.cruise_speed,
                                abs(float(d[2])) / params.vertical_speed,
                                abs(dyaw) / params.yaw_rate)
        return cls(t0, p0.copy(), p1.copy(), yaw0, yaw0 + dyaw, max(T, min_duration))

    @property
    def t_end(self) -> float:
        return self.t0 + self.duration

    def at(self, t: float) -> tuple[np.ndarray, float]:
        """Setpoint (position (3,), yaw) at time ``t``."""
        s = min_jerk((t - self.t0) / self.duration)
        return self.p0 + s * (self.p1 - self.p0), self.yaw0 + s * (self.yaw1 - self.yaw0)

    def done(self, t: float) -> bool:
        return t >= self.t_end


def yaw_quat(yaw: float) -> np.ndarray:
    """[x, y, z, w] of a level attitude with heading ``yaw`` (rad)."""
    return np.array([0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)])


# ------------------------------------------------------------------------------ figures
@dataclass(frozen=True)
class Check:
    """One pass/fail figure: value against a limit (``value <= limit`` passes unless
    ``at_least``)."""

    name: str
    value: float
    limit: float
    unit: str = ""
    scale: float = 1.0  # display scale (e.g. 100 for m -> cm)
    at_least: bool = False

    @property
    def passed(self) -> bool:
        if not math.isfinite(self.value):
            return False
        return self.value >= self.limit if self.at_least else self.value <= self.limit

    def line(self) -> str:
        op = ">=" if self.at_least else "<="
        v = f"{self.value * self.scale:.2f}" if math.isfinite(self.value) else "n/a"
        return (f"{'PASS' if self.passed else 'FAIL'}  {self.name:<44} {v:>8} {op} "
                f"{self.limit * self.scale:.2f} {self.unit}")


def _nanmax(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return max(finite) if finite else math.nan


def evaluate(table: list[PhaseStats], settled: list[PhaseStats], params: MissionParams,
             completed: bool) -> list[Check]:
    """The issue's figures from the phase tables of the recorded flight: ``table`` (settle 0)
    and ``settled`` (settle = ``params.hover_settle``, same phases)."""
    deg = 180.0 / math.pi
    tr = [r for r in table if r.name.startswith(TRANSFORM)]
    checks = [
        Check("transformation: max position error", _nanmax([r.pos_err_max for r in tr]),
              params.transform_max_position_error, "cm", 100.0),
        Check("transformation: max yaw error", _nanmax([r.att_err_max_rpy[2] for r in tr]),
              params.transform_max_yaw_error, "deg", deg),
    ]
    hov = [r for r in table if r.name == HOVER_OBJECT]
    hov_s = [r for r in settled if r.name == HOVER_OBJECT]
    z = _nanmax([r.pos_err_max_xyz[2] for r in hov_s])
    checks.append(Check(f"hover with object: max |z error| after {params.hover_settle:g} s", z,
                        params.hover_max_z_error, "cm", 100.0))
    checks.append(Check("hover with object: max position error (stable)",
                        _nanmax([r.pos_err_max for r in hov]), params.hover_max_position_error,
                        "cm", 100.0))
    checks.append(Check("hover with object: max roll/pitch error (stable)",
                        _nanmax([max(r.att_err_max_rpy[0], r.att_err_max_rpy[1]) for r in hov]),
                        params.hover_max_tilt, "deg", deg))
    checks.append(Check("hover with object: duration", sum(r.duration for r in hov),
                        params.object_hover - 0.5, "s", at_least=True))
    checks.append(Check("mission completed", 1.0 if completed else 0.0, 1.0, "", at_least=True))
    return checks


def format_checks(checks: list[Check]) -> str:
    """The pass/fail block of the summary."""
    ok = all(c.passed for c in checks)
    lines = [c.line() for c in checks]
    lines.append(f"RESULT: {'PASS' if ok else 'FAIL'} "
                 f"({sum(c.passed for c in checks)}/{len(checks)} figures)")
    return "\n".join(lines)
