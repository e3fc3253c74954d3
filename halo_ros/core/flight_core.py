"""The flight controller as a clocked core: inputs, arming, envelope, failsafe, one step per cycle.

:class:`FlightCore` wraps :class:`halo_ros.core.flight.FlightController` (PID + allocation) with
everything around it that decides *whether* and *what* to fly. Time is an input: every method
takes ``now`` (s, the caller's clock: the node clock, or simulated time in a lock-step run); the
core never reads a clock. One instance is not thread-safe (the node holds a lock).

Inputs (each returns "" when accepted, else the reason; refusals are counted by input and reason):
- :meth:`FlightCore.odom`: base-link pose in ``world_frame`` and twist in ``base_frame`` axes
  (nav_msgs/Odometry convention). Refused: wrong frame ids, NaN/inf, a quaternion whose norm is
  not 1 +-0.1, a position beyond ``max_position`` (1e300 is finite but absurd), a linear or
  angular velocity component beyond ``ABSURD`` (1e150: one 1e200 rad/s sample taken would make
  every later thrust NaN). A speed beyond ``max_speed`` or an angular speed beyond
  ``max_angular_speed`` is taken and reported, never refused: a robot that really moves fast
  must stay controlled.
- :meth:`FlightCore.joints`: joint angles (rad, joint order); refused when non-finite or beyond
  the joint range by more than ``joint_tolerance``. Velocities (optional) that are non-finite or
  faster than ``max_joint_speed`` are dropped (counted), the angles kept.
- :meth:`FlightCore.target`: desired CoG position and base-link attitude in ``world_frame``.
  Refused: wrong frame, NaN/inf, beyond ``max_position``, a bad quaternion, a CoG height more
  than ``max_target_depth`` below ``ground_z`` (under the ground), and an attitude tilted
  (roll/pitch: angle between body z and world z) beyond ``max_target_tilt``. A refused target
  leaves the previous one in force.

Flight envelope
- ``max_target_tilt`` default 5 deg: the largest hover tilt the bounded allocation can hold with
  0 ... 16.5 N rotors, in the worst tilt direction, is 9.7 deg in the regular octagon, 7.5 deg in
  the "oval" and 5.8 deg in the "bean" key form (computed by bisection on the allocation's
  feasibility of the hover wrench R^T M g z); 5 deg leaves the attitude loop a margin in each.
- The controller tracks a *setpoint* that follows the accepted target with a bounded speed and
  acceleration (``max_target_speed``, ``max_target_accel``; the setpoint's speed never exceeds
  ``max_target_speed``, a 10 m step included; the robot itself lags the ramp and overshoots it
  by about 11 % on the ideal plant, more with transport delays): a 3 m step is flown as a
  trapezoidal/triangular profile, not at whatever speed the PID would reach; the attitude
  setpoint turns toward the target attitude at most at ``max_target_rate``. A streamed target
  (successive messages <= 0.25 s apart) is followed with its own velocity as feed-forward
  (:class:`~halo_ros.core.flight.TargetVelocity` on its stamps), within the same bounds, and
  with the acceleration of the setpoint fed forward (:class:`SetpointLimiter`: the target's own
  while the setpoint follows it, the limited profile's while a bound limits it - never both).
  A 1 m minimum-jerk move at the mission's speeds is tracked within 0.4 cm with it, 3.8 cm
  without (``accel_feedforward``).
- The disturbance observer and the online payload estimate
  (:class:`~halo_ros.core.flight.WrenchObserver`) take their parameters from this schema (it
  extends :class:`~halo_ros.core.flight.ControllerParams`, all changeable at run time);
  :attr:`FlightCore.payload_estimate` / :meth:`FlightCore.payload_wrench` expose the estimate,
  reset to the configured payload on disarm.
- Crash detection while armed: a measured tilt beyond ``max_tilt`` (upside-down included) cuts
  the motors and disarms in the same step. Default 1 rad (57 deg): the most vertical force the
  ring has at a tilt theta is about 8 x 16.5 N x cos(20 deg) x cos(theta), which falls below
  its weight M g (66.7 N) at 57.5 deg - beyond it the robot falls whatever the controller does;
  a wobble of 30 deg under load can still recover. It must be above ``max_target_tilt`` and
  ``lean_max`` + ``LEAN_OVERSHOOT`` (3 deg): tilts the controller flies on purpose.
  Optionally (``max_impact_accel`` > 0, off by default) a CoG acceleration beyond it (second
  difference of the model CoG positions over ``impact_window``; the ring itself cannot
  accelerate at more than ~10 m/s^2) is an impact and cuts too. It is off because it relies
  on input timing: in the DDS demo on a loaded 2-core machine, bursts of late odom /
  joint_states would cut a healthy robot (a velocity-based estimate sees 40 m/s^2 there
  mid-transformation).

Arming (:meth:`FlightCore.arm`) needs odom and joints younger than their timeouts, a tilt within
``max_tilt``, a non-singular form and no other node of the controller's name in the graph
(the node passes them: two controllers of one robot would both command it); it resets the
integrators and the target to "hold here" (measured CoG, measured yaw, level). Disarming
always succeeds. :meth:`FlightCore.land` (an operator's ``flight_controller/land``) flies the
failsafe's landing without a fault, whatever ``target_pose`` says, until the disarm.

Stale-input failsafe: while armed, odom older than ``odom_timeout`` (with a fresh IMU: older
than the longer of it and ``odom_ride_through``; shorter gaps are flown on the IMU's dead
reckoning) or joints older than the longer of ``joint_timeout`` and ``joint_ride_through``
(shorter gaps are flown on the form extrapolated toward the last joint target; receipt time,
strictly older) start the failsafe in the first step past the deadline, latched until disarm:
``cut`` = zero thrust and disarm; ``land`` = closed-loop descent at ``land_speed`` while odom
is fresh (the joints extrapolated toward the last joint target), else on the IMU
(:meth:`FlightCore.imu`: touchdown from the accelerometer and the thrust), else open-loop
dead-reckoned descent along the last good attitude; disarm at touchdown. Fresh joints are
carried forward along their measured velocities by their age (at most
``joint_prediction_max``) and clipped to the range.

Faults (``docs/safety.md``, "Faults"): a rotor the wrench residual isolates
(:class:`~halo_ros.core.faults.RotorFaultDetector`) leaves the allocation (yaw given up; the
horizontal force the rest cannot deliver is got by leaning the thrust, :meth:`FlightCore._lean`);
before the CoG was ``takeoff_check_height`` up it refuses the take-off (land, disarm). The
failsafe landing levels before it descends (``land_level_tilt``). Each fault is one
event line and one report in :attr:`FlightStep.faults` (the node's ``faults`` topic); the
``rotors`` diagnostics show the rotors in use. With a fresh IMU the attitude is the gyro's,
pulled toward odom's, and the rates the gyro's.

Battery (:mod:`halo_ros.core.battery`): the pack voltage from ``battery`` is filtered
(``battery_filter_time``) and judged per cell of ``robot.battery_cells``: below
``battery_warn_cell`` arming is refused and, in flight, it is said once; below
``battery_land_cell`` in flight the failsafe landing starts (always ``land``, a
``battery_low`` report); with ``battery_resistance`` > 0 each sample is judged with the load
sag (resistance x the pack current) added back. Without battery samples nothing is refused
(diagnostics: unknown).
Each publisher of ``battery`` (``source``) is filtered on its own and the lowest fresh one is
judged: a second publisher (a stale replay of a fuller pack) cannot hide a low one; it is said
in one line when it appears and counted in the diagnostics.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from halo_ros.core.battery import (
    BATTERY_TIMEOUT,
    CELL_MAX,
    CELL_STEP,
    CRITICAL,
    LOW,
    MISMATCH,
    UNKNOWN,
    UNMEASURED,
    BatteryMonitor,
)
from halo_ros.core.clock import sample_age
from halo_ros.core.config import ConfigError, RobotParams
from halo_ros.core.faults import ImuTouchdown, InertialEstimator, RotorFaultDetector
from halo_ros.core.flight import (
    ControllerParams,
    ControlOutput,
    FlightController,
    Measurement,
    PayloadEstimate,
    TargetVelocity,
)
from halo_ros.core.interface_spec import (
    BATTERY_LOW,
    JOINT_FEEDBACK_LOST,
    ODOM_LOST,
    ROTOR_LOSS,
    TAKEOFF_REFUSED,
    TARGET_STREAM_LOST,
)
from halo_ros.core.params import param
from halo_ros.core.rotation import (
    cross,
    matrix_to_quat,
    quat_normalize,
    quat_to_matrix,
    skew,
    so3_log,
)
from halo_ros.core.status import ERROR, OK, WARN, Status

FAILSAFES = ("land", "cut")
#: accepted quaternion norms (the quaternion is renormalised)
QUAT_NORM_TOL = 0.1
#: s: successive target_pose messages at most this far apart are a stream (feed-forward)
TARGET_STREAM_GAP = 0.25
#: s: a repeated log line (a refused input, a glitch) is said at most once per this per kind
LOG_PERIOD = 5.0
#: timing samples kept for mean / p99
WINDOW = 2000
INPUTS = ("odom", "joint_states", "target_pose", "imu", "joint_targets")
#: a vector component beyond this is absurd (its norm is inf): odom velocities beyond it are
#: refused (the controller's products of them, e.g. omega x I omega, overflow to NaN)
ABSURD = 1e150
#: m/s^2: IMU specific forces beyond this are refused (a 16 g accelerometer's range)
MAX_ACCEL = 160.0
#: s: the failsafe landing waits at most this long to level (``land_level_tilt``)
LAND_LEVEL_TIME = 1.0
#: s: time constant of the lean after a rotor loss (:meth:`FlightCore._lean`)
LEAN_TIME = 0.1
#: rad/s, m: the lean fades out with the spin (gone at this yaw rate) and near the ground
#: (gone at ground_z, whole from this CoG height up)
LEAN_SPIN = 1.0
LEAN_HEIGHT = 0.3
#: rad: the attitude loop's overshoot of the lean (the tilt stays within lean_max + this);
#: ``max_tilt`` must be above lean_max + this
LEAN_OVERSHOOT = math.radians(3.0)


@dataclass(frozen=True)
class FlightParams(ControllerParams):
    """Parameters of the flight controller (section ``flight_controller`` of halo.yaml): the
    controller's own (:class:`~halo_ros.core.flight.ControllerParams`: gains, observer,
    allocation, landing, payload) and these of the core and its node."""

    rate_hz: float = param(200.0, lo=50.0, hi=1000.0, unit="Hz",
                           desc="control loop rate (fixed at start-up)")
    odom_timeout: float = param(0.1, lo=0.001, hi=2.0, unit="s", runtime=True,
                                desc="odom older than this (while armed) starts the failsafe; "
                                     "until then the last odom is flown as fresh")
    joint_timeout: float = param(0.1, lo=0.001, hi=10.0, unit="s", runtime=True,
                                 desc="joint_states older than this are extrapolated toward "
                                      "the last joint target; older than this and "
                                      "joint_ride_through (while armed) they start the "
                                      "failsafe")
    failsafe: str = param("land", choices=FAILSAFES, runtime=True,
                          desc="stale-input failsafe: land (descend, disarm at touchdown) or "
                               "cut (zero thrust, disarm)")
    max_target_depth: float = param(0.1, lo=0.0, hi=1.0, unit="m", runtime=True,
                                    desc="target_pose CoG heights more than this below "
                                         "ground_z are refused (the mission's landing setpoint "
                                         "ends land_depth 0.05 m below its take-off height)")
    target_velocity_max: float = param(1.0, lo=0.0, hi=3.0, unit="m/s", runtime=True,
                                       desc="velocity feed-forward of a streamed target_pose "
                                            "(differences on its stamps); a faster jump is a "
                                            "step (0 = off)")
    max_target_speed: float = param(1.0, lo=0.01, hi=3.0, unit="m/s", runtime=True,
                                    desc="speed bound of the setpoint that follows the target")
    max_target_accel: float = param(2.0, lo=0.01, hi=5.0, unit="m/s^2", runtime=True,
                                    desc="acceleration bound of the setpoint that follows the "
                                         "target")
    max_target_rate: float = param(1.0, lo=0.01, hi=3.0, unit="rad/s", runtime=True,
                                   desc="rate bound of the attitude setpoint that follows the "
                                        "target attitude (a yaw step is slewed, not jumped)")
    max_target_tilt: float = param(0.08726646259971647, lo=0.0, hi=0.35, unit="rad",
                                   runtime=True,
                                   desc="target_pose attitudes tilted (roll/pitch) beyond this "
                                        "are refused (default 5 deg: the key forms hold >= 5.8)")
    max_tilt: float = param(1.0, lo=0.1, hi=1.2, unit="rad", runtime=True,
                            desc="measured tilt beyond this while armed = crash: motors off, "
                                 "disarm (default 57 deg: beyond it the rotors cannot carry "
                                 "the weight)")
    max_impact_accel: float = param(0.0, lo=0.0, hi=100.0, unit="m/s^2", runtime=True,
                                    desc="CoG acceleration (from its positions over "
                                         "impact_window) beyond this while armed = crash "
                                         "(0 = off)")
    impact_window: float = param(0.05, lo=0.005, hi=1.0, unit="s", runtime=True,
                                 desc="time base of the impact detection")
    max_position: float = param(1000.0, lo=1.0, hi=1e4, unit="m", runtime=True,
                                desc="odom / target_pose positions farther from the origin "
                                     "are refused")
    max_speed: float = param(20.0, lo=0.1, hi=50.0, unit="m/s", runtime=True,
                             desc="odom linear speeds beyond this are reported (inputs WARN), "
                                  "still taken")
    max_angular_speed: float = param(35.0, lo=0.1, hi=100.0, unit="rad/s", runtime=True,
                                     desc="odom angular speeds beyond this are reported, still "
                                          "taken (IMU rates beyond it are refused)")
    max_joint_speed: float = param(10.0, lo=0.01, hi=50.0, unit="rad/s", runtime=True,
                                   desc="joint_states velocities beyond this are dropped (the "
                                        "angles are kept)")
    joint_tolerance: float = param(0.1, lo=0.0, hi=0.5, unit="rad", runtime=True,
                                   desc="joint_states beyond the joint range by more are refused")
    joint_prediction_max: float = param(0.15, lo=0.0, hi=0.5, unit="s", runtime=True,
                                        desc="joints are carried forward along their measured "
                                             "velocities by their age, at most this")
    world_frame: str = param("world", desc="odom / target_pose header frame (fixed)")
    base_frame: str = param("base_link", desc="odom child frame, wrench_cmd frame (fixed)")
    diagnostics_rate: float = param(1.0, lo=0.0, hi=100.0, unit="Hz",
                                    desc="diagnostics messages per second (0 = none)")
    rotor_fault_detection: bool = param(True, runtime=True,
                                        desc="detect a dead rotor from the wrench residual "
                                             "and drop it from the allocation")
    rotor_fault_match: float = param(0.9, lo=0.5, hi=1.0, runtime=True,
                                     desc="cosine the residual must reach with a rotor's "
                                          "column of Q to blame that rotor")
    rotor_fault_loss: float = param(0.3, lo=0.1, hi=1.0, runtime=True,
                                    desc="share of its commanded thrust a rotor must miss (a "
                                         "rotor at half its thrust shows 0.35 ... 0.45)")
    rotor_fault_min_thrust: float = param(2.0, lo=0.1, hi=20.0, unit="N", runtime=True,
                                          desc="smallest missing thrust counted as a loss")
    rotor_fault_time: float = param(0.1, lo=0.0, hi=1.0, unit="s", runtime=True,
                                    desc="the residual must blame one rotor this long")
    takeoff_check_height: float = param(0.3, lo=0.05, hi=2.0, unit="m", runtime=True,
                                        desc="a rotor lost before the CoG was this high above "
                                             "ground_z since arming refuses the take-off "
                                             "(land where it is, disarm)")
    imu_timeout: float = param(0.05, lo=0.01, hi=1.0, unit="s", runtime=True,
                               desc="imu older than this is not used (odom alone; at least 4 "
                                    "periods of the boards' 400 Hz IMU)")
    odom_ride_through: float = param(0.5, lo=0.0, hi=5.0, unit="s", runtime=True,
                                     desc="with a fresh imu, odom gaps up to this (or "
                                          "odom_timeout if longer) are flown on the IMU's dead "
                                          "reckoning without a failsafe")
    target_stream_timeout: float = param(1.0, lo=0.0, hi=60.0, unit="s", runtime=True,
                                         desc="target_pose as a stream (consecutive targets "
                                              "at most this apart, as the mission sends them) "
                                              "that stops this long while armed: failsafe "
                                              "landing (the sender died); a single target is "
                                              "held; 0: never")
    joint_ride_through: float = param(0.5, lo=0.0, hi=5.0, unit="s", runtime=True,
                                      desc="joint_states gaps up to this (or joint_timeout if "
                                           "longer) are flown on the extrapolated form without "
                                           "a failsafe")
    imu_tilt_time: float = param(2.0, lo=0.0, hi=100.0, unit="s", runtime=True,
                                 desc="time constant of the accelerometer's tilt correction "
                                      "of the attitude (0 = off)")
    imu_mocap_time: float = param(0.02, lo=0.0, hi=10.0, unit="s", runtime=True,
                                  desc="time constant pulling the gyro-integrated attitude "
                                       "toward odom's (0 = take odom's)")
    lean_max: float = param(0.2, lo=0.0, hi=0.35, unit="rad", runtime=True,
                            desc="after a rotor loss, the horizontal force the allocation "
                                 "cannot deliver is got by leaning the thrust, at most this "
                                 "far (0 = off)")
    land_level_tilt: float = param(0.035, lo=0.0, hi=0.5, unit="rad", runtime=True,
                                   desc="the failsafe landing holds its height until the "
                                        "measured tilt is below this (at most 1 s), then "
                                        "descends (default 2 deg)")
    land_time_margin: float = param(5.0, lo=0.5, hi=60.0, unit="s", runtime=True,
                                    desc="an IMU descent without odom that detects no "
                                         "touchdown within height / land_speed + this ends "
                                         "with motors off")
    battery_warn_cell: float = param(3.5, lo=3.0, hi=4.2, unit="V", runtime=True,
                                     desc="filtered pack voltage per cell (robot."
                                          "battery_cells) below this: low, arming refused, "
                                          "reported once in flight")
    battery_land_cell: float = param(3.3, lo=2.8, hi=4.1, unit="V", runtime=True,
                                     desc="filtered pack voltage per cell below this while "
                                          "armed: failsafe landing (battery_low)")
    battery_filter_time: float = param(2.0, lo=0.0, hi=30.0, unit="s", runtime=True,
                                       desc="time constant of the pack voltage's low-pass "
                                            "filter (a load sag shorter than this does not "
                                            "count; 0 = the newest sample)")
    battery_resistance: float = param(0.0, lo=0.0, hi=1.0, unit="ohm", runtime=True,
                                      desc="the pack's internal resistance with its wiring: "
                                           "each voltage sample is judged with resistance x "
                                           "the pack current (battery, A) added back, the "
                                           "load sag (0 = the voltage as measured)")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.max_target_tilt >= self.max_tilt:
            raise ConfigError(f"flight_controller: max_target_tilt {self.max_target_tilt} must "
                              f"be below max_tilt {self.max_tilt} (the crash limit)")
        if self.battery_land_cell >= self.battery_warn_cell:
            raise ConfigError(f"flight_controller: battery_land_cell {self.battery_land_cell:g} "
                              f"V must be below battery_warn_cell {self.battery_warn_cell:g} V")
        if self.lean_max + LEAN_OVERSHOOT >= self.max_tilt:
            raise ConfigError(f"flight_controller: max_tilt {self.max_tilt:g} must be above "
                              f"lean_max {self.lean_max:g} + {math.degrees(LEAN_OVERSHOOT):g} "
                              f"deg (after a rotor loss the controller leans that far: it "
                              f"would cut its own motors as a crash)")


@dataclass
class FlightStep:
    """What one control step produced."""

    thrusts: np.ndarray               # (n,) N, link order; zeros while disarmed
    wrench: np.ndarray | None         # (6,) [f N, tau N m] at the CoG, base-link axes; None
    armed: bool                       # after this step
    events: list[str] = field(default_factory=list)  # one-time log lines since the last step
    mode: str = "disarmed"            # disarmed | track | land | land_open_loop | landed
    output: ControlOutput | None = None
    setpoint: np.ndarray | None = None  # (3,) m, world: the CoG setpoint tracked
    #: fault reports of this step, "<kind>: <detected>: <done>"
    #: (:data:`halo_ros.core.interface_spec.FAULT_KINDS`)
    faults: list[str] = field(default_factory=list)


@dataclass
class _Odom:
    t: float
    position: np.ndarray
    quat: np.ndarray
    velocity: np.ndarray  # world axes
    omega: np.ndarray     # body axes


def _norm(a: np.ndarray) -> float:
    """Euclidean norm without overflow warnings (inf for absurd finite values such as 1e300)."""
    x = np.asarray(a, dtype=float).reshape(-1)
    vals = x.tolist()
    if len(vals) == 3:  # the same on three floats (x . x summed in numpy's order)
        a0, a1, a2 = vals
        if math.isnan(a0) or math.isnan(a1) or math.isnan(a2):
            return math.nan
        m = max(abs(a0), abs(a1), abs(a2))
        return math.inf if m > ABSURD else math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    if any(map(math.isnan, vals)):
        return math.nan  # as np.linalg.norm
    m = max(map(abs, vals), default=0.0)  # np.max(np.abs(a)), without its dispatch
    return math.inf if m > ABSURD else math.sqrt(float(x.dot(x)))  # np.linalg.norm's sqrt(x.x)


def tilt_of(quat_xyzw: np.ndarray) -> float:
    """Angle (rad) between the body z axis and the world z axis: 0 level, pi upside-down."""
    if type(quat_xyzw) is list and len(quat_xyzw) == 4:  # (the INS attitude)
        x, y = float(quat_xyzw[0]), float(quat_xyzw[1])
    else:
        x, y, _, _ = np.asarray(quat_xyzw, dtype=float).tolist()
    r22 = 1 - 2 * (x * x + y * y)  # R[2, 2] of quat_to_matrix
    return float(math.acos(min(1.0, max(-1.0, r22))))


class _Refused(ValueError):
    """An input that is refused: ``category`` (counted) and the detail."""

    def __init__(self, category: str, detail: str) -> None:
        super().__init__(f"{category}: {detail}")
        self.category = category


def _finite(values: object, what: str, size: int) -> np.ndarray:
    a = np.asarray(values, dtype=float).reshape(-1)
    if a.shape != (size,):
        raise _Refused("shape", f"{what} needs {size} values, got {a.size}")
    if not all(map(math.isfinite, a.tolist())):  # np.isfinite(a).all(), without its dispatch
        raise _Refused("non-finite", f"{what}")
    return a


def _three(values: object) -> list[float] | None:
    """Three Python floats of a (3,) array or a 3-sequence of numbers (None: anything else;
    NaN and inf pass: the caller's bounds refuse them)."""
    if isinstance(values, np.ndarray):
        return values.tolist() if values.shape == (3,) and values.dtype.kind == "f" else None
    if isinstance(values, (list, tuple)) and len(values) == 3:
        try:
            return [float(values[0]), float(values[1]), float(values[2])]
        except (TypeError, ValueError):
            return None
    return None


def _unit_quat(q: object, what: str) -> np.ndarray:
    a = _finite(q, what, 4)
    n = math.sqrt(float(a.dot(a)))  # np.linalg.norm(a), without its dispatch
    if abs(n - 1.0) > QUAT_NORM_TOL:
        raise _Refused("quaternion", f"{what} norm {n:.3g} is not 1")
    return a / n


def _carry(q: np.ndarray, qd: np.ndarray, dt: float, lo: float, hi: float) -> np.ndarray:
    """``np.clip(q + qd dt, lo, hi)`` (as np.minimum(np.maximum(...))) of finite joint angles
    and rates: a copy of ``q`` when the joints are at rest (every rate 0, which adds a signed
    zero: ``q`` itself unless an angle is 0) and inside [lo, hi] (which the clip keeps)."""
    qs = q.tolist()
    if not any(qd.tolist()) and 0.0 not in qs and lo <= min(qs) and max(qs) <= hi:
        return q.copy()
    return np.minimum(np.maximum(q + qd * dt, lo), hi)


def _equal(a: np.ndarray, b: np.ndarray) -> bool:
    """``np.array_equal(a, b)`` of two float arrays, on Python floats (cheaper for a few
    values; NaN equals nothing, as there)."""
    return a.shape == b.shape and a.tolist() == b.tolist()


def slew(quat_from: np.ndarray, quat_to: np.ndarray, max_angle: float) -> np.ndarray:
    """[x, y, z, w] rotated from ``quat_from`` toward ``quat_to`` by at most ``max_angle`` rad
    (about the axis of the relative rotation)."""
    if _equal(np.asarray(quat_from), np.asarray(quat_to)):
        return quat_to
    Ra, Rb = quat_to_matrix(quat_from), quat_to_matrix(quat_to)
    r = so3_log(Ra.T @ Rb)
    a = float(np.linalg.norm(r))
    if a <= max_angle:
        return quat_normalize(quat_to)
    K = skew(r / a)
    step = np.eye(3) + math.sin(max_angle) * K + (1.0 - math.cos(max_angle)) * K @ K
    return quat_normalize(matrix_to_quat(Ra @ step))


class SetpointLimiter:
    """A CoG setpoint that follows a goal with bounded speed (m/s) and acceleration (m/s^2).

    Each :meth:`step` the setpoint velocity moves (by at most ``accel dt``) toward the goal's own
    velocity plus an approach speed min(speed, ~sqrt(2 accel d), d / dt) along the remaining
    distance d, its norm clipped to ``speed``: a step is flown as a bang-coast-bang profile that
    stops on the goal, a goal moving within the bounds is tracked with its velocity.

    :attr:`acceleration` (m/s^2, world) is the feed-forward of the setpoint after a step. While
    it is :attr:`following` a moving goal (within ``FOLLOW_DISTANCE`` of it, its velocity within
    ``FOLLOW_SPEED`` of the goal's, the goal slower than ``speed``) it is the goal's own
    acceleration (``goal_acceleration``, clipped to ``accel``); otherwise (a held goal's step
    profile, catching up, a goal faster than the bounds) it is the setpoint's own velocity
    change over the step. So the controller is fed the acceleration of what it tracks, never
    the raw target's on top of a limited profile. (Not "was a bound clipped this step": a goal
    streamed slower than the control rate moves in jumps that the acceleration bound smooths
    nearly every step, and the velocity change would feed those jumps forward.)
    """

    #: m: a setpoint farther from its goal is still approaching it (not following)
    FOLLOW_DISTANCE = 0.05
    #: m/s: a setpoint velocity farther from the goal's is not following it
    FOLLOW_SPEED = 0.1

    def __init__(self, speed: float, accel: float) -> None:
        self.speed, self.accel = float(speed), float(accel)
        self.position = np.zeros(3)
        self.velocity = np.zeros(3)
        self.goal = np.zeros(3)
        self.goal_velocity = np.zeros(3)
        self.goal_acceleration = np.zeros(3)
        self.acceleration = np.zeros(3)
        self.following = False
        self._t: float | None = None

    def reset(self, position: np.ndarray) -> None:
        """Setpoint and goal at ``position``, at rest."""
        self.position = np.array(position, dtype=float)
        self.goal = self.position.copy()
        self.velocity = np.zeros(3)
        self.goal_velocity = np.zeros(3)
        self.goal_acceleration = np.zeros(3)
        self.acceleration = np.zeros(3)
        self.following = False
        self._t = None

    def _braking_speed(self, d: float, dt: float) -> float:
        """The speed from which braking at ``accel`` in steps of ``dt`` stops within ``d`` m:
        n a dt with a dt^2 n (n + 1) / 2 = d (the discrete form of sqrt(2 a d))."""
        adt = self.accel * dt
        return adt * (math.sqrt(0.25 + 2.0 * d / (adt * dt)) - 0.5)

    def step(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """Advance to ``now`` (s); returns (position m, velocity m/s), world. The 3-vector
        algebra runs on Python floats, per component, with numpy's operations in numpy's order
        (the same values as on arrays, without their per-operation cost)."""
        dt = 0.0 if self._t is None else min(max(now - self._t, 0.0), 0.1)
        self._t = now
        v0, v1, v2 = self.velocity.tolist()
        g0, g1, g2 = self.goal_velocity.tolist()
        if dt <= 0.0 or (not (v0 or v1 or v2) and not (g0 or g1 or g2)
                         and _equal(self.goal, self.position)):
            if dt > 0.0:
                self.acceleration = np.zeros(3)
                self.following = False
            return self.position.copy(), self.velocity.copy()  # at rest on the goal
        p0, p1, p2 = self.position.tolist()
        q0, q1, q2 = self.goal.tolist()
        e0, e1, e2 = q0 - p0, q1 - p1, q2 - p2
        d = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        w0, w1, w2 = g0, g1, g2
        if d > 0.0:
            approach = min(self.speed, self._braking_speed(d, dt), d / dt)
            w0, w1, w2 = w0 + e0 / d * approach, w1 + e1 / d * approach, w2 + e2 / d * approach
        n = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        if n > self.speed:
            k = self.speed / n
            w0, w1, w2 = w0 * k, w1 * k, w2 * k
        a0, a1, a2 = w0 - v0, w1 - v1, w2 - v2
        n = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        if n > self.accel * dt:
            k = self.accel * dt / n
            a0, a1, a2 = a0 * k, a1 * k, a2 * k
        v0, v1, v2 = v0 + a0, v1 + a1, v2 + a2
        self.velocity = np.array([v0, v1, v2])
        gv = math.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
        ga = self.goal_acceleration.tolist()
        s0, s1, s2 = v0 - g0, v1 - g1, v2 - g2
        self.following = bool(
            (gv > 0.0 or any(ga)) and gv < self.speed and d <= self.FOLLOW_DISTANCE
            and math.sqrt(s0 * s0 + s1 * s1 + s2 * s2) <= self.FOLLOW_SPEED)
        if self.following:
            n = math.sqrt(ga[0] * ga[0] + ga[1] * ga[1] + ga[2] * ga[2])
            if n > self.accel:
                k = self.accel / n
                ga = [ga[0] * k, ga[1] * k, ga[2] * k]
            self.acceleration = np.array(ga)
        else:
            self.acceleration = np.array([a0 / dt, a1 / dt, a2 / dt])
        self.position = np.array([p0 + v0 * dt, p1 + v1 * dt, p2 + v2 * dt])
        return self.position.copy(), self.velocity.copy()


class FlightCore:
    """Arming, input validation, envelope, failsafe and one control step (module doc)."""

    def __init__(self, robot: RobotParams, params: FlightParams | None = None) -> None:
        self.robot = robot
        self.params = params or FlightParams()
        p = self.params
        self.n = robot.n_links
        self.controller = FlightController(robot, p)
        self.target_velocity = TargetVelocity(p.target_velocity_max, TARGET_STREAM_GAP)
        self.setpoint = SetpointLimiter(p.max_target_speed, p.max_target_accel)
        self.target_quat = np.array([0.0, 0.0, 0.0, 1.0])   # accepted target attitude
        self.setpoint_quat = self.target_quat.copy()           # the attitude tracked
        self.armed = False
        self.failsafe_active = ""   # "" or the reason (latched until disarm / re-arm)
        self._target_stream = False  # it came within target_stream_timeout of the previous
        self.failsafe_overrun = math.nan  # s between the deadline and the failsafe start
        self.failsafe_first_cycle = False
        self.crash = ""             # "" or why the last crash cut happened
        self._odom: _Odom | None = None
        self._joints: tuple[float, np.ndarray, np.ndarray | None] | None = None
        self._cog_hist: deque[tuple[float, list[float]]] = deque()  # (odom receipt s, CoG m)
        self.rejected: dict[str, dict[str, int]] = {k: {} for k in INPUTS}
        self.last_reject: dict[str, str] = {k: "" for k in INPUTS}
        self.dropped_joint_velocities = 0
        self.odom_overspeed = 0  # odom samples beyond max_speed / max_angular_speed (taken)
        self._logged_refusals: dict[tuple[str, str], float] = {}
        self._events: list[str] = []
        self.cycles = 0
        self.infeasible_cycles = 0
        self._t_step: float | None = None
        self._last_out: ControlOutput | None = None
        self.mode = "disarmed"
        self._periods: deque[float] = deque(maxlen=WINDOW)
        self._compute: deque[float] = deque(maxlen=WINDOW)
        # faults
        self.ins = InertialEstimator(robot.gravity, p.imu_mocap_time, p.imu_tilt_time)
        self._imu_t: float | None = None  # receipt time of the latest accepted imu sample
        self._ins_quat = np.array([0.0, 0.0, 0.0, 1.0])  # buffers of the INS measurement
        self._ins_pos = np.zeros(3)
        self._ins_vel = np.zeros(3)
        self._ins_gyro = np.zeros(3)
        self._ins_zero = np.zeros(3)
        self.detector = RotorFaultDetector(
            match=p.rotor_fault_match, min_loss=p.rotor_fault_loss,
            min_thrust=p.rotor_fault_min_thrust, hold=p.rotor_fault_time,
            thrust_lag=p.thrust_lag)
        self._configure_detector()
        self.touchdown = ImuTouchdown(robot.gravity)
        self.dead_rotors: list[int] = []   # 0-based, in the order found
        self.rotor_fault = ""              # "" or the last rotor loss report
        self.fault_log: list[str] = []     # every fault report since start
        self._faults: list[str] = []       # reports of the step under way
        self._fs_mode = "land"             # the failsafe in force (p.failsafe, or land)
        self._max_height = -math.inf       # highest CoG above ground_z since arming, m
        self._ins_landing = False          # the failsafe descent flies on the INS
        self._joint_target: tuple[float, np.ndarray] | None = None  # receipt s, rad
        self._ins_deadline = math.inf      # s: the IMU descent ends by then
        self._level_until = -math.inf      # s: the failsafe landing may wait to level till then
        self.land_request = ""             # "" or why an operator asked to land (till disarm)
        self._lean_vec = (0.0, 0.0)        # after a rotor loss: tan of the lean, world x / y
        self.battery = BatteryMonitor(*self._battery_limits())
        self._battery_source: str | None = None  # the first publisher of battery
        self._other_batteries: dict[str, BatteryMonitor] = {}  # the others, by source
        self.battery_other_samples = 0     # samples from the other publishers
        self._battery_warned = False       # "battery low" said since arming
        self._stale_said: set[str] = set()  # inputs reported stale since arming

    # ------------------------------------------------------------ parameters
    def set_params(self, params: FlightParams) -> None:
        """Apply a validated parameter set at run time (rate, frames: fixed by the node)."""
        self.params = params
        self.controller.set_params(params)
        self.target_velocity.max_speed = params.target_velocity_max
        self.setpoint.speed, self.setpoint.accel = params.max_target_speed, \
            params.max_target_accel
        self.ins.mocap_time, self.ins.tilt_time = params.imu_mocap_time, params.imu_tilt_time
        for b in (self.battery, *self._other_batteries.values()):
            b.configure(*self._battery_limits())
        self._configure_detector()

    def _battery_limits(self) -> tuple[int, float, float, float, float]:
        """:class:`~halo_ros.core.battery.BatteryMonitor`'s arguments from the robot and the
        parameters: cells, warn and land V a cell, filter time s, resistance ohm."""
        p = self.params
        return (self.robot.battery_cells, p.battery_warn_cell, p.battery_land_cell,
                p.battery_filter_time, p.battery_resistance)

    def _configure_detector(self) -> None:
        p, d = self.params, self.detector
        d.match, d.min_loss, d.min_thrust = p.rotor_fault_match, p.rotor_fault_loss, \
            p.rotor_fault_min_thrust
        d.hold, d.thrust_lag = p.rotor_fault_time, p.thrust_lag
        self.controller.fault_detector = d if p.rotor_fault_detection else None

    def set_payload(self, mass: float, offset: np.ndarray | None = None) -> None:
        """Payload feed-forward (Eq. 22-23): mass kg (0 = off), CoG offset m (CoG frame)."""
        self.controller.set_payload(mass, offset)

    @property
    def payload_estimate(self) -> PayloadEstimate:
        """The online estimate of the carried object (mass kg, CoG offset m in base-link axes
        from the ring CoG); back to the configured payload after a disarm."""
        return self.controller.payload_estimate

    def payload_wrench(self) -> np.ndarray | None:
        """The estimated payload's weight as a wrench at the ring CoG, base-link axes:
        [f, p x f] with f = R^T (-m g z) (N, N m) on the latest odom attitude; None while
        disarmed or before odom."""
        if not self.armed or self._odom is None:
            return None
        pe = self.controller.payload_estimate
        R = quat_to_matrix(self._odom.quat)
        f = R.T.dot(np.array([0.0, 0.0, -pe.mass * self.robot.gravity]))  # (R^T @ ...)
        return np.concatenate([f, cross(pe.offset, f)])

    # ---------------------------------------------------------------- inputs
    def _note_overspeed(self, now: float, speed: float, rate: float) -> None:
        """A finite odom faster than ``max_speed`` / ``max_angular_speed`` is a robot that
        really moves fast (or a mocap glitch that the next samples show): it is taken, never
        refused (refusing it would blind the controller exactly when it must brake), and
        reported: counted in diagnostics (inputs WARN), a log line at most once per 5 s."""
        p = self.params
        if speed <= p.max_speed and rate <= p.max_angular_speed:
            return
        self.odom_overspeed += 1
        if self._log_due(now, ("odom", "overspeed")):
            self._events.append(f"odom beyond the envelope (speed {speed:.3g} m/s, max "
                                f"{p.max_speed:g}; angular {rate:.3g} rad/s, max "
                                f"{p.max_angular_speed:g}): taken and controlled, "
                                f"{self.odom_overspeed} so far")

    def _log_due(self, now: float, key: tuple[str, str]) -> bool:
        """True (and noted) when the log line of ``key`` was not said within
        :data:`LOG_PERIOD` s before ``now``: one line per kind, not one per message."""
        t_last = self._logged_refusals.get(key)
        if t_last is not None and now - t_last < LOG_PERIOD:
            return False
        self._logged_refusals[key] = now
        return True

    def refuse(self, now: float, what: str, category: str, detail: str = "") -> str:
        """Count a refused input ``what`` (odom, joint_states, target_pose) by ``category``;
        a log event at most once per 5 s per (input, category). Returns the reason."""
        reason = f"{category}: {detail}" if detail else category
        counts = self.rejected[what]
        counts[category] = counts.get(category, 0) + 1
        self.last_reject[what] = reason
        if self._log_due(now, (what, category)):
            self._events.append(f"refused {what} ({reason}); counted in diagnostics, "
                                f"{counts[category]} so far")
        return reason

    def odom(self, now: float, position: np.ndarray, quat_xyzw: np.ndarray,
             lin_vel_body: np.ndarray, ang_vel_body: np.ndarray, frame_id: str = "world",
             child_frame_id: str = "base_link") -> str:
        """Base-link pose (world) and twist (base-link axes) received at ``now`` (s).
        Returns "" when accepted, else the reason (counted)."""
        p = self.params
        try:
            if frame_id != p.world_frame:
                raise _Refused("frame", f"frame_id {frame_id!r} != {p.world_frame!r}")
            if child_frame_id != p.base_frame:
                raise _Refused("frame", f"child_frame_id {child_frame_id!r} != "
                                        f"{p.base_frame!r}")
            pos = _finite(position, "position", 3)
            quat = _unit_quat(quat_xyzw, "orientation")
            v_body = _finite(lin_vel_body, "linear velocity", 3)
            omega = _finite(ang_vel_body, "angular velocity", 3)
            if _norm(pos) > p.max_position:
                raise _Refused("out of bounds", f"position |p| {_norm(pos):.3g} m > "
                                                f"{p.max_position:g}")
            speed, rate = _norm(v_body), _norm(omega)
            for name, n in (("linear velocity", speed), ("angular velocity", rate)):
                if n == math.inf:  # a component beyond ABSURD: its products overflow to NaN
                    raise _Refused("out of bounds", f"{name} beyond {ABSURD:g} (absurd)")
        except _Refused as exc:
            return self.refuse(now, "odom", exc.category, str(exc).split(": ", 1)[1])
        self._note_overspeed(now, speed, rate)
        v_world = quat_to_matrix(quat).dot(v_body)  # nav_msgs: twist in the child frame (R @ v)
        prev = self._odom
        self._odom = _Odom(now, pos, quat, v_world, omega)
        c = self._ins_offset().copy()  # the INS tracks the CoG: v_cog = v + R (omega x c + dc/dt)
        j = self._joints
        model = self.controller.model

        def cog_point() -> tuple[list[float], list[float]]:
            """This sample's CoG position and velocity (world): computed only if the dead
            reckoning needs them (odom goes stale before the next sample)."""
            R = quat_to_matrix(quat)
            rel = cross(omega, c)
            if j is not None and j[2] is not None and j[2].any():  # the ring transforms
                rel[:2] += model.cog_jacobian(j[1]) @ j[2]
            return (pos + R @ c).tolist(), (v_world + R @ rel).tolist()

        self.ins.odom_point(quat.tolist(), now - prev.t if prev is not None else math.inf,
                            cog_point)
        return ""

    def _ins_offset(self) -> np.ndarray:
        """The CoG from the base link (IMU) in body axes, m, of the last control cycle's form
        (zeros before the first)."""
        st = self.controller.state
        return st.cog if st is not None else self._ins_zero

    def battery_voltage(self, now: float, volts: float, source: str = "",
                        current: float = math.nan) -> None:
        """The flight pack's voltage (V, ``battery``) and current (A, NaN when not measured)
        received at ``now`` (s) from the publisher ``source`` (its GID; "" when there is
        one): the sag ``battery_resistance`` x current added back, filtered and judged by
        :class:`~halo_ros.core.battery.BatteryMonitor` (arming refused when low, a failsafe
        landing when critical in flight); a value that is not finite or not positive is not a
        measurement (counted). Each publisher has its own filter; the lowest fresh one is
        judged (:meth:`judged_battery`)."""
        if self._battery_source is None:
            self._battery_source = source
        if source == self._battery_source:
            self._battery_sample(now, self.battery, float(volts), float(current), source)
            return
        self.battery_other_samples += 1
        b = self._other_batteries.get(source)
        if b is None:
            for k in [k for k, o in self._other_batteries.items()
                      if sample_age(now, o.time) > BATTERY_TIMEOUT]:
                del self._other_batteries[k]  # gone (a restarted bridge's old GID)
            b = self._other_batteries[source] = BatteryMonitor(*self._battery_limits())
            self._events.append(f"battery from {len(self._other_batteries) + 1} publishers "
                                f"(another: {source or '?'}): each filtered, the lowest fresh "
                                f"one judged; their samples counted in diagnostics")
        self._battery_sample(now, b, float(volts), float(current), source)

    def _battery_sample(self, now: float, b: BatteryMonitor, volts: float, current: float,
                        source: str) -> None:
        """``volts`` into ``b``; one that is not taken as it came is said (at most once per
        5 s per kind) with its count."""
        v0 = b.voltage
        took = b.sample(now, volts, current)
        if not took:
            return
        if self._log_due(now, ("battery", took)):
            src = f" from {source}" if source else ""
            if took == UNMEASURED:
                self._events.append(f"battery{src}: voltage {volts:g} V is {took}: ignored, "
                                    f"{b.unmeasured} so far (diagnostics: unmeasured)")
            else:
                self._events.append(f"battery{src}: voltage {volts:g} V is more than "
                                    f"{CELL_STEP:g} V a cell from the filtered {v0:.3f} V: "
                                    f"filtered as that far, {b.clipped} so far (diagnostics: "
                                    f"clipped)")
    def judged_battery(self, now: float) -> BatteryMonitor:
        """The monitor the battery rules read at ``now``: of the publishers' monitors with a
        sample younger than ``BATTERY_TIMEOUT``, the lowest filtered voltage; else the first
        publisher's (:attr:`battery`)."""
        b = self.battery
        for o in self._other_batteries.values():
            if sample_age(now, o.time) <= BATTERY_TIMEOUT and (
                    sample_age(now, b.time) > BATTERY_TIMEOUT or o.voltage < b.voltage):
                b = o
        return b

    def imu(self, now: float, gyro: np.ndarray, accel: np.ndarray) -> str:
        """An IMU sample of ``base_link`` received at ``now`` (s): body rates ``gyro`` (rad/s)
        and specific force ``accel`` (m/s^2, +g up at rest), FLU body axes. Fused into the
        attitude (gyro integration, accelerometer tilt, odom), its rates damp the attitude loop
        and it dead-reckons position and velocity without odom. Returns "" when accepted, else
        the reason (counted): not 3 finite values, a rate beyond ``max_angular_speed``, a
        specific force beyond ``MAX_ACCEL``."""
        g, a = _three(gyro), _three(accel)
        if g is None or a is None or not (
                math.sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2])
                <= self.params.max_angular_speed
                and math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]) <= MAX_ACCEL):
            try:  # (NaN and inf fail the bounds above: the checks with the reasons)
                ga = _finite(gyro, "gyro", 3)
                aa = _finite(accel, "accel", 3)
                if _norm(ga) > self.params.max_angular_speed:
                    raise _Refused("out of bounds", f"rate {_norm(ga):.3g} rad/s > "
                                                    f"{self.params.max_angular_speed:g}")
                if _norm(aa) > MAX_ACCEL:
                    raise _Refused("out of bounds", f"specific force {_norm(aa):.3g} m/s^2 > "
                                                    f"{MAX_ACCEL:g}")
            except _Refused as exc:
                return self.refuse(now, "imu", exc.category, str(exc).split(": ", 1)[1])
            g, a = ga.tolist(), aa.tolist()
        self._imu_t = now
        self.ins.imu(now, g, a, propagate=True, offset=self._ins_offset().tolist())
        return ""

    def joint_targets(self, now: float, q: np.ndarray) -> str:
        """The joint targets the planner sent (rad, joint order) at ``now`` (s): without
        joint_states the form is extrapolated toward them at the servo speed. Returns "" or
        the reason (counted)."""
        try:
            qa = _finite(q, "joint targets", self.n)
        except _Refused as exc:
            return self.refuse(now, "joint_targets", exc.category, str(exc).split(": ", 1)[1])
        self._joint_target = (now, np.clip(qa, self.robot.joint_min, self.robot.joint_max))
        return ""

    def imu_fresh(self, now: float) -> bool:
        """An IMU sample younger than ``imu_timeout`` (receipt time) and an attitude."""
        return (self.ins.quat is not None
                and sample_age(now, self._imu_t) <= self.params.imu_timeout)

    def odom_limit(self, now: float) -> float:
        """s of odom age beyond which the failsafe starts: ``odom_timeout``, or with a fresh
        IMU the longer of it and ``odom_ride_through``."""
        return self._odom_limit(self.imu_fresh(now))

    def _odom_limit(self, imu_ok: bool) -> float:
        """:meth:`odom_limit` with the IMU's freshness ``imu_ok`` already known."""
        p = self.params
        return max(p.odom_timeout, p.odom_ride_through) if imu_ok else p.odom_timeout

    def joint_limit(self) -> float:
        """s of joint_states age beyond which the failsafe starts: the longer of
        ``joint_timeout`` and ``joint_ride_through``."""
        p = self.params
        return max(p.joint_timeout, p.joint_ride_through)

    def joints(self, now: float, q: np.ndarray, qdot: np.ndarray | None = None) -> str:
        """Measured joint angles (rad, joint order) and optionally velocities (rad/s) received
        at ``now`` (s). Returns "" when accepted, else the reason (counted)."""
        p, r = self.params, self.robot
        try:
            qa = _finite(q, "joint angles", self.n)
            lo, hi = r.joint_min - p.joint_tolerance, r.joint_max + p.joint_tolerance
            bad = [i + 1 for i, x in enumerate(qa.tolist()) if not lo <= x <= hi]
            if bad:
                raise _Refused("range", f"joint(s) {bad} outside the joint range "
                                        f"[{r.joint_min:.3f}, {r.joint_max:.3f}] by more than "
                                        f"{p.joint_tolerance} rad")
        except _Refused as exc:
            return self.refuse(now, "joint_states", exc.category, str(exc).split(": ", 1)[1])
        qd = None
        if qdot is not None and len(qdot):
            v = np.asarray(qdot, dtype=float).reshape(-1)
            vals = v.tolist()  # the checks on Python floats (cheaper for a few joints)
            if v.shape == qa.shape and all(map(math.isfinite, vals)) \
                    and max(map(abs, vals)) <= p.max_joint_speed:
                qd = v
            else:
                self.dropped_joint_velocities += 1
        self._joints = (now, qa, qd)
        return ""

    def target(self, now: float, stamp: float | None, position: np.ndarray,
               quat_xyzw: np.ndarray, frame_id: str = "world") -> str:
        """Desired CoG position and base-link attitude (world), stamped ``stamp`` (s; None or 0
        = unstamped: ``now``), received at ``now``. Returns "" or the reason (counted)."""
        p = self.params
        try:
            if frame_id != p.world_frame:
                raise _Refused("frame", f"frame_id {frame_id!r} != {p.world_frame!r}")
            pos = _finite(position, "position", 3)
            quat = _unit_quat(quat_xyzw, "orientation")
            if _norm(pos) > p.max_position:
                raise _Refused("out of bounds", f"position |p| {_norm(pos):.3g} m > "
                                                f"{p.max_position:g}")
            floor = p.ground_z - p.max_target_depth
            if pos[2] < floor:
                raise _Refused("under the ground", f"CoG z {pos[2]:.3g} m < ground_z "
                                                   f"{p.ground_z:g} - max_target_depth "
                                                   f"{p.max_target_depth:g}; previous target "
                                                   f"kept")
            tilt = tilt_of(quat)
            if tilt > p.max_target_tilt:
                raise _Refused("tilt", f"attitude tilted {math.degrees(tilt):.1f} deg > "
                                       f"max_target_tilt {math.degrees(p.max_target_tilt):.1f}")
        except _Refused as exc:
            return self.refuse(now, "target_pose", exc.category, str(exc).split(": ", 1)[1])
        prev = self.target_velocity.received
        self.target_velocity.update(stamp if stamp else now, now, pos)
        self.setpoint.goal = pos.copy()
        self.target_quat = quat
        self._target_stream = prev is not None and now - prev <= p.target_stream_timeout
        return ""

    # ------------------------------------------------------------------- arm
    def arm(self, now: float, on: bool, twins: Sequence[str] = ()) -> tuple[bool, str]:
        """Arm (needs fresh inputs, tilt within max_tilt, a non-singular form, and no other
        node of this controller's name in the graph: ``twins``, their fully-qualified names)
        or disarm (always succeeds). Returns (success, message)."""
        if not on:
            was = self.armed
            self._disarm("disarm requested")
            self.failsafe_active = ""  # acknowledged (an automatic disarm keeps it shown)
            self.crash = ""
            return True, "disarmed" if was else "already disarmed"
        if self.armed:
            return True, "already armed"
        reason = (f"another node named {twins[0]} is in the graph ({len(twins) + 1} in all): "
                  f"one flight controller per robot" if twins else self._arm_refusal(now))
        if reason:
            self._events.append(f"arming refused: {reason}")
            return False, f"refused: {reason}"
        self.armed = True
        self.mode = "track"
        self._target_stream = False  # a stream from before this arming is not watched
        self.failsafe_active = ""
        self.land_request = ""
        self.crash = ""
        self._cog_hist.clear()
        self.dead_rotors = []
        self.rotor_fault = ""
        self._max_height = -math.inf
        self._ins_landing = False
        self._lean_vec = (0.0, 0.0)
        self._battery_warned = False
        self._stale_said.clear()
        self.touchdown.reset()
        self._events.append("armed: holding the current pose")
        return True, "armed"

    @property
    def landing(self) -> str:
        """Why a landing is under way ("" when none): the failsafe's reason, else an
        operator's request (:meth:`land`)."""
        return self.failsafe_active or self.land_request

    def land(self, now: float) -> tuple[bool, str]:
        """An operator's "land now" (``flight_controller/land``): while armed, the landing of
        the failsafe (level first, down at ``land_speed`` where it is, disarm at touchdown),
        whatever ``target_pose`` says; a stale-input failsafe still takes over. Returns
        (success, message)."""
        if not self.armed:
            return False, "not armed"
        if self.landing:
            return True, f"already landing ({self.landing})"
        self.land_request = f"requested at {now:.2f} s"
        self._events.append(f"landing {self.land_request}: descending at land_speed "
                            f"{self.params.land_speed:g} m/s where it is; disarm at touchdown")
        return True, f"landing at {self.params.land_speed:g} m/s"

    def _arm_refusal(self, now: float) -> str:
        p = self.params
        odom_age, joint_age = self.ages(now)
        if odom_age > p.odom_timeout:
            return f"odom is stale or missing (age {odom_age:.3g} s)"
        if joint_age > p.joint_timeout:
            return f"joint_states are stale or missing (age {joint_age:.3g} s)"
        b = self.judged_battery(now)
        state = b.state(now)
        if state in (LOW, CRITICAL):
            return (f"battery at {b.describe()}, below battery_warn_cell "
                    f"{p.battery_warn_cell:.2f} V: charge or change the pack")
        if state == MISMATCH:
            return (f"battery at {b.describe()}, above {CELL_MAX:g} V a cell: the pack has "
                    f"more cells than robot.battery_cells says")
        tilt = tilt_of(self._odom.quat)  # type: ignore[union-attr]
        if tilt > p.max_tilt:
            return f"tilted {math.degrees(tilt):.1f} deg > max_tilt " \
                   f"{math.degrees(p.max_tilt):.1f} deg"
        meas = self._measurement(now)
        c = self.controller
        c.reset()
        c.restore_rotors()
        self.detector.reset()
        c.hold_here(meas)  # type: ignore[arg-type]
        if c.allocator.singular:
            return (f"singular form: w = {c.allocator.manipulability:.3g} < "
                    f"{p.min_manipulability}")
        self.target_quat = c.target_quat.copy()
        self.setpoint_quat = c.target_quat.copy()
        self.setpoint.reset(c.target_position)
        self.target_velocity = TargetVelocity(p.target_velocity_max, TARGET_STREAM_GAP)
        return ""

    def _disarm(self, why: str) -> None:
        was = self.armed
        self.armed = False
        self.land_request = ""
        self.mode = "disarmed"
        self.controller.reset()
        if was:
            self._events.append(f"disarmed: {why}")

    # ----------------------------------------------------------------- cycle
    def ages(self, now: float) -> tuple[float, float]:
        """Receipt ages (s) of the latest accepted odom and joints.

        inf if none, and inf if the clock went back past the receipt (a restarted simulation, a
        replayed /clock): a sample from "the future" is not fresh, so the failsafe still fires.
        """
        odom_age = sample_age(now, self._odom.t if self._odom else None)
        joint_age = sample_age(now, self._joints[0] if self._joints else None)
        return odom_age, joint_age

    def _measurement(self, now: float, imu_ok: bool | None = None) -> Measurement | None:
        """The cycle's measurement: odom's pose and twist (attitude and rates from the IMU
        when it is fresh; position and velocity dead-reckoned by it once odom is older than
        ``odom_timeout``) and the joints: carried along their measured velocities by their
        age (at most ``joint_prediction_max``) while fresh; once older than ``joint_timeout``,
        moved from the last sample toward the last joint target at the servo speed (the
        farthest joint at ``servo_speed``, the others in proportion, as the ring moves) for
        the sample's age, which ends on the target (its servo time), then held. ``imu_ok``:
        :meth:`imu_fresh` at ``now``, if the caller has it."""
        if self._odom is None or self._joints is None:
            return None
        o = self._odom
        p = self.params
        t_joints, q, qd = self._joints
        age = max(now - t_joints, 0.0)
        target = self._joint_target
        if age > p.joint_timeout and target is not None:
            d = target[1] - q
            far = float(np.max(np.abs(d)))
            reach = self.robot.servo_speed * age
            q = q + d * (reach / far) if far > reach else target[1]
        elif qd is not None:  # carry the joints over a late sample along the measured velocities
            q = _carry(q, qd, min(age, p.joint_prediction_max), self.robot.joint_min,
                       self.robot.joint_max)
        pos, quat, vel, omega = o.position, o.quat, o.velocity, o.omega
        if self.imu_fresh(now) if imu_ok is None else imu_ok:
            ins = self.ins
            self._ins_quat[:] = ins.quat
            self._ins_gyro[:] = ins.gyro
            quat, omega = self._ins_quat, self._ins_gyro
            if now - o.t > p.odom_timeout:  # the base link from the dead-reckoned CoG
                st = self.controller.model.update(q)
                R = quat_to_matrix(quat)
                dc = np.zeros(3)
                if qd is not None:
                    dc[:2] = self.controller.model.cog_jacobian(q) @ qd
                self._ins_pos[:] = np.asarray(ins.position) - R @ st.cog
                self._ins_vel[:] = np.asarray(ins.velocity) - R @ (cross(omega, st.cog) + dc)
                pos, vel = self._ins_pos, self._ins_vel
        return Measurement(pos, quat, vel, omega, q, qd)

    def _impact(self, cog: np.ndarray) -> str:
        """The CoG's acceleration from its positions (model CoG of the latest odom and joints)
        over three samples >= impact_window apart (receipt times): beyond max_impact_accel =
        an impact. The CoG, not the base link: the base link moves relative to the CoG while
        the ring transforms, the CoG only under external force."""
        p, o = self.params, self._odom
        if p.max_impact_accel <= 0.0 or o is None:
            return ""
        c = cog.tolist()  # (3 floats: the algebra below per component, as numpy's)
        if not all(map(math.isfinite, c)):
            return ""
        hist = self._cog_hist
        if hist and hist[-1][0] == o.t:
            return ""  # no new odom since the last step
        hist.append((o.t, c))
        w = p.impact_window
        while hist[0][0] < o.t - 3.5 * w:
            hist.popleft()
        t2, p2 = hist[-1]
        s1 = next((s for s in reversed(hist) if s[0] <= t2 - w), None)
        s0 = None if s1 is None else next((s for s in reversed(hist) if s[0] <= s1[0] - w),
                                          None)
        if s1 is None or s0 is None:
            return ""
        d21, d10 = t2 - s1[0], s1[0] - s0[0]
        p1, p0 = s1[1], s0[1]
        a0 = (p2[0] - p1[0]) / d21 - (p1[0] - p0[0]) / d10
        a1 = (p2[1] - p1[1]) / d21 - (p1[1] - p0[1]) / d10
        a2 = (p2[2] - p1[2]) / d21 - (p1[2] - p0[2]) / d10
        acc = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2) / (0.5 * (t2 - s0[0]))
        if acc > p.max_impact_accel:
            return (f"impact: CoG acceleration {acc:.3g} m/s^2 > max_impact_accel "
                    f"{p.max_impact_accel:g}")
        return ""

    def _crash_reason(self, now: float, imu_ok: bool) -> str:
        """Why the measured tilt is a crash ("" if it is not); ``imu_ok``: :meth:`imu_fresh`
        at ``now``."""
        o = self._odom
        if imu_ok:
            quat = self.ins.quat
        elif o is None or sample_age(now, o.t) > self.params.odom_timeout:
            return ""
        else:
            quat = o.quat
        tilt = tilt_of(quat)  # type: ignore[arg-type]
        if tilt > self.params.max_tilt:
            return (f"tilt {math.degrees(tilt):.1f} deg > max_tilt "
                    f"{math.degrees(self.params.max_tilt):.1f} deg")
        return ""

    def step(self, now: float) -> FlightStep:
        """One control cycle at ``now`` (s)."""
        self.cycles += 1
        events = self._events
        self._events = []
        if not self.armed:
            self._t_step = now
            return self._out(np.zeros(self.n), None, False, events, "disarmed")
        imu_ok = self.imu_fresh(now)  # (no input arrives within the step: one value)
        crash = self._crash_reason(now, imu_ok)
        if crash:
            self.crash = crash
            self._disarm(f"crash detected ({crash}): motors off")
            self._t_step = now
            return self._out(np.zeros(self.n), None, False, events, "disarmed")
        out = self._control(now, imu_ok)
        self._t_step = now
        if out is None:  # cut
            return self._out(np.zeros(self.n), None, False, events, "disarmed")
        impact = self._impact(out.cog)
        if impact:
            self.crash = impact
            self._disarm(f"crash detected ({impact}): motors off")
            return self._out(np.zeros(self.n), None, False, events, "disarmed")
        self._last_out = out
        if out.allocation is not None and not out.allocation.feasible:
            self.infeasible_cycles += 1
        self.mode = out.mode
        if out.mode == "landed":
            why = self.controller.landed_reason or "landed"
            what = "failsafe landing" if self.failsafe_active else "landing"
            self._events.append(f"{what}: {why}")
            self._disarm(f"{what} ended: {why}")
            return self._out(np.zeros(self.n), None, False, events, "landed", out)
        cog_z = float(out.cog[2])
        if not math.isnan(cog_z):  # (NaN open loop)
            self._max_height = max(self._max_height, cog_z - self.params.ground_z)
        dead = self.controller.detected_rotor
        if dead >= 0 and self.controller.rotor_available[dead]:
            self._rotor_lost(now, dead)
        sp = self.controller.target_position.copy()
        return self._out(out.thrusts.copy(), out.wrench.copy(), True, events, out.mode, out, sp)

    def _out(self, thrusts: np.ndarray, wrench: np.ndarray | None, armed: bool,
             events: list[str], mode: str, out: ControlOutput | None = None,
             sp: np.ndarray | None = None) -> FlightStep:
        faults, self._faults = self._faults, []
        return FlightStep(thrusts, wrench, armed, events + self._take_events(), mode, out, sp,
                          faults)

    def _report(self, kind: str, text: str) -> None:
        """A fault: one log line (what was detected, what is done) and one report."""
        self._events.append(text)
        line = f"{kind}: {text}"
        self._faults.append(line)
        self.fault_log.append(line)

    def _rotor_lost(self, now: float, i: int) -> None:
        """Rotor ``i`` (0-based) found dead: out of the allocation; at take-off (the CoG never
        ``takeoff_check_height`` above ground_z since arming) the take-off is refused."""
        d, c = self.detector, self.controller
        c.drop_rotor(i)
        self.dead_rotors.append(i)
        left = int(c.rotor_available.sum())
        what = (f"rotor {i + 1} lost (wrench residual matches its column of Q: cosine "
                f"{d.cosine:.2f}, {d.loss:.1f} N of its {d.loss / max(d.share, 1e-9):.1f} N "
                f"missing)")
        self.rotor_fault = what
        if self._max_height < self.params.takeoff_check_height and not self.failsafe_active:
            self._fs_mode = "land"
            self.failsafe_active = f"take-off refused: {what}"
            self._report(TAKEOFF_REFUSED, f"take-off refused: {what} with the CoG at most "
                         f"{max(self._max_height, 0.0):.2f} m up: dropped from the allocation, "
                         f"landing where it is, disarm at touchdown")
            return
        self._report(ROTOR_LOSS, f"{what}: dropped from the allocation, flying on {left} "
                     f"rotors (roll, pitch and thrust held, yaw given up)")

    def _take_events(self) -> list[str]:
        ev, self._events = self._events, []
        return ev

    def _control(self, now: float, imu_ok: bool) -> ControlOutput | None:
        p = self.params
        odom_age, joint_age = self.ages(now)
        stale_odom = odom_age > self._odom_limit(imu_ok)
        stale_joints = joint_age > self.joint_limit()
        if (stale_odom or stale_joints) and not self.failsafe_active:
            self._start_failsafe(now, stale_odom, odom_age, joint_age, imu_ok)
        elif stale_odom or stale_joints:
            self._stale_in_landing(stale_odom, stale_joints, odom_age, joint_age, imu_ok)
        if not self.landing and self._target_stream and p.target_stream_timeout > 0.0:
            gap = now - self.target_velocity.received  # type: ignore[operator]  # (streamed)
            if gap > p.target_stream_timeout:
                self._target_stream_lost(now, gap)
        if self.battery.cells > 0 and not self.landing:
            self._check_battery(now)
        meas = self._measurement(now, imu_ok)
        c = self.controller
        if self.landing:
            if self.failsafe_active and self._fs_mode == "cut":
                self._disarm(f"failsafe cut: {self.failsafe_active}")
                return None
            if not stale_odom and meas is not None:
                if self._ins_landing:  # odom is back: land on it
                    self._ins_landing = False
                    c.pose_touchdown = True
                self._begin_landing(now, meas)
                return c.compute(now, meas)
            if imu_ok and meas is not None:
                return self._ins_land(now, meas)
            return c.compute_open_loop(now)
        self.setpoint.goal_velocity = self.target_velocity.velocity(now)
        self.setpoint.goal_acceleration = self.target_velocity.acceleration(now)
        dt = min(max(now - self._t_step, 0.0), 0.1) if self._t_step is not None else 0.0
        sp, v_sp = self.setpoint.step(now)
        self.setpoint_quat = slew(self.setpoint_quat, self.target_quat,
                                  p.max_target_rate * dt)
        quat = self.setpoint_quat
        if self.dead_rotors and meas is not None:
            quat = self._lean(dt, meas)
        c.set_target(sp, quat, v_sp, self.setpoint.acceleration)
        return c.compute(now, meas)  # type: ignore[arg-type]

    def _lean(self, dt: float, meas: Measurement) -> np.ndarray:
        """The attitude target after a rotor loss: level at the measured heading (yaw is given
        up), leaned toward the horizontal force the allocation could not deliver in the last
        cycle (world axes), as a multirotor tilts its thrust: the lean (tan of the tilt) moves
        by that force over the weight with the time constant ``LEAN_TIME`` (so it follows the
        demand, the delivered part being ~ weight x lean), at most ``lean_max`` rad."""
        c, p = self.controller, self.params
        R = quat_to_matrix(meas.quat)
        out = self._last_out
        alloc = out.allocation if out is not None else None
        lx, ly = self._lean_vec
        if alloc is not None and dt > 0.0:
            u = R @ alloc.unallocated[:3]  # world
            k = min(dt / LEAN_TIME, 1.0) / ((c.model.mass + c.payload.mass) * self.robot.gravity)
            lx, ly = lx + k * float(u[0]), ly + k * float(u[1])
            n = math.hypot(lx, ly)
            # a spinning ring's missing direction turns with it (no lean); none near the ground
            spin = abs(float(meas.omega[2]) if meas.omega is not None else 0.0)
            height = float(c.last.cog[2]) - p.ground_z if c.last is not None else 0.0
            cap = math.tan(p.lean_max) * min(max(1.0 - spin / LEAN_SPIN, 0.0), 1.0) \
                * min(max(height / LEAN_HEIGHT, 0.0), 1.0)
            if n > cap:
                lx, ly = (lx * cap / n, ly * cap / n) if n > 0.0 else (0.0, 0.0)
            self._lean_vec = (lx, ly)
        yaw = math.atan2(R[1, 0], R[0, 0])
        q_yaw = np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])
        n = math.hypot(lx, ly)
        if n <= 0.0:
            return q_yaw
        half = 0.5 * math.atan(n)  # about z x (lx, ly): the body z axis tilts toward them
        s = math.sin(half) / n
        q_lean = np.array([-ly * s, lx * s, 0.0, math.cos(half)])
        x1, y1, z1, w1 = q_lean.tolist()
        x2, y2, z2, w2 = q_yaw.tolist()
        return np.array([w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                         w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                         w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
                         w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2])

    def _start_failsafe(self, now: float, stale_odom: bool, odom_age: float,
                        joint_age: float, imu_ok: bool) -> None:
        p = self.params
        what = "odom" if stale_odom else "joint_states"
        age = odom_age if stale_odom else joint_age
        timeout = self._odom_limit(imu_ok) if stale_odom else self.joint_limit()
        self.failsafe_overrun = age - timeout
        prev = now - self._t_step if self._t_step is not None else math.inf
        self.failsafe_first_cycle = bool(self.failsafe_overrun <= prev)
        self.failsafe_active = f"{what} stale ({age:.3f} s)"
        self._stale_said.add(what)
        self._fs_mode = p.failsafe
        head = f"failsafe {p.failsafe}: {self.failsafe_active}"
        if p.failsafe == "cut":
            done = "motors off, disarm"
        elif not stale_odom:
            done = ("landing upright at land_speed on the pose, the form extrapolated toward "
                    "the last joint target for at most its servo time then held; disarm at "
                    "touchdown")
        elif imu_ok:
            done = ("descending at land_speed on the IMU (attitude from gyro and "
                    "accelerometer, position and vertical speed dead-reckoned); disarm at the "
                    "touchdown the accelerometer and the thrust detect")
        else:
            done = ("no IMU: open-loop descent along the last good attitude, motors off when "
                    "the dead-reckoned height reaches ground_z")
        self._report(ODOM_LOST if stale_odom else JOINT_FEEDBACK_LOST, f"{head}: {done}")

    def _stale_in_landing(self, stale_odom: bool, stale_joints: bool, odom_age: float,
                          joint_age: float, imu_ok: bool) -> None:
        """An input lost during a failsafe landing started by another cause: reported once
        per arming (the landing goes on, on what is left; the failsafe mode is kept)."""
        for what, stale, age in (("odom", stale_odom, odom_age),
                                 ("joint_states", stale_joints, joint_age)):
            if not stale or what in self._stale_said:
                continue
            self._stale_said.add(what)
            if what == "joint_states":
                done = ("the landing goes on, the form extrapolated toward the last joint target "
                        "for at most its servo time then held")
            elif imu_ok:
                done = ("the landing goes on on the IMU (attitude from gyro and accelerometer, "
                        "position and vertical speed dead-reckoned); disarm at the touchdown the "
                        "accelerometer and the thrust detect")
            else:
                done = ("no IMU: the landing goes on open-loop along the last good attitude, "
                        "motors off when the dead-reckoned height reaches ground_z")
            self._report(ODOM_LOST if what == "odom" else JOINT_FEEDBACK_LOST,
                         f"{what} stale ({age:.3f} s) during the failsafe landing "
                         f"({self.failsafe_active}): {done}")

    def _target_stream_lost(self, now: float, gap: float) -> None:
        """The failsafe landing (always ``land``: odom and joints are fresh) when the
        ``target_pose`` stream stopped ``gap`` s ago (its sender, the mission, died or
        hangs)."""
        p = self.params
        self.failsafe_overrun = gap - p.target_stream_timeout
        prev = now - self._t_step if self._t_step is not None else math.inf
        self.failsafe_first_cycle = bool(self.failsafe_overrun <= prev)
        self.failsafe_active = f"target_pose stream stopped ({gap:.3f} s)"
        self._fs_mode = "land"
        self._report(TARGET_STREAM_LOST, f"failsafe land: {self.failsafe_active}, its sender "
                                         f"gone: landing upright at land_speed on the pose; "
                                         f"disarm at touchdown")

    def _check_battery(self, now: float) -> None:
        """In flight: a critical pack lands where it is (``battery_low``, always ``land``);
        a low one is said once per arming."""
        b = self.judged_battery(now)
        state = b.state(now)
        if state == CRITICAL:
            self.failsafe_overrun = 0.0
            self.failsafe_first_cycle = True
            self.failsafe_active = f"battery critical at {b.describe()}"
            self._fs_mode = "land"
            self._report(BATTERY_LOW, f"failsafe land: {self.failsafe_active}, below "
                                      f"battery_land_cell {b.land_cell:.2f} V: landing "
                                      f"upright at land_speed where it is; disarm at touchdown")
        elif state == LOW and not self._battery_warned:
            self._battery_warned = True
            self._events.append(f"battery low: {b.describe()}, below battery_warn_cell "
                                f"{b.warn_cell:.2f} V: land soon (below "
                                f"{b.land_cell:.2f} V a cell it lands by itself)")

    def _begin_landing(self, now: float, meas: Measurement) -> None:
        """Start the closed-loop failsafe landing (or go on with it): it levels before it
        descends. While the measured tilt exceeds ``land_level_tilt`` (for at most
        ``LAND_LEVEL_TIME`` s from its start) the descent waits at the start height: a tilted
        ring that levelled on the way down would bring its high side down at the descent speed
        plus the turn's."""
        c = self.controller
        if c.mode not in ("land", "landed"):
            self._level_until = now + LAND_LEVEL_TIME
        c.begin_landing(now, meas)
        if c.mode == "land" and now <= self._level_until:
            if tilt_of(meas.quat) > self.params.land_level_tilt:
                c._land["t"] = now  # type: ignore[index]  # the descent starts later
            else:
                self._level_until = -math.inf  # level: descending from now on

    def _ins_land(self, now: float, meas: Measurement) -> ControlOutput:
        """The failsafe descent without odom: closed loop on the INS measurement; touchdown
        from the accelerometer and the commanded thrust; motors off at the time bound."""
        c, p = self.controller, self.params
        if not self._ins_landing:
            self._ins_landing = True
            c.pose_touchdown = False
            self._begin_landing(now, meas)  # (kept when a landing was under way)
            self.touchdown.reset()
            z0 = float(c._land["z"])  # type: ignore[arg-type]
            self._ins_deadline = now + max(z0 - p.ground_z, 0.0) / p.land_speed \
                + p.land_time_margin
        out = c.compute(now, meas)
        if out.mode == "landed":
            return out
        R = quat_to_matrix(meas.quat)
        a = self.ins.accel
        accel_up = float(R[2, 0] * a[0] + R[2, 1] * a[1] + R[2, 2] * a[2])
        f = out.allocation.achieved if out.allocation is not None else np.zeros(6)
        thrust_up = float(R[2, 0] * f[0] + R[2, 1] * f[1] + R[2, 2] * f[2])
        mass = c.model.mass + c.payload.mass
        if self.touchdown.update(now, accel_up, thrust_up, mass, descending=True):
            return c.end_landing(self.touchdown.reason)
        if now > self._ins_deadline:
            return c.end_landing(f"no touchdown detected within the IMU descent's time bound "
                                 f"({self._ins_deadline - float(c._land['t']):.1f} s): motors "
                                 f"off, touchdown not detected")
        return out

    # ----------------------------------------------------------- diagnostics
    def record_timing(self, period: float, compute: float) -> None:
        """A cycle's measured period and compute time (s), as the caller's clock sees them."""
        if math.isfinite(period):
            self._periods.append(period)
        if math.isfinite(compute):
            self._compute.append(compute)

    def timing(self) -> dict[str, float]:
        """Period (mean, median, p99, error vs nominal) and compute time statistics, ms."""
        nominal = 1.0 / self.params.rate_hz
        per = np.array(self._periods) if self._periods else np.array([math.nan])
        comp = np.array(self._compute) if self._compute else np.array([math.nan])
        err = np.abs(per - nominal)
        return {
            "rate_hz": 1.0 / float(np.mean(per)) if self._periods else math.nan,
            "period_mean_ms": 1e3 * float(np.mean(per)),
            "period_median_ms": 1e3 * float(np.median(per)),
            "period_p99_ms": 1e3 * float(np.percentile(per, 99)),
            "period_error_median_ms": 1e3 * float(np.median(err)),
            "period_error_p99_ms": 1e3 * float(np.percentile(err, 99)),
            "compute_mean_ms": 1e3 * float(np.mean(comp)),
            "compute_median_ms": 1e3 * float(np.median(comp)),
            "compute_p99_ms": 1e3 * float(np.percentile(comp, 99)),
            "compute_max_ms": 1e3 * float(np.max(comp)),
            "timing_samples": len(self._periods),
        }

    def rejected_total(self, what: str) -> int:
        """Refused messages of input ``what`` (all reasons)."""
        return sum(self.rejected[what].values())

    def diagnostics(self, now: float) -> list[Status]:
        """control, allocation, inputs, failsafe, disturbance observer and payload estimate
        reports at ``now`` (s)."""
        p = self.params
        c = self.controller
        out = self._last_out
        timing = self.timing()
        mode = self.mode if self.armed else "disarmed"
        bad = self.failsafe_active or self.crash
        msg = (f"failsafe {self._fs_mode}: {self.failsafe_active}" if self.failsafe_active
               else f"crash: {self.crash}" if self.crash
               else f"{mode} at {timing['rate_hz']:.1f} Hz")
        sp_speed = float(np.linalg.norm(self.setpoint.velocity)) if self.armed else 0.0
        control = Status(ERROR if bad else OK, "control", msg, {
            "armed": self.armed, "mode": mode, "failsafe": self.failsafe_active or "none",
            "land_request": self.land_request or "none",
            "failsafe_overrun_ms": 1e3 * self.failsafe_overrun,
            "failsafe_first_cycle": self.failsafe_first_cycle,
            **timing, "nominal_rate_hz": p.rate_hz, "cycles": self.cycles,
            "position_error_m": float(np.linalg.norm(out.position_error)) if out else 0.0,
            "attitude_error_rad": float(np.linalg.norm(out.attitude_error)) if out else 0.0,
            "setpoint_speed_mps": sp_speed,
        })
        alloc = out.allocation if out is not None else None
        singular = c.allocator.singular and math.isfinite(c.allocator.manipulability)
        a_level = ERROR if singular else (WARN if alloc is not None and not alloc.feasible
                                          else OK)
        a_msg = (f"singular form: w = {c.allocator.manipulability:.3g} < "
                 f"{c.allocator.min_manipulability}, using the last good Q" if singular
                 else "wrench not allocated" if a_level == WARN else "ok")
        un = alloc.unallocated if alloc is not None else np.zeros(6)
        allocation = Status(a_level, "allocation", a_msg, {
            "method": c.allocation_method,
            "manipulability": float(c.allocator.manipulability),
            "min_manipulability": c.allocator.min_manipulability,
            "singular": bool(singular),
            "saturated_rotors": (",".join(str(i + 1) for i in alloc.saturated_indices)
                                 if alloc is not None else ""),
            "unallocated_norm": float(np.linalg.norm(un)),
            **{f"unallocated_{k}": float(x) for k, x in
               zip(("fx", "fy", "fz", "tx", "ty", "tz"), un, strict=True)},
            "infeasible_cycles": self.infeasible_cycles,
            "payload_mass": c.payload.mass,
        })
        odom_age, joint_age = self.ages(now)
        stale = odom_age > p.odom_timeout or joint_age > p.joint_timeout
        any_rejected = any(self.rejected_total(k) for k in INPUTS)
        i_level = WARN if stale or any_rejected or self.odom_overspeed else OK
        by_reason = {f"rejected_{k}_{cat.replace(' ', '_').replace('-', '_')}": n
                     for k in INPUTS for cat, n in sorted(self.rejected[k].items())}
        inputs = Status(i_level, "inputs", "stale input" if stale else
                        "rejected messages" if any_rejected else "ok", {
            "odom_age_s": odom_age, "joint_age_s": joint_age,
            **{f"rejected_{k}": self.rejected_total(k) for k in INPUTS},
            **by_reason,
            **{f"last_reject_{k}": v for k, v in self.last_reject.items() if v},
            "dropped_joint_velocities": self.dropped_joint_velocities,
            "odom_overspeed": self.odom_overspeed,
        })
        fs = Status(ERROR if bad else OK, "failsafe",
                    self.failsafe_active or (f"crash: {self.crash}" if self.crash else "none"), {
            "mode": p.failsafe, "active": self.failsafe_active or "none",
            "crash": self.crash or "none", "odom_timeout_s": p.odom_timeout,
            "joint_timeout_s": p.joint_timeout, "max_tilt_rad": p.max_tilt,
            "tilt_rad": tilt_of(self._odom.quat) if self._odom else math.nan,
        })
        pe = c.payload_estimate
        payload = Status(OK, "payload estimate",
                         ("frozen" if pe.frozen else "estimating") if pe.active else "no payload",
                         {"mass_kg": float(pe.mass), "offset_x_m": float(pe.offset[0]),
                          "offset_y_m": float(pe.offset[1]), "offset_z_m": float(pe.offset[2]),
                          "active": bool(pe.active), "frozen": bool(pe.frozen),
                          "nominal_mass_kg": float(c.payload.mass)})
        d = self.detector
        used = int(c.rotor_available.sum())
        rotors = Status(ERROR if self.dead_rotors else OK, "rotors",
                        self.rotor_fault or f"{used} rotors in use", {
                            "in_use": used,
                            "lost": ",".join(str(i + 1) for i in self.dead_rotors) or "none",
                            "detection": bool(p.rotor_fault_detection),
                            "residual_rotor": d.rotor + 1, "residual_cosine": d.cosine,
                            "residual_loss_n": d.loss, "residual_share": d.share,
                            "yaw_given_up": bool(c.yaw_free)})
        imu_age = sample_age(now, self._imu_t)
        inputs.values["imu_age_s"] = imu_age
        inputs.values["imu_samples"] = self.ins.samples
        return [control, allocation, inputs, fs, c.observer_status(), payload, rotors,
                self._battery_status(now)]

    def _battery_status(self, now: float) -> Status:
        b = self.judged_battery(now)
        state = b.state(now)
        level = ERROR if state in (CRITICAL, MISMATCH) else WARN if state in (LOW, UNKNOWN) \
            else OK
        return Status(level, "battery", state if state != LOW else "low: land soon", {
            "voltage_v": b.voltage, "last_voltage_v": b.last, "current_a": b.current,
            "resistance_ohm": b.resistance, "cells": b.cells,
            "warn_voltage_v": b.warn_voltage, "land_voltage_v": b.land_voltage,
            "age_s": sample_age(now, b.time), "unmeasured": b.unmeasured, "clipped": b.clipped,
            "publishers": sum(sample_age(now, o.time) <= BATTERY_TIMEOUT
                              for o in (self.battery, *self._other_batteries.values())),
            "other_publisher_samples": self.battery_other_samples})
