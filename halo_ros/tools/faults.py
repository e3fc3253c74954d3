"""Per injected fault, what the robot did: figures from a bag's ground truth, phases and arm state.

The simulator's faults (``simulator.fault_*``, :mod:`halo_ros.sim.faults`) are judged from the
bag (:func:`halo_ros.tools.analysis.load_flight` reads ``simulator/ground_truth``,
``simulator/faults``, ``mission/phase`` and ``flight_controller/armed``). Per fault
(:func:`fault_reports`), with t the strike time in bag time (the receive time of its
``simulator/faults`` line; without one, its simulated time, which is bag time in a lock-step
bag) and the ground truth (the plant's true base link) after t:

- ``max_tilt``: the largest angle between the base link's z axis and the vertical, rad;
- ``touchdown_speed``: the largest downward speed (m/s) of the samples at most
  :data:`CONTACT_BAND` m above the final resting height, and of the sample before each (the
  speed at contact), after t; NaN when the robot is not at rest at the end (its speed above
  :data:`REST_SPEED` m/s over the last :data:`REST_WINDOW` s);
- ``max_height``: the highest base-link z after t above its first ground-truth sample (the
  robot starts on the ground), m;
- ``distance``: horizontal distance from the ring's CoG at t to its final position, m: the
  ground truth's base-link pose with the CoG (base-link axes) of the latest ``joint_states``
  form at or before each instant (the base link alone without joint states). The CoG is where
  the robot is: the base link, a point on link 1, circles it as the ring spins about z (a
  rotor loss gives yaw up) or transforms; ``base_distance`` is the base link's own;
- ``disarmed``: the last ``flight_controller/armed`` is false (None: no arm state recorded);
- ``reactions``: the ``mission/phase`` changes, the arm changes and the simulator's lines
  (board failsafe) after t, (bag s, text).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from halo_ros.core import interface_spec
from halo_ros.core.model import RobotModel
from halo_ros.core.rotation import quat_to_matrix
from halo_ros.sim.faults import Fault, FaultSchedule

GROUND_TRUTH = interface_spec.TOPICS["simulator/ground_truth"].name
FAULT_EVENTS = interface_spec.TOPICS["simulator/faults"].name
#: Height above the resting height that counts as touching the ground, m.
CONTACT_BAND = 0.05
#: At rest: speed below this (m/s) over the last REST_WINDOW s of the ground truth.
REST_SPEED = 0.05
REST_WINDOW = 0.3


@dataclass(frozen=True)
class Truth:
    """Ground truth arrays: times (k,) s (bag time), base-link positions (k, 3) m and vertical
    speed (k,) m/s in ``world``, tilt (k,) rad, unit quaternions (k, 4) [x, y, z, w]."""

    t: np.ndarray
    pos: np.ndarray
    vz: np.ndarray
    tilt: np.ndarray
    quat: np.ndarray


@dataclass
class FaultReport:
    """What happened after one fault (module docstring). SI units, angles rad."""

    fault: Fault
    t: float  # strike time, bag s
    seen: bool  # its simulator/faults line is in the bag
    max_tilt: float = math.nan
    touchdown_speed: float = math.nan
    max_height: float = math.nan
    distance: float = math.nan
    base_distance: float = math.nan
    disarmed: bool | None = None
    reactions: list[tuple[float, str]] = field(default_factory=list)

    def describe(self) -> list[str]:
        """The summary's lines for this fault."""
        f = self.fault
        td = ("not at rest at the end" if math.isnan(self.touchdown_speed)
              else f"touchdown {self.touchdown_speed:.2f} m/s")
        arm = {True: "disarmed at the end", False: "ARMED at the end",
               None: "arm state not recorded"}[self.disarmed]
        when = "" if self.seen else " (no simulator/faults line: time from the parameters)"
        head = (f"  {f.describe()}{when}: max tilt {math.degrees(self.max_tilt):.1f} deg, "
                f"{td}, {arm}, {self.distance:.2f} m from where it struck (CoG; base link "
                f"{self.base_distance:.2f} m), max height {self.max_height:.2f} m")
        out = [head]
        out += [f"    {t:7.2f} s  {text}" for t, text in self.reactions]
        return out


