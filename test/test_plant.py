"""Plant: free fall, hover balance, rotor lag, servo speed, RK4 invariants, payload, ground."""

import math

import numpy as np
import pytest
from forms import random_closed_form

from halo_ros.core.config import RobotParams
from halo_ros.core.rotation import quat_from_euler, quat_to_matrix
from halo_ros.sim.plant import Plant, PlantConfig, split_payload

G = 9.80665


def hover_thrusts(plant: Plant, extra: np.ndarray | None = None) -> np.ndarray:
    """Pseudo-inverse thrusts for the weight of the ring (+ ``extra`` wrench), body frame."""
    ms = plant.model.update(plant.joint_angles())
    w = np.array([0.0, 0.0, plant.model.mass * G, 0.0, 0.0, 0.0])
    if extra is not None:
        w = w + extra
    return ms.Q_pinv @ w


def test_free_fall_matches_g():
    p = Plant(config=PlantConfig(ground=False), base_position=[1.0, 2.0, 10.0])
    p.advance(1.5)
    pos, quat = p.base_pose()
    assert p.time == pytest.approx(1.5)
    assert pos[2] == pytest.approx(10.0 - 0.5 * G * 1.5**2, abs=1e-9)
    assert np.allclose(pos[:2], [1.0, 2.0], atol=1e-12)
    vel, w = p.base_twist()
    assert vel[2] == pytest.approx(-G * 1.5, abs=1e-9)
    assert np.allclose(quat, [0, 0, 0, 1], atol=1e-12) and np.allclose(w, 0.0, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hover_thrust_balances_weight(seed):
    """Pseudo-inverse thrusts for M g on a random closed form: zero linear and angular accel."""
    params = RobotParams()
    q = random_closed_form(Plant(params).model, np.random.default_rng(seed))
    p = Plant(params, PlantConfig(ground=False), q=q, base_position=[0, 0, 2.0])
    u = hover_thrusts(p)
    p.reset(q=q, base_position=[0, 0, 2.0], thrusts=u)
    p.set_thrust_commands(u)
    acc, dh = p.acceleration()
    assert np.linalg.norm(acc) < 1e-12 and np.linalg.norm(dh) < 1e-12
    pos0, _ = p.base_pose()
    p.advance(2.0)
    pos, quat = p.base_pose()
    assert np.linalg.norm(pos - pos0) < 1e-9
    assert np.allclose(quat, [0, 0, 0, 1], atol=1e-10)


def test_rotor_lag_time_constant():
    tau = 0.04
    p = Plant(config=PlantConfig(rotor_time_constant=tau, ground=False),
              base_position=[0, 0, 50.0])
    p.set_thrust_commands(np.full(8, 10.0))
    ts, us = [], []
    for _ in range(100):
        p.step()
        ts.append(p.time)
        us.append(p.thrusts()[0])
    ts, us = np.array(ts), np.array(us)
    assert np.max(np.abs(us - 10.0 * (1 - np.exp(-ts / tau)))) < 1e-6  # RK4 error
    # the measured 63.2 % crossing is the time constant within one step
    t63 = np.interp(10.0 * (1 - math.exp(-1)), us, ts)
    assert t63 == pytest.approx(tau, abs=p.dt)
    # commands are clamped to the thrust range
    p.set_thrust_commands(np.full(8, 40.0))
    assert np.all(p.thrust_commands() == 16.5)
    p.set_thrust_commands(np.full(8, -3.0))
    assert np.all(p.thrust_commands() == 0.0)


def test_servo_speed_and_joint_range():
    p = Plant(config=PlantConfig(ground=False), base_position=[0, 0, 50.0])
    q0 = p.joint_angles()
    target = q0 + np.array([0.3, -0.2, 0, 0, 0, 0, 0, 5.0])  # joint 8 beyond the range
    p.set_joint_targets(target)
    assert p.joint_targets()[7] == pytest.approx(math.pi / 2)
    prev = p.joint_angles()
    max_rate = 0.0
    for _ in range(100):  # 0.2 s at 500 Hz
        p.step()
        q = p.joint_angles()
        max_rate = max(max_rate, np.max(np.abs(q - prev)) / p.dt)
        prev = q
    assert max_rate == pytest.approx(1.0, rel=1e-9)
    # the joint with the farthest to go (8, to pi/2) at the servo speed, the others in proportion:
    # one straight motion in joint space, every joint arriving together
    goal = p.joint_targets()
    moved, full = p.joint_angles() - q0, goal - q0
    assert moved[7] == pytest.approx(0.2, abs=1e-9)
    np.testing.assert_allclose(moved, full * (0.2 / full[7]), atol=1e-9)
    p.advance(1.0)
    assert np.allclose(p.joint_angles()[:2], target[:2], atol=1e-12)
    assert p.joint_angles()[7] == pytest.approx(math.pi / 2)


def test_torque_free_spin_conserves_momentum_and_energy():
    params = RobotParams()
    q = random_closed_form(Plant(params).model, np.random.default_rng(7))
    p = Plant(params, PlantConfig(ground=False), q=q, base_position=[0, 0, 100.0])
    p.reset(q=q, base_position=[0, 0, 100.0], omega=[0.8, -1.1, 2.0])
    L0, E0 = p.angular_momentum_world(), p.kinetic_energy()[1]
    w0 = p.omega()
    p.advance(5.0)
    L1, E1 = p.angular_momentum_world(), p.kinetic_energy()[1]
    assert np.linalg.norm(L1 - L0) / np.linalg.norm(L0) < 1e-6
    assert abs(E1 - E0) / E0 < 1e-6
    assert np.linalg.norm(p.omega() - w0) > 0.1  # the body really tumbles (asymmetric inertia)


def test_form_change_keeps_cog_and_moves_base():
    p = Plant(config=PlantConfig(ground=False), base_position=[0, 0, 50.0])
    c0 = p.cog_position()
    q_new = random_closed_form(p.model, np.random.default_rng(3), scale=0.3)
    p.set_joint_targets(q_new)
    p.advance(1.0)
    assert np.allclose(p.joint_angles(), q_new, atol=1e-12)
    c1 = p.cog_position()
    # only gravity acts on the CoG: the form change does not move it
    assert np.allclose(c1[:2], c0[:2], atol=1e-12)
    pos, quat = p.base_pose()
    expect = c1 - quat_to_matrix(quat) @ p.model.cog(q_new)
    assert np.allclose(pos, expect, atol=1e-12)


def test_payload_split_balances_moment():
    pts = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    m, ok = split_payload(pts, 5.0, np.array([0.2, -0.1]))
    assert ok and m.sum() == pytest.approx(5.0) and np.all(m >= 0)
    assert np.allclose(m @ pts / 5.0, [0.2, -0.1])
    m, ok = split_payload(pts, 5.0, np.array([2.0, 0.0]))  # CoG outside the contact hull
    assert not ok and np.all(m >= 0)


@pytest.mark.parametrize("offset", [(0.0, 0.0), (0.12, -0.07)])
def test_payload_changes_required_wrench_by_eq22_23(offset):
    """Hanging object: hover needs exactly f_obj = M_obj g and tau_obj = p_obj x f_obj more."""
    m_obj = 4.0
    p = Plant(config=PlantConfig(ground=False), base_position=[0, 0, 2.0])
    u0 = hover_thrusts(p)
    p.reset(base_position=[0, 0, 2.0], thrusts=u0)
    pos0, q0 = p.base_pose()
    pl = p.attach(m_obj, offset)
    assert pl.balanced and pl.masses.sum() == pytest.approx(m_obj)
    pos1, q1 = p.base_pose()
    assert np.allclose(pos0, pos1, atol=1e-12) and np.allclose(q0, q1)
    acc, dh = p.acceleration()
    assert acc[2] == pytest.approx(-m_obj * G / (p.model.mass + m_obj), rel=1e-9)
    p_obj = np.array([offset[0], offset[1], 0.0])
    f_obj = np.array([0.0, 0.0, -m_obj * G])
    tau_obj = np.cross(p_obj, f_obj)
    assert (np.linalg.norm(dh) > 1.0) == bool(np.any(offset))
    extra = np.concatenate([-f_obj, -tau_obj])
    u = hover_thrusts(p, extra)
    p.set_thrust_commands(u)
    p.reset(base_position=[0, 0, 2.0], thrusts=u)
    p.attach(m_obj, offset)
    acc, dh = p.acceleration()
    assert np.linalg.norm(acc) < 1e-10 and np.linalg.norm(dh) < 1e-10
    p.advance(1.0)
    assert np.linalg.norm(p.base_pose()[0] - pos0) < 1e-9
    # release: the robot now has too much thrust and climbs
    p.release()
    acc, _ = p.acceleration()
    assert acc[2] == pytest.approx(m_obj * G / p.model.mass, rel=1e-9)


def test_rests_on_ground_and_lands_without_exploding():
    p = Plant()
    p.advance(2.0)
    pos, _ = p.base_pose()
    vel, w = p.base_twist()
    weight = p.model.mass * G
    assert pos[2] == pytest.approx(-weight / (8 * p.config.contact_stiffness), rel=1e-3)
    assert np.linalg.norm(vel) < 1e-6 and np.linalg.norm(w) < 1e-6
    assert np.allclose(pos[:2], 0.0, atol=1e-9)
    # dropped tilted from 0.5 m: settles, never sinks more than a few mm, stays bounded
    p.reset(base_position=[0, 0, 0.5], base_quat=quat_from_euler(0.2, -0.1, 0.4),
            omega=[0.5, 0.3, 1.0])
    lowest, speed = 0.0, 0.0
    for _ in range(1500):
        p.step()
        lowest = min(lowest, p.base_pose()[0][2] + np.min(p.body().contacts @ p.rotation()[2]
                                                            + p.body().cog @ p.rotation()[2]))
        speed = max(speed, np.linalg.norm(p.cog_velocity()))
    vel, w = p.base_twist()
    assert lowest > -0.02 and speed < 5.0
    assert np.linalg.norm(vel) < 1e-2 and np.linalg.norm(w) < 1e-2
    assert abs(p.rotation()[2, 2] - 1.0) < 1e-4  # lies flat
    # takeoff: 20 % above hover thrust lifts it off
    u = hover_thrusts(p) * 1.2
    p.set_thrust_commands(u)
    p.advance(1.0)
    assert p.base_pose()[0][2] > 0.3


def test_deterministic_with_seed_and_noise():
    cfg = PlantConfig(thrust_noise_rel=0.05, thrust_noise_abs=0.2, seed=42, ground=False)

    def run(c: PlantConfig) -> np.ndarray:
        p = Plant(config=c, base_position=[0, 0, 5.0])
        p.set_thrust_commands(np.full(8, 8.5))
        p.advance(0.5)
        return p.state_vector()

    a, b = run(cfg), run(cfg)
    assert np.array_equal(a, b)
    c = run(PlantConfig(thrust_noise_rel=0.05, thrust_noise_abs=0.2, seed=43, ground=False))
    assert np.linalg.norm(a - c) > 1e-6


@pytest.mark.parametrize("rel, ab", [(0.05, 0.2), (0.05, 0.0), (0.0, 0.2)])
def test_thrust_noise_of_a_step_is_its_draw_of_the_seeded_stream(rel, ab):
    """The thrust noise factors of step k come from the k-th draw of the seed's stream (2n
    normals a step with both noises, n with one), though drawn in blocks: across a block's end
    and again from the start after a reset."""
    p = Plant(config=PlantConfig(thrust_noise_rel=rel, thrust_noise_abs=ab, seed=7, ground=False),
              base_position=[0, 0, 5.0])
    n = p.n
    for _ in range(2):
        rng = np.random.default_rng(7)
        for _ in range(300):  # more than one block
            p.step()
            z = rng.standard_normal(2 * n if rel and ab else n)
            mul = 1.0 + rel * z[:n] if rel else np.ones(n)
            add = ab * (z[n:] if rel else z) if ab else np.zeros(n)
            assert np.array_equal(p._noise_mul, mul) and np.array_equal(p._noise_add, add)
        p.reset(base_position=[0, 0, 5.0])


def test_advance_carries_remainder_and_config_is_validated():
    p = Plant()
    assert p.advance(0.003) == 2  # 1.5 steps -> rounds to the nearest grid point
    assert p.advance(0.003) == 1
    assert p.time == pytest.approx(0.006)
    with pytest.raises(ValueError, match="rate_hz"):
        PlantConfig(rate_hz=100.0)
    with pytest.raises(ValueError, match="friction"):
        PlantConfig(friction=-1.0)
    with pytest.raises(ValueError, match="bogus"):
        PlantConfig.from_dict({"bogus": 1})
    with pytest.raises(ValueError, match="finite"):
        p.set_thrust_commands(np.full(8, np.nan))


def test_rotation_helpers_round_trip():
    from halo_ros.core.rotation import euler_from_matrix, matrix_to_quat, so3_log

    rng = np.random.default_rng(0)
    for _ in range(50):
        rpy = rng.uniform([-1.5, -1.5, -3.1], [1.5, 1.5, 3.1])
        q = quat_from_euler(*rpy)
        R = quat_to_matrix(q)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.allclose(euler_from_matrix(R), rpy, atol=1e-9)
        assert np.allclose(matrix_to_quat(R), q, atol=1e-9)
        v = so3_log(R)
        angle = np.linalg.norm(v)
        K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / max(angle, 1e-12)
        R2 = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K  # Rodrigues
        assert np.allclose(R2, R, atol=1e-9)


# ------------------------------------------------------------------ perturbations (plant != model)
def _perturbed(**kw) -> Plant:
    from halo_ros.sim.perturbation import PlantPerturbation
    return Plant(config=PlantConfig(ground=False, perturbation=PlantPerturbation(**kw)),
                 base_position=[0.0, 0.0, 5.0])


def _nominal_hover(scale: float = 1.0) -> np.ndarray:
    from halo_ros.core.model import RobotModel
    m = RobotModel()
    st = m.update(m.regular_polygon())
    return st.Q_pinv @ np.array([0.0, 0.0, scale * m.mass * G, 0.0, 0.0, 0.0])


def _accel(p: Plant, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p.reset(base_position=[0.0, 0.0, 5.0], thrusts=u)
    p.set_thrust_commands(u)
    return p.acceleration()


def test_mass_scale_needs_115_percent_hover_thrust():
    """Mass x1.15: the nominal hover thrust sinks the robot at g (1 - 1/1.15); 1.15 x it holds
    (|a| < 1 % of g)."""
    p = _perturbed(mass_scale=1.15)
    assert p.body().mass == pytest.approx(1.15 * 6.8)
    acc, _ = _accel(p, _nominal_hover())
    assert acc[2] == pytest.approx(-G * (1.0 - 1.0 / 1.15), rel=1e-6)
    acc, dh = _accel(p, _nominal_hover(1.15))
    assert abs(acc[2]) < 0.01 * G and np.linalg.norm(dh) < 1e-9


def test_extra_point_mass_moves_the_cog_and_adds_weight_and_torque():
    p = _perturbed(extra_masses=((3, 0.45, 0.3),))
    pt = np.append(p.model.point(p.joint_angles(), 2, 0.45), 0.0)
    b = p.body()
    assert b.mass == pytest.approx(6.8 + 0.3)
    assert np.allclose(b.cog, (6.8 * b.ring_cog + 0.3 * pt) / 7.1, atol=1e-12)
    acc, dh = _accel(p, _nominal_hover())
    assert acc[2] == pytest.approx(-0.3 * G / 7.1, rel=1e-6)
    # the weight at pt about the combined CoG = -(thrust about it): |torque| = 0.3 g |pt - c|
    # x (1 - 0.3/7.1)... checked as the rotor force's moment arm from the ring CoG
    tau_expected = np.cross(b.ring_cog - b.cog, [0.0, 0.0, 6.8 * G])
    assert np.allclose(dh, tau_expected, atol=1e-9)
    assert np.linalg.norm(dh) > 0.1


def test_inertia_scale_scales_the_ring_inertia():
    p0, p2 = _perturbed(), _perturbed(inertia_scale=2.0)
    assert np.allclose(p2.body().inertia, 2.0 * p0.body().inertia, atol=1e-12)
    # same torque, half the angular acceleration
    u = _nominal_hover() + np.array([1.0, 0, 0, 0, 0, 0, 0, 0])
    for p in (p0, p2):
        p.reset(base_position=[0.0, 0.0, 5.0], thrusts=u)
        p.set_thrust_commands(u)
        p.advance(0.01)
    assert np.allclose(p2.omega(), 0.5 * p0.omega(), rtol=2e-2)


def test_rotor_gains_scale_each_rotor_and_tilt_error_tilts_every_rotor():
    gains = (1.1, 0.9, 1.1, 1.1, 0.9, 0.9, 1.1, 0.9)
    p = _perturbed(rotor_gains=gains)
    u = np.full(8, 8.0)
    p.reset(base_position=[0.0, 0.0, 5.0], thrusts=u)
    p.set_thrust_commands(u)
    beta = math.radians(20.0)
    acc, _ = p.acceleration()
    assert acc[2] == pytest.approx((sum(gains) * 8.0 * math.cos(beta)) / 6.8 - G, rel=1e-9)
    pt = _perturbed(tilt_error=math.radians(2.0))
    assert np.allclose(pt.body().Q[2], math.cos(math.radians(22.0)), atol=1e-12)
    with pytest.raises(ValueError):
        _perturbed(rotor_gains=(1.0, 1.0))


def test_per_rotor_time_constants():
    taus = (0.02, 0.08, 0.02, 0.08, 0.02, 0.08, 0.02, 0.08)
    p = _perturbed(rotor_time_constant=taus)
    p.reset(base_position=[0.0, 0.0, 50.0], thrusts=np.zeros(8))
    p.set_thrust_commands(np.full(8, 10.0))
    p.advance(0.08)
    u = p.thrusts()
    assert u[1] == pytest.approx(10.0 * (1.0 - math.exp(-1.0)), rel=1e-3)
    assert u[0] == pytest.approx(10.0 * (1.0 - math.exp(-4.0)), rel=1e-3)


def test_wind_steady_plus_sine_gust_and_seeded_random_gust():
    p = _perturbed(wind_force=(3.0, 4.0, 0.0), wind_gust_amplitude=1.0, wind_gust_frequency=1.0)
    for t in (0.0, 0.25, 0.6):
        assert np.allclose(p.wind(t), np.array([3.0, 4.0, 0.0]) * (1.0 + 0.2 * math.sin(
            2 * math.pi * t)), atol=1e-12)
    acc, _ = _accel(p, _nominal_hover())  # at t = 0: the steady part only
    assert np.allclose(acc, [3.0 / 6.8, 4.0 / 6.8, 0.0], atol=1e-9)
    p.advance(0.25)  # gust peak along the wind direction: world drift accumulates
    assert np.allclose(p.wind(), [3.6, 4.8, 0.0], atol=1e-9)
    q = _perturbed(wind_gust_amplitude=2.0, wind_gust_frequency=0.5)
    assert np.allclose(q.wind(0.5), [2.0, 0.0, 0.0])  # x without a steady wind

    def gusts(seed: int, n: int = 2000) -> np.ndarray:
        from halo_ros.sim.perturbation import PlantPerturbation
        r = Plant(config=PlantConfig(ground=False, seed=seed, perturbation=PlantPerturbation(
            wind_gust_noise=1.5, wind_gust_frequency=5.0)), base_position=[0, 0, 1e4])
        out = []
        for _ in range(n):
            r.step()
            out.append(r.wind()[0])
        return np.array(out)

    a, b = gusts(3), gusts(3)
    assert np.array_equal(a, b)  # seeded
    assert np.std(a) == pytest.approx(1.5, rel=0.3)  # 4 s of a 5 Hz Gauss-Markov process
    lag = int(0.2 * 500)  # correlation exp(-2 pi 5 0.2) ~ 0: decorrelated after 0.2 s,
    assert abs(np.corrcoef(a[:-lag], a[lag:])[0, 1]) < 0.3  # band-limited, not a constant
    assert abs(np.corrcoef(a[:-1], a[1:])[0, 1]) > 0.9  # and not white
    assert not np.array_equal(a[:100], gusts(4, 100))


def test_external_force_at_a_point_adds_force_and_moment():
    p = _perturbed()
    u = _nominal_hover()
    p.reset(base_position=[0.0, 0.0, 5.0], thrusts=u)
    p.set_thrust_commands(u)
    c = p.body().cog
    pt = c + np.array([0.5, 0.0, 0.0])
    p.set_external_forces(pt[None], np.array([[0.0, 0.0, -2.0]]))
    acc, dh = p.acceleration()
    assert acc[2] == pytest.approx(-2.0 / 6.8, rel=1e-9)
    assert np.allclose(dh, [0.0, 1.0, 0.0], atol=1e-9)  # r x F = (0.5,0,0) x (0,0,-2)
    p.set_external_forces(np.zeros((0, 3)), np.zeros((0, 3)))
    assert np.linalg.norm(p.acceleration()[0]) < 1e-9


def test_perturbation_config_refuses_bad_values():
    from halo_ros.core.config import ConfigError
    from halo_ros.sim.perturbation import PlantPerturbation
    with pytest.raises(ConfigError):
        PlantPerturbation(mass_scale=0.0)
    with pytest.raises(ConfigError):
        PlantPerturbation.from_dict({"extra_masses": [1, 0.3]})
    assert PlantPerturbation.from_dict({"extra_masses": [2, 0.3, 0.5], "rotor_gains": [1.1]}) \
        == PlantPerturbation(extra_masses=((2, 0.3, 0.5),), rotor_gains=(1.1,))
    with pytest.raises(ValueError):
        PlantConfig(perturbation=PlantPerturbation(rotor_time_constant=(0.001,)))
    with pytest.raises(ValueError):
        _perturbed(extra_masses=((9, 0.3, 0.5),))
