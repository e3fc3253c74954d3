"""QP tasks and limits (Eq. 10-19): values, Jacobians vs finite differences, both layouts, OSQP."""

import numpy as np
import pytest

from halo_ros.core.config import RobotParams
from halo_ros.core.model import RobotModel
from halo_ros.planning.qp.context import FormContext
from halo_ros.planning.qp.core import QPSolver
from halo_ros.planning.qp.limits import (
    JointLimit,
    ManipulabilityLimit,
    SelfCollisionLimit,
    circle_distances,
    velocity_damper,
)
from halo_ros.planning.qp.tasks import ClosureTask, DampingTask, ReferenceTask

HALF_PI = np.pi / 2


@pytest.fixture(scope="module")
def model():
    return RobotModel(RobotParams())


def closed(model, q, iters=30):
    """Min-norm Gauss-Newton onto the closed ring (test-local, independent of the planner)."""
    q = np.array(q, dtype=float)
    for _ in range(iters):
        r = model.closure_residual(q)
        if np.linalg.norm(r) < 1e-12:
            break
        q -= np.linalg.pinv(model.closure_jacobian(q)) @ r
    return q


def contexts(model, q):
    """The same form in the planner (8-var) and form-optimizer (11-var) layouts."""
    return [FormContext(model, q), FormContext(model, q, pose=np.array([0.3, -0.2, 0.7]))]


def test_reference_task_clips_and_lifts(model):
    q = model.regular_polygon()
    target = q + np.array([0.3, -0.01, 0.0, 0.02, -0.5, 0.0, 0.0, 0.1])
    for ctx in contexts(model, q):
        obj = ReferenceTask(target, weight=2.0, max_step=0.05).objective(ctx)
        assert obj.A.shape == (8, ctx.nv)
        np.testing.assert_allclose(obj.b, [0.05, -0.01, 0.0, 0.02, -0.05, 0.0, 0.0, 0.05])
        np.testing.assert_allclose(obj.A[:, ctx.joints], np.eye(8))
        assert np.all(obj.A[:, :ctx.nv - 8] == 0.0)
        np.testing.assert_allclose(obj.weight, 2.0)
    with pytest.raises(ValueError):
        ReferenceTask(np.zeros(7)).objective(FormContext(model, q))
    with pytest.raises(ValueError):
        ReferenceTask(target, weight=-1.0).objective(FormContext(model, q))


def test_closure_task_is_sr_inverse_and_converges(model):
    """Closure + damping alone is Gauss-Newton with the SR-inverse: residual shrinks fast."""
    rng = np.random.default_rng(3)
    q = model.regular_polygon() + rng.uniform(-0.1, 0.1, 8)
    for ctx in contexts(model, q):
        solver = QPSolver(ctx.nv)
        r0 = np.linalg.norm(model.closure_residual(ctx.q))
        obj = ClosureTask(1e6).objective(ctx)
        np.testing.assert_allclose(obj.b, -model.closure_residual(ctx.q))
        np.testing.assert_allclose(obj.A[:, ctx.joints], model.closure_jacobian(ctx.q))
        # Closed-form SR-inverse solution of Eq. 11 equals the QP's.
        J = obj.A
        dx_sr = np.linalg.solve(1e6 * J.T @ J + 1e2 * np.eye(ctx.nv), 1e6 * J.T @ obj.b)
        sol = solver.solve([ClosureTask(1e6), DampingTask(1e2)], [], ctx)
        assert sol.ok
        np.testing.assert_allclose(sol.dx, dx_sr, atol=1e-6)
        if ctx.with_pose:
            np.testing.assert_allclose(sol.dx[:3], 0.0, atol=1e-9)  # base pose not involved
        residuals = []
        for _ in range(4):
            sol = solver.solve([ClosureTask(1e6), DampingTask(1e2)], [], ctx)
            ctx = ctx.step(sol.dx)
            residuals.append(np.linalg.norm(model.closure_residual(ctx.q)))
        assert r0 > 1e-2 and residuals[0] < 0.05 * r0 and residuals[-1] < 1e-6
        assert solver.setups == 1


def test_damping_task_spans_all_variables(model):
    for ctx in contexts(model, model.regular_polygon()):
        obj = DampingTask(1e2).objective(ctx)
        P, c = obj.hessian_gradient()
        np.testing.assert_allclose(P, 2e2 * np.eye(ctx.nv))
        np.testing.assert_allclose(c, 0.0)


def test_velocity_damper_shape():
    lo = velocity_damper(np.array([0.5, 0.2, 0.15, 0.1, 0.05, -1.0]), 0.2, 0.1, 0.01)
    np.testing.assert_allclose(lo, [-np.inf, -np.inf, -0.005, 0.0, 0.005, 0.01])  # capped
    with pytest.raises(ValueError):
        velocity_damper(np.zeros(1), 0.1, 0.1, 1.0)


def test_joint_limit_damper_eq_13_15(model):
    lim = JointLimit(dq_max=0.05, q_i=0.2, q_s=0.02)
    q = np.array([0.0, HALF_PI - 0.5, HALF_PI - 0.11, HALF_PI - 0.02, HALF_PI + 0.1,
                  -HALF_PI + 0.11, -HALF_PI + 0.02, -HALF_PI - 0.1])
    for ctx in contexts(model, q):
        con = lim.constraint(ctx)
        assert con.G.shape == (8, ctx.nv)
        f = (0.11 - 0.02) / (0.2 - 0.02)
        g = (-0.1 - 0.02) / (0.2 - 0.02)  # beyond the range end: the bound pushes back
        np.testing.assert_allclose(con.upper, [0.05, 0.05, 0.05 * f, 0.0, 0.05 * g, 0.05, 0.05,
                                               0.05], atol=1e-15)
        np.testing.assert_allclose(con.lower, [-0.05, -0.05, -0.05, -0.05, -0.05, -0.05 * f,
                                               0.0, -0.05 * g], atol=1e-15)
        assert np.all(con.lower <= con.upper)


