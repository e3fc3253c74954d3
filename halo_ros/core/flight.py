"""Fully-actuated flight control of HALO (paper Sec. II-B-2, Eq. 5 and 6 corrected). Pure numpy.

Frames: ``world`` ENU; body = base-link frame (FLU); the "CoG frame" has the body axes and its
origin at the ring's CoG. Inputs are the base-link pose and twist (what ``odom`` carries) and the
measured joint angles; every cycle the model (CoG, inertia, Q, Q#, w) is recomputed from them.

Position (Eq. 6, with the gravity it omits):
    a   = clamp(Kp e + Kd (v_des - v_cog), +-max_accel) + Ki int(e) + a_des
                                                                     e = r_des - r_cog (world)
v_des, a_des are the target's velocity and acceleration (feed-forward: :class:`TargetVelocity`
estimates both from a streamed target; zero for a held one). Without v_des a target moving at v
lags by v Kd / Kp (0.33 m at 0.4 m/s with the default gains); without a_des a min-jerk move
lags by about a Kd / Kp^2 at its acceleration peaks.
    f   = R^T (M_eff (a + g z) - d_f)  (M_eff = M + M_obj: feed-forward of f_obj = M_obj g, Eq. 22)
Attitude (Eq. 7):
    alpha = clamp(Kp e_R + Kd (-omega), +-max_ang_accel) + Ki int(e_R)
    tau   = I alpha + omega x I omega - tau_obj - d_tau   (tau_obj = p_obj x f_obj, Eq. 23)

Disturbance observer (:class:`WrenchObserver`, momentum based as in aerial manipulation,
Ruggiero et al. 2014 / Tomic et al. 2017): the external wrench the model does not explain -
mass and inertia errors, wind, rotor gain and tilt errors, an unknown or wrongly given payload,
downwash on it - estimated from what the controller commanded and what the robot did:
    d_f   = K_f (M_eff v_cog - int(R f_applied - M_eff g z + d_f) dt)   (world, N)
    d_tau = K_t (I omega - int(tau_applied - omega x I omega + tau_obj + d_tau) dt)  (body, N m)
i.e. each is the true disturbance through a first-order low-pass of bandwidth K (rad/s); no
acceleration is differentiated. f/tau_applied = Q u of the allocated thrusts through the
assumed rotor lag. Safe: each estimate is clamped in norm, frozen (held) while the allocation
could not deliver the last wrench, while the CoG is within ``min_height`` of the ground (ground
contact is not a disturbance to learn) and in the open-loop landing; zero after ``reset``.
It is fed forward into the wrench (above). The position integrator stays for what is left.

Payload estimate: at ``set_payload`` with a mass (the grasp), the observer's estimate is taken
as the baseline (the robot's own errors, steady wind); from then on the carried object's mass
and CoG offset follow from the change of the estimate (level hover: tau_obj = p x (-m g z)):
    m_hat = M_obj - (d_f,z - b_z) / g,   p_hat from  m_hat g [z_b]x p = tau_obj + d_tau - b_tau
bounded to [0, payload_mass_max] and |p| <= payload_offset_max, frozen with the observer.
A downwash on the object counts into m_hat (it is a force the object puts on the robot).
``ControlOutput.disturbance`` and ``ControlOutput.payload_estimate`` report both.
e_R = log(R^T R_des) is the body-frame rotation vector from the current to the desired attitude:
to first order it is the Euler-angle error [phi, theta, psi]_err of Eq. 7, and it has no wrap or
gimbal-lock problem. r_cog = p_base + R c(q); v_cog = v_base + R (omega x c + dc/dt), dc/dt by
finite differences of c between cycles. M_eff = M (+ M_obj when the feed-forward is on).

Integrators: each clamped to |Ki int| <= i_max (per axis), outside the P+D clamp (so a steady
load is carried by the integral even while a large error saturates P+D); none runs while the
allocation could not deliver the last wrench (conditional integration = "frozen on saturation")
nor while landing.

Failsafe landing (the node decides when): closed loop while the pose is still measured - the
target descends at ``land_speed`` from where the robot is, x/y and attitude held - and open loop
when it is not: from the last good state, thrust along the last good attitude for a dead-reckoned
descent (accelerate to ``land_speed`` at ``land_accel``, then constant speed), zero thrust once
the dead-reckoned height reaches the ground.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import ClassVar

import numpy as np

from halo_ros.core.allocation import METHODS, AllocationResult, Allocator, pseudo_inverse
from halo_ros.core.config import RobotParams
from halo_ros.core.model import ModelState, RobotModel
from halo_ros.core.params import ConfigError, check_fields, param
from halo_ros.core.rotation import cross, quat_normalize, quat_to_matrix, so3_log, vnorm
from halo_ros.core.status import OK, WARN, Status

Z = np.array([0.0, 0.0, 1.0])
#: s a CoG rate estimate is held without a new joint sample (joint states come at ~100 Hz).
DCOG_HOLD = 0.015
#: s the touchdown conditions must hold (low, slow, thrust below weight) before "touched down".
TOUCHDOWN_HOLD = 0.2
#: commanded vertical force below this fraction of the weight = the ground carries the rest.
TOUCHDOWN_THRUST = 0.9
#: gain margin of the PD loops over the rotor lag (:meth:`ControllerParams.check_lag`): the
#: ideal loop with a first-order lag T goes unstable at kd = T kp; in lock-step (T = 30 ms plus
#: the mocap, IMU and command delays) attitude gains oscillate from kd = 1.3 T kp (kp_att 300,
#: kd_att 12: 4.5 deg wobble) and crash at 1.1 T kp (kp_att 360: 63 deg tilt)
LAG_MARGIN = 2.0
#: kg m: largest payload moment m |p_xy| (mass times horizontal CoG offset) the feed-forward
#: takes. The ring holds a moment it is told of only within its torque margin, and the observer
#: (``torque_max``) cannot undo a wrong one: 5 kg at 0.5 m (2.5 kg m) set in the
#: transformation with no payload aboard tilted the ring 20 deg and flew it 5 m off its setpoint
#: and on (562 m at 0.7 m), still armed after the mission's landing gave up; 1.5 kg m flew
#: the transformation within 9 deg. The mission's grasps are centred (form optimizer
#: cog_tolerance 5 mm: 0.006 kg m for its 1.25 kg object).
PAYLOAD_MOMENT_MAX = 1.0
VEC3_GAINS = ("kp_pos", "ki_pos", "kd_pos", "kp_att", "ki_att", "kd_att", "i_max_pos",
              "i_max_att")


def _v3(default: list[float], hi: float, unit: str, desc: str) -> tuple[float, float, float]:
    return param(default, lo=0.0, hi=hi, unit=unit, desc=desc, length=3, runtime=True)


@dataclass(frozen=True)
class Gains:
    """PID gains per axis (x, y, z) and limits. Position gains act on m -> m/s^2 (Kp 1/s^2,
    Ki 1/s^3, Kd 1/s); attitude gains on rad -> rad/s^2. i_max: clamp of the integral term
    (m/s^2, rad/s^2); max_accel (m/s^2) / max_ang_accel (rad/s^2): clamp of the P+D terms;
    i_zone_pos (m) / i_zone_att (rad): the error is clipped to +-zone before it is integrated.
    Ranges: what the 200 Hz loop and the ring's thrust can use (the ring accelerates at most
    ~8 m/s^2 upward; an attitude bandwidth sqrt(kp_att) above 20 rad/s is beyond the loop rate
    and the rotor lag). The clamps' lower ends leave the P+D terms the authority a form change
    and a rotor loss need: max_accel 0.01 let the ring sink 0.7 m in the bean transformation,
    bounce off the ground and climb away to 10 m; max_ang_accel 0.01 tipped it over (59 deg);
    at 1 m/s^2 and 3 rad/s^2 a rotor lost in the transformation is flown down within 7 deg."""

    kp_pos: tuple[float, float, float] = _v3([6.0, 6.0, 6.0], 100.0, "1/s^2",
                                             "position P gain per world axis x, y, z")
    ki_pos: tuple[float, float, float] = _v3([0.3, 0.3, 0.5], 50.0, "1/s^3",
                                             "position I gain per axis")
    kd_pos: tuple[float, float, float] = _v3([5.0, 5.0, 5.0], 50.0, "1/s",
                                             "position D gain per axis")
    kp_att: tuple[float, float, float] = _v3([36.0, 36.0, 25.0], 400.0, "1/s^2",
                                             "attitude P gain per body axis")
    ki_att: tuple[float, float, float] = _v3([4.0, 4.0, 3.0], 200.0, "1/s^3",
                                             "attitude I gain per body axis")
    kd_att: tuple[float, float, float] = _v3([12.0, 12.0, 10.0], 100.0, "1/s",
                                             "attitude D gain per body axis")
    i_max_pos: tuple[float, float, float] = _v3([2.0, 2.0, 5.0], 10.0, "m/s^2",
                                                "clamp of the position integral term per axis")
    i_max_att: tuple[float, float, float] = _v3([5.0, 5.0, 5.0], 50.0, "rad/s^2",
                                                "clamp of the attitude integral term per axis")
    max_accel: float = param(5.0, lo=1.0, hi=50.0, unit="m/s^2", runtime=True,
                             desc="clamp of the position P+D term per axis")
    max_ang_accel: float = param(30.0, lo=3.0, hi=200.0, unit="rad/s^2", runtime=True,
                                 desc="clamp of the attitude P+D term per axis")
    i_zone_pos: float = param(0.05, lo=1e-4, hi=1.0, unit="m", runtime=True,
                              desc="position error clipped to +-this before integration")
    i_zone_att: float = param(0.05, lo=1e-4, hi=1.0, unit="rad", runtime=True,
                              desc="attitude error clipped to +-this before integration")

    def __post_init__(self) -> None:
        check_fields(self, "gains")
        self.check_gains()

    def check_gains(self) -> None:
        """ConfigError (a ValueError) on an unstable PID: kp > 0, kd > 0, kd*kp > ki per axis."""
        for axis in range(3):  # Routh-Hurwitz of s^3 + Kd s^2 + Kp s + Ki: Kd Kp > Ki
            for kind in ("pos", "att"):
                kp = getattr(self, f"kp_{kind}")[axis]
                ki = getattr(self, f"ki_{kind}")[axis]
                kd = getattr(self, f"kd_{kind}")[axis]
                if kp <= 0.0 or kd <= 0.0 or kd * kp <= ki:
                    raise ConfigError(f"{kind} gains of axis {'xyz'[axis]}: need kp > 0, kd > 0 "
                                      f"and kd*kp > ki (stable PID), got kp={kp} ki={ki} kd={kd}")

    def with_changes(self, **changes: object) -> Gains:
        """A validated copy (ValueError on a bad value: nothing changes)."""
        return replace(self, **changes)

    def as_dict(self) -> dict[str, object]:
        """Field name -> value (tuples as lists)."""
        return {f.name: (list(getattr(self, f.name)) if f.name in VEC3_GAINS
                         else getattr(self, f.name)) for f in fields(self)}


def _finite_number(x: object) -> bool:
    return (isinstance(x, (int, float, np.floating, np.integer)) and not isinstance(x, bool)
            and math.isfinite(float(x)))


@dataclass(frozen=True)
class ObserverParams:
    """Disturbance observer, payload estimate and acceleration feed-forward (module doc)."""

    observer: bool = param(True, desc="estimate the external wrench and feed it forward",
                           runtime=True)
    force_bandwidth: float = param(5.0, lo=0.0, hi=30.0, unit="rad/s", runtime=True,
                                   desc="bandwidth of the external force estimate (0 = off)")
    torque_bandwidth: float = param(3.0, lo=0.0, hi=30.0, unit="rad/s", runtime=True,
                                    desc="bandwidth of the external torque estimate (0 = off)")
    force_max: float = param(30.0, lo=0.0, hi=100.0, unit="N", runtime=True,
                             desc="bound of |estimated external force|")
    torque_max: float = param(8.0, lo=0.0, hi=30.0, unit="N m", runtime=True,
                              desc="bound of |estimated external torque|")
    thrust_lag: float = param(0.03, lo=0.0, hi=0.2, unit="s", runtime=True,
                              desc="rotor lag assumed between command and thrust")
    min_height: float = param(0.08, lo=0.0, hi=1.0, unit="m", runtime=True,
                              desc="observer holds its estimate while the CoG is lower above "
                                   "the ground")
    payload_mass_max: float = param(8.0, lo=0.0, hi=10.0, unit="kg", runtime=True,
                                    desc="bound of the payload mass estimate")
    payload_offset_max: float = param(0.8, lo=0.0, hi=1.5, unit="m", runtime=True,
                                      desc="bound of |payload CoG offset estimate|")
    accel_feedforward: bool = param(True, runtime=True,
                                    desc="feed the target's acceleration forward")
    accel_max: float = param(3.0, lo=0.0, hi=10.0, unit="m/s^2", runtime=True,
                             desc="clamp of the acceleration feed-forward")

    def __post_init__(self) -> None:  # the schema's ranges hold for a direct construction too
        check_fields(self, "observer")


@dataclass(frozen=True)
class ControllerParams(Gains, ObserverParams):
    """Everything :class:`FlightController` is configured with: the gains, the observer and
    these (the flight controller's schema :class:`~halo_ros.core.flight_core.FlightParams`
    extends it; the controller takes either whole)."""

    allocation: str = param("bounded", choices=METHODS, runtime=True,
                            desc="bounded (never leaves the thrust range; gives up yaw first) "
                                 "or pseudo_inverse (Eq. 8-9, clipped)")
    min_manipulability: float = param(0.1, lo=0.0, hi=10.0, runtime=True,
                                      desc="w = sqrt(det(Q Q^T)) below this = singular form: "
                                           "keep the last good Q, diagnostics ERROR")
    land_speed: float = param(0.3, lo=0.1, hi=0.5, unit="m/s", runtime=True,
                              desc="failsafe descent speed (the touchdown speed: the descent "
                                   "does not slow down near the ground)")
    land_accel: float = param(1.0, lo=0.1, hi=5.0, unit="m/s^2", runtime=True,
                              desc="open-loop failsafe landing: acceleration to land_speed")
    touchdown_height: float = param(0.05, lo=0.0, hi=0.5, unit="m", runtime=True,
                                    desc="CoG this close above ground_z (and slow) = landed")
    ground_z: float = param(0.0, lo=-100.0, hi=100.0, unit="m", runtime=True,
                            desc="world height of the ground (failsafe landing)")
    payload_mass: float = param(0.0, lo=0.0, hi=5.0, unit="kg", runtime=True, while_armed=True,
                                desc="payload feed-forward mass (Eq. 22-23; 0 = off; the ring "
                                     "lifts at most about 5 kg; the mission sets it at the grasp)")
    payload_offset: tuple[float, float, float] = param(
        [0.0, 0.0, 0.0], lo=-1.0, hi=1.0, unit="m", length=3, runtime=True, while_armed=True,
        desc="payload CoG [x, y, z] from the ring CoG, CoG frame (base_link axes); "
             f"payload_mass x its xy distance at most {PAYLOAD_MOMENT_MAX:g} kg m")

    #: section named by the errors of a direct construction
    SECTION: ClassVar[str] = "flight_controller"

    def __post_init__(self) -> None:
        check_fields(self, self.SECTION)
        self.check_gains()
        self.check_lag()
        why = payload_refusal(self.payload_mass, self.payload_offset)
        if why:
            raise ConfigError(f"{self.SECTION}: {why}")

    def check_lag(self) -> None:
        """ConfigError on gains the rotor lag makes unstable: kd > LAG_MARGIN thrust_lag kp per
        axis (position and attitude loops alike: the ring's force and torque both come from the
        rotors)."""
        for axis in range(3):  # Routh-Hurwitz of s^2 (T s + 1) + Kd s + Kp: Kd > T Kp
            for kind in ("pos", "att"):
                kp = getattr(self, f"kp_{kind}")[axis]
                kd = getattr(self, f"kd_{kind}")[axis]
                if kd <= LAG_MARGIN * self.thrust_lag * kp:
                    raise ConfigError(
                        f"{self.SECTION}: {kind} gains of axis {'xyz'[axis]}: kd_{kind} {kd:g} "
                        f"must be above {LAG_MARGIN:g} x thrust_lag {self.thrust_lag:g} s x "
                        f"kp_{kind} {kp:g} = {LAG_MARGIN * self.thrust_lag * kp:g} (the rotor "
                        f"lag makes the loop oscillate)")


def payload_refusal(mass: float, offset: object) -> str:
    """Why a payload feed-forward of ``mass`` kg at ``offset`` (3,) m (CoG frame) is refused:
    its moment m |p_xy| beyond :data:`PAYLOAD_MOMENT_MAX`; "" = taken."""
    off = np.asarray(offset, dtype=float).reshape(-1)
    moment = float(mass) * math.hypot(float(off[0]), float(off[1]))
    if moment > PAYLOAD_MOMENT_MAX:
        return (f"payload_mass {float(mass):g} kg x |payload_offset xy| "
                f"{math.hypot(float(off[0]), float(off[1])):.3g} m = {moment:.3g} kg m is beyond "
                f"{PAYLOAD_MOMENT_MAX:g} kg m (more than the ring can be told to hold)")
    return ""


@dataclass
class PayloadEstimate:
    """Online estimate of the carried object: mass (kg) and CoG offset from the ring CoG (m,
    body axes). ``active`` since ``set_payload`` with a mass; ``frozen`` = not updated this cycle
    (saturated allocation, near the ground, open loop)."""

    mass: float
    offset: np.ndarray
    active: bool
    frozen: bool


class WrenchObserver:
    """Estimate of the external force (world, N) and torque (body, N m) that the nominal model
    does not explain (module doc). Pure state machine: ``update`` once per cycle.

    Force: an extended-state observer of the CoG position (states r, v, d; poles at
    -``force_bandwidth`` triple): it uses the CoG *position* (base pose + R c(q), no derivative),
    so the base-link velocity spikes of a transforming ring (the servos move the base link
    relative to the CoG in steps) do not reach the estimate. Torque: momentum observer on
    h = I omega (first-order, bandwidth ``torque_bandwidth``)."""

    def __init__(self, params: ObserverParams | None = None) -> None:
        self.params = params or ObserverParams()
        self.reset()

    def reset(self) -> None:
        """Zero the estimates and forget the state (next update restarts the observer)."""
        self.force = np.zeros(3)
        self.torque = np.zeros(3)
        self._r: list[float] | None = None  # estimated CoG position, world m
        self._v = [0.0, 0.0, 0.0]  # estimated CoG velocity, world m/s
        self._h_model: list[float] | None = None  # integrated model momentum, body kg m^2/s
        self._applied: list[float] | None = None  # lagged applied wrench, body [f, tau]
        self.frozen = True
        self._held = _ALL6  # components not updated in the last step
        self.updates = 0
        self.holds = 0

    @property
    def held(self) -> np.ndarray:
        """(6,) bool: the components [f (world axes), tau] not updated in the last step."""
        return np.array(self._held, dtype=bool)

    def applied(self, wrench: np.ndarray, dt: float) -> None:
        """The wrench (body, [N, N m]) the allocation delivered this cycle, through the lag."""
        w = np.asarray(wrench, dtype=float).tolist()
        if self._applied is None:  # the first one as it is (the rotors were already running)
            self._applied = w
            return
        tl = self.params.thrust_lag
        k = 1.0 if tl <= 0.0 else min(dt / (tl + dt), 1.0)
        self._applied = [a + k * (x - a) for a, x in zip(self._applied, w, strict=True)]

    def update(self, dt: float, mass: float, gravity: float, R: np.ndarray | list[float],
               r: np.ndarray | list[float], v: np.ndarray | list[float],
               h: np.ndarray | list[float], omega: np.ndarray | list[float],
               tau_model: np.ndarray | list[float], run: bool,
               hold: np.ndarray | list[bool] | None = None) -> None:
        """One step of ``dt`` s: ``mass`` kg of the model, ``R`` the attitude ((3, 3) or its 9
        entries row by row), ``r``/``v`` measured CoG position and velocity (world), ``h`` =
        I omega (body), ``tau_model`` the modelled external torque (body, e.g. the payload's).
        ``run`` False holds the estimates (the state estimates go on); ``hold`` (6,) bool holds
        single components [f (world axes), tau] (those the allocation could not deliver).
        The 3-vector algebra runs on Python floats, per component (cheaper than numpy)."""
        self._update(dt, mass, gravity, _rows(R), _floats(r), _floats(v), _floats(h),
                     _floats(omega), _floats(tau_model), run, hold)

    def _update(self, dt: float, mass: float, gravity: float, R: list[float], r: list[float],
                v: list[float], h: list[float], omega: list[float], tau_model: list[float],
                run: bool, hold: list[bool] | None) -> None:
        """:meth:`update` on lists of Python floats (``R`` row by row) that the observer may
        keep (they are never changed in place)."""
        p = self.params
        if not p.observer:
            self.force = np.zeros(3)
            self.torque = np.zeros(3)
        if self._r is None or self._applied is None or dt <= 0.0:
            self._r, self._v, self._h_model = r, v, h
            self.frozen = True
            self._held = _ALL6
            return
        learn = run and p.observer
        keep = _NONE6 if hold is None else tuple(bool(x) for x in hold)
        self._held = keep if learn else _ALL6
        self.frozen = not learn or any(keep)
        self.updates += int(learn)
        self.holds += int(not learn)
        wo = p.force_bandwidth
        f0, f1, f2 = self.force.tolist()
        (r0, r1, r2), (v0, v1, v2), app = self._r, self._v, self._applied
        e0, e1, e2 = r[0] - r0, r[1] - r1, r[2] - r2
        M = R
        a0, a1, a2 = app[0], app[1], app[2]
        acc0 = ((M[0] * a0 + M[1] * a1 + M[2] * a2) + f0) / mass
        acc1 = ((M[3] * a0 + M[4] * a1 + M[5] * a2) + f1) / mass
        acc2 = ((M[6] * a0 + M[7] * a1 + M[8] * a2) + f2) / mass - gravity
        k1, k2 = 3.0 * wo, 3.0 * wo * wo
        if wo <= 0.0:  # no force estimate: track the measurement
            self._r, self._v = r, v
        else:
            self._r = [r0 + (v0 + k1 * e0) * dt, r1 + (v1 + k1 * e1) * dt,
                       r2 + (v2 + k1 * e2) * dt]
            self._v = [v0 + (acc0 + k2 * e0) * dt, v1 + (acc1 + k2 * e1) * dt,
                       v2 + (acc2 + k2 * e2) * dt]
            if learn:
                km = mass * wo ** 3
                self.force = np.array(_clip_norm3(
                    [f0 if keep[0] else f0 + km * e0 * dt, f1 if keep[1] else f1 + km * e1 * dt,
                     f2 if keep[2] else f2 + km * e2 * dt], p.force_max))
        kt = p.torque_bandwidth
        t0, t1, t2 = self.torque.tolist()
        w0, w1, w2 = omega
        m0, m1, m2 = tau_model
        h0, h1, h2 = h
        hm = self._h_model
        assert hm is not None
        # model momentum: integral of (applied - omega x h + tau_model + estimate)
        hm0 = hm[0] + (app[3] - (w1 * h2 - w2 * h1) + m0 + t0) * dt
        hm1 = hm[1] + (app[4] - (w2 * h0 - w0 * h2) + m1 + t1) * dt
        hm2 = hm[2] + (app[5] - (w0 * h1 - w1 * h0) + m2 + t2) * dt
        if learn and kt > 0.0:
            est = _clip_norm3([kt * (h0 - hm0), kt * (h1 - hm1), kt * (h2 - hm2)], p.torque_max)
            t0 = t0 if keep[3] else est[0]
            t1 = t1 if keep[4] else est[1]
            t2 = t2 if keep[5] else est[2]
            self.torque = np.array([t0, t1, t2])
        self._h_model = ([h0 - t0 / kt, h1 - t1 / kt, h2 - t2 / kt] if kt > 0.0
                         else [h0 - 0.0, h1 - 0.0, h2 - 0.0])


_ALL6 = (True,) * 6
_NONE6 = (False,) * 6


def _floats(x: np.ndarray | list[float] | tuple[float, ...]) -> list[float]:
    """A small vector as a new list of Python floats."""
    return x.tolist() if isinstance(x, np.ndarray) else list(map(float, x))


def _rows(R: np.ndarray | list[float]) -> list[float]:
    """The 9 entries of a rotation matrix, row by row (a (3, 3) array or already a list)."""
    return R.ravel().tolist() if isinstance(R, np.ndarray) else R


def _rotation(quat: np.ndarray) -> list[float]:
    """R(quat) of [x, y, z, w] normalised, row by row (as quat_to_matrix(quat_normalize(q));
    ValueError for a zero or non-finite quaternion)."""
    x, y, z, w = _floats(quat)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(n) or n < 1e-12:
        quat_normalize(np.asarray(quat, dtype=float))  # raises with the reason
    x, y, z, w = x / n, y / n, z / n, w / n
    return [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]


def _mv(M: list[float], v: list[float]) -> list[float]:
    """M @ v for a row-by-row 3 x 3 ``M``."""
    return [M[0] * v[0] + M[1] * v[1] + M[2] * v[2], M[3] * v[0] + M[4] * v[1] + M[5] * v[2],
            M[6] * v[0] + M[7] * v[1] + M[8] * v[2]]


def _mtv(M: list[float], v: list[float]) -> list[float]:
    """M^T @ v for a row-by-row 3 x 3 ``M``."""
    return [M[0] * v[0] + M[3] * v[1] + M[6] * v[2], M[1] * v[0] + M[4] * v[1] + M[7] * v[2],
            M[2] * v[0] + M[5] * v[1] + M[8] * v[2]]


def _mtm(A: list[float], B: list[float]) -> list[float]:
    """A^T @ B for row-by-row 3 x 3 matrices, row by row."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = A
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = B
    return [a0 * b0 + a3 * b3 + a6 * b6, a0 * b1 + a3 * b4 + a6 * b7, a0 * b2 + a3 * b5 + a6 * b8,
            a1 * b0 + a4 * b3 + a7 * b6, a1 * b1 + a4 * b4 + a7 * b7, a1 * b2 + a4 * b5 + a7 * b8,
            a2 * b0 + a5 * b3 + a8 * b6, a2 * b1 + a5 * b4 + a8 * b7, a2 * b2 + a5 * b5 + a8 * b8]


def _yaw_to(R: list[float], T: list[float]) -> list[float]:
    """The target attitude ``T`` turned about world z so that its heading is that of ``R``
    (both row by row): Rz(yaw(R) - yaw(T)) T, the reduced attitude target that tracks tilt
    only."""
    d = math.atan2(R[3], R[0]) - math.atan2(T[3], T[0])
    c, s = math.cos(d), math.sin(d)
    return [c * T[0] - s * T[3], c * T[1] - s * T[4], c * T[2] - s * T[5],
            s * T[0] + c * T[3], s * T[1] + c * T[4], s * T[2] + c * T[5], T[6], T[7], T[8]]


def _cross(a: list[float], b: list[float]) -> list[float]:
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _clamp(x: float, lo: float, hi: float) -> float:
    """min(max(x, lo), hi) (NaN stays NaN), without the builtins' call cost."""
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


def _clip_norm3(x: list[float], limit: float) -> list[float]:
    """``x`` scaled down to norm ``limit`` if longer."""
    n = math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
    if n > limit:
        s = limit / n
        return [x[0] * s, x[1] * s, x[2] * s]
    return x


def _so3_log(M: list[float]) -> list[float]:
    """so3_log of a row-by-row rotation matrix, on floats (numpy near pi)."""
    cos_a = 0.5 * (M[0] + M[4] + M[8] - 1.0)
    cos_a = _clamp(cos_a, -1.0, 1.0)
    a = math.acos(cos_a)
    v = [M[7] - M[5], M[2] - M[6], M[3] - M[1]]
    if a < 1e-6:
        return [0.5 * v[0], 0.5 * v[1], 0.5 * v[2]]
    if a > math.pi - 1e-6:
        return so3_log(np.array(M).reshape(3, 3)).tolist()
    k = a / (2.0 * math.sin(a))
    return [k * v[0], k * v[1], k * v[2]]


def _integrate(x: list[float], err: list[float] | None, zone: float, dt: float,
               ki: tuple[float, ...], lim: tuple[float, ...]) -> list[float]:
    """Integrator values ``x`` + clip(err, +-zone) dt (err None: unchanged), each clamped to
    |ki x| <= lim (0 without ki)."""
    out = []
    for i in range(3):  # (_clamp written out)
        if err is None:
            v = x[i]
        else:
            e = err[i]
            if e < -zone:
                e = -zone
            elif e > zone:
                e = zone
            v = x[i] + e * dt
        k = ki[i]
        bound = lim[i] / k if k > 0.0 else 0.0
        if v < -bound:
            v = -bound
        elif v > bound:
            v = bound
        out.append(v)
    return out


def _absmax(x: list[float]) -> float:
    """max |x_i| as np.max(np.abs(x)) (NaN if one is NaN)."""
    if any(map(math.isnan, x)):
        return math.nan
    return max(map(abs, x), default=0.0)


def _level_offset(k: float, zb: list[float], tau: list[float]) -> list[float]:
    """The planar offset p (2,) minimising |k [z_b]x [p; 0] - tau| (the torque of a weight k
    along -z_b at p, body axes): the 2 x 2 normal equations, lstsq when nearly singular."""
    z0, z1, z2 = zb
    m00, m01, m11 = z2 * z2 + z1 * z1, -z0 * z1, z2 * z2 + z0 * z0
    det = m00 * m11 - m01 * m01
    if not det > 1e-12 * (m00 + m11) ** 2 or k == 0.0:
        A = k * np.array([[0.0, -z2], [z2, 0.0], [-z1, z0]])
        return np.linalg.lstsq(A, np.array(tau), rcond=None)[0].tolist()
    r0 = (z2 * tau[1] - z1 * tau[2]) / k  # A^T tau / k^2 = M p
    r1 = (z0 * tau[2] - z2 * tau[0]) / k
    return [(m11 * r0 - m01 * r1) / det, (m00 * r1 - m01 * r0) / det]


def _finite3(x: np.ndarray | list[float], what: str) -> np.ndarray:
    """A copy of ``x`` as a float (3,) array; ValueError unless it is 3 finite values."""
    if type(x) is np.ndarray and x.dtype == _F64 and x.shape == (3,):
        a = x.copy()  # (np.array(x, dtype=float) of a float array: the same copy)
    else:
        a = np.array(x, dtype=float)
        if a.shape != (3,):
            raise ValueError(f"{what} must be 3 finite values, got {x}")
    a0, a1, a2 = a.tolist()
    if not (math.isfinite(a0) and math.isfinite(a1) and math.isfinite(a2)):
        raise ValueError(f"{what} must be 3 finite values, got {x}")
    return a


_F64 = np.dtype(float)


def _unit_quat_floats(quat: np.ndarray | list[float]) -> list[float]:
    """quat_normalize(quat) as 4 Python floats (the same operations: q / |q|, negated for
    w < 0); ValueError for a zero or non-finite quaternion, as there."""
    if type(quat) is np.ndarray and quat.dtype == _F64 and quat.shape == (4,):
        x, y, z, w = quat.tolist()
        n = math.sqrt(x * x + y * y + z * z + w * w)  # x . x in numpy's order
        if math.isfinite(n) and n >= 1e-12:
            x, y, z, w = x / n, y / n, z / n, w / n
            return [-x, -y, -z, -w] if w < 0.0 else [x, y, z, w]
    return quat_normalize(quat).tolist()


def _clip(x: np.ndarray, lo: float | np.ndarray, hi: float | np.ndarray) -> np.ndarray:
    """np.clip(x, lo, hi) (its definition, min(max(x, lo), hi)) without np.clip's dispatch."""
    return np.minimum(np.maximum(x, lo), hi)


@dataclass
class Measurement:
    """One cycle's inputs: base-link pose/twist (odom convention) and joint angles."""

    position: np.ndarray  # (3,) m, base-link origin in world
    quat: np.ndarray  # (4,) [x, y, z, w] base-link attitude in world
    velocity: np.ndarray  # (3,) m/s, base-link origin velocity in WORLD axes
    omega: np.ndarray  # (3,) rad/s, body angular velocity
    q: np.ndarray  # (n,) rad
    qdot: np.ndarray | None = None  # (n,) rad/s measured joint velocities (None: estimated)


@dataclass
class ControlOutput:
    """What one control cycle produced."""

    thrusts: np.ndarray  # (n,) N, within the thrust range
    wrench: np.ndarray  # (6,) desired wrench at the CoG, body axes [f (N), tau (N m)]
    allocation: AllocationResult | None
    cog: np.ndarray  # (3,) measured CoG, world (nan when open loop)
    position_error: np.ndarray  # (3,) m, world
    attitude_error: np.ndarray  # (3,) rad, body rotation vector
    integrating: bool  # integrators ran this cycle
    mode: str  # "track" | "land" | "land_open_loop" | "landed"
    model: ModelState | None = None
    #: estimated external wrench [force (N, world), torque (N m, body)] fed forward
    disturbance: np.ndarray = field(default_factory=lambda: np.zeros(6))
    payload_estimate: PayloadEstimate | None = None
    target_acceleration: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass
class Payload:
    """Feed-forward of a grasped object: mass (kg) and CoG offset from the ring CoG (m, CoG
    frame = body axes). mass 0 = off."""

    mass: float = 0.0
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))


