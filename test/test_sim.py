"""Simulator glue (no ROS): plant behind the board emulator, mocap model, grasp rule."""

import itertools
import math

import numpy as np
import pytest

from halo_ros.core.config import ConfigError, load_config
from halo_ros.core.rotation import quat_from_euler, quat_multiply, quat_to_matrix
from halo_ros.hardware.bridge import ThrustCurve
from halo_ros.hardware.protocols.messages import (
    ROLE_BRIDGE,
    EscTelemetry,
    GripperCommand,
    GripperState,
    JointState,
    JointTargets,
    MotorCommand,
)
from halo_ros.hardware.transport import MemoryLink, TransportSettings, open_transport
from halo_ros.sim.emulator import BoardEmulator, EmulatorParams, board_settings
from halo_ros.sim.perturbation import PlantPerturbation
from halo_ros.sim.plant import PlantConfig
from halo_ros.sim.world import (
    GraspObjectConfig,
    MocapConfig,
    MocapModel,
    SimWorld,
    WorldConfig,
    place_outline,
    plant_differences,
    plant_perturbation,
    simulator_params,
    world_config,
    world_from_config,
)

G = 9.80665
QUIET = PlantConfig(thrust_noise_rel=0.0, thrust_noise_abs=0.0)
IDEAL = {"servo_time_constant": 0.0}  # ideal rate-limited servos (no position-loop lag)


def box_around_ring(world: SimWorld, margin: float = 0.15) -> np.ndarray:
    """An outline (4, 2) containing every gripper of the world's current form by ``margin``."""
    g = world.gripper_points_world()[:, :2]
    lo, hi = g.min(axis=0) - margin, g.max(axis=0) + margin
    return np.array([lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]])


def world_with_object(outline=None, **obj) -> SimWorld:
    """A quiet world, robot on the ground at the origin, object around it (default) at z = 0."""
    w = SimWorld(config=WorldConfig(plant=QUIET, mocap=MocapConfig(latency=0.0)))
    kw = {"height": 0.0, "grasp_height": 0.0, "height_tolerance": 0.05}
    kw.update(obj)
    cfg = GraspObjectConfig(outline=box_around_ring(w) if outline is None else outline, **kw)
    return SimWorld(config=WorldConfig(plant=QUIET, mocap=MocapConfig(latency=0.0), obj=cfg))


# ------------------------------------------------------------------- board model
def test_esc_commands_become_the_bridge_thrust():
    """rotor_thrusts T -> bridge curve -> ESC command -> plant thrust T (clamped to the range)."""
    w = SimWorld(config=WorldConfig(plant=QUIET, **IDEAL))
    curve = ThrustCurve()
    T = np.array([0.0, 0.5, 2.0, 5.0, 8.25, 12.0, 16.5, 20.0])
    w.apply_motor_commands(curve.command(T), 0.0)
    assert np.allclose(w.plant.thrust_commands(), np.minimum(T, 16.5), atol=1e-9)
    w.apply_joint_targets(np.full(8, 0.5), 0.0)
    assert np.allclose(w.plant.joint_targets(), 0.5)


def test_telemetry_follows_thrust():
    w = SimWorld(config=WorldConfig(plant=QUIET))
    assert np.all(w.motor_telemetry(0.0).rpm == 0.0)
    w.apply_motor_commands(np.array([0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.0, 1.0]), 0.0)
    tm = w.motor_telemetry(0.5)  # rotor lag 30 ms: settled
    assert np.all(np.diff(tm.rpm[:6]) > 0) and tm.rpm[5] == pytest.approx(9000.0, rel=1e-3)
    assert np.all(tm.voltage < 25.2) and np.all(tm.current >= 0)


def test_board_calls_advance_the_plant_to_their_time():
    """Each board call first steps the plant to its time (never backwards); a command applies
    from there."""
    w = SimWorld(config=WorldConfig(plant=QUIET, **IDEAL))
    assert w.advance_to(0.1) == 50 and w.time == pytest.approx(0.1)
    assert w.advance_to(0.05) == 0 and w.time == pytest.approx(0.1)  # never backwards
    w.apply_joint_targets(np.full(8, 0.5), 0.15)
    assert w.time == pytest.approx(0.15) and np.allclose(w.plant.joint_targets(), 0.5)
    q0 = w.plant.joint_angles()
    q = w.joint_angles(0.25)  # 0.1 s of servo motion at 1 rad/s toward 0.5
    assert w.time == pytest.approx(0.25)
    assert np.allclose(q, q0 + np.clip(0.5 - q0, -0.1, 0.1), atol=1e-9)
    w.apply_motor_commands(np.full(8, 0.5), 0.3)
    assert np.allclose(w.plant.thrust_commands(), ThrustCurve().thrust(0.5))
    w.apply_motor_commands(np.zeros(8), 0.05)  # stamped in the past: at once
    assert np.all(w.plant.thrust_commands() == 0.0) and w.time == pytest.approx(0.3)


