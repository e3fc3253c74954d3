"""The per-component float paths of the control cycle give numpy's values bit for bit.

The setpoint limiter, the 3-vector norm, the quaternion normalisation of the target, the
allocation's interior test and saturated flags, the cached feasibility, the joints carried
along their rates, the INS attitude integration and the observer on float lists are written on
Python floats (cheaper than numpy for a few values); each is checked here against the numpy
expression (or the function call) it replaces, on random inputs and on NaN / inf / huge
values and signed zeros. The caches (the form's model on its joints, the target attitude on
its quaternion) are checked to recompute on a change of one ulp.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from halo_ros.core.allocation import BoundedAllocator, _synthetic_q
from halo_ros.core.faults import PENDING_MAX, InertialEstimator, _qmul_exp
from halo_ros.core.flight import (
    FlightController,
    ObserverParams,
    WrenchObserver,
    _unit_quat_floats,
)
from halo_ros.core.flight_core import SetpointLimiter, _carry, _norm
from halo_ros.core.model import RobotModel
from halo_ros.core.rotation import quat_normalize, quat_to_matrix


def _step_numpy(s: SetpointLimiter, now: float) -> tuple[np.ndarray, np.ndarray]:
    """SetpointLimiter.step on numpy arrays (the reference the float version must equal)."""
    def vnorm(x: np.ndarray) -> float:
        return math.sqrt(float(x.dot(x)))

    dt = 0.0 if s._t is None else min(max(now - s._t, 0.0), 0.1)
    s._t = now
    if dt <= 0.0 or (not any(s.velocity.tolist()) and not any(s.goal_velocity.tolist())
                     and np.array_equal(s.goal, s.position)):
        if dt > 0.0:
            s.acceleration = np.zeros(3)
            s.following = False
        return s.position.copy(), s.velocity.copy()
    e = s.goal - s.position
    d = vnorm(e)
    want = s.goal_velocity.copy()
    if d > 0.0:
        want = want + e / d * min(s.speed, s._braking_speed(d, dt), d / dt)
    n = vnorm(want)
    if n > s.speed:
        want *= s.speed / n
    dv = want - s.velocity
    n = vnorm(dv)
    if n > s.accel * dt:
        dv *= s.accel * dt / n
    s.velocity = s.velocity + dv
    gv = vnorm(s.goal_velocity)
    s.following = bool((gv > 0.0 or s.goal_acceleration.any()) and gv < s.speed
                       and d <= s.FOLLOW_DISTANCE
                       and vnorm(s.velocity - s.goal_velocity) <= s.FOLLOW_SPEED)
    if s.following:
        ga = s.goal_acceleration
        n = vnorm(ga)
        s.acceleration = ga * (s.accel / n) if n > s.accel else np.array(ga, dtype=float)
    else:
        s.acceleration = dv / dt
    s.position = s.position + s.velocity * dt
    return s.position.copy(), s.velocity.copy()


def _state(s: SetpointLimiter) -> bytes:
    return b"".join(np.asarray(x, dtype=float).tobytes() for x in
                    (s.position, s.velocity, s.acceleration, [s.following]))


def test_setpoint_limiter_equals_its_numpy_form_bit_for_bit() -> None:
    rng = np.random.default_rng(7)
    a, b = SetpointLimiter(0.5, 1.0), SetpointLimiter(0.5, 1.0)
    t, differed = 0.0, 0
    goal, gv, ga = np.zeros(3), np.zeros(3), np.zeros(3)
    for i in range(4000):
        if i % 400 < 200 and i % 40 == 0:  # steps: a new held goal
            goal, gv, ga = rng.normal(0.0, 0.5, 3), np.zeros(3), np.zeros(3)
        elif i % 400 == 200:  # a goal moving on from the setpoint, accelerating a little
            goal, gv, ga = a.position.copy(), rng.normal(0.0, 0.1, 3), rng.normal(0.0, 0.05, 3)
        elif i % 400 > 200:
            gv = gv + ga * 0.005
            goal = goal + gv * 0.005
        for s in (a, b):
            s.goal, s.goal_velocity, s.goal_acceleration = goal.copy(), gv.copy(), ga.copy()
        t += float(rng.choice([0.005, 0.005, 0.0049, 0.0, 0.02]))
        pa, va = a.step(t)
        pb, vb = _step_numpy(b, t)
        assert pa.tobytes() == pb.tobytes() and va.tobytes() == vb.tobytes(), i
        assert _state(a) == _state(b), i
        differed += int(a.following)
    assert differed > 0  # the following branch ran too


@pytest.mark.parametrize("v", [[3.0, -4.0, 12.0], [1e-200, 2e-200, 0.0], [0.0, -0.0, 0.0],
                               [np.nan, 1.0, 2.0], [1.0, np.inf, 2.0], [1e300, 1.0, 0.0],
                               [-1e151, 0.0, 0.0]])
def test_norm_of_three_values_as_numpy(v: list[float]) -> None:
    x = np.array(v)
    m = float(np.max(np.abs(x)))
    ref = math.nan if np.isnan(x).any() else (math.inf if m > 1e150
                                              else math.sqrt(float(x.dot(x))))
    got = _norm(x)
    assert (math.isnan(got) and math.isnan(ref)) or got == ref


def test_norm_of_three_values_random_bits() -> None:
    rng = np.random.default_rng(3)
    for _ in range(2000):
        x = rng.normal(0.0, 1.0, 3) * 10.0 ** rng.uniform(-6, 6, 3)
        assert _norm(x) == float(np.linalg.norm(x))


def test_target_quaternion_as_quat_normalize() -> None:
    rng = np.random.default_rng(5)
    for _ in range(2000):
        q = rng.normal(0.0, 1.0, 4) * 10.0 ** rng.uniform(-3, 3)
        assert np.array(_unit_quat_floats(q)).tobytes() == quat_normalize(q).tobytes()
    for bad in (np.zeros(4), np.array([np.nan, 0.0, 0.0, 1.0]), np.array([np.inf, 0, 0, 1.0])):
        with pytest.raises(ValueError):
            _unit_quat_floats(bad)
    assert _unit_quat_floats([0, 0, 0, -2]) == [-0.0, -0.0, -0.0, 1.0]  # a list goes through


def test_allocation_interior_test_and_saturated_flags_as_numpy() -> None:
    rng = np.random.default_rng(11)
    alloc = BoundedAllocator(0.5, 9.0)
    fc = FlightController()
    st = fc.model.update(fc.model.regular_polygon())
    tol = 1e-9 * 9.0
    seen = set()
    for i in range(400):
        w = rng.normal(0.0, 1.0, 6) * [3, 3, 10, 0.5, 0.5, 0.2] + [0, 0, 35, 0, 0, 0]
        if i % 50 == 0:
            w[i % 6] = np.nan
        res = alloc.solve(st.Q, w, st.Q_pinv)
        u = res.thrusts
        assert res.saturated.tobytes() == ((u <= 0.5 + tol) | (u >= 9.0 - tol)).tobytes()
        u_p = st.Q_pinv @ w
        interior = bool(np.min(u_p) >= 0.5 and np.max(u_p) <= 9.0)
        assert (res.iterations == 0 and res.method == "bounded") or not interior
        seen.add(interior)
    assert seen == {True, False}


def test_cached_feasibility_equals_the_recomputed_one() -> None:
    rng = np.random.default_rng(13)
    fc = FlightController()
    fc.update_form(fc.model.regular_polygon())
    outcomes = set()
    for i in range(300):
        w = rng.normal(0.0, 1.0, 6) * [4, 4, 15, 1, 1, 0.5] + [0, 0, 35, 0, 0, 0]
        if i % 37 == 0:
            w[i % 6] = np.nan
        out = fc._allocate(w, np.zeros(3), np.zeros(3), np.zeros(3), True, "track")
        res = out.allocation
        cached = res.feasible
        res._feasible = None
        assert cached == res.feasible
        outcomes.add(cached)
    assert outcomes == {True, False}


def _bits(x: object) -> bytes:
    return np.asarray(x, dtype=float).tobytes()


def test_model_update_is_cached_on_the_exact_joints_and_recomputed_for_one_ulp() -> None:
    """The form's model is computed once per joint vector (its bytes: a change by one ulp, or
    0.0 -> -0.0, is a new form) and equals a fresh model's bit for bit."""
    model = RobotModel()
    q = model.regular_polygon() + np.linspace(-0.05, 0.05, model.n)
    st = model.update(q)
    assert model.update(q.copy()) is st  # the same joints: not recomputed
    jac = model.cog_jacobian(q)
    for k in range(model.n):
        q1 = q.copy()
        q1[k] = np.nextafter(q1[k], np.inf)
        st1 = model.update(q1)
        assert st1 is not st and _bits(st1.q) == _bits(q1), k
        fresh = RobotModel().update(q1)
        for name in ("cog", "inertia", "Q", "Q_pinv", "rotor_positions", "thrust_directions"):
            assert _bits(getattr(st1, name)) == _bits(getattr(fresh, name)), (k, name)
        assert _bits(model.cog_jacobian(q1)) == _bits(RobotModel().cog_jacobian(q1)), k
        assert _bits(model.update(q).q) == _bits(st.q) and _bits(model.cog_jacobian(q)) == \
            _bits(jac)
    z = np.zeros(model.n)
    assert model.update(-z) is not model.update(z)  # signed zeros: other bytes, recomputed