#: Why a failsafe landing ended without any measurement to land from.
NO_MEASUREMENT = "no measurement to land from: motors off, touchdown not detected"


class TargetVelocity:
    """Velocity feed-forward (world, m/s) of a streamed position target: the finite difference
    of successive targets on their own stamps (s), low-pass filtered (weight ``smoothing`` on
    the previous estimate). Zero until two targets came, once no new target arrived for
    ``max_gap`` s (receipt clock: a held target does not move), and after a jump faster than
    ``max_speed`` (a step is a new setpoint, not a trajectory). ``max_speed`` 0 turns it off.
    :meth:`acceleration` (m/s^2) is the finite difference of successive raw velocities,
    filtered the same way, zero until three targets of one trajectory came."""

    def __init__(self, max_speed: float = 1.0, max_gap: float = 0.25,
                 smoothing: float = 0.5) -> None:
        if not (max_speed >= 0.0 and max_gap > 0.0 and 0.0 <= smoothing < 1.0):
            raise ValueError("TargetVelocity: need max_speed >= 0, max_gap > 0, "
                             "0 <= smoothing < 1")
        self.max_speed, self.max_gap, self.smoothing = max_speed, max_gap, smoothing
        self._last: tuple[float, float, np.ndarray] | None = None  # stamp, receipt, position
        self._v = np.zeros(3)
        self._a = np.zeros(3)
        self._raw: tuple[float, np.ndarray] | None = None  # mid-stamp, raw velocity
        self._a_started = False
        self._started = False  # a difference has been taken since the last reset

    def update(self, stamp: float, received: float, position: np.ndarray) -> None:
        """A new target ``position`` (m) stamped ``stamp`` and received at ``received`` (s)."""
        p = np.asarray(position, dtype=float)
        last, self._last = self._last, (stamp, received, p.copy())
        if self.max_speed == 0.0 or last is None or received - last[1] > self.max_gap:
            self._reset_estimates()
            return
        dt = stamp - last[0]
        if not 0.0 < dt <= self.max_gap:
            return  # same or older stamp (a repeat, reordering): keep the estimate
        raw = (p - last[2]) / dt
        if vnorm(raw) > self.max_speed:
            self._reset_estimates()
            return  # a jump: a new setpoint
        k = self.smoothing if self._started else 0.0  # the first difference as it is
        self._v = k * self._v + (1.0 - k) * raw
        mid = 0.5 * (stamp + last[0])
        if self._raw is not None and mid > self._raw[0]:
            acc = (raw - self._raw[1]) / (mid - self._raw[0])
            ka = self.smoothing if self._a_started else 0.0
            self._a = ka * self._a + (1.0 - ka) * acc
            self._a_started = True
        self._raw = (mid, raw)
        self._started = True

    @property
    def received(self) -> float | None:
        """Receipt time (s) of the newest target, None before the first."""
        return None if self._last is None else self._last[1]

    def _reset_estimates(self) -> None:
        self._v, self._a, self._raw = np.zeros(3), np.zeros(3), None
        self._started = self._a_started = False

    def velocity(self, now: float) -> np.ndarray:
        """The estimate at receipt-clock time ``now`` (s): zero if the target is held."""
        if self._last is None or now - self._last[1] > self.max_gap:
            return np.zeros(3)
        return self._v.copy()

    def acceleration(self, now: float) -> np.ndarray:
        """The acceleration estimate (world, m/s^2) at receipt-clock time ``now`` (s)."""
        if self._last is None or now - self._last[1] > self.max_gap:
            return np.zeros(3)
        return self._a.copy()


