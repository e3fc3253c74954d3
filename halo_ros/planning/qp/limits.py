"""QP limits (velocity-damper inequality rows) of the transformation problem, Eq. 13-19.

Each limit's :meth:`constraint` returns a :class:`~.core.Constraint` with ALWAYS the
same number of rows for a given model (inactive rows get (-inf, +inf)), so the OSQP sparsity
stays fixed and consecutive solves only update values. Rows span all ``ctx.nv`` variables;
joint-only rows are padded with :meth:`FormContext.lift`. Increments are per QP step (the
planner's step is one 20 Hz cycle): rad per step, m per step.
"""

from __future__ import annotations

import numpy as np

from halo_ros.core.model import RobotModel
from halo_ros.planning.qp.context import FormContext
from halo_ros.planning.qp.core import INF, Constraint


def velocity_damper(value: np.ndarray, influence: float, safety: float, gain: float
                    ) -> np.ndarray:
    """Lower bound on the increment of a distance-like ``value`` (Eq. 16 / 19 shape).

    -gain * (value - safety) / (influence - safety) where value < influence, -inf elsewhere.
    Below ``safety`` the bound turns positive (pushes back out), capped at +gain so the rows stay
    feasible together with a step box.
    """
    value = np.asarray(value, dtype=float)
    if not influence > safety:
        raise ValueError(f"damper influence ({influence}) must exceed safety ({safety})")
    lo = -gain * (value - safety) / (influence - safety)
    return np.where(value < influence, np.minimum(lo, gain), -INF)


class JointLimit:
    """Eq. 13-15: joint range as a velocity damper, with the servo step as dq+/-.

    ``dq_max`` rad per step (servo speed * dt; scalar or per joint) bounds every increment;
    within ``q_i`` rad of a range end the bound on motion towards it shrinks linearly to 0 at
    ``q_s`` rad from the end (negative beyond, i.e. it pushes back, capped at dq_max).
    """

    def __init__(self, dq_max: float | np.ndarray, q_i: float, q_s: float = 0.0) -> None:
        if not q_i > q_s:
            raise ValueError(f"q_i ({q_i}) must exceed q_s ({q_s})")
        self.dq_max = dq_max
        self.q_i = float(q_i)
        self.q_s = float(q_s)

    def bounds(self, model: RobotModel, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dq_min, dq_max) per joint, rad per step."""
        dmax = np.broadcast_to(np.asarray(self.dq_max, dtype=float), q.shape)
        to_min = q - model.joint_min
        to_max = model.joint_max - q
        scale = 1.0 / (self.q_i - self.q_s)
        lo = np.where(to_min <= self.q_i, -dmax * (to_min - self.q_s) * scale, -dmax)
        up = np.where(to_max <= self.q_i, dmax * (to_max - self.q_s) * scale, dmax)
        return np.clip(lo, -dmax, dmax), np.clip(up, -dmax, dmax)

    def constraint(self, ctx: FormContext) -> Constraint:
        """n rows: dq_min <= dq_j <= dq_max."""
        lo, up = self.bounds(ctx.model, ctx.q)
        return Constraint(G=ctx.lift(np.eye(ctx.n)), lower=lo, upper=up, name="joint")


def circle_distances(model: RobotModel, q: np.ndarray, pairs: list[tuple[int, int]],
                     kin=None) -> tuple[np.ndarray, np.ndarray]:
    """Surface distances d (m) of the collision-circle pairs and dd/dq (pairs, n), body frame.

    d = |c_i - c_j| - r_i - r_j; dd/dq = n^T (J_i - J_j) with n the unit vector from c_j to c_i
    (Eq. 17). Coincident centres use n = x.
    """
    k = kin or model.kinematics(q)
    centres, radii = model.collision_circles(q, k)
    _, J = model.points_and_jacobians(q, np.arange(model.n), np.full(model.n, 0.5 * model.L), k)
    if not pairs:
        return np.zeros(0), np.zeros((0, model.n))
    i, j = np.array(pairs).T
    diff = centres[i] - centres[j]
    dist = np.sqrt(np.add.reduce(diff * diff, axis=1))  # np.linalg.norm(diff, axis=1)'s sum
    unit = np.where(dist[:, None] > 1e-12, diff / np.maximum(dist, 1e-12)[:, None], [1.0, 0.0])
    grad = np.einsum("pa,pan->pn", unit, J[i] - J[j])
    return dist - radii[i] - radii[j], grad


class SelfCollisionLimit:
    """Eq. 16-17: circle-circle distance damper for every link pair beyond +/-``skip`` neighbours.

    ``d_i`` (m) where the damper engages, ``d_s`` (m) the distance kept between circle surfaces,
    ``xi_d`` (m per step) the damping gain. One row per pair of ``model.collision_pairs(skip)``.
    """

    def __init__(self, d_i: float, d_s: float, xi_d: float, skip: int = 2) -> None:
        if not d_i > d_s:
            raise ValueError(f"d_i ({d_i}) must exceed d_s ({d_s})")
        self.d_i, self.d_s, self.xi_d, self.skip = float(d_i), float(d_s), float(xi_d), skip
        self._pairs: dict[int, list[tuple[int, int]]] = {}

    def pairs(self, model: RobotModel) -> list[tuple[int, int]]:
        """The checked link pairs (0-based), cached per model."""
        key = id(model)
        if key not in self._pairs:
            self._pairs[key] = model.collision_pairs(self.skip)
        return self._pairs[key]

    def constraint(self, ctx: FormContext) -> Constraint:
        """One row per pair: dd >= -xi_d (d - d_s) / (d_i - d_s) when d < d_i."""
        d, grad = circle_distances(ctx.model, ctx.q, self.pairs(ctx.model), ctx.kin)
        lo = velocity_damper(d, self.d_i, self.d_s, self.xi_d)
        return Constraint(G=ctx.lift(grad), lower=lo, upper=np.full(len(d), INF),
                          name="self_collision")


class ManipulabilityLimit:
    """Eq. 18-19: (dw/dq) dq >= -xi_w (w - w_s) / (w_i - w_s) when w < w_i (one row).

    dw/dq (the expensive part: dQ/dq) is only evaluated when the row is active; an inactive
    row keeps its place with G = 0 and bounds (-inf, inf).
    """

    def __init__(self, w_i: float, w_s: float, xi_w: float) -> None:
        if not w_i > w_s:
            raise ValueError(f"w_i ({w_i}) must exceed w_s ({w_s})")
        self.w_i, self.w_s, self.xi_w = float(w_i), float(w_s), float(xi_w)

    def constraint(self, ctx: FormContext) -> Constraint:
        """One row over the joint increments."""
        model = ctx.model
        Q = model.allocation_matrix(ctx.q, ctx.kin)
        w = model.manipulability_of(Q)
        grad = np.zeros(ctx.n)
        if w < self.w_i and w > 0.0:  # dw/dq_j = w tr((Q Q^T)^-1 Q dQ_j^T), as in the model
            dQ = model.allocation_matrix_derivative(ctx.q, ctx.kin)
            grad = w * np.einsum("rc,jrc->j", np.linalg.solve(Q @ Q.T, Q), dQ)
        lo = velocity_damper(np.array([w]), self.w_i, self.w_s, self.xi_w)
        return Constraint(G=ctx.lift(grad[None, :]), lower=lo, upper=np.array([INF]),
                          name="manipulability")