def test_emulator_firmware_drives_the_plant_over_mavlink_bytes():
    """The real BoardEmulator with the world as its model, MAVLink 2 bytes over a memory link:
    ESCs arm after safe commands, a thrust command lifts the plant, joint targets move the
    servos, feedback carries the plant's joint angles."""
    world = SimWorld(config=WorldConfig(plant=QUIET, **IDEAL))
    a, b = MemoryLink.pair()
    board = open_transport(board_settings("mavlink", "memory"), link=a)
    bridge = open_transport(TransportSettings(role=ROLE_BRIDGE), link=b)
    emu = BoardEmulator(board, EmulatorParams(), model=world, clock=world.clock)
    curve = ThrustCurve()
    t = 0.0
    got: list = []

    def run_until(t_end: float, cmd: np.ndarray | None) -> None:
        nonlocal t
        while t < t_end - 1e-9:
            t += 0.01
            if cmd is not None:
                bridge.send(MotorCommand(tuple(float(c) for c in cmd)))
            emu.step(now=t)
            got.extend(bridge.receive(0.0))

    run_until(0.3, np.zeros(8))  # safe commands: the ESCs arm
    assert emu.esc_armed
    hover = world.plant.model.mass * G / 8
    run_until(1.3, curve.command(np.full(8, 1.3 * hover / math.cos(math.radians(20)))))
    pos, _ = world.plant.base_pose()
    assert pos[2] > 0.2  # lifted off
    assert np.allclose(world.plant.thrust_commands(), 1.3 * hover / math.cos(math.radians(20)))
    q_t = world.plant.model.regular_polygon() + np.array([0.2, -0.2, 0, 0, 0, 0, 0, 0])
    bridge.send(JointTargets(tuple(q_t)))
    run_until(1.8, np.zeros(8))
    assert np.allclose(world.plant.joint_angles(), q_t, atol=1e-9)  # 0.2 rad at 1 rad/s
    states = [m for m in got if isinstance(m, JointState)]
    assert len(states) >= 100
    assert np.allclose(states[-1].positions, world.plant.joint_angles(), atol=1e-3)
    assert any(isinstance(m, EscTelemetry) and max(m.rpm) > 0 for m in got)
    emu.stop()
    bridge.close()


def test_servo_loop_smooths_irregular_targets():
    """Targets stepping along a ramp at an irregular ~20 Hz: ideal rate-limited servos dash to
    each step and stop (stop-and-go), the first-order position loop moves continuously."""
    rng = np.random.default_rng(3)
    times = np.cumsum(rng.uniform(0.03, 0.07, 30))  # irregular arrival
    q0 = 2 * math.pi / 8
    speeds = {}
    for tc in (0.0, 0.05):
        w = SimWorld(config=WorldConfig(plant=QUIET, servo_time_constant=tc))
        q_prev, t, v, k = w.plant.joint_angles()[0], 0.0, [], 0
        for _ in range(int((times[-1] - 0.1) / 0.002)):
            t += 0.002
            while k < len(times) and times[k] <= t:  # 0.025 rad steps, 0.5 rad/s on average
                w.apply_joint_targets(np.full(8, q0 + 0.025 * (k + 1)), times[k])
                k += 1
            w.advance_to(t)
            q = w.plant.joint_angles()[0]
            v.append((q - q_prev) / 0.002)
            q_prev = q
        speeds[tc] = np.array(v[100:])  # after the start-up
    assert np.mean(speeds[0.0] < 1e-6) > 0.25  # ideal servos stand still a quarter of the time
    assert np.max(speeds[0.0]) == pytest.approx(1.0)  # ... and otherwise run at full speed
    assert np.min(speeds[0.05]) > 0.05 and np.max(speeds[0.05]) < 0.95  # continuous motion
    assert np.mean(speeds[0.05]) == pytest.approx(np.mean(speeds[0.0]), rel=0.1)


@pytest.mark.parametrize(("servo_tc", "closure_max"), [(0.0, 0.001), (0.05, 0.001)])
def test_planner_bridge_servos_transform_smoothly(servo_tc, closure_max):
    """Octagon -> bean: the planner's 20 Hz closed-ring steps (speed fraction 0.5) through the
    bridge's first-order hold and the servos (ideal, or with their position loop). The measured
    ring stays closed within ``closure_max`` m (0.02 / 0.11 mm measured; servos clipped each on
    its own give 8.9 mm for the ideal ones; per-joint dashes at the servo speed, the bridge
    without interpolation, 18 / 7.6 mm); with the position loop
    the joints also move without stop-and-go and never at the full servo speed."""
    from halo_ros.hardware.bridge import BridgeCore, BridgeParams
    from halo_ros.hardware.protocols.messages import FLAG_ESC_ARMED, ROLE_BOARD, Heartbeat
    from halo_ros.planning.planner import PlannerParams, TransformationPlanner, key_forms

    cfg = load_config()
    w = SimWorld(cfg.robot, WorldConfig(plant=QUIET, servo_time_constant=servo_tc))
    model = w.plant.model
    values = dict(cfg.node_params("transformation_planner"))
    values["speed_fraction"] = 0.5
    planner = TransformationPlanner(model, PlannerParams.from_mapping(values))
    planner.reset(w.plant.joint_angles())
    planner.set_target(dict(key_forms(cfg))["bean"])
    core = BridgeCore(BridgeParams.from_values(cfg.robot, {}), 0.0)
    core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED), 0.0)
    core.on_message(JointState(0, tuple(w.plant.joint_angles()), (0.0,) * 8), 0.0)
    names = [f"joint{i + 1}" for i in range(8)]
    t, speeds, closure, planning = 0.0, [], [], []
    q_prev = w.plant.joint_angles()
    while t < 3.5:
        t = round(t + 0.002, 6)
        if round(t * 1000) % 50 == 0:  # planner at 20 Hz
            planner.step()
            core.on_joint_targets(names, list(planner.q), t)
        if round(t * 1000) % 10 == 0:  # board feedback and bridge tick at 100 Hz
            core.on_message(JointState(round(t * 1e6), tuple(w.joint_angles(t)), (0.0,) * 8), t)
            for m in core.tick(t):
                if isinstance(m, JointTargets):
                    w.apply_joint_targets(np.array(m.positions), t)
        w.advance_to(t)
        q = w.plant.joint_angles()
        speeds.append(np.max(np.abs(q - q_prev)) / 0.002)
        closure.append(np.linalg.norm(model.closure_residual(q)[:2]))
        planning.append(planner.state == "moving")
        q_prev = q
    assert planner.state == "reached"
    assert max(closure) < closure_max, max(closure)
    if servo_tc > 0.0:
        on = np.flatnonzero(planning)
        moving = np.array(speeds)[on[0] + 50:on[-1]]  # while the planner moves, after 0.1 s
        assert moving.size > 500 and np.min(moving) > 0.05  # never stands still mid-way
        assert max(speeds) < 0.7  # never dashes at the servo speed (1 rad/s)


