"""The flight core's fault rules on a fake clock, numbers asserted: rotor loss (detection time,
isolation, the allocation without the rotor, 7-rotor hover, the take-off refusal), the IMU
(estimator, ride-through, the descent without odom, touchdown), lost joint feedback, and the
planner's servo fault. The plant (``halo_ros.sim.plant``) flies where the rule needs physics.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from types import SimpleNamespace

import numpy as np
import pytest

from halo_ros.core.config import RobotParams
from halo_ros.core.faults import (
    ImuTouchdown,
    InertialEstimator,
    RotorFaultDetector,
    rotation_rows,
)
from halo_ros.core.flight import ObserverParams, WrenchObserver
from halo_ros.core.flight_core import LAND_LEVEL_TIME, FlightCore, FlightParams, tilt_of
from halo_ros.core.interface_spec import (
    BATTERY_LOW,
    JOINT_FEEDBACK_LOST,
    ODOM_LOST,
    ROTOR_LOSS,
    SERVO_FAULT,
    TAKEOFF_REFUSED,
    TARGET_STREAM_LOST,
    fault_kind,
)
from halo_ros.core.model import RobotModel
from halo_ros.core.params import build
from halo_ros.planning.planner import PlannerParams, form_metrics
from halo_ros.planning.planner_core import PlannerCore
from halo_ros.sim.plant import Plant, PlantConfig

ROBOT = RobotParams()
MODEL = RobotModel(ROBOT)
Q0 = MODEL.regular_polygon()
G = ROBOT.gravity
DT = 1.0 / 256.0  # s, control period
LEVEL = np.array([0.0, 0.0, 0.0, 1.0])
OVAL = np.array([1.2, 0.3707963267948966, 0.3707963267948966, 1.2,
                 1.2, 0.3707963267948966, 0.3707963267948966, 1.2])


def make(**values) -> FlightCore:
    return FlightCore(ROBOT, build(FlightParams, {"rate_hz": 256.0, **values},
                                   "flight_controller"))


class Rig:
    """A plant flown by a FlightCore on one fake clock: true odom, joints and IMU each cycle
    (unless withheld), the core's thrusts back into the plant."""

    def __init__(self, z: float = 1.0, ground: bool = True, imu: bool = True,
                 seed: int = 0, q: np.ndarray | None = None, **values) -> None:
        self.plant = Plant(config=PlantConfig(ground=ground, seed=seed), q=q,
                           base_position=[0.0, 0.0, z])
        st = self.plant.model.update(self.plant.joint_angles())
        hover = st.Q_pinv @ np.array([0, 0, self.plant.model.mass * G, 0, 0, 0])
        self.plant.reset(q=q, base_position=[0.0, 0.0, z],
                         thrusts=hover if z > 0.1 else None)
        self.core = make(**values)
        self.imu = imu
        self.rng = np.random.default_rng(seed)
        self.t = 0.0
        self.withhold: set[str] = set()
        self.steps = []
        self._v_prev = self.plant.cog_velocity()
        self.feed()
        ok, msg = self.core.arm(self.t, True)
        assert ok, msg
        self.start_cog = self.plant.cog_position()

    def feed(self) -> None:
        p, c, t = self.plant, self.core, self.t
        pos, quat = p.base_pose()
        v, w = p.base_twist()
        if "odom" not in self.withhold:
            assert c.odom(t, pos, quat, p.rotation().T @ v, w) == ""
        if "joints" not in self.withhold:
            assert c.joints(t, p.joint_angles()) == ""
        if self.imu:
            vc = p.cog_velocity()
            a = (vc - self._v_prev) / DT if t > 0 else np.zeros(3)
            self._v_prev = vc
            R = p.rotation()
            r = -p.body().cog
            acc = R.T @ (a + [0.0, 0.0, G]) + np.cross(w, np.cross(w, r))
            n = self.rng.standard_normal(6)
            assert c.imu(t, w + 0.003 * n[:3], acc + 0.05 * n[3:]) == ""

    def run(self, until: float, each=None) -> None:
        while self.t < until - 1e-9:
            self.t = round(self.t + DT, 9)
            self.plant.advance_to(self.t)
            if each is not None:
                each(self)
            self.feed()
            s = self.core.step(self.t)
            self.plant.set_thrust_commands(s.thrusts)
            self.steps.append((self.t, s, self.plant.cog_position(),
                               tilt_of(self.plant.base_pose()[1]), self.plant.cog_velocity()))

    def kill(self, i: int) -> None:
        self.plant._gains[i] = 0.0  # the rotor blows nothing from now on
        self.plant._unit_gains = False

    def faults(self) -> list[tuple[float, str]]:
        return [(t, f) for t, s, *_ in self.steps for f in s.faults]

    def events(self) -> list[str]:
        return [e for _, s, *_ in self.steps for e in s.events]


