"""Fault detection of the flight core: rotor loss, inertial navigation from the IMU, touchdown.

Pure state machines, one ``update`` per control cycle (no clock: times and steps are arguments),
on Python floats (no numpy in the per-cycle path). :class:`~halo_ros.core.flight_core.FlightCore`
owns one of each; ``docs/safety.md`` (section "Faults") states the rules and their numbers.

:class:`RotorFaultDetector` - a rotor that stops delivering thrust. A fast wrench residual
(a second :class:`~halo_ros.core.flight.WrenchObserver`, bandwidths ``force_bandwidth`` /
``torque_bandwidth`` here, not fed forward) compares what the allocation commanded with what the
robot did; its slow baseline (the steady disturbances: wind, model errors, a payload, low-passed
with ``baseline_time`` and frozen while a fault is suspected) is taken off. The residual
r = [R^T d_f, d_tau] (body) of a rotor i that lost a share delta of its thrust u_i is
-delta u_i Q_i, so the rotor is isolated by the column of Q its direction matches: with the
torque scaled by 1 / ``TORQUE_SCALE`` m (N and N m comparable), the best column's cosine with -r
must be at least ``match``, its fitted thrust loss at least ``min_loss`` of the rotor's lagged
command and ``min_thrust`` N, for ``hold`` s.

:class:`InertialEstimator` - attitude, and velocity and position of a body point (the flight
core takes the CoG: it moves by the forces alone, while the base link also moves relative to it
as the ring transforms), from the IMU (gyro and specific force of ``base_link``, FLU body axes)
between and without odom: the attitude integrates the gyro, is pulled toward each odom attitude
with the time constant ``mocap_time`` and toward the accelerometer's tilt with ``tilt_time`` (a
complementary filter; the specific force is along body z-up in unaccelerated flight); velocity
and position restart at each odom and integrate R a_p - g z in between, a_p = a + omega x
(omega x d) the specific force at the point, d its offset from the IMU (the omega_dot x d
term is left out).

:class:`ImuTouchdown` - touchdown without a pose: a spike of the specific force (the ground's
impact, ``spike`` m/s^2 above g) while descending, or the commanded vertical force below
``thrust_fraction`` of the weight while the measured vertical specific force stays within
``rest_band`` of g (the ground carries the difference) for ``hold`` s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from halo_ros.core.flight import ObserverParams, WrenchObserver

#: m: the torque part of a wrench residual is divided by this (N m -> N) before the direction
#: test (about the rotor arm from the CoG of the key forms, 0.3 ... 0.9 m).
TORQUE_SCALE = 0.5


class RotorFaultDetector:
    """Single-rotor loss from the wrench residual (module doc)."""

    def __init__(self, force_bandwidth: float = 12.0, torque_bandwidth: float = 15.0,
                 thrust_lag: float = 0.03, match: float = 0.9, min_loss: float = 0.3,
                 min_thrust: float = 2.0, hold: float = 0.1, baseline_time: float = 3.0
                 ) -> None:
        self.observer = WrenchObserver(ObserverParams(
            force_bandwidth=force_bandwidth, torque_bandwidth=torque_bandwidth, force_max=100.0,
            torque_max=30.0, thrust_lag=thrust_lag, min_height=0.0))
        self.match, self.min_loss, self.min_thrust = match, min_loss, min_thrust
        self.hold, self.baseline_time, self.thrust_lag = hold, baseline_time, thrust_lag
        self.reset()

    def reset(self) -> None:
        """Forget the residual, the baseline and any suspicion."""
        self.observer.reset()
        self._base = [0.0] * 6
        self._u: list[float] | None = None  # lagged commanded thrusts, N
        self._since: float | None = None
        self._candidate = -1
        self.residual = [0.0] * 6   # body [f N, tau N m], baseline removed
        self.rotor = -1             # the isolated rotor of the last update (-1: none)
        self.cosine = 0.0
        self.loss = 0.0             # N of thrust the best column explains
        self.share = 0.0            # loss / the rotor's lagged command

    def update(self, t: float, dt: float, mass: float, gravity: float, R: list[float],
               cog: list[float], v_cog: list[float], h: list[float], omega: list[float],
               tau_model: list[float], applied: Sequence[float] | None,
               thrusts: Sequence[float] | None, Q_rows: list[list[float]] | None,
               available: Sequence[bool], airborne: bool) -> int:
        """One cycle at ``t`` s (``dt`` since the last): the model's mass kg, attitude ``R``
        (row by row), CoG position / velocity (world), h = I omega and the modelled external
        torque (body), the wrench the allocation delivered this cycle (body, None = nothing)
        and its thrusts (N), Q of the form (6 rows), the rotors still in use. Returns the
        rotor (0-based) found dead, else -1. While not ``airborne`` (ground contact is no
        fault) the residual is held at zero."""
        obs = self.observer
        obs.update(dt, mass, gravity, R, cog, v_cog, h, omega, tau_model, run=airborne)
        if applied is not None:
            obs.applied(applied, dt)
        if thrusts is not None:
            u = [float(x) for x in thrusts]
            if self._u is None:
                self._u = u
            else:
                k = 1.0 if self.thrust_lag <= 0.0 else min(dt / (self.thrust_lag + dt), 1.0)
                self._u = [a + k * (x - a) for a, x in zip(self._u, u, strict=True)]
        if not airborne or Q_rows is None or self._u is None:
            self._base = [0.0] * 6
            self._since = None
            self.rotor, self.cosine, self.loss, self.share = -1, 0.0, 0.0, 0.0
            return -1
        f, tq = obs.force.tolist(), obs.torque.tolist()
        fb = [R[0] * f[0] + R[3] * f[1] + R[6] * f[2], R[1] * f[0] + R[4] * f[1] + R[7] * f[2],
              R[2] * f[0] + R[5] * f[1] + R[8] * f[2]]  # R^T f
        raw = fb + tq
        r = [raw[i] - self._base[i] for i in range(6)]
        self.residual = r
        s = 1.0 / TORQUE_SCALE
        rw = [r[0], r[1], r[2], r[3] * s, r[4] * s, r[5] * s]
        rn = math.sqrt(sum(x * x for x in rw))
        best, best_cos, best_loss = -1, 0.0, 0.0
        if rn > 1e-9:
            for i, ok in enumerate(available):
                if not ok:
                    continue
                col = [Q_rows[0][i], Q_rows[1][i], Q_rows[2][i], Q_rows[3][i] * s,
                       Q_rows[4][i] * s, Q_rows[5][i] * s]
                cn2 = sum(x * x for x in col)
                if cn2 <= 0.0:
                    continue
                dot = -sum(a * b for a, b in zip(col, rw, strict=True))
                cos = dot / (math.sqrt(cn2) * rn)
                if cos > best_cos:
                    best, best_cos, best_loss = i, cos, dot / cn2
        self.rotor, self.cosine, self.loss = best, best_cos, best_loss
        self.share = best_loss / self._u[best] if best >= 0 and self._u[best] > 1e-6 else 0.0
        suspect = (best >= 0 and best_cos >= self.match and best_loss >= self.min_thrust
                   and self.share >= self.min_loss)
        if not suspect:
            self._since = None
            k = min(dt / self.baseline_time, 1.0) if self.baseline_time > 0.0 else 0.0
            self._base = [b + k * (x - b) for b, x in zip(self._base, raw, strict=True)]
            return -1
        if self._since is None or best != self._candidate:
            self._since, self._candidate = t, best
        return best if t - self._since >= self.hold else -1


def _qmul(a: Sequence[float], b: Sequence[float]) -> list[float]:
    """Hamilton product of [x, y, z, w] quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return [aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz]


