"""Form optimizer: wall time to converge per sample outline (median over runs) and iterations."""

from __future__ import annotations

import time

import numpy as np

from halo_ros.benchmarks.common import Row
from halo_ros.core.config import load_config
from halo_ros.core.geometry import Polygon
from halo_ros.core.model import RobotModel, rot2
from halo_ros.planning.form_opt import FormOptimizer, FormParams
from halo_ros.planning.form_service import object_samples

SHAPES = ("rectangle", "square", "triangle", "l_shape", "c_shape", "irregular", "demo")


def run(quick: bool) -> list[Row]:
    """Optimise every sample outline from the regular octagon, ``runs`` times each."""
    cfg = load_config()
    node = cfg.node_params("form_optimizer")
    opt = FormOptimizer(RobotModel(cfg.robot), FormParams.from_dict(node))
    samples = object_samples(cfg)
    runs = 3 if quick else 15
    rows = []
    for name in SHAPES:
        poly = samples[name]
        opt.optimize(poly)  # warm-up (imports, OSQP set-up code paths)
        times, res = [], None
        for _ in range(runs):
            t0 = time.perf_counter()
            res = opt.optimize(poly)
            times.append(time.perf_counter() - t0)
        ms = np.array(times) * 1e3
        note = (f"{'converged' if res.success else 'FAILED'}, {res.iterations} iterations, "
                f"{res.starts} start(s), CoG {res.cog_distance * 1e3:.2f} mm, "
                f"{ms.mean() / max(res.iterations, 1):.2f} ms/iteration")
        rows.append(Row(f"form {name} (converge)", float(np.median(ms)),
                        float(np.percentile(ms, 99)), "ms", "< 500 ms", note))
    rows.append(_moved(opt, samples["c_shape"], 4 if quick else 12))
    return rows


def _moved(opt: FormOptimizer, poly: Polygon, placements: int) -> Row:
    """The hardest sample, rigidly moved (random rotation + translation): time per placement."""
    rng = np.random.default_rng(1)
    times, ok, iters = [], 0, []
    for _ in range(placements):
        a = rng.uniform(-np.pi, np.pi)
        moved = Polygon.from_points(poly.vertices @ rot2(a).T + rng.uniform(-5, 5, 2))
        res = opt.optimize(moved)
        times.append(res.elapsed * 1e3)
        ok += res.success
        iters.append(res.iterations)
    ms = np.array(times)
    return Row(f"form c_shape, {placements} random placements", float(np.median(ms)),
               float(np.percentile(ms, 99)), "ms", "< 500 ms",
               f"{ok}/{placements} converged, median {int(np.median(iters))} iterations, "
               f"max {ms.max():.0f} ms (retries from other headings)")