# ---------------------------------------------------------------------------- rotor loss
@pytest.mark.parametrize("seed", [11, pytest.param(12, marks=pytest.mark.slow),
                                  pytest.param(13, marks=pytest.mark.slow)])
def test_a_rotor_lost_in_hover_is_found_within_half_a_second_and_flown_without(seed):
    rng = np.random.default_rng(seed)
    i, t_f = int(rng.integers(8)), float(rng.uniform(1.0, 2.0))
    rig = Rig(seed=seed)
    rig.run(t_f)
    rig.kill(i)
    rig.run(t_f + 4.0)
    faults = rig.faults()
    assert len(faults) == 1, faults
    t_found, report = faults[0]
    assert fault_kind(report) == ROTOR_LOSS and report.startswith(
        f"rotor_loss: rotor {i + 1} lost (wrench residual matches its column of Q")
    assert 0.0 < t_found - t_f <= 0.5, t_found - t_f
    assert rig.core.dead_rotors == [i]
    # out of the allocation: zero thrust from the cycle after, on 7 rotors
    after = [s for t, s, *_ in rig.steps if t > t_found]
    assert all(s.thrusts[i] == 0.0 for s in after) and all(s.armed for s in after)
    # roll/pitch/thrust held on 7 rotors: tilt and CoG within bounds until the end
    hover = [(cog, tilt) for t, _, cog, tilt, _ in rig.steps if t >= t_f]
    drift = max(float(np.linalg.norm(c - rig.start_cog)) for c, _ in hover)
    assert drift < 0.5 and max(math.degrees(x) for _, x in hover) < 10.0, (drift, hover[-1])
    rotors = next(s for s in rig.core.diagnostics(rig.t) if s.name == "rotors")
    assert rotors.level == 2 and rotors.values["lost"] == str(i + 1)
    assert rotors.values["in_use"] == 7 and rotors.values["yaw_given_up"] is True
    assert sum(e.startswith(f"rotor {i + 1} lost") for e in rig.events()) == 1


def test_the_residuals_observer_is_the_wrench_observer_and_its_deferred_search_is_exact():
    """The detector's scalar observer gives WrenchObserver's estimates to the bit (same
    equations, same order), on a hover with a rotor lost half-way; a search it defers (the
    residual too small to explain min_thrust of any rotor) could have suspected none, and gives
    what searching at once gives."""
    rig = Rig(seed=7)
    det = RotorFaultDetector(match=0.9, min_loss=0.3, min_thrust=2.0, hold=0.1,
                             thrust_lag=0.03)
    obs = WrenchObserver(ObserverParams(force_bandwidth=12.0, torque_bandwidth=15.0,
                                        force_max=100.0, torque_max=30.0, thrust_lag=0.03,
                                        min_height=0.0))
    seen = {"deferred": 0, "searched": 0}
    orig = rig.core.controller.fault_detector.update

    def both(*a: object) -> int:
        _, dt, mass, g, R, cog, v, h, w, tm, applied, *_, air = a
        det.update(*a)
        obs.update(dt, mass, g, R, cog, v, h, w, tm, run=air)
        if applied is not None:
            obs.applied(applied, dt)
        assert det.force == obs.force.tolist() and det.torque == obs.torque.tolist()
        if det._pending is not None:
            seen["deferred"] += 1
            rotor, cos, loss, share = RotorFaultDetector._search(*det._pending)
            assert loss < det.min_thrust
            assert (det.rotor, det.cosine, det.loss, det.share) == (rotor, cos, loss, share)
        elif air:
            seen["searched"] += 1
        return orig(*a)

    rig.core.controller.fault_detector = SimpleNamespace(update=both)  # the controller's call
    rig.run(1.0)
    rig.kill(2)
    rig.run(1.6)
    assert seen["deferred"] > 100 and seen["searched"] > 10, seen
    assert [fault_kind(f) for _, f in rig.faults()] == [ROTOR_LOSS]


def test_the_deferred_dead_reckoning_integrates_what_each_sample_would():
    """Position and velocity read at every IMU sample, or only after 0.3 s without odom: the
    same floats; the attitude too (read per control cycle or per sample)."""
    rng = np.random.default_rng(3)
    a, b = InertialEstimator(G), InertialEstimator(G)
    for ins in (a, b):
        ins.odom([0.1, 0.2, 1.0], [0.01, -0.02, 0.3, 0.95], [0.2, 0.0, -0.1], math.inf)
    for k in range(1, 121):  # 0.3 s at 400 Hz, odom for the first 0.1 s
        g, acc = rng.normal(0.0, 0.3, 3).tolist(), (rng.normal(0.0, 0.5, 3) + [0, 0, G]).tolist()
        for ins in (a, b):
            ins.imu(k / 400.0, g, acc, propagate=True, offset=[0.05, -0.02, 0.0])
            if k <= 40 and k % 4 == 0:
                ins.odom_point([0.0, 0.0, 0.3, 0.95], 0.01,
                               lambda: ([0.1, 0.2, 1.0], [0.2, 0.0, -0.1]))
        assert a.quat is not None and a.position and a.velocity  # read every sample
        if k % 2 == 0:
            assert b.quat == a.quat  # read per control cycle
    assert (b.position, b.velocity) == (a.position, a.velocity)
    assert b.position != [0.1, 0.2, 1.0]


