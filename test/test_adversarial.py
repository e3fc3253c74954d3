"""Attacks on the safety boundaries of the cores, each with numbers (fake clocks, no ROS;
two fly in lock-step). Each names the hazard its boundary stops: what the attack does to the
robot without the refusal, and what the boundary does instead.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_mission_core import DT, Run, fast_params

from halo_ros.core.config import ConfigError, load_config
from halo_ros.core.flight_core import FlightCore, FlightParams, tilt_of
from halo_ros.core.mocap_filter import MocapBridgeCore, MocapBridgeParams
from halo_ros.core.model import RobotModel
from halo_ros.core.params import build
from halo_ros.hardware import bridge as bridge_module
from halo_ros.hardware.bridge import BridgeCore, BridgeParams
from halo_ros.hardware.protocols.mavlink import MavlinkCodec, signing_key
from halo_ros.hardware.protocols.messages import (
    FLAG_ESC_ARMED,
    ROLE_BOARD,
    ROLE_BRIDGE,
    Heartbeat,
    JointState,
    JointTargets,
)
from halo_ros.planning import mission_core as M
from halo_ros.planning.planner import PlannerParams, key_forms, project_to_closed
from halo_ros.planning.planner_core import PlannerCore
from halo_ros.sim.board_failsafe import firmware_module
from halo_ros.sim.runner import ClosedLoop


@pytest.fixture(scope="module")
def config():
    return load_config()


# ------------------------------------------------------------------------- mission
@pytest.mark.parametrize("what", ["tracking", "disarmed"])
def test_a_paused_mission_keeps_its_in_flight_guard(config, what):
    """Paused in the hover, the robot pushed 2 m off its setpoint (an unstable loop, a snag)
    or disarmed by the flight controller: the mission aborts within tracking_timeout (1 s) +
    two steps, unpaused, naming why. (A pause that stopped the guard and its tracking timer
    would hold ``paused: hover`` for ever.)"""
    r = Run(config, fast_params(experiments=[], settle=30.0))
    r.start()
    r.until(lambda: r.core.phase == M.HOVER)
    ok, msg = r.core.pause(r.t)
    assert ok, msg
    t0 = r.t
    while not r.core.aborting and r.t < t0 + 5.0:
        if what == "tracking":
            r.robot.cog = r.robot.setpoint[0] + [2.0, 0.0, 0.0]  # held there
        else:
            r.robot.armed = False
        r.step()
    assert r.core.aborting and not r.core.paused, r.names()
    assert r.core.abort_reason.endswith("(while paused)"), r.core.abort_reason
    if what == "tracking":
        assert r.core.abort_reason.startswith(f"{M.HOVER}: tracking lost: the CoG is 2.00 m")
        assert 1.0 <= r.t - t0 <= 1.0 + 3 * DT
        assert r.names()[-1] == M.ABORT_HOLD
    else:
        assert "disarmed during the flight" in r.core.abort_reason
        assert r.t - t0 <= 2 * DT
    r.until(lambda: not r.core.running, limit=30.0)
    assert r.core.result.startswith("aborted: ") and not r.robot.armed


# ---------------------------------------------------------------------- bridge gate
def _gate_core(config):
    """A bridge core with the link up and the servos measured in the octagon, its first target
    the octagon at t = 0."""
    core = BridgeCore(BridgeParams.from_values(config.robot, {}), 0.0)
    core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED), 0.0)
    octagon = dict(key_forms(config))["octagon"]
    core.on_message(JointState(1, tuple(octagon), (0.0,) * len(octagon)), 0.0)
    assert core.on_joint_targets([], list(octagon), 0.0)
    return core


def _max_gap(model, qs) -> float:
    return max(float(np.hypot(*model.closure_residual(np.asarray(q))[:2])) for q in qs)


def test_a_far_target_after_a_pause_is_refused_when_its_servo_path_opens_the_ring(config):
    """2 s after the last target (the planner quiet), a key form sent straight to
    ``joint_targets`` (the bean from the octagon, 1.15 rad): closed itself and within the
    servos' allowance (0.1 + 1 rad/s x 2 s), but the servos walk the straight line to it,
    which opens the ring by 47 mm on the way. Refused (counted, the reason names the gap);
    the servo setpoint stays in the octagon. A step after the same pause whose path stays
    closed (0.13 rad, < 1 mm) is still followed."""
    core = _gate_core(config)
    model = RobotModel(config.robot)
    octagon = np.asarray(dict(key_forms(config))["octagon"])
    bean = np.asarray(dict(key_forms(config))["bean"])
    assert _max_gap(model, [bean]) < 1e-9
    assert _max_gap(model, [octagon + s * (bean - octagon) for s in np.linspace(0, 1, 21)]) \
        > 0.045
    assert not core.on_joint_targets([], list(bean), 2.0)
    assert core.c.joint_targets_open_path == 1 and core.c.joint_targets_rejected == 1
    assert core.last_refusal.startswith("the servo path to it opens the ring by 4"), \
        core.last_refusal
    sent = []
    for k in range(1, 301):  # 3 s of ticks: the servos are never sent through an open ring
        for m in core.tick(2.0 + 0.01 * k):
            if isinstance(m, JointTargets):
                sent.append(m.positions)
    assert sent and _max_gap(model, sent) < 1e-9
    np.testing.assert_allclose(sent[-1], octagon, atol=1e-12)
    near = project_to_closed(model, octagon + np.array([0.13, -0.13, 0, 0, 0, 0, 0, 0]))
    jump = float(np.max(np.abs(near - octagon)))
    assert 0.1 < jump < 0.2 and _max_gap(model, [octagon + s * (near - octagon)
                                                 for s in np.linspace(0, 1, 21)]) < 1e-3
    assert core.on_joint_targets([], list(near), 5.0), core.last_refusal


# ------------------------------------------------------------------ flight controller
def _hover_core(config):
    """A flight core armed in hover at 1 m (regular polygon, level), without an IMU (odom's
    rates damp the attitude), 0.1 s of odom and joint_states at 200 Hz; returns (core, t, feed)."""
    fp = build(FlightParams, config.node_params("flight_controller"), "flight_controller")
    core = FlightCore(config.robot, fp)
    q = RobotModel(config.robot).regular_polygon()

    def feed(t: float, omega=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0)) -> str:
        core.joints(t, q, np.zeros(len(q)))
        return core.odom(t, np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0, 1.0]),
                         np.asarray(velocity, float), np.asarray(omega, float))

    feed(0.0)
    assert core.arm(0.0, True)[0]
    t = 0.0
    for _ in range(20):
        t = round(t + 0.005, 9)
        feed(t)
        core.step(t)
    return core, t, feed


@pytest.mark.parametrize("field, value", [("omega", 1e200), ("omega", 1e300),
                                          ("velocity", 1e300)])
def test_one_odom_with_an_absurd_finite_rate_does_not_poison_the_thrusts(config, field, value):
    """One odom whose angular velocity is finite but absurd (1e200 rad/s: a corrupted double),
    taken without an IMU, overflows the torque observer's momentum to NaN for good: every later
    thrust NaN, which the bridge answers with the safe command (motors off: in lock-step the
    robot falls from its 1 m hover). It is refused like a 1e300 position (counted, the reason
    says why); the thrusts stay finite and within the rotor range for 2 s of normal odom after
    it. (1e20 rad/s is taken and reported, as a real fast spin would be.)"""
    core, t, feed = _hover_core(config)
    t = round(t + 0.005, 9)
    reason = feed(t, **{field: (value, 0.0, 0.0)})
    what = "angular velocity" if field == "omega" else "linear velocity"
    assert reason.startswith(f"out of bounds: {what}"), reason
    assert core.rejected["odom"] == {"out of bounds": 1}
    r = config.robot
    for _ in range(400):
        s = core.step(t)
        assert s.armed and s.mode == "track"
        assert np.all(np.isfinite(s.thrusts)), s.thrusts
        assert np.all(s.thrusts >= r.thrust_min) and np.all(s.thrusts <= r.thrust_max)
        t = round(t + 0.005, 9)
        feed(t)
    assert np.all(np.isfinite(core.controller.observer.torque))
    core2, t2, feed2 = _hover_core(config)
    assert feed2(round(t2 + 0.005, 9), omega=(1e20, 0.0, 0.0)) == ""  # taken, reported
    assert core2.odom_overspeed == 1


def test_the_crash_tilt_must_be_above_the_lean_the_controller_flies_after_a_rotor_loss():
    """max_tilt 0.15 rad (in its range 0.1 ... 1.2) with the default lean_max 0.2: after rotor
    7 is lost in the bean form the controller leans toward the force 7 rotors cannot give,
    passes 8.6 deg and cuts its own motors as a crash at 1 m (3.9 m/s at the ground). The pair
    is refused with one line naming both."""
    with pytest.raises(ConfigError, match=r"max_tilt 0\.15 must be above lean_max 0\.2 \+ 3 deg"):
        build(FlightParams, {"max_tilt": 0.15}, "flight_controller")
    build(FlightParams, {"max_tilt": 0.16, "lean_max": 0.1}, "flight_controller")


@pytest.mark.slow
def test_an_accepted_tilt_and_lean_pair_flies_a_rotor_loss_down_without_a_crash_cut(config):
    """max_tilt 0.16, lean_max 0.1 (accepted): rotor 7 lost in the bean form is flown down:
    tilt <= lean_max + 3 deg, no crash cut, descent <= 0.5 m/s."""
    mp = build(M.MissionParams, {**config.node_params("mission"), "experiments": ["transformation"],
                                 "settle": 1.0, "key_form_hold": 3.0, "steady_time": 0.5},
               "mission")
    loop = ClosedLoop(config, mp, sim_values={"seed": 0},
                      flight_values={"max_tilt": 0.16, "lean_max": 0.1})
    plant = loop.world.plant
    track = []

    def rotor_7_dies(run: ClosedLoop) -> None:
        if run.now >= 12.0 and plant._unit_gains:
            plant._gains[6] = 0.0
            plant._unit_gains = False
        if run.now >= 12.0:
            track.append((tilt_of(plant.base_pose()[1]), float(plant.cog_velocity()[2])))

    loop.every(100.0, rotor_7_dies)
    res = loop.run(limit=40.0)
    assert res.result.startswith("aborted: rotor 7 lost"), res.result
    assert not any("crash" in line for line in loop.log), [x for x in loop.log if "crash" in x]
    assert max(t for t, _ in track) <= 0.1 + math.radians(3.0)
    assert min(v for _, v in track) >= -0.5
    assert not loop.armed


# -------------------------------------------------------------------------- the link
@pytest.mark.parametrize("signed", [False, True])
def test_replayed_frames_ahead_in_sequence_starve_an_unsigned_link_not_a_signed_one(signed):
    """Board -> bridge over MAVLink, 300 live JointState frames at 500 Hz; every 50th, one
    replayed heartbeat of an older recording whose 8-bit sequence number is 100 ahead of the
    live stream's. Unsigned, each replay is taken as a gap and the live frames behind it as
    duplicates: 6 replays get through and 299 of 300 live frames are dropped (joint_states
    starved: the failsafe lands). Signed, no replay gets through and every live frame does
    (docs/limits.md)."""
    key = signing_key("halo adversary") if signed else None
    now, wall = [0.0], [1.8e9]
    tx = MavlinkCodec(1, 140, 1, 191, role=ROLE_BOARD, key=key, wall_clock=lambda: wall[0])
    rx = MavlinkCodec(1, 191, 1, 140, role=ROLE_BRIDGE, key=key, clock=lambda: now[0],
                      wall_clock=lambda: wall[0])
    recorded = [tx.encode(Heartbeat(ROLE_BOARD, 0)) for _ in range(256)]
    live = replayed = 0
    for k in range(300):
        now[0], wall[0] = 1.0 + 0.002 * k, 1.8e9 + 1.0 + 0.002 * k
        live += len(rx.decode(tx.encode(JointState(1000 + k, (0.2,) * 8, (0.0,) * 8))))
        if k % 50 == 0:
            replayed += len(rx.decode(recorded[(k + 100) % 256]))
    if signed:
        assert (live, replayed) == (300, 0) and rx.stats.signature_errors == 6
    else:
        assert (live, replayed) == (1, 6) and rx.stats.duplicates == 299


# -------------------------------------------------------------------------- planner
@pytest.mark.parametrize("bad", [1e308, 10.0])
def test_the_planner_refuses_joint_states_far_outside_the_joint_range(config, bad):
    """joint_states with joint 3 at ``bad`` rad (finite), taken as the planner's first form,
    make it publish joint 3 at inf (1e308) or 10 rad, and the next target_form raises
    OverflowError (in the node's callback: the planner dies). Refused (counted, one event
    naming the joint): nothing is published until a form within the joint range + 0.1 rad
    comes, and the plan then starts from it."""
    model = RobotModel(config.robot)
    forms = dict(key_forms(config))
    core = PlannerCore(model, PlannerParams.from_mapping(
        config.node_params("transformation_planner")))
    q = forms["octagon"].copy()
    q[2] = bad
    core.joint_states(0.0, q)
    st = core.step(0.0)
    assert st.joint_targets is None and st.state == "waiting"
    assert core.joint_states_refused == 1
    assert any("joint(s) [3] outside the joint range" in e.text for e in st.events), st.events
    assert core.target(0.05, forms["bean"]) == []  # kept until a form comes
    core.joint_states(0.1, forms["octagon"])
    st = core.step(0.1)
    assert st.joint_targets is not None and st.state == "moving"
    assert float(np.max(np.abs(st.joint_targets - forms["octagon"]))) <= core.planner.step_max
    diag = {s.name: s for s in core.diagnostics(0.1)}["plan"]
    assert diag.values["joint_states_refused"] == 1


@pytest.mark.parametrize("report", ["rotor_loss", "rotor_loss:", "rotor_loss: rotor 3 lost"])
def test_a_rotor_loss_report_without_its_text_still_lands_after_the_phase(config, report):
    """``rotor_loss_action: finish_phase`` and a ``faults`` report naming the kind without the
    ``: <detected>: <done>`` text (any node may publish on ``faults``). Split for its text, a
    bare ``rotor_loss`` raises IndexError in the mission's step (its timer callback: the
    mission node dies in the hover and the robot hovers on, no landing) and ``rotor_loss:``
    gives an empty reason, which is no landing due. The mission finishes the hover and lands
    instead of transforming, the reason the report's text (or the report itself)."""
    r = Run(config, fast_params(experiments=["transformation"], settle=1.0,
                                rotor_loss_action="finish_phase"))
    r.start()
    r.until(lambda: r.core.phase == M.HOVER)
    obs = r.robot.obs(r.t)
    obs.faults = [report]
    cmd = r.core.step(r.t, obs)
    r.robot.apply(r.t, cmd)
    assert r.core.running and not r.core.aborting  # the hover finishes first
    r.until(lambda: r.core.aborting, limit=3.0)
    assert r.names()[-2:] == [M.ABORT_HOLD, M.ABORT_LAND], r.names()
    assert r.core.abort_reason.startswith(report.split(":", 1)[-1].strip() or report)
    assert r.core.abort_reason.endswith("(phase 'hover' finished)"), r.core.abort_reason
    r.until(lambda: not r.core.running, limit=30.0)
    assert r.core.result.startswith("aborted: ") and not r.robot.armed


