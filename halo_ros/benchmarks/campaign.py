"""Lock-step campaign runs: CPU per run and the throughput of one and of two workers.

The first :data:`RUNS` runs (``--quick``: :data:`QUICK_RUNS`) of the shipped spec
``config/campaigns/robustness.yaml`` (every plant, disturbance and sensor difference of
docs/robustness.md drawn at once, the full mission) flown by ``halo_campaign --runs N
--no-report`` as a child process, once with ``--workers 1`` and once with ``--workers 2``
(fresh output folders): runs per hour of each (the child's wall time, process start to the
last record), their ratio, each run's CPU time (the records' ``cpu_time``), and the 200-run
campaign's wall time on 2 workers projected from the measured 2-worker throughput. The
machine's load average is in the notes (the machine is shared: a loaded machine gives the
workers less than a core each).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from halo_ros.benchmarks.common import Row

RUNS = 8
QUICK_RUNS = 4
#: The spec, relative to the checkout (the installed package's config folder).
SPEC = Path(__file__).resolve().parents[2] / "config" / "campaigns" / "robustness.yaml"
#: The shipped campaign's size (the projection's).
CAMPAIGN_RUNS = 200


def fly(out: Path, runs: int, workers: int) -> tuple[float, list[float], float]:
    """``halo_campaign SPEC --runs runs --workers workers`` into ``out``: (wall s, CPU s of
    each run, load average at the start)."""
    load = os.getloadavg()[0]
    cmd = [sys.executable, "-m", "halo_ros.tools.campaign", str(SPEC), "--out", str(out),
           "--runs", str(runs), "--workers", str(workers), "--no-report"]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    cpus = [json.loads(p.read_text())["cpu_time"] for p in sorted((out / "runs").glob("*.json"))]
    if len(cpus) != runs:
        raise RuntimeError(f"{out}: {len(cpus)} records of {runs} runs")
    return wall, cpus, load


def run(quick: bool) -> list[Row]:
    """Runs per hour with 1 and 2 workers, their ratio, CPU per run, the 200-run projection."""
    n = QUICK_RUNS if quick else RUNS
    with tempfile.TemporaryDirectory(prefix="halo-bench-campaign-") as tmp:
        w1, cpu1, load1 = fly(Path(tmp) / "w1", n, 1)
        w2, cpu2, load2 = fly(Path(tmp) / "w2", n, 2)
    rate1, rate2 = n / w1 * 3600.0, n / w2 * 3600.0
    cpu = np.array(cpu1 + cpu2)
    projected = CAMPAIGN_RUNS / rate2 * 60.0
    note = f"{n} runs of robustness.yaml"
    return [
        Row("campaign throughput, 1 worker", rate1, rate1, "runs/h", "",
            f"{note}, {w1:.0f} s wall, load {load1:.1f} at start"),
        Row("campaign throughput, 2 workers", rate2, rate2, "runs/h", "",
            f"{note}, {w2:.0f} s wall, load {load2:.1f} at start"),
        Row("campaign speed-up, 2 workers / 1", rate2 / rate1, rate2 / rate1, "x", ">= 1.8",
            "the two throughputs above"),
        Row("campaign run, CPU", float(np.median(cpu)), float(np.percentile(cpu, 99)), "s", "",
            f"per run (the records' cpu_time), {len(cpu)} runs of both pools"),
        Row(f"campaign of {CAMPAIGN_RUNS} runs on 2 workers, projected", projected, projected,
            "min", "<= 30 min", "from the 2-worker throughput above"),
    ]