@pytest.mark.slow
def test_a_rotor_lost_where_the_rest_cannot_push_sideways_is_flown_leaning():
    """The oval form without rotor 7: the allocation cannot deliver a body-y force, so a
    drift once started goes on (0.58 m in 4 s here, lean_max 0); the lean tilts the thrust
    toward the force it could not deliver and holds the CoG within 10 cm (8 cm; tilt 8.8 deg),
    at most lean_max plus the attitude loop's overshoot."""

    def hover(**values) -> tuple[float, float]:
        rig = Rig(q=OVAL, seed=1, **values)
        rig.run(1.0)
        rig.kill(6)
        rig.run(5.0)
        assert rig.core.dead_rotors == [6]
        after = [(c, tilt) for t, _, c, tilt, _ in rig.steps if t >= 1.0]
        drift = max(float(np.hypot(*(c - rig.start_cog)[:2])) for c, _ in after)
        return drift, max(tilt for _, tilt in after)

    drift, tilt = hover()
    assert drift < 0.1 and tilt <= FlightParams().lean_max + math.radians(3.0), (drift, tilt)
    drift0, _ = hover(lean_max=0.0)  # the guard can fail: without the lean, it drifts
    assert drift0 > 0.3, drift0


def test_the_lean_goes_toward_the_missing_force_and_fades_with_spin_and_height():
    c = make()
    c.odom(0.0, [0, 0, 1], LEVEL, [0, 0, 0], [0, 0, 0])
    c.joints(0.0, Q0)
    assert c.arm(0.0, True)[0]
    c.step(DT)
    c.dead_rotors = [0]  # (as a rotor loss leaves it)
    short = SimpleNamespace(allocation=SimpleNamespace(unallocated=np.array([5.0, 0, 0, 0, 0,
                                                                               0])))
    meas = c._measurement(DT)
    weight = (c.controller.model.mass + c.controller.payload.mass) * G
    c._last_out = short
    q = c._lean(0.1, meas)  # one time constant: the missing force over the weight
    assert c._lean_vec == pytest.approx((5.0 / weight, 0.0))
    R = rotation_rows(q.tolist())
    assert R[2] == pytest.approx(math.sin(math.atan(5.0 / weight)))  # body z toward +x
    for _ in range(20):
        q = c._lean(0.1, meas)
    assert tilt_of(q) == pytest.approx(FlightParams().lean_max)  # capped
    spinning = dataclasses.replace(meas, omega=np.array([0.0, 0.0, 1.0]))
    assert tilt_of(c._lean(0.1, spinning)) == 0.0  # a spinning ring: none
    c._lean_vec = (0.0, 0.0)
    c.controller.last.cog[2] = 0.0  # (the CoG on the ground)
    assert tilt_of(c._lean(0.1, meas)) == 0.0


def test_without_detection_the_same_loss_is_never_found_and_the_rotor_kept():
    """The guard of the test above can fail: detection off, no report, rotor still commanded."""
    rig = Rig(seed=11, rotor_fault_detection=False)
    rig.run(1.0)
    rig.kill(3)
    rig.run(2.0)
    assert rig.faults() == [] and rig.core.dead_rotors == []
    assert rig.steps[-1][1].thrusts[3] > 1.0


def test_no_rotor_loss_in_wind_a_move_or_with_an_unknown_payload():
    """A 5 N wind with gusts, a 1 m move and a 1 kg payload off-centre that the controller was
    not told about: disturbances, but none matches a rotor's column of Q."""
    rig = Rig(seed=5)
    rig.plant.set_external_forces(np.zeros((1, 3)), np.array([[5.0, -2.0, 0.0]]))
    rig.run(1.0)
    rig.core.target(rig.t, rig.t, rig.plant.cog_position() + [1.0, 0.0, 0.0], LEVEL)
    rig.run(3.0)
    rig.plant.attach(1.0, np.array([0.15, 0.0]))
    rig.run(6.0)
    assert rig.faults() == [], rig.faults()
    d = rig.core.detector
    assert d.rotor == -1 or d.share < d.min_loss or d.cosine < d.match


