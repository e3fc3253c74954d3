"""The per-component float paths of the control cycle give numpy's values bit for bit.

The setpoint limiter, the 3-vector norm, the quaternion normalisation of the target, the
allocation's interior test and saturated flags, and the cached feasibility are written on
Python floats (cheaper than numpy for a few values); each is checked here against the numpy
expression it replaces, on random inputs and on NaN / inf / huge values.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from halo_ros.core.allocation import BoundedAllocator
from halo_ros.core.flight import FlightController, _unit_quat_floats
from halo_ros.core.flight_core import SetpointLimiter, _norm
from halo_ros.core.rotation import quat_normalize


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
