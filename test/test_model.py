"""Robot model: Jacobians vs central differences, closure, allocation rank, w, inertia."""

import math

import numpy as np
import pytest

from halo_ros.core.config import RobotParams
from halo_ros.core.model import RobotModel

EPS = 1e-6


def central_diff(f, x, eps=EPS):
    """Central finite-difference Jacobian of f at x: (..., len(x))."""
    cols = []
    for j in range(len(x)):
        d = np.zeros_like(x)
        d[j] = eps
        cols.append((np.asarray(f(x + d)) - np.asarray(f(x - d))) / (2 * eps))
    return np.stack(cols, axis=-1)


def rel_err(a, b):
    return np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-12)


@pytest.fixture
def model():
    return RobotModel(RobotParams())


@pytest.fixture(params=range(5))
def form(request, model):
    """Random forms around the octagon (not necessarily closed: Jacobians hold anywhere)."""
    rng = np.random.default_rng(request.param)
    return model.regular_polygon() + rng.uniform(-0.4, 0.4, model.n)


def test_closure_jacobian(model, form):
    J = model.closure_jacobian(form)
    assert rel_err(J, central_diff(model.closure_residual, form)) < 1e-6


def test_point_jacobian_every_link(model, form):
    for link in range(model.n):
        for s in (0.0, 0.17, 0.6):
            J = model.point_jacobian(form, link, s)
            fd = central_diff(lambda q, k=link, o=s: model.point(q, k, o), form)
            assert rel_err(J, fd) < 1e-6, (link, s)


def test_cog_jacobian(model, form):
    fd = central_diff(lambda q: model.cog(q)[:2], form)
    assert rel_err(model.cog_jacobian(form), fd) < 1e-6


def test_generalized_jacobians(model, form):
    qt = np.concatenate([[0.3, -0.2, 0.7], form])
    fd = central_diff(lambda x: model.cog_world(x)[0], qt)
    assert rel_err(model.cog_world(qt)[1], fd) < 1e-6

    def grippers(x):
        return model.to_world(x[:3], model.gripper_points(x[3:]))

    pts, J = model.points_and_jacobians(form, model.gripper_links, model.gripper_offsets)
    _, Jw = model.world_jacobians(qt, pts, J)
    assert rel_err(Jw, central_diff(grippers, qt)) < 1e-6


def test_allocation_derivative_and_manipulability_gradient(model, form):
    fd = central_diff(model.allocation_matrix, form)  # (6, n, nq)
    assert rel_err(np.transpose(model.allocation_matrix_derivative(form), (1, 2, 0)), fd) < 1e-6
    g = model.manipulability_gradient(form)
    assert rel_err(g, central_diff(model.manipulability, form)) < 1e-6


def test_regular_octagon_closes(model):
    q = model.regular_polygon()
    assert np.max(np.abs(model.closure_residual(q))) < 1e-12
    k = model.kinematics(q)
    assert np.linalg.norm(k.joints[-1]) < 1e-12


def _independent_octagon_Q(kappa, axis):
    """Octagon allocation built from geometry alone (no model code)."""
    L, beta, R = 0.6, math.radians(20), 0.6 / (2 * math.sin(math.pi / 8))
    apothem = R * math.cos(math.pi / 8)
    cols = []
    for i in range(8):
        h = i * math.pi / 4  # heading of link i+1
        # midpoint of link i+1: the octagon centre is at apothem along the inward normal
        e = np.array([math.cos(h), math.sin(h), 0.0])
        inward = np.array([-math.sin(h), math.cos(h), 0.0])
        p = -apothem * inward  # from the centre (= CoG) to the midpoint
        s = 1 if i % 2 == 0 else -1
        horiz = e if axis == "lateral" else -inward
        x = math.cos(beta) * np.array([0, 0, 1.0]) + math.sin(beta) * s * horiz
        cols.append(np.concatenate([x, np.cross(p, x) + kappa * s * x]))
    assert L > 0
    return np.array(cols).T