def test_a_rotor_dead_before_take_off_refuses_it_below_the_check_height():
    rig = Rig(z=0.0, seed=2, max_target_speed=0.3)
    rig.kill(5)
    rig.run(0.5)
    rig.core.target(rig.t, rig.t, rig.plant.cog_position() + [0.0, 0.0, 1.0], LEVEL)
    rig.run(10.0)
    z_max = max(c[2] for _, _, c, _, _ in rig.steps) - rig.start_cog[2]
    assert z_max <= 0.3, z_max
    kinds = [fault_kind(f) for _, f in rig.faults()]
    assert kinds == [TAKEOFF_REFUSED], rig.faults()
    assert not rig.core.armed and rig.steps[-1][1].mode == "disarmed"
    ev = rig.events()
    assert any(e.startswith("take-off refused: rotor 6 lost") for e in ev), ev
    assert any(e.startswith("failsafe landing: touched down (CoG") for e in ev), ev
    assert max(math.degrees(x) for *_, x, _ in rig.steps) <= 20.0
    # the next arming starts with all rotors again (the check runs again at take-off)
    assert rig.core.arm(rig.t, True)[0] and rig.core.dead_rotors == []
    assert bool(rig.core.controller.rotor_available.all())


# ------------------------------------------------------------------------------- the IMU
def test_inertial_estimator_integrates_the_gyro_leans_to_gravity_and_dead_reckons():
    ins = InertialEstimator(G, mocap_time=0.0, tilt_time=0.0)
    ins.odom([0, 0, 1], LEVEL, [0, 0, 0], math.inf)
    for k in range(801):  # 2 s at 400 Hz of 0.5 rad/s about z
        ins.imu(k / 400.0, [0.0, 0.0, 0.5], [0.0, 0.0, G], propagate=True)
    R = rotation_rows(ins.quat)
    assert math.atan2(R[3], R[0]) == pytest.approx(1.0, abs=1e-9)
    assert ins.position == pytest.approx([0.0, 0.0, 1.0], abs=1e-9)
    # the accelerometer's tilt: a 0.1 rad roll error decays with tilt_time (1 s)
    ins = InertialEstimator(G, mocap_time=0.0, tilt_time=1.0)
    ins.odom([0, 0, 0], [math.sin(0.05), 0.0, 0.0, math.cos(0.05)], [0, 0, 0], math.inf)
    for k in range(401):
        ins.imu(k / 400.0, [0.0, 0.0, 0.0], [0.0, 0.0, G], propagate=False)
    assert tilt_of(np.array(ins.quat)) == pytest.approx(0.1 * math.exp(-1.0), rel=0.05)
    # dead reckoning: 0.2 m/s^2 forward for 1 s
    ins = InertialEstimator(G, tilt_time=0.0)
    ins.odom([0, 0, 0], LEVEL, [0, 0, 0], math.inf)
    for k in range(401):
        ins.imu(k / 400.0, [0.0, 0.0, 0.0], [0.2, 0.0, G], propagate=True)
    assert ins.velocity[0] == pytest.approx(0.2, abs=1e-9)
    assert ins.position[0] == pytest.approx(0.1, abs=1e-6)


def test_imu_samples_are_checked_and_the_refused_counted():
    c = make()
    assert c.imu(0.0, [0.0, 0.1, 0.2], [0, 0, 10]) == ""  # ints taken
    assert c.imu(0.001, np.array([0, 0, 1]), np.array([0.0, 0.0, G])) == ""
    assert c.imu(0.002, (0.0, 0.0, 34.9), (0.0, 159.0, 0.0)) == ""
    refused = [c.imu(0.003, [math.nan, 0.0, 0.0], [0.0, 0.0, G]),
               c.imu(0.004, [0.0, 0.0, 0.0], [0.0, math.inf, G]),
               c.imu(0.005, [0.0, 0.0], [0.0, 0.0, G]),
               c.imu(0.006, [0.0, 0.0, 35.1], [0.0, 0.0, G]),
               c.imu(0.007, [0.0, 0.0, 0.0], [0.0, 0.0, 160.1])]
    assert refused[0] == "non-finite: gyro" and refused[1] == "non-finite: accel"
    assert refused[2] == "shape: gyro needs 3 values, got 2"
    assert refused[3] == "out of bounds: rate 35.1 rad/s > 35"
    assert refused[4] == "out of bounds: specific force 160 m/s^2 > 160"
    assert c.rejected_total("imu") == 5 and c.ins.samples == 3


def test_short_odom_loss_rides_through_without_a_failsafe():
    rig = Rig(seed=3)
    rig.run(1.0)
    rig.withhold.add("odom")
    rig.run(1.45)  # 0.45 s without odom
    rig.withhold.clear()
    rig.run(3.0)
    assert rig.faults() == [] and not rig.core.failsafe_active
    assert all(s.mode == "track" and s.armed for _, s, *_ in rig.steps)
    err = max(float(np.linalg.norm(c - rig.start_cog)) for _, _, c, _, _ in rig.steps)
    assert err < 0.03, err
    # the same gap without the IMU is a failsafe at odom_timeout
    rig = Rig(seed=3, imu=False)
    rig.run(1.0)
    rig.withhold.add("odom")
    rig.run(1.45)
    assert [fault_kind(f) for _, f in rig.faults()] == [ODOM_LOST]


