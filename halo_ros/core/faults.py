"""Fault detection of the flight core: rotor loss, inertial navigation from the IMU, touchdown.

Pure state machines, one ``update`` per control cycle (no clock: times and steps are arguments),
on Python floats (no numpy in the per-cycle path). :class:`~halo_ros.core.flight_core.FlightCore`
owns one of each; ``docs/safety.md`` (section "Faults") states the rules and their numbers.

:class:`RotorFaultDetector` - a rotor that stops delivering thrust. A fast wrench residual
(a second disturbance observer: :class:`~halo_ros.core.flight.WrenchObserver`'s equations,
bandwidths ``force_bandwidth`` / ``torque_bandwidth`` here, not fed forward) compares what the
allocation commanded with what the robot did; its slow baseline (the steady disturbances:
wind, model errors, a payload, low-passed with ``baseline_time`` and frozen while a fault is
suspected) is taken off. The residual
r = [R^T d_f, d_tau] (body) of a rotor i that lost a share delta of its thrust u_i is
-delta u_i Q_i, so the rotor is isolated by the column of Q its direction matches: with the
torque scaled by 1 / ``TORQUE_SCALE`` m (N and N m comparable), the best column's cosine with -r
must be at least ``match``, its fitted thrust loss at least ``min_loss`` and at most
:data:`MAX_SHARE` of the rotor's lagged command and at least ``min_thrust`` N, for ``hold`` s.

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
from collections.abc import Callable, Sequence

#: m: the torque part of a wrench residual is divided by this (N m -> N) before the direction
#: test (about the rotor arm from the CoG of the key forms, 0.3 ... 0.9 m).
TORQUE_SCALE = 0.5

#: A rotor cannot miss more thrust than it was commanded: a residual whose fit needs more than
#: this multiple of the rotor's lagged command is another force (a contact, a snag, a controller
#: oscillating under late inputs), never that rotor's loss. While suspected, a dead rotor's fit
#: shows 0.5 ... 0.8 of its command and a rotor at half thrust 0.3 ... 0.4 (hover, octagon and
#: oval, each rotor).
MAX_SHARE = 1.5


class RotorFaultDetector:
    """Single-rotor loss from the wrench residual (module doc).

    The residual's observer is :class:`~halo_ros.core.flight.WrenchObserver`'s (the same
    equations in the same order of operations, the test suite holds them equal) without its
    component holds, on scalars. The best column (:attr:`rotor`, :attr:`cosine`, :attr:`loss`,
    :attr:`share`) is searched when the residual is large enough to explain ``min_thrust`` of
    some rotor (|r| >= ``min_thrust`` x its column's norm); below that no rotor can be
    suspected, and the search waits until one of them is read (diagnostics)."""

    __slots__ = ("_app", "_base", "_best", "_candidate", "_cn_min", "_cols", "_cols_of",
                 "_gains", "_hm", "_pending", "_r", "_since", "_u", "_v", "_wo3", "baseline_time",
                 "force",
                 "force_bandwidth", "force_max", "hold", "match", "min_loss", "min_thrust",
                 "residual", "thrust_lag", "torque", "torque_bandwidth", "torque_max")

    def __init__(self, *, match: float, min_loss: float, min_thrust: float, hold: float,
                 thrust_lag: float, force_bandwidth: float = 12.0,
                 torque_bandwidth: float = 15.0, baseline_time: float = 3.0,
                 force_max: float = 100.0, torque_max: float = 30.0) -> None:
        self.force_bandwidth, self.torque_bandwidth = force_bandwidth, torque_bandwidth
        wo = force_bandwidth  # the observer's gains: 3 wo, 3 wo^2 (poles at -wo), wo^3
        self._gains, self._wo3 = (3.0 * wo, 3.0 * wo * wo), wo ** 3
        self.force_max, self.torque_max = force_max, torque_max
        self.match, self.min_loss, self.min_thrust = match, min_loss, min_thrust
        self.hold, self.baseline_time, self.thrust_lag = hold, baseline_time, thrust_lag
        self._cols_of: object = None  # the Q rows the column cache was made of
        self._cols: list[tuple[int, float, float, float, float, float, float, float, float]] = []
        self._cn_min = math.inf       # the smallest column norm of the cache
        self.reset()

    def reset(self) -> None:
        """Forget the residual, the baseline and any suspicion."""
        # the observer (WrenchObserver's state): estimated CoG position / velocity (world),
        # integrated model momentum (body), lagged applied wrench (body), the estimates
        self._r: list[float] | None = None
        self._v = [0.0, 0.0, 0.0]
        self._hm = [0.0, 0.0, 0.0]
        self._app: list[float] | None = None
        self.force = [0.0, 0.0, 0.0]   # N, world
        self.torque = [0.0, 0.0, 0.0]  # N m, body
        self._base = [0.0] * 6
        self._u: list[float] | None = None  # lagged commanded thrusts, N
        self._since: float | None = None
        self._candidate = -1
        self.residual = [0.0] * 6   # body [f N, tau N m], baseline removed
        self._best = (-1, 0.0, 0.0, 0.0)  # rotor, cosine, loss, share of the last update
        self._pending: tuple | None = None  # the search the last update left for later

    @property
    def rotor(self) -> int:
        """The isolated rotor of the last update (0-based; -1: none)."""
        return self._result()[0]

    @property
    def cosine(self) -> float:
        """Its column's cosine with -r."""
        return self._result()[1]

    @property
    def loss(self) -> float:
        """N of thrust its column explains."""
        return self._result()[2]

    @property
    def share(self) -> float:
        """loss / the rotor's lagged command."""
        return self._result()[3]

    def _result(self) -> tuple[int, float, float, float]:
        p = self._pending
        if p is not None:
            self._pending = None
            self._best = self._search(*p)
        return self._best

    def _columns(self, Q_rows: list[list[float]]
                 ) -> list[tuple[int, float, float, float, float, float, float, float, float]]:
        """Per rotor with a non-zero column: (index, its column of Q with the torque scaled by
        1 / TORQUE_SCALE, the column's norm, its squared norm), cached per ``Q_rows``."""
        if self._cols_of is not Q_rows:
            s = 1.0 / TORQUE_SCALE
            q0, q1, q2, q3, q4, q5 = Q_rows
            cols = []
            for i in range(len(q0)):
                c = (q0[i], q1[i], q2[i], q3[i] * s, q4[i] * s, q5[i] * s)
                cn2 = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2] + c[3] * c[3] + c[4] * c[4]
                       + c[5] * c[5])
                if cn2 > 0.0:
                    cols.append((i, *c, math.sqrt(cn2), cn2))
            self._cols, self._cols_of = cols, Q_rows
            self._cn_min = min((c[7] for c in cols), default=math.inf)
        return self._cols

    @staticmethod
    def _search(r0: float, r1: float, r2: float, r3: float, r4: float, r5: float, rn: float,
                cols: list, available: list[bool], u: list[float]
                ) -> tuple[int, float, float, float]:
        """The column of ``cols`` (in use) best aligned with -r (r: the residual, torque
        scaled, norm ``rn``): (rotor, cosine, loss N, share of its lagged command ``u``)."""
        best, best_cos, best_loss = -1, 0.0, 0.0
        if rn > 1e-9:
            for i, c0, c1, c2, c3, c4, c5, cn, cn2 in cols:
                if not available[i]:
                    continue
                dot = -(c0 * r0 + c1 * r1 + c2 * r2 + c3 * r3 + c4 * r4 + c5 * r5)
                cos = dot / (cn * rn)
                if cos > best_cos:
                    best, best_cos, best_loss = i, cos, dot / cn2
        ub = u[best] if best >= 0 else 0.0
        return best, best_cos, best_loss, (best_loss / ub if ub > 1e-6 else 0.0)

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
        # -- the observer: WrenchObserver.update (no holds), learning while airborne
        if self._r is None or self._app is None or dt <= 0.0:
            self._r = [float(cog[0]), float(cog[1]), float(cog[2])]
            self._v = [float(v_cog[0]), float(v_cog[1]), float(v_cog[2])]
            self._hm = [float(h[0]), float(h[1]), float(h[2])]
        else:
            r0, r1, r2 = cog
            wo = self.force_bandwidth
            f0, f1, f2 = self.force
            rr0, rr1, rr2 = self._r
            vv0, vv1, vv2 = self._v
            a0, a1, a2, a3, a4, a5 = self._app
            e0, e1, e2 = r0 - rr0, r1 - rr1, r2 - rr2
            if wo <= 0.0:  # no force estimate: track the measurement
                self._r = [float(r0), float(r1), float(r2)]
                self._v = [float(v_cog[0]), float(v_cog[1]), float(v_cog[2])]
            else:
                fa0 = R[0] * a0 + R[1] * a1 + R[2] * a2
                fa1 = R[3] * a0 + R[4] * a1 + R[5] * a2
                fa2 = R[6] * a0 + R[7] * a1 + R[8] * a2
                c1, c2 = self._gains
                self._r = [rr0 + (vv0 + c1 * e0) * dt, rr1 + (vv1 + c1 * e1) * dt,
                           rr2 + (vv2 + c1 * e2) * dt]
                self._v = [vv0 + ((fa0 + f0) / mass + c2 * e0) * dt,
                           vv1 + ((fa1 + f1) / mass + c2 * e1) * dt,
                           vv2 + ((fa2 + f2) / mass - gravity + c2 * e2) * dt]
                if airborne:
                    km = mass * self._wo3
                    f0, f1, f2 = f0 + km * e0 * dt, f1 + km * e1 * dt, f2 + km * e2 * dt
                    n = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
                    if n > self.force_max:
                        k = self.force_max / n
                        f0, f1, f2 = f0 * k, f1 * k, f2 * k
                    self.force = [f0, f1, f2]
            kt = self.torque_bandwidth
            t0, t1, t2 = self.torque
            w0, w1, w2 = omega
            h0, h1, h2 = h
            m0, m1, m2 = tau_model
            hm0, hm1, hm2 = self._hm
            hm0 = hm0 + (a3 - (w1 * h2 - w2 * h1) + m0 + t0) * dt
            hm1 = hm1 + (a4 - (w2 * h0 - w0 * h2) + m1 + t1) * dt
            hm2 = hm2 + (a5 - (w0 * h1 - w1 * h0) + m2 + t2) * dt
            if airborne and kt > 0.0:
                t0, t1, t2 = kt * (h0 - hm0), kt * (h1 - hm1), kt * (h2 - hm2)
                n = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
                if n > self.torque_max:
                    k = self.torque_max / n
                    t0, t1, t2 = t0 * k, t1 * k, t2 * k
                self.torque = [t0, t1, t2]
            if kt > 0.0:
                self._hm = [h0 - t0 / kt, h1 - t1 / kt, h2 - t2 / kt]
            else:
                self._hm = [h0 - 0.0, h1 - 0.0, h2 - 0.0]
        # -- WrenchObserver.applied and the thrusts: through the rotor lag
        tl = self.thrust_lag
        k = 1.0 if tl <= 0.0 else min(dt / (tl + dt), 1.0)
        if applied is not None:
            w = _floats(applied)
            a = self._app
            if a is None:  # the first one as it is (the rotors were already running)
                self._app = w
            else:
                self._app = [a[0] + k * (w[0] - a[0]), a[1] + k * (w[1] - a[1]),
                             a[2] + k * (w[2] - a[2]), a[3] + k * (w[3] - a[3]),
                             a[4] + k * (w[4] - a[4]), a[5] + k * (w[5] - a[5])]
        if thrusts is not None:
            u = _floats(thrusts)
            self._u = u if self._u is None else [a + k * (x - a) for a, x in zip(self._u, u,
                                                                                  strict=True)]
        if not airborne or Q_rows is None or self._u is None:
            self._pending = None
            if self._since is not None or self._best[0] >= 0 or any(self._base):
                self._base = [0.0] * 6
                self._since = None
                self._best = (-1, 0.0, 0.0, 0.0)
            return -1
        # -- the residual (body, the baseline off) and the column it matches
        f0, f1, f2 = self.force
        x0 = R[0] * f0 + R[3] * f1 + R[6] * f2  # R^T f
        x1 = R[1] * f0 + R[4] * f1 + R[7] * f2
        x2 = R[2] * f0 + R[5] * f1 + R[8] * f2
        x3, x4, x5 = self.torque
        b = self._base
        r0, r1, r2, r3, r4, r5 = x0 - b[0], x1 - b[1], x2 - b[2], x3 - b[3], x4 - b[4], x5 - b[5]
        self.residual = [r0, r1, r2, r3, r4, r5]
        s = 1.0 / TORQUE_SCALE
        r3, r4, r5 = r3 * s, r4 * s, r5 * s
        rn = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2 + r3 * r3 + r4 * r4 + r5 * r5)
        cols = self._columns(Q_rows)
        av = _floats(available)
        if rn < self.min_thrust * self._cn_min * (1.0 - 1e-9):
            # every column's loss dot / cn^2 <= rn / cn < min_thrust: no suspect; search later
            self._pending = (r0, r1, r2, r3, r4, r5, rn, cols, av, self._u)
            suspect = False
        else:
            self._pending = None
            self._best = best = self._search(r0, r1, r2, r3, r4, r5, rn, cols, av, self._u)
            suspect = (best[0] >= 0 and best[1] >= self.match and best[2] >= self.min_thrust
                       and self.min_loss <= best[3] <= MAX_SHARE)
        if not suspect:
            self._since = None
            bt = self.baseline_time
            k = min(dt / bt, 1.0) if bt > 0.0 else 0.0
            self._base = [b[0] + k * (x0 - b[0]), b[1] + k * (x1 - b[1]),
                          b[2] + k * (x2 - b[2]), b[3] + k * (x3 - b[3]),
                          b[4] + k * (x4 - b[4]), b[5] + k * (x5 - b[5])]
            return -1
        i = best[0]
        if self._since is None or i != self._candidate:
            self._since, self._candidate = t, i
        return i if t - self._since >= self.hold else -1


