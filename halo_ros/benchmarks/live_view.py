"""The visualizer at its 10 Hz: the cost of one frame, and the node process's CPU.

- in this process: one :meth:`~halo_ros.tools.web_view.LiveView.tick` (scene, transforms,
  page state as JSON) plus the node's serialization of the MarkerArray and the TFMessage
  (:func:`~halo_ros.tools.live_view.marker_array_cdr`), with every
  input set and the trail and the 30 s history full (the largest frame);
- the ``visualizer`` executable as its own process, fed over DDS (localhost, own domain) the
  inputs of the demo's flight at the rates of halo.yaml (:func:`demo_rates`: odom at the
  simulator's ``mocap_rate``, joint_states at its ``feedback_rate``, rotor_thrusts at the flight
  controller's ``rate_hz``, target_pose at the mission's, joint_targets at the transformation
  planner's, grippers/state at the simulator's ``telemetry_rate``, one ``diagnostics`` array a
  second from each of the demo's diagnosing nodes, the latched phase), with one web page client
  on ``/events``; CPU % of the node process from /proc (target: at most 5 % of a core), and
  the new states a second that client receives (target: at least 5).
"""

from __future__ import annotations

import http.client
import os
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np

from halo_ros.benchmarks.common import Row, row_us

TARGET_CPU = "<= 5 % of a core"
TARGET_PAGE_RATE = ">= 5 /s"
#: The demo's nodes that publish ``diagnostics`` (one array a second each, their default).
DIAGNOSING = ("simulator", "hardware_bridge", "flight_controller", "mission",
              "transformation_planner")
#: Rate of the feeder's timer, Hz (each tick sends what is due since the start, so a late tick
#: catches up and every rate holds on average).
FEED_TICK = 200.0


def demo_rates() -> dict[str, float]:
    """Messages per second of each visualizer input in the demo's flight (halo.yaml)."""
    from halo_ros.core.config import load_config, node_schema
    from halo_ros.core.params import build

    cfg = load_config()

    def params(node: str):
        return build(node_schema(node), cfg.node_params(node), node)

    sim, fc = params("simulator"), params("flight_controller")
    return {"rotor_thrusts": fc.rate_hz, "odom": sim.mocap_rate,
            "joint_states": sim.feedback_rate, "target_pose": params("mission").rate_hz,
            "joint_targets": params("transformation_planner").rate_hz,
            "grippers/state": sim.telemetry_rate, "diagnostics": float(len(DIAGNOSING))}


def _cpu_seconds(pid: int, task: str = "") -> float:
    """CPU (user + system) s of process ``pid`` (or of its thread ``task``)."""
    path = f"/proc/{pid}/task/{task}/stat" if task else f"/proc/{pid}/stat"
    with open(path, encoding="ascii") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _dds_seconds(pid: int) -> float:
    """CPU s of the process's middleware threads (Fast DDS names them ``dds.*``)."""
    total = 0.0
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{task}/comm", encoding="ascii") as f:
                if f.read().startswith("dds."):
                    total += _cpu_seconds(pid, task)
        except OSError:  # the thread ended
            continue
    return total


def _full_view():
    from halo_ros.core.model import RobotModel
    from halo_ros.core.rotation import quat_from_euler
    from halo_ros.tools.live_view import VisualizerParams
    from halo_ros.tools.web_view import LiveView

    model = RobotModel()
    p = VisualizerParams()
    view = LiveView(model, p)
    inp = view.inputs
    q = model.regular_polygon()
    inp.q, inp.target_form, inp.form = q, q, q
    inp.thrusts, inp.grippers = np.full(8, 9.0), np.ones(8, dtype=np.uint8)
    inp.target = (np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0, 1.0]))
    inp.outline = (np.array([[1.0, -0.3], [1.8, -0.3], [1.8, 0.3], [1.0, 0.3]]), "world", 0.05)
    inp.grasp = (np.array([1.4, 0.0, 0.3]), 0.0, "world")
    inp.phase = "grasp: descend"
    for k in range(12):
        inp.health[f"node{k}: status"] = (0, "ok", 0.0)
    n = int(p.history * p.rate_hz)
    for k in range(max(n, p.trail_length)):
        a = 0.01 * k
        inp.odom([np.cos(a), np.sin(a), 1.0 + 0.001 * k], quat_from_euler(0.0, 0.0, a))
        view.tick(k / p.rate_hz)
    return view