def test_odom_lost_for_good_descends_on_the_imu_and_disarms_at_a_detected_touchdown():
    rig = Rig(seed=4)
    rig.run(1.0)
    rig.withhold.add("odom")
    rig.run(12.0)
    faults = rig.faults()
    assert [fault_kind(f) for _, f in faults] == [ODOM_LOST]
    assert faults[0][0] - 1.0 == pytest.approx(0.5, abs=2 * DT)  # odom_ride_through
    assert not rig.core.armed
    ev = rig.events()
    touch = [e for e in ev if e.startswith("failsafe landing: touched down (accelerometer")]
    assert len(touch) == 1 and not any("touched down (CoG" in e for e in ev), ev
    land = [(t, c, v) for t, s, c, _, v in rig.steps if s.mode == "land"]
    mid = [v[2] for t, c, v in land if land[0][0] + 1.5 <= t <= land[0][0] + 2.5]
    assert np.mean(mid) == pytest.approx(-0.3, abs=0.05)  # land_speed
    t_down = next(t for t, s, *_ in rig.steps if not s.armed)
    v_down = max(abs(v[2]) for t, _, _, _, v in rig.steps if t_down - 0.3 <= t <= t_down)
    assert v_down <= 1.0
    end = rig.steps[-1][2]
    assert float(np.hypot(*(end - rig.start_cog)[:2])) <= 0.5
    assert end[2] < 0.05


def test_imu_touchdown_needs_evidence():
    td = ImuTouchdown(G)
    m = 6.8
    # hovering or descending steadily: specific force g, thrust = weight: never
    assert not any(td.update(k * DT, G + 0.05, m * G, m, True) for k in range(2560))
    # an impact
    assert td.update(10.0, G + 6.0, m * G, m, True) and "impact" in td.reason
    # resting: thrust half the weight, no acceleration, for the hold time
    td.reset()
    got = [td.update(k * DT, G, 0.5 * m * G, m, True) for k in range(100)]
    first = got.index(True)
    assert first * DT == pytest.approx(td.hold, abs=DT) and "50% of the weight" in td.reason


# ------------------------------------------------------------ the target_pose stream
def test_a_target_stream_that_stops_lands_a_single_target_is_held():
    """target_pose at 25 Hz for 1 s, then none: the failsafe landing in the first cycle past
    target_stream_timeout (1 s), one target_stream_lost report. One target only (a single
    command) is held for 5 s; a stream from before a re-arm is not watched; 0 turns it off."""
    def fly(targets: list[float], timeout: float = 1.0, rearm_at: float | None = None) -> list:
        c = make(target_stream_timeout=timeout)
        c.odom(0.0, [0, 0, 1], LEVEL, [0, 0, 0], [0, 0, 0])
        c.joints(0.0, Q0)
        assert c.arm(0.0, True)[0]
        seen = []
        for k in range(1, 5 * 256):
            t = k * DT
            c.odom(t, [0, 0, 1], LEVEL, [0, 0, 0], [0, 0, 0])
            c.joints(t, Q0)
            while targets and targets[0] <= t:
                assert c.target(t, None, np.array([0.0, 0.0, 1.0]), LEVEL) == ""
                targets.pop(0)
            if rearm_at is not None and abs(t - rearm_at) < DT / 2:
                assert c.arm(t, False)[0] and c.arm(t, True)[0]
            seen.append((t, c.step(t)))
        return seen

    stream = [0.04 * i for i in range(1, 26)]  # the last at 1.0 s
    seen = fly(list(stream))
    faults = [(t, f) for t, s in seen for f in s.faults]
    assert [fault_kind(f) for _, f in faults] == [TARGET_STREAM_LOST]
    assert 2.0 < faults[0][0] <= 2.0 + DT
    assert next(s.mode for t, s in seen if t > faults[0][0]) == "land"
    for targets, kw in (([0.5], {}), (list(stream), {"timeout": 0.0}),
                        (list(stream), {"rearm_at": 1.5})):
        seen = fly(targets, **kw)
        assert not [f for _, s in seen for f in s.faults], kw
        assert all(s.mode == "track" for _, s in seen[-10:]), kw


