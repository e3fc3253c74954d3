"""Faults flown in lock-step (:class:`~halo_ros.sim.runner.ClosedLoop`: the shipped cores, the
simulated world, the mission), the fault injected into the plant (a rotor's gain to zero, a
servo that stops following) or an input withheld from the cores, at a time and rotor / joint
drawn from a seeded generator. Each flight is judged by the fault campaign's numbers
(test_faults.py): no crash (tilt <= 20 deg, touchdown vertical speed <= 0.5 m/s, <= 1.0 m/s
after odom is lost for good), disarmed at the end, the CoG <= 1 m from where the fault struck
(<= 2 m for lost odom); a rotor dead before take-off: never above 0.3 m. All slow: the default
suite flies the campaign's cases.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from halo_ros.core.config import load_config
from halo_ros.core.flight_core import tilt_of
from halo_ros.core.interface_spec import fault_kind
from halo_ros.core.params import build
from halo_ros.planning import mission_core as M
from halo_ros.sim.runner import ClosedLoop

#: One worker flies these (see .ci/run-tests.sh).
pytestmark = pytest.mark.xdist_group("fault_flights")
#: The transformation mission with short holds (s).
MISSION = {"experiments": ["transformation"], "settle": 1.0, "key_form_hold": 0.5,
           "steady_time": 0.5}
RNG_SEED = 20240611


@pytest.fixture(scope="module")
def config():
    return load_config()


def draw(k: int) -> tuple[float, int]:
    """The k-th (fault time s in the hover and the transformations, rotor / joint index)."""
    rng = np.random.default_rng([RNG_SEED, k])
    return float(rng.uniform(8.5, 14.5)), int(rng.integers(8))


def fly(config, kind: str, t_fault: float, idx: int, seed: int = 0, **mission) -> dict:
    mp = build(M.MissionParams, {**config.node_params("mission"), **MISSION, **mission},
               "mission")
    loop = ClosedLoop(config, mp, sim_values={"seed": seed})
    plant = loop.world.plant
    rec: dict = {"at": None, "track": []}

    def inject(run: ClosedLoop) -> None:
        if rec["at"] is None and run.now >= t_fault:
            rec["at"], rec["t"] = plant.cog_position().copy(), run.now
            if kind == "rotor":
                plant._gains[idx] = 0.0
                plant._unit_gains = False
            elif kind == "servo":
                world, stuck = run.world, float(plant.joint_angles()[idx])
                apply = world._set_servo_command

                def stuck_command(q: np.ndarray) -> None:
                    q = np.array(q, dtype=float)
                    q[idx] = stuck
                    apply(q)

                world._set_servo_command = stuck_command
                stuck_command(world.servo_commands())
            else:
                run.withhold.add({"joints": "joint_states", "odom": "odom"}[kind])
        rec["track"].append((run.now, plant.cog_position().copy(),
                             plant.cog_velocity().copy(), tilt_of(plant.base_pose()[1]),
                             run.armed))

    loop.every(100.0, inject)
    res = loop.run(limit=90.0)
    tr = rec["track"]
    ground = tr[0][1][2]
    after = [x for x in tr if x[0] >= rec["t"]]
    # touchdown: the first time after the fault the CoG is within 1 cm of the ground
    k = next(j for j, x in enumerate(tr) if x[0] > rec["t"] and x[1][2] <= ground + 0.01)
    v_td = max(abs(x[2][2]) for x in tr[max(0, k - 10):k + 1])
    return {"loop": loop, "result": res.result, "faults": loop.faults,
            "tilt": max(math.degrees(x[3]) for x in after), "v_td": v_td,
            "armed": tr[-1][4], "dist": float(np.hypot(*(tr[-1][1] - rec["at"])[:2])),
            "z_max": max(x[1][2] for x in tr) - ground, "t": rec["t"]}


def assert_safe(f: dict, v_td: float = 0.5, dist: float = 1.0) -> None:
    assert f["tilt"] <= 20.0, f
    assert f["v_td"] <= v_td, f
    assert not f["armed"], f
    assert f["dist"] <= dist, f


@pytest.mark.timeout(300)
@pytest.mark.slow
@pytest.mark.parametrize("k", [0, 1])
def test_rotor_lost_in_flight_lands_at_once(config, k):
    t, i = draw(k)
    f = fly(config, "rotor", t, i)
    assert_safe(f)
    (t_r, report), = f["faults"]
    assert fault_kind(report) == "rotor_loss" and f"rotor {i + 1} lost" in report
    assert t_r - f["t"] <= 0.5
    assert f["result"].startswith(f"aborted: rotor {i + 1} lost")


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_rotor_lost_with_finish_phase_finishes_then_lands(config):
    t, i = draw(2)
    f = fly(config, "rotor", t, i, rotor_loss_action="finish_phase")
    assert_safe(f)
    assert [fault_kind(r) for _, r in f["faults"]] == ["rotor_loss"]
    mission = f["loop"].mission
    assert any("rotor_loss_action finish_phase" in ln for ln in f["loop"].log)
    # the phase of the fault ran to its end: no phase was entered after it but a landing
    t_r = f["faults"][0][0]
    later = [p for tp, p in f["loop"].phases if tp > t_r]
    assert later and all(p in (M.LAND, M.DISARM, M.DONE, M.ABORT_HOLD, M.ABORT_LAND,
                               M.ABORT_DISARM, M.ABORTED) or p.startswith("transform")
                         for p in later[:1] + later[1:]), later
    assert sum(p.startswith("transform") for p in later) <= 1
    assert not mission.running


@pytest.mark.slow  # the default suite flies this case in the campaign (test_faults.py)
@pytest.mark.timeout(300)
def test_rotor_dead_before_take_off_never_climbs_above_30_cm(config):
    _, i = draw(3)
    f = fly(config, "rotor", 0.0, i)
    assert f["z_max"] <= 0.3, f
    assert_safe(f)
    assert [fault_kind(r) for _, r in f["faults"]] == ["takeoff_refused"]


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_stuck_servo_stops_the_transformation_and_lands(config):
    t, j = draw(4)
    f = fly(config, "servo", t, j)
    assert_safe(f)
    if f["faults"]:  # stuck while the transformation moved that joint
        assert [fault_kind(r) for _, r in f["faults"]] == ["servo_fault"]
        assert f["result"].startswith(f"aborted: joint {j + 1} lags")
    else:  # stuck where it was to stay: nothing to see, the mission completes
        assert f["result"] == "completed"


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_stuck_servo_mid_transformation_is_found(config):
    f = fly(config, "servo", 10.6, 2)  # into the bean form, joint 3 moves 0.85 rad
    assert [fault_kind(r) for _, r in f["faults"]] == ["servo_fault"]
    assert_safe(f)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_joint_feedback_lost_lands_upright(config):
    t, _ = draw(5)
    f = fly(config, "joints", t, 0)
    assert_safe(f)
    assert [fault_kind(r) for _, r in f["faults"]] == ["joint_feedback_lost"]
    assert any("failsafe landing: touched down (CoG" in ln for ln in f["loop"].log)


@pytest.mark.timeout(300)
@pytest.mark.slow
@pytest.mark.parametrize("k", [6, 7])
def test_odom_lost_for_good_lands_on_the_imu(config, k):
    t, _ = draw(k)
    f = fly(config, "odom", t, 0, seed=k)
    assert_safe(f, v_td=1.0, dist=2.0)
    assert [fault_kind(r) for _, r in f["faults"]] == ["odom_lost"]
    log = f["loop"].log
    assert any("failsafe landing: touched down (accelerometer" in ln for ln in log)
    assert not any("touched down (CoG" in ln for ln in log)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_servo_fault_of_a_starved_bridge_holds_where_the_servos_are(config):
    """An overloaded bridge in the second transformation (Dynamixel servos): its tick and the
    servo bus run 40 ms of every 250 ms for 1 s (the setpoint falls ~0.3 rad behind the
    planner's stream), then joint_states arrive 40 ms of every 450 ms for 3 s. The planner's
    servo fault holds the measured form; the servos stop there (<= 0.05 rad past it; finishing
    the queued path first takes them 0.26 rad on toward the old goal and back, while the
    controller, on stale joint_states, flies the held form: 0.26 rad off), the controller's
    form stays within 0.1 rad of the plant's, and the abort lands upright where it struck."""
    mp = build(M.MissionParams, {**config.node_params("mission"), **MISSION}, "mission")
    loop = ClosedLoop(config, mp, sim_values={"seed": 0}, servos="dynamixel")
    plant = loop.world.plant
    rec: dict = {"start": None, "fault": None, "track": []}

    def within(t0: float, length: float, period: float) -> bool:
        """True while starved: in [t0, t0 + length) outside the first 40 ms of each period."""
        dt = loop.now - t0
        return 0.0 <= dt < length and dt % period >= 0.04 - 1e-9

    def stalled() -> bool:
        return rec["start"] is not None and within(rec["start"], 1.0, 0.25)

    def sparse() -> bool:
        return rec["start"] is not None and within(rec["start"] + 0.8, 3.0, 0.45)

    tick, cycle, states = loop._bridge_tick, loop._servo_cycle, loop._joint_states
    loop._bridge_tick = lambda: None if stalled() else tick()
    loop._servo_cycle = lambda: None if stalled() else cycle()
    loop._joint_states = lambda fb: None if stalled() or sparse() else states(fb)

    def watch(run: ClosedLoop) -> None:
        if rec["start"] is None and run.phases and run.phases[-1][1].endswith("(2/4)"):
            rec["start"] = run.phases[-1][0] + 0.1
        if rec["fault"] is None and run.faults:
            rec["fault"] = (run.now, plant.cog_position().copy(),
                            run.planner.last_published.copy())
        m = run.flight._measurement(run.now)
        rec["track"].append((run.now, plant.cog_position().copy(), tilt_of(plant.base_pose()[1]),
                             run.armed, plant.joint_angles().copy(),
                             None if m is None else m.q.copy()))

    loop.every(100.0, watch)
    res = loop.run(limit=60.0)
    assert [fault_kind(r) for _, r in loop.faults] == ["servo_fault"], loop.faults
    assert res.result.startswith("aborted: joint")
    t_f, at, held = rec["fault"]
    after = [x for x in rec["track"] if x[0] >= t_f]
    past = max(float(np.max(np.abs(x[4] - held))) for x in after)
    off = max(float(np.max(np.abs(x[5] - x[4]))) for x in after if x[3])
    tilt = max(math.degrees(x[2]) for x in after)
    dist = max(float(np.hypot(*(x[1] - at)[:2])) for x in after)
    assert past <= 0.05, past
    assert off <= 0.1, off
    assert tilt <= 10.0 and dist <= 0.3, (tilt, dist)
    assert not after[-1][3]