def test_target_attitude_cache_equals_a_fresh_normalisation() -> None:
    """set_target normalises a quaternion once per exact value (its bytes): repeated, changed
    by one ulp in any component, or 0.0 -> -0.0, its unit quaternion and rotation rows equal a
    fresh controller's bit for bit."""
    rng = np.random.default_rng(17)
    fc = FlightController()
    p = np.array([0.1, -0.2, 1.0])
    base = rng.normal(0.0, 1.0, 4)
    quats = [base, base.copy(), np.array([0.0, 0.0, 0.0, 2.0]),
             np.array([0.0, 0.0, -0.0, 2.0]), np.array([0.0, 0.0, 0.0, 2.0])]
    for k in range(4):
        q1 = base.copy()
        q1[k] = np.nextafter(q1[k], -np.inf)
        quats += [q1, base.copy()]
    quats += [rng.normal(0.0, 1.0, 4) for _ in range(50)]
    quats += [base.reshape(2, 2).ravel(), [0.0, 0.0, 0.3, -0.9]]  # a view, a list
    for i, q in enumerate(quats):
        fresh = FlightController()
        fc.set_target(p, q)
        fresh.set_target(p, q)
        assert _bits(fc.target_quat) == _bits(fresh.target_quat), i
        assert _bits(fc._R_target_rows) == _bits(fresh._R_target_rows), i
        assert fc.target_quat is not fresh.target_quat
    fc.target_quat[:] = 0.0  # the caller's copy: the cache is not touched
    fc.set_target(p, base)
    assert _bits(fc.target_quat) == _bits(quat_normalize(base))
    with pytest.raises(ValueError):
        fc.set_target(p, np.zeros(4))