# --------------------------------------------------------------- lost joint feedback
def test_joints_lost_extrapolate_toward_the_last_target_at_the_servo_speed_then_hold():
    c = make(joint_timeout=0.05, joint_ride_through=0.0)  # the failsafe at joint_timeout
    t = 0.0
    c.odom(t, [0, 0, 1], LEVEL, [0, 0, 0], [0, 0, 0])
    c.joints(t, Q0)
    assert c.arm(t, True)[0]
    target = Q0 + np.array([0.3, -0.15, 0.3, -0.15, 0.3, -0.15, 0.3, -0.15])
    assert c.joint_targets(t, target) == ""
    seen = {}
    for k in range(1, 257):
        t = k * DT
        c.odom(t, [0, 0, 1], LEVEL, [0, 0, 0], [0, 0, 0])
        s = c.step(t)
        seen[k] = (s, c.controller.state.q.copy())
    s, q = seen[26]  # 0.1 s: 0.1 rad along the way (servo_speed 1 rad/s, farthest joint)
    assert s.mode == "land" and np.allclose(q - Q0, (target - Q0) * (26 * DT / 0.3))
    assert np.allclose(seen[128][1], target)  # 0.5 s > its servo time 0.3 s: on the target
    assert np.allclose(seen[256][1], target)  # and held
    faults = [f for s, _ in seen.values() for f in s.faults]
    assert len(faults) == 1 and fault_kind(faults[0]) == JOINT_FEEDBACK_LOST
    assert "extrapolated toward the last joint target" in faults[0]
    assert np.allclose(quat_yaw_level(c.controller.target_quat), 0.0)  # upright


def test_a_joint_feedback_gap_up_to_the_ride_through_is_flown_on_the_extrapolated_form():
    """joint_states withheld 0.45 s: no failsafe, the form moves toward the last target at the
    servo speed meanwhile; withheld longer: the failsafe one step past joint_ride_through."""
    target = Q0 + np.array([0.3, -0.15, 0.3, -0.15, 0.3, -0.15, 0.3, -0.15])

    def fly(gap: float) -> list:
        c = make()
        c.odom(0.0, [0, 0, 1], LEVEL, [0, 0, 0], [0, 0, 0])
        c.joints(0.0, Q0)
        assert c.arm(0.0, True)[0] and c.joint_targets(0.0, target) == ""
        seen = []
        for k in range(1, 257):
            t = k * DT
            c.odom(t, [0, 0, 1], LEVEL, [0, 0, 0], [0, 0, 0])
            if t >= gap:  # back, on the target
                c.joints(t, target)
            s = c.step(t)
            seen.append((t, s, c.controller.state.q.copy()))
        return seen

    seen = fly(0.45)
    assert all(s.mode == "track" and s.armed and not s.faults for _, s, _ in seen)
    t, _, q = next(x for x in seen if x[0] >= 0.2)  # 0.2 s: 0.2 / 0.3 of the way
    assert np.allclose(q - Q0, (target - Q0) * (t / 0.3))
    seen = fly(1.0)
    t_f, s = next((t, s) for t, s, _ in seen if s.faults)
    assert t_f == pytest.approx(0.5 + DT, abs=DT) and s.mode == "land"
    assert [fault_kind(f) for _, s, _ in seen for f in s.faults] == [JOINT_FEEDBACK_LOST]


def test_the_failsafe_landing_levels_before_it_descends():
    """A landing that starts tilted holds its height while the tilt exceeds land_level_tilt
    (at most LAND_LEVEL_TIME s), then descends at land_speed; a level one descends at once."""

    def land(tilt: float) -> list[tuple[float, float]]:
        c = make()
        q = [math.sin(tilt / 2), 0.0, 0.0, math.cos(tilt / 2)]
        c.odom(0.0, [0, 0, 1], q, [0, 0, 0], [0, 0, 0])
        c.joints(0.0, Q0)
        assert c.arm(0.0, True)[0]
        out = []
        for k in range(1, 640):
            t = k * DT
            c.odom(t, [0, 0, 1], q, [0, 0, 0], [0, 0, 0])  # joint_states lost: the failsafe
            s = c.step(t)
            if s.mode == "land":
                out.append((t, float(c.controller.target_position[2])))
        return out

    tilted, level = land(math.radians(5.0)), land(math.radians(1.0))
    t0, z0 = tilted[0]
    assert t0 == pytest.approx(0.5 + DT, abs=DT) and level[0][0] == t0
    held = [z for t, z in tilted if t <= t0 + LAND_LEVEL_TIME]
    assert max(held) - min(held) == 0.0  # waits for the level it never reaches here
    t1, z1 = tilted[-1]
    assert z0 - z1 == pytest.approx(0.3 * (t1 - t0 - LAND_LEVEL_TIME), abs=0.3 * 2 * DT)
    t1, z1 = level[-1]
    assert level[0][1] - z1 == pytest.approx(0.3 * (t1 - level[0][0]), abs=0.3 * 2 * DT)


def quat_yaw_level(q: np.ndarray) -> float:
    """The tilt of a quaternion (0: level, any yaw)."""
    return tilt_of(np.asarray(q))