# --------------------------------------------------------------------------- mocap
@pytest.mark.parametrize("glitch", ["future stamp", "clock back"])
def test_one_bad_mocap_stamp_does_not_silence_odom(glitch):
    """mocap_bridge at 100 Hz (stamps = capture times = the node clock). One pose stamped
    1e6 s in the future (a driver's clock glitch), or the stamps stepping back 100 s (the mocap
    PC restarted or its clock stepped): refused as out of order, every later pose is lost for
    good (no odom: the flight controller lands on its IMU, or open loop without one). After
    max_gap (0.25 s) of refusals the stamps are taken as a new time base (counted): odom is
    back within 0.28 s (max_gap, the sample that primes the filter again) and holds."""
    core = MocapBridgeCore(MocapBridgeParams())
    pos, quat = [0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]
    back = 100.0 if glitch == "clock back" else 0.0
    estimates = []
    for k in range(300):
        now = 0.01 * (k + 1)
        stamp = now - (back if k >= 100 else 0.0)
        if glitch == "future stamp" and k == 100:
            stamp = now + 1e6
        if core.pose(now, stamp, "world", pos, quat) is not None:
            estimates.append(now)
    first_after = min(t for t in estimates if t > 1.005)
    assert first_after - 1.0 <= 0.25 + 0.03 + 1e-9, first_after  # max_gap + 3 samples
    assert len([t for t in estimates if t > first_after]) == 300 - round(first_after * 100)
    assert core.time_base_resets == 1
    st = core.diagnostics(3.0)[0]
    assert st.values["time_base_resets"] == 1
    assert st.values["last_refusal"].startswith("out_of_order: stamp ")
    assert st.values["last_refusal"].endswith(": new time base")