def test_circle_distances_and_gradient(model):
    dq = np.array([0.4, 0.3, -0.2, 0.1, 0.3, -0.1, 0.0, 0.2])
    q = closed(model, model.regular_polygon() + dq)
    pairs = model.collision_pairs()
    assert len(pairs) == 12 and (0, 1) not in pairs and (0, 2) not in pairs and (0, 3) in pairs
    assert (0, 6) not in pairs and (0, 7) not in pairs and (0, 5) in pairs  # ring neighbours
    d, grad = circle_distances(model, q, pairs)
    c, r = model.collision_circles(q)
    for k, (i, j) in enumerate(pairs):
        assert d[k] == pytest.approx(np.linalg.norm(c[i] - c[j]) - r[i] - r[j], abs=1e-12)
    eps = 1e-6
    fd = np.stack([(circle_distances(model, q + eps * e, pairs)[0]
                    - circle_distances(model, q - eps * e, pairs)[0]) / (2 * eps)
                   for e in np.eye(8)], axis=1)
    np.testing.assert_allclose(grad, fd, atol=1e-7)


def test_self_collision_rows_fixed_and_damped(model):
    lim = SelfCollisionLimit(d_i=0.5, d_s=0.03, xi_d=0.01)
    octagon = model.regular_polygon()
    squeezed = np.array([HALF_PI, 0, 0, HALF_PI, HALF_PI, 0, 0, HALF_PI])  # 1 x 3 links rectangle
    for q in (octagon, squeezed):
        d, _ = circle_distances(model, q, lim.pairs(model))
        for ctx in contexts(model, q):
            con = lim.constraint(ctx)
            assert con.G.shape == (12, ctx.nv)
            active = d < 0.5
            np.testing.assert_allclose(con.lower[active],
                                       -0.01 * (d[active] - 0.03) / (0.5 - 0.03))
            assert np.all(np.isneginf(con.lower[~active])) and np.all(np.isposinf(con.upper))
    d_sq, _ = circle_distances(model, squeezed, lim.pairs(model))
    assert np.any(d_sq < 0.5) and np.any(d_sq >= 0.5)  # the squeezed form has both kinds of row


def test_manipulability_limit_row(model):
    q = model.regular_polygon()
    w = model.manipulability(q)
    grad = model.manipulability_gradient(q + 0.1)
    for ctx in contexts(model, q + 0.1):
        con = ManipulabilityLimit(w_i=10.0, w_s=0.4, xi_w=0.02).constraint(ctx)  # active
        assert con.G.shape == (1, ctx.nv)
        np.testing.assert_allclose(con.G[0, ctx.joints], grad)
        wq = model.manipulability(q + 0.1)
        assert con.lower[0] == pytest.approx(-0.02 * (wq - 0.4) / (10.0 - 0.4))
    inactive = ManipulabilityLimit(w_i=w - 0.1, w_s=0.4, xi_w=0.02).constraint(
        FormContext(model, q))
    assert np.isneginf(inactive.lower[0]) and np.all(inactive.G == 0.0)  # gradient skipped


@pytest.mark.parametrize("with_w", [True, False])
def test_qp_keeps_dampers_and_fixed_sparsity(model, with_w):
    """Pull towards a folded form at the joint ends (w = 0, circles 4.4 cm apart): the dampers
    hold the range, d >= d_s and w >= w_s; the sparsity never changes (one OSQP setup).
    Without the manipulability limit the collision damper is the one that binds."""
    q0 = model.regular_polygon()
    target = HALF_PI * np.array([1.0, 1.0, 1.0, -1.0, 1.0, 1.0, 1.0, -1.0])
    d_s, w_s = 0.1, 0.5
    limits = [JointLimit(0.05, 0.15, 0.02), SelfCollisionLimit(0.2, d_s, 0.01)]
    if with_w:
        limits.append(ManipulabilityLimit(0.7, w_s, 0.01))
    solver = QPSolver(8)
    ctx = FormContext(model, q0)
    d_min, w_min, q_abs = np.inf, np.inf, 0.0
    pairs = model.collision_pairs()
    for _ in range(200):
        sol = solver.solve([ReferenceTask(target, 1e4, max_step=0.045), ClosureTask(1e6),
                            DampingTask(1e2)], limits, ctx)
        assert sol.ok, sol.status
        assert np.max(np.abs(sol.dx)) <= 0.05 + 1e-6
        ctx = ctx.step(sol.dx)
        d_min = min(d_min, circle_distances(model, ctx.q, pairs)[0].min())
        w_min = min(w_min, model.manipulability(ctx.q))
        q_abs = max(q_abs, np.max(np.abs(ctx.q)))
    assert circle_distances(model, target, pairs)[0].min() < d_s
    assert model.manipulability(target) < 1e-6
    assert q_abs <= HALF_PI
    assert solver.setups == 1
    if with_w:
        assert w_s - 5e-3 <= w_min < w_s + 0.05  # it pressed against the manipulability floor
        assert d_min >= d_s
    else:
        assert d_s - 2e-3 <= d_min < d_s + 0.01  # linearised damper: within 2 mm of d_s
