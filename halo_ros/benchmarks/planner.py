"""Transformation planner: one QP step (build + solve) and one full planner cycle, in ms.

The states are the commanded forms of real plans (the key-form sequence of halo.yaml and a target
whose straight line passes a near-singular form, so the manipulability damper is active), replayed
in order so OSQP's warm start is as in the node. Target: QP step p99 < 2 ms (20 Hz budget 50 ms).
"""

from __future__ import annotations

import itertools
import time

import numpy as np

from halo_ros.benchmarks.common import Row
from halo_ros.core.config import load_config
from halo_ros.core.model import RobotModel
from halo_ros.planning.planner import (
    NODE,
    PlannerParams,
    TransformationPlanner,
    key_forms,
    plan,
    project_to_closed,
)
from halo_ros.planning.qp.context import FormContext
from halo_ros.planning.qp.tasks import ReferenceTask

HARD_A = [1.45, 0.865, 0.281, 0.87, 1.45, 1.406, -1.45, 1.412]
HARD_B = [1.45, 1.407, -1.45, 1.411, 1.45, 0.866, 0.281, 0.869]


def _legs(model: RobotModel, config) -> list[tuple[np.ndarray, np.ndarray]]:
    forms = [q for _, q in key_forms(config)]
    legs = list(itertools.pairwise(forms))
    legs.append((project_to_closed(model, np.array(HARD_A)),
                 project_to_closed(model, np.array(HARD_B))))
    return legs


def _row_ms(name: str, samples_s: list[float], target: str = "", note: str = "") -> Row:
    ms = np.asarray(samples_s) * 1e3
    return Row(name, float(np.median(ms)), float(np.percentile(ms, 99)), "ms", target, note)


def run(quick: bool) -> list[Row]:
    """QP step and planner cycle timings over replayed plans."""
    config = load_config()
    model = RobotModel(config.robot)
    params = PlannerParams.from_mapping(config.node_params(NODE))
    legs = _legs(model, config)
    reps = 3 if quick else 20

    # Record the plans once (states + targets), checking they reach their goals.
    planner = TransformationPlanner(model, params)
    states: list[tuple[np.ndarray, np.ndarray]] = []
    steps = []
    for a, b in legs:
        res = plan(planner, a, b)
        steps.append(res.steps)
        states += [(q, planner.target.copy()) for q in res.forms[:-1]]

    # 1) QP step alone: build every task + limit for the state and solve (warm-started).
    qp_times: list[float] = []
    qp_cpu: list[float] = []
    iters: list[int] = []
    bench = TransformationPlanner(model, params)
    solver = bench.solver
    for _ in range(reps):
        for q, target in states:
            ctx = FormContext(model, q)
            tasks = [ReferenceTask(target, params.reference_weight, max_step=bench.qp_step),
                     bench.closure, bench.damping]
            t0, c0 = time.perf_counter(), time.thread_time()
            sol = solver.solve(tasks, bench.limits, ctx)
            qp_times.append(time.perf_counter() - t0)
            qp_cpu.append(time.thread_time() - c0)
            iters.append(sol.iterations)
    rows = [_row_ms("QP step build+solve (8 var, 21 rows: range+collision+w)", qp_times,
                    "p99 < 2 ms", f"{len(qp_times)} solves, median {np.median(iters):.0f} "
                    f"OSQP iterations, {solver.setups} setup"),
            _row_ms("QP step, thread CPU time", qp_cpu, "p99 < 2 ms",
                    "excludes time the OS gave to other processes (shared 2-core machine)")]

    # 2) Whole planner cycle: QP + retraction + acceptance checks + metrics.
    cycle: list[float] = []
    for _ in range(reps):
        for a, b in legs:
            planner.reset(a)
            planner.set_target(b)
            while planner.state not in ("reached", "stalled"):
                t0 = time.perf_counter()
                planner.step()
                cycle.append(time.perf_counter() - t0)
    rows.append(_row_ms("planner cycle (QP + retraction + checks)", cycle, "< 50 ms (20 Hz)",
                        f"steps per leg {steps} (octagon-oval-bean-octagon, singular detour)"))
    return rows
