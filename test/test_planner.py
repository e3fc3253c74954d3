"""Transformation planner core: form checks, projection, key forms, every planned step validated."""

import itertools
import math

import numpy as np
import pytest

from halo_ros.core.config import ConfigError, load_config
from halo_ros.core.model import RobotModel
from halo_ros.planning.planner import (
    ClosureError,
    PlannerParams,
    TransformationPlanner,
    form_metrics,
    key_forms,
    plan,
    project_to_closed,
    validate_form,
)
from halo_ros.planning.qp.limits import circle_distances

HALF_PI = math.pi / 2
# Straight-line interpolation from A to B dips to w = 0.472 (< w_s = 0.5); both ends have w = 0.6.
HARD_A = [1.45, 0.865, 0.281, 0.87, 1.45, 1.406, -1.45, 1.412]
HARD_B = [1.45, 1.407, -1.45, 1.411, 1.45, 0.866, 0.281, 0.869]
FOLDED = HALF_PI * np.array([1, 1, 1, -1, 1, 1, 1, -1])  # closed, w = 0, circles 4.4 cm apart


@pytest.fixture(scope="module")
def config(request):
    from pathlib import Path

    return load_config(Path(__file__).resolve().parent.parent / "config" / "halo.yaml")


@pytest.fixture(scope="module")
def model(config):
    return RobotModel(config.robot)


@pytest.fixture(scope="module")
def params(config):
    return PlannerParams.from_mapping(config.node_params("transformation_planner"))


def assert_path_valid(model, planner, forms):
    """Every consecutive pair of commanded forms: closed, in range, d >= d_s, w >= w_s, speed."""
    p = planner.params
    pairs = model.collision_pairs()
    step_max = model.params.servo_speed / p.rate_hz
    for k, q in enumerate(forms[1:], start=1):
        r = model.closure_residual(q)
        assert math.hypot(r[0], r[1]) < 1e-3 and abs(r[2]) < 1e-3, f"step {k}: not closed {r}"
        assert math.hypot(r[0], r[1]) < 1e-8 and abs(r[2]) < 1e-8  # what the retraction gives
        assert np.all(q >= model.joint_min) and np.all(q <= model.joint_max), f"step {k}: range"
        d, _ = circle_distances(model, q, pairs)
        assert np.all(d >= p.d_s), f"step {k}: circles {d.min():.4f} m apart"
        assert model.manipulability(q) >= p.w_s, f"step {k}: w {model.manipulability(q):.4f}"
        assert np.max(np.abs(q - forms[k - 1])) <= step_max + 1e-12, f"step {k}: too fast"


# ------------------------------------------------------------------- checks and helpers
def test_validate_form_reasons(model):
    assert validate_form(model, model.regular_polygon()) == []
    assert "expected 8" in validate_form(model, np.zeros(7))[0]
    assert "non-finite" in validate_form(model, np.full(8, np.nan))[0]
    assert "not a list" in validate_form(model, ["a"] * 8)[0]
    out = model.regular_polygon().copy()
    out[2] = 1.7
    reasons = validate_form(model, out)
    assert any("joint3 = 1.7000" in r for r in reasons) and any("not closed" in r for r in reasons)
    unclosed = model.regular_polygon() + np.array([0.01, 0, 0, 0, 0, 0, 0, 0])
    assert any("not closed" in r for r in validate_form(model, unclosed))
    assert validate_form(model, unclosed, closure_tol_m=0.1, closure_tol_rad=0.1) == []
    folded = validate_form(model, FOLDED, d_s=0.05, w_s=0.5)
    assert any("self-collision" in r and "0.04" in r for r in folded)
    assert any("near-singular" in r for r in folded)
    assert validate_form(model, model.regular_polygon(), joint_margin=0.8)  # margin shrinks range


def test_form_metrics_of_octagon(model):
    m = form_metrics(model, model.regular_polygon())
    assert m.closure_position < 1e-12 and m.closure_heading < 1e-12
    assert m.joint_margin == pytest.approx(math.pi / 4)
    # Links 1 and 4: rotor centres 3 sides apart on the octagon's circumcircle (R = 0.3 / sin 22.5°
    # about the centre, the rotors on the inscribed circle r = 0.3 / tan 22.5°).
    r_in = 0.3 / math.tan(math.pi / 8)
    expected = 2 * r_in * math.sin(3 * math.pi / 8) - 0.38
    assert m.min_distance == pytest.approx(expected, abs=1e-9)
    assert m.manipulability == pytest.approx(model.manipulability(model.regular_polygon()))


def test_project_to_closed(model):
    rng = np.random.default_rng(7)
    for _ in range(10):
        q0 = model.regular_polygon() + rng.uniform(-0.05, 0.05, 8)
        q = project_to_closed(model, q0)
        assert np.max(np.abs(model.closure_residual(q))) <= 1e-10
        # Min-norm: the correction is orthogonal to the closure manifold's tangent at q.
        J = model.closure_jacobian(q)
        tangent = np.eye(8) - np.linalg.pinv(J) @ J
        assert np.linalg.norm(tangent @ (q0 - q)) < 0.05 * np.linalg.norm(q0 - q) + 1e-9
    with pytest.raises(ClosureError):
        project_to_closed(model, np.zeros(8), max_iter=1)


def test_params_from_config_are_checked(params):
    assert params.rate_hz == 20.0 and params.closure_weight == 1e6 and params.damping_weight == 1e2
    with pytest.raises(ConfigError, match="d_i"):
        PlannerParams.from_mapping({"d_i": 0.01})
    with pytest.raises(ConfigError, match="transformation_planner.w_s: must be a number"):
        PlannerParams.from_mapping({"w_s": "0.5"})
    with pytest.raises(ConfigError, match="transformation_planner.rate_hz: must be finite"):
        PlannerParams.from_mapping({"rate_hz": math.nan})


