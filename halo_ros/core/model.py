"""HALO's kinematic, mass and allocation model (paper Sec. II-B, III). Pure numpy.

Frames and conventions
- Body frame = the base-link frame (link 1, FLU): origin at the start of link 1 (where joint 8
  meets it), x along link 1, z up. The ring lies in the body x-y plane (z = 0).
- Open-chain model: link i (1-based) has heading theta_{i-1} = q_1 + ... + q_{i-1} and runs from
  joint i-1 to joint i; joint 0 is the body origin. After joint n comes a virtual link of length
  0 whose frame is the end effector; the ring is closed when it coincides with the body frame:
  position (0, 0) and heading sum(q) = 2*pi.
- 11-variable form (Eq. 24): q_tilde = [q_x, q_y, q_psi, q_1..q_n], the base pose in a planar
  "object" frame; world point = [q_x, q_y] + R(q_psi) @ body point.
- Thrust directions are unit vectors in the body frame: rotor i tilted by ``rotor_tilt`` about
  the link's lateral axis (default) or its longitudinal axis, sign ``tilt_signs[i]``.
- Allocation Q (6 x n): column i = [x_i ; p_i x x_i + kappa * spin_i * x_i], p_i from the CoG.

Indices in this module are 0-based (link k = 0..n-1); the config's gripper links are 1-based.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from halo_ros.core.config import RobotParams
from halo_ros.core.rotation import cross_rows

TWO_PI = 2.0 * np.pi
_EYE3 = np.eye(3)
_EYE3.setflags(write=False)


def rot2(psi: float) -> np.ndarray:
    """2-D rotation matrix for angle psi (rad)."""
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s], [s, c]])


def _with_z(xy: np.ndarray) -> np.ndarray:
    """(m, 3) of planar points (m, 2) with z = 0 (np.hstack([xy, zeros]), written in place)."""
    out = np.zeros((xy.shape[0], 3))
    out[:, :2] = xy
    return out


def _perp(v: np.ndarray) -> np.ndarray:
    """z x v for planar vectors (..., 2) (np.stack([-v_y, v_x], axis=-1), written in place)."""
    out = np.empty(v.shape[:-1] + (2,), dtype=v.dtype)
    np.negative(v[..., 1], out=out[..., 0])
    out[..., 1] = v[..., 0]
    return out


@dataclass(frozen=True)
class Kinematics:
    """Forward kinematics of one joint vector, body frame. Positions m, angles rad."""

    q: np.ndarray  # (n,) joint angles
    headings: np.ndarray  # (n+1,) theta_0..theta_n; theta_k = heading of link k+1, theta_n = EE
    joints: np.ndarray  # (n+1, 2) joint 0 (origin) .. joint n (end effector position)
    rotors: np.ndarray  # (n, 2) rotor positions (link midpoints)
    directions: np.ndarray  # (n, 2) unit vector along each link


@dataclass(frozen=True)
class ModelState:
    """Everything the flight controller needs for one form, recomputed every control cycle."""

    q: np.ndarray  # (n,) rad
    cog: np.ndarray  # (3,) m, body frame
    inertia: np.ndarray  # (3, 3) kg m^2 about the CoG, body axes
    Q: np.ndarray  # (6, n) allocation matrix about the CoG, body axes
    Q_pinv: np.ndarray  # (n, 6) Q^T (Q Q^T)^-1 (Eq. 8); NaN when Q is rank deficient
    manipulability: float  # w = sqrt(det(Q Q^T)) (Eq. 18)
    rotor_positions: np.ndarray  # (n, 3) m, body frame
    thrust_directions: np.ndarray  # (n, 3) unit, body frame


class RobotModel:
    """Kinematics, Jacobians, mass properties and allocation of the ring for any form q."""

    def __init__(self, params: RobotParams | None = None) -> None:
        self.params = params or RobotParams()
        p = self.params
        self.n = p.n_links
        self.L = p.link_length
        self.mass = p.total_mass
        self.link_masses = np.full(self.n, p.link_mass)
        self.tilt_signs = np.asarray(p.tilt_signs, dtype=float)
        self.spin_dirs = np.asarray(p.spin_dirs, dtype=float)
        self.gripper_links = np.asarray(p.gripper_links, dtype=int) - 1
        self.gripper_offsets = np.asarray(p.gripper_offsets, dtype=float)
        self.joint_min = np.full(self.n, p.joint_min)
        self.joint_max = np.full(self.n, p.joint_max)
        # Lower-triangular "joint j moves link k" mask: theta_{k} depends on q_0..q_{k-1}.
        self._moves = np.tril(np.ones((self.n + 1, self.n)), -1).astype(bool)
        self._last_update: tuple[bytes, ModelState] | None = None
        self._last_cog_jac: tuple[bytes, np.ndarray] | None = None
        self._last_kin: tuple[bytes, Kinematics] | None = None
        self._half_L = np.full(self.n, 0.5 * self.L)
        self._all_links = np.arange(self.n)
        # constants of the per-form update, computed once (the arrays they come from are
        # read-only, so they cannot go stale)
        for a in (self.link_masses, self.tilt_signs, self.spin_dirs, self._moves):
            a.setflags(write=False)
        beta = p.rotor_tilt
        self._tilt_sin = (np.sin(beta) * self.tilt_signs)[:, None]  # (n, 1)
        self._tilt_cos = np.cos(beta)
        self._kappa_spin = p.kappa * self.spin_dirs
        self._mass_col = self.link_masses[:, None]
        self._rod = self.L**2 / 12.0
        self._rod_sum = self._rod * self.link_masses.sum()
        self._mass_share = (self.link_masses / self.mass).reshape(1, self.n)  # (1, n)
        self._cog_points = self._half_L[:, None]
        self._cog_moves = self._moves[self._all_links][:, :, None]

    # ------------------------------------------------------------------ forms
    def regular_polygon(self) -> np.ndarray:
        """Joint vector of the regular n-gon (every joint 2*pi/n), rad."""
        return np.full(self.n, TWO_PI / self.n)

    def _check_q(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.n,):
            raise ValueError(f"joint vector must have shape ({self.n},), got {q.shape}")
        return q

    # ------------------------------------------------------------- kinematics
    def kinematics(self, q: np.ndarray) -> Kinematics:
        """Forward kinematics in the body frame."""
        q = self._check_q(q)
        n = self.n
        headings = np.empty(n + 1)
        headings[0] = 0.0
        q.cumsum(out=headings[1:])  # (np.cumsum without its wrapper)
        dirs = np.empty((n, 2))
        np.cos(headings[:-1], out=dirs[:, 0])
        np.sin(headings[:-1], out=dirs[:, 1])
        joints = np.empty((n + 1, 2))
        joints[0] = 0.0
        (self.L * dirs).cumsum(axis=0, out=joints[1:])
        rotors = joints[:-1] + 0.5 * self.L * dirs
        return Kinematics(q=q, headings=headings, joints=joints, rotors=rotors, directions=dirs)

    def point(self, q: np.ndarray, link: int, offset: float, kin: Kinematics | None = None
              ) -> np.ndarray:
        """Body-frame position (2,) of the point ``offset`` m along link ``link`` (0-based)."""
        k = kin or self.kinematics(q)
        return k.joints[link] + offset * k.directions[link]

    def point_jacobian(self, q: np.ndarray, link: int, offset: float,
                       kin: Kinematics | None = None) -> np.ndarray:
        """d point / d q (2, n) of a point on link ``link`` (0-based), body frame."""
        k = kin or self.kinematics(q)
        p = k.joints[link] + offset * k.directions[link]
        J = _perp(p[None, :] - k.joints[1:])  # joint j (1-based j+1) sits at joints[j+1]
        J[~self._moves[link]] = 0.0
        return J.T

    def points_and_jacobians(self, q: np.ndarray, links: np.ndarray, offsets: np.ndarray,
                             kin: Kinematics | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Positions (m, 2) and Jacobians (m, 2, n) of several link points, body frame."""
        k = kin or self.kinematics(q)
        links = np.asarray(links, dtype=int)
        pts = k.joints[links] + np.asarray(offsets)[:, None] * k.directions[links]
        rel = pts[:, None, :] - k.joints[None, 1:, :]  # (m, n, 2)
        J = _perp(rel) * self._moves[links][:, :, None]
        return pts, np.transpose(J, (0, 2, 1))

    def rotor_positions(self, q: np.ndarray) -> np.ndarray:
        """Rotor (link midpoint) positions (n, 3), body frame, z = 0."""
        r = self.kinematics(q).rotors
        return np.hstack([r, np.zeros((self.n, 1))])

    def thrust_directions(self, q: np.ndarray, kin: Kinematics | None = None) -> np.ndarray:
        """Unit thrust directions x_i (n, 3) in the body frame."""
        k = kin or self.kinematics(q)
        return self._thrust_dirs(k.directions)

    def _thrust_dirs(self, dirs: np.ndarray) -> np.ndarray:
        sb = self._tilt_sin  # sin(rotor_tilt) * tilt_signs, (n, 1)
        x = np.empty((self.n, 3))
        if self.params.tilt_axis == "lateral":  # rotation about link y tips thrust along the link
            x[:, :2] = sb * dirs
        else:  # rotation about the link axis tips thrust sideways (-lateral for a positive angle)
            x[:, 0] = sb[:, 0] * dirs[:, 1]
            x[:, 1] = sb[:, 0] * -dirs[:, 0]
        x[:, 2] = self._tilt_cos
        return x

    def gripper_points(self, q: np.ndarray, kin: Kinematics | None = None) -> np.ndarray:
        """Gripper (cable contact) points (g, 2), body frame."""
        return self.points_and_jacobians(q, self.gripper_links, self.gripper_offsets, kin)[0]

    def collision_circles(self, q: np.ndarray, kin: Kinematics | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
        """Collision circles: centres (n, 2) at the rotors, radii (n,) = guard radius, m."""
        k = kin or self.kinematics(q)
        return k.rotors, np.full(self.n, self.params.guard_radius)

    def collision_pairs(self, skip: int = 2) -> list[tuple[int, int]]:
        """Link pairs (i, j), i < j, more than ``skip`` apart around the ring (Sec. III-C)."""
        pairs = []
        for i in range(self.n):
            for j in range(i + 1, self.n):
                ring = min(j - i, self.n - (j - i))
                if ring > skip:
                    pairs.append((i, j))
        return pairs

    # ----------------------------------------------------------- ring closure
    def closure_residual(self, q: np.ndarray) -> np.ndarray:
        """End-effector pose minus base pose: [x (m), y (m), heading - 2*pi (rad)]."""
        k = self.kinematics(q)
        return np.array([k.joints[-1, 0], k.joints[-1, 1], k.headings[-1] - TWO_PI])

    def closure_jacobian(self, q: np.ndarray, kin: Kinematics | None = None) -> np.ndarray:
        """d closure_residual / d q (3, n)."""
        k = kin or self.kinematics(q)
        J = np.empty((3, self.n))
        J[:2] = _perp(k.joints[-1][None, :] - k.joints[1:]).T
        J[2] = 1.0
        return J

    # ------------------------------------------------------------ mass props
    def cog(self, q: np.ndarray, kin: Kinematics | None = None) -> np.ndarray:
        """CoG (3,) in the body frame, m."""
        k = kin or self.kinematics(q)
        c = self.link_masses @ k.rotors / self.mass
        return np.array([c[0], c[1], 0.0])

    def cog_jacobian(self, q: np.ndarray, kin: Kinematics | None = None) -> np.ndarray:
        """d CoG_xy / d q (2, n), body frame (the last one is cached on the bytes of q)."""
        if kin is None:
            key = np.asarray(q, dtype=float).tobytes()
            if self._last_cog_jac is None or self._last_cog_jac[0] != key:
                self._last_cog_jac = (key, self._cog_jacobian(q, self._kin_of(q, key)))
            return self._last_cog_jac[1].copy()
        return self._cog_jacobian(q, kin)

    def _cog_jacobian(self, q: np.ndarray, k: Kinematics) -> np.ndarray:
        """points_and_jacobians of the link midpoints and np.tensordot(masses / M, J, axes=1)
        written out: the same operations (and the same np.dot) on cached constants."""
        n = self.n
        pts = k.joints[:n] + self._cog_points * k.directions
        J = _perp(pts[:, None, :] - k.joints[None, 1:, :]) * self._cog_moves  # (n, n, 2)
        Jt = np.transpose(J, (0, 2, 1)).reshape(n, 2 * n)  # (tensordot's reshape: a copy)
        return np.dot(self._mass_share, Jt).reshape(2, n)

    def inertia(self, q: np.ndarray, kin: Kinematics | None = None) -> np.ndarray:
        """Inertia tensor (3, 3) about the CoG in body axes, kg m^2 (thin rods at the midpoints)."""
        k = kin or self.kinematics(q)
        return self._inertia(k, self.cog(q, k))

    def _inertia(self, k: Kinematics, c: np.ndarray) -> np.ndarray:
        """The inertia of the form ``k`` about its CoG ``c``."""
        m = self._mass_col  # (n, 1)
        e = np.zeros((self.n, 3))
        e[:, :2] = k.directions
        r = np.zeros((self.n, 3))
        r[:, :2] = k.rotors
        r -= c
        # sum_i m_i L^2/12 (1 - e_i e_i^T) + m_i (|r_i|^2 1 - r_i r_i^T), as two matrix products
        mr = m * r
        scalar = self._rod_sum + float(np.einsum("ij,ij->", mr, r))  # rod * sum(m) + ...
        return scalar * _EYE3 - self._rod * ((m * e).T @ e) - mr.T @ r

    # ------------------------------------------------------------ allocation
    def allocation_matrix(self, q: np.ndarray, kin: Kinematics | None = None) -> np.ndarray:
        """Q (6, n): wrench at the CoG (force N, torque N m; body axes) per unit thrust (Eq. 5)."""
        k = kin or self.kinematics(q)
        return self._allocation(k, self._thrust_dirs(k.directions), self.cog(q, k))

    def _allocation(self, k: Kinematics, x: np.ndarray, c: np.ndarray) -> np.ndarray:
        """Q of the form ``k`` with its thrust directions ``x`` and CoG ``c``."""
        px = k.rotors[:, 0] - c[0]  # rotor positions from the CoG (z = 0)
        py = k.rotors[:, 1] - c[1]
        ks = self._kappa_spin  # kappa * spin_dirs
        Q = np.empty((6, self.n))
        Q[:3] = x.T
        Q[3] = py * x[:, 2] + ks * x[:, 0]  # p x x + kappa spin x, with p_z = 0
        Q[4] = -(px * x[:, 2]) + ks * x[:, 1]
        Q[5] = (px * x[:, 1] - py * x[:, 0]) + ks * x[:, 2]
        return Q

    def allocation_matrix_derivative(self, q: np.ndarray, kin: Kinematics | None = None
                                     ) -> np.ndarray:
        """dQ/dq (n_q, 6, n): derivative of Q with respect to each joint."""
        k = kin or self.kinematics(q)
        n = self.n
        x = self._thrust_dirs(k.directions)
        p = np.hstack([k.rotors, np.zeros((n, 1))]) - self.cog(q, k)
        # dx_i/dq_j = z x (x_i - its vertical part) for joints before link i.
        zhat = np.array([0.0, 0.0, 1.0])
        dx_dtheta = cross_rows(np.broadcast_to(zhat, x.shape), x)  # (n, 3)
        moves = self._moves[:n].T  # (j, i): joint j moves link i
        dx = moves[:, :, None] * dx_dtheta[None, :, :]  # (j, i, 3)
        _, Jr = self.points_and_jacobians(q, np.arange(n), np.full(n, 0.5 * self.L), k)
        Jc = np.tensordot(self.link_masses / self.mass, Jr, axes=1)  # (2, n)
        dp = np.zeros((n, n, 3))
        dp[:, :, :2] = np.transpose(Jr, (2, 0, 1)) - Jc.T[:, None, :]  # (j, i, 2)
        dtorque = cross_rows(dp, x[None]) + cross_rows(p[None], dx)
        dtorque += self.params.kappa * self.spin_dirs[None, :, None] * dx
        return np.concatenate([np.transpose(dx, (0, 2, 1)), np.transpose(dtorque, (0, 2, 1))],
                              axis=1)

    @staticmethod
    def manipulability_of(Q: np.ndarray) -> float:
        """w = sqrt(det(Q Q^T)) (Eq. 18); 0 for a rank-deficient Q."""
        d = np.linalg.det(Q @ Q.T)
        return float(np.sqrt(max(d, 0.0)))

    def manipulability(self, q: np.ndarray) -> float:
        """w(q) = sqrt(det(Q Q^T)) (Eq. 18)."""
        return self.manipulability_of(self.allocation_matrix(q))

    def manipulability_gradient(self, q: np.ndarray) -> np.ndarray:
        """dw/dq (n,): w * tr((Q Q^T)^-1 Q dQ^T/dq_j) for each joint j."""
        k = self.kinematics(q)
        Q = self.allocation_matrix(q, k)
        A = Q @ Q.T
        w = self.manipulability_of(Q)
        if w <= 0.0:
            return np.zeros(self.n)
        dQ = self.allocation_matrix_derivative(q, k)
        M = np.linalg.solve(A, Q)  # A^-1 Q, (6, n)
        return w * np.einsum("rc,jrc->j", M, dQ)

    def update(self, q: np.ndarray) -> ModelState:
        """FK, CoG, inertia, Q, Q# and w for one form: the per-cycle model update.

        The last result is cached on the bytes of ``q`` (the joints are constant while the form
        holds); its arrays are read-only, so a caller cannot alter the cached state."""
        key = np.asarray(q, dtype=float).tobytes()
        if self._last_update is not None and self._last_update[0] == key:
            return self._last_update[1]
        st = self._update(q, self._kin_of(q, key))
        for a in (st.q, st.cog, st.inertia, st.Q, st.Q_pinv, st.rotor_positions,
                  st.thrust_directions):
            a.setflags(write=False)
        self._last_update = (key, st)
        return st

    def _kin_of(self, q: np.ndarray, key: bytes) -> Kinematics:
        """Kinematics of q for the cached quantities (internal: its arrays are never handed
        out)."""
        if self._last_kin is None or self._last_kin[0] != key:
            self._last_kin = (key, self.kinematics(np.array(q, dtype=float)))
        return self._last_kin[1]

    def _update(self, q: np.ndarray, k: Kinematics) -> ModelState:
        """The state of one form: each quantity computed once (the CoG, thrust directions and
        Q Q^T serve everything derived from them)."""
        x = self._thrust_dirs(k.directions)
        c = self.cog(q, k)
        Q = self._allocation(k, x, c)
        A = Q @ Q.T
        w = math.sqrt(max(float(np.linalg.det(A)), 0.0))  # manipulability_of(Q)
        try:
            pinv = np.linalg.solve(A, Q).T if w > 0.0 else np.full((self.n, 6), np.nan)
        except np.linalg.LinAlgError:
            pinv = np.full((self.n, 6), np.nan)
        return ModelState(
            q=np.array(q, dtype=float), cog=c, inertia=self._inertia(k, c), Q=Q, Q_pinv=pinv,
            manipulability=w, rotor_positions=_with_z(k.rotors), thrust_directions=x,
        )

    # ------------------------------------------- 11-variable form (Eq. 24)
    @staticmethod
    def to_world(pose: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """Body points (m, 2) to the planar frame of base pose [x, y, psi]."""
        return np.asarray(pose[:2]) + np.asarray(pts) @ rot2(pose[2]).T

    def world_jacobians(self, qt: np.ndarray, pts_body: np.ndarray, J_body: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
        """World points (m, 2) and generalized Jacobians (m, 2, 3+n) w.r.t. q_tilde."""
        qt = np.asarray(qt, dtype=float)
        R = rot2(qt[2])
        pts_w = qt[:2] + pts_body @ R.T
        m = pts_body.shape[0]
        J = np.zeros((m, 2, 3 + self.n))
        J[:, 0, 0] = 1.0
        J[:, 1, 1] = 1.0
        J[:, :, 2] = _perp(pts_w - qt[:2])
        J[:, :, 3:] = np.einsum("ab,mbn->man", R, J_body)
        return pts_w, J

    def cog_world(self, qt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """CoG in the object frame (2,) and its generalized Jacobian (2, 3+n)."""
        q = qt[3:]
        k = self.kinematics(q)
        c = self.cog(q, k)[:2]
        pts, J = self.world_jacobians(qt, c[None], self.cog_jacobian(q, k)[None])
        return pts[0], J[0]
