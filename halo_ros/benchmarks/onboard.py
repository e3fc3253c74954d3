"""The robot computer's budget: CPU of the onboard processes over DDS, beside the rclpy floor.

The onboard set (``flight_controller`` at 200 Hz, ``hardware_bridge`` with the Dynamixel servo
backend and the link board for the ESCs and magnets, ``mission``, ``bag_recorder`` with its
default topics, ``transformation_planner``) runs as processes over DDS exactly as the demo
starts them (:mod:`halo_ros.tools.process_graph`, servos ``dynamixel``, the board link
:data:`LINK`: the serial protocol on a pty, as the reference firmware speaks it), with the simulator
as the world around them (its own process, not counted: it is not on the robot). The mission
flies the transformation experiment; from 5 s after ``mission/start`` the CPU time of each
process (utime + stime from ``/proc/<pid>/stat``) is sampled every second for 20 s (the phases
it spans are printed). ``FLIGHTS`` such flights are flown and their samples pooled; a flight
whose mission aborted inside the window (a machine too loaded to keep the simulation in real
time: the robot lands and disarms) is left out, and the note says so.

The floor, for the same traffic: before the window (1 s after the start, armed and climbing),
every topic's publishers, subscriptions and rate are read off the running graph for
``TRAFFIC_WINDOW`` s (:func:`halo_ros.benchmarks.traffic_floor.observe`); after the window the
set is stopped, and bare rclpy nodes of
the same names publish the sampled bytes at the same rates and take the same subscriptions
(every other node, the simulator's and the demo's, is one ``world`` process), sampled like the
set: what rclpy and the middleware cost for this traffic before any of the nodes' work.

Rows: CPU % of one core per process (median and max of the 1 s samples), the set's sum
(target <= 80 %), the recorder (target <= 15 %), the floor of each process and of the set.
The machine's load average is in the notes: other jobs on a shared machine inflate every
number.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from halo_ros.benchmarks import traffic_floor as floor
from halo_ros.benchmarks.common import Row
from halo_ros.benchmarks.traffic_floor import FloorNode

#: The onboard processes measured (the simulator runs beside them, not counted).
ONBOARD = ("flight_controller", "hardware_bridge", "mission", "bag_recorder",
           "transformation_planner")
#: s between mission/start and the first sample; s sampled.
WARMUP, WINDOW = 5.0, 20.0
#: Flights measured (their 1 s samples pooled): runs on a shared virtual machine spread by
#: +-10 points.
FLIGHTS = 3
#: s of wall the running graph's traffic is read for (before the window).
TRAFFIC_WINDOW = 3.0
SET_TARGET, RECORDER_TARGET = 80.0, 15.0
#: The bridge's link to the board (a key of ``process_graph.LINK_OPTIONS``): the serial
#: protocol of the reference link board's firmware, on a pty.
LINK = "serial"

def cpu_seconds(pid: int) -> float:
    """utime + stime of ``pid`` in s (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def sample(pids: dict[str, int], seconds: float) -> dict[str, np.ndarray]:
    """CPU % of one core of each process in every 1 s of ``seconds``."""
    last = {k: cpu_seconds(p) for k, p in pids.items()}
    t_last = time.monotonic()
    out: dict[str, list[float]] = {k: [] for k in pids}
    for _ in range(round(seconds)):
        time.sleep(max(0.0, t_last + 1.0 - time.monotonic()))
        now = time.monotonic()
        for k, p in pids.items():
            c = cpu_seconds(p)
            out[k].append(100.0 * (c - last[k]) / (now - t_last))
            last[k] = c
        t_last = now
    return {k: np.array(v) for k, v in out.items()}


def _onboard(seconds: float, log: Path
             ) -> tuple[dict[str, np.ndarray], list[FloorNode], list[str]]:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from halo_ros.core.config import load_config
    from halo_ros.core.params import build
    from halo_ros.nodes import demo
    from halo_ros.planning.mission_core import MissionParams
    from halo_ros.tools import process_graph as graph

    config = load_config()
    s = demo.settings(config, short=False)
    over = {**s.mission_overrides, "experiments": ["transformation"]}
    mission = build(MissionParams, {**config.node_params("mission"), **over}, "mission")
    s = demo.Settings(s.demo, mission, over)
    domain = 200 + os.getpid() % 8     # Fast DDS: UDP ports run out above ~232
    env = demo.ros_env(domain)
    children = demo.Children(env, log)
    mode = graph.Mode(simulated=True, demo=s.demo, mission_values=over,
                      runtime={"port": demo.free_udp_port(), "bag": log / "bag",
                               "mocap": graph.ODOM, "servo_port": str(log / "dxl"),
                               "board_port": str(log / "board")},
                      servos="dynamixel", link=LINK)
    context = node = executor = None
    try:
        for p in graph.simulated(mission.experiments):
            children.start(p.name, f"halo_ros.nodes.{p.executable}",
                           [*graph.arguments(p, mode), "--ros-args",
                            *demo.ros_args(graph.parameters(p, mode))])
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        node = demo._demo_node(context, graph.services(graph.simulated(mission.experiments)))
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        threading.Thread(target=executor.spin, daemon=True).start()
        flight = demo.Flight(node, children, s, out=lambda line: print(
            f"[bench] {line}", file=sys.stderr, flush=True))
        flight.wait_ready()
        flight.start()
        t_start = time.monotonic()
        time.sleep(1.0)   # armed and climbing
        traffic = floor.observe(context, TRAFFIC_WINDOW)
        time.sleep(max(0.0, t_start + WARMUP - time.monotonic()))
        node.take_phases()
        pids = {k: c.proc.pid for k, c in children.children.items() if k in ONBOARD}
        cpu = sample(pids, seconds)
        phases = [name for _, name in node.take_phases()]
        print(f"[bench] phases in the window: {', '.join(phases) or 'none'}", file=sys.stderr)
        return cpu, floor.plan(traffic, ONBOARD), phases
    finally:
        children.stop_all(first=("bag_recorder",))
        if executor is not None:
            executor.shutdown(timeout_sec=2.0)
        if node is not None:
            node.destroy_node()
        if context is not None:
            context.try_shutdown()


def _floor(nodes: list[FloorNode], seconds: float) -> dict[str, np.ndarray]:
    """CPU of the floor's processes (the onboard names; the world is not counted)."""
    import subprocess

    from halo_ros.nodes import demo

    env = demo.ros_env(208 + os.getpid() % 8)
    procs = {}
    try:
        for n in nodes:
            procs[n.name] = subprocess.Popen(
                [sys.executable, "-m", "halo_ros.benchmarks.traffic_floor", str(seconds + 8)],
                env=env, stdin=subprocess.PIPE, text=True)
            procs[n.name].stdin.write(n.to_json())
            procs[n.name].stdin.close()
        time.sleep(5.0)  # discovery and imports
        return sample({k: p.pid for k, p in procs.items() if k in ONBOARD}, seconds)
    finally:
        for p in procs.values():
            with contextlib.suppress(Exception):
                p.wait(20)
            if p.poll() is None:
                p.kill()


def _row(name: str, v: np.ndarray, target: str = "", note: str = "") -> Row:
    return Row(name, float(np.median(v)), float(np.max(v)), "% core", target, note)


def run(quick: bool) -> list[Row]:
    seconds = 10.0 if quick else WINDOW
    load = os.getloadavg()[0]
    flights: dict[str, list[np.ndarray]] = {k: [] for k in ONBOARD}
    per_flight, transforms, plan, aborted = [], [], [], 0
    for _ in range(1 if quick else FLIGHTS):
        with tempfile.TemporaryDirectory() as tmp:
            cpu, plan, phases = _onboard(seconds, Path(tmp))
        if any(p.startswith("abort") for p in phases):
            aborted += 1   # landed and disarmed inside the window: not the set in flight
            continue
        for k in ONBOARD:
            flights[k].append(cpu[k])
        per_flight.append(float(np.median(sum(cpu[k] for k in ONBOARD))))
        transforms.append(sum(p.startswith("transform") for p in phases))
    if not per_flight:
        raise RuntimeError(f"every flight ({aborted}) aborted inside the window: the machine "
                           f"is too loaded to fly the set (see the simulator's physics lag)")
    cpu = {k: np.concatenate(v) for k, v in flights.items()}
    flying = min(transforms)
    base = _floor(plan, seconds)
    runs = f"{len(per_flight)} x {seconds:g} s in flight (the set's medians: " + \
        ", ".join(f"{m:.0f}" for m in per_flight) + ")" + \
        (f", {aborted} aborted flight(s) left out" if aborted else "")
    note = (f"{runs}, >= {flying} transformations each, load {load:.1f} at the start"
            if flying else f"{runs}; a window without a transformation, load {load:.1f}")
    rows = [_row(f"onboard cpu: {k}", cpu[k], note=note) for k in ONBOARD]
    total = sum(cpu[k] for k in ONBOARD)
    rows.insert(0, _row("onboard cpu: the set (5 processes, Dynamixel + link board)", total,
                        f"<= {SET_TARGET:g} %", note))
    rows[ONBOARD.index("bag_recorder") + 1].target = f"<= {RECORDER_TARGET:g} %"
    traffic = {n.name: n for n in plan}
    for k in ONBOARD:
        pubs = sum(e.rate for e in traffic[k].publishers if e.rate >= floor.MIN_RATE)
        rows.append(_row(f"rclpy floor, same traffic: {k}", base[k], note=(
            f"{pubs:.0f} msg/s out, {len(traffic[k].subscriptions)} subscriptions; "
            f"{seconds:g} s")))
    rows.append(_row("rclpy floor, same traffic: the set", sum(base[k] for k in ONBOARD),
                     note=f"{seconds:g} s"))
    return rows