# ---------------------------------------------------------------------- servo fault
def _fly_planner(stuck: bool, near: float | None = None, **params) -> tuple[PlannerCore, list]:
    """20 Hz planner to the oval form; the servos follow the published targets with a 0.1 s lag
    or (``stuck``) joint 2 stays where it was, or (``near``) sticks once it is within ``near``
    rad of its goal."""
    pc = PlannerCore(MODEL, build(PlannerParams, params, "transformation_planner"))
    meas = Q0.copy()
    pc.joint_states(0.0, meas)
    pc.step(0.0)
    assert pc.target(0.0, OVAL) == []
    steps = []
    held = Q0[1] if stuck else None
    for k in range(1, 101):
        t = k * 0.05
        out = pc.step(t)
        steps.append((t, out, meas.copy()))
        if out.joint_targets is not None:
            follow = meas + (out.joint_targets - meas) * (1.0 - math.exp(-0.05 / 0.1))
            if held is None and near is not None and abs(follow[1] - OVAL[1]) < near:
                held = follow[1]
            if held is not None:
                follow[1] = held
            meas = follow
        pc.joint_states(t, meas)
    return pc, steps


def test_a_stuck_servo_stops_the_transformation_and_holds_the_measured_form():
    pc, steps = _fly_planner(stuck=True)
    faults = [(t, s.fault, m) for t, s, m in steps if s.fault]
    assert len(faults) == 1 and fault_kind(faults[0][1]) == SERVO_FAULT
    assert faults[0][1].startswith("servo_fault: joint 2 lags its commanded angle by")
    t_f = faults[0][0]
    held = [s.joint_targets for t, s, _ in steps if t >= t_f]
    assert all(np.array_equal(h, held[0]) for h in held) and pc.state == "fault"
    # the measured form at the fault, closed (the nearest closed ring; the bridge takes no other)
    assert float(np.max(np.abs(held[0] - faults[0][2]))) < 0.2
    assert form_metrics(MODEL, held[0], pc.planner.pairs).closure_position < 1e-6
    before = [s.joint_targets for t, s, _ in steps if t < t_f][-1]
    assert float(np.max(np.abs(before - held[0]))) > 0.1  # not the commanded one
    assert pc.target(6.0, Q0)[0].startswith("servo fault latched")
    plan = next(s for s in pc.diagnostics(6.0) if s.name == "plan")
    assert plan.level == 2 and plan.values["servo_fault"].startswith("joint 2")


def test_a_healthy_lagging_servo_is_no_fault():
    pc, steps = _fly_planner(stuck=False)
    assert [s.fault for _, s, _ in steps if s.fault] == [] and pc.state == "reached"


def test_a_servo_stuck_near_its_goal_is_found_once_its_command_stands_still():
    """Stuck 0.05 rad short of its goal: it never lags by servo_fault_error (0.2 rad), but once
    the commanded form stands still it stays off it by more than servo_hold_error."""
    pc, steps = _fly_planner(stuck=False, near=0.05)
    faults = [(t, s.fault) for t, s, _ in steps if s.fault]
    assert len(faults) == 1 and faults[0][1].startswith(
        "servo_fault: joint 2 lags its commanded angle by 0.0"), faults
    assert "servo_hold_error (standing still) 0.01 for 0.5" in faults[0][1]
    still = next(t for (t, s, _), (_, s1, _) in itertools.pairwise(steps)
                 if s.joint_targets is not None and np.array_equal(s.joint_targets,
                                                                   s1.joint_targets))
    assert 0.5 <= faults[0][0] - still <= 0.5 + 0.15, (still, faults)  # + 2 steps at most
    lag = [float(np.max(np.abs(m - s.joint_targets))) for _, s, m in steps
           if s.joint_targets is not None]
    assert max(lag) < 0.2  # the moving bound alone never sees it
    # the guard can fail: with the stand-still bound as loose as the moving one, never found
    pc, steps = _fly_planner(stuck=False, near=0.05, servo_hold_error=0.2)
    assert [s.fault for _, s, _ in steps if s.fault] == [] and pc.state == "reached"