def test_octagon_rank_and_manipulability():
    for kappa in (0.0, 0.016):
        m = RobotModel(RobotParams(kappa=kappa))
        Q = m.allocation_matrix(m.regular_polygon())
        assert np.linalg.matrix_rank(Q) == 6
        Qi = _independent_octagon_Q(kappa, "lateral")
        assert np.max(np.abs(Q - Qi)) < 1e-12
        w_ind = math.sqrt(np.linalg.det(Qi @ Qi.T))
        assert abs(m.manipulability(m.regular_polygon()) - w_ind) < 1e-6
    w0 = RobotModel(RobotParams(kappa=0.0)).manipulability(np.full(8, math.pi / 4))
    assert w0 == pytest.approx(1.61, abs=0.01)  # the regular octagon, lateral tilt, kappa = 0


def test_longitudinal_tilt_is_singular():
    m = RobotModel(RobotParams(kappa=0.0, tilt_axis="longitudinal"))
    Q = m.allocation_matrix(m.regular_polygon())
    assert np.max(np.abs(Q - _independent_octagon_Q(0.0, "longitudinal"))) < 1e-12
    assert np.linalg.matrix_rank(Q, tol=1e-9) == 5
    assert m.manipulability(m.regular_polygon()) < 1e-6


def test_octagon_inertia_analytic(model):
    """Thin rods of mass m, length L on an octagon of apothem a: Izz = n m (L^2/12 + a^2)."""
    n, m, L = 8, 0.85, 0.6
    a = L / (2 * math.tan(math.pi / n))
    izz = n * m * (L**2 / 12 + a**2)
    inertia = model.inertia(model.regular_polygon())
    assert inertia[2, 2] == pytest.approx(izz, rel=1e-12)
    assert inertia[0, 0] == pytest.approx(izz / 2, rel=1e-12)  # planar body: Ixx + Iyy = Izz
    assert inertia[1, 1] == pytest.approx(izz / 2, rel=1e-12)
    assert abs(inertia[0, 1]) < 1e-12 and abs(inertia[0, 2]) < 1e-12


def test_cog_of_octagon_is_centre(model):
    q = model.regular_polygon()
    centre = model.kinematics(q).joints[:-1].mean(axis=0)
    assert np.allclose(model.cog(q)[:2], centre, atol=1e-12)
    assert model.mass == pytest.approx(6.8)


def test_update_state_consistent(model, form):
    s = model.update(form)
    assert np.allclose(s.Q @ s.Q_pinv, np.eye(6), atol=1e-9)
    assert s.manipulability == pytest.approx(model.manipulability(form))


def test_update_state_is_exactly_the_single_quantities(model, form):
    """The per-form update shares its intermediates: bit for bit what each function gives."""
    s = model.update(form)
    assert np.array_equal(s.Q, model.allocation_matrix(form))
    assert np.array_equal(s.cog, model.cog(form))
    assert np.array_equal(s.inertia, model.inertia(form))
    assert np.array_equal(s.thrust_directions, model.thrust_directions(form))
    assert s.manipulability == model.manipulability(form)


def test_collision_pairs_skip_neighbours(model):
    pairs = model.collision_pairs()
    assert len(pairs) == 12
    for i, j in pairs:
        assert min(j - i, 8 - (j - i)) >= 3


def test_thrust_directions_alternate(model):
    x = model.thrust_directions(model.regular_polygon())
    assert np.allclose(np.linalg.norm(x, axis=1), 1.0)
    assert np.allclose(x[:, 2], math.cos(math.radians(20)))
    e = model.kinematics(model.regular_polygon()).directions
    along = np.einsum("ij,ij->i", x[:, :2], e)
    assert np.allclose(along, math.sin(math.radians(20)) * np.array([1, -1] * 4))


def test_bad_joint_vector_rejected(model):
    with pytest.raises(ValueError):
        model.kinematics(np.zeros(7))
