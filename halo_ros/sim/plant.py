"""HALO plant model: the ring as one rigid body per instant (paper Sec. II-B-1). Pure numpy.

State (integrated with fixed-step RK4, default 500 Hz):
- ``r``, ``v``: position and velocity (m, m/s, ``world`` ENU) of the CoG of the moving body
  (the ring, plus the grasped object's lumped masses when one is attached);
- ``quat``: attitude [x, y, z, w] of the base-link frame (link 1, FLU) in ``world``;
- ``h``: angular momentum about that CoG in base-link axes (kg m^2/s); omega = I^-1 h;
- ``u``: rotor thrusts (N), first-order lag toward the commanded thrust (time constant
  ``rotor_time_constant``; 0 = instantaneous), commands clamped to [thrust_min, thrust_max].
Servos (joint angles q) move toward their targets, clamped to the joint range, the joint with the
farthest to go at ``servo_speed`` and the others proportionally (:func:`ring_step`: the ring is
one closed mechanism, so a saturated servo slows the whole motion instead of letting the other
joints run ahead and open it); they are advanced once per step before the RK4 stage (operator
splitting).

Forces: rotor wrench ``Q @ u_eff`` about the ring CoG in body axes (Q from the model: tilt,
p x x and the drag torque kappa * spin * x); gravity; ground contact; the object's weight.
``u_eff = clip(u * (1 + rel * n1) + abs * n2)`` with n1, n2 ~ N(0, 1) drawn once per step from a
seeded generator (deterministic for a given seed and call sequence).

Form changes (decision): joint motion is an internal motion, so the CoG world position and
velocity and the angular momentum h are continuous and the base-link attitude is kept (the
momentum of the relative link motion is neglected, as the paper's quasi-static assumption does);
the base-link position follows as ``base = r - R @ cog_body(q)``.

Grasped object (decision): ``attach(mass, offset)`` lumps the object's mass at the chosen gripper
points (vertical taut cables, no swing), split so that the masses sum to ``mass`` and their
moment balances the object's CoG: minimum-norm split, non-negative (NNLS fallback, flagged
``balanced=False`` when the CoG lies outside the contact points' hull). Their weight then acts
at the contact points along world -z, and their mass moves rigidly with the ring, so in static
hover the rotors must add exactly f_obj = M_obj g and tau_obj = p_obj x f_obj (Eq. 22-23).
Attaching/releasing keeps the base-link pose and the ring's velocity field continuous.

Plant perturbations (:class:`~halo_ros.sim.perturbation.PlantPerturbation`, field
``PlantConfig.perturbation``, default = the model): the plant builds its own robot description
from the nominal one (the controller keeps the nominal): link masses x ``mass_scale``, the
ring's inertia about its CoG x ``inertia_scale``, rotor tilt + ``tilt_error`` (every rotor, sign
pattern kept), point masses ``extra_masses`` rigidly on the links (they move the body CoG and
add inertia, like the payload); per rotor ``actual = gain x clip(command)`` and its own first
order lag; a world force at the body CoG ``wind(t) = wind_force + gust(t) e`` (e = the unit
wind direction, x without steady wind): a sine ``wind_gust_amplitude sin(2 pi f t)`` plus,
optionally, a seeded first-order Gauss-Markov (Dryden-like, band-limited) random gust of rms
``wind_gust_noise`` and corner frequency ``wind_gust_frequency`` (1 Hz if 0), drawn once per step.
:meth:`Plant.set_external_forces` applies further forces at body points (e.g. the downwash of
the rotors on a carried object).

Ground (decision): plane z = ``ground_z``; each joint (ring vertex) is a contact point with a
spring-damper normal force (only pushing) and viscous friction capped at mu * normal force. The
object has no geometry (it only adds weight and mass at the grippers).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from halo_ros.core.allocation import nnls
from halo_ros.core.config import RobotParams
from halo_ros.core.model import RobotModel
from halo_ros.core.rotation import (
    IDENTITY_QUAT,
    cross,
    quat_normalize,
    quat_to_matrix,
)
from halo_ros.sim.perturbation import PlantPerturbation

Z = np.array([0.0, 0.0, 1.0])
#: Steps of thrust noise (and random gust) drawn at once: the same normals, in the same order,
#: as one draw per step.
NOISE_BLOCK = 256
_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)
_EYE3 = np.eye(3)
_EYE3.setflags(write=False)


def ring_step(delta: np.ndarray, limit: float) -> np.ndarray:
    """``delta`` (rad) scaled down uniformly so that no joint moves more than ``limit`` (rad):
    the direction of the joint motion is kept (all joints arrive together)."""
    d = np.asarray(delta, dtype=float)
    m = float(np.abs(d).max()) if d.size else 0.0
    return d if m <= limit else d * (limit / m)


@dataclass(frozen=True)
class PlantConfig:
    """Simulation parameters (SI). Validated on construction (ValueError names the field)."""

    rate_hz: float = 500.0  # integration rate, >= 500 Hz
    rotor_time_constant: float = 0.03  # s, first-order lag of each rotor (0 = instantaneous)
    thrust_noise_rel: float = 0.0  # relative (multiplicative) thrust noise std, -
    thrust_noise_abs: float = 0.0  # additive thrust noise std, N
    seed: int = 0
    ground: bool = True
    ground_z: float = 0.0  # m, world height of the ground plane
    contact_stiffness: float = 2.0e4  # N/m per contact point
    contact_damping: float = 300.0  # N s/m per contact point
    friction: float = 0.8  # Coulomb coefficient mu (cap of the tangential force)
    friction_damping: float = 300.0  # N s/m per contact point (viscous tangential force)
    #: how the plant differs from the model (default: not at all)
    perturbation: PlantPerturbation = field(default_factory=PlantPerturbation)

    def __post_init__(self) -> None:
        if isinstance(self.perturbation, dict):
            object.__setattr__(self, "perturbation", PlantPerturbation.from_dict(
                self.perturbation))
        if not isinstance(self.perturbation, PlantPerturbation):
            raise TypeError(f"plant.perturbation: must be a PlantPerturbation, got "
                             f"{self.perturbation!r}")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "perturbation":
                continue
            if f.name in ("ground",):
                if not isinstance(v, bool):
                    raise ValueError(f"plant.{f.name}: must be a bool, got {v!r}")
                continue
            if f.name == "seed":
                if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                    raise ValueError(f"plant.seed: must be an integer >= 0, got {v!r}")
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"plant.{f.name}: must be a finite number, got {v!r}")
            if f.name != "ground_z" and v < 0.0:
                raise ValueError(f"plant.{f.name}: must be >= 0, got {v!r}")
        if self.rate_hz < 500.0:
            raise ValueError(f"plant.rate_hz: must be >= 500 Hz, got {self.rate_hz}")
        if 0.0 < self.rotor_time_constant < 2.0 / self.rate_hz:
            raise ValueError("plant.rotor_time_constant: must be 0 or >= 2 integration steps")
        if any(0.0 < t < 2.0 / self.rate_hz for t in self.perturbation.rotor_time_constant):
            raise ValueError("simulator.plant_rotor_time_constant: each must be 0 or >= 2 "
                             "integration steps")

    @property
    def dt(self) -> float:
        """Integration step, s."""
        return 1.0 / self.rate_hz

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PlantConfig:
        """Build from a mapping (e.g. a YAML section); unknown keys raise ValueError."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"plant.{unknown[0]}: unknown key (known: {', '.join(sorted(known))})")
        return cls(**data)