def _qexp(v: Sequence[float]) -> list[float]:
    """The unit quaternion of the rotation vector ``v`` (rad)."""
    a = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if a < 1e-12:
        return [0.5 * v[0], 0.5 * v[1], 0.5 * v[2], 1.0]
    s = math.sin(0.5 * a) / a
    return [v[0] * s, v[1] * s, v[2] * s, math.cos(0.5 * a)]


def _qnorm(q: list[float]) -> list[float]:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    s = (-1.0 if q[3] < 0.0 else 1.0) / n
    return [q[0] * s, q[1] * s, q[2] * s, q[3] * s]


def _qlog_rel(a: Sequence[float], b: Sequence[float]) -> list[float]:
    """Rotation vector (rad, body axes of ``a``) of a^-1 b."""
    ai = [-a[0], -a[1], -a[2], a[3]]
    d = _qmul(ai, b)
    if d[3] < 0.0:
        d = [-d[0], -d[1], -d[2], -d[3]]
    s = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    if s < 1e-12:
        return [2.0 * d[0], 2.0 * d[1], 2.0 * d[2]]
    ang = 2.0 * math.atan2(s, d[3])
    return [d[0] / s * ang, d[1] / s * ang, d[2] / s * ang]


def rotation_rows(q: Sequence[float]) -> list[float]:
    """R of a unit [x, y, z, w] quaternion, row by row."""
    x, y, z, w = q
    return [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]


