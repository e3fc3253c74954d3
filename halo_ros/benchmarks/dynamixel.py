"""Dynamixel bus: 8 servos, one GroupSyncWrite + one SYNC_READ a cycle, the real SDK on a pty.

The bus emulator runs as its own process (``python -m halo_ros.sim.dynamixel_bus``, 8 x
XM430-W350, Return Delay Time 0) and paces its replies to 1 Mbps wire time, so a cycle cannot
be shorter than the bytes on the wire: sync write 54 B + sync read 22 B + 8 status packets of
21 B = 244 B = 2.44 ms. This process runs :class:`~halo_ros.hardware.dynamixel.DynamixelBus`
with ``dynamixel_sdk``'s PortHandler on the pty, stepping back to back.

Rows: the cycle round trip (median, p99 ms), the feedback rate it sustains (every joint read
in the cycle; Hz over the run, and 1 / p99 cycle), the driver thread's CPU per cycle on the pty
(system calls included: each costs microseconds on a virtual machine), and the CPU cost of
one cycle of driver + SDK on the in-process port (no wire, virtual time). The pty rows twice:
both processes on the default scheduler, then both under SCHED_FIFO (``realtime_priority``
:data:`REALTIME` of the driver, ``--realtime-priority`` of the emulator), as a robot computer
runs its servo loop; needs root or CAP_SYS_NICE, else those rows say it was refused.

What the tail is made of on a loaded machine: each cycle is a handful of wake-ups (the
emulator on the instruction and for each paced status, the driver on the statuses), each one
waiting for a core when other processes hold both; SCHED_FIFO removes that wait for the two
processes. What stays is the pty itself: the kernel hands the bytes written to a pty to the
other end from a kernel worker thread on the default scheduler, once per write.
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
from halo_ros.hardware.dynamixel import DynamixelBus, DynamixelParams, set_thread_realtime
from halo_ros.sim.dynamixel_bus import EmulatedBus, InProcessPort, wire_time

IDS = [1, 2, 3, 4, 5, 6, 7, 8]
WIRE_MS = 1000.0 * wire_time(54 + 22 + 8 * 21, 1_000_000)
#: SCHED_FIFO priority of the driver and the emulator in the real-time rows.
REALTIME = 50


def _start_emulator(link: Path, realtime: int) -> tuple[subprocess.Popen, str]:
    """The emulator process and '' or why its SCHED_FIFO was refused."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "halo_ros.sim.dynamixel_bus", "--pty", str(link),
         "--ids", ",".join(map(str, IDS)), "--return-delay", "0",
         "--realtime-priority", str(realtime)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline() if proc.stdout else ""
    if "dynamixel bus" not in line or not link.exists():
        proc.kill()
        raise RuntimeError(f"the bus emulator did not start: {line!r}")
    return proc, line.split("; ", 1)[1].strip() if "; " in line else ""


def _pty_rows(n: int, realtime: int = 0) -> list[Row]:
    with tempfile.TemporaryDirectory() as tmp:
        link = Path(tmp) / "dxl"
        proc, refused = _start_emulator(link, realtime)
        refused = "; ".join(r for r in (refused, set_thread_realtime(realtime)) if r)
        try:
            bus = DynamixelBus(DynamixelParams(port=str(link)))
            target = np.zeros(len(IDS))
            start = time.monotonic()   # start-up (retried after a refusal) and warm-up
            warm = 0
            while warm < 20 and time.monotonic() - start < 10.0:
                fb = bus.step(time.monotonic(), target, False)
                warm = warm + 1 if fb.state == "running" else 0
            if fb.state != "running":
                raise RuntimeError(f"the bus did not start: {fb.reason}")
            cycles, cpu = np.empty(n), np.empty(n)
            fresh = 0
            t_start = time.perf_counter()
            for i in range(n):
                t0, c0 = time.perf_counter(), time.thread_time()
                fb = bus.step(time.monotonic(), target, True)
                cycles[i], cpu[i] = time.perf_counter() - t0, time.thread_time() - c0
                fresh += int(fb.fresh.all())
            elapsed = time.perf_counter() - t_start
            load = os.getloadavg()[0]  # the 1-minute load average over the run's end
            bus.close()
        finally:
            if realtime:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            stop_process(proc, 5.0)
    ms = cycles * 1e3
    c = fb.counters
    sched = (f", SCHED_FIFO {realtime}" if not refused else f", {refused}") if realtime else ""
    note = (f"{n} cycles, floor {WIRE_MS:.2f} ms wire time; missed {c.missed_replies}, "
            f"CRC {c.crc_errors}; load {load:.1f}")
    return [
        Row(f"dynamixel 8 servos sync write + sync read round trip (pty, 1 Mbps{sched})",
            float(np.median(ms)), float(np.percentile(ms, 99)), "ms", "p99 ≤ 5 ms", note),
        Row(f"dynamixel feedback rate (all 8 joints fresh, back-to-back cycles{sched})",
            fresh / elapsed, 1e3 / float(np.percentile(ms, 99)), "Hz", "≥ 100 Hz",
            f"median column: over the run; p99 column: 1 / p99 cycle; {os.cpu_count()} cores"),
        row_us(f"dynamixel driver CPU per cycle (pty, 1 Mbps{sched})", cpu * 1e6, "",
               "the driver's thread: SDK and system calls included, the emulator not"),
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
    return [*_pty_rows(n), *_pty_rows(n, REALTIME), _cpu_row(200 if quick else 2000)]