def test_the_interior_test_of_the_allocation_takes_any_nan_or_out_of_range_thrust_out() -> None:
    """The fast path (Q# w in range) is taken exactly when all(lo <= u <= hi): a NaN at any
    position (first, middle, last), an inf, a thrust one ulp out of range leave it."""
    fc = FlightController()
    st = fc.model.update(fc.model.regular_polygon())
    lo, hi = 0.5, 9.0
    alloc = BoundedAllocator(lo, hi)
    base = np.full(8, 5.0)
    cases = [base.copy()]
    for k in (0, 3, 7):
        for bad in (np.nan, np.inf, -np.inf, np.nextafter(lo, -1.0), np.nextafter(hi, 99.0),
                    lo, hi):
            u = base.copy()
            u[k] = bad
            cases.append(u)
    u = base.copy()
    u[[2, 5]] = np.inf, -np.inf  # (their sum is NaN: still out)
    cases.append(u)
    seen = set()
    for u in cases:
        w = st.Q @ np.where(np.isfinite(u), u, 5.0)  # a finite wrench: DAQP off the fast path
        P = np.zeros((8, 6))
        P[:, 2] = u / w[2]  # P @ w: u (to round-off; NaN and inf kept)
        calls: list[int] = []
        daqp_solve = alloc._solve_daqp
        alloc._solve_daqp = lambda Q, w, f=daqp_solve, c=calls: c.append(1) or f(Q, w)
        try:
            res = alloc.solve(st.Q, w, P)
        finally:
            del alloc._solve_daqp
        inside = all(lo <= x <= hi for x in (P @ w).tolist())
        assert (not calls) == inside, u
        seen.add(inside)
        if inside:
            assert res.thrusts.tobytes() == (P @ w).tobytes()
    assert seen == {True, False}


