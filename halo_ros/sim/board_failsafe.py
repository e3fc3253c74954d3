"""The boards' failsafe on link loss: a controlled descent on the board's own IMU, not a cut.

When the boards hear no motor command for ``command_timeout`` while the rotors carry the robot
(the last hover thrust at least :data:`AIRBORNE_FRACTION` of the robot's weight), the board
firmware flies the robot down by itself (:class:`DescentFailsafe`):

- Hover thrust: a first-order filter (``HOVER_FILTER`` s) of the thrust of the accepted motor
  commands (the bridge's thrust curve turns commands into N) is the hover estimate T_h (n,)
  when the link goes quiet.
- Vertical: the board integrates its accelerometer all the time with a leak toward zero
  (:class:`VerticalEstimator`, time constant :data:`LEAK_TIME`: a board without a position
  reference assumes it is not moving in the long run), and without the leak once it takes over,
  giving its vertical velocity v (a steady climb or descent of several ``LEAK_TIME`` before the
  trip is forgotten and adds to the descent speed). The target descent speed ramps from 0 to
  ``descent_speed`` over ``ramp_time``; a PI loop on the velocity error e = v_target - v
  (gains :data:`VELOCITY_GAIN`, :data:`VELOCITY_INTEGRAL`; the integral learns the hover
  estimate's error) gives the collective scale s = (1 + (k_p e + k_i int e) / g) / cos(tilt),
  clamped to :data:`SCALE_RANGE`.
- Attitude: level hold from the IMU's attitude and body rates, a PD of natural frequency
  ``attitude_frequency`` and damping :data:`DAMPING` on roll and pitch with the robot's nominal
  inertia at the measured form, yaw rate damped. The torques go to the rotors through the
  pseudo-inverse of the nominal allocation matrix (:meth:`RobotModel.allocation_matrix`) at the
  measured joint angles: T = s T_h + pinv(Q) [0, 0, 0, tau], clamped to the thrust range.
- Cut (motors to the safe command, ESCs disarmed as after the plain watchdog): on touchdown
  (the descent at least half the target speed slower than asked for ``TOUCHDOWN_TIME`` s after
  the ramp: the ground holds it), past ``max_tilt`` rad of tilt, or ``max_time`` s after it
  took over.

A valid motor command ends the descent: the flight controller has the robot again.
``descent_speed: 0`` disables the failsafe (the watchdog cuts the motors at once).
The board's IMU estimate is :class:`~halo_ros.sim.imu.BoardImu` (the simulated board's is the
plant's state), read by the emulator from its model's ``board_imu``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from halo_ros.core.config import RobotParams
from halo_ros.core.model import RobotModel
from halo_ros.core.rotation import quat_to_matrix
from halo_ros.hardware.bridge import ThrustCurve
from halo_ros.sim.imu import BoardImu

#: Hover-thrust filter time constant, s (longer than the controller's manoeuvres).
HOVER_FILTER = 1.0
#: Attitude loop damping ratio.
DAMPING = 0.9
#: Vertical velocity loop gains: proportional 1/s (m/s^2 per m/s), integral 1/s^2.
VELOCITY_GAIN = 3.0
VELOCITY_INTEGRAL = 2.0
#: The integral's share of the scale is at most this, (m/s^2) / g.
INTEGRAL_LIMIT = 0.3
#: Touchdown: this long descending at least half the target speed too slowly, s.
TOUCHDOWN_TIME = 0.3
#: The failsafe takes over only when the hover thrust carries at least this part of the weight.
AIRBORNE_FRACTION = 0.5
#: The collective scale's range.
SCALE_RANGE = (0.5, 1.6)
#: The board's vertical velocity estimate leaks toward zero with this time constant, s.
LEAK_TIME = 10.0


class VerticalEstimator:
    """The board's vertical velocity, m/s: its integrated accelerometer (``vz`` of
    :class:`~halo_ros.sim.imu.BoardImu`, any offset) high-passed with :data:`LEAK_TIME`
    (exact first-order discretisation); :meth:`hold` stops the leak (during the descent)."""

    def __init__(self) -> None:
        self.v = 0.0
        self._last: tuple[float, float] | None = None  # t s, raw vz m/s
        self.leak = True

    def update(self, t: float, vz_raw: float) -> float:
        last = self._last
        if last is not None and t > last[0]:
            decay = math.exp(-(t - last[0]) / LEAK_TIME) if self.leak else 1.0
            self.v = self.v * decay + (vz_raw - last[1])
        if last is None or t > last[0]:
            self._last = (t, float(vz_raw))
        return self.v

    def hold(self, on: bool = True) -> None:
        """Stop (``on``) or restart the leak."""
        self.leak = not on


@dataclass(frozen=True)
class FailsafeParams:
    """Board failsafe settings (``simulator.failsafe_*``). SI units."""

    descent_speed: float = 0.4  # m/s; 0 = no failsafe (cut at the watchdog)
    ramp_time: float = 1.0  # s
    max_tilt: float = 0.6  # rad
    max_time: float = 20.0  # s
    attitude_frequency: float = 8.0  # rad/s

    @property
    def enabled(self) -> bool:
        return self.descent_speed > 0.0


@dataclass(frozen=True)
class FailsafeSetup:
    """What the board firmware knows for its failsafe: the settings, the robot (nominal mass,
    inertia, allocation, thrust range) and the ESC thrust curve."""

    params: FailsafeParams
    robot: RobotParams
    curve: ThrustCurve


class DescentFailsafe:
    """One failsafe descent (module docstring), started at ``t0`` with the hover thrusts
    ``hover`` (n,) N at the form ``q`` (rad), the IMU reading ``imu`` and the board's vertical
    velocity estimate ``v0`` (m/s)."""

    def __init__(self, params: FailsafeParams, robot: RobotParams, curve: ThrustCurve,
                 t0: float, hover: np.ndarray, q: np.ndarray, imu: BoardImu,
                 v0: float = 0.0) -> None:
        self.p = params
        self.robot = robot
        self.curve = curve
        self.t0 = float(t0)
        self.hover = np.asarray(hover, dtype=float).copy()
        model = RobotModel(robot)
        qq = np.asarray(q, dtype=float)
        self._pinv = np.linalg.pinv(model.allocation_matrix(qq))  # (n, 6)
        self._inertia = np.diag(model.inertia(qq)).copy()
        self._vz0 = float(imu.vz) - float(v0)  # v = imu.vz - _vz0
        self._slow_since: float | None = None
        self._integral = 0.0  # int e dt, m
        self._last_t = self.t0
        self.reason = ""  # why it cut ("" while descending)
        self.max_tilt_seen = 0.0

    def thrusts(self, now: float, imu: BoardImu) -> np.ndarray | None:
        """Rotor thrusts (n,) N at ``now``, or None: cut (:attr:`reason` says why)."""
        p = self.p
        el = now - self.t0
        R = quat_to_matrix(np.asarray(imu.quat, dtype=float))
        cos_tilt = float(R[2, 2])
        tilt = math.acos(max(-1.0, min(1.0, cos_tilt)))
        self.max_tilt_seen = max(self.max_tilt_seen, tilt)
        if tilt > p.max_tilt:
            self.reason = f"tilt {math.degrees(tilt):.0f} deg > {math.degrees(p.max_tilt):.0f}"
            return None
        if el > p.max_time:
            self.reason = f"time bound {p.max_time:g} s"
            return None
        v = float(imu.vz) - self._vz0
        ramp = min(1.0, el / p.ramp_time) if p.ramp_time > 0.0 else 1.0
        v_target = -p.descent_speed * ramp
        if ramp >= 1.0 and v > v_target + 0.5 * p.descent_speed:
            if self._slow_since is None:
                self._slow_since = now
            if now - self._slow_since >= TOUCHDOWN_TIME:
                self.reason = "touchdown"
                return None
        else:
            self._slow_since = None
        g = self.robot.gravity
        e = v_target - v
        lim = INTEGRAL_LIMIT * g / VELOCITY_INTEGRAL
        self._integral = min(max(self._integral + e * max(0.0, now - self._last_t), -lim), lim)
        self._last_t = now
        a = VELOCITY_GAIN * e + VELOCITY_INTEGRAL * self._integral
        scale = (1.0 + a / g) / max(cos_tilt, 0.5)
        scale = min(max(scale, SCALE_RANGE[0]), SCALE_RANGE[1])
        zb = R.T @ np.array([0.0, 0.0, 1.0])  # world up in the body frame
        err = np.cross(zb, [0.0, 0.0, 1.0])  # small-angle roll, pitch error (body axes)
        w = np.asarray(imu.omega, dtype=float)
        wn, z = p.attitude_frequency, DAMPING
        tau = -self._inertia * (wn * wn * err + 2.0 * z * wn * w)
        tau[2] = -self._inertia[2] * 2.0 * z * wn * w[2]  # yaw: rate damping only
        t = scale * self.hover + self._pinv[:, 3:] @ tau
        return np.clip(t, self.robot.thrust_min, self.robot.thrust_max)

    def commands(self, now: float, imu: BoardImu) -> np.ndarray | None:
        """ESC commands (n,) in [0, 1] at ``now`` (the thrusts through the curve), or None."""
        t = self.thrusts(now, imu)
        return None if t is None else self.curve.command(t)


def airborne(hover: np.ndarray, robot: RobotParams) -> bool:
    """The hover thrusts carry the robot (at least :data:`AIRBORNE_FRACTION` of its weight)."""
    return float(np.sum(hover)) >= AIRBORNE_FRACTION * robot.total_mass * robot.gravity
