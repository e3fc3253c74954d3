"""The link board's failsafe on link loss: a controlled descent on its own IMU, not a cut.

Pure Python for MicroPython and CPython (no numpy, lists of floats). The firmware
(:class:`halo_board.Board`) runs it, and the simulator's board emulator runs this same file
(``halo_ros.sim.board_failsafe`` loads it), so the two cannot differ.

When no valid motor command came for ``command_timeout`` while the ESCs are armed and the hover
thrust carries the robot (at least :data:`AIRBORNE_FRACTION` of its weight, :func:`airborne`),
the board flies the robot down by itself (:class:`Descent`):

- Hover thrust: a first-order filter (:data:`HOVER_FILTER` s, :class:`HoverFilter`) of the
  thrust of the accepted motor commands is the hover estimate T_h (n,) N when the link goes
  quiet.
- Vertical: the board integrates its accelerometer all the time with a leak toward zero
  (:class:`VerticalEstimator`, time constant :data:`LEAK_TIME`: without a position reference
  the board assumes it does not move in the long run), without the leak once it takes over,
  giving its vertical velocity v (m/s, up). The target descent speed ramps from 0 to
  ``descent_speed`` over ``ramp_time``; a PI loop on e = v_target - v (gains
  :data:`VELOCITY_GAIN`, :data:`VELOCITY_INTEGRAL`, the integral's share at most
  :data:`INTEGRAL_LIMIT` g) gives the collective scale s = (1 + (k_p e + k_i int e) / g) /
  cos(tilt), clamped to :data:`SCALE_RANGE`.
- Attitude: level hold on the IMU's attitude and body rates, a PD of natural frequency
  ``attitude_frequency`` and damping :data:`DAMPING` on roll and pitch with the ring's inertia
  at the form, yaw rate damped. The torques reach the rotors through the torque columns of the
  pseudo-inverse of the allocation matrix at the form (:meth:`Ring.mixer`):
  T = s T_h + pinv(Q)[:, 3:] tau, clamped to the thrust range.
- Cut (motors to the safe command, ESCs disarmed as after the plain watchdog): on touchdown
  (descending at least half the target speed too slowly for :data:`TOUCHDOWN_TIME` s after the
  ramp: the ground holds it), past ``max_tilt`` rad of tilt, or ``max_time`` s after it took
  over.

A valid motor command ends the descent: the flight controller has the robot again.
``descent_speed`` 0 disables the failsafe (the watchdog cuts the motors at once).

Units SI; body frame = ``base_link`` (FLU); quaternions [x, y, z, w], world from body.
Times inside a descent are s since it took over (small floats: the RP2040's floats are 32 bit).
"""

import math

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

#: The failsafe's parameters with their defaults, by the names of the simulator's parameters
#: (``simulator.failsafe_*``) and of the firmware's ``halo_config.PARAMS``.
DEFAULTS = {
    "failsafe_descent_speed": 0.4,   # m/s; 0 = no failsafe (cut at the watchdog)
    "failsafe_ramp_time": 1.0,       # s: the descent speed ramps up over this
    "failsafe_max_tilt": 0.6,        # rad: cut past this tilt
    "failsafe_max_time": 20.0,       # s: cut this long after taking over
}
#: Natural frequency of the level hold, rad/s.
ATTITUDE_FREQUENCY = 8.0

#: The robot fields (``robot`` block of halo.yaml) the failsafe uses.
RING_FIELDS = ("n_links", "link_length", "link_mass", "rotor_tilt", "tilt_axis", "tilt_signs",
               "spin_dirs", "kappa", "thrust_min", "thrust_max", "gravity")


class Settings:
    """The failsafe's settings (:data:`DEFAULTS`): speeds m/s, times s, angles rad."""

    def __init__(self, descent_speed=0.4, ramp_time=1.0, max_tilt=0.6, max_time=20.0,
                 attitude_frequency=ATTITUDE_FREQUENCY):
        self.descent_speed = float(descent_speed)
        self.ramp_time = float(ramp_time)
        self.max_tilt = float(max_tilt)
        self.max_time = float(max_time)
        self.attitude_frequency = float(attitude_frequency)

    @property
    def enabled(self):
        return self.descent_speed > 0.0


def settings_from(params):
    """:class:`Settings` from a dict with the :data:`DEFAULTS` names (missing: the default)."""
    def get(name):
        return params.get(name, DEFAULTS[name])

    return Settings(get("failsafe_descent_speed"), get("failsafe_ramp_time"),
                    get("failsafe_max_tilt"), get("failsafe_max_time"))