def _floats(values: Sequence[float] | Sequence[bool]) -> list:
    """A new list of an array's values (``tolist``) or of a sequence's."""
    try:
        return values.tolist()  # type: ignore[union-attr]
    except AttributeError:
        return list(values)


def _qmul_exp(ax: float, ay: float, az: float, aw: float, v0: float, v1: float, v2: float
              ) -> tuple[float, float, float, float]:
    """q (x) exp(v) on scalars: the quaternion [ax, ay, az, aw] turned by the rotation vector
    v (rad, its body axes): exp(v) = [v / |v| sin(|v| / 2), cos(|v| / 2)] (v / 2 near zero),
    then the Hamilton product."""
    n = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if n < 1e-12:
        bx, by, bz, bw = 0.5 * v0, 0.5 * v1, 0.5 * v2, 1.0
    else:
        sn = math.sin(0.5 * n) / n
        bx, by, bz, bw = v0 * sn, v1 * sn, v2 * sn, math.cos(0.5 * n)
    return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)


def _qnorm(q: list[float]) -> list[float]:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    s = (-1.0 if q[3] < 0.0 else 1.0) / n
    return [q[0] * s, q[1] * s, q[2] * s, q[3] * s]


def rotation_rows(q: Sequence[float]) -> list[float]:
    """R of a unit [x, y, z, w] quaternion, row by row."""
    x, y, z, w = q
    return [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]