# ----------------------------------------------------- the flight controller dies in flight
#: s: when a part fails in the hover flights below (the robot hovers at 1 m then)
STRIKE = 7.5


def hover_flight(config, sim_values: dict | None = None
                 ) -> tuple[ClosedLoop, list[tuple[float, float, float, float]]]:
    """The transformation mission's closed loop (seed 0, ``simulator`` values overlaid by
    ``sim_values``) and its track (t s, CoG z m, vz m/s, tilt rad), appended at 100 Hz while
    it is advanced."""
    mp = build(M.MissionParams, {**config.node_params("mission"), "experiments": ["transformation"],
                                 "settle": 1.0, "key_form_hold": 0.5, "steady_time": 0.5},
               "mission")
    loop = ClosedLoop(config, mp, sim_values={"seed": 0, **(sim_values or {})})
    plant, track = loop.world.plant, []
    loop.every(100.0, lambda run: track.append((run.now, float(plant.cog_position()[2]),
                                                float(plant.cog_velocity()[2]),
                                                tilt_of(plant.base_pose()[1]))))
    return loop, track


def assert_landed_softly(track: list[tuple[float, float, float, float]]) -> None:
    """Flying at STRIKE, then down at <= 0.6 m/s, tilt <= 5 deg all the way."""
    after = [x for x in track if x[0] >= STRIKE]
    assert after[0][1] > 0.9  # it was flying
    down = next(k for k, x in enumerate(after) if x[1] <= 0.01)
    assert min(x[2] for x in after[:down + 1]) >= -0.6
    assert max(x[3] for x in after) <= math.radians(5.0)


