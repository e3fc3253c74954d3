"""QP tasks (weighted least-squares objective terms) of the transformation problem, Eq. 10-12, 20.

Each task's :meth:`objective` returns an :class:`~halo_ros.planning.qp.core.Objective` over all
``ctx.nv`` variables (8 in the planner layout, 11 with the base pose first in the form-optimizer
layout, see :mod:`.context`). Joint-only terms are padded with :meth:`FormContext.lift`.
Angles rad, lengths m, everything in the base-link (body) frame.
"""

from __future__ import annotations

import numpy as np

from halo_ros.planning.qp.context import FormContext
from halo_ros.planning.qp.core import Objective


def _weights(weight: float | np.ndarray, m: int) -> np.ndarray:
    """Broadcast a scalar or per-row weight to (m,), checking it is finite and >= 0."""
    w = np.broadcast_to(np.asarray(weight, dtype=float), (m,)).copy()
    # np.all / np.any as their ufunc reductions, without the Python wrappers
    if not np.logical_and.reduce(np.isfinite(w)) or np.logical_or.reduce(w < 0.0):
        raise ValueError(f"weights must be finite and >= 0, got {weight!r}")
    return w


class ReferenceTask:
    """Eq. 10: ||dq - dq_ref||^2 with dq_ref = q_ref - q (rad), optionally clipped per joint.

    ``max_step`` (rad, scalar or per joint) clips dq_ref to a box so a far target pulls with a
    bounded, straight-line-direction increment instead of the full error.
    """

    def __init__(self, target_q: np.ndarray, weight: float | np.ndarray = 1.0,
                 max_step: float | np.ndarray | None = None) -> None:
        self.target_q = np.asarray(target_q, dtype=float)
        self.weight = weight
        self.max_step = max_step

    def reference(self, ctx: FormContext) -> np.ndarray:
        """dq_ref (n,) for the current form: (q_ref - q), clipped to +/- max_step."""
        if self.target_q.shape != ctx.q.shape:
            raise ValueError(f"target has shape {self.target_q.shape}, form has {ctx.q.shape}")
        dq = self.target_q - ctx.q
        if self.max_step is not None:
            m = np.asarray(self.max_step, dtype=float)
            dq = np.clip(dq, -m, m)
        return dq

    def objective(self, ctx: FormContext) -> Objective:
        """A = [0 | I], b = dq_ref."""
        return Objective(A=ctx.lift(np.eye(ctx.n)), b=self.reference(ctx),
                         weight=_weights(self.weight, ctx.n))


class ClosureTask:
    """Eq. 11-12: (J dq - dx)^T W1 (J dq - dx), the SR-inverse closure of the ring.

    J = d(end-effector pose)/dq (3 x n: x, y in m, heading in rad), dx = x_base - x_end =
    -closure_residual(q). ``weight`` is W1 (scalar or per row [x, y, heading]); the damping
    part of the SR-inverse (W2) is :class:`DampingTask`.
    """

    def __init__(self, weight: float | np.ndarray = 1e6) -> None:
        self.weight = weight

    def objective(self, ctx: FormContext) -> Objective:
        """A = [0 | J], b = -closure residual."""
        J = ctx.model.closure_jacobian(ctx.q, ctx.kin)
        r = ctx.model.closure_residual(ctx.q)
        return Objective(A=ctx.lift(J), b=-r, weight=_weights(self.weight, 3))


class DampingTask:
    """dx^T W2 dx over all ``ctx.nv`` variables (SR-inverse damping, Eq. 11; W2 = 1e2 I)."""

    def __init__(self, weight: float | np.ndarray = 1e2) -> None:
        self.weight = weight

    def objective(self, ctx: FormContext) -> Objective:
        """A = I (nv x nv), b = 0."""
        return Objective(A=np.eye(ctx.nv), b=np.zeros(ctx.nv),
                         weight=_weights(self.weight, ctx.nv))