#: IMU samples kept for the deferred dead reckoning before it is integrated anyway.
PENDING_MAX = 64


class InertialEstimator:
    """Attitude / velocity / position of a body point from the IMU and odom (module doc).

    The samples are integrated when their result is read, with the same operations in the same
    order as one by one: the attitude (:attr:`quat`, once per control cycle) and, deferred
    further, the dead reckoning of :attr:`position` and :attr:`velocity` (the samples since the
    last odom, integrated when either is read); at most :data:`PENDING_MAX` samples wait. Odom
    restarts position and velocity and drops the samples waiting for them, so a flight whose
    odom never goes stale never integrates them."""

    __slots__ = ("_g_prev", "_pending", "_point", "_pos", "_q", "_samples", "_vel", "accel",
                 "gravity", "gyro", "mocap_time", "samples", "t_imu", "tilt_band", "tilt_time")

    def __init__(self, gravity: float, mocap_time: float = 0.02, tilt_time: float = 2.0,
                 tilt_band: float = 1.0) -> None:
        self.gravity = gravity
        self.mocap_time, self.tilt_time, self.tilt_band = mocap_time, tilt_time, tilt_band
        self.reset()

    def reset(self) -> None:
        """Forget every state (the next odom starts it)."""
        self._q: list[float] | None = None   # [x, y, z, w] world <- body
        self._pos = [0.0, 0.0, 0.0]           # m, world
        self._vel = [0.0, 0.0, 0.0]           # m/s, world
        self._point: Callable[[], tuple[Sequence[float], Sequence[float]]] | None = None
        self._samples: list[tuple] = []       # IMU samples not yet in the attitude
        self._pending: list[tuple] = []       # samples to integrate into _pos / _vel
        self.gyro = [0.0, 0.0, 0.0]           # rad/s, body: the latest sample
        self.accel = [0.0, 0.0, self.gravity]  # m/s^2, body: the latest specific force
        self.t_imu: float | None = None
        self.samples = 0
        self._g_prev = [0.0, 0.0, 0.0]

    @property
    def quat(self) -> list[float] | None:
        """The attitude [x, y, z, w] (world <- body), None before the first odom."""
        if self._samples:
            self._integrate()
        return self._q

    @property
    def position(self) -> list[float]:
        """The point's position, m, world (dead-reckoned since the last odom)."""
        if self._samples:
            self._integrate()
        if self._point is not None or self._pending:
            self._propagate()
        return self._pos

    @property
    def velocity(self) -> list[float]:
        """The point's velocity, m/s, world (dead-reckoned since the last odom)."""
        if self._samples:
            self._integrate()
        if self._point is not None or self._pending:
            self._propagate()
        return self._vel

    def odom(self, position: Sequence[float], quat: Sequence[float],
             velocity: Sequence[float], dt: float) -> None:
        """An odom sample (world position m, unit quaternion, world velocity m/s), ``dt`` s
        after the previous one: position and velocity restart from it; the attitude moves
        toward it by 1 - exp(-dt / mocap_time) (all of the way at the first)."""
        if self._samples:
            self._integrate()
        self._pos = [float(x) for x in position]
        self._vel = [float(x) for x in velocity]
        self._point = None
        self._pending.clear()
        self._attitude_fix([float(x) for x in quat], dt)

    def odom_point(self, quat: Sequence[float], dt: float,
                   point: Callable[[], tuple[Sequence[float], Sequence[float]]]) -> None:
        """:meth:`odom` with the point's position and velocity given by ``point()``, called
        only if they are read before the next odom (dead reckoning)."""
        if self._samples:
            self._integrate()
        self._point = point
        self._pending.clear()
        self._attitude_fix(quat, dt)

    def _attitude_fix(self, quat: Sequence[float], dt: float) -> None:
        """The attitude toward odom's ``quat``: q (x) exp(k log(q^-1 q_odom)), normalised
        (the log and :func:`_qnorm` inlined, then :func:`_qmul_exp`)."""
        bx, by, bz, bw = quat
        q = self._q
        if q is None or self.mocap_time <= 0.0:
            self._q = _qnorm([bx, by, bz, bw])
            return
        k = 1.0 - math.exp(-max(dt, 0.0) / self.mocap_time)
        ax, ay, az, aw = -q[0], -q[1], -q[2], q[3]  # q^-1 (x) q_odom
        x = aw * bx + ax * bw + ay * bz - az * by
        y = aw * by - ax * bz + ay * bw + az * bx
        z = aw * bz + ax * by - ay * bx + az * bw
        w = aw * bw - ax * bx - ay * by - az * bz
        if w < 0.0:
            x, y, z, w = -x, -y, -z, -w
        n = math.sqrt(x * x + y * y + z * z)
        if n < 1e-12:
            v0, v1, v2 = k * (2.0 * x), k * (2.0 * y), k * (2.0 * z)
        else:
            ang = 2.0 * math.atan2(n, w)
            v0, v1, v2 = k * (x / n * ang), k * (y / n * ang), k * (z / n * ang)
        x, y, z, w = _qmul_exp(q[0], q[1], q[2], q[3], v0, v1, v2)
        n = math.sqrt(x * x + y * y + z * z + w * w)
        sn = (-1.0 if w < 0.0 else 1.0) / n
        self._q = [x * sn, y * sn, z * sn, w * sn]

    def imu(self, t: float, gyro: Sequence[float], accel: Sequence[float],
            propagate: bool, offset: Sequence[float] | None = None) -> None:
        """An IMU sample at ``t`` s: attitude integrates the gyro since the previous sample and
        leans toward the accelerometer's tilt; with ``propagate`` the velocity and position of
        the point at ``offset`` (m, body axes, from the IMU; None = the IMU) integrate its
        specific force too (between and without odom). Integrated when read (class doc)."""
        g0, g1, g2 = gyro
        a0, a1, a2 = accel
        t_prev = self.t_imu
        dt = 0.0 if t_prev is None else min(max(t - t_prev, 0.0), 0.05)
        self.t_imu = t
        self.gyro, self.accel = [g0, g1, g2], [a0, a1, a2]
        self.samples += 1
        if self._q is None:
            self._g_prev = self.gyro
            return
        samples = self._samples
        samples.append((dt, g0, g1, g2, a0, a1, a2, propagate, offset))
        if len(samples) >= PENDING_MAX:
            self._integrate()

    def _integrate(self) -> None:
        """The waiting samples into the attitude, one by one (scalar math: :func:`_qmul_exp`;
        :func:`rotation_rows` and :func:`_qnorm` inlined, the same operations in the same
        order)."""
        x, y, z, w = self._q  # type: ignore[misc]
        gp0, gp1, gp2 = self._g_prev
        G, band, tilt_time = self.gravity, self.tilt_band, self.tilt_time
        pending = self._pending
        sqrt = math.sqrt
        for dt, g0, g1, g2, a0, a1, a2, propagate, offset in self._samples:
            if dt <= 0.0:
                gp0, gp1, gp2 = g0, g1, g2
                continue
            # the gyro, trapezoidal rule over the sample interval: q (x) exp(v)
            v0, v1, v2 = 0.5 * (g0 + gp0) * dt, 0.5 * (g1 + gp1) * dt, 0.5 * (g2 + gp2) * dt
            x, y, z, w = _qmul_exp(x, y, z, w, v0, v1, v2)
            an = sqrt(a0 * a0 + a1 * a1 + a2 * a2)
            if tilt_time > 0.0 and abs(an - G) < band:
                u0 = 2 * (x * z - y * w)  # world z in body axes (R^T z)
                u1 = 2 * (y * z + x * w)
                u2 = 1 - 2 * (x * x + y * y)
                m0, m1, m2 = a0 / an, a1 / an, a2 / an
                k = dt / tilt_time
                # up x m turns the estimate's up toward m: q (x) exp(-k up x m)
                v0, v1, v2 = -k * (u1 * m2 - u2 * m1), -k * (u2 * m0 - u0 * m2), \
                    -k * (u0 * m1 - u1 * m0)
                x, y, z, w = _qmul_exp(x, y, z, w, v0, v1, v2)
            n = sqrt(x * x + y * y + z * z + w * w)
            sn = (-1.0 if w < 0.0 else 1.0) / n
            x, y, z, w = x * sn, y * sn, z * sn, w * sn
            if propagate:
                pending.append((dt, g0, g1, g2, a0, a1, a2, x, y, z, w, offset))
            gp0, gp1, gp2 = g0, g1, g2
        self._samples.clear()
        self._q = [x, y, z, w]
        self._g_prev = [gp0, gp1, gp2]
        if len(pending) >= PENDING_MAX:
            self._propagate()

    def _propagate(self) -> None:
        """Integrate the waiting samples into position and velocity (R a_p - g z)."""
        if self._point is not None:
            pos, vel = self._point()
            self._pos, self._vel = [float(v) for v in pos], [float(v) for v in vel]
            self._point = None
        p0, p1, p2 = self._pos
        v0, v1, v2 = self._vel
        G = self.gravity
        for dt, g0, g1, g2, a0, a1, a2, x, y, z, w, d in self._pending:
            if d is not None:  # the point's specific force: + omega x (omega x d)
                d0, d1, d2 = d
                w0, w1, w2 = g1 * d2 - g2 * d1, g2 * d0 - g0 * d2, g0 * d1 - g1 * d0
                a0, a1, a2 = a0 + g1 * w2 - g2 * w1, a1 + g2 * w0 - g0 * w2, \
                    a2 + g0 * w1 - g1 * w0
            c0 = ((1 - 2 * (y * y + z * z)) * a0 + 2 * (x * y - z * w) * a1
                  + 2 * (x * z + y * w) * a2)
            c1 = (2 * (x * y + z * w) * a0 + (1 - 2 * (x * x + z * z)) * a1
                  + 2 * (y * z - x * w) * a2)
            c2 = (2 * (x * z - y * w) * a0 + 2 * (y * z + x * w) * a1
                  + (1 - 2 * (x * x + y * y)) * a2 - G)
            p0, p1, p2 = p0 + (v0 + 0.5 * c0 * dt) * dt, p1 + (v1 + 0.5 * c1 * dt) * dt, \
                p2 + (v2 + 0.5 * c2 * dt) * dt
            v0, v1, v2 = v0 + c0 * dt, v1 + c1 * dt, v2 + c2 * dt
        self._pending.clear()
        self._pos, self._vel = [p0, p1, p2], [v0, v1, v2]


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
