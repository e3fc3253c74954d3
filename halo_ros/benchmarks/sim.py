"""Simulator glue: world step (plant + mocap + IMU + object), board emulator round trip, real-time
factor; on this thread's CPU clock (preemption by other load left out)."""

from __future__ import annotations

import time

import numpy as np

from halo_ros.benchmarks.common import Row, cpu_calls, row_us
from halo_ros.core.config import load_config
from halo_ros.hardware.bridge import ThrustCurve
from halo_ros.hardware.protocols.messages import ROLE_BRIDGE, MotorCommand
from halo_ros.hardware.transport import MemoryLink, TransportSettings, open_transport
from halo_ros.sim.emulator import BoardEmulator, EmulatorParams, board_settings
from halo_ros.sim.world import GraspObjectConfig, SimWorld, WorldConfig, world_config


def _world(carry: bool = False, transform: bool = False, downwash: float = 0.0) -> SimWorld:
    """A hovering world at 1 m (pseudo-inverse hover thrusts, the rotors already at them),
    optionally carrying an object (magnets on; with a downwash fraction) or with the servos
    moving."""
    cfg = load_config()
    base = world_config(cfg.node_params("simulator"), cfg)
    probe = SimWorld(cfg.robot, WorldConfig(plant=base.plant, mocap=base.mocap))
    g = probe.gripper_points_world()[:, :2]
    lo, hi = g.min(axis=0) - 0.1, g.max(axis=0) + 0.1
    obj = GraspObjectConfig(outline=np.array([lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]]),
                            height=0.0, grasp_height=1.0, height_tolerance=0.1)
    w = SimWorld(cfg.robot, WorldConfig(plant=base.plant, mocap=base.mocap, obj=obj,
                                        initial_position=np.array([0.0, 0.0, 1.0]),
                                        object_downwash=downwash))
    p = w.plant
    mass = p.model.mass + (obj.mass if carry else 0.0)
    ms = p.model.update(p.joint_angles())
    u = ms.Q_pinv @ np.array([0.0, 0.0, mass * p.params.gravity, 0, 0, 0])
    p.reset(q=p.joint_angles(), base_position=np.array([0.0, 0.0, 1.0]), thrusts=u)
    p.set_thrust_commands(u)
    if carry:
        w.apply_gripper_command(np.ones(w.n_grippers, dtype=bool), w.time)
        assert w.object is not None and w.object.grasped
        p.set_thrust_commands(u * 1.05)  # rise a little: the object hangs free
        w.advance_to(0.3)
        p.set_thrust_commands(u)
    if transform:
        p.set_joint_targets(p.joint_angles() + np.array([0.5, -0.5] * 4))
    return w


def _step_cost(w: SimWorld, n: int, transform: bool = False) -> np.ndarray:
    dt = w.plant.dt
    p = w.plant
    forms = (p.joint_angles() + np.array([0.5, -0.5] * 4), p.joint_angles())

    def step() -> None:
        if transform and np.allclose(p.joint_angles(), p.joint_targets()):
            k = int(np.allclose(p.joint_targets(), forms[0]))
            p.set_joint_targets(forms[k])  # keep the servos moving
        w.take_mocap(w.time + dt)

    return cpu_calls(step, n)


def _emulator_round_trip(n: int) -> np.ndarray:
    """One motor command encoded by the bridge side, decoded and applied by the emulated board
    on the world (MAVLink 2 over a memory link), plus the board's tick."""
    cfg = load_config()
    w = SimWorld(cfg.robot, world_config(cfg.node_params("simulator"), cfg))
    a, b = MemoryLink.pair()
    board = open_transport(board_settings("mavlink", "memory"), link=a)
    bridge = open_transport(TransportSettings(role=ROLE_BRIDGE), link=b)
    emu = BoardEmulator(board, EmulatorParams(), model=w, clock=w.clock)
    cmd = MotorCommand(tuple(float(c) for c in ThrustCurve().command(np.full(8, 8.0))))
    t = [0.0]

    def one() -> None:
        t[0] += 0.005
        bridge.send(cmd)
        emu.step(now=t[0])
        bridge.receive(0.0)

    out = cpu_calls(one, n)
    emu.stop()
    bridge.close()
    return out


def run(quick: bool) -> list[Row]:
    """Per-step cost of the world, the board round trip, and simulated s per CPU s."""
    n = 1000 if quick else 10000
    cpu = "thread CPU time"
    rows = [
        row_us("world step (plant 500 Hz + mocap 100 Hz + IMU 400 Hz), hover",
               _step_cost(_world(), n), "< 2000 (500 Hz)", cpu),
        row_us("world step, transforming", _step_cost(_world(transform=True), n, True),
               "< 2000 (500 Hz)", cpu),
        row_us("world step, carrying the object", _step_cost(_world(carry=True), n),
               "< 2000 (500 Hz)", cpu),
        row_us("world step, carrying, downwash 5 %",
               _step_cost(_world(carry=True, downwash=0.05), n), "< 2000 (500 Hz)", cpu),
        row_us("board emulator: motor command in + tick (MAVLink, memory link)",
               _emulator_round_trip(n // 2), "", "decode, queue to the plant, feedback; " + cpu),
    ]
    for label, kw in (("hover", {}), ("transforming", {"transform": True}),
                      ("carrying", {"carry": True})):
        w = _world(**kw)
        sim = 2.0 if quick else 10.0
        t0 = time.thread_time()
        w.take_mocap(w.time + sim)
        factor = sim / (time.thread_time() - t0)
        rows.append(Row(f"world real-time factor ({label})", factor, factor, "x real time",
                        "> 1", "simulated s per CPU s, without ROS"))
    return rows
