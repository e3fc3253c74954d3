"""Wrong but in-range parameters and plants that differ from the model, flown in lock-step
(:class:`~halo_ros.sim.runner.ClosedLoop`: the shipped cores, the simulated world, the
transformation mission). Each test names the value, what it did to the robot before its rule
or range refused it, and what an accepted neighbour does instead: no crash cut, touchdown
<= 0.6 m/s, the CoG within 1 m of its setpoint, disarmed at the end.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from halo_ros.core.config import ConfigError, load_config
from halo_ros.core.flight_core import FlightCore, FlightParams, tilt_of
from halo_ros.core.model import RobotModel
from halo_ros.core.params import build
from halo_ros.planning import mission_core as M
from halo_ros.planning.planner import PlannerParams, TransformationPlanner, key_forms
from halo_ros.sim.runner import ClosedLoop

#: One worker flies these (see .ci/run-tests.sh).
pytestmark = pytest.mark.xdist_group("fault_flights")
#: The transformation mission with short holds (s).
MISSION = {"experiments": ["transformation"], "settle": 1.0, "key_form_hold": 0.5,
           "steady_time": 0.5}


@pytest.fixture(scope="module")
def config():
    return load_config()


def flight(config, flight_values: dict | None = None, sim_values: dict | None = None,
           limit: float = 60.0, script: Callable[[ClosedLoop], None] | None = None,
           **mission) -> dict:
    """Fly the mission; the numbers the tests judge: result, max tilt (deg), max CoG distance
    from the controller's setpoint while armed (m), the fastest descent within 0.1 s before a
    touchdown (m/s), highest CoG (m above the start), armed at the end, the crash lines.
    ``script(loop)`` runs at 100 Hz (an operator's change in flight)."""
    mp = build(M.MissionParams, {**config.node_params("mission"), **MISSION, **mission},
               "mission")
    loop = ClosedLoop(config, mp, sim_values={"seed": 0, **(sim_values or {})},
                      flight_values=flight_values)
    plant = loop.world.plant
    track: list[tuple[float, np.ndarray, float, float, float | None]] = []

    def record(run: ClosedLoop) -> None:
        f = run.last_flight
        cog = plant.cog_position().copy()
        err = None if f is None or f.setpoint is None or not run.armed else \
            float(np.linalg.norm(cog - f.setpoint))
        track.append((run.now, cog, float(plant.cog_velocity()[2]),
                      tilt_of(plant.base_pose()[1]), err))

    loop.every(100.0, record)
    if script is not None:
        loop.every(100.0, script)
    res = loop.run(limit=limit)
    ground = track[0][1][2]
    v_td, up = 0.0, False
    for k, (_, cog, _, _, _) in enumerate(track):
        h = cog[2] - ground
        up = up or h > 0.1
        if up and h <= 0.02:
            v_td = max(v_td, max(-x[2] for x in track[max(0, k - 10):k + 1]))
            up = False
    return {"result": res.result, "loop": loop,
            "tilt": max(math.degrees(x[3]) for x in track),
            "err": max((x[4] for x in track if x[4] is not None), default=0.0),
            "v_td": v_td, "z_max": max(x[1][2] for x in track) - ground,
            "armed": loop.armed, "crash": [x for x in loop.log if "crash" in x]}


def assert_safe(f: dict) -> None:
    assert not f["crash"], f["crash"]
    assert f["v_td"] <= 0.6, f
    assert f["err"] <= 1.0, f
    assert f["tilt"] <= 30.0, f
    assert not f["armed"], f
    assert f["result"] != "timed out", f


# ---------------------------------------------------------------------- gains vs rotor lag
@pytest.mark.parametrize("values", [{"kp_att": [360.0, 360.0, 25.0]},
                                    {"kd_att": [1.0, 1.0, 10.0]},
                                    {"kp_pos": [100.0, 100.0, 100.0], "kd_pos": [3.5, 3.5, 3.5]}])
def test_gains_the_rotor_lag_makes_unstable_are_refused(values):
    """Each gain is in its range and passes kd kp > ki, but with the rotors' 30 ms lag the loop
    oscillates: kp_att 360 (kd_att 12) tilts 63 deg in the take-off and cuts as a crash;
    kd_att 1 (kp_att 36) wobbles 12.8 deg through the transformation; kp_pos 100 with kd_pos
    3.5 bounces to 1.7 m and hits the ground at 2.9 m/s. Refused: kd must be above
    2 x thrust_lag x kp, one line naming the gains."""
    with pytest.raises(ConfigError, match=r"flight_controller: (att|pos) gains of axis [xy]: "
                                          r"kd_(att|pos) .* must be above 2 x thrust_lag 0\.03"):
        build(FlightParams, values, "flight_controller")


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("values", [{"kp_att": [199.0, 199.0, 165.0]},
                                    {"kd_att": [2.2, 2.2, 2.2]},
                                    {"kp_pos": [83.0, 83.0, 83.0]}])
def test_gains_just_inside_the_lag_rule_fly_the_transformation(config, values):
    """The accepted neighbours of the refused gains fly the mission: tilt <= 1 deg, the CoG
    within 5 cm of its setpoint."""
    f = flight(config, values)
    assert_safe(f)
    assert f["result"] == "completed", f
    assert f["tilt"] <= 1.0 and f["err"] <= 0.05, f


# ------------------------------------------------------------------- the P+D clamps
@pytest.mark.parametrize("name, value", [("max_accel", 0.01), ("max_ang_accel", 0.01)])
def test_p_d_clamps_without_authority_are_out_of_range(name, value):
    """max_accel 0.01 m/s^2 (the old range's end) leaves the position loop to its integrator:
    the ring sank 0.7 m in the bean transformation, hit the ground and climbed away to 10.5 m
    with its setpoint on the ground; max_ang_accel 0.01 rad/s^2 tipped it to 59 deg (crash
    cut). Both are refused at start, naming the parameter."""
    with pytest.raises(ConfigError, match=rf"flight_controller\.{name}: must be >= "):
        build(FlightParams, {name: value}, "flight_controller")


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("name, value", [("max_accel", 1.0), ("max_ang_accel", 3.0)])
def test_p_d_clamps_at_their_range_ends_fly_a_rotor_loss_down(config, name, value):
    """At the lower ends of the clamps, rotor 7 lost at 12 s (the bean transformation) is flown
    down: tilt <= 7 deg (4 deg with the defaults), soft touchdown, disarmed."""
    f = flight(config, {name: value}, {"fault_rotor_loss": [12.0, 7, 0.0]})
    assert_safe(f)
    assert f["result"].startswith("aborted: rotor 7 lost"), f["result"]
    assert f["tilt"] <= 7.0, f


# ------------------------------------------------------------- payload feed-forward
@pytest.mark.parametrize("mass, offset", [(5.0, [0.5, 0.0, 0.0]), (2.5, [1.0, 0.0, 0.0]),
                                          (1.25, [0.0, 0.0, 0.0]), (5.0, [0.0, 0.0, 1.0])])
def test_a_payload_moment_beyond_what_the_ring_holds_is_refused(mass, offset):
    """payload_mass / payload_offset may change in flight. 5 kg at 0.5 m (2.5 kg m, both in
    range) set in the transformation with nothing aboard tilted the ring 20 deg and flew it
    5 m off its setpoint, still armed when the mission's landing gave up (562 m with 0.7 m).
    A feed-forward moment m |p_xy| beyond 1 kg m is refused, as a parameter and through
    set_payload; a centred payload (or one straight below) is taken."""
    refused = mass * math.hypot(offset[0], offset[1]) > 1.0
    values = {"payload_mass": mass, "payload_offset": offset}
    if refused:
        with pytest.raises(ConfigError, match=r"flight_controller: payload_mass .* kg m is "
                                              r"beyond 1 kg m"):
            build(FlightParams, values, "flight_controller")
        with pytest.raises(ValueError, match=r"payload: payload_mass .* beyond 1 kg m"):
            FlightCore(load_config().robot).set_payload(mass, np.array(offset))
    else:
        assert build(FlightParams, values, "flight_controller").payload_mass == mass


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_wrong_payload_at_the_moment_bound_flies_the_transformation(config):
    """5 kg at 0.2 m (1 kg m, the bound) told in the transformation, nothing aboard: the ring
    finishes the mission within 5 deg and 0.3 m of its setpoint, touchdown <= 0.6 m/s."""
    def tell(run: ClosedLoop) -> None:
        if run.now >= 10.5 and run.flight.controller.payload.mass == 0.0:
            run.flight.set_payload(5.0, np.array([0.0, 0.2, 0.0]))

    f = flight(config, script=tell)
    assert_safe(f)
    assert f["result"] == "completed", f
    assert f["tilt"] <= 5.0 and f["err"] <= 0.3, f


# ------------------------------------------------------------------------- planner
def test_a_planner_without_pull_toward_its_target_is_refused(config):
    """reference_weight 0 (in its range 0 .. inf) leaves the QP no term toward the target: the
    first key form, sent in the 1 m hover (8.8 s, armed), raised ZeroDivisionError in the
    planner's step bound (the planner node's callback dies mid-flight). Refused at start; the
    smallest positive weight is taken (its transformations time out: a mission abort)."""
    with pytest.raises(ConfigError, match=r"transformation_planner: need reference_weight > 0"):
        PlannerParams.from_mapping({**config.node_params("transformation_planner"),
                                    "reference_weight": 0.0})
    p = PlannerParams.from_mapping({"reference_weight": 1e-6})
    planner = TransformationPlanner(RobotModel(config.robot), p)
    octagon, oval = (dict(key_forms(config))[k] for k in ("octagon", "oval"))
    assert planner.step_bound(octagon, oval) > 10**6


# ------------------------------------------------------------------------- mission
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_fastest_vertical_speed_still_lands_softly(config):
    """mission.vertical_speed 1.0 m/s (its range's end) planned the landing at that peak: the
    setpoint passes the ground still descending at 0.35 m/s and the ring touched down at
    0.86 m/s. The landing's peak is at most LAND_PEAK_SPEED (0.5 m/s): touchdown <= 0.3 m/s;
    the climbs keep the full speed."""
    f = flight(config, vertical_speed=1.0)
    assert_safe(f)
    assert f["result"] == "completed", f
    assert f["v_td"] <= 0.3, f
    phases = f["loop"].phases
    t_takeoff = next(t for t, p in phases if p == M.TAKEOFF)
    t_hover = next(t for t, p in phases if p == M.HOVER)
    assert t_hover - t_takeoff <= 4.5, phases  # 1 m at 1 m/s peak (1.9 s) + settle 1 s + ...


# ---------------------------------------------------------------------- the IMU timeout
def test_an_imu_timeout_below_the_imu_period_is_out_of_range():
    """imu_timeout 0.001 s (the old range's end) is below the boards' IMU period (400 Hz:
    2.5 ms): the IMU is never fresh, silently. With odom lost for good at 12 s the landing
    then had no IMU: open-loop, the ring hovered at 0.94 m while its dead reckoning reached
    the ground, motors off: touchdown at 4.25 m/s. Refused at start."""
    with pytest.raises(ConfigError, match=r"flight_controller\.imu_timeout: must be >= 0\.01"):
        build(FlightParams, {"imu_timeout": 0.001}, "flight_controller")


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_shortest_imu_timeout_lands_on_the_imu_after_odom_is_lost(config):
    """imu_timeout 0.01 s (its range's end), odom lost for good at 12 s: the failsafe landing
    flies on the IMU, touchdown <= 0.6 m/s, disarmed."""
    f = flight(config, {"imu_timeout": 0.01}, {"fault_odom_loss": [12.0, 0.0]})
    assert_safe(f)
    assert "on the IMU" in f["result"], f["result"]


# ------------------------------------------------------------- failsafe landing ranges
@pytest.mark.parametrize("values, bound", [({"odom_timeout": 10.0}, "<= 2.0"),
                                           ({"odom_timeout": 3.0}, "<= 2.0"),
                                           ({"land_speed": 1.0}, "<= 0.5"),
                                           ({"land_speed": 0.05}, ">= 0.1")])
def test_failsafe_values_that_fly_away_or_land_hard_are_out_of_range(values, bound):
    """Odom lost for good at 12 s (the bean transformation), each value in its old range:
    odom_timeout 10 s flew the last odom as fresh for 10 s: the ring climbed to 10.1 m, 15.6 m
    off its setpoint, and came down at 1.9 m/s (3 s: 1.9 m off, 2.6 m/s). land_speed 1.0 m/s
    touched down at 1.12 m/s (joint feedback lost: the same); land_speed 0.05 m/s landed on
    the IMU for 20 s and drifted 3.2 m. Refused at start, naming the parameter."""
    name, = values
    with pytest.raises(ConfigError, match=rf"flight_controller\.{name}: must be {bound}"):
        build(FlightParams, values, "flight_controller")


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("values, drift", [({"odom_timeout": 2.0}, 0.85),
                                           ({"land_speed": 0.5}, 0.3),
                                           ({"land_speed": 0.1}, 0.65)])
def test_failsafe_values_at_their_range_ends_land_a_lost_odom(config, values, drift):
    """Odom lost for good at 12 s with the values at their new range ends: touchdown <= 0.6
    m/s, the CoG within ``drift`` m of the controller's setpoint, disarmed."""
    f = flight(config, values, {"fault_odom_loss": [12.0, 0.0]})
    assert_safe(f)
    assert f["err"] <= drift, f


# ------------------------------------------------------------------------ the robot block
def test_a_robot_heavier_than_its_rotors_lift_is_refused(config):
    """link_mass 8.5 kg (a factor-10 typo of 0.85, in its range 0.01 .. 10): a model of 68 kg
    the rotors cannot lift, so the controller commands full thrust. On a plant 10 x lighter
    than its model (simulator.plant_mass_scale 0.1) that flew the ring 11.6 m off its
    setpoint, still armed when the mission's landing gave up. Refused at start: the weight
    must be below n_links x thrust_max x cos(rotor_tilt) (124 N; the shipped ring: 67 N)."""
    with pytest.raises(ConfigError, match=r"robot\.link_mass: the ring's weight 666\.9 N .* "
                                          r"not below its rotors' lift 124 N"):
        config.robot.replace(link_mass=8.5)
    assert config.robot.replace(link_mass=1.5).total_mass == 12.0
