"""Allocation per call (pseudo-inverse and bounded), one full controller cycle, and the first
saturated ``FlightCore.step`` of a fresh process (what a lazy import or a cold solver would cost
the flight loop)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time

import numpy as np

from halo_ros.benchmarks.common import Row, row_us, time_calls
from halo_ros.core.allocation import BoundedAllocator, allocate_pseudo_inverse
from halo_ros.core.config import load_config
from halo_ros.core.flight import FlightController, Measurement
from halo_ros.core.model import RobotModel


def _closed_forms(model: RobotModel, rng: np.random.Generator, k: int) -> list[np.ndarray]:
    forms = []
    while len(forms) < k:
        q = model.regular_polygon() + rng.uniform(-0.4, 0.4, model.n)
        for _ in range(20):  # Gauss-Newton onto ring closure
            q = q - np.linalg.lstsq(model.closure_jacobian(q), model.closure_residual(q),
                                    rcond=None)[0]
        if np.linalg.norm(model.closure_residual(q)) < 1e-10 and np.all(np.abs(q) < np.pi / 2):
            forms.append(q)
    return forms


def _cases(model: RobotModel, rng: np.random.Generator, kind: str, k: int = 64) -> list[tuple]:
    """(Q, Q#, wrench) triples: 'interior' (Q# w in range), 'saturated' (feasible, some rotors
    at a bound), 'infeasible' (yaw beyond reach)."""
    out = []
    for q in _closed_forms(model, rng, k):
        ms = model.update(q)
        u = rng.uniform(2.0, 14.0, model.n)
        if kind != "interior":
            idx = rng.choice(model.n, 2, replace=False)
            u[idx] = rng.choice([0.0, 16.5], 2)
        w = ms.Q @ u
        if kind == "interior":
            w = ms.Q @ (ms.Q_pinv @ w)
            if np.any(ms.Q_pinv @ w < 0) or np.any(ms.Q_pinv @ w > 16.5):
                continue
        if kind == "infeasible":
            w[5] += 30.0
        elif kind == "saturated" and np.all((ms.Q_pinv @ w >= 0) & (ms.Q_pinv @ w <= 16.5)):
            continue  # the pseudo-inverse is in range: not a saturated case
        out.append((ms.Q, ms.Q_pinv, w))
    return out


def run(quick: bool) -> list[Row]:
    """Time the allocation methods on random closed forms and the controller cycle."""
    robot = load_config().robot
    model = RobotModel(robot)
    rng = np.random.default_rng(0)
    n = 500 if quick else 5000
    rows = []
    cases = {kind: _cases(model, rng, kind) for kind in ("interior", "saturated", "infeasible")}
    i = [0]

    def pinv_call() -> None:
        Q, P, w = cases["saturated"][i[0] % len(cases["saturated"])]
        allocate_pseudo_inverse(Q, P, w, 0.0, 16.5)
        i[0] += 1

    rows.append(row_us("allocation pseudo_inverse (Eq. 9, clipped)", time_calls(pinv_call, n)))
    notes = {"interior": "Q# w inside 0..16.5: fast path",
             "saturated": "feasible, rotors at bounds: level 0 (one DAQP QP)",
             "infeasible": "yaw given up: levels 1-4 (DAQP)"}
    targets = {"saturated": "<= 100 µs median", "infeasible": "<= 200 µs median"}
    for kind in ("interior", "saturated", "infeasible"):
        cs = cases[kind]
        m = n if kind == "interior" else max(n // 5, 100)
        for sequence in (("random", "sustained") if kind != "interior" else ("random",)):
            alloc = BoundedAllocator(0.0, 16.5)

            def bounded_call(cs: list = cs, alloc: BoundedAllocator = alloc,
                             same: bool = sequence == "sustained") -> None:
                Q, P, w = cs[0 if same else i[0] % len(cs)]
                if same:  # a control loop in sustained saturation: the wrench drifts slowly
                    w = w * (1.0 + 1e-3 * np.sin(0.05 * i[0]))
                alloc.solve(Q, w, P)
                i[0] += 1

            label = f"allocation bounded, {kind}" + ("" if kind == "interior" else
                                                     f", {sequence}")
            note = notes[kind] + (", one wrench drifting slowly"
                                  if sequence == "sustained" else "")
            rows.append(row_us(label, time_calls(bounded_call, m), targets.get(kind, ""), note))
    q0 = model.regular_polygon()
    meas = Measurement(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(3),
                       np.zeros(3), q0)
    hover = FlightController(robot)
    hover.hold_here(meas)
    th = [0.0]

    def hover_cycle() -> None:
        th[0] += 0.005
        hover.compute(th[0], meas)

    rows.append(row_us("controller cycle, hover (allocation interior)", time_calls(hover_cycle, n),
                       "<= 120 µs median", "FlightController.compute holding its target: the "
                       "allocation's fast path, as in most cycles of a flight"))
    fc = FlightController(robot)
    fc.hold_here(meas)
    fc.set_target(fc.target_position + 0.05, fc.target_quat)
    t = [0.0]

    def cycle() -> None:
        t[0] += 0.005
        fc.compute(t[0], meas)

    wall = time_calls(cycle, n)
    load = os.getloadavg()[0]
    rows.append(row_us("controller cycle (model update + PID + bounded allocation)", wall,
                       "p99 <= 1000 µs",
                       f"FlightController.compute, wall clock; load average {load:.1f} on "
                       f"{os.cpu_count()} cores (a p99 of ms is preemption by that load: the "
                       f"CPU-time row has none)"))
    rows.append(row_us("controller cycle, CPU time", _cpu_times(cycle, n), "p99 <= 1000 µs",
                       "the next cycles of the same run (saturated by then: the allocation "
                       "gives up yaw, 4 DAQP levels) on this thread's CPU clock: preemption by "
                       "other load left out"))
    sat = [_first_saturated_cycle() for _ in range(3 if quick else 7)]
    ms = np.array([r["ms"] for r in sat])
    new = max(r["new_modules"] for r in sat)
    rows.append(Row("first saturated FlightCore.step, fresh process", float(np.median(ms)),
                    float(ms.max()), "ms", "<= 2 ms",
                    f"{len(sat)} processes (p99 column: max); 3 m/s sideways gust after 20 "
                    f"hover cycles; {new} modules imported by it"))
    return rows


def _cpu_times(fn: object, n: int, warmup: int = 20) -> np.ndarray:
    """CPU time (µs) of this thread over each of ``n`` calls of ``fn``."""
    for _ in range(warmup):
        fn()  # type: ignore[operator]
    out = np.empty(n)
    for i in range(n):
        t0 = time.thread_time()
        fn()  # type: ignore[operator]
        out[i] = time.thread_time() - t0
    return out * 1e6


FIRST_SATURATED = textwrap.dedent("""
    import json, sys, time
    from halo_ros.core.config import load_config
    from halo_ros.core.flight_core import FlightCore
    from halo_ros.core.model import RobotModel

    robot = load_config().robot
    q0 = RobotModel(robot).regular_polygon()
    core = FlightCore(robot)
    t = 0.0

    def feed(v):
        core.odom(t, [0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0], v, [0.0, 0.0, 0.0])
        core.joints(t, q0)

    feed([0.0, 0.0, 0.0])
    core.arm(t, True)
    for _ in range(20):
        t += 0.005
        feed([0.0, 0.0, 0.0])
        core.step(t)
    t += 0.005
    feed([3.0, 0.0, 0.0])
    before = len(sys.modules)
    t0 = time.perf_counter()
    s = core.step(t)
    dt = time.perf_counter() - t0
    assert not s.output.allocation.feasible
    print(json.dumps({"ms": dt * 1e3, "new_modules": len(sys.modules) - before}))
""")


def _first_saturated_cycle() -> dict[str, float]:
    """Compute time (ms) of the first saturated step in a fresh interpreter."""
    out = subprocess.run([sys.executable, "-c", FIRST_SATURATED], capture_output=True,
                         text=True, timeout=120, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])
