"""FlightCore on a fake clock (plain floats): arming, input rules, envelope, failsafe, crash.

Times are binary fractions (period 1/256 s, timeouts multiples of it) so a deadline comparison
on the fake clock is exact.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from halo_ros.core.allocation import Allocator
from halo_ros.core.config import ConfigError, RobotParams
from halo_ros.core.flight_core import (
    FlightCore,
    FlightParams,
    SetpointLimiter,
    _equal,
    slew,
    tilt_of,
)
from halo_ros.core.model import RobotModel
from halo_ros.core.params import build
from halo_ros.core.rotation import quat_from_euler, quat_to_matrix
from halo_ros.sim.plant import Plant, PlantConfig

ROBOT = RobotParams()
MODEL = RobotModel(ROBOT)
Q0 = MODEL.regular_polygon()
MASS = ROBOT.total_mass
G = ROBOT.gravity
DT = 1.0 / 256.0           # s, control period of these tests (exact in binary)
TIMEOUT = 32 * DT          # s, 0.125: input timeout of the deadline tests
LEVEL = np.array([0.0, 0.0, 0.0, 1.0])
KEY_FORMS = {
    "octagon": Q0,
    "oval": np.array([1.2, 0.3707963267948966, 0.3707963267948966, 1.2,
                      1.2, 0.3707963267948966, 0.3707963267948966, 1.2]),
    "bean": np.array([0.7366993449438801, 1.080940606273179, 1.2241880006151231,
                      -0.3639393187292964, 1.2268343550992045, 1.081687097249336,
                      0.7328342756089642, 0.5639409461191953]),
}


def make(**values) -> FlightCore:
    values = {"rate_hz": 256.0, **values}
    return FlightCore(ROBOT, build(FlightParams, values, "flight_controller"))


def feed(c: FlightCore, t: float, z: float = 1.0, quat=LEVEL, v=(0.0, 0.0, 0.0),
         joints: bool = True) -> None:
    assert c.odom(t, [0.0, 0.0, z], quat, v, [0.0, 0.0, 0.0]) == ""
    if joints:
        assert c.joints(t, Q0) == ""


def armed(t: float = 0.0, **values) -> FlightCore:
    c = make(**values)
    feed(c, t)
    ok, msg = c.arm(t, True)
    assert ok, msg
    return c


def hover_cog(z: float = 1.0) -> np.ndarray:
    return MODEL.cog(Q0) + [0.0, 0.0, z]


# ------------------------------------------------------------------------ parameters
def test_params_schema_rules_are_one_line_errors():
    p = build(FlightParams, {}, "flight_controller")
    assert p.rate_hz == 200.0 and p.failsafe == "land"
    cases = [({"ki_pos": [0.3, 40.0, 0.5]}, "kd*kp > ki"),
             ({"max_target_tilt": 0.3, "max_tilt": 0.25}, "must be below max_tilt"),
             ({"failsafe": "flip"}, "flight_controller.failsafe: must be one of land, cut"),
             ({"odom_timeout": math.nan}, "flight_controller.odom_timeout: must be finite"),
             ({"kp_pos": [1.0, 2.0]}, "flight_controller.kp_pos: must have 3 entries")]
    for values, message in cases:
        with pytest.raises(ConfigError) as err:
            build(FlightParams, values, "flight_controller")
        assert message in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_set_params_reaches_the_controller():
    c = armed()
    p = build(FlightParams, {"kp_pos": [8.0, 8.0, 7.0], "allocation": "pseudo_inverse",
                             "payload_mass": 2.0, "land_speed": 0.5}, base=c.params)
    c.set_params(p)
    assert c.controller.gains.kp_pos == (8.0, 8.0, 7.0)
    assert c.controller.allocation_method == "pseudo_inverse"
    assert c.controller.payload.mass == 2.0 and c.controller.params is p
    feed(c, DT)
    step = c.step(DT)
    assert step.wrench[2] == pytest.approx((MASS + 2.0) * G, rel=1e-6)


def test_default_max_target_tilt_is_holdable_in_the_key_forms():
    """The hover wrench R^T M g z at the default max_target_tilt (5 deg), in 36 tilt directions,
    is allocated within 0..16.5 N in the octagon, oval and bean forms; at 10 deg the octagon
    cannot hold every direction (the bound is not vacuous)."""
    tilt = FlightParams().max_target_tilt
    assert tilt == pytest.approx(math.radians(5.0))

    def feasible(q: np.ndarray, angle: float) -> bool:
        st = MODEL.update(q)
        al = Allocator(ROBOT.thrust_min, ROBOT.thrust_max)
        al.update(st.Q, st.Q_pinv, st.manipulability)
        for az in np.linspace(0.0, 2.0 * math.pi, 36, endpoint=False):
            axis = np.array([math.cos(az), math.sin(az), 0.0])
            K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]],
                          [-axis[1], axis[0], 0]])
            R = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K
            wrench = np.concatenate([R.T @ [0.0, 0.0, MASS * G], np.zeros(3)])
            if not al.allocate(wrench).feasible:
                return False
        return True

    for name, q in KEY_FORMS.items():
        assert feasible(q, tilt), name
    assert not feasible(Q0, math.radians(10.0))


# ---------------------------------------------------------------------------- arming
def test_arming_refusals_name_the_reason():
    c = make(odom_timeout=TIMEOUT, joint_timeout=TIMEOUT)
    ok, msg = c.arm(0.0, True)
    assert not ok and "odom is stale or missing" in msg
    assert c.odom(0.0, [0, 0, 1], LEVEL, [0, 0, 0], [0, 0, 0]) == ""
    ok, msg = c.arm(0.0, True)
    assert not ok and "joint_states are stale or missing" in msg
    assert c.joints(0.0, Q0) == ""
    ok, msg = c.arm(TIMEOUT + DT, True)  # both older than the timeout
    assert not ok and "odom is stale" in msg and "0.129" in msg
    feed(c, 1.0, quat=quat_from_euler(math.radians(70.0), 0.0, 0.0))
    ok, msg = c.arm(1.0, True)
    assert not ok and "tilted 70.0 deg > max_tilt 57.3" in msg
    c.set_params(build(FlightParams, {"min_manipulability": 2.0}, base=c.params))
    feed(c, 2.0)
    ok, msg = c.arm(2.0, True)  # the octagon's w is 1.68
    assert not ok and "singular form: w = 1.68" in msg
    step = c.step(2.0)
    assert not step.armed and np.all(step.thrusts == 0.0) and step.wrench is None
    assert [e for e in step.events if e.startswith("arming refused")] != []
    c.set_params(build(FlightParams, {"min_manipulability": 0.1}, base=c.params))
    assert c.arm(2.0, True) == (True, "armed")
    assert c.arm(2.0, True) == (True, "already armed")
    assert c.arm(2.0, False) == (True, "disarmed")
    assert c.arm(2.0, False) == (True, "already disarmed")


def test_armed_hover_wrench_and_disarmed_zeros():
    c = armed()
    feed(c, DT)
    step = c.step(DT)
    assert step.armed and step.mode == "track"
    assert step.wrench[:3] == pytest.approx([0.0, 0.0, MASS * G], abs=1e-9)
    # level hover in the octagon: thrust sum = M g / cos(20 deg)
    assert float(np.sum(step.thrusts)) == pytest.approx(MASS * G / math.cos(ROBOT.rotor_tilt),
                                                        rel=1e-6)
    assert np.all((step.thrusts >= 0.0) & (step.thrusts <= 16.5))
    c.arm(DT, False)
    step = c.step(2 * DT)
    assert not step.armed and step.wrench is None and np.all(step.thrusts == 0.0)
    assert "disarmed: disarm requested" in step.events


def test_arming_resets_the_target_to_hold_here():
    c = make()
    feed(c, 0.0, z=0.7)
    assert c.target(0.0, None, [5.0, 5.0, 2.0], LEVEL) == ""  # sent while disarmed
    assert c.arm(0.0, True)[0]
    feed(c, DT, z=0.7)
    step = c.step(DT)
    assert step.setpoint == pytest.approx(hover_cog(0.7), abs=1e-12)
    assert np.allclose(c.controller.target_position, hover_cog(0.7), atol=1e-12)


# -------------------------------------------------------------------------- failsafe
def run_until_stale(c: FlightCore, t_stop_odom: float, t_end: float, joints_too: bool = False
                    ) -> list[tuple[float, object]]:
    """Step every DT; odom (and joints unless ``joints_too``) fed until ``t_stop_odom``."""
    steps = []
    k = 1
    while k * DT <= t_end:
        t = k * DT
        if t <= t_stop_odom:
            assert c.odom(t, [0, 0, 1], LEVEL, [0, 0, 0], [0, 0, 0]) == ""
        if not joints_too or t <= t_stop_odom:
            assert c.joints(t, Q0) == ""
        steps.append((t, c.step(t)))
        k += 1
    return steps


def test_failsafe_cut_in_the_first_step_past_the_deadline():
    c = armed(failsafe="cut", odom_timeout=TIMEOUT, joint_timeout=1.0)
    steps = run_until_stale(c, 1.0, 1.5)
    live = [t for t, s in steps if s.armed]
    assert live[-1] == 1.0 + TIMEOUT  # age == timeout is not stale yet
    first_off = next((t, s) for t, s in steps if not s.armed)
    assert first_off[0] == 1.0 + TIMEOUT + DT
    assert np.all(first_off[1].thrusts == 0.0) and first_off[1].wrench is None
    events = [e for _, s in steps for e in s.events]
    assert [e for e in events if e.startswith("failsafe")] == [("failsafe cut: odom stale "
                                                               "(0.129 s): motors off, "
                                                               "disarm")]
    assert any(e.startswith("disarmed: failsafe cut") for e in events)
    control = {s.name: s for s in c.diagnostics(1.5)}["control"]
    assert control.level == 2 and control.values["failsafe_first_cycle"] is True
    assert control.values["failsafe_overrun_ms"] == pytest.approx(1e3 * DT)
    assert all(np.all(s.thrusts == 0.0) for t, s in steps if t > 1.0 + TIMEOUT)
    ok, _msg = c.arm(1.5, False)  # acknowledging clears the latch
    assert ok and c.failsafe_active == ""


def test_failsafe_land_open_loop_dead_reckons_and_disarms_at_touchdown():
    """Odom lost at z = 1 m: thrust M (g - land_accel) while accelerating to land_speed (0.3 s
    at 1 m/s^2), then M g; disarmed at the dead-reckoned touchdown: 0.3 + (1 - 0.045) / 0.3 s
    after the failsafe start, within one step."""
    c = armed(failsafe="land", odom_timeout=TIMEOUT, joint_timeout=10.0)
    steps = run_until_stale(c, 1.0, 6.0)
    t_fs = 1.0 + TIMEOUT + DT
    ramp = [s for t, s in steps if t_fs <= t < t_fs + 0.29]
    assert ramp and all(s.mode == "land_open_loop" for s in ramp)
    assert all(s.wrench[2] == pytest.approx(MASS * (G - 1.0), rel=1e-9) for s in ramp)
    coast = [s for t, s in steps if t_fs + 0.31 < t < t_fs + 3.0]
    assert all(s.wrench[2] == pytest.approx(MASS * G, rel=1e-9) for s in coast)
    t_off = next(t for t, s in steps if not s.armed)
    assert t_off - t_fs == pytest.approx(0.3 + 0.955 / 0.3, abs=DT)
    events = [e for _, s in steps for e in s.events]
    # no pose feedback: the log says the descent ended by dead reckoning, never "touched down"
    assert not any("touched down" in e for e in events), events
    assert any(e.startswith("failsafe landing: the open-loop descent reached ground_z by dead "
                            "reckoning") for e in events), events
    assert any(e.startswith("disarmed: failsafe landing ended: the open-loop") for e in events)


def test_failsafe_land_closed_loop_with_a_plant():
    """Joint states lost while odom flows: the closed-loop landing descends at land_speed from
    1.2 m (the target moves down at 0.3 m/s) and disarms on touchdown with zero thrust."""
    p = Plant(config=PlantConfig(ground=True), base_position=[0.0, 0.0, 1.2])
    st = p.model.update(p.joint_angles())
    p.reset(base_position=[0.0, 0.0, 1.2],
            thrusts=st.Q_pinv @ np.array([0, 0, p.model.mass * G, 0, 0, 0]))
    c = make(failsafe="land", odom_timeout=TIMEOUT, joint_timeout=TIMEOUT)
    t = 0.0
    pos, quat = p.base_pose()
    v, w = p.base_twist()
    c.odom(t, pos, quat, p.rotation().T @ v, w)
    c.joints(t, p.joint_angles())
    assert c.arm(t, True)[0]
    log = []
    for k in range(1, round(7.0 / DT)):
        t = k * DT
        p.advance_to(t)
        pos, quat = p.base_pose()
        v, w = p.base_twist()
        assert c.odom(t, pos, quat, p.rotation().T @ v, w) == ""
        if t <= 0.5:
            c.joints(t, p.joint_angles())
        step = c.step(t)
        p.set_thrust_commands(step.thrusts)
        log.append((t, step, p.ring_cog_position()[2]))
        if not step.armed:
            break
    modes = {s.mode for _, s, _ in log}
    assert "land" in modes and log[-1][1].mode == "landed" and not log[-1][1].armed
    assert np.all(log[-1][1].thrusts == 0.0)
    t_fs = next(t for t, s, _ in log if s.mode == "land")
    mid = [(t, z) for t, s, z in log if t_fs + 1.0 <= t <= t_fs + 2.5]
    speed = (mid[0][1] - mid[-1][1]) / (mid[-1][0] - mid[0][0])
    assert speed == pytest.approx(0.3, abs=0.03)
    assert log[-1][2] < 0.05 + 0.02  # touched down
    events = [e for _, s, _ in log for e in s.events]
    touch = [e for e in events if e.startswith("failsafe landing: touched down (CoG ")]
    assert len(touch) == 1, events  # a detected touchdown, with its height and speed
    z_above = float(touch[0].split("(CoG ")[1].split(" m")[0])
    assert -0.01 <= z_above <= 0.05  # within touchdown_height (contact compresses ~1 mm)


def test_a_failsafe_landing_without_any_measurement_never_says_touched_down():
    """Inputs stale before the first step after arming (no good measurement in any step):
    motors off at once, and the log says there was nothing to land from."""
    c = armed(failsafe="land", odom_timeout=TIMEOUT, joint_timeout=TIMEOUT)
    steps = [(t, c.step(t)) for t in (TIMEOUT + DT, TIMEOUT + 2 * DT)]
    events = [e for _, s in steps for e in s.events]
    assert not any("touched down" in e for e in events), events
    assert any(e == "failsafe landing: no measurement to land from: motors off, touchdown not "
                    "detected" for e in events), events
    assert not steps[-1][1].armed and np.all(steps[-1][1].thrusts == 0.0)


# ----------------------------------------------------------------- joint extrapolation
def test_joints_carried_forward_along_their_velocity_at_most_the_prediction_limit():
    c = armed(joint_timeout=1.0, odom_timeout=1.0)
    qd = np.full(8, 0.1)
    qd[0] = -0.1
    assert c.joints(0.0, Q0, qd) == ""
    for t, age in ((0.0625, 0.0625), (0.5, 0.15)):
        feed(c, t, joints=False)
        c.step(t)
        assert np.allclose(c.controller.state.q, Q0 + qd * age, atol=1e-12), t
    near = Q0.copy()
    near[1] = ROBOT.joint_max - 0.01
    assert c.joints(1.0, near, qd) == ""
    feed(c, 1.1, joints=False)
    c.step(1.1)
    assert c.controller.state.q[1] == ROBOT.joint_max  # clipped to the range
    bad = qd.copy()
    bad[3] = 50.0  # faster than max_joint_speed: velocities dropped, angles kept
    assert c.joints(1.2, Q0, bad) == "" and c.dropped_joint_velocities == 1
    feed(c, 1.3, joints=False)
    c.step(1.3)
    assert np.array_equal(c.controller.state.q, Q0)
    for k, v in enumerate((math.nan, math.inf, -math.inf)):  # not finite: dropped, angles kept
        bad = qd.copy()
        bad[2] = v
        assert c.joints(1.4 + k, Q0, bad) == "" and c.dropped_joint_velocities == 2 + k


# ------------------------------------------------------------------------ input rules
def test_target_refusals_are_counted_by_reason():
    c = armed()
    hold = c.setpoint.goal.copy()
    flip = quat_from_euler(math.pi, 0.0, 0.0)
    bad = [([0, 0, 1], quat_from_euler(math.pi / 2, 0.0, 0.0), "world", ("tilt: attitude "
            "tilted 90.0 deg")),
           ([0, 0, 1], flip, "world", "tilt: attitude tilted 180.0 deg"),
           ([0, 0, 1], quat_from_euler(0.0, math.radians(6.0), 0.3), "world", "tilt"),
           ([math.nan, 0, 1], LEVEL, "world", "non-finite: position"),
           ([1e300, 0, 1], LEVEL, "world", "out of bounds: position"),
           ([0, 0, 1], LEVEL, "map", "frame: frame_id 'map' != 'world'"),
           ([0, 0, 1], [0.0, 0.0, 0.0, 0.0], "world", "quaternion: orientation norm 0")]
    for pos, quat, frame, reason in bad:
        got = c.target(0.01, None, pos, quat, frame)
        assert got.startswith(reason), (got, reason)
    assert np.array_equal(c.setpoint.goal, hold)  # nothing refused reached the setpoint
    assert c.rejected["target_pose"] == {"tilt": 3, "non-finite": 1, "out of bounds": 1,
                                         "frame": 1, "quaternion": 1}
    assert c.target(0.02, None, [0, 0, 1], quat_from_euler(math.radians(4.0), 0.0, 1.0)) == ""
    step = c.step(0.02)
    refusals = [e for e in step.events if e.startswith("refused target_pose")]
    assert len(refusals) == 5  # one log line per reason (throttled to one per 5 s each)
    inputs = {s.name: s for s in c.diagnostics(0.02)}["inputs"]
    assert inputs.level == 1 and inputs.values["rejected_target_pose"] == 7
    assert inputs.values["rejected_target_pose_tilt"] == 3


def test_a_fast_odom_is_taken_and_reported_never_refused():
    """A robot that really moves at 30 m/s (or tumbles at 40 rad/s) must stay controlled: its
    odom is taken (the controller brakes on it), counted and reported, not refused into a
    stale-odom failsafe."""
    c = make()
    assert c.odom(0.0, [0, 0, 1], LEVEL, [0, 0, 30.0], [0, 0, 0]) == ""
    assert c.odom(0.01, [0, 0, 1.3], LEVEL, [0, 0, 1.0], [0, 40.0, 0]) == ""
    assert c.rejected_total("odom") == 0 and c.odom_overspeed == 2
    assert c.odom(0.02, [0, 0, 1.31], LEVEL, [0, 0, 1.0], [0, 0, 0]) == ""
    assert c.odom_overspeed == 2
    inputs = {s.name: s for s in c.diagnostics(0.02)}["inputs"]
    assert inputs.level == 1 and inputs.values["odom_overspeed"] == 2
    assert sum("beyond the envelope" in e for e in c._events) == 1  # logged once per 5 s


def test_odom_and_joint_refusals_absurd_finite_values_like_nan():
    c = make()
    bad_odom = [
        ({"p": [math.nan, 0, 1]}, "non-finite: position"),
        ({"p": [1e300, 0, 1]}, "out of bounds: position"),
        ({"w": [0, math.inf, 0]}, "non-finite: angular velocity"),
        ({"q": [0, 0, 0, 0.5]}, "quaternion: orientation norm 0.5"),
        ({"frame": "map"}, "frame: frame_id 'map'"),
        ({"child": "link3"}, "frame: child_frame_id 'link3'"),
    ]
    for kw, reason in bad_odom:
        got = c.odom(0.0, kw.get("p", [0, 0, 1]), kw.get("q", LEVEL), kw.get("v", [0, 0, 0]),
                     kw.get("w", [0, 0, 0]), kw.get("frame", "world"), kw.get("child",
                                                                          "base_link"))
        assert got.startswith(reason), (got, reason)
    assert c.rejected["odom"] == {"non-finite": 2, "out of bounds": 1, "quaternion": 1,
                                  "frame": 2}
    far = Q0.copy()
    far[2] = ROBOT.joint_max + 0.2
    assert c.joints(0.0, far).startswith("range: joint(s) [3]")
    assert c.joints(0.0, np.full(8, math.nan)).startswith("non-finite")
    assert c.joints(0.0, Q0[:7]).startswith("shape")
    assert c.refuse(0.0, "joint_states", "names", "joint 'joint2' appears twice") \
        == "names: joint 'joint2' appears twice"
    assert c.rejected["joint_states"] == {"range": 1, "non-finite": 1, "shape": 1, "names": 1}
    ok, msg = c.arm(0.0, True)  # nothing was accepted
    assert not ok and "odom is stale or missing" in msg
    inputs = {s.name: s for s in c.diagnostics(0.0)}["inputs"]
    assert inputs.values["rejected_odom"] == 6 and inputs.values["rejected_joint_states"] == 4
    assert inputs.values["rejected_odom_out_of_bounds"] == 1
    assert "appears twice" in inputs.values["last_reject_joint_states"]


# ------------------------------------------------------------------- flight envelope
def test_setpoint_of_a_3m_step_is_speed_and_accel_bounded():
    """A 3 m step: the setpoint the controller tracks moves at <= max_target_speed (1 m/s) and
    changes speed at <= max_target_accel (2 m/s^2); it arrives in 3.5 s (0.5 s ramps) without
    overshoot."""
    c = armed()
    goal = hover_cog() + [3.0, 0.0, 0.0]
    assert c.target(0.0, None, goal, LEVEL) == ""
    sps = []
    for k in range(1, round(5.0 / DT)):
        t = k * DT
        feed(c, t)
        sps.append(c.step(t).setpoint)
    sp = np.array(sps)
    v = np.diff(sp, axis=0) / DT
    speed = np.linalg.norm(v, axis=1)
    assert speed.max() <= 1.0 + 1e-9 and speed.max() > 0.99
    accel = np.linalg.norm(np.diff(v, axis=0), axis=1) / DT
    assert accel.max() <= 2.0 + 1e-6
    assert np.max(sp[:, 0] - goal[0]) <= 1e-9  # no overshoot
    arrive = DT * (1 + np.argmax(np.linalg.norm(sp - goal, axis=1) < 1e-6))
    assert arrive == pytest.approx(3.5, abs=0.05)


@pytest.mark.parametrize("streamed", [pytest.param(False, marks=pytest.mark.slow), True])
@pytest.mark.parametrize("axis", [0, pytest.param(2, marks=pytest.mark.slow)])
def test_the_setpoint_of_a_10m_step_never_exceeds_the_speed_limit(axis, streamed):
    """A 10 m step (x, and up in z), sent once or streamed at ~51 Hz from a hover target:
    the commanded setpoint velocity (the limiter's, fed to the controller) peaks at <= 1 %
    above max_target_speed 1 m/s on the fake clock, and the setpoint arrives without
    overshoot. (A step sent once is flown by default in the 3 m step test, with the speed
    <= 1 m/s + 1e-9 and the acceleration bounded.)"""
    c = armed()
    start = hover_cog()
    goal = start + np.eye(3)[axis] * 10.0
    peak, sps = 0.0, []
    for k in range(1, round(13.0 / DT)):
        t = k * DT
        feed(c, t)
        if (k == 1 and not streamed) or (streamed and k % 5 == 0):
            assert c.target(t, t if streamed else None,
                            start if streamed and t < 1.0 else goal, LEVEL) == ""
        step = c.step(t)
        peak = max(peak, float(np.linalg.norm(c.controller.target_velocity)))
        sps.append(step.setpoint)
    v = np.linalg.norm(np.diff(np.array(sps), axis=0), axis=1) / DT
    assert 0.99 < peak <= 1.01 and v.max() <= 1.01, (streamed, peak, v.max())
    assert np.linalg.norm(sps[-1] - goal) < 1e-6
    assert np.max(np.array(sps)[:, axis] - goal[axis]) <= 1e-9


def test_a_target_under_the_ground_is_refused_and_the_previous_one_kept():
    """ground_z 0, max_target_depth 0.1: a CoG target at -0.5 m is refused (one-line reason,
    counted), the goal stays the previous one and the setpoint never goes below -0.1 m; the
    mission's landing setpoint (0.05 m under the take-off height) is accepted."""
    c = armed()
    hold = c.setpoint.goal.copy()
    reason = c.target(0.0, None, [0.0, 0.0, -0.5], LEVEL)
    assert reason.startswith("under the ground: CoG z -0.5 m < ground_z 0 - max_target_depth "
                             "0.1") and "\n" not in reason
    assert c.rejected["target_pose"] == {"under the ground": 1}
    assert np.array_equal(c.setpoint.goal, hold)
    events = c.step(DT).events
    assert any(e.startswith("refused target_pose (under the ground") for e in events)
    for k in range(2, round(3.0 / DT)):
        feed(c, k * DT)
        assert c.step(k * DT).setpoint[2] == pytest.approx(hold[2])
    assert c.target(3.0, None, [0.0, 0.0, -0.05], LEVEL) == ""
    assert c.armed


def test_a_3m_step_is_flown_within_the_speed_bound_with_a_plant():
    """Closed loop with the plant: the CoG's peak speed on a 3 m step stays below 1.25 x
    max_target_speed (measured 1.20: the PID lags the 2 m/s^2 ramp by ~a / kp and catches up;
    an unbounded step reaches 3.2 m/s); it ends within 2 cm of the goal."""
    p, c, sense = _plant_core(1.5)
    goal = p.ring_cog_position() + [3.0, 0.0, 0.0]
    assert c.target(0.0, None, goal, LEVEL) == ""
    cog = []
    for k in range(1, round(6.0 / DT)):
        t = k * DT
        p.advance_to(t)
        sense(t)
        step = c.step(t)
        assert step.armed
        p.set_thrust_commands(step.thrusts)
        cog.append(p.ring_cog_position())
    cog = np.array(cog)
    speed = np.linalg.norm(np.diff(cog, axis=0), axis=1) / DT
    assert speed.max() < 1.25
    assert np.linalg.norm(cog[-1] - goal) < 0.02


@pytest.mark.slow  # long plant run; the streamed min-jerk feed-forward test stays
def test_a_streamed_target_is_followed_with_its_velocity():
    """A target streamed at 50 Hz moving at 0.4 m/s: the setpoint moves with it (feed-forward)
    and lags it by < 1 cm once the ramp is over."""
    c = armed()
    start = hover_cog()
    lag = []
    for k in range(1, round(3.0 / DT)):
        t = k * DT
        feed(c, t)
        if k % 5 == 0:  # ~51 Hz, stamped with the send time
            assert c.target(t, t, start + [0.4 * t, 0.0, 0.0], LEVEL) == ""
        step = c.step(t)
        if t > 1.5:
            lag.append(start[0] + 0.4 * t - step.setpoint[0])
            assert np.linalg.norm(c.setpoint.velocity - [0.4, 0, 0]) < 0.05
    assert max(abs(x) for x in lag) < 0.01


def test_a_yaw_step_is_slewed_at_the_rate_bound():
    """A 180 deg yaw step (level, so accepted): the attitude setpoint turns at <= 1 rad/s
    (max_target_rate) about z, staying level, and arrives after pi s."""
    c = armed()
    goal = quat_from_euler(0.0, 0.0, math.pi - 1e-9)
    assert c.target(0.0, None, hover_cog(), goal) == ""
    yaws = []
    for k in range(1, round(4.0 / DT)):
        t = k * DT
        feed(c, t)
        c.step(t)
        assert tilt_of(c.setpoint_quat) < 1e-9
        R = quat_to_matrix(c.setpoint_quat)
        yaws.append(math.atan2(R[1, 0], R[0, 0]))
    rates = np.abs(np.diff(np.unwrap(yaws))) / DT
    assert rates.max() <= 1.0 + 1e-6 and rates.max() > 0.99
    arrive = DT * (1 + np.argmax(np.abs(np.unwrap(yaws) - (math.pi - 1e-9)) < 1e-6))
    assert arrive == pytest.approx(math.pi, abs=2 * DT)


def test_setpoint_limiter_stops_on_the_goal():
    lim = SetpointLimiter(speed=1.0, accel=2.0)
    lim.reset(np.zeros(3))
    lim.goal = np.array([0.0, 0.1, 0.0])  # short: a triangular profile
    for k in range(1, 400):
        pos, vel = lim.step(k * DT)
    assert np.allclose(pos, lim.goal, atol=1e-9) and np.allclose(vel, 0.0, atol=1e-9)


@pytest.mark.parametrize("roll_deg", [60.0, 180.0])
def test_crash_tilt_cuts_the_motors_and_disarms_within_one_step(roll_deg):
    """Tilted beyond max_tilt (57.3 deg) or upside-down: zero thrust and disarmed in the step
    that sees it; a 30 deg wobble is flown on."""
    c = armed()
    feed(c, 0.5 * DT, quat=quat_from_euler(math.radians(30.0), 0.0, 0.0))
    assert c.step(0.5 * DT).armed
    feed(c, DT)
    assert c.step(DT).armed
    feed(c, 2 * DT, quat=quat_from_euler(math.radians(roll_deg), 0.0, 0.0))
    step = c.step(2 * DT)
    assert not step.armed and np.all(step.thrusts == 0.0) and step.wrench is None
    crash = [e for e in step.events if "crash" in e]
    assert len(crash) == 1 and f"tilt {roll_deg:.1f} deg > max_tilt 57.3 deg" in crash[0]
    fs = {s.name: s for s in c.diagnostics(2 * DT)}["failsafe"]
    assert fs.level == 2 and "tilt" in fs.values["crash"]
    assert not c.step(3 * DT).armed


def test_impact_cuts_the_motors_but_a_soft_touchdown_does_not():
    """max_impact_accel 30 m/s^2 (off by default), odom at 128 Hz. Stopping from a 0.3 m/s
    descent (a touchdown: 6 m/s^2 over the 50 ms window) and falling at g are not impacts;
    stopping dead from 2 m/s (40 m/s^2 > 30) cuts the motors and disarms in the step that sees
    it, at most two windows after the stop."""
    c = armed(odom_timeout=1.0, max_impact_accel=30.0)
    t, z, k = 0.0, 1.0, 0

    def run(vz_of, seconds: float) -> tuple[float, object]:
        nonlocal t, z, k
        end = t + seconds
        while t < end:
            k += 1
            t = k * DT
            vz = vz_of()
            z += vz * DT
            if k % 2 == 0:  # odom every other step
                feed(c, t, z=z, v=(0.0, 0.0, vz))
            step = c.step(t)
            if not step.armed:
                return t, step
        return t, None

    assert run(lambda: -0.3, 0.5)[1] is None
    assert run(lambda: 0.0, 0.5)[1] is None   # soft stop
    state = {"vz": 0.0}

    def fall() -> float:
        state["vz"] = max(state["vz"] - G * DT, -2.0)
        return state["vz"]

    assert run(fall, 0.3)[1] is None           # falling at g, then 2 m/s down
    t_stop = t
    t_off, step = run(lambda: 0.0, 0.5)        # stopped dead
    assert step is not None and np.all(step.thrusts == 0.0) and step.wrench is None
    assert t_off - t_stop <= 2 * 0.05 + 2 * DT
    assert any("impact: CoG acceleration" in e for e in step.events), step.events


def test_tilt_of():
    assert tilt_of(LEVEL) == 0.0
    assert tilt_of(quat_from_euler(0.0, 0.3, 2.0)) == pytest.approx(0.3)
    assert tilt_of(quat_from_euler(math.pi, 0.0, 0.0)) == pytest.approx(math.pi)


@pytest.mark.slow
def test_a_streamed_mission_in_the_closed_loop_never_trips_the_envelope():
    """Through ``sim.runner.ClosedLoop`` (mocap odom with its latency and noise, the boards and
    the bridge codec): arm on the ground, take off to 1 m, fly 1 m while turning 90 deg, land
    5 cm below the ground along minimum-jerk targets streamed at 50 Hz (the demo's speeds): no
    refusal, crash, impact or failsafe on the way; the CoG stays within 10 cm of the streamed
    target (the demo's transform limit) and touches down."""
    from halo_ros.core.config import load_config
    from halo_ros.sim.runner import ClosedLoop, period_us
    from halo_ros.tools.demo_checks import MissionParams, Segment, yaw_quat

    loop = ClosedLoop(load_config())
    mp = MissionParams()
    stream_us = period_us(50.0)
    st: dict = {"legs": None, "seg": None, "goal": None, "yaw": 0.0, "worst": 0.0}

    def script(lp: ClosedLoop) -> None:
        fc, t = lp.flight, lp.now
        if st["legs"] is None:  # arm once odom and joint_states are fresh
            odom_age, joint_age = fc.ages(t)
            if odom_age > fc.params.odom_timeout or joint_age > fc.params.joint_timeout:
                return
            ok, msg = lp.arm(True)
            assert ok, msg
            start = lp.world.plant.ring_cog_position()
            st["start"], st["here"] = start, start
            st["legs"] = [(start + [0, 0, 1.0], 0.0), (start + [1.0, 0, 1.0], math.pi / 2),
                          (start + [1.0, 0, -0.05], math.pi / 2)]
        assert fc.armed, lp.log[-5:]
        if st["seg"] is None or t >= st["seg"].t_end + 1.0:
            if st["seg"] is not None:
                st["here"] = st["goal"]
            if not st["legs"]:
                st["done"] = True
                return
            goal, yaw1 = st["legs"].pop(0)
            st["seg"] = Segment.plan(t, st["here"], st["yaw"], goal, yaw1, mp)
            st["goal"], st["yaw"] = goal, yaw1
        sp, sp_yaw = st["seg"].at(t)
        if lp.now_us % stream_us == 0:
            assert lp.target_pose(sp, yaw_quat(sp_yaw)) == ""
        if st["goal"][2] > 0.0:
            err = float(np.linalg.norm(lp.world.plant.ring_cog_position() - sp))
            st["worst"] = max(st["worst"], err)

    loop.every(loop.flight_params.rate_hz, script)
    while not st.get("done"):
        loop.advance(loop.now + 1.0)
        assert loop.now < 60.0, loop.log[-5:]
    bad = [e for e in loop.log if "refused" in e or "crash" in e or "failsafe" in e]
    assert not bad, bad
    assert st["worst"] < 0.10, st["worst"]
    # on the ground 1 m away, still armed, no impact
    end = loop.world.plant.ring_cog_position()
    assert loop.flight.armed
    assert end[2] < st["start"][2] + 0.02
    assert np.linalg.norm(end[:2] - st["start"][:2] - [1.0, 0.0]) < 0.05
    print(f"streamed mission: max CoG error {st['worst'] * 100:.2f} cm")


@pytest.mark.slow  # long plant run; the streamed min-jerk feed-forward test stays
def test_a_transformation_in_flight_is_no_impact():
    """Hovering while the servos move the ring from the octagon to the bean form and back at
    servo speed, joint_states at a third of the odom rate (the model CoG jumps a little with
    each late sample): the impact detection (on at 30 m/s^2) and the tilt limit stay quiet."""
    p = Plant(config=PlantConfig(ground=False), base_position=[0.0, 0.0, 1.5])
    st = p.model.update(p.joint_angles())
    p.reset(base_position=[0.0, 0.0, 1.5],
            thrusts=st.Q_pinv @ np.array([0, 0, p.model.mass * G, 0, 0, 0]))
    c = make(max_impact_accel=30.0, joint_timeout=0.5)

    def sense(t: float, k: int) -> None:
        pos, quat = p.base_pose()
        v, w = p.base_twist()
        assert c.odom(t, pos, quat, p.rotation().T @ v, w) == ""
        if k % 3 == 0:
            assert c.joints(t, p.joint_angles()) == ""

    sense(0.0, 0)
    assert c.arm(0.0, True)[0]
    for k in range(1, round(6.0 / DT)):
        t = k * DT
        if k == 1:
            p.set_joint_targets(KEY_FORMS["bean"])
        elif k == round(3.0 / DT):
            p.set_joint_targets(Q0)
        p.advance_to(t)
        sense(t, k)
        step = c.step(t)
        assert step.armed, step.events
        p.set_thrust_commands(step.thrusts)
    assert np.allclose(p.joint_angles(), Q0, atol=1e-3)


def test_a_clock_that_goes_back_does_not_keep_stale_inputs_fresh():
    """A restarted simulation or a replayed /clock: the last samples are from "the future"."""
    c = armed(100.0, failsafe="cut", odom_timeout=TIMEOUT, joint_timeout=TIMEOUT)
    assert c.step(100.0).armed
    s = c.step(5.0)  # the clock jumped back 95 s; no input since
    assert not s.armed and np.all(s.thrusts == 0.0)
    assert any(e.startswith("failsafe cut") for e in s.events)


# ------------------------------------ acceleration feed-forward, observer, payload estimate
def _plant_core(z: float = 1.0, pert: dict | None = None, **values):
    """A core armed over a free-flying plant hovering at base height ``z`` (rotors at the
    nominal hover), the plant perturbed by ``pert`` (PlantPerturbation fields)."""
    from halo_ros.sim.perturbation import PlantPerturbation
    cfg = PlantConfig(ground=False, perturbation=PlantPerturbation(**(pert or {})))
    p = Plant(config=cfg, base_position=[0.0, 0.0, z])
    st = p.model.update(p.joint_angles())
    p.reset(base_position=[0.0, 0.0, z],
            thrusts=st.Q_pinv @ np.array([0, 0, MASS * G, 0, 0, 0]))
    c = make(**values)

    def sense(t: float) -> None:
        pos, quat = p.base_pose()
        v, w = p.base_twist()
        assert c.odom(t, pos, quat, p.rotation().T @ v, w) == ""
        assert c.joints(t, p.joint_angles()) == ""

    sense(0.0)
    assert c.arm(0.0, True)[0]
    return p, c, sense


def _fly(p, c, sense, t0: float, t1: float, target=None, hook=None) -> float:
    """Close the loop from t0 to t1 (s); ``target(t)`` streamed at ~51 Hz. Returns t1."""
    for k in range(round(t0 / DT) + 1, round(t1 / DT) + 1):
        t = k * DT
        p.advance_to(t)
        sense(t)
        if target is not None and k % 5 == 0:
            assert c.target(t, t, target(t), LEVEL) == ""
        step = c.step(t)
        assert step.armed, step.events
        p.set_thrust_commands(step.thrusts)
        if hook is not None:
            hook(t)
    return t1


def _min_jerk_error(feedforward: bool) -> tuple[float, float]:
    """A 1 m min-jerk move in x at the mission's speeds, streamed at ~51 Hz: (max CoG error
    from the streamed target m, peak acceleration feed-forward applied m/s^2)."""
    from halo_ros.tools.demo_checks import MissionParams, Segment
    p, c, sense = _plant_core(accel_feedforward=feedforward)
    start = p.ring_cog_position()
    seg = Segment.plan(0.5, start, 0.0, start + [1.0, 0.0, 0.0], 0.0, MissionParams())
    worst, a_ff = [0.0], [0.0]

    def hook(t: float) -> None:
        worst[0] = max(worst[0], float(np.linalg.norm(p.ring_cog_position() - seg.at(t)[0])))
        a_ff[0] = max(a_ff[0], float(np.linalg.norm(c.controller.last.target_acceleration)))
        if t > 0.6:  # within the bounds: the setpoint follows the moving target
            assert c.setpoint.following

    _fly(p, c, sense, 0.0, seg.t_end + 0.5, lambda t: seg.at(t)[0], hook)
    return worst[0], a_ff[0]


def test_the_acceleration_feedforward_of_a_streamed_min_jerk_move():
    """1 m min-jerk (4.7 s, peak 0.27 m/s^2) streamed at ~51 Hz: with the target's acceleration
    fed forward the CoG stays within 1 cm of the streamed target (measured 0.37 cm), without
    it the PID lags by >= 3 cm (measured 3.75 cm)."""
    with_ff, a_peak = _min_jerk_error(True)
    without, a_none = _min_jerk_error(False)
    assert 0.2 < a_peak < 0.4 and a_none == 0.0
    assert with_ff < 0.01, with_ff
    assert without > 0.03, without
    assert with_ff < without / 5.0


@pytest.mark.slow  # long plant run; the streamed min-jerk feed-forward test stays
def test_the_feedforward_of_a_limited_setpoint_is_its_own_acceleration():
    """A streamed 1 m min-jerk move in 1 s (peak 1.9 m/s, 5.8 m/s^2) is beyond the 1 m/s,
    2 m/s^2 bounds: while limited the feed-forward is the setpoint's own velocity change (never
    above 2 m/s^2) - the raw target's acceleration (up to ~5 m/s^2) is not added on top;
    a held 3 m step is fed its bang-coast-bang profile."""
    from halo_ros.tools.demo_checks import Segment
    c = armed()
    start = hover_cog()
    seg = Segment(0.5, start.copy(), start + [1.0, 0.0, 0.0], 0.0, 0.0, 1.0)
    raw, fed, limited = [], [], 0
    v_prev = c.setpoint.velocity.copy()
    for k in range(1, round(2.5 / DT)):
        t = k * DT
        feed(c, t)
        if k % 5 == 0:
            assert c.target(t, t, seg.at(t)[0], LEVEL) == ""
        c.step(t)
        a = c.controller.target_acceleration.copy()
        if not c.setpoint.following:
            limited += 1
            assert np.allclose(a, (c.setpoint.velocity - v_prev) / DT, atol=1e-9)
        raw.append(np.linalg.norm(c.target_velocity.acceleration(t)))
        fed.append(np.linalg.norm(a))
        v_prev = c.setpoint.velocity.copy()
    assert limited > 0.3 / DT
    assert max(raw) > 4.0 and max(fed) <= 2.0 + 1e-9
    # a held step: +2 m/s^2 while speeding up, 0 coasting, -2 braking, its integral = 0
    c = armed()
    assert c.target(0.0, None, hover_cog() + [3.0, 0.0, 0.0], LEVEL) == ""
    ax = []
    for k in range(1, round(4.0 / DT)):
        feed(c, k * DT)
        c.step(k * DT)
        ax.append(c.controller.target_acceleration[0])
    ax = np.array(ax)
    assert ax.max() == pytest.approx(2.0) and ax.min() == pytest.approx(-2.0, abs=0.05)
    assert abs(ax.sum() * DT) < 0.05  # starts and ends at rest


def test_the_payload_estimate_is_exposed_and_reset_on_disarm():
    """A 1.6 kg object at (0.08, -0.05) m where 1.25 kg at (0, 0) is configured: 3 s after the
    grasp the core's estimate is within 0.06 kg, its wrench is the weight R^T (-m g z) with
    torque p x f, diagnostics report it; a disarm resets it to the configured payload."""
    p, c, sense = _plant_core(z=1.5)
    t = _fly(p, c, sense, 0.0, 0.5)
    c.set_params(build(FlightParams, {"rate_hz": 256.0, "payload_mass": 1.25},
                       "flight_controller"))
    p.attach(1.6, [0.08, -0.05])
    t = _fly(p, c, sense, t, t + 3.5)
    pe = c.payload_estimate
    assert pe.active and not pe.frozen
    assert abs(pe.mass - 1.6) < 0.06, pe.mass
    assert np.linalg.norm(pe.offset[:2] - [0.08, -0.05]) < 0.02, pe.offset
    w = c.payload_wrench()
    R = quat_to_matrix(p.base_pose()[1])
    assert np.allclose(w[:3], R.T @ [0.0, 0.0, -pe.mass * G], atol=1e-9)
    assert np.allclose(w[3:], np.cross(pe.offset, w[:3]), atol=1e-12)
    assert abs(w[2] + 1.6 * G) < 0.6
    diag = {s.name: s for s in c.diagnostics(t)}
    assert diag["payload estimate"].values["mass_kg"] == pytest.approx(pe.mass)
    assert diag["payload estimate"].values["active"] is True
    assert diag["disturbance observer"].values["payload_mass"] == pytest.approx(pe.mass)
    assert c.arm(t, False)[0]
    assert c.payload_wrench() is None
    pe = c.payload_estimate
    assert pe.mass == 1.25 and not np.any(pe.offset) and pe.frozen
    assert not np.any(c.controller.observer.force)


def test_a_run_time_observer_parameter_change_takes_effect():
    """3 N of wind in x: the observer learns it (to 5 %) and holds the CoG within 1 cm; turned
    off at run time the estimate drops to zero in the next step and the wind pushes the CoG
    away (> 2 cm within 1 s); a bandwidth out of range is refused by the schema."""
    p, c, sense = _plant_core(pert={"wind_force": (3.0, 0.0, 0.0)})
    target = c.controller.target_position.copy()
    t = _fly(p, c, sense, 0.0, 3.0)
    assert abs(c.controller.observer.force[0] - 3.0) < 0.15, c.controller.observer.force
    assert np.linalg.norm(p.ring_cog_position() - target) < 0.01
    c.set_params(build(FlightParams, {"rate_hz": 256.0, "observer": False,
                                      "force_bandwidth": 8.0}, "flight_controller"))
    assert c.controller.observer.params.force_bandwidth == 8.0
    t = _fly(p, c, sense, t, t + DT)
    assert not np.any(c.controller.observer.force)
    assert not np.any(c.step(t).output.disturbance)
    drift = []
    _fly(p, c, sense, t, t + 1.0,
         hook=lambda _t: drift.append(np.linalg.norm(p.ring_cog_position() - target)))
    assert max(drift) > 0.02, max(drift)
    with pytest.raises(ConfigError, match="force_bandwidth"):
        build(FlightParams, {"force_bandwidth": 31.0}, "flight_controller")


# ------------------------------------------------------------------ float helpers
@pytest.mark.parametrize(("a", "b"), [
    ([0.1, 0.2, 0.3, 0.9], [0.1, 0.2, 0.3, 0.9]),
    ([0.0, 0.0, 0.0, 1.0], [-0.0, 0.0, 0.0, 1.0]),  # -0.0 == 0.0
    ([math.nan, 0.0, 0.0, 1.0], [math.nan, 0.0, 0.0, 1.0]),  # NaN equals nothing
    ([0.1, 0.2, 0.3, 0.9], [0.1, 0.2, 0.3, 0.9 + 1e-16]),
    ([0.1, 0.2, 0.3], [0.1, 0.2, 0.3, 0.9]),  # shapes differ
    ([[1.0, 2.0]], [1.0, 2.0]),
])
def test_equal_is_numpy_array_equal(a, b):
    a, b = np.array(a, dtype=float), np.array(b, dtype=float)
    assert _equal(a, b) is np.array_equal(a, b)
    assert _equal(b, a) is np.array_equal(b, a)


def test_slew_of_equal_quaternions_is_the_target_and_otherwise_turns_at_most_max_angle():
    q = np.array(quat_from_euler(0.0, 0.0, 0.3))
    assert slew(q.copy(), q, 0.01) is q
    out = slew(LEVEL, q, 0.1)
    angle = math.acos(min(1.0, abs(float(np.dot(out, LEVEL))))) * 2.0
    assert angle == pytest.approx(0.1, abs=1e-12)