class InertialEstimator:
    """Attitude / velocity / position of ``base_link`` from the IMU and odom (module doc)."""

    def __init__(self, gravity: float, mocap_time: float = 0.02, tilt_time: float = 2.0,
                 tilt_band: float = 1.0) -> None:
        self.gravity = gravity
        self.mocap_time, self.tilt_time, self.tilt_band = mocap_time, tilt_time, tilt_band
        self.reset()

    def reset(self) -> None:
        """Forget every state (the next odom starts it)."""
        self.quat: list[float] | None = None  # [x, y, z, w] world <- body
        self.position = [0.0, 0.0, 0.0]       # m, world
        self.velocity = [0.0, 0.0, 0.0]       # m/s, world
        self.gyro = [0.0, 0.0, 0.0]           # rad/s, body: the latest sample
        self.accel = [0.0, 0.0, self.gravity]  # m/s^2, body: the latest specific force
        self.t_imu: float | None = None
        self.samples = 0
        self._g_prev = [0.0, 0.0, 0.0]

    def odom(self, position: Sequence[float], quat: Sequence[float],
             velocity: Sequence[float], dt: float) -> None:
        """An odom sample (world position m, unit quaternion, world velocity m/s), ``dt`` s
        after the previous one: position and velocity restart from it; the attitude moves
        toward it by 1 - exp(-dt / mocap_time) (all of the way at the first)."""
        self.position = [float(x) for x in position]
        self.velocity = [float(x) for x in velocity]
        q = [float(x) for x in quat]
        if self.quat is None or self.mocap_time <= 0.0:
            self.quat = _qnorm(q)
            return
        k = 1.0 - math.exp(-max(dt, 0.0) / self.mocap_time)
        e = _qlog_rel(self.quat, q)
        self.quat = _qnorm(_qmul(self.quat, _qexp([k * e[0], k * e[1], k * e[2]])))

    def imu(self, t: float, gyro: Sequence[float], accel: Sequence[float],
            propagate: bool, offset: Sequence[float] | None = None) -> None:
        """An IMU sample at ``t`` s: attitude integrates the gyro since the previous sample and
        leans toward the accelerometer's tilt; with ``propagate`` the velocity and position of
        the point at ``offset`` (m, body axes, from the IMU; None = the IMU) integrate its
        specific force too (between and without odom)."""
        g = [float(x) for x in gyro]
        a = [float(x) for x in accel]
        dt = 0.0 if self.t_imu is None else min(max(t - self.t_imu, 0.0), 0.05)
        self.t_imu = t
        self.gyro, self.accel = g, a
        self.samples += 1
        q = self.quat
        if q is None or dt <= 0.0:
            self._g_prev = g
            return
        gp = self._g_prev  # trapezoidal rule over the sample interval
        w = [0.5 * (g[0] + gp[0]) * dt, 0.5 * (g[1] + gp[1]) * dt, 0.5 * (g[2] + gp[2]) * dt]
        q = _qmul(q, _qexp(w))
        an = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
        if self.tilt_time > 0.0 and abs(an - self.gravity) < self.tilt_band:
            R = rotation_rows(q)
            up = [R[6], R[7], R[8]]  # world z in body axes (R^T z)
            m = [a[0] / an, a[1] / an, a[2] / an]
            c = [up[1] * m[2] - up[2] * m[1], up[2] * m[0] - up[0] * m[2],
                 up[0] * m[1] - up[1] * m[0]]  # up x m: turns the estimate's up toward m
            k = dt / self.tilt_time
            q = _qmul(q, _qexp([-k * c[0], -k * c[1], -k * c[2]]))
        self.quat = q = _qnorm(q)
        if propagate:
            if offset is not None:  # the point's specific force: + omega x (omega x d)
                d = offset
                wd = [g[1] * d[2] - g[2] * d[1], g[2] * d[0] - g[0] * d[2],
                      g[0] * d[1] - g[1] * d[0]]
                a = [a[0] + g[1] * wd[2] - g[2] * wd[1], a[1] + g[2] * wd[0] - g[0] * wd[2],
                     a[2] + g[0] * wd[1] - g[1] * wd[0]]
            R = rotation_rows(q)
            acc = [R[0] * a[0] + R[1] * a[1] + R[2] * a[2],
                   R[3] * a[0] + R[4] * a[1] + R[5] * a[2],
                   R[6] * a[0] + R[7] * a[1] + R[8] * a[2] - self.gravity]
            v = self.velocity
            self.position = [self.position[i] + (v[i] + 0.5 * acc[i] * dt) * dt
                             for i in range(3)]
            self.velocity = [v[i] + acc[i] * dt for i in range(3)]
        self._g_prev = g


class ImuTouchdown:
    """Touchdown from the accelerometer and the commanded thrust (module doc)."""

    def __init__(self, gravity: float, spike: float = 4.0, thrust_fraction: float = 0.8,
                 rest_band: float = 1.0, hold: float = 0.3) -> None:
        self.gravity = gravity
        self.spike, self.thrust_fraction = spike, thrust_fraction
        self.rest_band, self.hold = rest_band, hold
        self.reset()

    def reset(self) -> None:
        self._since: float | None = None
        self.reason = ""

    def update(self, t: float, accel_up: float, thrust_up: float, mass: float,
               descending: bool) -> bool:
        """``accel_up``: the measured specific force along world z (m/s^2), ``thrust_up``: the
        commanded vertical force (N), ``descending``: the descent is under way. True (and
        ``reason`` set) at a touchdown."""
        g = self.gravity
        if descending and accel_up > g + self.spike:
            self.reason = (f"touched down (accelerometer: impact {accel_up - g:+.1f} m/s^2 "
                           f"above g)")
            return True
        resting = (thrust_up < self.thrust_fraction * mass * g
                   and abs(accel_up - g) < self.rest_band)
        if not resting:
            self._since = None
            return False
        if self._since is None:
            self._since = t
        if t - self._since >= self.hold:
            self.reason = (f"touched down (accelerometer: {accel_up:.2f} m/s^2 up while the "
                           f"commanded thrust is {thrust_up / (mass * g):.0%} of the weight "
                           f"for {self.hold:g} s)")
            return True
        return False
