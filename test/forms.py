"""Test helper: random closed forms (octagon perturbed, projected onto ring closure)."""

from __future__ import annotations

import numpy as np

from halo_ros.core.model import RobotModel


def project_closed(model: RobotModel, q: np.ndarray, iters: int = 20, tol: float = 1e-12
                   ) -> np.ndarray:
    """Gauss-Newton (minimum-norm steps) on ``model.closure_residual`` from ``q``."""
    q = np.asarray(q, dtype=float).copy()
    for _ in range(iters):
        r = model.closure_residual(q)
        if np.linalg.norm(r) < tol:
            break
        J = model.closure_jacobian(q)
        q -= np.linalg.lstsq(J, r, rcond=None)[0]
    return q


def random_closed_form(model: RobotModel, rng: np.random.Generator, scale: float = 0.35
                       ) -> np.ndarray:
    """A closed form (|residual| < 1e-10) inside the joint range, near the regular polygon."""
    for _ in range(100):
        q = project_closed(model, model.regular_polygon() + rng.uniform(-scale, scale, model.n))
        inside = np.all(q > model.joint_min) and np.all(q < model.joint_max)
        if inside and np.linalg.norm(model.closure_residual(q)) < 1e-10:
            return q
    raise RuntimeError("no closed form found")