def test_a_flight_controller_that_dies_in_the_hover_is_landed_by_the_boards(config):
    """The flight controller stops (its process killed) in the 1 m hover, the link and the
    bridge alive. The bridge's thrust timeout sending the safe command keeps the boards'
    watchdog fed with valid commands: the motors stop and the robot falls (4.4 m/s at the
    ground). With the rotors carrying the robot the bridge stops its motor commands instead
    (counted, one event): the boards' failsafe descent lands it (<= 0.6 m/s, level)."""
    loop, track = hover_flight(config)
    step, events = loop._flight_step, []
    loop._flight_step = lambda: step() if loop.now < STRIKE else None  # dies in the hover
    # (the flight step, which logs the bridge's events, is gone: they are taken here)
    loop.every(100.0, lambda run: events.extend(e.text for e in run.bridge.take_events())
               if run.now >= STRIKE else None)
    loop.advance(13.5, start_at=1.0)
    assert_landed_softly(track)
    assert loop.bridge.c.thrust_timeout_handovers == 1
    assert any("boards: failsafe descent from hover thrust" in line for line in loop.log)
    assert bridge_module.AIRBORNE_FRACTION == firmware_module().AIRBORNE_FRACTION  # one rule
    stopped = ("no rotor_thrusts for thrust_timeout 0.1 s while the rotors carried the robot "
               "(71 N of its 67 N weight): motor commands stopped, the boards' failsafe descent "
               "lands it")
    assert [e for e in events if "motor commands stopped" in e] == [stopped], events