@dataclass(frozen=True)
class Payload:
    """An attached object: total mass (kg), CoG in the ring-CoG frame at attach time (m, body
    axes), the gripper indices holding it and the mass lumped at each (kg)."""

    mass: float
    offset: np.ndarray  # (3,) z ignored (the object hangs parallel to the ring)
    grippers: np.ndarray  # (k,) 0-based indices into the robot's gripper list
    masses: np.ndarray  # (k,) kg, sum = mass
    balanced: bool  # True when the split reproduces the object's CoG moment exactly


def split_payload(points: np.ndarray, mass: float, cog: np.ndarray) -> tuple[np.ndarray, bool]:
    """Masses (k,) >= 0 at planar ``points`` (k, 2) summing to ``mass`` with CoG ``cog`` (2,).

    Minimum-norm solution of [1; x; y] m = mass [1; cx; cy]; NNLS when that has a negative entry.
    """
    A = np.vstack([np.ones(len(points)), points[:, 0], points[:, 1]])
    b = mass * np.array([1.0, cog[0], cog[1]])
    m = np.linalg.lstsq(A, b, rcond=None)[0]
    if np.all(m >= -1e-12):
        m = np.maximum(m, 0.0)
    else:
        m = nnls(A, b)[0]
    balanced = bool(np.linalg.norm(A @ m - b) <= 1e-9 * max(1.0, mass))
    return m, balanced


@dataclass(frozen=True)
class BodyProps:
    """Mass properties of the moving body for one form and payload (body axes)."""

    mass: float  # kg, ring + payload
    cog: np.ndarray  # (3,) combined CoG, base-link frame
    ring_cog: np.ndarray  # (3,) ring CoG, base-link frame
    inertia: np.ndarray  # (3, 3) about the combined CoG
    inertia_inv: np.ndarray
    Q: np.ndarray  # (6, n) rotor wrench about the ring CoG per unit thrust
    contacts: np.ndarray  # (n, 3) ground contact points (joints) relative to the combined CoG


