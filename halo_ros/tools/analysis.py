"""Flight analysis: a bag (or arrays) -> per-phase error table, PNG plots, one-screen summary.

The same functions serve ``halo_analyze BAG`` and the demo:
:func:`load_flight` (bag -> :class:`FlightData`), :func:`phase_table` (-> list of
:class:`PhaseStats`), :func:`plot_flight` (PNG files like the paper's Fig. 12 and 13) and
:func:`format_summary` (text table). No rclpy.

Definitions (times in s since the first message of the bag; SI units, angles rad)
- CoG position error: CoG in ``world`` (odom pose of ``base_link`` + R(base) @ RobotModel CoG of
  the latest ``joint_states``) minus the latest ``target_pose`` position; evaluated at each
  ``odom`` sample once a target and a joint state exist.
- Attitude error: roll, pitch, yaw (ZYX) of R(target)^T R(base), wrapped to (-pi, pi].
- Ring closure error: |(x, y)| of the closure residual of each ``joint_states`` sample (m) and
  |sum q - 2 pi| (rad).
- Circle distance: min over the non-neighbour guard circles (ring distance > 2) of
  |c_i - c_j| - 2 r (m, negative = overlap), per ``joint_states`` sample.
- Thrust saturation time: time during which at least one rotor command of ``rotor_thrusts`` is
  within 1e-6 N of ``thrust_min`` or ``thrust_max``, counted only while armed when the bag has
  ``flight_controller/armed``. Each sample holds until the next one (at most 2x the median
  period).
- Phases: each ``mission/phase`` (std_msgs/String) message starts a phase named by its text
  that lasts until the next one or the end; samples before the first mark form phase
  ``(start)``. Without marks the whole bag is one phase ``flight``. (A bag without
  ``mission/phase`` marks but with ``demo/phase`` ones, as older demos recorded, uses those.)
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from halo_ros.core import interface_spec
from halo_ros.core.config import ConfigError, RobotParams, load_config
from halo_ros.core.joints import joint_names, match_joints
from halo_ros.core.model import RobotModel
from halo_ros.tools import plots
from halo_ros.tools.bags import BagError, BagReader, bag_info, recover_bag

#: Saturation tolerance, N.
SAT_TOL = 1e-6
#: Phases plotted like Fig. 13 (hover with the object) unless told otherwise.
HOVER_PATTERN = r"(hover|hold).*(object|payload)|(object|payload).*(hover|hold)"
#: The phase topic the analysis keys on, and the one older bags carry.
PHASE_TOPIC = interface_spec.TOPICS["mission/phase"].name
LEGACY_PHASE_TOPIC = interface_spec.LEGACY_PHASE_TOPIC
#: The topics read from a bag: those marked ``analysed`` in the interface table, the legacy
#: phase topic and those the further figures read (every one lands in
#: :attr:`FlightData.series`).
TOPICS = tuple(dict.fromkeys((*interface_spec.analysed_topics(), *plots.EXTRA_TOPICS)))
#: The message type of each analysed topic the interface table types (the legacy phase topic:
#: that of ``mission/phase``); a bag with another type on one of them is refused.
EXPECTED_TYPES = {**{t: interface_spec.TOPICS[t].type for t in TOPICS
                     if t in interface_spec.TOPICS},
                  LEGACY_PHASE_TOPIC: interface_spec.TOPICS["mission/phase"].type}


def _empty(*shape: int) -> np.ndarray:
    return np.zeros((0, *shape))


@dataclass
class FlightData:
    """Time series of one flight. Times s (any common origin), positions m, quaternions x,y,z,w.

    Build it from a bag with :func:`load_flight` or directly from arrays (the demo can).
    """

    robot: RobotParams = field(default_factory=RobotParams)
    odom_t: np.ndarray = field(default_factory=lambda: _empty())
    base_pos: np.ndarray = field(default_factory=lambda: _empty(3))  # base_link in world
    base_quat: np.ndarray = field(default_factory=lambda: _empty(4))
    joint_t: np.ndarray = field(default_factory=lambda: _empty())
    q: np.ndarray = field(default_factory=lambda: _empty(8))  # (M, n) joint1..jointn
    target_t: np.ndarray = field(default_factory=lambda: _empty())
    target_pos: np.ndarray = field(default_factory=lambda: _empty(3))  # desired CoG in world
    target_quat: np.ndarray = field(default_factory=lambda: _empty(4))
    thrust_t: np.ndarray = field(default_factory=lambda: _empty())
    thrusts: np.ndarray = field(default_factory=lambda: _empty(8))  # (L, n) N
    armed_t: np.ndarray = field(default_factory=lambda: _empty())
    armed: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    phase_marks: list[tuple[float, str]] = field(default_factory=list)  # (start s, name)
    end_t: float | None = None  # end of the flight, s (default: the last sample)
    source: str = ""
    damage: str = ""  # what the bag lost to damage ("" = intact); figures are then suspect
    #: every analysed topic's messages as read (topic -> [(receive s, deserialised message)])
    series: dict[str, list] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("odom_t", "joint_t", "target_t", "thrust_t", "armed_t"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=float).reshape(-1))
        n = self.robot.n_links
        for name, width in (("base_pos", 3), ("base_quat", 4), ("target_pos", 3),
                            ("target_quat", 4), ("q", n), ("thrusts", n)):
            setattr(self, name, np.asarray(getattr(self, name), dtype=float).reshape(-1, width))
        self.armed = np.asarray(self.armed, dtype=bool).reshape(-1)
        self.phase_marks = sorted((float(t), str(s)) for t, s in self.phase_marks)

    @property
    def t_range(self) -> tuple[float, float]:
        """(first, last) time of any sample or mark, s."""
        ts = [a for a in (self.odom_t, self.joint_t, self.target_t, self.thrust_t, self.armed_t)
              if a.size]
        ts.append(np.array([t for t, _ in self.phase_marks]))
        allt = np.concatenate(ts) if ts else np.zeros(0)
        if not allt.size:
            return 0.0, 0.0
        end = self.end_t if self.end_t is not None else float(allt.max())
        return float(allt.min()), end


# ----------------------------------------------------------------- loading a bag
class AnalysisError(ValueError):
    """The data cannot be analysed (e.g. no odom); one-line message."""


def _topic(namespace: str, name: str) -> str:
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    return f"{ns}/{name}"


def _rel_s(t_ns: int, t0: int) -> float:
    return (t_ns - t0) * 1e-9


def foreign_robot(joint_states: list, rotor_thrusts: list, n: int) -> str:
    """Why a bag's ``(t, JointState)`` and ``(t, Float32MultiArray)`` samples are not of a robot
    of ``n`` links ('' = they are): a joint state that does not give ``joint1`` ..
    ``joint<n>`` exactly once (:func:`~halo_ros.core.joints.match_joints`) or names a ring joint
    beyond ``joint<n>``, or thrusts of another length than ``n``. Counts the samples."""
    beyond = re.compile(r"joint(\d+)$")
    bad_joints, first = 0, ""
    for _t, m in joint_states:
        names = list(m.name)
        extra = [nm for nm in names if (g := beyond.match(nm)) and int(g.group(1)) > n]
        reason = (f"joint {extra[0]!r} beyond joint{n}" if extra
                  else match_joints(names, list(m.position), joint_names(n))[1])
        if reason and "non-finite" not in reason:
            bad_joints += 1
            first = first or reason
    if bad_joints:
        return (f"{bad_joints} of {len(joint_states)} joint_states do not fit {n} joints "
                f"(first: {first})")
    sizes = sorted({len(m.data) for _t, m in rotor_thrusts} - {n})
    if sizes:
        bad = sum(1 for _t, m in rotor_thrusts if len(m.data) != n)
        return (f"{bad} of {len(rotor_thrusts)} rotor_thrusts have "
                f"{'/'.join(map(str, sizes))} values, not {n}")
    return ""


def load_flight(bag: str | Path, robot: RobotParams | None = None, namespace: str = "/",
                allow_damaged: bool = False) -> FlightData:
    """Read the analysed topics of a bag into :class:`FlightData` (times: receive times, s
    since the bag's first message). ``namespace`` prefixes the relative topic names.

    A bag of another robot (:func:`foreign_robot`), or with an analysed topic of another type
    than :data:`EXPECTED_TYPES` gives, is refused with an AnalysisError. A damaged
    bag (chunks failing their CRC: messages lost) is refused with a BagError, since
    figures computed without the lost part are wrong; ``allow_damaged`` reads the rest and
    records the loss in ``FlightData.damage``.
    """
    robot = robot or load_config().robot
    n = robot.n_links
    names = {_topic(namespace, t): t for t in TOPICS}
    cols: dict[str, list] = {t: [] for t in TOPICS}
    with BagReader(bag) as r:
        damage = r.info.damage.describe() if r.info.damaged else ""
        if damage and not allow_damaged:
            raise BagError(f"{bag}: DAMAGED bag ({damage}): figures from it would be wrong; "
                           "halo_analyze --allow-damaged computes them anyway, flagged")
        wrong = [f"{name} is a {r.info.topics[name].msgtype}, not a {EXPECTED_TYPES[key]}"
                 for name, key in names.items() if name in r.info.topics
                 and key in EXPECTED_TYPES
                 and r.info.topics[name].msgtype != EXPECTED_TYPES[key]]
        if wrong:
            raise AnalysisError(f"{bag}: {'; '.join(wrong)} (the type halo_ros publishes it "
                                "with, which the analysis reads)")
        t0 = r.info.start_ns
        end = r.info.end_ns
        for m in r.messages(names):
            key = names[m.topic]
            msg = r.deserialize(m)
            cols[key].append((_rel_s(m.timestamp_ns, t0), msg))
    wanted = joint_names(n)
    refusal = foreign_robot(cols["joint_states"], cols["rotor_thrusts"], n)
    if refusal:
        raise AnalysisError(f"{bag}: {refusal}: the bag is not of the robot in halo.yaml "
                            f"({n} links; --config its halo.yaml)")

    def joint_row(msg) -> np.ndarray | None:
        return match_joints(list(msg.name), list(msg.position), wanted)[0]

    def pose(p) -> tuple[list[float], list[float]]:
        return ([p.position.x, p.position.y, p.position.z],
                [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w])

    odom = [(t, *pose(m.pose.pose)) for t, m in cols["odom"]]
    target = [(t, *pose(m.pose)) for t, m in cols["target_pose"]]
    joints = [(t, row) for t, m in cols["joint_states"] if (row := joint_row(m)) is not None]
    thr = [(t, np.asarray(m.data, dtype=float)) for t, m in cols["rotor_thrusts"]]
    thr = [(t, d) for t, d in thr if d.size == n]
    return FlightData(
        robot=robot,
        odom_t=[o[0] for o in odom], base_pos=[o[1] for o in odom],
        base_quat=[o[2] for o in odom],
        joint_t=[j[0] for j in joints], q=[j[1] for j in joints],
        target_t=[o[0] for o in target], target_pos=[o[1] for o in target],
        target_quat=[o[2] for o in target],
        thrust_t=[x[0] for x in thr], thrusts=[x[1] for x in thr],
        armed_t=[t for t, _ in cols["flight_controller/armed"]],
        armed=[bool(m.data) for _, m in cols["flight_controller/armed"]],
        phase_marks=[(t, m.data) for t, m in
                     (cols[PHASE_TOPIC] or cols[LEGACY_PHASE_TOPIC])],
        end_t=_rel_s(end, t0), source=str(bag), damage=damage, series=cols,
    )


# ------------------------------------------------------------------ error series
def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) [x, y, z, w] (normalised here)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_rpy(R: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (ZYX convention, R = Rz(yaw) Ry(pitch) Rx(roll)) of (..., 3, 3), rad."""
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([roll, pitch, yaw], -1)


def _hold_index(t_src: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index of the latest source sample at or before each t (-1 if none): zero-order hold."""
    return np.searchsorted(t_src, t, side="right") - 1


@dataclass
class ErrorSeries:
    """Errors at the odom samples (``t``) and form metrics at the joint samples (``tq``)."""

    t: np.ndarray  # (N,) s, odom samples with a target and a joint state
    pos_err: np.ndarray  # (N, 3) m, CoG - target in world
    att_err: np.ndarray  # (N, 3) rad roll, pitch, yaw
    tq: np.ndarray  # (M,) s
    closure_xy: np.ndarray  # (M,) m
    closure_heading: np.ndarray  # (M,) rad, |sum q - 2 pi|
    circle_gap: np.ndarray  # (M,) m, min non-neighbour guard gap
    tt: np.ndarray  # (L,) s, thrust samples
    saturated: np.ndarray  # (L,) bool
    hold: np.ndarray  # (L,) s each thrust sample holds for
    cog: np.ndarray  # (M, 3) m, the CoG in base_link at each joint sample (``tq``)


def error_series(data: FlightData) -> ErrorSeries:
    """Compute every error time series of :class:`FlightData` (see the module docstring)."""
    model = RobotModel(data.robot)
    # CoG and form metrics at joint samples (computed once per distinct form: the form holds
    # between moves)
    forms, where = np.unique(data.q, axis=0, return_inverse=True)
    where = where.reshape(-1)
    cog = np.zeros((len(forms), 3))
    closure_xy = np.zeros(len(forms))
    closure_heading = np.zeros(len(forms))
    gap = np.zeros(len(forms))
    pairs = np.array(model.collision_pairs(skip=2)).reshape(-1, 2)
    for k, q in enumerate(forms):
        kin = model.kinematics(q)
        cog[k] = model.cog(q, kin)
        res = model.closure_residual(q)
        closure_xy[k] = math.hypot(res[0], res[1])
        closure_heading[k] = abs(res[2])
        centres, radii = model.collision_circles(q, kin)
        if pairs.size:
            d = np.linalg.norm(centres[pairs[:, 0]] - centres[pairs[:, 1]], axis=1)
            gap[k] = float(np.min(d - radii[pairs[:, 0]] - radii[pairs[:, 1]]))
        else:
            gap[k] = np.inf
    cog, closure_xy, closure_heading, gap = (cog[where], closure_xy[where],
                                             closure_heading[where], gap[where])
    # CoG position and attitude errors at odom samples
    iq = _hold_index(data.joint_t, data.odom_t)
    it = _hold_index(data.target_t, data.odom_t)
    ok = (iq >= 0) & (it >= 0)
    t = data.odom_t[ok]
    pos_err = np.zeros((t.size, 3))
    att_err = np.zeros((t.size, 3))
    if t.size:
        R = quat_to_matrix(data.base_quat[ok])
        cog_w = data.base_pos[ok] + np.einsum("nij,nj->ni", R, cog[iq[ok]])
        pos_err = cog_w - data.target_pos[it[ok]]
        Rd = quat_to_matrix(data.target_quat[it[ok]])
        att_err = matrix_to_rpy(np.einsum("nji,njk->nik", Rd, R))
    # thrust saturation
    lo, hi = data.robot.thrust_min, data.robot.thrust_max
    sat = np.any((data.thrusts <= lo + SAT_TOL) | (data.thrusts >= hi - SAT_TOL), axis=1) \
        if data.thrusts.size else np.zeros(0, dtype=bool)
    if data.armed_t.size:
        ia = _hold_index(data.armed_t, data.thrust_t)
        sat &= (ia >= 0) & data.armed[np.maximum(ia, 0)]
    hold = np.zeros(data.thrust_t.size)
    if data.thrust_t.size > 1:
        dt = np.diff(data.thrust_t)
        cap = 2.0 * float(np.median(dt))
        hold[:-1] = np.minimum(dt, cap)
        hold[-1] = min(cap, max(0.0, data.t_range[1] - data.thrust_t[-1]))
    return ErrorSeries(t, pos_err, att_err, data.joint_t.copy(), closure_xy, closure_heading,
                       gap, data.thrust_t.copy(), sat, hold, cog)


# ------------------------------------------------------------------------ phases
@dataclass(frozen=True)
class Phase:
    """A named time interval [start, end) in s."""

    name: str
    start: float
    end: float


def phases(data: FlightData) -> list[Phase]:
    """The flight's phases from its marks (see the module docstring)."""
    t_first, t_end = data.t_range
    marks = data.phase_marks
    if not marks:
        return [Phase("flight", t_first, t_end)]
    out = []
    if t_first < marks[0][0]:
        out.append(Phase("(start)", t_first, marks[0][0]))
    for k, (t, name) in enumerate(marks):
        end = marks[k + 1][0] if k + 1 < len(marks) else max(t_end, t)
        out.append(Phase(name, t, end))
    return out


@dataclass(frozen=True)
class PhaseStats:
    """Per-phase figures. m, rad, s; NaN where the phase has no such samples."""

    name: str
    start: float
    end: float
    samples: int  # odom samples with errors (after ``settle``)
    pos_err_max: float  # max |CoG - target|, m
    pos_err_rms: float  # RMS of |CoG - target|, m
    pos_err_max_xyz: tuple[float, float, float]  # max |error| per axis, m
    pos_err_rms_xyz: tuple[float, float, float]
    att_err_max_rpy: tuple[float, float, float]  # max |error| roll, pitch, yaw, rad
    att_err_rms_rpy: tuple[float, float, float]
    closure_err_max: float  # m
    closure_heading_err_max: float  # rad
    min_circle_distance: float  # m
    saturation_time: float  # s
    saturation_fraction: float  # of the phase's thrust-sample time

    @property
    def duration(self) -> float:
        return self.end - self.start


def _in(t: np.ndarray, start: float, end: float, last: bool) -> np.ndarray:
    return (t >= start) & ((t <= end) if last else (t < end))


def _vec(x: np.ndarray, fn) -> tuple[float, float, float]:
    if not x.size:
        return (math.nan,) * 3
    return tuple(float(v) for v in fn(x))


def _max(x: np.ndarray) -> float:
    return float(np.max(x)) if x.size else math.nan


def phase_table(data: FlightData, settle: float = 0.0,
                series: ErrorSeries | None = None) -> list[PhaseStats]:
    """Per-phase statistics. ``settle`` s at the start of each phase are left out of the
    position/attitude error figures (not of closure, circle distance, saturation)."""
    s = series or error_series(data)
    out = []
    ph = phases(data)
    for k, p in enumerate(ph):
        last = k == len(ph) - 1
        e = _in(s.t, p.start + settle, p.end, last)
        pe, ae = s.pos_err[e], s.att_err[e]
        norm = np.linalg.norm(pe, axis=1)
        j = _in(s.tq, p.start, p.end, last)
        th = _in(s.tt, p.start, p.end, last)
        sat_time = float(np.sum(s.hold[th & s.saturated]))
        total = float(np.sum(s.hold[th]))
        out.append(PhaseStats(
            name=p.name, start=p.start, end=p.end, samples=int(e.sum()),
            pos_err_max=_max(norm),
            pos_err_rms=float(np.sqrt(np.mean(norm**2))) if norm.size else math.nan,
            pos_err_max_xyz=_vec(pe, lambda x: np.max(np.abs(x), axis=0)),
            pos_err_rms_xyz=_vec(pe, lambda x: np.sqrt(np.mean(x**2, axis=0))),
            att_err_max_rpy=_vec(ae, lambda x: np.max(np.abs(x), axis=0)),
            att_err_rms_rpy=_vec(ae, lambda x: np.sqrt(np.mean(x**2, axis=0))),
            closure_err_max=_max(s.closure_xy[j]),
            closure_heading_err_max=_max(s.closure_heading[j]),
            min_circle_distance=float(np.min(s.circle_gap[j])) if j.any() else math.nan,
            saturation_time=sat_time,
            saturation_fraction=sat_time / total if total > 0 else math.nan,
        ))
    return out


def format_summary(table: list[PhaseStats]) -> str:
    """A one-screen text table of :func:`phase_table`'s rows (cm, deg, mm, s)."""
    head = (f"{'phase':<22} {'dur s':>6} {'pos max':>7} {'pos rms':>7} {'roll':>5} {'pitch':>5} "
            f"{'yaw':>5} {'closure':>7} {'gap':>6} {'sat s':>6}")
    units = (f"{'':<22} {'':>6} {'cm':>7} {'cm':>7} {'deg':>5} {'deg':>5} {'deg':>5} "
             f"{'mm':>7} {'cm':>6} {'':>6}")
    lines = [head, units, "-" * len(head)]

    def f(v: float, scale: float, width: int, prec: int) -> str:
        return f"{'-':>{width}}" if not math.isfinite(v) else f"{v * scale:>{width}.{prec}f}"

    deg = 180.0 / math.pi
    for r in table:
        name = r.name if len(r.name) <= 22 else r.name[:21] + "~"
        lines.append(
            f"{name:<22} {r.duration:>6.1f} {f(r.pos_err_max, 100, 7, 2)} "
            f"{f(r.pos_err_rms, 100, 7, 2)} {f(r.att_err_max_rpy[0], deg, 5, 2)} "
            f"{f(r.att_err_max_rpy[1], deg, 5, 2)} {f(r.att_err_max_rpy[2], deg, 5, 2)} "
            f"{f(r.closure_err_max, 1000, 7, 2)} {f(r.min_circle_distance, 100, 6, 1)} "
            f"{f(r.saturation_time, 1, 6, 2)}")
    lines.append("pos: |CoG - target_pose|; roll/pitch/yaw: max |attitude error|; "
                 "closure: max ring gap;")
    lines.append("gap: min guard-circle distance; sat s: time a rotor command is at a limit")
    return "\n".join(lines)


# ------------------------------------------------------------------------- plots
def plot_flight(data: FlightData, out_dir: str | Path, hover_pattern: str = HOVER_PATTERN,
                series: ErrorSeries | None = None, object_mass: float | None = None
                ) -> list[Path]:
    """Write ``flight.png`` (Fig. 12: position error xyz, attitude error rpy, joint angles,
    phases shaded and named in a band), ``hover_object.png`` (Fig. 13: position/attitude error
    in the phases matching ``hover_pattern``, if any), ``thrusts.png`` and the figures of
    :mod:`halo_ros.tools.plots` (top view, closure and guard gap, payload estimate against the
    truth of an object of ``object_mass`` kg, thrust fractions). Returns the written paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    s = series or error_series(data)
    phs = phases(data)
    deg = 180.0 / math.pi
    xyz, rpy = ("x", "y", "z"), ("roll", "pitch", "yaw")
    written = [plots.save(plots.flight_panels(data, s, phs), out / "flight.png")]

    hover = [p for p in phs if re.search(hover_pattern, p.name, re.IGNORECASE)]
    if hover:
        fig = plots.new_figure((10, 6))
        axes = fig.subplots(2, 1, sharex=True)
        t0 = hover[0].start
        mask = np.zeros(s.t.size, dtype=bool)
        for p in hover:
            mask |= (s.t >= p.start) & (s.t <= p.end)
        for i in range(3):
            axes[0].plot(s.t[mask] - t0, s.pos_err[mask, i], ".", ms=1.5, label=xyz[i])
            axes[1].plot(s.t[mask] - t0, s.att_err[mask, i] * deg, ".", ms=1.5, label=rpy[i])
        axes[0].set_ylabel("position error [m]")
        axes[1].set_ylabel("attitude error [deg]")
        axes[1].set_xlabel(f"time since '{hover[0].name}' [s]")
        for ax in axes:
            ax.grid(True, lw=0.3)
            ax.legend(loc="upper right", fontsize=7, ncol=3, markerscale=6)
        fig.suptitle("Hover with the object (Fig. 13 style)")
        plots.layout(fig)
        written.append(plots.save(fig, out / "hover_object.png"))

    fig = plots.thrust_panels(data, phs)
    if fig is not None:
        written.append(plots.save(fig, out / "thrusts.png"))
    written += plots.write_figures(data, out, s, phs, object_mass)
    return written


# --------------------------------------------------------------------------- CLI
def analyse(bag: str | Path, out_dir: str | Path | None, settle: float = 0.0,
            robot: RobotParams | None = None, namespace: str = "/",
            hover_pattern: str = HOVER_PATTERN, allow_damaged: bool = False,
            object_mass: float | None = None) -> tuple[list[PhaseStats], list[Path]]:
    """Bag -> (phase table, written plots). AnalysisError when there is nothing to analyse;
    BagError for a damaged bag unless ``allow_damaged``. ``object_mass`` (kg): the payload's
    truth while the simulator holds the object."""
    data = _flight(bag, robot, namespace, allow_damaged)
    series = error_series(data)
    table = phase_table(data, settle, series)
    pngs = plot_flight(data, out_dir, hover_pattern, series, object_mass) \
        if out_dir is not None else []
    return table, pngs


def _flight(bag: str | Path, robot: RobotParams | None, namespace: str,
            allow_damaged: bool) -> FlightData:
    data = load_flight(bag, robot, namespace, allow_damaged)
    if not data.odom_t.size and not data.joint_t.size:
        raise AnalysisError(f"{bag}: no {_topic(namespace, 'odom')} or "
                            f"{_topic(namespace, 'joint_states')} messages to analyse")
    return data


def compare(bags: tuple[str, str], out_dir: str | Path, robot: RobotParams | None = None,
            namespace: str = "/", allow_damaged: bool = False) -> Path:
    """Two bags -> ``compare.png`` in ``out_dir`` (:func:`halo_ros.tools.plots.compare_figure`)."""
    flights = []
    for bag in bags:
        data = _flight(bag, robot, namespace, allow_damaged)
        flights.append((Path(str(bag).rstrip("/")).name, data, error_series(data)))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return plots.save(plots.compare_figure(flights), out / "compare.png")


HELP = """\
Input: a rosbag2 bag (folder with metadata.yaml, or its .mcap / .db3 file) recorded by
bag_recorder or the demo; the robot from --config (halo.yaml).
Output: the per-phase error table on stdout; PNG files in the output folder: flight.png,
hover_object.png, thrusts.png, top_view.png, form_metrics.png, payload.png,
thrust_fraction.png (those the bag has data for); with --compare A B: compare.png only.

Exit codes:
  0  analysed
  1  error: no such bag, not a bag, nothing to analyse, a damaged bag (refused), bad config,
     the plot folder cannot be written
  2  bad command line
  3  --allow-damaged analysed a damaged bag: the figures are flagged as not valid
"""


def main(argv: list[str] | None = None) -> int:
    """``halo_analyze BAG [-o DIR] [--settle S] [--namespace NS] [--config YAML] [--recover]
    [--allow-damaged]`` or ``halo_analyze --compare A B [-o DIR]``; exit codes in
    :data:`HELP`."""
    ap = argparse.ArgumentParser(prog="halo_analyze", epilog=HELP,
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 description="Bag -> per-phase error table and PNG plots.")
    ap.add_argument("bag", nargs="?", help="rosbag2 bag folder (or .mcap / .db3 file)")
    ap.add_argument("-o", "--output", help="plot folder (default: <bag>_analysis; with "
                    "--compare: <A>_vs_<B>)")
    ap.add_argument("--no-plots", action="store_true", help="only print the table")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"),
                    help="overlay two flights (bags A and B) in compare.png")
    ap.add_argument("--settle", type=float, default=0.0,
                    help="s at each phase start left out of the error figures")
    ap.add_argument("--namespace", default="/", help="namespace of the recorded topics")
    ap.add_argument("--config", help="halo.yaml with the robot (default: installed)")
    ap.add_argument("--hover-pattern", default=HOVER_PATTERN,
                    help="regex of the phase names plotted as Fig. 13")
    ap.add_argument("--recover", action="store_true",
                    help="first make an unfinished bag (recorder killed) whole "
                    "(halo_bag_recover)")
    ap.add_argument("--allow-damaged", action="store_true",
                    help="analyse a damaged bag anyway (the figures are flagged, exit 3)")
    args = ap.parse_args(argv)
    if (args.bag is None) == (args.compare is None):
        ap.error("give one BAG, or --compare A B")
    if not (math.isfinite(args.settle) and args.settle >= 0.0):
        ap.error(f"--settle must be a finite number >= 0 s, got {args.settle}")
    try:
        re.compile(args.hover_pattern)
    except re.error as exc:
        ap.error(f"--hover-pattern is not a regular expression: {exc}")
    out: Path | None = None
    try:
        config = load_config(args.config)
        robot = config.robot
        if args.compare:
            a, b = (Path(str(x).rstrip("/")).name for x in args.compare)
            out = Path(args.output or f"{a}_vs_{b}")
            path = compare(tuple(args.compare), out, robot, args.namespace,
                           args.allow_damaged)
            print(f"wrote {path}")
            return 0
        out = None if args.no_plots else \
            Path(args.output or f"{str(args.bag).rstrip('/')}_analysis")
        if args.recover:
            print(recover_bag(args.bag).describe())
        damage = bag_info(args.bag).damage
        from halo_ros.sim.world import simulator_params

        mass = simulator_params(config.node_params("simulator")).object_mass
        table, pngs = analyse(args.bag, out, args.settle, robot, args.namespace,
                              args.hover_pattern, args.allow_damaged, mass)
    except (BagError, AnalysisError, ConfigError) as exc:
        print(f"halo_analyze: error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # the plot folder cannot be made or written (read-only, full)
        print(f"halo_analyze: error: cannot write {exc.filename or out}: "
              f"{exc.strerror or exc}", file=sys.stderr)
        return 1
    flag = "" if damage.ok else (f"DAMAGED BAG ({damage.describe()}): the figures below miss "
                                 "the lost messages and are not valid")
    if flag:
        print(flag)
    print(format_summary(table))
    for p in pngs:
        print(f"wrote {p}")
    if flag:
        print(flag, file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
