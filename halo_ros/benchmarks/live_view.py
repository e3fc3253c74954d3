"""The visualizer at its 10 Hz: the cost of one frame, and the node process's CPU.

- in this process: one :meth:`~halo_ros.tools.web_view.LiveView.tick` (scene, transforms,
  page state as JSON) plus the node's serialization of the MarkerArray and the TFMessage
  (:func:`~halo_ros.tools.live_view.marker_array_cdr`), with every
  input set and the trail and the 30 s history full (the largest frame);
- the ``visualizer`` executable as its own process, fed over DDS (localhost, own domain) at
  the rates of a flight: odom 100 Hz, joint_states 50 Hz, rotor_thrusts 200 Hz,
  grippers/state 50 Hz, target_pose 50 Hz, with one web page client on ``/events``;
  CPU % of the node process from /proc (target: at most 5 % of a core).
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
#: Input samples per second at flight rates (thrusts 200, odom 100, three topics at 50).
FLIGHT_SAMPLES = 450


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

    def frame() -> None:
        t[0] += 0.1
        markers, tfs = view.tick(t[0])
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
    marker arrays per s, input samples sent per s); ``feed``: the inputs at flight rates,
    ``page``: one web page client."""
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, UInt8MultiArray
    from visualization_msgs.msg import MarkerArray

    from halo_ros.core.model import RobotModel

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
    q = [float(x) for x in RobotModel().regular_polygon()]
    odom = node.create_publisher(Odometry, "odom", 10)
    joints = node.create_publisher(JointState, "joint_states", 10)
    thrusts = node.create_publisher(Float64MultiArray, "rotor_thrusts", 10)
    grippers = node.create_publisher(UInt8MultiArray, "grippers/state", 10)
    target = node.create_publisher(PoseStamped, "target_pose", 10)
    arrays = [0]
    node.create_subscription(MarkerArray, "visualizer/markers",
                             lambda _m: arrays.__setitem__(0, arrays[0] + 1), 10)
    k = [0]

    sent = [0]

    def fast() -> None:  # 200 Hz
        k[0] += 1
        thrusts.publish(Float64MultiArray(data=[9.0] * 8))
        sent[0] += 1 + (k[0] % 2 == 0) + 3 * (k[0] % 4 == 0)
        if k[0] % 2 == 0:
            o = Odometry()
            o.header.frame_id, o.child_frame_id = "world", "base_link"
            o.pose.pose.position.x = float(np.cos(0.005 * k[0]))
            o.pose.pose.position.z = 1.0
            o.pose.pose.orientation.w = 1.0
            odom.publish(o)
        if k[0] % 4 == 0:
            joints.publish(JointState(name=[f"joint{i + 1}" for i in range(8)], position=q))
            grippers.publish(UInt8MultiArray(data=[1] * 8))
            t = PoseStamped()
            t.pose.position.z, t.pose.orientation.w = 1.0, 1.0
            target.publish(t)

    if feed:
        node.create_timer(0.005, fast)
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
        t0, s0, a0, n0 = time.monotonic(), states[0], arrays[0], sent[0]
        spin_for(seconds)
        dt = time.monotonic() - t0
        return (100.0 * (_cpu_seconds(proc.pid) - cpu0) / dt,
                100.0 * (_dds_seconds(proc.pid) - dds0) / dt,
                (states[0] - s0) / dt, (arrays[0] - a0) / dt, (sent[0] - n0) / dt)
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
    """The frame cost and the node process's CPU at 10 Hz."""
    rows = _tick_rows(quick)
    load0 = os.getloadavg()[0]
    cpu, dds, page_rate, marker_rate, fed = _node_cpu(5.0 if quick else 15.0)
    load1 = os.getloadavg()[0]
    rows.append(Row("visualizer node at 10 Hz: CPU", cpu, cpu, "% of a core", TARGET_CPU,
                    f"inputs at flight rates ({fed:.0f} samples/s sent of {FLIGHT_SAMPLES}), "
                    f"one page client; of it {dds:.1f} % in the DDS threads (receiving the "
                    f"inputs); markers {marker_rate:.1f}/s, page states "
                    f"{page_rate:.1f}/s; 1-min load avg {load0:.1f} -> {load1:.1f} on "
                    f"{os.cpu_count()} cores"))
    return rows
