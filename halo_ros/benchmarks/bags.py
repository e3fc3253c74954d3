"""Bag write/read cost per message (MCAP, sqlite3), crash-safe writing and recovery, and the
analysis of a 60 s flight."""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from halo_ros.benchmarks.common import Row, row_us, time_calls
from halo_ros.core.config import RobotParams
from halo_ros.tools.analysis import FlightData, load_flight, phase_table
from halo_ros.tools.bags import BagReader, BagWriter, QosSpec, jazzy_typestore, recover_bag


def _joint_state_bytes(i: int) -> bytes:
    ts = jazzy_typestore()
    T = ts.types
    msg = T["sensor_msgs/msg/JointState"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=i, nanosec=0),
                                        frame_id="base_link"),
        name=[f"joint{k}" for k in range(1, 9)], position=np.full(8, 0.785),
        velocity=np.zeros(8), effort=np.zeros(0))
    return bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/JointState"))


def _flight_arrays(seconds: float, hz: float = 100.0) -> FlightData:
    n = int(seconds * hz)
    t = np.arange(n) / hz
    rng = np.random.default_rng(0)
    q = np.full((n, 8), 2 * np.pi / 8) + 0.01 * np.sin(t)[:, None]
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    return FlightData(robot=RobotParams(), odom_t=t, base_pos=rng.normal(0, 0.01, (n, 3)),
                      base_quat=quat, joint_t=t, q=q, target_t=t[::10],
                      target_pos=np.zeros((len(t[::10]), 3)), target_quat=quat[::10],
                      thrust_t=t, thrusts=np.full((n, 8), 8.0),
                      phase_marks=[(0.0, "a"), (seconds / 2, "b")])


def _write_bag(path: Path, data: FlightData) -> None:
    ts = jazzy_typestore()
    T = ts.types
    qos = [QosSpec(history="unknown", depth=0)]
    with BagWriter(path) as w:
        w.add_topic("/joint_states", "sensor_msgs/msg/JointState", qos)
        w.add_topic("/rotor_thrusts", "std_msgs/msg/Float64MultiArray", qos)
        layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
        js = _joint_state_bytes(0)
        for k, t in enumerate(data.joint_t):
            w.write("/joint_states", int(t * 1e9), js)
            w.write("/rotor_thrusts", int(t * 1e9), bytes(ts.serialize_cdr(
                T["std_msgs/msg/Float64MultiArray"](layout=layout, data=data.thrusts[k]),
                "std_msgs/msg/Float64MultiArray")))