def test_key_forms_in_config(config, model, params):
    forms = key_forms(config)
    assert len(forms) >= 4
    assert forms[0][0] == forms[-1][0] and np.array_equal(forms[0][1], forms[-1][1])
    planner = TransformationPlanner(model, params)
    for name, q in forms:
        assert np.max(np.abs(model.closure_residual(q))) < 1e-9, name
        assert planner.check_target(q) == [], name  # valid inside the dampers' envelope
        m = form_metrics(model, q)
        assert m.joint_margin > 0.3 and m.min_distance > 0.5 and m.manipulability > 1.0, name
    assert len({tuple(q) for _, q in forms}) >= 3  # really different forms


# ------------------------------------------------------------------------------ planning
def test_sequence_through_key_forms(config, model, params):
    """Octagon -> oval -> bean -> octagon: every published step checked, one OSQP setup."""
    planner = TransformationPlanner(model, params)
    forms = [q for _, q in key_forms(config)]
    for start, goal in itertools.pairwise(forms):
        res = plan(planner, start, goal, max_steps=1000)
        assert res.refused == []
        assert res.reached, res.results[-1]
        bound = planner.step_bound(start, goal)  # straight-line servo time + 2 s
        assert res.steps <= bound, (res.steps, bound)
        assert np.max(np.abs(res.forms[-1] - goal)) < 1e-3
        assert res.results[-1].joint_error < 1e-3 and res.results[-1].state == "reached"
        assert_path_valid(model, planner, res.forms)
        # The move really used the servo budget (not a crawl): >= 80 % of it on some step.
        steps = np.max(np.abs(np.diff(res.forms, axis=0)), axis=1)
        assert steps.max() >= 0.8 * model.params.servo_speed / params.rate_hz
    assert planner.solver.setups == 1


def test_hard_target_detours_around_singular_forms(model, params):
    """The straight line from A to B passes w < w_s; the plan keeps w >= w_s and gets there."""
    a = project_to_closed(model, np.array(HARD_A))
    b = project_to_closed(model, np.array(HARD_B))
    line = [project_to_closed(model, (1 - t) * a + t * b) for t in np.linspace(0, 1, 41)]
    assert min(model.manipulability(q) for q in line) < params.w_s - 0.02
    planner = TransformationPlanner(model, params)
    assert planner.check_target(a) == [] and planner.check_target(b) == []
    res = plan(planner, a, b, max_steps=1000)
    assert_path_valid(model, planner, res.forms)
    w_path = [model.manipulability(q) for q in res.forms]
    assert min(w_path) < params.w_i  # the damper was engaged on the way
    final_error = float(np.max(np.abs(res.forms[-1] - b)))
    assert res.reached == (final_error < params.reach_tolerance)  # the report is honest
    assert res.reached and res.steps <= 2 * planner.step_bound(a, b)
    assert planner.solver.setups == 1


def test_stall_is_reported_not_reached(model, params):
    """With stall detection set to demand 10 rad of progress, the planner stops and says so."""
    planner = TransformationPlanner(model, PlannerParams(stall_steps=3, stall_progress=10.0))
    oval = np.array([1.2, HALF_PI - 1.2, HALF_PI - 1.2, 1.2] * 2)
    res = plan(planner, model.regular_polygon(), oval, max_steps=100)
    assert not res.reached and res.results[-1].state == "stalled" and res.steps == 4
    assert planner.step().moved is False  # holds its form once stalled


def test_refused_targets_keep_the_form(model, params):
    planner = TransformationPlanner(model, params)
    planner.reset(model.regular_polygon())
    bad = {
        "length": np.zeros(7),
        "range": np.array([1.56, 1.2, 0.4, 0.4, 1.2, 1.2, 0.4, 0.4]),  # within q_s of the end
        "closure": model.regular_polygon() + np.array([0.05, 0, 0, 0, 0, 0, 0, 0]),
        "collision+w": FOLDED,
    }
    for name, q in bad.items():
        reasons = planner.set_target(q)
        assert reasons, name
        assert planner.target is None and planner.state == "idle", name
        res = planner.step()
        assert not res.moved and np.array_equal(res.q, model.regular_polygon()), name
    assert any("outside" in r for r in planner.set_target(bad["range"]))


def test_step_problems_catch_servo_jumps(model, params):
    planner = TransformationPlanner(model, params)
    q = model.regular_polygon()
    oval = np.array([1.2, HALF_PI - 1.2, HALF_PI - 1.2, 1.2] * 2)
    assert planner.step_problems(q, q) == []
    assert any("servo limit" in r for r in planner.step_problems(q, oval))
    assert planner.step_max == pytest.approx(model.params.servo_speed / params.rate_hz)


def test_recovers_from_a_start_outside_the_range(model, params):
    """A measured start with four joints 0.03 rad beyond the range end (a closed square with
    zig-zag corners): the dampers push it back in, it never gets further out, and from the first
    in-range step on the path is fully valid."""
    start = np.array([HALF_PI + 0.03, -0.03] * 4)
    assert np.max(np.abs(model.closure_residual(start))) < 1e-12
    planner = TransformationPlanner(model, params)
    res = plan(planner, start, model.regular_polygon(), max_steps=500)
    assert res.reached
    over = [max(0.0, float(np.max(np.abs(q))) - HALF_PI) for q in res.forms]
    assert all(b <= a + 1e-12 for a, b in itertools.pairwise(over))  # never further out
    inside = next(k for k, v in enumerate(over) if v == 0.0)
    assert inside <= 3
    assert_path_valid(model, planner, res.forms[inside:])