def truth_arrays(series: dict[str, list]) -> Truth:
    """The ground truth of a bag's series (:attr:`FlightData.series`)."""
    rows = series.get(GROUND_TRUTH, [])
    if not rows:
        z = np.zeros(0)
        return Truth(z, np.zeros((0, 3)), z, z, np.zeros((0, 4)))
    t = np.array([r[0] for r in rows])
    pos = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z]
                    for _, m in rows])
    q = np.array([[m.pose.pose.orientation.x, m.pose.pose.orientation.y,
                   m.pose.pose.orientation.z, m.pose.pose.orientation.w] for _, m in rows])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    x, y, zq, w = q.T
    # third row of R (world z of the body axes): R[2, :]
    r20, r21, r22 = 2 * (x * zq - y * w), 2 * (y * zq + x * w), 1 - 2 * (x * x + y * y)
    lin = np.array([[m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z]
                    for _, m in rows])
    vz = r20 * lin[:, 0] + r21 * lin[:, 1] + r22 * lin[:, 2]
    tilt = np.arccos(np.clip(r22, -1.0, 1.0))
    return Truth(t, pos, vz, tilt, q)


def cog_positions(data: object, tr: Truth, idx: list[int]) -> np.ndarray:
    """World CoG (len(idx), 3) m at the ground-truth samples ``idx``: the base-link pose with
    the CoG of the latest joint_states at or before each (``data.joint_t`` / ``data.q``); the
    base link itself without joint states."""
    out = tr.pos[idx].copy()
    jt = getattr(data, "joint_t", None)
    q = getattr(data, "q", None)
    robot = getattr(data, "robot", None)
    if jt is None or q is None or robot is None or not len(jt):
        return out
    model = RobotModel(robot)
    for row, k in enumerate(idx):
        j = max(int(np.searchsorted(jt, tr.t[k], side="right")) - 1, 0)
        out[row] += quat_to_matrix(tr.quat[k]) @ model.cog(np.asarray(q[j], dtype=float))
    return out


def _strike_times(series: dict[str, list], schedule: FaultSchedule) -> list[tuple[float, bool]]:
    lines = [(t, str(m.data)) for t, m in series.get(FAULT_EVENTS, [])]
    out = []
    for f in schedule.faults:
        text = f"fault: {f.describe()}"
        hit = [t for t, line in lines if line == text]
        out.append((hit[0], True) if hit else (f.t, False))
    return out


def fault_reports(data: object, schedule: FaultSchedule) -> list[FaultReport]:
    """Per fault of ``schedule`` the figures of the module docstring, from ``data`` (a
    :class:`~halo_ros.tools.analysis.FlightData` with its ``series``)."""
    series: dict[str, list] = getattr(data, "series", {})
    tr = truth_arrays(series)
    phases = [(t, str(m.data)) for t, m in series.get(interface_spec.TOPICS[
        "mission/phase"].name, [])]
    armed = [(t, bool(m.data)) for t, m in series.get(interface_spec.TOPICS[
        "flight_controller/armed"].name, [])]
    notes = [(t, str(m.data)) for t, m in series.get(FAULT_EVENTS, [])]
    at_rest = False
    z_rest = math.nan
    if tr.t.size:
        last = tr.t >= tr.t[-1] - REST_WINDOW
        at_rest = bool(np.all(np.abs(tr.vz[last]) < REST_SPEED))
        z_rest = float(tr.pos[-1, 2])
    out = []
    for f, (t, seen) in zip(schedule.faults, _strike_times(series, schedule), strict=True):
        r = FaultReport(f, t, seen)
        r.disarmed = (not armed[-1][1]) if armed else None
        r.reactions = sorted([(ts, f"mission/phase: {p}") for ts, p in phases if ts >= t] +
                             [(ts, "armed" if a else "disarmed") for ts, a in armed if ts >= t] +
                             [(ts, f"simulator: {n}") for ts, n in notes
                              if ts >= t and n != f"fault: {f.describe()}"])
        after = tr.t >= t
        if after.any():
            i0 = int(np.argmax(after))
            r.max_tilt = float(tr.tilt[after].max())
            r.max_height = float(tr.pos[after, 2].max() - tr.pos[0, 2])
            r.base_distance = float(np.hypot(*(tr.pos[-1, :2] - tr.pos[i0, :2])))
            c0, c1 = cog_positions(data, tr, [i0, tr.t.size - 1])
            r.distance = float(np.hypot(*(c1[:2] - c0[:2])))
            if at_rest:
                idx = np.flatnonzero(after & (tr.pos[:, 2] <= z_rest + CONTACT_BAND))
                cand = np.concatenate((idx, idx[idx > i0] - 1))
                r.touchdown_speed = float(max(0.0, -tr.vz[cand].min())) if cand.size else 0.0
        out.append(r)
    return out


def format_faults(reports: list[FaultReport]) -> list[str]:
    """The summary's fault section (empty without faults)."""
    if not reports:
        return []
    return ["injected faults (simulator.fault_*) and what the robot did after each:",
            *(line for r in reports for line in r.describe())]