def test_unsaturated_flags_of_the_fast_path_as_the_per_rotor_test() -> None:
    """_result's saturated flags equal [u <= lo + tol or u >= hi - tol] at the tolerance's
    edges (one ulp either side), for thrusts given as floats or not."""
    alloc = BoundedAllocator(0.5, 9.0)
    Q = _synthetic_q(8)
    tol = 1e-9 * 9.0
    a, b = 0.5 + tol, 9.0 - tol
    edges = [a, np.nextafter(a, 0.0), np.nextafter(a, 10.0), b, np.nextafter(b, 0.0),
             np.nextafter(b, 10.0), 0.5, 9.0]
    for k in range(8):
        for x in edges:
            u = np.full(8, 4.0)
            u[k] = x
            ref = np.array([v <= a or v >= b for v in u.tolist()], dtype=bool)
            for ul in (u.tolist(), None):
                got = alloc._result(Q, Q @ u, u, 0, ul).saturated
                assert got.dtype == bool and got.tobytes() == ref.tobytes(), (k, x)


@pytest.mark.parametrize("seed", range(3))
def test_joints_carried_along_their_rates_as_the_clip(seed: int) -> None:
    """_carry equals np.minimum(np.maximum(q + qd dt, lo), hi) bit for bit: at rest (rates 0
    or -0.0), with a joint at 0.0 or -0.0, on a limit, beyond one, and moving."""
    rng = np.random.default_rng(seed)
    lo, hi = -math.pi / 2, math.pi / 2
    for i in range(600):
        q = rng.uniform(-1.7, 1.7, 8) if i % 3 else rng.uniform(-1.5, 1.5, 8)
        if i % 5 == 0:
            q[i % 8] = [0.0, -0.0, lo, hi, np.nextafter(hi, 9.0)][i // 5 % 5]
        qd = np.zeros(8) if i % 2 else rng.normal(0.0, 1.0, 8)
        if i % 7 == 0:
            qd[i % 8] = -0.0
        dt = [0.0, 0.004, 0.15][i % 3]
        ref = np.minimum(np.maximum(q + qd * dt, lo), hi)
        got = _carry(q, qd, dt, lo, hi)
        assert got.tobytes() == ref.tobytes(), (i, q, qd, dt)
        assert got is not q


def _integrate_reference(ins: InertialEstimator) -> None:
    """InertialEstimator._integrate with the quaternion product as a call to _qmul_exp."""
    x, y, z, w = ins._q
    gp0, gp1, gp2 = ins._g_prev
    for dt, g0, g1, g2, a0, a1, a2, propagate, offset in ins._samples:
        if dt <= 0.0:
            gp0, gp1, gp2 = g0, g1, g2
            continue
        v0, v1, v2 = 0.5 * (g0 + gp0) * dt, 0.5 * (g1 + gp1) * dt, 0.5 * (g2 + gp2) * dt
        x, y, z, w = _qmul_exp(x, y, z, w, v0, v1, v2)
        an = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        if ins.tilt_time > 0.0 and abs(an - ins.gravity) < ins.tilt_band:
            u0, u1, u2 = 2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)
            m0, m1, m2 = a0 / an, a1 / an, a2 / an
            k = dt / ins.tilt_time
            x, y, z, w = _qmul_exp(x, y, z, w, -k * (u1 * m2 - u2 * m1),
                                   -k * (u2 * m0 - u0 * m2), -k * (u0 * m1 - u1 * m0))
        n = math.sqrt(x * x + y * y + z * z + w * w)
        sn = (-1.0 if w < 0.0 else 1.0) / n
        x, y, z, w = x * sn, y * sn, z * sn, w * sn
        if propagate:
            ins._pending.append((dt, g0, g1, g2, a0, a1, a2, x, y, z, w, offset))
        gp0, gp1, gp2 = g0, g1, g2
    ins._samples.clear()
    ins._q = [x, y, z, w]
    ins._g_prev = [gp0, gp1, gp2]
    if len(ins._pending) >= PENDING_MAX:
        ins._propagate()


