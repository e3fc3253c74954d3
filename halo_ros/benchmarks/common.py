"""Timing helpers and the result row type shared by the benchmark modules."""

from __future__ import annotations

import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass
class Row:
    """One benchmark result row (a line of the benchmark table)."""

    name: str
    median: float
    p99: float
    unit: str
    target: str = ""
    note: str = ""


def time_calls(fn: Callable[[], object], n: int, warmup: int = 20) -> np.ndarray:
    """Wall time of ``n`` calls of ``fn`` in microseconds (after ``warmup`` calls)."""
    for _ in range(warmup):
        fn()
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t0
    return out * 1e6


def cpu_calls(fn: Callable[[], object], n: int, warmup: int = 20) -> np.ndarray:
    """CPU time of this thread over each of ``n`` calls of ``fn`` in microseconds (after
    ``warmup`` calls): preemption by other load left out (the clock read adds about 1 µs)."""
    for _ in range(warmup):
        fn()
    out = np.empty(n)
    for i in range(n):
        t0 = time.thread_time()
        fn()
        out[i] = time.thread_time() - t0
    return out * 1e6


def row_us(name: str, samples_us: np.ndarray, target: str = "", note: str = "") -> Row:
    """Row of median / p99 in µs."""
    return Row(name, float(np.median(samples_us)), float(np.percentile(samples_us, 99)), "µs",
               target, note)


def stop_process(proc: subprocess.Popen, timeout: float, sig: int = signal.SIGTERM) -> None:
    """Stop a child process: send ``sig``, wait up to ``timeout`` s, then kill it and reap it."""
    proc.send_signal(sig)
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
