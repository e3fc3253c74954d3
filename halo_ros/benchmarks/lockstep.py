"""``demo --lockstep`` end to end: process start to the printed summary, plots and bag included.

The command runs as a child process (``python -m halo_ros.nodes.demo --lockstep --out TMP``,
seed 0, the full 78.4 s mission), :data:`REPEATS` times back to back (one with ``--quick``): its
wall time (``perf_counter`` around the child), its CPU time (the child's user + system time,
``os.wait4``) and the lock-step run's own CPU time (the line the demo prints). Median = the
fastest run, p99 = the slowest; the machine's load average is in the note (the machine is
shared: CPU time grows with the load, as cache and cores are shared).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from halo_ros.benchmarks.common import Row

#: Runs of the command (``--quick``: one).
REPEATS = 2
#: The published target: a tenth of the simulated time, s (78.4 s mission).
TARGET = "<= 7.8 s (1/10 of the 78.4 s simulated)"
_RUN = re.compile(r"lock-step: ([0-9.]+) s simulated in ([0-9.]+) s .*cpu ([0-9.]+) s\)")


def measure(out: Path) -> tuple[float, float, float, float, bool]:
    """One ``demo --lockstep`` into ``out``: (wall s, child CPU s, run CPU s, simulated s,
    7/7 PASS)."""
    cmd = [sys.executable, "-m", "halo_ros.nodes.demo", "--lockstep", "--out", str(out)]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    text = proc.stdout.read() if proc.stdout is not None else ""
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    m = _RUN.search(text)
    if m is None:
        raise RuntimeError(f"demo --lockstep printed no lock-step line (exit "
                           f"{proc.returncode}):\n{text[-2000:]}")
    passed = proc.returncode == 0 and "RESULT: PASS (7/7 figures)" in text
    return wall, usage.ru_utime + usage.ru_stime, float(m.group(3)), float(m.group(1)), passed


def run(quick: bool) -> list[Row]:
    """Wall and CPU time of the whole command, and the run's CPU time."""
    walls, cpus, runs = [], [], []
    sim, passed = 0.0, True
    loads = []
    with tempfile.TemporaryDirectory(prefix="halo-bench-lockstep-") as tmp:
        for k in range(1 if quick else REPEATS):
            loads.append(os.getloadavg()[0])
            wall, cpu, run_cpu, sim, ok = measure(Path(tmp) / f"run{k}")
            walls.append(wall)
            cpus.append(cpu)
            runs.append(run_cpu)
            passed = passed and ok
    load = f"load {min(loads):.1f}-{max(loads):.1f}"
    verdict = "7/7 PASS" if passed else "NOT 7/7 PASS"
    return [
        Row("demo --lockstep end to end, wall", min(walls), max(walls), "s", TARGET,
            f"process start to summary, 7 plots + bag; {len(walls)} runs, {load}; {verdict}"),
        Row("demo --lockstep end to end, CPU", min(cpus), max(cpus), "s", "",
            "the process's user + system time (imports, run, analysis, plots, bag)"),
        Row("demo --lockstep run, CPU", min(runs), max(runs), "s", "",
            f"the closed loop only (printed by the demo), {sim:.1f} s simulated"),
    ]