def test_the_ins_attitude_integration_equals_its_form_with_the_product_function() -> None:
    """The gyro / tilt integration with the quaternion product written out gives the same
    attitude and dead reckoning as with _qmul_exp, bit for bit (tiny and large rates, samples
    without dt, accelerometer in and out of the tilt band)."""
    rng = np.random.default_rng(23)
    a, b = InertialEstimator(9.81), InertialEstimator(9.81)
    for ins in (a, b):
        ins.odom([0.0, 0.0, 1.0], [0.02, -0.01, 0.3, 0.95], [0.1, 0.0, 0.0], math.inf)
    t = 0.0
    for k in range(3000):
        t += [0.0025, 0.0025, 0.0, 0.001][k % 4]
        scale = [1e-14, 0.3, 20.0][k % 3]
        g = (rng.normal(0.0, 1.0, 3) * scale).tolist()
        acc = (rng.normal(0.0, [0.3, 3.0][k % 2], 3) + [0.0, 0.0, 9.81]).tolist()
        for ins in (a, b):
            ins.imu(t, g, acc, propagate=k % 5 != 0, offset=[0.05, 0.0, 0.0])
        if k % 3 == 0:
            a._integrate()
            _integrate_reference(b)
            assert a._q == b._q and a._pending == b._pending, k
    a._integrate()
    _integrate_reference(b)
    assert a._q == b._q and (a.position, a.velocity) == (b.position, b.velocity)


def test_the_observer_on_float_lists_equals_its_update_on_arrays() -> None:
    """WrenchObserver._update (the controller's float lists) and update (arrays, (3, 3) R)
    leave the same estimates bit for bit, holds included."""
    rng = np.random.default_rng(29)
    a, b = WrenchObserver(ObserverParams()), WrenchObserver(ObserverParams())
    for k in range(500):
        R = quat_to_matrix(quat_normalize(rng.normal(0.0, 1.0, 4)))
        r, v, h, w, tm = (rng.normal(0.0, 1.0, 3) for _ in range(5))
        hold = None if k % 3 else [bool(x) for x in rng.integers(0, 2, 6)]
        a.update(0.005, 7.0, 9.81, R, r, v, h, w, tm, k % 4 != 0, hold)
        b._update(0.005, 7.0, 9.81, R.ravel().tolist(), r.tolist(), v.tolist(), h.tolist(),
                  w.tolist(), tm.tolist(), k % 4 != 0, hold)
        wr = rng.normal(0.0, 5.0, 6)
        a.applied(wr, 0.005)
        b.applied(wr, 0.005)
        assert _bits(a.force) == _bits(b.force) and _bits(a.torque) == _bits(b.torque), k
        assert (a._r, a._v, a._h_model, a._held) == (b._r, b._v, b._h_model, b._held), k


def test_the_small_products_as_dot_equal_matmul_bit_for_bit() -> None:
    """ndarray.dot (the allocation's Q# w and Q u, the CoG rate J qdot, R v and R^T v) gives
    matmul's values bit for bit: both are the same BLAS matrix-vector product, on the layouts
    the controller keeps (Q row-major, Q# as solve's transpose), on random and huge / tiny /
    non-finite vectors."""
    rng = np.random.default_rng(31)
    fc = FlightController()
    alloc = fc.allocator
    fast = 0
    for i in range(300):
        q = fc.model.regular_polygon() + rng.uniform(-0.3, 0.3, fc.model.n)
        fc.update_form(q)
        Q, P = alloc.Q, alloc.Q_pinv
        w = Q @ rng.uniform(1.0, 15.0, fc.model.n) * 10.0 ** rng.uniform(-3, 1)
        if i % 25 == 0:
            w[i % 6] = [np.nan, np.inf, 1e300][i % 3]
        with np.errstate(invalid="ignore", over="ignore"):  # (the NaN / inf / huge wrenches)
            res = alloc.bounded.solve(Q, w, P)
        if res.iterations == 0 and np.isfinite(w).all():
            fast += 1
            assert res.thrusts.tobytes() == (P @ w).tobytes(), i
        with np.errstate(invalid="ignore", over="ignore"):
            assert res.achieved.tobytes() == (Q @ res.thrusts).tobytes(), i
            for M in (P, np.ascontiguousarray(P)):
                assert M.dot(w).tobytes() == (M @ w).tobytes(), i
        qd = rng.normal(0.0, 1.0, fc.model.n) * 10.0 ** rng.uniform(-6, 2)
        J = fc.model.cog_jacobian(q)
        assert J.dot(qd).tobytes() == (J @ qd).tobytes(), i
        R = quat_to_matrix(quat_normalize(rng.normal(0.0, 1.0, 4)))
        v = rng.normal(0.0, 1.0, 3) * 10.0 ** rng.uniform(-8, 8)
        assert R.dot(v).tobytes() == (R @ v).tobytes() and \
            R.T.dot(v).tobytes() == (R.T @ v).tobytes(), i
    assert fast > 100