def live_recording(rate_hz: float, count: int, out: Path) -> tuple[float, float]:
    """Publish ``count`` JointStates at ``rate_hz`` to a ``bag_recorder`` subprocess over DDS,
    SIGINT it after the acks; returns (% recorded, achieved publish rate Hz)."""
    import os
    import signal
    import subprocess
    import sys

    import rclpy
    from rclpy.duration import Duration
    from sensor_msgs.msg import JointState

    from halo_ros.tools.bags import bag_info

    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env.setdefault("ROS_DOMAIN_ID", str(150 + os.getpid() % 50))
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(env["ROS_DOMAIN_ID"]))
    node = rclpy.create_node("bench_source", context=ctx)
    pub = node.create_publisher(JointState, "joint_states", 1000)
    proc = subprocess.Popen([sys.executable, "-m", "halo_ros.nodes.bag_recorder", "joint_states",
                             "-o", str(out), "--progress-interval", "0"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and not any(
                i.node_name == "bag_recorder"
                for i in node.get_subscriptions_info_by_topic("/joint_states")):
            time.sleep(0.05)
        msg = JointState(name=[f"joint{k}" for k in range(1, 9)], position=[0.1] * 8)
        t0 = time.monotonic()
        for i in range(count):
            msg.header.stamp.sec = i
            pub.publish(msg)
            while time.monotonic() < t0 + (i + 1) / rate_hz:
                pass
        achieved = count / (time.monotonic() - t0)
        pub.wait_for_all_acked(Duration(seconds=20))
        proc.send_signal(signal.SIGINT)
        proc.wait(60)
        return 100.0 * bag_info(out).message_count / count, achieved
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        node.destroy_node()
        ctx.try_shutdown()


def run(quick: bool) -> list[Row]:
    """Per-message write/read cost and the analysis time of a 60 s, 100 Hz flight."""
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="halo_bench_bags_"))
    try:
        data = _joint_state_bytes(1)
        n = 5000 if quick else 50000
        for storage in ("mcap", "sqlite3"):
            w = BagWriter(tmp / f"w_{storage}", storage)
            w.add_topic("/joint_states", "sensor_msgs/msg/JointState")
            stamp = iter(range(1, 10**9))

            def write(w: BagWriter = w, stamp=stamp) -> None:
                w.write("/joint_states", next(stamp), data)

            rows.append(row_us(f"bag write, JointState {len(data)} B ({storage})",
                               time_calls(write, n), note="per message, incl. index"))
            t0 = time.perf_counter()
            w.close()
            close_ms = (time.perf_counter() - t0) * 1e3
            rows[-1].note += f"; close {close_ms:.0f} ms for {w.message_count} msgs"
            per = []
            for _ in range(3):
                with BagReader(tmp / f"w_{storage}") as r:
                    t0 = time.perf_counter()
                    count = sum(1 for _ in r.messages())
                    per.append((time.perf_counter() - t0) / count * 1e6)
            rows.append(Row(f"bag read ({storage})", float(np.median(per)), float(max(per)),
                            "µs", note=f"per message, {count} msgs, 3 runs"))
        # crash-safe recording: flushed every 1 s of a simulated 1 kHz clock, then abandoned
        # (as kill -9 leaves it) and recovered
        w = BagWriter(tmp / "crash", "mcap", flush_interval=1.0)
        w.add_topic("/joint_states", "sensor_msgs/msg/JointState")
        tick = iter(range(1, 10**9))

        def write_now(w: BagWriter = w, tick=tick) -> None:
            k = next(tick)
            w.write("/joint_states", k * 1_000_000, data, now=k * 1e-3)

        rows.append(row_us("bag write with 1 s flushes (mcap, fsync)", time_calls(write_now, n),
                           note="per message at a 1 kHz writer clock"))
        w.abandon()
        t0 = time.perf_counter()
        rec = recover_bag(tmp / "crash")
        rows.append(Row("recover_bag (mcap)", (time.perf_counter() - t0) * 1e3,
                        (time.perf_counter() - t0) * 1e3, "ms",
                        note=f"{rec.recovered} msgs kept, {w.message_count - rec.recovered} "
                        "unflushed lost"))
        flight = _flight_arrays(20.0 if quick else 60.0)
        reps = 3 if quick else 5
        rows.append(row_us(f"phase_table, {flight.odom_t.size / 100:.0f} s flight at 100 Hz",
                           time_calls(lambda: phase_table(flight), reps, warmup=1)))
        rows[-1] = Row(rows[-1].name, rows[-1].median / 1e3, rows[-1].p99 / 1e3, "ms")
        _write_bag(tmp / "flight", flight)
        rows.append(row_us("load_flight (joint_states + rotor_thrusts bag)",
                           time_calls(lambda: load_flight(tmp / "flight", flight.robot), reps,
                                      warmup=1)))
        rows[-1] = Row(rows[-1].name, rows[-1].median / 1e3, rows[-1].p99 / 1e3, "ms",
                       note=f"{2 * flight.joint_t.size} msgs")
        for rate in (2000.0, 5000.0):
            pct, achieved = live_recording(rate, int(rate * (2 if quick else 5)),
                                           tmp / f"live_{rate:.0f}")
            rows.append(Row(f"bag_recorder live, JointState at {achieved:.0f} msg/s", pct, pct,
                            "% recorded", target="100", note="one run over DDS (subprocess "
                            "recorder), SIGINT after the acks"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return rows
