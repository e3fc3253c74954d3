"""The flight core's fault bookkeeping per 200 Hz control cycle, in the lock-step demo.

The short mission flown in lock-step (take-off, hover, the transformations) with the calls of
the fault rules timed on their instances: the rotor-loss residual
(:meth:`~halo_ros.core.faults.RotorFaultDetector.update`, once per cycle), the IMU's attitude
(:class:`~halo_ros.core.faults.InertialEstimator`: each IMU sample at 400 Hz, their
integration when the attitude is read, each odom at 100 Hz, the dead reckoning once odom is
stale) and :meth:`~halo_ros.core.flight_core.FlightCore.imu` (input checks + the estimator).
Per armed cycle: each call's median (p99 column: its p99) times its calls per cycle (the
detector: one), summed; wall time of each call without the timed calls it makes
(``perf_counter_ns``, the timer's own ~0.1 µs included).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from halo_ros.benchmarks.common import Row, row_us

#: The timed calls: (label, class path, method, note).
CALLS = (
    ("RotorFaultDetector.update (rotor-loss residual)", "RotorFaultDetector", "update",
     "once per cycle"),
    ("InertialEstimator.imu (takes an IMU sample)", "InertialEstimator", "imu",
     "per IMU sample"),
    ("InertialEstimator._integrate (the samples into the attitude)", "InertialEstimator",
     "_integrate", "when the attitude is read: once per cycle"),
    ("InertialEstimator.odom_point (odom into the attitude)", "InertialEstimator",
     "odom_point", "per odom sample"),
    ("InertialEstimator._propagate (dead reckoning)", "InertialEstimator", "_propagate",
     "only once odom is stale: none here"),
)


#: Flights measured; the rows are the least disturbed one's.
REPEATS = 3


def _timed(fn: Callable[..., Any], into: list[int], stack: list[int]) -> Callable[..., Any]:
    """``fn`` timed into ``into`` (ns), exclusive of the timed calls it makes (``stack``: the
    time those took, per open call)."""
    clock = time.perf_counter_ns

    def call(*args: Any, **kwargs: Any) -> Any:
        stack.append(0)
        t0 = clock()
        out = fn(*args, **kwargs)
        elapsed = clock() - t0
        into.append(elapsed - stack.pop())
        stack[-1] += elapsed
        return out

    return call


def measure(seconds: float) -> tuple[dict[str, np.ndarray], int]:
    """Per-call times (µs) of :data:`CALLS` (by method) and of ``FlightCore.imu`` over
    ``seconds`` of the short mission, and the control cycles flown."""
    from halo_ros.core import faults
    from halo_ros.core.config import load_config
    from halo_ros.tools.demo_checks import settings
    from halo_ros.tools.lockstep import Lockstep

    config = load_config()
    loop = Lockstep(config, settings(config, short=True).mission, bag=None)
    fc = loop.flight
    t: dict[str, list[int]] = {m: [] for _, _, m, _ in CALLS}
    t["core_imu"], t["step"] = [], []
    saved = [(getattr(faults, c), m, getattr(getattr(faults, c), m)) for _, c, m, _ in CALLS]
    stack = [0]
    try:
        for cls, m, fn in saved:  # (the classes have __slots__: wrapped on the class)
            setattr(cls, m, _timed(fn, t[m], stack))
        fc.imu = _timed(fc.imu, t["core_imu"], [0])  # type: ignore[method-assign]
        fc.step = _timed(fc.step, t["step"], [0])  # type: ignore[method-assign]
        loop.run(limit=seconds)
    finally:
        for cls, m, fn in saved:
            setattr(cls, m, fn)
    return {k: np.array(v, dtype=float) / 1e3 for k, v in t.items()}, len(t["step"])


def _stat(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else 0.0


def _per_cycle(m: dict[str, np.ndarray], cycles: int, q: float) -> tuple[float, dict]:
    per = {k: m[k].size / cycles for _, _, k, _ in CALLS}
    per["update"] = 1.0  # every armed cycle (the steps before arming run none)
    return sum(per[k] * _stat(m[k], q) for k in per), per


def run(quick: bool) -> list[Row]:
    """Rows: per cycle, then each call; of the least disturbed of ``REPEATS`` flights (the
    lowest per-cycle median: other load on the machine only adds)."""
    runs = [measure(14.0 if quick else 20.0) for _ in range(REPEATS)]
    m, cycles = min(runs, key=lambda r: _per_cycle(r[0], r[1], 50)[0])
    med, per = _per_cycle(m, cycles, 50)
    p99, _ = _per_cycle(m, cycles, 99)
    note = (f"lock-step short mission, best of {REPEATS}, {cycles} cycles: calls per cycle "
            + ", ".join(f"{k} {per[k]:.2f}" for k in per))
    rows = [Row("fault bookkeeping per control cycle", med, p99, "µs", "<= 40 µs median", note)]
    rows += [row_us(label, m[k], note=n) for label, _, k, n in CALLS if m[k].size]
    rows.append(row_us("FlightCore.imu (input checks + estimator)", m["core_imu"],
                       note="per IMU sample"))
    return rows