class Curve:
    """The ESC thrust curve T(u) = c0 + c1 u + c2 u^2 (N, u in [0, 1]) on the thrust range
    [lo, hi] N: the bridge's ``thrust_curve`` (``halo_ros.hardware.bridge.ThrustCurve``)."""

    def __init__(self, coeffs, lo, hi):
        self.c0, self.c1, self.c2 = (float(c) for c in coeffs)
        self.lo = float(lo)
        self.hi = float(hi)

    def thrust(self, u):
        """Thrust (N) of the command ``u`` (clipped to [0, 1])."""
        u = 0.0 if u < 0.0 else min(u, 1.0)
        return self.c0 + u * (self.c1 + self.c2 * u)

    def command(self, t):
        """The command in [0, 1] of thrust ``t`` N (clamped to the thrust range first)."""
        c0, c1, c2 = self.c0, self.c1, self.c2
        t = self.lo if t < self.lo else min(t, self.hi)
        dt = t - c0
        if not dt > 0.0:
            dt = 0.0
        disc = c1 * c1 + 4.0 * c2 * dt
        den = c1 + math.sqrt(max(0.0, disc))
        u = 2.0 * dt / den if den > 0.0 else 0.0
        return 0.0 if u < 0.0 else min(u, 1.0)


class HoverFilter:
    """The hover estimate (n,) N: first-order filter (:data:`HOVER_FILTER`) of the thrusts of
    the accepted commands; the first command sets it. ``update(thrusts, dt)``: ``dt`` s since
    the previous one."""

    def __init__(self):
        self.hover = None

    def update(self, thrusts, dt):
        if self.hover is None:
            self.hover = [float(t) for t in thrusts]
            return self.hover
        a = 1.0 - math.exp(-max(0.0, dt) / HOVER_FILTER)
        self.hover = [h + a * (t - h) for h, t in zip(self.hover, thrusts)]  # noqa: B905 (MicroPython's zip has no strict)
        return self.hover


class VerticalEstimator:
    """The board's vertical velocity ``v`` (m/s, up): the integrated accelerometer high-passed
    with :data:`LEAK_TIME` (exact first-order discretisation). ``update(dt, dv)``: ``dv`` m/s
    gained in ``dt`` s; :meth:`hold` stops the leak (during the descent)."""

    def __init__(self):
        self.v = 0.0
        self.leak = True

    def update(self, dt, dv):
        if dt > 0.0:
            decay = math.exp(-dt / LEAK_TIME) if self.leak else 1.0
            self.v = self.v * decay + dv
        return self.v

    def hold(self, on=True):
        """Stop (``on``) or restart the leak."""
        self.leak = not on


def airborne(hover, ring):
    """The hover thrusts (N) carry the robot (at least :data:`AIRBORNE_FRACTION` of its
    weight)."""
    return sum(hover) >= AIRBORNE_FRACTION * ring.mass * ring.gravity


def _solve(a, b):
    """x with a x = b (a: k x k, b: k x m, lists of rows), Gauss-Jordan with partial pivoting.
    ValueError when a is singular."""
    k = len(a)
    m = [list(ra) + list(rb) for ra, rb in zip(a, b)]  # noqa: B905 (MicroPython's zip has no strict)
    for c in range(k):
        piv = c
        for r in range(c + 1, k):
            if abs(m[r][c]) > abs(m[piv][c]):
                piv = r
        if abs(m[piv][c]) < 1e-9:
            raise ValueError("singular matrix")
        m[c], m[piv] = m[piv], m[c]
        inv = 1.0 / m[c][c]
        row = [v * inv for v in m[c]]
        m[c] = row
        for r in range(k):
            if r != c and m[r][c] != 0.0:
                f = m[r][c]
                m[r] = [v - f * w for v, w in zip(m[r], row)]  # noqa: B905 (MicroPython's zip has no strict)
    return [r[k:] for r in m]


class Ring:
    """What the failsafe knows of the robot: the ``robot`` fields :data:`RING_FIELDS` (a dict
    with halo.yaml's names and units). Body frame as ``halo_ros.core.model``: the ring in the
    x-y plane from the start of link 1, rotors at the link midpoints."""

    def __init__(self, robot):
        self.n = int(robot["n_links"])
        self.L = float(robot["link_length"])
        self.link_mass = float(robot["link_mass"])
        self.mass = self.n * self.link_mass
        self.rotor_tilt = float(robot["rotor_tilt"])
        self.lateral = robot["tilt_axis"] == "lateral"
        self.tilt_signs = [float(s) for s in robot["tilt_signs"]]
        self.spin_dirs = [float(s) for s in robot["spin_dirs"]]
        self.kappa = float(robot["kappa"])
        self.thrust_min = float(robot["thrust_min"])
        self.thrust_max = float(robot["thrust_max"])
        self.gravity = float(robot["gravity"])

    def mixer(self, q):
        """(pinv(Q)[:, 3:] as n rows of 3 (N per N m), the inertia's diagonal (3,) kg m^2) at
        the form ``q`` (n,) rad: Q (6, n) the allocation matrix about the CoG (thrust
        directions tilted by ``rotor_tilt``, drag torque ``kappa``), pinv = Q^T (Q Q^T)^-1;
        the inertia of thin rods of ``link_mass`` about the CoG."""
        n, L = self.n, self.L
        heading, x, y = 0.0, 0.0, 0.0
        dirs, mids = [], []
        for k in range(n):
            c, s = math.cos(heading), math.sin(heading)
            dirs.append((c, s))
            mids.append((x + 0.5 * L * c, y + 0.5 * L * s))
            x += L * c
            y += L * s
            heading += float(q[k])
        cx = sum(p[0] for p in mids) / n
        cy = sum(p[1] for p in mids) / n
        sb, cb = math.sin(self.rotor_tilt), math.cos(self.rotor_tilt)
        cols = []
        for k in range(n):
            (dx, dy), (rx, ry) = dirs[k], mids[k]
            t = sb * self.tilt_signs[k]
            ux, uy = (t * dx, t * dy) if self.lateral else (t * dy, -t * dx)
            px, py = rx - cx, ry - cy
            ks = self.kappa * self.spin_dirs[k]
            cols.append((ux, uy, cb, py * cb + ks * ux, -px * cb + ks * uy,
                         px * uy - py * ux + ks * cb))
        gram = [[sum(c[i] * c[j] for c in cols) for j in range(6)] for i in range(6)]
        eye = [[1.0 if i == j else 0.0 for j in range(6)] for i in range(6)]
        ginv = _solve(gram, eye)
        mix = [[sum(c[i] * ginv[i][j] for i in range(6)) for j in (3, 4, 5)] for c in cols]
        m = self.link_mass
        rod = L * L / 12.0
        sxx = syy = 0.0  # sum m e e^T and sum m r r^T, diagonal terms
        rxx = ryy = 0.0
        for k in range(n):
            (dx, dy), (rx, ry) = dirs[k], mids[k]
            sxx += m * dx * dx
            syy += m * dy * dy
            rxx += m * (rx - cx) ** 2
            ryy += m * (ry - cy) ** 2
        scalar = rod * m * n + rxx + ryy
        inertia = [scalar - rod * sxx - rxx, scalar - rod * syy - ryy, scalar]
        return mix, inertia