class FlightController:
    """Position + attitude PID with per-cycle model update and allocation (module doc)."""

    def __init__(self, robot: RobotParams | None = None,
                 params: ControllerParams | None = None) -> None:
        self.model = RobotModel(robot)
        self.robot = self.model.params
        self.params = params if params is not None else ControllerParams()
        self.observer = WrenchObserver(self.params)
        self.allocator = Allocator(self.robot.thrust_min, self.robot.thrust_max,
                                   self.params.allocation, self.params.min_manipulability)
        self.payload = Payload()
        self.target_position = np.zeros(3)
        self.target_velocity = np.zeros(3)  # m/s, world: feed-forward of a moving target
        self.target_acceleration = np.zeros(3)  # m/s^2, world: its acceleration
        self._payload_base: tuple[np.ndarray, np.ndarray] | None = None  # d_f, d_tau at grasp
        self.payload_estimate = PayloadEstimate(0.0, np.zeros(3), False, True)
        self.target_quat = np.array([0.0, 0.0, 0.0, 1.0])
        self._R_target_rows = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]  # row by row
        #: (bytes of the last float64 target quaternion given, its unit quaternion, the rows
        #: of its rotation matrix): a held attitude target is normalised once
        self._target_q: tuple[bytes | None, np.ndarray, list[float]] | None = None
        self._state_floats: tuple | None = None  # (state, cog, inertia rows) as floats
        self.int_pos = np.zeros(3)
        self.int_att = np.zeros(3)
        self._t_prev: float | None = None
        self._cog_sample: tuple[float, np.ndarray, np.ndarray] | None = None  # t, q, c
        self._dcog = np.zeros(3)
        self._saturated_prev = False
        self._short = _NONE6  # wrench components last not delivered (body)
        self.mode = "track"
        self.landed_reason = ""  # why the failsafe landing ended ("" while it has not)
        self._land: dict[str, object] = {}
        self.last: ControlOutput | None = None
        self.last_good: Measurement | None = None
        self.state: ModelState | None = None
        n = self.model.n
        #: rotors the allocation may use (False: dropped, its thrust 0, its column of Q zero)
        self.rotor_available = np.ones(n, dtype=bool)
        self._dropped: list[int] = []
        self._dropped_q: tuple | None = None  # (state, Q, Q#, w) with the dropped columns zeroed
        #: track roll/pitch only: the attitude target takes the measured yaw (after a rotor loss)
        self.yaw_free = False
        #: the closed-loop landing may end on the pose ("touched down" from the measured CoG);
        #: False while the pose is dead-reckoned (the caller detects the touchdown)
        self.pose_touchdown = True
        self._touch_since: float | None = None
        #: per-cycle rotor-loss detector (:class:`halo_ros.core.faults.RotorFaultDetector`,
        #: duck-typed: ``update(...)`` -> rotor or -1); None = off
        self.fault_detector: object | None = None
        self.detected_rotor = -1  # the rotor the detector found dead this cycle (-1: none)
        self._q_rows: tuple | None = None  # (allocator Q, its rows as lists)
        self.set_payload(self.params.payload_mass, np.asarray(self.params.payload_offset))

    # --------------------------------------------------------- configuration
    @property
    def allocation_method(self) -> str:
        """'bounded' or 'pseudo_inverse'."""
        return self.allocator.method

    @allocation_method.setter
    def allocation_method(self, method: str) -> None:
        if method not in METHODS:
            raise ValueError(f"allocation must be one of {METHODS}, got {method!r}")
        self.allocator.method = method

    @property
    def gains(self) -> Gains:
        """The PID gains and limits (the parameters, a :class:`Gains`)."""
        return self.params

    def set_params(self, params: ControllerParams) -> None:
        """Replace the parameters (a validated set): the integrators are re-clamped to the new
        limits, the observer's estimates are kept, a changed configured payload is applied."""
        old, self.params = self.params, params
        self.observer.params = params
        self.allocation_method = params.allocation
        self.allocator.min_manipulability = params.min_manipulability
        self._clamp_integrators()
        if (old.payload_mass, old.payload_offset) != (params.payload_mass,
                                                      params.payload_offset):
            self.set_payload(params.payload_mass, np.asarray(params.payload_offset))

    def set_target(self, cog_position: np.ndarray, quat: np.ndarray,
                   velocity: np.ndarray | None = None,
                   acceleration: np.ndarray | None = None) -> None:
        """Desired CoG position (world, m), base-link attitude [x, y, z, w] (world), the
        target's velocity (world, m/s) and acceleration (world, m/s^2; None = zero)."""
        acc = np.zeros(3) if acceleration is None else _finite3(acceleration,
                                                                 "target acceleration")
        p = _finite3(cog_position, "target position")
        v = np.zeros(3) if velocity is None else _finite3(velocity, "target velocity")
        key = (quat.tobytes() if type(quat) is np.ndarray and quat.dtype == _F64
               and quat.shape == (4,) else None)
        c = self._target_q
        if key is None or c is None or c[0] != key:
            qn = _unit_quat_floats(quat)
            x, y, z, w = qn  # quat_to_matrix, on these floats
            rows = [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                    2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                    2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]
            c = (key, np.array(qn), rows)
            if key is not None:
                self._target_q = c
        self.target_quat = c[1].copy()
        self.target_position = p  # own copies
        self.target_velocity = v
        self.target_acceleration = acc
        self._R_target_rows = c[2]  # (never changed in place)

    def set_payload(self, mass: float, offset: np.ndarray | None = None) -> None:
        """Payload feed-forward (Eq. 22-23): object mass (kg, 0 = off), CoG offset (m, CoG
        frame)."""
        off = np.zeros(3) if offset is None else np.asarray(offset, dtype=float).reshape(-1)
        if not (_finite_number(mass) and mass >= 0.0) or off.shape != (3,) \
                or not np.isfinite(off).all():
            raise ValueError(f"payload: need mass >= 0 and a finite 3-vector offset, got "
                             f"{mass!r}, {offset!r}")
        why = payload_refusal(mass, off)
        if why:
            raise ValueError(f"payload: {why}")
        if mass > 0.0 and self._payload_base is None:  # a grasp: the baseline for the estimate
            self._payload_base = (self.observer.force.copy(), self.observer.torque.copy())
        elif mass == 0.0:
            self._payload_base = None
        self.payload = Payload(float(mass), off)
        self._update_payload_estimate(np.eye(3), frozen=True)

    def reset(self) -> None:
        """Zero the integrators, the disturbance and payload estimates and the timing state;
        back to tracking."""
        self.observer.reset()
        self._payload_base = None if self.payload.mass == 0.0 else (np.zeros(3), np.zeros(3))
        self.payload_estimate = PayloadEstimate(self.payload.mass, self.payload.offset.copy(),
                                                self._payload_base is not None, True)
        self.int_pos[:] = 0.0
        self.int_att[:] = 0.0
        self.landed_reason = ""
        self._t_prev = None
        self._cog_sample = None
        self._dcog = np.zeros(3)
        self._saturated_prev = False
        self._short = _NONE6
        self.mode = "track"
        self._land = {}
        self._touch_since = None
        self.pose_touchdown = True

    def hold_here(self, meas: Measurement) -> None:
        """Target = the measured CoG position and the measured yaw, level (used at arming)."""
        self.update_form(meas.q)
        R = quat_to_matrix(quat_normalize(meas.quat))
        cog = meas.position + R @ self.state.cog  # type: ignore[union-attr]
        yaw = math.atan2(R[1, 0], R[0, 0])
        self.set_target(cog, np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]))

    # ------------------------------------------------------------ per cycle
    def update_form(self, q: np.ndarray) -> ModelState:
        """Recompute CoG, inertia, Q, Q#, w for the measured joints; offer Q to the allocator
        (with the columns of dropped rotors zeroed: :meth:`drop_rotor`)."""
        st = self.state = self.model.update(np.asarray(q, dtype=float))
        if not self._dropped:
            self.allocator.update(st.Q, st.Q_pinv, st.manipulability)
            return st
        c = self._dropped_q
        if c is None or c[0] is not st:  # once per form
            Q = st.Q.copy()
            Q[:, self._dropped] = 0.0
            d = float(np.linalg.det(Q @ Q.T))
            w = math.sqrt(d) if d > 0.0 else 0.0
            pinv = pseudo_inverse(Q) if w > 0.0 else np.full(Q.T.shape, np.nan)
            Q.flags.writeable = False
            pinv.flags.writeable = False
            c = self._dropped_q = (st, Q, pinv, w)
        self.allocator.update(c[1], c[2], c[3])
        return st

    def drop_rotor(self, index: int) -> None:
        """Take rotor ``index`` (0-based) out of the allocation: its column of Q is zeroed and
        its thrust is 0 (bounds 0 ... 0) from the next cycle on; yaw is given up (the attitude
        target follows the measured yaw). Idempotent; :meth:`restore_rotors` undoes it."""
        if not self.rotor_available[index]:
            return
        self.rotor_available[index] = False
        self._dropped = [int(i) for i in np.flatnonzero(~self.rotor_available)]
        self._dropped_q = None
        self.yaw_free = True
        if self.state is not None:
            self.update_form(self.state.q)

    def restore_rotors(self) -> None:
        """Every rotor back in the allocation, yaw tracked again."""
        self.rotor_available[:] = True
        self._dropped = []
        self._dropped_q = None
        self.yaw_free = False
        if self.state is not None:
            self.update_form(self.state.q)

    def compute(self, t: float, meas: Measurement) -> ControlOutput:
        """One control cycle at time ``t`` (s, monotonic) from a measurement. The 3-vector
        algebra runs on Python floats, written out per component (much cheaper than numpy,
        or than loops, for 3-vectors)."""
        dt = self._dt(t)
        st = self.update_form(meas.q)
        g = self.params
        mode = self.mode
        track = mode == "track"
        cog_b, inertia = self._floats_of(st)
        R = _rotation(meas.quat)
        R0, R1, R2, R3, R4, R5, R6, R7, R8 = R
        w = _floats(meas.omega)
        w0, w1, w2 = w
        px, py, pz = _floats(meas.position)
        vx, vy, vz = _floats(meas.velocity)
        d0, d1, d2 = self._cog_rate(t, meas, st.cog)
        c0, c1, c2 = cog_b
        # r_cog = p + R c;  v_cog = v + R (omega x c + dc/dt)
        cog = [px + (R0 * c0 + R1 * c1 + R2 * c2), py + (R3 * c0 + R4 * c1 + R5 * c2),
               pz + (R6 * c0 + R7 * c1 + R8 * c2)]
        k0 = (w1 * c2 - w2 * c1) + d0
        k1 = (w2 * c0 - w0 * c2) + d1
        k2 = (w0 * c1 - w1 * c0) + d2
        v_cog = [vx + (R0 * k0 + R1 * k1 + R2 * k2), vy + (R3 * k0 + R4 * k1 + R5 * k2),
                 vz + (R6 * k0 + R7 * k1 + R8 * k2)]
        if mode == "land":
            self._update_landing_target(t, cog, v_cog)
        tp = self.target_position.tolist()
        e = [tp[0] - cog[0], tp[1] - cog[1], tp[2] - cog[2]]
        R_t = self._R_target_rows if not self.yaw_free else _yaw_to(R, self._R_target_rows)
        e_R = _so3_log(_mtm(R, R_t))
        integrate = dt > 0.0 and not self._saturated_prev and track
        if integrate:  # integrate the error clipped to the zone: little windup on big steps
            ip = _integrate(self.int_pos.tolist(), e, g.i_zone_pos, dt, g.ki_pos, g.i_max_pos)
            ia = _integrate(self.int_att.tolist(), e_R, g.i_zone_att, dt, g.ki_att,
                            g.i_max_att)
            self.int_pos[:] = ip
            self.int_att[:] = ia
        else:
            ip, ia = self.int_pos.tolist(), self.int_att.tolist()
        v_des = (self.target_velocity if track else self._landing_velocity()).tolist()
        oprm = self.observer.params
        if track and oprm.accel_feedforward:
            a_ff = _clip_norm3(self.target_acceleration.tolist(), oprm.accel_max)
        else:
            a_ff = [0.0, 0.0, 0.0]
        kp, kd, ki, lim = g.kp_pos, g.kd_pos, g.ki_pos, g.max_accel
        a = [_clamp(kp[0] * e[0] + kd[0] * (v_des[0] - v_cog[0]), -lim, lim) + ki[0] * ip[0]
             + a_ff[0],
             _clamp(kp[1] * e[1] + kd[1] * (v_des[1] - v_cog[1]), -lim, lim) + ki[1] * ip[1]
             + a_ff[1],
             _clamp(kp[2] * e[2] + kd[2] * (v_des[2] - v_cog[2]), -lim, lim) + ki[2] * ip[2]
             + a_ff[2]]
        kp, kd, ki, lim = g.kp_att, g.kd_att, g.ki_att, g.max_ang_accel
        alpha = [_clamp(kp[0] * e_R[0] - kd[0] * w0, -lim, lim) + ki[0] * ia[0],
                 _clamp(kp[1] * e_R[1] - kd[1] * w1, -lim, lim) + ki[1] * ia[1],
                 _clamp(kp[2] * e_R[2] - kd[2] * w2, -lim, lim) + ki[2] * ia[2]]
        m_obj = self.payload.mass
        mass = self.model.mass + m_obj
        gravity = self.robot.gravity
        if m_obj > 0.0:  # Eq. 23: tau_obj = p_obj x f_obj (f_obj = M_obj g, world -z)
            c = -m_obj * gravity  # R^T (c z) is c times R's last row
            tau_obj = _cross(self.payload.offset.tolist(), [R6 * c, R7 * c, R8 * c])
        else:
            tau_obj = [0.0, 0.0, 0.0]
        obs = self.observer
        airborne = cog[2] > self.params.ground_z + oprm.min_height
        I0, I1, I2, I3, I4, I5, I6, I7, I8 = inertia
        Iw = [I0 * w0 + I1 * w1 + I2 * w2, I3 * w0 + I4 * w1 + I5 * w2,
              I6 * w0 + I7 * w1 + I8 * w2]
        run = (track or mode == "land") and airborne
        obs._update(dt, mass, gravity, R, cog, v_cog, Iw, w, tau_obj, run,
                    self._held_components(R))  # (update's checks: all float lists here)
        F0, F1, F2 = obs.force.tolist()
        T0, T1, T2 = obs.torque.tolist()
        b0 = mass * a[0] - F0
        b1 = mass * a[1] - F1
        b2 = mass * (a[2] + gravity) - F2
        f_body = [R0 * b0 + R3 * b1 + R6 * b2, R1 * b0 + R4 * b1 + R7 * b2,
                  R2 * b0 + R5 * b1 + R8 * b2]
        Iw0, Iw1, Iw2 = Iw
        al0, al1, al2 = alpha
        req = [*f_body,
               (I0 * al0 + I1 * al1 + I2 * al2) + (w1 * Iw2 - w2 * Iw1) - tau_obj[0] - T0,
               (I3 * al0 + I4 * al1 + I5 * al2) + (w2 * Iw0 - w0 * Iw2) - tau_obj[1] - T1,
               (I6 * al0 + I7 * al1 + I8 * al2) + (w0 * Iw1 - w1 * Iw0) - tau_obj[2] - T2]
        wrench = np.array(req)
        cog_a = np.array(cog)
        out = self._allocate(wrench, cog_a, np.array(e), np.array(e_R), integrate, mode, req,
                             model=st, target_acceleration=np.array(a_ff),
                             disturbance=np.array([F0, F1, F2, T0, T1, T2]))
        alloc = out.allocation
        if alloc is not None:
            obs.applied(alloc.achieved, dt)
        det = self.fault_detector
        if det is not None:
            self.detected_rotor = det.update(  # type: ignore[attr-defined]
                t, dt, mass, gravity, R, cog, v_cog, Iw, w, tau_obj,
                alloc.achieved if alloc is not None else None,
                alloc.thrusts if alloc is not None else None, self._allocator_rows(),
                self.rotor_available, run)
        held = obs._held
        self._update_payload_estimate(R, frozen=held[2] or held[3] or held[4])
        out.payload_estimate = self.payload_estimate
        if mode == "land" and self.pose_touchdown and self._touched_down(t, cog, v_cog,
                                                                          f_body, R, mass):
            self.mode = "landed"
            self.landed_reason = (f"touched down (CoG {cog[2] - self.params.ground_z:.3f} m above "
                                  f"ground_z, vertical speed {abs(v_cog[2]):.2f} m/s)")
        if self.mode == "landed":
            out = self._zero(wrench, cog_a, "landed")
        self.last_good = meas
        self.last = out
        return out

    def _allocator_rows(self) -> list[list[float]] | None:
        """The allocator's Q as 6 row lists (cached per matrix)."""
        Q = self.allocator.Q
        if Q is None:
            return None
        c = self._q_rows
        if c is None or c[0] is not Q:
            c = self._q_rows = (Q, Q.tolist())
        return c[1]

    def end_landing(self, reason: str) -> ControlOutput:
        """End the failsafe landing now (``reason``: what the caller detected): motors off."""
        self.mode = "landed"
        self.landed_reason = reason
        out = self._zero(np.zeros(6), np.full(3, np.nan), "landed")
        self.last = out
        return out

    def _floats_of(self, st: ModelState) -> tuple[list[float], list[float]]:
        """The model state's CoG (body, m) and inertia (row by row) as floats (cached)."""
        c = self._state_floats
        if c is None or c[0] is not st:
            c = self._state_floats = (st, st.cog.tolist(), st.inertia.ravel().tolist())
        return c[1], c[2]

    def _cog_rate(self, t: float, meas: Measurement, cog_b: np.ndarray) -> list[float]:
        """dc/dt (body frame, m/s) of the moving form: J_CoG(q) qdot from the measured joint
        velocities when the measurement has them, else estimated between successive
        *distinct* joint samples. Joint states arrive slower than the control rate (and in
        bursts under load): a difference per control cycle would alternate between 0 and a
        multiple of the rate and, through the D term, bang the rotors between their limits
        while the ring transforms. The estimate is held between samples and zeroed once no new
        sample came for ``DCOG_HOLD`` s (the joints stopped)."""
        q = meas.q
        qd = meas.qdot
        if qd is not None:
            qd = np.asarray(qd, dtype=float)
            if qd.shape == q.shape:
                rates = qd.tolist()
                if all(map(math.isfinite, rates)):
                    if not any(rates):  # joints at rest: J qdot = 0
                        return [0.0, 0.0, 0.0]
                    jx, jy = self.model.cog_jacobian(q).dot(qd).tolist()  # (J @ qd)
                    return [jx, jy, 0.0]
        s = self._cog_sample
        if s is None or not np.array_equal(q, s[1]):
            if s is not None and t > s[0]:
                self._dcog = (cog_b - s[2]) / (t - s[0])
            self._cog_sample = (t, np.array(q, dtype=float), cog_b.copy())
        elif t - s[0] > DCOG_HOLD:
            self._dcog = np.zeros(3)
        return self._dcog.tolist()

    def _held_components(self, R: list[float]) -> list[bool] | None:
        """Observer components to hold (6,): world force axes that a not-delivered body force
        component touches, and the body torque axes not delivered, last cycle (None: none).
        ``R``: the attitude row by row."""
        s = self._short
        if not any(s):
            return None
        hold = [False, False, False, s[3], s[4], s[5]]
        if s[0] or s[1] or s[2]:
            for i in range(3):
                hold[i] = sum(abs(R[3 * i + j]) for j in range(3) if s[j]) > 1e-3
        return hold

    def _update_payload_estimate(self, R: np.ndarray | list[float], frozen: bool) -> None:
        """Payload mass and CoG offset from the change of the disturbance since the grasp.
        ``R``: the attitude ((3, 3) or row by row)."""
        base = self._payload_base
        prm = self.observer.params
        if base is None:
            self.payload_estimate = PayloadEstimate(0.0, np.zeros(3), False, frozen)
            return
        if frozen and self.payload_estimate.active:
            self.payload_estimate.frozen = True
            return
        gr = self.robot.gravity
        m = self.payload.mass - (float(self.observer.force[2]) - float(base[0][2])) / gr
        m = min(max(m, 0.0), prm.payload_mass_max)
        if m > 0.05:
            R = _rows(R)
            zb = [R[6], R[7], R[8]]  # R^T z
            c = -self.payload.mass * gr
            tx = _cross(self.payload.offset.tolist(), [zb[0] * c, zb[1] * c, zb[2] * c])
            tq, b1 = self.observer.torque.tolist(), base[1].tolist()
            tau_obj = [tx[i] + tq[i] - b1[i] for i in range(3)]
            p0, p1 = _level_offset(m * gr, zb, tau_obj)
            # [p0, p1, 0] scaled down to norm payload_offset_max, on floats (x . x in numpy's
            # order)
            n = math.sqrt(p0 * p0 + p1 * p1 + 0.0 * 0.0)
            lim = prm.payload_offset_max
            if n > lim:
                k = lim / n
                off = np.array([p0 * k, p1 * k, 0.0 * k])
            else:
                off = np.array([p0, p1, 0.0])
        else:
            off = np.zeros(3)
        self.payload_estimate = PayloadEstimate(float(m), off, True, frozen)

    def observer_status(self) -> Status:
        """Health report of the disturbance observer and the payload estimate."""
        obs, pe = self.observer, self.payload_estimate
        f, t = obs.force, obs.torque
        sat = (np.linalg.norm(f) >= 0.999 * obs.params.force_max > 0.0
               or np.linalg.norm(t) >= 0.999 * obs.params.torque_max > 0.0)
        level = WARN if sat else OK
        msg = "estimate at its bound" if sat else ("held" if obs.frozen else "estimating")
        return Status(level, "disturbance observer", msg, {
            "force_x": float(f[0]), "force_y": float(f[1]), "force_z": float(f[2]),
            "torque_x": float(t[0]), "torque_y": float(t[1]), "torque_z": float(t[2]),
            "frozen": bool(obs.frozen), "updates": obs.updates, "holds": obs.holds,
            "payload_active": bool(pe.active), "payload_mass": float(pe.mass),
            "payload_offset_x": float(pe.offset[0]), "payload_offset_y": float(pe.offset[1])})

    # ------------------------------------------------------------- failsafe
    def begin_landing(self, t: float, meas: Measurement | None = None) -> None:
        """Start (or, after an open-loop phase, resume) the closed-loop failsafe landing from
        ``meas`` (or the last good measurement). Idempotent while landing closed loop."""
        if self.mode in ("land", "landed"):
            return
        m = meas or self.last_good
        if m is None:
            self.mode = "landed"
            self.landed_reason = NO_MEASUREMENT
            return
        self.update_form(m.q)
        R = quat_to_matrix(quat_normalize(m.quat))
        cog = m.position + R @ self.state.cog  # type: ignore[union-attr]
        self.target_position = cog.copy()
        rt = self._R_target_rows
        yaw = math.atan2(rt[3], rt[0])  # land upright, same yaw
        self.set_target(cog, np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]))
        self.mode = "land"
        self._touch_since = None
        self._land = {"t": t, "z": float(cog[2])}

    def _update_landing_target(self, t: float, cog: np.ndarray, v_cog: np.ndarray) -> None:
        t0 = float(self._land["t"])  # type: ignore[arg-type]
        z0 = float(self._land["z"])  # type: ignore[arg-type]
        z = max(z0 - self.params.land_speed * max(t - t0, 0.0), self.params.ground_z - 0.2)
        self.target_position = np.array([self.target_position[0], self.target_position[1], z])

    def _landing_velocity(self) -> np.ndarray:
        """Feed-forward of the closed-loop landing target: descending at land_speed until it
        reaches its floor (m/s, world)."""
        v = np.zeros(3)
        if self.mode == "land" and self.target_position[2] > self.params.ground_z - 0.2:
            v[2] = -self.params.land_speed
        return v

    def _touched_down(self, t: float, cog: list[float], v_cog: list[float],
                      f_body: list[float], R: list[float], mass: float) -> bool:
        """Touchdown on the measured pose: the CoG within ``touchdown_height`` of ground_z,
        below its target, slower than 0.15 m/s vertically and the commanded vertical force below
        ``TOUCHDOWN_THRUST`` of the weight (the ground carries the rest), all for
        ``TOUCHDOWN_HOLD`` s. ``R``: the attitude row by row."""
        fz = R[6] * f_body[0] + R[7] * f_body[1] + R[8] * f_body[2]  # world z of R f
        now = bool(cog[2] <= self.params.ground_z + self.params.touchdown_height
                   and self.target_position[2] < cog[2] and abs(v_cog[2]) < 0.15
                   and fz < TOUCHDOWN_THRUST * mass * self.robot.gravity)
        if not now:
            self._touch_since = None
            return False
        if self._touch_since is None:
            self._touch_since = t
        return t - self._touch_since >= TOUCHDOWN_HOLD

    def compute_open_loop(self, t: float) -> ControlOutput:
        """Open-loop failsafe landing from the last good measurement (no pose feedback)."""
        m = self.last_good
        if m is None or self.mode == "landed":
            if self.mode != "landed":
                self.landed_reason = NO_MEASUREMENT
            self.mode = "landed"
            return self._zero(np.zeros(6), np.full(3, np.nan), "landed")
        if self.mode != "land_open_loop":
            self.update_form(m.q)
            R = quat_to_matrix(quat_normalize(m.quat))
            cog = m.position + R @ self.state.cog  # type: ignore[union-attr]
            v = m.velocity + R @ cross(m.omega, self.state.cog)  # type: ignore[union-attr]
            self._land = {"t": t, "z": float(cog[2]), "vz": float(v[2]), "R": R}
            self.mode = "land_open_loop"
        t0 = float(self._land["t"])  # type: ignore[arg-type]
        z, _, az = self._dead_reckon(max(t - t0, 0.0))
        if z <= self.params.ground_z:
            self.mode = "landed"
            self.landed_reason = ("the open-loop descent reached ground_z by dead reckoning "
                                  "(no pose feedback): motors off, touchdown not detected")
            return self._zero(np.zeros(6), np.full(3, np.nan), "landed")
        R = self._land["R"]
        mass = self.model.mass + self.payload.mass
        f_body = R.T @ (mass * (az + self.robot.gravity) * Z  # type: ignore[union-attr]
                        - self.observer.force)  # the last (held) estimate
        tau = np.zeros(3)
        if self.payload.mass > 0.0:
            tau -= cross(self.payload.offset,
                            R.T @ (-self.payload.mass * self.robot.gravity * Z))  # type: ignore
        wrench = np.concatenate([f_body, tau])
        out = self._allocate(wrench, np.full(3, np.nan), np.zeros(3), np.zeros(3), False,
                             "land_open_loop")
        self.last = out
        return out

    def _dead_reckon(self, s: float) -> tuple[float, float, float]:
        """Height, vertical speed and commanded vertical acceleration s seconds into the
        open-loop descent (speed driven from the last vz to -land_speed at land_accel)."""
        z0 = float(self._land["z"])  # type: ignore[arg-type]
        v0 = float(self._land["vz"])  # type: ignore[arg-type]
        v1 = -self.params.land_speed
        a = self.params.land_accel if v1 > v0 else -self.params.land_accel
        t_ramp = abs(v1 - v0) / self.params.land_accel
        if s < t_ramp:
            return z0 + v0 * s + 0.5 * a * s * s, v0 + a * s, a
        z_ramp = z0 + v0 * t_ramp + 0.5 * a * t_ramp * t_ramp
        return z_ramp + v1 * (s - t_ramp), v1, 0.0

    # --------------------------------------------------------------- helpers
    def _dt(self, t: float) -> float:
        dt = 0.0 if self._t_prev is None else t - self._t_prev
        self._t_prev = t
        return min(max(dt, 0.0), 0.1)

    def _clamp_integrators(self) -> None:
        g = self.params
        self.int_pos[:] = _integrate(self.int_pos.tolist(), None, 0.0, 0.0, g.ki_pos,
                                     g.i_max_pos)
        self.int_att[:] = _integrate(self.int_att.tolist(), None, 0.0, 0.0, g.ki_att,
                                     g.i_max_att)

    def _allocate(self, wrench: np.ndarray, cog: np.ndarray, e: np.ndarray, e_R: np.ndarray,
                  integrating: bool, mode: str, requested: list[float] | None = None,
                  **fields: object) -> ControlOutput:
        """Allocate ``wrench`` (``requested``: its values as floats, if the caller has them);
        remembers which components were not delivered and whether it was feasible (the
        tolerance of :attr:`AllocationResult.feasible`). ``fields``: the output's other fields
        (ControlOutput's defaults otherwise)."""
        if not self.allocator.ready:
            return self._zero(wrench, cog, mode, **fields)
        res = self.allocator.allocate(wrench)
        if self._dropped:  # bounds 0 ... 0 (a thrust_min > 0 would otherwise remain)
            res.thrusts[self._dropped] = 0.0
        req = res.requested.tolist() if requested is None else requested
        tol = 1e-6 * max(1.0, _absmax(req))
        short = []
        feasible = True
        for x in res.unallocated.tolist():
            ax = abs(x)
            short.append(ax > tol)
            if not ax <= tol:  # NaN: not allocated
                feasible = False
        self._saturated_prev = not feasible
        self._short = short
        res._feasible = feasible  # AllocationResult.feasible's test, done here
        return ControlOutput(thrusts=res.thrusts, wrench=wrench, allocation=res, cog=cog,
                             position_error=e, attitude_error=e_R, integrating=integrating,
                             mode=mode, **fields)  # type: ignore[arg-type]

    def _zero(self, wrench: np.ndarray, cog: np.ndarray, mode: str, **fields: object
              ) -> ControlOutput:
        return ControlOutput(thrusts=np.zeros(self.model.n), wrench=wrench, allocation=None,
                             cog=cog, position_error=np.zeros(3), attitude_error=np.zeros(3),
                             integrating=False, mode=mode, **fields)  # type: ignore[arg-type]