def test_a_mission_that_dies_in_the_hover_is_landed_by_the_flight_controller(config):
    """The mission (the sender of the 25 Hz target_pose stream) stops in the 1 m hover. The
    controller held its last target for ever (still at 1.00 m, armed, at 40 s; a restarted
    mission can neither start nor abort while it is armed). The stream stopping for
    target_stream_timeout (1 s) starts the failsafe landing: one report, down at land_speed,
    level, disarmed at touchdown."""
    loop, track = hover_flight(config)
    step, last = loop._mission_step, []

    def mission_step() -> None:  # dies in the hover
        if loop.now < STRIKE:
            last.append(loop.now)
            step()

    loop._mission_step = mission_step
    loop.advance(14.0, start_at=1.0)
    assert_landed_softly(track)
    reports = [r for _, r in loop.faults]
    assert len(reports) == 1 and reports[0].startswith(
        "target_stream_lost: failsafe land: target_pose stream stopped (1.0"), reports
    t_fs = next(t for t, r in loop.faults)
    assert 1.0 < t_fs - last[-1] <= 1.0 + 0.005 + 1e-9  # 1 s after the last target, one cycle
    assert not loop.armed


@pytest.mark.slow
def test_a_flight_controller_that_sends_nan_in_the_hover_is_landed_by_the_boards(config):
    """The flight controller's thrusts turn NaN in the 1 m hover (a poisoned controller), the
    link and the bridge alive. The safe command for each NaN would keep the boards' watchdog
    fed and stop the motors in the air; the bridge ignores them in flight (counted), so the
    thrust timeout hands over and the boards' failsafe descent lands it (<= 0.6 m/s, level)."""
    loop, track = hover_flight(config)
    on_thrusts = loop.bridge.on_thrusts
    loop.bridge.on_thrusts = lambda thrusts, now, sender=None: on_thrusts(
        [math.nan] * len(thrusts) if now >= STRIKE else thrusts, now, sender)
    loop.advance(13.5, start_at=1.0)
    assert_landed_softly(track)
    assert loop.bridge.c.thrust_timeout_handovers == 1 and loop.bridge.c.thrust_nonfinite > 1000
    assert any("boards: failsafe descent from hover thrust" in line for line in loop.log)