def tilt_of(quat):
    """(cos tilt, world up in the body frame (3,)) of a unit quaternion [x, y, z, w]."""
    x, y, z, w = quat
    up = (2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y))
    return up[2], up


class Descent:
    """One failsafe descent (module docstring), taking over with the hover thrusts ``hover``
    (n,) N at the form ``q`` (n,) rad of ``ring`` (:class:`Ring`, or its ``mixer`` result as
    ``mix``). :meth:`thrusts` is called with the time since the takeover."""

    def __init__(self, settings, ring, hover, q, mix=None):
        self.p = settings
        self.ring = ring
        self.hover = [float(h) for h in hover]
        self.mix, self.inertia = mix if mix is not None else ring.mixer(q)
        self._slow_since = None
        self._integral = 0.0  # int e dt, m
        self._last = 0.0
        self.reason = ""  # why it cut ("" while descending)
        self.max_tilt_seen = 0.0

    def thrusts(self, el, quat, omega, v):
        """Rotor thrusts (n,) N ``el`` s after the takeover with the IMU's attitude ``quat``,
        body rates ``omega`` (3,) rad/s and the board's vertical velocity ``v`` m/s; None: cut
        (:attr:`reason` says why)."""
        p, ring = self.p, self.ring
        cos_tilt, up = tilt_of(quat)
        tilt = math.acos(max(-1.0, min(1.0, cos_tilt)))
        self.max_tilt_seen = max(self.max_tilt_seen, tilt)
        if tilt > p.max_tilt:
            self.reason = f"tilt {math.degrees(tilt):.0f} deg > {math.degrees(p.max_tilt):.0f}"
            return None
        if el > p.max_time:
            self.reason = f"time bound {p.max_time:g} s"
            return None
        ramp = min(1.0, el / p.ramp_time) if p.ramp_time > 0.0 else 1.0
        v_target = -p.descent_speed * ramp
        if ramp >= 1.0 and v > v_target + 0.5 * p.descent_speed:
            if self._slow_since is None:
                self._slow_since = el
            if el - self._slow_since >= TOUCHDOWN_TIME:
                self.reason = "touchdown"
                return None
        else:
            self._slow_since = None
        g = ring.gravity
        e = v_target - v
        lim = INTEGRAL_LIMIT * g / VELOCITY_INTEGRAL
        step = el - self._last
        self._integral = min(max(self._integral + e * max(0.0, step), -lim), lim)
        self._last = el
        a = VELOCITY_GAIN * e + VELOCITY_INTEGRAL * self._integral
        scale = (1.0 + a / g) / max(cos_tilt, 0.5)
        scale = min(max(scale, SCALE_RANGE[0]), SCALE_RANGE[1])
        err = (up[1], -up[0])  # up x z_world: small-angle roll, pitch error (body axes)
        wn, z = p.attitude_frequency, DAMPING
        inertia = self.inertia
        tau = (-inertia[0] * (wn * wn * err[0] + 2.0 * z * wn * omega[0]),
               -inertia[1] * (wn * wn * err[1] + 2.0 * z * wn * omega[1]),
               -inertia[2] * 2.0 * z * wn * omega[2])  # yaw: rate damping only
        lo, hi = ring.thrust_min, ring.thrust_max
        out = []
        for h, m in zip(self.hover, self.mix):  # noqa: B905 (MicroPython's zip has no strict)
            t = scale * h + m[0] * tau[0] + m[1] * tau[1] + m[2] * tau[2]
            out.append(lo if t < lo else min(t, hi))
        return out