@pytest.mark.slow  # the lock-step mission flies the key forms by default
def test_closed_loop_key_forms_without_ros():
    """The whole loop on the shipped cores at real rates, no ROS (``sim.runner.ClosedLoop``):
    mocap odom (100 Hz, 10 ms latency, noise) and board feedback with joint velocities (100 Hz,
    through the bridge codec) into the flight core (200 Hz), its thrusts through the bridge curve
    and the boards into the plant, the planner core (20 Hz, speed fraction 0.5) through the
    bridge's interpolation into the servos; take-off to 1 m and the key forms octagon -> oval ->
    bean -> octagon. The CoG stays within 3 cm, the yaw within 1 deg, no cycle saturates (the
    demo's figures are 10 cm and 3 deg)."""
    from halo_ros.planning.planner import key_forms
    from halo_ros.tools import robustness as rb

    cfg = load_config()
    f = rb.Flight(cfg, rb.SCENARIOS["nominal"], planner_values={"speed_fraction": 0.5})
    r = rb.transform(f)
    assert f.loop.planner.state == "reached"
    f.loop.advance(f.now + 2.0)  # the servos' lag behind the planner's last target
    forms = [q for _, q in key_forms(cfg)]
    assert np.allclose(f.loop.world.plant.joint_angles(), forms[-1], atol=1e-3)
    assert r.metric < 0.03, r.metric
    assert math.degrees(r.extra["max_yaw_error"]) < 1.0, r.extra
    window = r.t >= 3.0
    assert r.saturated == 0 and window.sum() > 1000
    print(f"closed loop: max CoG error {r.metric * 100:.2f} cm, max yaw "
          f"{math.degrees(r.extra['max_yaw_error']):.2f} deg")


