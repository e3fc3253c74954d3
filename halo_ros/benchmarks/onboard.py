"""The robot computer's budget: CPU of the onboard processes over DDS, beside the rclpy floor.

The onboard set (``flight_controller`` at 200 Hz, ``hardware_bridge`` with the Dynamixel servo
backend and the link board for the ESCs and magnets, ``mission``, ``bag_recorder`` with its
default topics, ``transformation_planner``) runs as processes over DDS exactly as the demo
starts them (:mod:`halo_ros.tools.process_graph`, ``--servos dynamixel``), with the simulator
as the world around them (its own process, not counted: it is not on the robot). The mission
flies the transformation experiment; from 5 s after ``mission/start`` the CPU time of each
process (utime + stime from ``/proc/<pid>/stat``) is sampled every second for 20 s.

The floor: a bare rclpy publisher and subscriber pair (two processes, ``Float64MultiArray`` of
8 values) at 200 Hz on the same machine, for 20 s: what any rclpy node pays for that traffic.

Rows: CPU % of one core per process (median and max of the 1 s samples), the set's sum
(target ≤ 80 %), the recorder (target ≤ 15 %), the floor's two processes. The machine's load
average is in the notes: other jobs on a shared machine inflate every number.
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

from halo_ros.benchmarks.common import Row

#: The onboard processes measured (the simulator runs beside them, not counted).
ONBOARD = ("flight_controller", "hardware_bridge", "mission", "bag_recorder",
           "transformation_planner")
#: s between mission/start and the first sample; s sampled.
WARMUP, WINDOW = 5.0, 20.0
#: Hz of the floor's pub/sub pair (the flight controller's rate).
FLOOR_RATE = 200.0
SET_TARGET, RECORDER_TARGET = 80.0, 15.0

FLOOR_PUB = """
import sys, time, rclpy
from std_msgs.msg import Float64MultiArray
rclpy.init()
node = rclpy.create_node('floor_pub')
pub = node.create_publisher(Float64MultiArray, 'floor', 10)
msg = Float64MultiArray(data=[0.0] * 8)
node.create_timer(1.0 / {rate}, lambda: pub.publish(msg))
end = time.monotonic() + {seconds}
while time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.1)
"""
FLOOR_SUB = """
import time, rclpy
from std_msgs.msg import Float64MultiArray
rclpy.init()
node = rclpy.create_node('floor_sub')
n = [0]
node.create_subscription(Float64MultiArray, 'floor', lambda m: n.__setitem__(0, n[0] + 1), 10)
end = time.monotonic() + {seconds}
while time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.1)
print(n[0], flush=True)
"""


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


def _onboard(seconds: float, log: Path) -> dict[str, np.ndarray]:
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
                               "mocap": graph.ODOM, "servo_port": str(log / "dxl")},
                      servos="dynamixel")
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
        time.sleep(WARMUP)
        pids = {k: c.proc.pid for k, c in children.children.items() if k in ONBOARD}
        return sample(pids, seconds)
    finally:
        children.stop_all(first=("bag_recorder",))
        if executor is not None:
            executor.shutdown(timeout_sec=2.0)
        if node is not None:
            node.destroy_node()
        if context is not None:
            context.try_shutdown()


def _floor(seconds: float) -> dict[str, np.ndarray]:
    import subprocess

    from halo_ros.nodes import demo

    env = demo.ros_env(208 + os.getpid() % 8)
    procs = {
        "floor publisher": subprocess.Popen(
            [sys.executable, "-c", FLOOR_PUB.format(rate=FLOOR_RATE, seconds=seconds + 8)],
            env=env),
        "floor subscriber": subprocess.Popen(
            [sys.executable, "-c", FLOOR_SUB.format(seconds=seconds + 8)], env=env,
            stdout=subprocess.PIPE, text=True),
    }
    try:
        time.sleep(5.0)  # discovery and imports
        return sample({k: p.pid for k, p in procs.items()}, seconds)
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
    with tempfile.TemporaryDirectory() as tmp:
        cpu = _onboard(seconds, Path(tmp))
    floor = _floor(seconds)
    note = f"{seconds:g} s in flight, load {load:.1f} at the start"
    rows = [_row(f"onboard cpu: {k}", cpu[k], note=note) for k in ONBOARD]
    total = sum(cpu[k] for k in ONBOARD)
    rows.insert(0, _row("onboard cpu: the set (5 processes, Dynamixel + link board)", total,
                        f"<= {SET_TARGET:g} %", note))
    rows[ONBOARD.index("bag_recorder") + 1].target = f"<= {RECORDER_TARGET:g} %"
    for k, v in floor.items():
        rows.append(_row(f"rclpy floor: {k} at {FLOOR_RATE:g} Hz", v, note=f"{seconds:g} s"))
    return rows
