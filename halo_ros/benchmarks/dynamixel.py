"""Dynamixel bus: 8 servos, one GroupSyncWrite + one SYNC_READ a cycle, the real SDK on a pty.

The bus emulator runs as its own process (``python -m halo_ros.sim.dynamixel_bus``, 8 x
XM430-W350, Return Delay Time 0) and paces its replies to 1 Mbps wire time, so a cycle cannot
be shorter than the bytes on the wire: sync write 54 B + sync read 22 B + 8 status packets of
21 B = 244 B = 2.44 ms. This process runs :class:`~halo_ros.hardware.dynamixel.DynamixelBus`
with ``dynamixel_sdk``'s PortHandler on the pty, stepping back to back.

Rows: the cycle round trip (median, p99 ms), the feedback rate it sustains (every joint read
in the cycle; Hz over the run, and 1 / p99 cycle), and the CPU cost of one cycle of driver +
SDK on the in-process port (no wire, virtual time).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from halo_ros.benchmarks.common import Row, row_us, stop_process, time_calls
from halo_ros.hardware.dynamixel import DynamixelBus, DynamixelParams
from halo_ros.sim.dynamixel_bus import EmulatedBus, InProcessPort, wire_time

IDS = [1, 2, 3, 4, 5, 6, 7, 8]
WIRE_MS = 1000.0 * wire_time(54 + 22 + 8 * 21, 1_000_000)


def _start_emulator(link: Path) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-m", "halo_ros.sim.dynamixel_bus", "--pty", str(link),
         "--ids", ",".join(map(str, IDS)), "--return-delay", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline() if proc.stdout else ""
    if "dynamixel bus" not in line or not link.exists():
        proc.kill()
        raise RuntimeError(f"the bus emulator did not start: {line!r}")
    return proc


def _pty_rows(n: int) -> list[Row]:
    with tempfile.TemporaryDirectory() as tmp:
        link = Path(tmp) / "dxl"
        proc = _start_emulator(link)
        try:
            bus = DynamixelBus(DynamixelParams(port=str(link)))
            target = np.zeros(len(IDS))
            for _ in range(20):   # start-up and warm-up
                fb = bus.step(time.monotonic(), target, False)
            if fb.state != "running":
                raise RuntimeError(f"the bus did not start: {fb.reason}")
            cycles = np.empty(n)
            fresh = 0
            t_start = time.perf_counter()
            for i in range(n):
                t0 = time.perf_counter()
                fb = bus.step(time.monotonic(), target, True)
                cycles[i] = time.perf_counter() - t0
                fresh += int(fb.fresh.all())
            elapsed = time.perf_counter() - t_start
            load = os.getloadavg()[0]  # the 1-minute load average over the run's end
            bus.close()
        finally:
            stop_process(proc, 5.0)
    ms = cycles * 1e3
    c = fb.counters
    note = (f"{n} cycles, floor {WIRE_MS:.2f} ms wire time; missed {c.missed_replies}, "
            f"CRC {c.crc_errors}; load {load:.1f}")
    return [
        Row("dynamixel 8 servos sync write + sync read round trip (pty, 1 Mbps)",
            float(np.median(ms)), float(np.percentile(ms, 99)), "ms", "p99 ≤ 5 ms", note),
        Row("dynamixel feedback rate (all 8 joints fresh, back-to-back cycles)",
            fresh / elapsed, 1e3 / float(np.percentile(ms, 99)), "Hz", "≥ 100 Hz",
            f"median column: over the run; p99 column: 1 / p99 cycle; {os.cpu_count()} cores"),
    ]


def _cpu_row(n: int) -> Row:
    bus = EmulatedBus.of(IDS)
    port = InProcessPort(bus)
    d = DynamixelBus(DynamixelParams(), port)
    target = np.zeros(len(IDS))
    t = [0.0]

    def cycle() -> None:
        t[0] += 0.01
        port.set_time(t[0])
        d.step(t[0], target, True)

    return row_us("dynamixel cycle CPU: driver + SDK + emulator, in-process port",
                  time_calls(cycle, n), "", "8 servos; virtual time, no wire")


def run(quick: bool) -> list[Row]:
    n = 300 if quick else 3000
    return [*_pty_rows(n), _cpu_row(200 if quick else 2000)]