def _tick_rows(quick: bool) -> list[Row]:
    from halo_ros.tools.live_view import marker_array_cdr, tf_message_cdr

    view = _full_view()
    t = [view.history.times[-1]]  # going on from the filled history: it stays full

    def frame() -> None:  # with a page open: it reads each state
        t[0] += 0.1
        markers, tfs = view.tick(t[0])
        view.state()
        marker_array_cdr(markers, 1000, 0)
        tf_message_cdr(tfs, 1000, 0)

    for _ in range(20):
        frame()
    us = np.empty(50 if quick else 300)
    for i in range(len(us)):  # CPU time of this thread: what the frame costs a core
        t0 = time.thread_time()
        frame()
        us[i] = (time.thread_time() - t0) * 1e6
    pct = float(np.median(us)) * view.params.rate_hz / 1e4
    return [row_us("visualizer frame (scene, TF, page JSON, MarkerArray and TF bytes), CPU", us,
                   note=f"thread CPU time; {len(view.state()) / 1e3:.0f} kB page state; "
                        f"{pct:.2f} % of a core at {view.params.rate_hz:g} Hz")]


def _node_cpu(seconds: float, feed: bool = True, page: bool = True
              ) -> tuple[float, float, float, float, float]:
    """(CPU % of the node process, of it in its middleware threads, page states per s,
    marker arrays per s, input samples sent per s); ``feed``: the demo's inputs at its rates
    (:func:`demo_rates`), ``page``: one web page client."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, String, UInt8MultiArray
    from visualization_msgs.msg import MarkerArray

    from halo_ros.core.model import RobotModel
    from halo_ros.nodes import interfaces as itf

    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env["ROS_DOMAIN_ID"] = str(150 + os.getpid() % 30)
    proc = subprocess.Popen(
        [sys.executable, "-m", "halo_ros.nodes.visualizer", "--ros-args", "-p", "web_port:=0"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    url = {}
    found = threading.Event()

    def read_log() -> None:
        for line in proc.stderr:
            m = re.search(r"(http://127\.0\.0\.1:\d+/)#token=", line)
            if m:
                url["page"] = m.group(1)
                found.set()

    threading.Thread(target=read_log, daemon=True).start()
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(env["ROS_DOMAIN_ID"]))
    node = rclpy.create_node("bench_feeder", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    model = RobotModel()
    q = [float(x) for x in model.regular_polygon()]
    names = itf.joint_names(len(q))

    def pub(topic: str):
        return itf.publisher(node, topic)

    odom, joints, thrusts = pub("odom"), pub("joint_states"), pub("rotor_thrusts")
    grippers, target, targets = pub("grippers/state"), pub("target_pose"), pub("joint_targets")
    diagnostics = pub("diagnostics")
    pub("mission/phase").publish(String(data="transform: grasp form"))
    arrays = [0]
    node.create_subscription(MarkerArray, "visualizer/markers",
                             lambda _m: arrays.__setitem__(0, arrays[0] + 1), 10)
    rates = demo_rates()
    done = dict.fromkeys(rates, 0)

    def make(topic: str, k: int):
        """The ``k``-th message of ``topic``, at ``k / rate`` s of the flight."""
        t = k / rates[topic]
        if topic == "rotor_thrusts":
            return Float64MultiArray(data=[9.0 + 0.5 * np.sin(t + i) for i in range(8)])
        if topic == "odom":
            o = Odometry()
            o.header.frame_id, o.child_frame_id = "world", "base_link"
            p = o.pose.pose.position
            p.x, p.y, p.z = float(np.cos(0.3 * t)), float(np.sin(0.3 * t)), 1.0
            o.pose.pose.orientation.w = 1.0
            o.twist.twist.linear.x = float(-0.3 * np.sin(0.3 * t))
            return o
        if topic == "joint_states":
            return JointState(name=names, position=q, velocity=[0.0] * 8, effort=[0.1] * 8)
        if topic == "target_pose":
            m = PoseStamped()
            m.header.frame_id = "world"
            m.pose.position.z, m.pose.orientation.w = 1.0, 1.0
            return m
        if topic == "joint_targets":
            return JointState(name=names, position=q)
        if topic == "grippers/state":
            return UInt8MultiArray(data=[1] * 8)
        source = DIAGNOSING[k % len(DIAGNOSING)]
        return DiagnosticArray(status=[DiagnosticStatus(
            level=b"\x00", name=f"{source}: status", message="ok", hardware_id="halo",
            values=[KeyValue(key=f"v{i}", value=str(k)) for i in range(6)])])

    publishers = {"rotor_thrusts": thrusts, "odom": odom, "joint_states": joints,
                  "target_pose": target, "joint_targets": targets, "grippers/state": grippers,
                  "diagnostics": diagnostics}
    start: list[float] = []

    def feed_tick() -> None:  # everything due since the start (a late tick catches up)
        if not start:
            start.append(time.monotonic())
        elapsed = time.monotonic() - start[0]
        for topic, rate in rates.items():
            while done[topic] < int(elapsed * rate):
                done[topic] += 1
                publishers[topic].publish(make(topic, done[topic]))

    if feed:
        node.create_timer(1.0 / FEED_TICK, feed_tick)

    def sent() -> int:
        return sum(done.values())

    states = [0]
    stop = threading.Event()

    def client() -> None:  # as the page: the event stream
        host, port = url["page"][len("http://"):].rstrip("/").split(":")
        conn = http.client.HTTPConnection(host, int(port), timeout=5)
        try:
            conn.request("GET", "/events")
            resp = conn.getresponse()
            while not stop.is_set():
                if resp.fp.readline().startswith(b"data: "):
                    states[0] += 1
        except (OSError, http.client.HTTPException):
            pass
        finally:
            conn.close()

    def spin_for(s: float) -> None:
        end = time.monotonic() + s
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.005)

    try:
        if not found.wait(60.0):
            raise RuntimeError("visualizer did not start its web page")
        if page:
            threading.Thread(target=client, daemon=True).start()
        spin_for(3.0)  # discovery, trail and history filling
        cpu0, dds0 = _cpu_seconds(proc.pid), _dds_seconds(proc.pid)
        t0, s0, a0, n0 = time.monotonic(), states[0], arrays[0], sent()
        spin_for(seconds)
        dt = time.monotonic() - t0
        return (100.0 * (_cpu_seconds(proc.pid) - cpu0) / dt,
                100.0 * (_dds_seconds(proc.pid) - dds0) / dt,
                (states[0] - s0) / dt, (arrays[0] - a0) / dt, (sent() - n0) / dt)
    finally:
        stop.set()
        node.destroy_node()
        ctx.try_shutdown()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def run(quick: bool) -> list[Row]:
    """The frame cost and the node process's CPU at 10 Hz (best of 3 runs of the node)."""
    rows = _tick_rows(quick)
    rates = demo_rates()
    runs = []
    for _ in range(1 if quick else 3):
        load0 = os.getloadavg()[0]
        got = _node_cpu(5.0 if quick else 15.0)
        runs.append((got, load0, os.getloadavg()[0]))
    (cpu, dds, page_rate, marker_rate, fed), load0, load1 = min(runs, key=lambda r: r[0][0])
    rows.append(Row("visualizer node at 10 Hz: CPU", cpu, cpu, "% of a core", TARGET_CPU,
                    f"the demo's inputs ({fed:.0f} samples/s sent of {sum(rates.values()):.0f}: "
                    + ", ".join(f"{t} {r:g}" for t, r in rates.items())
                    + f" Hz), one page client; of it {dds:.1f} % in the DDS threads (receiving "
                    f"the inputs); markers {marker_rate:.1f}/s, page states {page_rate:.1f}/s; "
                    f"best of {len(runs)} ({', '.join(f'{r[0][0]:.1f}' for r in runs)} %); 1-min "
                    f"load avg {load0:.1f} -> {load1:.1f} on {os.cpu_count()} cores"))
    rows.append(Row("visualizer web page: new states a second on /events", page_rate,
                    page_rate, "1/s", TARGET_PAGE_RATE,
                    "one client reading the event stream during the run above (the browser "
                    "test counts the page's redraws: test_visualizer_node.py)"))
    return rows
