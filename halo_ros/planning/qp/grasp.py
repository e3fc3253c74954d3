"""The form optimizer's own QP parts (paper Sec. IV-B): the CoG task and the contact limit.

Both work only in the 11-variable layout of Eq. 24, dx = [dq_x, dq_y, dq_psi, dq_1..dq_n]
(``FormContext`` with a base pose [x, y, psi] in the object frame). The object frame is the planar
frame of the outline (m, rad). The other tasks and limits of Eq. 28 (closure, damping, joint
range, self-collision, manipulability) are the planner's, from :mod:`halo_ros.planning.qp.tasks` and
:mod:`halo_ros.planning.qp.limits`.
"""

from __future__ import annotations

import numpy as np

from halo_ros.core.geometry import Polygon, SignedDistance
from halo_ros.planning.qp.context import FormContext
from halo_ros.planning.qp.core import INF, Constraint, Objective
from halo_ros.planning.qp.limits import velocity_damper


def _require_pose(ctx: FormContext, what: str) -> None:
    if not ctx.with_pose:
        raise ValueError(f"{what} needs the 11-variable layout (FormContext with a base pose)")


class CoGTask:
    """Eq. 25: (J_CoG dq~ - dx_CoG)^T W3 (J_CoG dq~ - dx_CoG) in the object frame.

    J_CoG (2 x 11) is the generalized Jacobian of the robot CoG (``RobotModel.cog_world``),
    dx_CoG = target - CoG (m), clipped to ``max_step`` m in norm so a far target pulls with a
    bounded step (None: the full error).
    """

    def __init__(self, target: np.ndarray, weight: float = 1e4,
                 max_step: float | None = None) -> None:
        self.target = np.asarray(target, dtype=float).reshape(2)
        if not np.all(np.isfinite(self.target)):
            raise ValueError(f"CoG target must be finite, got {self.target}")
        if not (np.isfinite(weight) and weight >= 0.0):
            raise ValueError(f"weight must be finite and >= 0, got {weight!r}")
        self.weight = float(weight)
        self.max_step = max_step

    def error(self, ctx: FormContext) -> tuple[np.ndarray, np.ndarray]:
        """(target - CoG) (2,) in m, unclipped, and J_CoG (2, 11)."""
        _require_pose(ctx, "CoGTask")
        c, J = ctx.model.cog_world(ctx.qt)
        return self.target - c, J

    def objective(self, ctx: FormContext) -> Objective:
        """A = J_CoG, b = dx_CoG (clipped)."""
        e, J = self.error(ctx)
        norm = float(np.linalg.norm(e))
        if self.max_step is not None and norm > self.max_step:
            e = e * (self.max_step / norm)
        return Objective(A=J, b=e, weight=np.full(2, self.weight))


def contact_lower_bound(d: np.ndarray, d_i: float, d_s: float, xi: float, alpha: float
                        ) -> np.ndarray:
    """Eq. 27: lower bound on dd (m per step) for signed distances d (m, positive inside).

    - d < d_s (outside, or inside by less than the margin): alpha > 0, the point must move in;
    - d_s <= d < d_i: the velocity damper -xi (d - d_s) / (d_i - d_s) (0 at d_s);
    - d >= d_i: no constraint (-inf).
    The paper writes the damper case as the open interval d_s < d < d_i; at d = d_s both forms
    give 0 for the damper, and we take the damper there (the point may stay, not must move).
    """
    d = np.asarray(d, dtype=float)
    damper = velocity_damper(d, d_i, d_s, xi)
    return np.where(d < d_s, alpha, damper)


class ContactLimit:
    """Eq. 26-27: every gripper point over the object, as one row per gripper.

    dd_j = n_j^T J_pj dq~ (Eq. 26; the object is fixed, J_p2 = 0), with d_j the signed distance of
    gripper j to the outline and n_j its unit inward normal (:meth:`Polygon.signed_distance`),
    J_pj the gripper's generalized Jacobian (2 x 11) in the object frame. Rows with d_j >= d_i are
    inactive (-inf). ``d_i``, ``d_s`` m; ``xi``, ``alpha`` m per step.
    """

    #: Relaxation levels of the rows of grippers inside by less than d_s (the alpha case):
    #: 0 = Eq. 27 (dd >= alpha), 1 = dd >= 0 (no worse), 2 = no constraint.
    STRICT, NO_WORSE, FREE = 0, 1, 2

    def __init__(self, polygon: Polygon, d_i: float, d_s: float, xi: float, alpha: float) -> None:
        if not d_i > d_s:
            raise ValueError(f"d_i ({d_i}) must exceed d_s ({d_s})")
        if not alpha > 0.0 or not xi >= 0.0:
            raise ValueError(f"alpha must be > 0 and xi >= 0, got alpha={alpha}, xi={xi}")
        self.polygon = polygon
        self.d_i, self.d_s, self.xi, self.alpha = float(d_i), float(d_s), float(xi), float(alpha)
        self.relax = self.STRICT

    def distances(self, ctx: FormContext) -> tuple[SignedDistance, np.ndarray, np.ndarray]:
        """Signed distances of the grippers, their object-frame points (g, 2) and Jacobians
        (g, 2, 11)."""
        _require_pose(ctx, "ContactLimit")
        m = ctx.model
        pts, J = m.points_and_jacobians(ctx.q, m.gripper_links, m.gripper_offsets, ctx.kin)
        pts_w, J_w = m.world_jacobians(ctx.qt, pts, J)
        return self.polygon.signed_distance(pts_w), pts_w, J_w

    def constraint(self, ctx: FormContext) -> Constraint:
        """One row per gripper: n^T J_p dq~ >= Eq. 27 bound."""
        sd, _, J_w = self.distances(ctx)
        G = np.einsum("ga,gan->gn", sd.normal, J_w)
        lo = contact_lower_bound(sd.d, self.d_i, self.d_s, self.xi, self.alpha)
        if self.relax != self.STRICT:
            lo = np.where(sd.d < self.d_s, 0.0 if self.relax == self.NO_WORSE else -INF, lo)
        return Constraint(G=G, lower=lo, upper=np.full(len(lo), INF), name="contact")


class ContactPullTask:
    """Soft form of Eq. 27's alpha case, for the fallback step when the hard rows conflict.

    One row per gripper: (n^T J_p dq~ - alpha)^2 * weight for grippers inside by less than d_s,
    weight 0 for the others (the row count stays fixed).
    """

    def __init__(self, contact: ContactLimit, weight: float) -> None:
        self.contact = contact
        self.weight = float(weight)

    def objective(self, ctx: FormContext) -> Objective:
        """A = n^T J_p (g x 11), b = alpha, weight where d < d_s."""
        sd, _, J_w = self.contact.distances(ctx)
        A = np.einsum("ga,gan->gn", sd.normal, J_w)
        w = np.where(sd.d < self.contact.d_s, self.weight, 0.0)
        return Objective(A=A, b=np.full(len(sd.d), self.contact.alpha), weight=w)
