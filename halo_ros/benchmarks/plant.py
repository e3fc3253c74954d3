"""Plant model speed: one RK4 step, real-time factor in hover and while transforming; on this
thread's CPU clock (preemption by other load left out)."""

from __future__ import annotations

import time

import numpy as np

from halo_ros.benchmarks.common import Row, cpu_calls, row_us
from halo_ros.core.config import load_config
from halo_ros.sim.plant import Plant, PlantConfig


def _hover(plant: Plant) -> np.ndarray:
    ms = plant.model.update(plant.joint_angles())
    return ms.Q_pinv @ np.array([0.0, 0.0, plant.model.mass * plant.params.gravity, 0, 0, 0])


def run(quick: bool) -> list[Row]:
    """Step cost and simulated seconds per CPU second."""
    robot = load_config().robot
    rows = []
    cfg = PlantConfig(thrust_noise_rel=0.02, thrust_noise_abs=0.05)
    p = Plant(robot, cfg, base_position=[0.0, 0.0, 1.0])
    p.reset(base_position=[0.0, 0.0, 1.0], thrusts=_hover(p))
    n = 1000 if quick else 10000
    rows.append(row_us("plant step (RK4, 500 Hz, airborne)", cpu_calls(p.step, n), "",
                       "thread CPU time"))
    p = Plant(robot, cfg)
    rows.append(row_us("plant step (resting on the ground)", cpu_calls(p.step, n), "",
                       "thread CPU time"))
    for label, transform in (("hover", False), ("transforming", True)):
        p = Plant(robot, cfg, base_position=[0.0, 0.0, 1.0])
        p.reset(base_position=[0.0, 0.0, 1.0], thrusts=_hover(p))
        if transform:
            p.set_joint_targets(p.joint_angles() + np.array([0.5, -0.5] * 4))
        sim = 2.0 if quick else 10.0
        t0 = time.thread_time()
        p.advance(sim)
        factor = sim / (time.thread_time() - t0)
        rows.append(Row(f"plant real-time factor ({label})", factor, factor, "x real time",
                        "> 1", "simulated s per CPU s, 500 Hz"))
    return rows