def _held_still_with_a_residual(u_i: float, loss: float = 3.1, rotor: int = 5) -> tuple:
    """A detector fed a robot held still at 1 m in the octagon for 4 s: the allocation commands
    the hover wrench, then from 2 s on ``loss`` N more along rotor ``rotor``'s column of Q that
    never shows (the wrench residual a loss of ``loss`` N of that rotor gives), while that
    rotor's command is ``u_i`` N. Returns (first detection or -1, the suspect's share)."""
    st = MODEL.update(Q0)
    Q = st.Q
    mass = MODEL.mass
    hover = np.array([0.0, 0.0, mass * G, 0.0, 0.0, 0.0])  # the weight, body = world axes
    thrusts = [8.0] * 8
    thrusts[rotor] = u_i
    det = RotorFaultDetector(match=0.9, min_loss=0.3, min_thrust=2.0, hold=0.1,
                             thrust_lag=0.03)
    rows = Q.tolist()
    R = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    found, t = -1, 0.0
    for k in range(1, int(4.0 / DT) + 1):
        t = k * DT
        applied = hover + (loss * Q[:, rotor] if t >= 2.0 else 0.0)
        got = det.update(t, DT, mass, G, R, [0.0, 0.0, 1.0], [0.0, 0.0, 0.0],
                         [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], applied.tolist(),
                         thrusts, rows, [True] * 8, True)
        if got >= 0 and found < 0:
            found = got
    return found, det.share


def test_a_rotor_is_never_blamed_for_more_thrust_than_it_was_commanded(monkeypatch):
    """The same 3.1 N residual along rotor 6's column: with 8 N commanded it is that rotor's
    loss (share about 0.37); with 0.4 N commanded it cannot be (the fit needs several times the
    command: another force, e.g. a controller oscillating on late inputs, whose residual once
    dropped a healthy rotor). The guard can fail: without the bound the 0.4 N rotor is
    blamed."""
    from halo_ros.core import faults

    found, share = _held_still_with_a_residual(8.0)
    assert found == 5 and 0.3 <= share <= 0.5, (found, share)
    found, share = _held_still_with_a_residual(0.4)
    assert found == -1 and share > faults.MAX_SHARE, (found, share)
    monkeypatch.setattr(faults, "MAX_SHARE", math.inf)
    assert _held_still_with_a_residual(0.4)[0] == 5


# ------------------------------------------------------------- an operator's land request
def test_an_operator_land_request_lands_where_it_is_and_disarms_at_touchdown():
    """Hovering at 1 m, a target 1 m away held: land() descends where it is (x/y within
    5 cm), at land_speed (0.3 m/s; 15 % more as the descent starts), level, disarms at the
    touchdown, reports no fault; a
    second call says it is landing; disarmed it is refused."""
    rig = Rig(z=1.0)
    rig.run(1.0)
    x0 = rig.plant.cog_position()[:2].copy()
    assert rig.core.land(rig.t) == (True, "landing at 0.3 m/s")
    assert rig.core.land(rig.t) == (True, "already landing (requested at 1.00 s)")

    def target_far(r) -> None:  # the sender goes on asking for 1 m away
        r.core.target(r.t, None, np.array([1.0, 0.0, 1.0]), LEVEL)

    rig.run(8.0, each=target_far)
    after = [(t, s, c, tilt, v) for t, s, c, tilt, v in rig.steps if t > 1.0]
    down = next(k for k, x in enumerate(after) if not x[1].armed)
    assert after[down][1].mode == "landed" and after[down][0] < 7.0
    assert min(v[2] for *_, v in after[:down]) >= -1.2 * 0.3   # 0.345 m/s as it starts
    touch = next(k for k, x in enumerate(after) if x[2][2] <= 0.02)
    assert after[touch][4][2] >= -1.02 * 0.3                 # at the ground: land_speed
    assert max(float(np.linalg.norm(c[:2] - x0)) for _, _, c, _, _ in after[:down]) < 0.05
    assert max(tilt for _, _, _, tilt, _ in after) < math.radians(3.0)
    assert rig.faults() == []
    assert any(e.startswith("landing: ") for e in rig.events())
    assert rig.core.land(rig.t) == (False, "not armed")
    assert rig.core.land_request == ""


def test_odom_lost_during_a_battery_landing_is_reported_and_the_landing_goes_on():
    """A critical pack lands the robot from the 1 m hover (``failsafe`` cut configured: the
    battery always lands); odom stops 1.4 s into the descent. The loss was not reported (one
    battery_low, then the landing went over to the IMU silently); it is one odom_lost report
    naming the landing under way, the landing goes on on the IMU (no cut), at land_speed."""
    rig = Rig(z=1.0, failsafe="cut")

    def pack(r) -> None:
        r.core.battery_voltage(r.t, 22.0 if r.t < 1.0 else 18.0)
        if r.t > 4.0:
            r.withhold.add("odom")

    rig.run(8.0, each=pack)
    faults = rig.faults()
    assert [fault_kind(f) for _, f in faults] == [BATTERY_LOW, ODOM_LOST], faults
    assert faults[1][1].startswith("odom_lost: odom stale (0.504 s) during the failsafe landing "
                                   "(battery critical at 19.7")
    assert "the landing goes on on the IMU" in faults[1][1]
    assert not rig.steps[-1][1].armed and rig.plant.cog_position()[2] < 0.02
    assert min(v[2] for *_, v in rig.steps) >= -1.2 * 0.3