# ------------------------------------------------ a rotor lost with the object held
def grasp_flight(config, strike: float, rotor: int, limit: float, updraft: float = 0.0,
                 **mission) -> tuple[ClosedLoop, list[tuple[float, np.ndarray]]]:
    """The default mission (transformation, grasp) in lock-step, seed 0, rotor ``rotor``
    (1-based) lost at ``strike`` s; the CoG (world, m) from the strike on at 100 Hz.
    ``updraft`` > 0: from the strike on, a world force up at the CoG, the weight (robot and
    object) plus a cushion of 40 N/m below ``updraft`` m and 30 N s/m against the vertical
    speed (up within 0 .. 1.2 x the weight), 30 N s/m against the horizontal velocity: with
    its rotors idle the robot floats still at ``updraft`` m."""
    mp = build(M.MissionParams, {**config.node_params("mission"), **mission}, "mission")
    loop = ClosedLoop(config, mp, sim_values={"seed": 0,
                                              "fault_rotor_loss": [strike, rotor, 0.0]})
    plant = loop.world.plant
    weight = (config.robot.total_mass + mp.object_mass) * config.robot.gravity
    track: list[tuple[float, np.ndarray]] = []

    def record(run: ClosedLoop) -> None:
        if run.now < strike:
            return
        cog = plant.cog_position().copy()
        track.append((run.now, cog))
        if updraft > 0.0:
            v = plant.cog_velocity()
            up = weight + 40.0 * (updraft - cog[2]) - 30.0 * float(v[2])
            plant._wind = np.array([-30.0 * float(v[0]), -30.0 * float(v[1]),
                                    min(max(up, 0.0), 1.2 * weight)])
            plant._windy = True

    loop.every(100.0, record)
    loop.run(limit=limit)
    return loop, track


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_rotor_lost_in_the_put_down_with_the_object_held_lands_on_it_and_disarms(config):
    """Rotor 1 lost at 60 s (put down: the object near the ground, the magnets on): the abort's
    landing comes to rest on the object, CoG about 4 cm up, above the 2 cm of landed_height.
    Without the object's height in the landed bound it spun there until the landing timed out
    (62 s later, still armed) and thrashed 1.3 m across the floor from 11 s after the strike.
    With it: disarmed within 8 s, the CoG within 0.3 m (horizontally) of where the rotor
    died."""
    loop, track = grasp_flight(config, 60.0, 1, limit=130.0)
    assert loop.mission.result.startswith("aborted: rotor 1 lost"), loop.mission.result
    assert not loop.armed
    assert loop.now <= 60.0 + 8.0, loop.now  # (the run ends 0.5 s after the mission)
    c0 = track[0][1]
    travel = max(float(np.linalg.norm((c - c0)[:2])) for _, c in track)
    assert travel <= 0.3, travel


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_landing_with_the_object_held_up_at_1_m_is_not_cut(config):
    """Rotor 1 lost at 50 s (hover with the object) and an updraft holding the CoG at 1 m:
    the abort's landing (its setpoint on the ground, the thrust far below the weight, the CoG
    not descending) keeps flying, armed, the CoG above 0.8 m, 30 s after the strike."""
    loop, track = grasp_flight(config, 50.0, 1, limit=80.0 - 1.0, updraft=1.0)
    assert loop.mission.phase.startswith(M.ABORT_LAND), loop.mission.phase
    assert loop.armed
    assert min(float(c[2]) for t, c in track if t >= 52.0) >= 0.8