class Plant:
    """Rigid-body simulation of HALO. ``Plant(params, config).step()`` / ``advance(t)``."""

    def __init__(self, params: RobotParams | None = None, config: PlantConfig | None = None,
                 q: np.ndarray | None = None, base_position: np.ndarray | None = None,
                 base_quat: np.ndarray | None = None) -> None:
        nominal = params or RobotParams()
        self.config = config or PlantConfig()
        pert = self.config.perturbation
        self.params = nominal  # thrust range, joint range, gravity, servo speed
        self.model = RobotModel(nominal.replace(link_mass=nominal.link_mass * pert.mass_scale,
                                                rotor_tilt=nominal.rotor_tilt + pert.tilt_error))
        self.n = self.model.n
        self.perturbation = pert
        self._gains = self._per_rotor(pert.rotor_gains, 1.0, "plant_rotor_gains")
        self._base_gains = self._gains.copy()  # the perturbation's (before injected faults)
        self._tau = self._per_rotor(pert.rotor_time_constant, self.config.rotor_time_constant,
                                    "plant_rotor_time_constant")
        self._lagged = self._tau > 0.0
        self._all_lagged = bool(self._lagged.all())
        self._consts: tuple | None = None
        self._contact_cache: tuple | None = None
        self._tau_safe = np.where(self._lagged, self._tau, 1.0)
        self._unit_gains = bool(np.all(self._gains == 1.0))
        #: Integration step, s.
        self.dt = self.config.dt
        #: Steps taken since the start and the simulated time, s (= steps * dt); read only.
        self.steps = 0
        self.time = 0.0
        self._stage_gain, self._step_gain = self._rotor_rk4(self.dt)
        self._e_buf = np.empty(self.n)  # RK4 buffers: c - u, the stages' rotor states
        self._stage_buf = np.empty((4, self.n))
        cfg = self.config
        self._noise_kind = cfg.thrust_noise_rel > 0.0 or cfg.thrust_noise_abs > 0.0
        self._gust_noise = pert.wind_gust_noise > 0.0
        self._gust_a = math.exp(-2.0 * math.pi * (pert.wind_gust_frequency or 1.0) * self.dt)
        self._gust_b = pert.wind_gust_noise * math.sqrt(1.0 - self._gust_a * self._gust_a)
        #: A counter that changes whenever the joint angles or their targets are set (a cheap
        #: "did the joints change" test for a caller that keeps the last value); read only.
        self.joint_version = 0
        #: A counter that changes whenever the state is redefined rather than integrated
        #: (:meth:`reset`, a payload attached or released: the CoG and its velocity are then
        #: another point's), so a difference of states across it is no derivative; read only.
        self.epoch = 0
        for link, _off, _kg in pert.extra_masses:
            if not 1 <= int(link) <= self.n:
                raise ValueError(f"simulator.plant_extra_masses: link {link} not in 1..{self.n}")
        w = np.asarray(pert.wind_force, dtype=float)
        nw = float(np.linalg.norm(w))
        self._wind = w
        self._gust_dir = w / nw if nw > 0.0 else np.array([1.0, 0.0, 0.0])
        self._steady_wind = bool(nw > 0.0)
        self._windy = self._steady_wind or pert.wind_gust_amplitude > 0.0  # wind() may be != 0
        self._ground, self._ground_z = self.config.ground, self.config.ground_z
        self.reset(q=q, base_position=base_position, base_quat=base_quat)

    def _per_rotor(self, values: tuple[float, ...], default: float, name: str) -> np.ndarray:
        if len(values) == 0:
            return np.full(self.n, float(default))
        if len(values) == 1:
            return np.full(self.n, float(values[0]))
        if len(values) != self.n:
            raise ValueError(f"simulator.{name}: needs 1 or {self.n} values, got {len(values)}")
        return np.asarray(values, dtype=float)

    # ------------------------------------------------------------------ setup
    def reset(self, q: np.ndarray | None = None, base_position: np.ndarray | None = None,
              base_quat: np.ndarray | None = None, base_velocity: np.ndarray | None = None,
              omega: np.ndarray | None = None, thrusts: np.ndarray | None = None) -> None:
        """Restart at a base-link pose (world), base-link velocity (world), body rate, thrusts."""
        p = self.params
        qv = self.model.regular_polygon() if q is None else np.asarray(q, dtype=float)
        self._q = np.clip(self._finite(qv, self.n, "q"), p.joint_min, p.joint_max)
        self._q_target = self._q.copy()
        self._servos_idle = True  # joint angles == targets
        self.joint_version += 1
        self.epoch += 1
        u = np.zeros(self.n) if thrusts is None else self._finite(thrusts, self.n, "thrusts")
        self._u_cmd = np.clip(u, p.thrust_min, p.thrust_max)
        self._rng = np.random.default_rng(self.config.seed)
        self._noise_mul = np.ones(self.n)
        self._noise_add = np.zeros(self.n)
        # thrust noise factors and gust normals of the next steps, drawn NOISE_BLOCK at a time
        # (the same stream as one draw per step)
        self._mul_block = self._add_block = self._noise_mul[None]
        self._noise_i = 1
        self._gust_normals: list[float] = []
        self._payload: Payload | None = None
        self._ext_points = np.zeros((0, 3))
        self._ext_forces = np.zeros((0, 3))
        self._has_ext = False
        self._consts = None
        self._gust_rng = np.random.default_rng(self.config.seed + 7919)
        self._gust_state = 0.0
        self._cog_rate = np.zeros(3)  # body-frame CoG velocity of the last servo step, m/s
        self.steps = 0
        self.time = 0.0
        self._t_request = 0.0
        self._body = self._props()
        pos = np.zeros(3) if base_position is None else self._finite(base_position, 3, "position")
        quat = IDENTITY_QUAT if base_quat is None else quat_normalize(base_quat)
        vel = np.zeros(3) if base_velocity is None else self._finite(base_velocity, 3, "velocity")
        w = np.zeros(3) if omega is None else self._finite(omega, 3, "omega")
        R = quat_to_matrix(quat)
        c = self._body.cog
        self._y = np.concatenate([pos + R @ c, vel + R @ cross(w, c), quat,
                                  self._body.inertia @ w, self._u_cmd])

    @staticmethod
    def _finite(x: np.ndarray, n: int, name: str) -> np.ndarray:
        a = np.asarray(x, dtype=float).reshape(-1)
        if a.shape != (n,):
            raise ValueError(f"{name}: expected {n} values, got shape {np.shape(x)}")
        if not np.isfinite(a).all():
            raise ValueError(f"{name}: values must be finite, got {a}")
        return a

    def _props(self) -> BodyProps:
        """Mass properties of ring (+ lumped payload) for the current form."""
        model, q = self.model, self._q
        kin = model.kinematics(q)  # once; no Q#, w: the plant does not need them
        Q = model.allocation_matrix(q, kin)
        ring_cog = model.cog(q, kin)
        M_ring = model.mass
        inertia = model.inertia(q, kin) * self.perturbation.inertia_scale
        masses, points = [], []
        for link, off, kg in self.perturbation.extra_masses:
            if kg > 0.0:
                masses.append(float(kg))
                points.append(np.append(model.point(q, int(link) - 1, float(off), kin), 0.0))
        if self._payload is not None:
            pts = np.zeros((len(self._payload.grippers), 3))
            pts[:, :2] = model.gripper_points(q, kin)[self._payload.grippers]
            masses.extend(float(m) for m in self._payload.masses)
            points.extend(pts)
        cog = ring_cog.copy()
        mass = M_ring
        if masses:
            m = np.asarray(masses)
            pts = np.asarray(points)
            mass = M_ring + m.sum()
            cog = (M_ring * ring_cog + m @ pts) / mass
            inertia = inertia + _point_inertia(M_ring, ring_cog - cog)  # parallel axis
            for mk, pk in zip(m, pts, strict=True):
                inertia = inertia + _point_inertia(mk, pk - cog)
        contacts = np.zeros((self.n, 3))
        contacts[:, :2] = kin.joints[1:]
        return BodyProps(mass=mass, cog=cog, ring_cog=ring_cog, inertia=inertia,
                         inertia_inv=np.linalg.inv(inertia), Q=Q, contacts=contacts - cog)

    # ---------------------------------------------------------------- inputs
    def set_thrust_commands(self, u: np.ndarray) -> None:
        """Commanded rotor thrusts (n,) in N, link order; clamped to the thrust range."""
        p = self.params
        if type(u) is list and len(u) == self.n and math.isfinite(sum(u)):
            a = np.array(u, dtype=float)  # finite (else the sum is not): _finite's checks hold
        else:
            a = self._finite(u, self.n, "thrusts")
        self._u_cmd = np.minimum(np.maximum(a, p.thrust_min), p.thrust_max)  # clip, cheaper

    def set_fault_gains(self, gains: np.ndarray) -> None:
        """Injected rotor faults: each rotor's thrust x ``gains`` (n,) on top of the
        perturbation's rotor gains (1 = healthy)."""
        g = self._base_gains * self._finite(gains, self.n, "fault gains")
        self._gains = g
        self._unit_gains = bool(np.all(g == 1.0))

    def rotor_gains(self) -> np.ndarray:
        """Actual thrust / commanded thrust per rotor (n,): perturbation x injected faults."""
        return self._gains.copy()

    def set_joint_targets(self, q: np.ndarray) -> None:
        """Servo targets (n,) in rad; clamped to the joint range."""
        p = self.params
        self._q_target = np.minimum(np.maximum(self._finite(q, self.n, "joint targets"),
                                               p.joint_min), p.joint_max)  # clip, cheaper
        self._servos_idle = self._q_target.tolist() == self._q.tolist()
        self.joint_version += 1

    def attach(self, mass: float, offset: np.ndarray, grippers: np.ndarray | None = None
               ) -> Payload:
        """Grasp an object of ``mass`` kg with CoG at ``offset`` (2 or 3,) m from the ring CoG
        (body axes), hanging from ``grippers`` (0-based indices; default all)."""
        if not (math.isfinite(mass) and mass > 0.0):
            raise ValueError(f"payload mass must be > 0, got {mass}")
        off = np.zeros(3)
        o = np.asarray(offset, dtype=float).reshape(-1)
        if o.shape not in ((2,), (3,)) or not np.isfinite(o).all():
            raise ValueError(f"payload offset must be 2 or 3 finite values, got {offset}")
        off[: len(o)] = o
        idx = (np.arange(len(self.model.gripper_links)) if grippers is None
               else np.asarray(grippers, dtype=int))
        pts = self.model.gripper_points(self._q)[idx]
        masses, balanced = split_payload(pts, mass, self._body.ring_cog[:2] + off[:2])
        self._rebody(Payload(mass=float(mass), offset=off, grippers=idx, masses=masses,
                             balanced=balanced))
        return self._payload  # type: ignore[return-value]

    def set_external_forces(self, points: np.ndarray, forces: np.ndarray) -> None:
        """Forces (k, 3) N in ``world`` applied at body points (k, 3) m (base-link frame) from
        now on, until replaced (an empty array clears them)."""
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        f = np.asarray(forces, dtype=float).reshape(-1, 3)
        if pts.shape != f.shape or not (np.isfinite(pts).all() and np.isfinite(f).all()):
            raise ValueError("external forces: need finite (k, 3) points and forces")
        self._ext_points, self._ext_forces = pts, f
        self._has_ext = len(f) > 0
        self._consts = None  # they hold _has_ext

    def wind(self, t: float | None = None) -> np.ndarray:
        """Wind force (3,) N in ``world`` at time ``t`` (s; default now), steady + gusts."""
        t = self.time if t is None else t
        pert = self.perturbation
        gust = self._gust_state
        if pert.wind_gust_amplitude > 0.0:
            gust += pert.wind_gust_amplitude * math.sin(
                2.0 * math.pi * pert.wind_gust_frequency * t)
        return self._wind + gust * self._gust_dir

    def release(self) -> None:
        """Drop the grasped object (no-op without one)."""
        if self._payload is not None:
            self._rebody(None)

    @property
    def payload(self) -> Payload | None:
        """The attached object, if any."""
        return self._payload

    def _rebody(self, payload: Payload | None) -> None:
        """Change the payload keeping the base-link pose and the velocity field continuous."""
        pos, quat = self.base_pose()
        vel, w = self.base_twist()
        vel = vel + self.rotation() @ self._cog_rate  # rigid-body part only (see base_twist)
        self._payload = payload
        self.epoch += 1
        self._body = self._props()
        R = quat_to_matrix(quat)
        c = self._body.cog
        self._y[0:3] = pos + R @ c
        self._y[3:6] = vel + R @ cross(w, c)
        self._y[10:13] = self._body.inertia @ w

    # ------------------------------------------------------------ integration
    def step(self) -> None:
        """Advance one fixed step: servos, noise draw, then RK4 of the rigid body and rotors."""
        dt = self.dt
        if self._servos_idle:
            if self._cog_rate is not _ZERO3:
                self._cog_rate = _ZERO3
        else:
            self._move_servos(dt)
        if self._noise_kind:
            i = self._noise_i
            if i >= len(self._mul_block):
                self._draw_noise()
                i = 0
            self._noise_mul = self._mul_block[i]
            self._noise_add = self._add_block[i]
            self._noise_i = i + 1
        if self._gust_noise:  # Gauss-Markov: exact discretisation, stationary rms
            if not self._gust_normals:
                self._gust_normals = self._gust_rng.standard_normal(NOISE_BLOCK).tolist()[::-1]
            self._gust_state = (self._gust_a * self._gust_state
                                + self._gust_b * self._gust_normals.pop())
        y = self._y
        if not self._all_lagged:
            y[13:][~self._lagged] = self._u_cmd[~self._lagged]
        self._rk4(y, self.time, dt)
        self.steps += 1
        self.time = self.steps * dt

    def _draw_noise(self) -> None:
        """The thrust noise factors of the next :data:`NOISE_BLOCK` steps (rows): one draw of
        the per-step normals, so the stream is the same as drawing them step by step."""
        cfg, n, rng = self.config, self.n, self._rng
        rel, ab = cfg.thrust_noise_rel, cfg.thrust_noise_abs
        if rel > 0.0 and ab > 0.0:  # one draw of 2n per step, same stream
            z = rng.standard_normal((NOISE_BLOCK, 2 * n))
            self._mul_block = 1.0 + rel * z[:, :n]
            self._add_block = ab * z[:, n:]
        elif rel > 0.0:
            self._mul_block = 1.0 + rel * rng.standard_normal((NOISE_BLOCK, n))
            self._add_block = np.zeros((NOISE_BLOCK, n))
        else:
            self._mul_block = np.ones((NOISE_BLOCK, n))
            self._add_block = ab * rng.standard_normal((NOISE_BLOCK, n))

    def advance(self, duration: float) -> int:
        """Advance by ``duration`` s in fixed steps (the remainder is carried to the next call).

        Returns the number of steps taken.
        """
        if abs(self._t_request - self.time) > 0.5 * self.config.dt:
            self._t_request = self.time  # step() was called directly since the last advance
        self._t_request += duration
        return self.advance_to(self._t_request)

    def advance_to(self, t: float) -> int:
        """Step until the simulated time is the step grid point nearest ``t``; returns steps."""
        self._t_request = max(self._t_request, t)
        steps = math.floor(t / self.config.dt + 0.5) - self.steps
        for _ in range(max(steps, 0)):
            self.step()
        return max(steps, 0)

    def _rotor_rk4(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The rotor lag du/dt = (c - u) / tau is linear and independent of the body, so its RK4
        stages over ``dt`` are u + a_s (c - u) and the step u + b (c - u): (a (4, n), b (n,)),
        0 for a rotor without lag."""
        r = np.where(self._lagged, dt / self._tau_safe, 0.0)  # dt / tau
        a2 = 0.5 * r
        a3 = a2 * (1.0 - a2)
        a4 = r * (1.0 - a3)
        b = r / 6.0 * (1.0 + 2.0 * (1.0 - a2) + 2.0 * (1.0 - a3) + (1.0 - a4))
        return np.vstack([np.zeros(self.n), a2, a3, a4]), b

    def _rk4(self, y: np.ndarray, t: float, dt: float) -> None:
        """One classical RK4 step of ``y`` = [r, v, quat, h, u] (in place) from ``t`` over
        ``dt`` (s), the quaternion renormalised after it (w >= 0).

        The rotor states of the four stages come first, in closed form (:meth:`_rotor_rk4`),
        and their wrenches in one product (in preallocated buffers); the body's 13 states are
        then integrated on Python floats, unrolled (cheaper than numpy for vectors this small;
        the position's stages are not needed: its rates are the stages' velocities)."""
        u = y[13:]
        e = np.subtract(self._u_cmd, u, out=self._e_buf)
        s = np.multiply(self._stage_gain, e, out=self._stage_buf)
        s += u  # the stages' rotor states u + a_s e
        W = self._rotor_wrenches(s, out=True).tolist()
        h = 0.5 * dt
        c = self._body_consts()
        windy = self._windy or self._gust_state != 0.0
        rates = self._rates
        rx, ry, rz, vx, vy, vz, qx, qy, qz, qw, hx, hy, hz = y[:13].tolist()
        a1x, a1y, a1z, p1x, p1y, p1z, p1w, d1x, d1y, d1z = rates(
            rz, vx, vy, vz, qx, qy, qz, qw, hx, hy, hz, W[0], t, c, windy)
        v2x, v2y, v2z = vx + h * a1x, vy + h * a1y, vz + h * a1z
        a2x, a2y, a2z, p2x, p2y, p2z, p2w, d2x, d2y, d2z = rates(
            rz + h * vz, v2x, v2y, v2z, qx + h * p1x, qy + h * p1y, qz + h * p1z,
            qw + h * p1w, hx + h * d1x, hy + h * d1y, hz + h * d1z, W[1], t + h, c, windy)
        v3x, v3y, v3z = vx + h * a2x, vy + h * a2y, vz + h * a2z
        a3x, a3y, a3z, p3x, p3y, p3z, p3w, d3x, d3y, d3z = rates(
            rz + h * v2z, v3x, v3y, v3z, qx + h * p2x, qy + h * p2y, qz + h * p2z,
            qw + h * p2w, hx + h * d2x, hy + h * d2y, hz + h * d2z, W[2], t + h, c, windy)
        v4x, v4y, v4z = vx + dt * a3x, vy + dt * a3y, vz + dt * a3z
        a4x, a4y, a4z, p4x, p4y, p4z, p4w, d4x, d4y, d4z = rates(
            rz + dt * v3z, v4x, v4y, v4z, qx + dt * p3x, qy + dt * p3y, qz + dt * p3z,
            qw + dt * p3w, hx + dt * d3x, hy + dt * d3y, hz + dt * d3z, W[3], t + dt, c, windy)
        d6 = dt / 6.0
        qx = qx + d6 * (p1x + 2.0 * p2x + 2.0 * p3x + p4x)
        qy = qy + d6 * (p1y + 2.0 * p2y + 2.0 * p3y + p4y)
        qz = qz + d6 * (p1z + 2.0 * p2z + 2.0 * p3z + p4z)
        qw = qw + d6 * (p1w + 2.0 * p2w + 2.0 * p3w + p4w)
        nq = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        if not math.isfinite(nq) or nq < 1e-12:
            quat_normalize(np.array([qx, qy, qz, qw]))  # raises with the reason
        sq = (-1.0 if qw < 0.0 else 1.0) / nq
        y[:13] = (rx + d6 * (vx + 2.0 * v2x + 2.0 * v3x + v4x),
                  ry + d6 * (vy + 2.0 * v2y + 2.0 * v3y + v4y),
                  rz + d6 * (vz + 2.0 * v2z + 2.0 * v3z + v4z),
                  vx + d6 * (a1x + 2.0 * a2x + 2.0 * a3x + a4x),
                  vy + d6 * (a1y + 2.0 * a2y + 2.0 * a3y + a4y),
                  vz + d6 * (a1z + 2.0 * a2z + 2.0 * a3z + a4z),
                  qx * sq, qy * sq, qz * sq, qw * sq,
                  hx + d6 * (d1x + 2.0 * d2x + 2.0 * d3x + d4x),
                  hy + d6 * (d1y + 2.0 * d2y + 2.0 * d3y + d4y),
                  hz + d6 * (d1z + 2.0 * d2z + 2.0 * d3z + d4z))
        e *= self._step_gain
        u += e  # u + b e

    def _move_servos(self, dt: float) -> None:
        if self._servos_idle:
            if self._cog_rate is not _ZERO3:
                self._cog_rate = _ZERO3
            return
        err = self._q_target - self._q
        self._q = self._q + ring_step(err, self.params.servo_speed * dt)
        self._servos_idle = self._q_target.tolist() == self._q.tolist()
        self.joint_version += 1
        cog_before = self._body.cog
        self._body = self._props()  # r, v, h and the attitude stay continuous (module doc)
        self._cog_rate = (self._body.cog - cog_before) / dt

    def _rotor_wrenches(self, u: np.ndarray, out: bool = False) -> np.ndarray:
        """Rotor wrenches [f, tau] (k, 6) about the ring CoG (body axes) of rotor states ``u``
        (k, n) (N): ``Q @ (gain * clip(u * (1 + rel n1) + abs n2))`` for each row (``out``:
        computed in ``u``'s own memory)."""
        p = self.params
        if self._noise_kind:  # (else the factors are 1 and 0)
            if out:
                u *= self._noise_mul
                u += self._noise_add
            else:
                u = u * self._noise_mul + self._noise_add
        if out:
            eff = np.maximum(u, p.thrust_min, out=u)
            np.minimum(eff, p.thrust_max, out=eff)
            if not self._unit_gains:
                eff *= self._gains
        else:
            eff = np.minimum(np.maximum(u, p.thrust_min), p.thrust_max)
            if not self._unit_gains:
                eff = eff * self._gains
        return eff.dot(self._body.Q.T)  # = eff @ Q.T (ndarray.dot: less dispatch)

    def _body_consts(self) -> tuple:
        """Per-body constants of :meth:`_rates` as Python floats (recomputed when the body or
        the external forces change): the body, inverse inertia (row-major), ring CoG - CoG,
        mass, contact radius, the largest horizontal and vertical extent of the contact points
        from the CoG (m), the weight, the ground's switch and height, external forces set."""
        b = self._body
        c = self._consts
        if c is None or c[0] is not b:
            d = b.contacts
            radius = float(np.sqrt((d**2).sum(axis=1)).max()) if len(d) else 0.0
            dxy = float(np.hypot(d[:, 0], d[:, 1]).max()) if len(d) else 0.0
            dz = float(np.abs(d[:, 2]).max()) if len(d) else 0.0
            c = self._consts = (b, *b.inertia_inv.ravel().tolist(),
                                *(b.ring_cog - b.cog).tolist(), float(b.mass), radius,
                                dxy, dz, float(b.mass) * self.params.gravity, self._ground,
                                self._ground_z, self._has_ext)
        return c

    def _deriv(self, y: np.ndarray, t: float | None = None) -> np.ndarray:
        """d[r, v, quat, h, u]/dt at the state ``y`` and time ``t`` (s; default now)."""
        u = y[13:]
        dy = np.empty_like(y)
        _, _, rz, vx, vy, vz, qx, qy, qz, qw, hx, hy, hz = y[:13].tolist()
        dy[:3] = y[3:6]
        dy[3:13] = self._rates(rz, vx, vy, vz, qx, qy, qz, qw, hx, hy, hz,
                               self._rotor_wrenches(u[None])[0].tolist(), t,
                               self._body_consts(), self._windy or self._gust_state != 0.0)
        dy[13:] = np.where(self._lagged, (self._u_cmd - u) / self._tau_safe, 0.0)
        return dy

    def _rates(self, rz: float, vx: float, vy: float, vz: float, qx: float, qy: float,
               qz: float, qw: float, hx: float, hy: float, hz: float, wrench: list[float],
               t: float | None, consts: tuple, windy: bool) -> tuple[float, ...]:
        """d[v, quat, h]/dt (10 floats; dr/dt = v) of the body state (CoG height ``rz`` m,
        velocity, attitude, momentum) under the rotor wrench ``wrench`` (about the ring CoG,
        body axes) at time ``t`` (``windy``: the wind may be non-zero). The 3-vector algebra is
        done on Python floats (cheaper than numpy for 3-vectors); the contacts stay numpy."""
        (b, i00, i01, i02, i10, i11, i12, i20, i21, i22, dx, dy_, dz, mass, radius, dxy,
         dz_max, weight, ground, ground_z, has_ext) = consts
        nq = 1.0 / math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        qx, qy, qz, qw = qx * nq, qy * nq, qz * nq, qw * nq
        # R(quat), as quat_to_matrix
        r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
        r01 = 2.0 * (qx * qy - qz * qw)
        r02 = 2.0 * (qx * qz + qy * qw)
        r10 = 2.0 * (qx * qy + qz * qw)
        r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
        r12 = 2.0 * (qy * qz - qx * qw)
        r20 = 2.0 * (qx * qz - qy * qw)
        r21 = 2.0 * (qy * qz + qx * qw)
        r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
        wx = i00 * hx + i01 * hy + i02 * hz
        wy = i10 * hx + i11 * hy + i12 * hz
        wz = i20 * hx + i21 * hy + i22 * hz
        fx, fy, fz, tx, ty, tz = wrench
        # torque of the rotor force about the combined CoG
        tx += dy_ * fz - dz * fy
        ty += dz * fx - dx * fz
        tz += dx * fy - dy_ * fx
        gx = r00 * fx + r01 * fy + r02 * fz
        gy = r10 * fx + r11 * fy + r12 * fz
        gz = r20 * fx + r21 * fy + r22 * fz - weight
        if windy:  # else wind() is zero
            ax, ay, az = self.wind(t).tolist()
            gx += ax
            gy += ay
            gz += az
        # a contact point can touch only when the CoG is within its reach below it: |d . R[2]|
        # <= min(|d|, |d_xy| |R[2]_xy| + |d_z| |R[2]_z|) (1e-6 m over it for rounding)
        height = rz - ground_z
        near = (ground and height <= radius + 1e-6
                and height <= dxy * math.hypot(r20, r21) + dz_max * abs(r22) + 1e-6)
        if has_ext:
            R = np.array([[r00, r01, r02], [r10, r11, r12], [r20, r21, r22]])
            fe = self._ext_forces.sum(axis=0).tolist()
            G = (self._ext_points - b.cog).T.dot(self._ext_forces.dot(R)).tolist()
            gx, gy, gz = gx + fe[0], gy + fe[1], gz + fe[2]
            tx += G[1][2] - G[2][1]
            ty += G[2][0] - G[0][2]
            tz += G[0][1] - G[1][0]
        if near:
            fc = self._contact(rz, [vx, vy, vz], (r00, r01, r02, r10, r11, r12, r20, r21, r22),
                               [wx, wy, wz])
            if fc is not None:
                gx, gy, gz = gx + fc[0], gy + fc[1], gz + fc[2]
                tx, ty, tz = tx + fc[3], ty + fc[4], tz + fc[5]
        return (
            gx / mass, gy / mass, gz / mass,
            # 0.5 * quat * [w, 0] (Hamilton product, see quat_multiply)
            0.5 * (qw * wx + qy * wz - qz * wy), 0.5 * (qw * wy - qx * wz + qz * wx),
            0.5 * (qx * wy - qy * wx + qw * wz), 0.5 * (-qx * wx - qy * wy - qz * wz),
            # dh/dt = tau - w x h
            tx - (wy * hz - wz * hy), ty - (wz * hx - wx * hz), tz - (wx * hy - wy * hx),
        )

    def _contact(self, rz: float, v: list[float], R: tuple[float, ...], w: list[float]
                 ) -> tuple[float, float, float, float, float, float] | None:
        """Ground force (world, N) and torque (body, about the CoG, N m) of the contact points
        as 6 floats, None when no point touches; CoG height ``rz`` (m), velocity ``v`` (world,
        m/s), ``R`` row by row, body rate ``w`` (rad/s). Per point d (body, from the CoG):
        penetration ground_z - rz - (R d)_z, velocity v + (R w) x (R d), spring-damper normal
        force (only pushing), viscous friction capped at mu * normal force."""
        cfg = self.config
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = R
        wx, wy, wz = w
        base = cfg.ground_z - rz
        kn, cn, mu, cf = (cfg.contact_stiffness, cfg.contact_damping, cfg.friction,
                          cfg.friction_damping)
        ox = oy = 0.0  # R w, computed when a point touches
        oz = None
        Fx = Fy = Fz = Tx = Ty = Tz = 0.0
        touched = False
        for dx, dy, dz in self._contact_points():
            pen = base - (dx * r20 + dy * r21 + dz * r22)
            if not pen > 0.0:
                continue
            if oz is None:
                ox = r00 * wx + r01 * wy + r02 * wz
                oy = r10 * wx + r11 * wy + r12 * wz
                oz = r20 * wx + r21 * wy + r22 * wz
            touched = True
            px = r00 * dx + r01 * dy + r02 * dz  # R d
            py = r10 * dx + r11 * dy + r12 * dz
            pz = r20 * dx + r21 * dy + r22 * dz
            vx = v[0] + (oy * pz - oz * py)
            vy = v[1] + (oz * px - ox * pz)
            vz = v[2] + (ox * py - oy * px)
            fn = kn * pen - cn * vz
            if not fn > 0.0:
                fn = 0.0
            fx, fy = -cf * vx, -cf * vy
            mag = math.hypot(fx, fy)
            cap = mu * fn
            if mag > cap:
                sc = cap / max(mag, 1e-12)
                fx, fy = fx * sc, fy * sc
            Fx += fx
            Fy += fy
            Fz += fn
            bx = r00 * fx + r10 * fy + r20 * fn  # R^T f
            by = r01 * fx + r11 * fy + r21 * fn
            bz = r02 * fx + r12 * fy + r22 * fn
            Tx += dy * bz - dz * by
            Ty += dz * bx - dx * bz
            Tz += dx * by - dy * bx
        if not touched:
            return None
        return Fx, Fy, Fz, Tx, Ty, Tz

    def _contact_points(self) -> list[tuple[float, float, float]]:
        """The body's contact points relative to its CoG (m, body) as float triples (cached
        per body)."""
        b = self._body
        c = self._contact_cache
        if c is None or c[0] is not b:
            c = self._contact_cache = (b, [tuple(p) for p in b.contacts.tolist()])
        return c[1]

    # ---------------------------------------------------------- measurements
    def base_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Base-link position (3,) m and attitude [x, y, z, w] in ``world``."""
        quat = self._y[6:10].copy()
        R = quat_to_matrix(quat)
        return self._y[0:3] - R.dot(self._body.cog), quat

    def world_z(self, x: float, y: float) -> float:
        """World height (m) of the base-link point (x, y, 0) m: base_pose()'s position plus R
        (x, y, 0), its z on floats."""
        qx, qy, qz, qw = self._y[6:10].tolist()
        cx, cy, cz = self._body.cog.tolist()
        r20 = 2.0 * (qx * qz - qy * qw)
        r21 = 2.0 * (qy * qz + qx * qw)
        r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
        return float(self._y[2]) - (r20 * cx + r21 * cy + r22 * cz) + (r20 * x + r21 * y)

    def base_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`base_pose` and :meth:`base_twist` at once, with the attitude's rotation
        matrix: position m, quat, velocity m/s (``world``), omega rad/s (body), R."""
        y, b = self._y, self._body
        quat = y[6:10].copy()
        R = quat_to_matrix(quat)
        w = b.inertia_inv.dot(y[10:13])
        return (y[0:3] - R.dot(b.cog), quat, y[3:6] - R.dot(cross(w, b.cog) + self._cog_rate), w,
                R)

    def attitude(self) -> np.ndarray:
        """Base-link attitude [x, y, z, w] in ``world`` (:meth:`base_pose`'s)."""
        return self._y[6:10].copy()

    def base_twist(self) -> tuple[np.ndarray, np.ndarray]:
        """Base-link origin velocity (3,) m/s in ``world`` and angular velocity (3,) rad/s in
        the body (base-link) frame. While the servos move, the base link moves relative to the
        CoG too: v_base = v_cog - R (omega x c + dc/dt), dc/dt of the last servo step (the
        derivative of :meth:`base_pose`)."""
        R = quat_to_matrix(self._y[6:10])
        w = self.omega()
        return self._y[3:6] - R.dot(cross(w, self._body.cog) + self._cog_rate), w

    def omega(self) -> np.ndarray:
        """Body angular velocity (3,) rad/s."""
        return self._body.inertia_inv.dot(self._y[10:13])

    def rotation(self) -> np.ndarray:
        """Base-link to world rotation matrix."""
        return quat_to_matrix(self._y[6:10])

    def imu_state(self) -> tuple[list[float], list[float], tuple[float, ...], list[float]]:
        """What an IMU model reads, as Python floats (the values of :meth:`cog_velocity`,
        :meth:`omega`, :meth:`rotation_floats` and ``body().cog``): CoG velocity m/s
        (``world``), omega rad/s (body), the rotation row-major (9,), the CoG m (base link)."""
        y, b = self._y, self._body
        vx, vy, vz, x, y_, z, w = y[3:10].tolist()
        return ([vx, vy, vz], b.inertia_inv.dot(y[10:13]).tolist(),
                (1.0 - 2.0 * (y_ * y_ + z * z), 2.0 * (x * y_ - z * w), 2.0 * (x * z + y_ * w),
                 2.0 * (x * y_ + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y_ * z - x * w),
                 2.0 * (x * z - y_ * w), 2.0 * (y_ * z + x * w), 1.0 - 2.0 * (x * x + y_ * y_)),
                b.cog.tolist())

    def rotation_floats(self) -> tuple[float, ...]:
        """:meth:`rotation` row-major as 9 Python floats (the same values, without the
        arrays)."""
        x, y, z, w = self._y[6:10].tolist()
        return (1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w),
                2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w),
                2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y))

    def joint_angles(self) -> np.ndarray:
        """Measured joint angles (n,) rad."""
        return self._q.copy()

    def joint_targets(self) -> np.ndarray:
        """Current servo targets (n,) rad."""
        return self._q_target.copy()

    def thrusts(self) -> np.ndarray:
        """Rotor thrust states (n,) N (before noise)."""
        return self._y[13:].copy()

    def thrust_commands(self) -> np.ndarray:
        """Commanded (clamped) thrusts (n,) N."""
        return self._u_cmd.copy()

    def body(self) -> BodyProps:
        """Mass properties in effect (ring + payload)."""
        return self._body

    def cog_position(self) -> np.ndarray:
        """CoG of the moving body (ring + payload) in ``world``, m."""
        return self._y[0:3].copy()

    def cog_velocity(self) -> np.ndarray:
        """Velocity of the moving body's CoG in ``world``, m/s."""
        return self._y[3:6].copy()

    def cog_vertical_velocity(self) -> float:
        """:meth:`cog_velocity`'s z, m/s."""
        return float(self._y[5])

    def ring_cog_position(self) -> np.ndarray:
        """CoG of the ring alone in ``world``, m (what the controller estimates)."""
        R = quat_to_matrix(self._y[6:10])
        return self._y[0:3] + R @ (self._body.ring_cog - self._body.cog)

    def angular_momentum_world(self) -> np.ndarray:
        """Angular momentum about the CoG in ``world`` axes, kg m^2/s."""
        return quat_to_matrix(self._y[6:10]) @ self._y[10:13]

    def kinetic_energy(self) -> tuple[float, float]:
        """(translational, rotational) kinetic energy, J."""
        h = self._y[10:13]
        v = self._y[3:6]
        return float(0.5 * self._body.mass * v @ v), float(0.5 * h @ (self._body.inertia_inv @ h))

    def acceleration(self) -> tuple[np.ndarray, np.ndarray]:
        """Instantaneous CoG acceleration (world, m/s^2) and d(h)/dt (body, N m) at the state."""
        dy = self._deriv(self._y)
        return dy[3:6], dy[10:13]

    def base_kinematics(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What an IMU at the base-link origin senses, at the state: CoG acceleration (3,)
        m/s^2 (world, gravity included), body rate omega (3,) rad/s and omega_dot (3,) rad/s^2
        (body axes; omega_dot = I^-1 dh/dt, the inertia being constant in the body while the
        form holds)."""
        dy = self._deriv(self._y)
        return dy[3:6], self.omega(), self._body.inertia_inv.dot(dy[10:13])

    def state_vector(self) -> np.ndarray:
        """Copy of [r, v, quat, h, u] (for logging/tests)."""
        return self._y.copy()


def _point_inertia(m: float, d: np.ndarray) -> np.ndarray:
    """Inertia of a point mass m at offset d (m)."""
    return m * (d.dot(d) * _EYE3 - d[:, None] * d)  # m ((d . d) I - d d^T)