def test_closed_loop_runs_each_part_at_the_multiples_of_its_period():
    """``ClosedLoop``'s schedule over two ``advance`` calls: each script at every multiple of
    its period (µs) from 0, after the plant of that instant and before its flight controller
    step (200 Hz); simulated time ends on the first instant of the 1 ms grid (the periods'
    greatest common divisor) past the end."""
    from halo_ros.sim.runner import US, ClosedLoop

    loop = ClosedLoop(load_config(), None)
    calls: dict[str, list[tuple[int, float, int]]] = {"a": [], "b": []}
    for name, rate in (("a", 250.0), ("b", 40.0)):
        loop.every(rate, lambda lp, n=name: calls[n].append(
            (lp.now_us, lp.world.time, lp.counters["thrust_cycles"])))
    loop.advance(0.1)
    assert loop.now_us == 101_000
    loop.advance(0.25)
    assert loop.now_us == 251_000
    for name, period in (("a", 4000), ("b", 25000)):
        times = [t for t, _, _ in calls[name]]
        assert times == list(range(0, 250_001, period)), name
        for t, world_t, cycles in calls[name]:
            assert world_t == pytest.approx(t // 2000 * 2000 / US, abs=1e-12)  # 500 Hz plant
            assert cycles == -(-t // 5000)  # the flight steps strictly before t


# --------------------------------------------------------------------------- mocap
def test_mocap_rate_latency_and_stamps():
    cfg = MocapConfig(rate=120.0, latency=0.02, position_noise=0.0, attitude_noise=0.0,
                      velocity_noise=0.0, angular_velocity_noise=0.0)
    w = SimWorld(config=WorldConfig(plant=QUIET, mocap=cfg))
    delivered = []
    for k in range(1, 1001):  # 1 s in 1 ms polls
        t = k * 1e-3
        for s in w.take_mocap(t):
            delivered.append((t, s))
    caps = np.array([s.t for _, s in delivered])
    assert caps[0] == 0.0
    assert len(caps) == math.floor(0.98 * 120) + 1  # captured by 1 s - latency
    assert np.allclose(np.diff(caps), 1 / 120, atol=w.plant.dt + 1e-9)  # on the plant grid
    lat = np.array([t - s.t for t, s in delivered])
    assert np.all(lat >= 0.02 - 1e-9) and np.all(lat <= 0.02 + 1e-3 + 1e-9)
    pos, _quat = w.plant.base_pose()
    assert np.allclose(delivered[-1][1].position, pos, atol=1e-6)


def test_mocap_noise_statistics():
    cfg = MocapConfig(rate=500.0, latency=0.0, position_noise=0.002, attitude_noise=0.01,
                      velocity_noise=0.03, angular_velocity_noise=0.02, seed=7)
    w = SimWorld(config=WorldConfig(plant=PlantConfig(ground=False, thrust_noise_rel=0.0,
                                                      thrust_noise_abs=0.0), mocap=cfg))
    w.plant.reset(base_position=[0, 0, 5.0])  # free fall is fine: compare with the truth
    errs, angs, verr, werr = [], [], [], []
    for k in range(1, 2001):
        t = k * 2e-3
        for s in w.take_mocap(t):
            pos, quat = w.plant.base_pose()
            vel, om = w.plant.base_twist()
            errs.append(s.position - pos)
            dq = quat_multiply(np.array([-quat[0], -quat[1], -quat[2], quat[3]]), s.quat)
            angs.append(2 * np.arctan2(np.linalg.norm(dq[:3]), abs(dq[3])))
            verr.append(s.linear - quat_to_matrix(quat).T @ vel)
            werr.append(s.angular - om)
    errs, verr, werr = np.array(errs), np.array(verr), np.array(werr)
    assert len(errs) >= 1990
    assert np.allclose(errs.std(axis=0), 0.002, rtol=0.1)
    assert abs(errs.mean()) < 3e-4
    # the angle of a 3-D Gaussian rotation vector is Maxwell-distributed: RMS = sqrt(3) sigma
    assert np.sqrt(np.mean(np.square(angs))) == pytest.approx(math.sqrt(3) * 0.01, rel=0.1)
    assert np.allclose(verr.std(axis=0), 0.03, rtol=0.1)
    assert np.allclose(werr.std(axis=0), 0.02, rtol=0.1)


def test_mocap_twist_is_in_the_child_frame():
    cfg = MocapConfig(rate=100.0, latency=0.0, position_noise=0.0, attitude_noise=0.0,
                      velocity_noise=0.0, angular_velocity_noise=0.0)
    w = SimWorld(config=WorldConfig(plant=PlantConfig(ground=False, thrust_noise_rel=0.0,
                                                      thrust_noise_abs=0.0), mocap=cfg))
    w.plant.reset(base_position=[0, 0, 50.0], base_quat=quat_from_euler(0, 0, math.pi / 2),
                  base_velocity=[1.0, 0.0, 0.0], omega=[0.0, 0.0, 0.0])
    s = w.take_mocap(0.0)[0]
    assert np.allclose(s.linear, [0.0, -1.0, 0.0], atol=1e-9)  # world +x = body -y at yaw 90
    assert np.allclose(s.quat, quat_from_euler(0, 0, math.pi / 2), atol=1e-12)


def test_mocap_velocity_is_the_mean_over_the_capture_period():
    """While the servos move the base link relative to the CoG in per-step increments, the
    mocap velocity is the difference of consecutive (true) positions, not the instantaneous
    stop-and-go velocity."""
    cfg = MocapConfig(rate=100.0, latency=0.0, position_noise=0.0, attitude_noise=0.0,
                      velocity_noise=0.0, angular_velocity_noise=0.0)
    w = SimWorld(config=WorldConfig(plant=PlantConfig(ground=False, thrust_noise_rel=0.0,
                                                      thrust_noise_abs=0.0), mocap=cfg,
                                    initial_position=np.array([0.0, 0.0, 50.0])))
    w.apply_joint_targets(w.plant.joint_angles() + np.array([0.3, -0.3] * 4), 0.0)
    samples = []
    for k in range(1, 41):
        samples += w.take_mocap(k * 0.01)
    assert len(samples) == 41
    for a, b in itertools.pairwise(samples[1:]):
        v_world = quat_to_matrix(b.quat) @ b.linear
        assert np.allclose(v_world, (b.position - a.position) / (b.t - a.t), atol=1e-9)
    moving = [np.linalg.norm(s.linear[:2]) for s in samples[2:20]]
    assert min(moving) > 0.05  # the base link slides while the form changes


# --------------------------------------------------------------------------- grasp
ALL_ON = np.ones(8, dtype=bool)
ALL_OFF = np.zeros(8, dtype=bool)


@pytest.mark.parametrize("protocol", ["mavlink", "serial"])
def test_gripper_frames_through_the_board_grasp_the_object(protocol):
    """GripperCommand frames from the bridge side reach the world through the real board
    firmware; the board's GripperState reports 2 while the object is held, 0 after release."""
    world = world_with_object()
    a, b = MemoryLink.pair()
    board = open_transport(board_settings(protocol, "memory"), link=a)
    bridge = open_transport(TransportSettings(protocol=protocol, url="memory", role=ROLE_BRIDGE),
                            link=b)
    emu = BoardEmulator(board, EmulatorParams(), model=world, clock=world.clock)
    t = 0.0
    got: list = []

    def run(steps: int) -> None:
        nonlocal t
        for _ in range(steps):
            t += 0.01
            emu.step(now=t)
            got.extend(m for m in bridge.receive(0.0) if isinstance(m, GripperState))

    run(5)
    assert got and got[-1].states == (0,) * 8
    bridge.send(GripperCommand(1, (1,) * 8))
    run(20)
    assert world.object.grasped and got[-1].states == (2,) * 8 and got[-1].command_id == 1
    bridge.send(GripperCommand(2, (0,) * 8))
    run(20)
    assert not world.object.grasped and got[-1].states == (0,) * 8
    assert world.counters.grasps == 1 and world.counters.releases == 1


def test_magnets_on_away_from_the_object_do_not_grasp():
    far = place_outline(np.array([[0, 0], [1, 0], [1, 1], [0, 1]]), np.array([5.0, 5.0]), 0.0)
    w = world_with_object(outline=far)
    w.apply_gripper_command(ALL_ON, 0.0)
    w.advance_to(0.1)
    assert not w.object.grasped and w.plant.payload is None
    assert list(w.gripper_state(0.1)) == [1] * 8  # on, not holding
    assert "8 gripper(s) not over the object" in w.counters.last_grasp
    # over it, but 0.2 m too high above a 0-height object (tolerance 0.05)
    w2 = world_with_object(grasp_height=0.2)
    w2.apply_gripper_command(ALL_ON, 0.0)
    w2.advance_to(0.05)
    assert not w2.object.grasped and "grasp height" in w2.counters.last_grasp
    assert 2 not in w2.gripper_state(0.05)


def test_grasp_only_when_on_and_touching_and_drop_when_off():
    """Touching but off: nothing. On: the object attaches at once, state 2 for every gripper
    that is on. Off: it drops, states 0."""
    w = world_with_object()
    w.advance_to(0.1)
    assert not w.object.grasped and list(w.gripper_state(0.1)) == [0] * 8
    w.apply_gripper_command(ALL_ON, 0.1)
    assert w.object.grasped and list(w.gripper_state(0.1)) == [2] * 8
    assert w.counters.grasps == 1 and "by 8 gripper(s)" in w.counters.last_grasp
    w.apply_gripper_command(ALL_OFF, 0.2)
    assert not w.object.grasped and list(w.gripper_state(0.2)) == [0] * 8
    assert w.counters.releases == 1 and "on the ground" in w.counters.last_grasp


def test_commands_take_effect_at_their_time():
    """A board call at t advances the world to t first, then applies (BoardModel rule)."""
    w = world_with_object()
    w.apply_gripper_command(ALL_ON, 0.05)
    assert w.time == pytest.approx(0.05) and w.object.grasped
    assert w.counters.last_grasp.startswith("grasped at t=0.050 s")
    with pytest.raises(ValueError, match="need 8 values"):
        w.apply_gripper_command(np.ones(3, dtype=bool), 0.06)


def test_partial_grip_state_and_release_only_when_every_holder_is_off():
    w = world_with_object()
    some = np.array([1, 0, 1, 0, 1, 0, 1, 0], dtype=bool)
    w.apply_gripper_command(some, 0.0)
    assert w.object.grasped
    assert list(w.gripper_state(0.0)) == [2, 0, 2, 0, 2, 0, 2, 0]
    # gripper 2 switched on over the held object joins; 1 off: the others still hold
    w.apply_gripper_command(np.array([0, 1, 1, 0, 1, 0, 1, 0], dtype=bool), 0.01)
    assert w.object.grasped and list(w.gripper_state(0.01)) == [0, 2, 2, 0, 2, 0, 2, 0]
    w.apply_gripper_command(ALL_OFF, 0.02)
    assert not w.object.grasped and list(w.gripper_state(0.02)) == [0] * 8


def test_grasp_lift_carry_and_set_down():
    """Grasped on the ground: the weight is carried only once the grippers rise above the grasp
    height (+ hysteresis), with the lumped masses balancing the object's CoG; set down when
    they come back; released where it was put."""
    w = world_with_object(mass=1.25)
    pos0, quat0 = w.plant.base_pose()
    rest = w.object.polygon.vertices.copy()
    w.apply_gripper_command(ALL_ON, 0.0)
    assert w.object.grasped and not w.object.carried and w.plant.payload is None
    hover = (w.plant.model.mass + 1.25) * G / 8 / math.cos(math.radians(20))
    w.plant.set_thrust_commands(np.full(8, 1.15 * hover))
    lifted_at = None
    t = w.time
    while t < 3.0 and lifted_at is None:
        t += 0.002
        w.advance_to(t)
        if w.object.carried:
            lifted_at = t
    assert lifted_at is not None
    assert w.counters.lifts == 1
    grip_lift = float(np.mean(w.gripper_points_world()[:, 2]))
    assert 0.005 < grip_lift < 0.01  # hysteresis 5 mm (+ one step of motion)
    pl = w.plant.payload
    assert pl is not None and pl.masses.sum() == pytest.approx(1.25) and pl.balanced
    assert w.plant.body().mass == pytest.approx(6.8 + 1.25)
    gp = w.plant.model.gripper_points(w.plant.joint_angles())[pl.grippers]
    assert np.allclose(pl.masses @ gp / 1.25, w.object.body_cog(), atol=1e-9)
    w.advance_to(t + 0.5)
    pos, quat = w.plant.base_pose()
    out = w.object_outline()
    assert out[0, 2] > 0.05  # hanging above the ground
    rel = np.zeros((len(rest), 3))
    rel[:, :2] = rest - pos0[:2]
    expect = (rel @ quat_to_matrix(quat0)) @ quat_to_matrix(quat).T + pos
    assert np.allclose(out[:, :2], expect[:, :2], atol=1e-9)
    assert np.linalg.norm(pos - pos0) > 0.1  # it did move
    w.plant.set_thrust_commands(np.full(8, 0.8 * hover))
    while w.object.carried and t < 6.0:
        t += 0.002
        w.advance_to(t)
    assert not w.object.carried and w.counters.set_downs == 1 and w.plant.payload is None
    moved = w.object_outline()
    w.apply_gripper_command(ALL_OFF, t)
    assert not w.object.grasped and "on the ground" in w.counters.last_grasp
    assert np.allclose(w.object.polygon.vertices, moved[:, :2], atol=1e-9)
    assert np.allclose(w.object_outline()[:, 2], 0.0)


def test_release_in_the_air_drops_the_object():
    w = world_with_object(mass=1.0)
    w.apply_gripper_command(ALL_ON, 0.0)
    w.plant.set_thrust_commands(np.full(8, 14.0))
    w.advance_to(1.0)
    assert w.object.carried
    mass_before = w.plant.body().mass
    w.apply_gripper_command(ALL_OFF, 1.0)
    assert "dropped from" in w.counters.last_grasp
    assert mass_before == pytest.approx(7.8) and w.plant.body().mass == pytest.approx(6.8)
    assert w.plant.payload is None and w.counters.releases == 1


def test_carried_weight_hangs_on_the_holding_grippers_only():
    w = world_with_object(mass=1.0)
    some = np.array([1, 1, 1, 1, 0, 1, 1, 1], dtype=bool)
    w.apply_gripper_command(some, 0.0)
    w.plant.set_thrust_commands(np.full(8, 14.0))
    w.advance_to(0.5)
    assert w.object.carried
    assert sorted(w.plant.payload.grippers.tolist()) == [0, 1, 2, 3, 5, 6, 7]
    w.apply_gripper_command(np.array([1, 1, 1, 0, 0, 1, 1, 1], dtype=bool), 0.5)
    assert sorted(w.plant.payload.grippers.tolist()) == [0, 1, 2, 5, 6, 7]
    assert w.plant.payload.masses.sum() == pytest.approx(1.0)


# ------------------------------------------------------------------ downwash, dropout
def _carried_world(downwash: float, outline_margin: float = 0.15) -> SimWorld:
    w = SimWorld(config=WorldConfig(plant=QUIET, mocap=MocapConfig(latency=0.0)))
    cfg = GraspObjectConfig(outline=box_around_ring(w, outline_margin), height=0.0,
                            grasp_height=0.0, height_tolerance=0.05, mass=1.0)
    w = SimWorld(config=WorldConfig(plant=QUIET, mocap=MocapConfig(latency=0.0), obj=cfg,
                                    object_downwash=downwash))
    w.apply_gripper_command(ALL_ON, 0.0)
    w.plant.set_thrust_commands(np.full(8, 14.0))
    w.advance_to(0.5)
    assert w.object.carried
    return w


def test_downwash_is_the_fraction_of_the_thrust_of_the_rotors_over_the_object():
    w = _carried_world(0.05)
    force, over = w.downwash()
    assert over.all()  # the box covers the whole ring
    # the force of the step just taken = 5 % of the thrust state before it (14 N each)
    assert force[2] == pytest.approx(-0.05 * 8 * 14.0, rel=1e-3)
    assert np.allclose(force[:2], 0.0)
    # it acts on the plant: the vertical acceleration drops by F / M vs. no downwash
    w0 = _carried_world(0.0)
    a, _ = w.plant.acceleration()
    a0, _ = w0.plant.acceleration()
    M = w.plant.body().mass
    assert a0[2] - a[2] == pytest.approx(0.05 * 8 * 14.0 / M, rel=0.02)
    # not carried (released): no force
    w.apply_gripper_command(ALL_OFF, w.time)
    w.advance_to(w.time + 0.01)
    assert not w.downwash()[0].any()


def test_downwash_only_from_rotors_over_the_outline_at_their_position():
    """Outline = half the ring (x > ring centre): only the rotors there push, and the torque
    about the CoG is theirs (p x f)."""
    probe = SimWorld(config=WorldConfig(plant=QUIET))
    g = probe.gripper_points_world()[:, :2]
    r = probe.plant.model.rotor_positions(probe.plant.joint_angles())
    cx = float(np.mean(r[:, 0]))
    lo, hi = g.min(axis=0) - 0.15, g.max(axis=0) + 0.15
    half = np.array([[cx, lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [cx, hi[1]]])
    cfg = GraspObjectConfig(outline=half, height=0.0, grasp_height=0.0, height_tolerance=0.05,
                            mass=0.5)
    w = SimWorld(config=WorldConfig(plant=QUIET, obj=cfg, object_downwash=0.1))
    inside = np.flatnonzero(g[:, 0] > cx)
    on = np.zeros(8, dtype=bool)
    on[inside] = True
    w.apply_gripper_command(on, 0.0)
    assert w.object.grasped
    w.plant.set_thrust_commands(np.full(8, 13.0))
    w.advance_to(0.5)
    assert w.object.carried
    force, over = w.downwash()
    assert np.array_equal(over, r[:, 0] > cx) and 0 < over.sum() < 8
    u = w.plant.thrusts()  # thrust state now; the force used the state of the step before
    assert force[2] == pytest.approx(-0.1 * u[over].sum(), rel=1e-3)


def _captures(model: MocapModel, n: int) -> list:
    pos, quat, z = np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(3)
    got = []
    for k in range(n):
        model.capture(k * 0.01, pos, quat, z, z)
        got += model.due(k * 0.01)
    return got


@pytest.mark.parametrize("seed", [3, 11])
def test_mocap_dropout_rate_within_binomial_bounds(seed):
    p, n = 0.2, 4000
    m = MocapModel(MocapConfig(latency=0.0, dropout=p, seed=seed))
    got = _captures(m, n)
    assert m.captured == n
    sd = math.sqrt(n * p * (1 - p))  # 25.3
    assert abs(m.dropped - n * p) < 4 * sd
    assert len(got) == n - m.dropped
    # same seed, same losses; the surviving samples' noise does not depend on the dropout
    again = _captures(MocapModel(MocapConfig(latency=0.0, dropout=p, seed=seed)), n)
    assert [s.t for s in got] == [s.t for s in again]
    full = {s.t: s for s in _captures(MocapModel(MocapConfig(latency=0.0, seed=seed)), n)}
    assert all(np.array_equal(s.position, full[s.t].position) for s in got)
    other = _captures(MocapModel(MocapConfig(latency=0.0, dropout=p, seed=seed + 1)), n)
    assert [s.t for s in got] != [s.t for s in other]


def test_world_mocap_dropout_loses_odom_samples():
    w = SimWorld(config=WorldConfig(plant=QUIET, mocap=MocapConfig(latency=0.0, dropout=0.5)))
    got = w.take_mocap(1.0)
    assert w.mocap.captured == 101  # 100 Hz over 1 s + the one at 0
    assert abs(len(got) - 50.5) < 4 * 5.03  # binomial(101, 0.5): sd 5.03
    assert w.status()["mocap_dropped"] == w.mocap.dropped == 101 - len(got)


# -------------------------------------------------------------------------- config
def test_world_from_the_default_config():
    cfg = load_config()
    w = world_from_config(cfg)
    sample = np.asarray(cfg.nodes["object_samples"]["demo"]).reshape(-1, 2)
    sim = cfg.node_params("simulator")
    pos = np.asarray(sim.get("object_position", [1.4, 0.0]))
    assert np.allclose(w.object.polygon.vertices[0], sample[0] + pos) or \
        np.allclose(np.sort(w.object.polygon.vertices, axis=0), np.sort(sample + pos, axis=0))
    assert w.object.config.mass == pytest.approx(1.25)
    assert w.config.plant.thrust_noise_rel > 0 and w.config.mocap.position_noise > 0
    assert w.curve == ThrustCurve.from_config(cfg)
    assert w.config.plant.perturbation.is_nominal and w.config.object_downwash == 0.0
    assert plant_differences(sim) == []
    # nothing at the start position is over the object
    w.apply_gripper_command(ALL_ON, 0.0)
    assert not w.object.grasped


def test_world_config_errors_name_the_key():
    cfg = load_config()
    cases = [({"object_sample": "nope"}, "simulator.object_sample"),
             ({"object_position": [1.0]}, "simulator.object_position"),
             ({"object_outline": [0, 0, 1, 1, 2, 2]}, "simulator.object_outline"),
             ({"rate_hz": 100.0}, "simulator.rate_hz"),
             ({"mocap_rate": 0.0}, "simulator.mocap_rate"),
             ({"mocap_dropout": 1.5}, "simulator.mocap_dropout"),
             ({"plant_extra_masses": [1, 0.3]}, "simulator.plant_extra_masses: needs flat"),
             ({"plant_extra_masses": [9, 0.3, 0.2]}, "simulator.plant_extra_masses: link 9"),
             ({"plant_rotor_gains": [1.0] * 7}, "simulator.plant_rotor_gains"),
             ({"plant_rotor_time_constant": [0.05] * 3}, "simulator.plant_rotor_time_constant"),
             ({"wind_force": [1.0, 2.0]}, "simulator.wind_force"),
             ({"object_downwash": -0.1}, "simulator.object_downwash"),
             ({"initial_form": [0.1] * 3}, "simulator.initial_form"),
             ({"colour": 1}, "simulator.colour: unknown parameter")]
    for values, message in cases:
        with pytest.raises(ConfigError) as err:
            world_config(values, cfg)
        assert message in str(err.value), (values, str(err.value))
    assert world_config({"object_sample": ""}, cfg).obj is None


def test_parameters_map_to_the_plant_perturbation():
    values = {"plant_mass_scale": 1.15, "plant_extra_masses": [3, 0.2, 0.3, 5, -0.1, 0.1],
              "plant_inertia_scale": 0.9, "plant_rotor_gains": [1.1, 0.9] * 4,
              "plant_rotor_time_constant": [0.08], "plant_tilt_error": 0.02,
              "wind_force": [3.0, 0.0, 0.0], "wind_gust_amplitude": 1.0,
              "wind_gust_frequency": 1.0, "wind_gust_noise": 0.5}
    pert = plant_perturbation(simulator_params(values), 8)
    assert pert == PlantPerturbation(mass_scale=1.15, extra_masses=((3, 0.2, 0.3), (5, -0.1, 0.1)),
                                     inertia_scale=0.9, rotor_gains=(1.1, 0.9) * 4,
                                     rotor_time_constant=(0.08,), tilt_error=0.02,
                                     wind_force=(3.0, 0.0, 0.0), wind_gust_amplitude=1.0,
                                     wind_gust_frequency=1.0, wind_gust_noise=0.5)
    assert plant_perturbation(simulator_params({}), 8).is_nominal


def test_plant_differences_name_what_differs():
    assert plant_differences({}) == []
    assert plant_differences({"plant_mass_scale": 1, "wind_force": [0, 0, 0]}) == []
    got = plant_differences({"plant_mass_scale": 1.15, "object_downwash": 0.05,
                             "mocap_dropout": 0.1, "wind_force": [3, 0, 0], "seed": 4,
                             "plant_extra_masses": [2, 0.1, 0.3]})
    assert got == [("plant_mass_scale", 1.15), ("plant_extra_masses", [2.0, 0.1, 0.3]),
                   ("wind_force", [3.0, 0.0, 0.0]), ("object_downwash", 0.05),
                   ("mocap_dropout", 0.1)]


# ------------------------------------------------------------ plant differences, world level
COS20 = math.cos(math.radians(20.0))


def _still_world(**values) -> SimWorld:
    """A world from simulator parameters: no noise, no ground, no rotor lag, 1 m up."""
    base = {"thrust_noise_rel": 0.0, "thrust_noise_abs": 0.0, "ground": False,
            "rotor_time_constant": 0.0, "object_sample": "", "initial_position": [0, 0, 1]}
    return SimWorld(config=world_config({**base, **values}))


def _accel(w: SimWorld, thrusts: np.ndarray) -> np.ndarray:
    w.plant.reset(base_position=np.array([0.0, 0.0, 1.0]), thrusts=thrusts)
    return w.plant.acceleration()[0]


def _hover_vertical_thrust(w: SimWorld) -> float:
    """Sum of the vertical thrust components at which a uniform command hovers (a_z = 0)."""
    a1, a2 = _accel(w, np.full(8, 8.0))[2], _accel(w, np.full(8, 10.0))[2]
    t_hover = 8.0 + (0.0 - a1) * (10.0 - 8.0) / (a2 - a1)
    return 8 * t_hover * COS20


@pytest.mark.parametrize(("values", "mass"), [
    ({}, 6.8),
    ({"plant_mass_scale": 1.15}, 1.15 * 6.8),
    ({"plant_mass_scale": 0.9}, 0.9 * 6.8),
    ({"plant_extra_masses": [3, 0.2, 0.3]}, 7.1),
])
def test_hover_thrust_follows_the_plant_mass(values, mass):
    w = _still_world(**values)
    assert _hover_vertical_thrust(w) == pytest.approx(mass * G, rel=0.01)


def test_rotor_gains_scale_the_actual_thrust():
    gains = [1.1, 0.9, 1.05, 0.95, 1.0, 1.1, 0.9, 1.0]
    w, w0 = _still_world(plant_rotor_gains=gains), _still_world()
    T = np.full(8, 9.0)
    M = w0.plant.body().mass
    expect = (float(np.sum(gains)) * 9.0 * COS20 - M * G) / M
    assert _accel(w, T)[2] == pytest.approx(expect, rel=0.01)
    assert _accel(w0, T)[2] == pytest.approx((8 * 9.0 * COS20 - M * G) / M, rel=0.01)


def test_wind_force_accelerates_the_plant():
    w, w0 = _still_world(wind_force=[3.0, -1.0, 0.0]), _still_world()
    T = np.full(8, 9.0)
    M = w0.plant.body().mass
    da = _accel(w, T) - _accel(w0, T)
    assert np.allclose(da, np.array([3.0, -1.0, 0.0]) / M, atol=1e-3 / M)


def test_perturbed_world_is_deterministic_for_a_seed():
    values = {"plant_mass_scale": 1.15, "wind_force": [3.0, 0.0, 0.0],
              "wind_gust_amplitude": 1.0, "wind_gust_frequency": 1.0,
              "plant_rotor_gains": [1.1, 0.9] * 4, "mocap_dropout": 0.1, "seed": 5,
              "object_sample": ""}

    def run() -> list:
        w = SimWorld(config=world_config(values))
        w.apply_motor_commands(np.full(8, 0.6), 0.0)
        return [(s.t, s.position.tolist()) for s in w.take_mocap(0.5)]

    a, b = run(), run()
    assert a == b and len(a) > 30


def test_grasp_shortcut_switches_every_magnet_now():
    far = place_outline(np.array([[0, 0], [1, 0], [1, 1], [0, 1]]), np.array([5.0, 5.0]), 0.0)
    r = world_with_object(outline=far).grasp(True)
    assert not r.success and "8 gripper(s) not over the object" in r.message
    w = world_with_object()
    r = w.grasp(True)
    assert r.success and "by 8 gripper(s)" in r.message
    assert list(w.gripper_state(w.time)) == [2] * 8
    assert w.grasp(True).message == "already grasped"
    r = w.grasp(False)
    assert r.success and "on the ground" in r.message and not w.object.grasped
    assert list(w.gripper_state(w.time)) == [0] * 8
