"""`ros2 run halo_ros demo`: the whole system in simulation, both experiments of the paper (Sec. V).

Usage: ``demo [-o DIR] [--short] [--config YAML] [--domain-id N] [--keep-going]``

1. Starts ``simulator``, ``hardware_bridge``, ``flight_controller``, ``transformation_planner``,
   ``form_optimizer`` and ``bag_recorder``, each as its own process
   (``sys.executable -m halo_ros.nodes.<name>``, so the 200 Hz loops spread over the cores), on a
   private ROS_DOMAIN_ID with localhost-only discovery and a free UDP port for the board link.
   Their output goes to ``DIR/logs/<name>.log``. Children are in their own session (a Ctrl-C in
   the terminal reaches the demo, which stops them in order) and get SIGTERM if the demo dies.
2. Flies the mission of :mod:`halo_ros.tools.mission` from a node inside this process (``demo``):
   phase marks on ``demo/phase`` (std_msgs/String, transient-local), setpoints on
   ``target_pose`` at ``setpoint_rate``, goal forms on ``target_form``, the object outline on
   ``form_optimizer/object``; services ``flight_controller/arm``, ``form_optimizer/optimize``,
   ``simulator/grasp``; payload feed-forward through the flight controller's ``payload_mass`` /
   ``payload_offset`` parameters. One progress line per phase on stdout.
3. Stops every process (bag recorder first, so the bag is closed), analyses the bag with
   :mod:`halo_ros.tools.analysis` (Fig. 12 / Fig. 13 style PNGs, per-phase table) and prints the
   one-screen summary with PASS/FAIL per figure (also written to ``DIR/summary.txt``).

Output: ``DIR`` (default ``./demo_output/<YYYYmmdd-HHMMSS>``) holds ``bag/``, the PNGs,
``summary.txt``, ``processes.txt`` (pid per child) and ``logs/``. Exit code 0 when every figure
passes, 1 when one fails, 2 when the mission could not be flown, 130 on Ctrl-C / SIGTERM.

The simulation runs in real time: the bridge's and the boards' watchdogs use the wall clock.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from halo_ros.core.config import Config, ConfigError, load_config
from halo_ros.core.model import RobotModel
from halo_ros.core.rotation import quat_to_matrix, yaw_of
from halo_ros.tools.mission import (
    DESCEND,
    DISARM,
    FLY_TO_OBJECT,
    GRASP,
    GRASP_FORM,
    HOVER,
    HOVER_OBJECT,
    LAND,
    LIFT,
    OPTIMIZE,
    PUT_DOWN,
    RELEASE,
    RETURN,
    TAKEOFF,
    MissionParams,
    Segment,
    evaluate,
    format_checks,
    key_form_phase,
    wrap_angle,
    yaw_quat,
)

NAME = "demo"
NODES = ("simulator", "hardware_bridge", "flight_controller", "transformation_planner",
         "form_optimizer")
#: Recorded topics: the recorder's defaults plus the simulator's object state.
EXTRA_TOPICS = ("simulator/grasped", "simulator/object")
#: Processes in the control loop; the others run at niceness +``background_nice``.
REALTIME = ("simulator", "hardware_bridge", "flight_controller")
SETPOINT_RATE = 25.0  # Hz of target_pose (the controller holds the latest)


class MissionError(RuntimeError):
    """The mission could not go on (timeout, refused request, a node died)."""


class Interrupted(BaseException):
    """SIGINT / SIGTERM received."""


# --------------------------------------------------------------------------- processes
@dataclass
class Child:
    """One node process."""

    name: str
    proc: subprocess.Popen
    log: TextIO
    log_path: Path
    started: float = 0.0  # monotonic s
    interrupted: bool = False


#: Child bootstrap: SIGTERM when the demo dies (Linux PR_SET_PDEATHSIG; exit at once if it is
#: already gone), then the node's console-script entry point, as `ros2 run` runs it.
BOOTSTRAP = ("import ctypes, os, signal, sys\n"
             "try:\n"
             "    ctypes.CDLL(None).prctl(1, signal.SIGTERM)\n"
             "except Exception:\n"
             "    pass\n"
             "if os.getppid() != {parent}:\n"
             "    sys.exit(1)\n"
             "os.nice({nice})\n"
             "from {module} import main\n"
             "sys.exit(main())\n")


class Children:
    """The demo's node processes: start, watch, stop in order (SIGINT, then SIGTERM, SIGKILL)."""

    def __init__(self, env: dict[str, str], log_dir: Path) -> None:
        self.env = env
        self.log_dir = log_dir
        self.children: dict[str, Child] = {}

    def start(self, name: str, module: str, args: list[str], nice: int = 0) -> Child:
        """Start ``module``'s ``main`` with ``args`` at niceness +``nice``."""
        log_path = self.log_dir / f"{name}.log"
        log = open(log_path, "w")  # noqa: SIM115 - closed in stop()
        code = BOOTSTRAP.format(parent=os.getpid(), module=module, nice=int(nice))
        proc = subprocess.Popen([sys.executable, "-c", code, *args], env=self.env,
                                stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)
        child = Child(name, proc, log, log_path, time.monotonic())
        self.children[name] = child
        return child

    def cpu_usage(self) -> dict[str, float]:
        """CPU use of each running child since its start, % of one core (Linux /proc)."""
        out = {}
        tick = os.sysconf("SC_CLK_TCK")
        for c in self.children.values():
            with contextlib.suppress(OSError, ValueError, IndexError):
                fields = Path(f"/proc/{c.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
                cpu = (int(fields[11]) + int(fields[12])) / tick
                out[c.name] = 100.0 * cpu / max(time.monotonic() - c.started, 1e-9)
        return out

    def dead(self) -> list[tuple[str, int]]:
        """(name, exit code) of the children that exited."""
        return [(c.name, c.proc.returncode) for c in self.children.values()
                if c.proc.poll() is not None]

    def interrupt(self, name: str) -> None:
        """SIGINT a child once (a second SIGINT would break its clean shutdown)."""
        c = self.children[name]
        if c.proc.poll() is None and not c.interrupted:
            with contextlib.suppress(ProcessLookupError):
                c.proc.send_signal(signal.SIGINT)
            c.interrupted = True

    def stop(self, name: str, timeout: float = 10.0) -> int | None:
        """SIGINT one child, SIGTERM after ``timeout`` s, SIGKILL 3 s later; its exit code."""
        c = self.children.get(name)
        if c is None:
            return None
        p = c.proc
        self.interrupt(name)
        for sig, wait in ((None, timeout), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
            if p.poll() is not None:
                break
            if sig is not None:
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(wait)
        c.log.close()
        return p.poll()

    def stop_all(self, first: tuple[str, ...] = (), timeout: float = 10.0) -> dict[str, int]:
        """Stop ``first`` in order, then the rest together; returns the exit codes."""
        codes = {}
        for name in first:
            codes[name] = self.stop(name, timeout)
        rest = [c for c in self.children.values() if c.name not in codes]
        for c in rest:
            self.interrupt(c.name)
        for c in rest:
            codes[c.name] = self.stop(c.name, timeout)
        return codes


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def ros_env(domain_id: int) -> dict[str, str]:
    """Environment of the demo's processes: private domain, localhost discovery."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("MPLBACKEND", "Agg")
    return env


# ----------------------------------------------------------------------- mission node
def _node_class() -> type:
    """The mission node class (rclpy imported here, after the environment is set)."""
    from geometry_msgs.msg import Point32, PolygonStamped, PoseStamped
    from nav_msgs.msg import Odometry
    from rcl_interfaces.msg import Parameter as ParameterMsg
    from rcl_interfaces.msg import ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    from rclpy.node import Node
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Bool, String
    from std_srvs.srv import SetBool, Trigger

    from halo_ros.nodes.common import LATCHED_QOS, STREAM_QOS

    class MissionNode(Node):
        """Talks to the system for the mission script (thread-safe snapshots)."""

        def __init__(self, model: RobotModel, **kwargs: Any) -> None:
            super().__init__(NAME, **kwargs)
            self.model = model
            self.names = [f"joint{i + 1}" for i in range(model.n)]
            self.lock = threading.Lock()
            self.odom: tuple[float, np.ndarray, np.ndarray, np.ndarray] | None = None
            self.q: np.ndarray | None = None
            self.cog: np.ndarray | None = None
            self.yaw = 0.0
            self.armed: bool | None = None
            self.grasped: bool | None = None
            self.object_z: float | None = None
            self.form: tuple[float, np.ndarray] | None = None
            self.grasp_pose: tuple[float, np.ndarray, float] | None = None
            self.gaps: dict[str, tuple[float, float]] = {}  # topic -> (last receipt, gap)
            self.setpoint: tuple[np.ndarray, float] | None = None
            self.segment: Segment | None = None
            self.err_max = 0.0
            self.yaw_err_max = 0.0
            self._cog_cache: tuple[bytes, np.ndarray] | None = None
            self.create_subscription(Odometry, "odom", self._on_odom, STREAM_QOS)
            self.create_subscription(JointState, "joint_states", self._on_joints, STREAM_QOS)
            self.create_subscription(Bool, "flight_controller/armed", self._on_armed,
                                     LATCHED_QOS)
            self.create_subscription(Bool, "simulator/grasped", self._on_grasped, LATCHED_QOS)
            self.create_subscription(PolygonStamped, "simulator/object", self._on_object, 10)
            self.create_subscription(JointState, "form_optimizer/form", self._on_form,
                                     LATCHED_QOS)
            self.create_subscription(PoseStamped, "form_optimizer/grasp_pose",
                                     self._on_grasp_pose, LATCHED_QOS)
            self.phase_pub = self.create_publisher(String, "demo/phase", LATCHED_QOS)
            self.target_pub = self.create_publisher(PoseStamped, "target_pose", STREAM_QOS)
            self.form_pub = self.create_publisher(JointState, "target_form", 5)
            self.object_pub = self.create_publisher(PolygonStamped, "form_optimizer/object", 10)
            self.arm_cli = self.create_client(SetBool, "flight_controller/arm")
            self.grasp_cli = self.create_client(SetBool, "simulator/grasp")
            self.optimize_cli = self.create_client(Trigger, "form_optimizer/optimize")
            self.param_cli = self.create_client(SetParameters, "flight_controller/set_parameters")
            self.create_timer(1.0 / SETPOINT_RATE, self._publish_setpoint)
            self._msgs = (String, PoseStamped, JointState, PolygonStamped, Point32, SetBool,
                          Trigger, SetParameters, ParameterMsg, ParameterType, ParameterValue)

        # ---------------------------------------------------------- inputs
        def _ring_cog(self, q: np.ndarray) -> np.ndarray:
            key = q.tobytes()
            if self._cog_cache is None or self._cog_cache[0] != key:
                self._cog_cache = (key, self.model.cog(q))
            return self._cog_cache[1]

        def _on_odom(self, msg: Any) -> None:
            p, o = msg.pose.pose.position, msg.pose.pose.orientation
            pos = np.array([p.x, p.y, p.z])
            quat = np.array([o.x, o.y, o.z, o.w])
            R = quat_to_matrix(quat / np.linalg.norm(quat))
            v = msg.twist.twist.linear
            vel = R @ np.array([v.x, v.y, v.z])
            now = time.monotonic()
            with self.lock:
                self._gap("odom", now)
                self.odom = (now, pos, quat, vel)
                self.yaw = yaw_of(R)
                if self.q is not None:
                    self.cog = pos + R @ self._ring_cog(self.q)
                    if self.setpoint is not None:
                        sp, syaw = self.setpoint
                        self.err_max = max(self.err_max, float(np.linalg.norm(self.cog - sp)))
                        self.yaw_err_max = max(self.yaw_err_max,
                                               abs(wrap_angle(self.yaw - syaw)))

        def _on_joints(self, msg: Any) -> None:
            idx = {n: i for i, n in enumerate(msg.name)}
            if all(n in idx for n in self.names):
                q = np.array([msg.position[idx[n]] for n in self.names])
                with self.lock:
                    self._gap("joint_states", time.monotonic())
                    self.q = q

        def _gap(self, topic: str, now: float) -> None:
            """Track the largest receipt gap of ``topic`` since the last :meth:`steady` reset."""
            last, gap = self.gaps.get(topic, (now, 0.0))
            self.gaps[topic] = (now, max(gap, now - last))

        def steady(self, max_gap: float) -> bool:
            """True when odom and joint_states had no gap above ``max_gap`` s since the last
            call that returned False (and are flowing now)."""
            now = time.monotonic()
            with self.lock:
                ok = all(t in self.gaps and self.gaps[t][1] <= max_gap
                         and now - self.gaps[t][0] <= max_gap for t in ("odom", "joint_states"))
                if not ok:
                    self.gaps = {t: (last, 0.0) for t, (last, _) in self.gaps.items()}
                return ok

        def _on_armed(self, msg: Any) -> None:
            self.armed = bool(msg.data)

        def _on_grasped(self, msg: Any) -> None:
            self.grasped = bool(msg.data)

        def _on_object(self, msg: Any) -> None:
            if msg.polygon.points:
                self.object_z = float(msg.polygon.points[0].z)

        def _on_form(self, msg: Any) -> None:
            idx = {n: i for i, n in enumerate(msg.name)}
            if all(n in idx for n in self.names):
                q = np.array([msg.position[idx[n]] for n in self.names])
                self.form = (time.monotonic(), q)

        def _on_grasp_pose(self, msg: Any) -> None:
            p, o = msg.pose.position, msg.pose.orientation
            yaw = 2.0 * math.atan2(o.z, o.w)
            self.grasp_pose = (time.monotonic(), np.array([p.x, p.y, p.z]), wrap_angle(yaw))

        # --------------------------------------------------------- outputs
        def _publish_setpoint(self) -> None:
            with self.lock:
                seg = self.segment
                if seg is not None:
                    self.setpoint = seg.at(time.monotonic())
                sp = self.setpoint
            if sp is None:
                return
            msg = self._msgs[1]()
            msg.header.stamp = self.get_clock().now().to_msg()
            msg.header.frame_id = "world"
            pos, yaw = sp
            msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v)
                                                                              for v in pos)
            q = yaw_quat(yaw)
            o = msg.pose.orientation
            o.x, o.y, o.z, o.w = (float(v) for v in q)
            self.target_pub.publish(msg)

        def hold(self, pos: np.ndarray, yaw: float) -> None:
            with self.lock:
                self.segment = None
                self.setpoint = (np.asarray(pos, dtype=float).copy(), float(yaw))
            self._publish_setpoint()

        def move(self, seg: Segment) -> None:
            with self.lock:
                self.segment = seg
                self.setpoint = seg.at(time.monotonic())
            self._publish_setpoint()

        def mark(self, name: str) -> None:
            self.phase_pub.publish(self._msgs[0](data=name))
            with self.lock:
                self.err_max = 0.0
                self.yaw_err_max = 0.0

        def send_form(self, q: np.ndarray) -> None:
            msg = self._msgs[2]()
            msg.header.stamp = self.get_clock().now().to_msg()
            msg.name = list(self.names)
            msg.position = [float(v) for v in q]
            self.form_pub.publish(msg)

        def send_object(self, outline: np.ndarray, z: float) -> None:
            msg = self._msgs[3]()
            msg.header.stamp = self.get_clock().now().to_msg()
            msg.header.frame_id = "world"
            P = self._msgs[4]
            msg.polygon.points = [P(x=float(x), y=float(y), z=float(z)) for x, y in outline]
            self.object_pub.publish(msg)

        def set_bool_request(self, value: bool) -> Any:
            return self._msgs[5].Request(data=value)

        def trigger_request(self) -> Any:
            return self._msgs[6].Request()

        def payload_request(self, mass: float, offset: np.ndarray) -> Any:
            (_, _, _, _, _, _, _, SetP, PMsg, PType, PValue) = self._msgs
            req = SetP.Request()
            req.parameters = [
                PMsg(name="payload_mass", value=PValue(type=PType.PARAMETER_DOUBLE,
                                                       double_value=float(mass))),
                PMsg(name="payload_offset", value=PValue(
                    type=PType.PARAMETER_DOUBLE_ARRAY,
                    double_array_value=[float(v) for v in offset])),
            ]
            return req

        def snapshot(self) -> dict[str, Any]:
            with self.lock:
                return {"odom": self.odom, "q": None if self.q is None else self.q.copy(),
                        "cog": None if self.cog is None else self.cog.copy(), "yaw": self.yaw,
                        "setpoint": self.setpoint, "err_max": self.err_max,
                        "yaw_err_max": self.yaw_err_max}

    return MissionNode


# --------------------------------------------------------------------------- mission
class Mission:
    """The mission script (sequential, in the main thread; the node spins in another)."""

    def __init__(self, node: Any, children: Children, config: Config, params: MissionParams,
                 out: Callable[[str], None] = print) -> None:
        from halo_ros.planning.planner import key_forms
        from halo_ros.sim.world import world_config

        self.node = node
        self.children = children
        self.config = config
        self.p = params
        self.print = out
        self.key_forms = key_forms(config)
        sim_values = config.node_params("simulator")
        self.world = world_config(sim_values, config)
        if self.world.obj is None:
            raise ConfigError("demo: the simulator has no object (simulator.object_sample)")
        self.t0 = time.monotonic()
        self.phase_name = ""
        self.phase_t0 = self.t0
        self.phases_done: list[str] = []
        self.completed = False
        self.flying = False  # armed by the mission: a disarm is a failure (failsafe)

    # -------------------------------------------------------------- helpers
    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    def check_children(self) -> None:
        dead = self.children.dead()
        if dead:
            name, code = dead[0]
            raise MissionError(f"node {name} exited (code {code}); see "
                               f"{self.children.children[name].log_path}")
        if self.flying and self.node.armed is False:
            raise MissionError("flight_controller disarmed during the flight (failsafe?); see "
                               f"{self.children.children['flight_controller'].log_path}")

    def wait_until(self, pred: Callable[[], bool], timeout: float, what: str) -> None:
        """Poll ``pred`` every 20 ms until true; MissionError after ``timeout`` s."""
        end = time.monotonic() + timeout
        while not pred():
            self.check_children()
            if time.monotonic() > end:
                raise MissionError(f"{self.phase_name or 'start-up'}: timed out after "
                                   f"{timeout:g} s waiting for {what}")
            time.sleep(0.02)

    def call(self, client: Any, request: Any, timeout: float, what: str) -> Any:
        self.wait_until(client.service_is_ready, timeout, f"the {what} service")
        fut = client.call_async(request)
        self.wait_until(fut.done, timeout, f"the {what} answer")
        res = fut.result()
        if res is None:
            raise MissionError(f"{what}: no answer")
        return res

    def phase(self, name: str) -> None:
        """End the current phase (progress line) and mark the next."""
        self._end_phase()
        self.phase_name = name
        self.phase_t0 = time.monotonic()
        self.node.mark(name)

    def _end_phase(self) -> None:
        if not self.phase_name:
            return
        s = self.node.snapshot()
        self.phases_done.append(self.phase_name)
        self.print(f"[{self.elapsed():6.1f} s] {self.phase_name:<28} "
                   f"{time.monotonic() - self.phase_t0:5.1f} s   max |CoG err| "
                   f"{s['err_max'] * 100:5.1f} cm   max |yaw err| "
                   f"{math.degrees(s['yaw_err_max']):4.1f} deg")

    def hold_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        self.wait_until(lambda: time.monotonic() >= end, seconds + 1.0, "the hold")

    def current(self) -> tuple[np.ndarray, float]:
        """Measured CoG position and yaw."""
        s = self.node.snapshot()
        if s["cog"] is None:
            raise MissionError("no odom / joint_states")
        return s["cog"], s["yaw"]

    def setpoint(self) -> tuple[np.ndarray, float]:
        sp = self.node.snapshot()["setpoint"]
        return (sp[0].copy(), sp[1]) if sp is not None else self.current()

    def move_to(self, pos: np.ndarray, yaw: float, what: str, tol: float = 0.05) -> None:
        """Setpoint along a minimum-jerk segment to (pos, yaw); wait for it and for the CoG
        to be within ``tol`` m."""
        p0, y0 = self.setpoint()
        seg = Segment.plan(time.monotonic(), p0, y0, np.asarray(pos, dtype=float), yaw, self.p)
        self.node.move(seg)
        self.wait_until(lambda: seg.done(time.monotonic()), seg.duration + self.p.phase_timeout,
                        what)
        self.wait_until(lambda: self.position_error() <= tol, self.p.phase_timeout,
                        f"{what} (CoG within {tol * 100:g} cm)")

    def position_error(self) -> float:
        s = self.node.snapshot()
        if s["cog"] is None or s["setpoint"] is None:
            return math.inf
        return float(np.linalg.norm(s["cog"] - s["setpoint"][0]))

    def yaw_error(self) -> float:
        s = self.node.snapshot()
        return abs(wrap_angle(s["yaw"] - s["setpoint"][1])) if s["setpoint"] else math.inf

    def form_error(self, q_goal: np.ndarray) -> float:
        q = self.node.snapshot()["q"]
        return math.inf if q is None else float(np.max(np.abs(q - q_goal)))

    def transform_to(self, q_goal: np.ndarray, what: str) -> None:
        self.node.send_form(q_goal)
        self.wait_until(lambda: self.form_error(q_goal) <= self.p.form_tolerance,
                        self.p.phase_timeout, f"{what} (joints within "
                        f"{self.p.form_tolerance:g} rad)")

    # ---------------------------------------------------------------- run
    def wait_ready(self) -> None:
        n = self.node
        t = self.p.startup_timeout
        self.wait_until(lambda: n.snapshot()["cog"] is not None, t, "odom and joint_states")
        for cli, what in ((n.arm_cli, "flight_controller/arm"),
                          (n.optimize_cli, "form_optimizer/optimize"),
                          (n.grasp_cli, "simulator/grasp"),
                          (n.param_cli, "flight_controller/set_parameters")):
            self.wait_until(cli.service_is_ready, t, what)
        # the recorder and the consumers have subscribed (marks and setpoints are not lost)
        self.wait_until(lambda: n.phase_pub.get_subscription_count() >= 1, t,
                        "the bag recorder (demo/phase)")
        self.wait_until(lambda: n.target_pub.get_subscription_count() >= 2, t,
                        "flight_controller and the recorder on target_pose")
        self.wait_until(lambda: n.form_pub.get_subscription_count() >= 2, t,
                        "transformation_planner and the recorder on target_form")
        self.wait_until(lambda: n.object_pub.get_subscription_count() >= 2, t,
                        "form_optimizer and the recorder on form_optimizer/object")
        self.wait_until(lambda: n.count_publishers("joint_targets") >= 1, t,
                        "transformation_planner (joint_targets)")
        # start-up load (every process importing) stalls the streams: wait until they flow
        self.wait_steady(t)

    def wait_steady(self, timeout: float) -> None:
        """Wait for ``steady_time`` s of odom and joint_states without a gap > ``steady_gap``."""
        n, p = self.node, self.p
        n.steady(0.0)  # reset
        t_ok = [time.monotonic()]

        def steady() -> bool:
            if not n.steady(p.steady_gap):
                t_ok[0] = time.monotonic()
            return time.monotonic() - t_ok[0] >= p.steady_time

        self.wait_until(steady, timeout, f"odom and joint_states without gaps > "
                        f"{p.steady_gap * 1e3:g} ms for {p.steady_time:g} s (machine too busy?)")

    def run(self) -> None:
        n, p = self.node, self.p
        self.print(f"[{self.elapsed():6.1f} s] all nodes up")
        start, yaw0 = self.current()
        start_xy = start[:2].copy()
        ground = start[2]
        # 1. arm, take off, hover
        self.phase(TAKEOFF)
        n.hold(start, yaw0)
        res = self.call(n.arm_cli, n.set_bool_request(True), 10.0, "arm")
        if not res.success:
            raise MissionError(f"arming refused: {res.message}")
        self.wait_until(lambda: n.armed is True, 5.0, "flight_controller/armed")
        self.flying = True
        hover = np.array([start_xy[0], start_xy[1], p.hover_height])
        self.move_to(hover, yaw0, "the take-off")
        self.phase(HOVER)
        self.hold_for(p.settle)
        # 2. key forms while hovering
        for k, (name, q) in enumerate(self.key_forms, start=1):
            self.phase(key_form_phase(name, k, len(self.key_forms)))
            self.transform_to(q, f"key form {name}")
            self.hold_for(p.key_form_hold)
        # 3. the grasp
        self.phase(OPTIMIZE)
        obj = self.world.obj
        t_req = time.monotonic()
        res = self.optimize()
        self.print(f"           form optimizer: {res.message}")
        self.wait_until(lambda: n.form is not None and n.form[0] >= t_req and
                        n.grasp_pose is not None and n.grasp_pose[0] >= t_req, 5.0,
                        "form_optimizer/form and grasp_pose")
        q_grasp = n.form[1]
        _, g_pos, g_yaw = n.grasp_pose
        self.phase(GRASP_FORM)
        self.transform_to(q_grasp, "the grasp form")
        self.hold_for(p.settle)
        z_grasp = self.world.plant.ground_z + obj.height + obj.grasp_height
        self.phase(FLY_TO_OBJECT)
        self.move_to(np.array([g_pos[0], g_pos[1], p.hover_height]), g_yaw, "the flight over "
                     "the object")
        self.hold_for(p.settle)
        self.phase(DESCEND)
        target = np.array([g_pos[0], g_pos[1], z_grasp])
        self.move_to(target, g_yaw, "the descent", tol=p.grasp_position_tolerance)
        self.phase(GRASP)
        self.grasp(target, g_yaw)
        self.phase(LIFT)
        self.move_to(np.array([g_pos[0], g_pos[1], p.hover_height]), g_yaw, "the lift")
        self.hold_for(p.settle)
        self.phase(HOVER_OBJECT)
        self.hold_for(p.object_hover)
        self.phase(PUT_DOWN)
        self.move_to(np.array([g_pos[0], g_pos[1], z_grasp - p.putdown_depth]), g_yaw,
                     "the put-down")
        self.wait_until(lambda: n.object_z is not None and
                        n.object_z <= self.world.plant.ground_z + obj.height + 1e-3,
                        p.phase_timeout, "the object resting on the ground")
        self.set_payload(0.0, np.zeros(3))  # its weight is on the ground now
        self.phase(RELEASE)
        res = self.call(n.grasp_cli, n.set_bool_request(False), 10.0, "simulator/grasp")
        if not res.success:
            raise MissionError(f"release refused: {res.message}")
        self.wait_until(lambda: n.grasped is False, 5.0, "simulator/grasped false")
        self.phase(RETURN)
        z_ret = max(z_grasp, 0.5)
        self.move_to(np.array([g_pos[0], g_pos[1], z_ret]), g_yaw, "the climb")
        self.move_to(np.array([start_xy[0], start_xy[1], z_ret]), yaw0, "the return")
        self.phase(LAND)
        self.land(ground)
        self.phase(DISARM)
        self.flying = False
        res = self.call(n.arm_cli, n.set_bool_request(False), 10.0, "disarm")
        self.wait_until(lambda: n.armed is False, 5.0, "flight_controller/armed false")
        self._end_phase()
        self.completed = True

    def optimize(self) -> Any:
        """Send the object outline (world) and ask for the form; the outline is resent while
        the optimizer has not received it yet (no acknowledgement on a topic)."""
        n, obj = self.node, self.world.obj
        end = time.monotonic() + 10.0
        while True:
            n.send_object(obj.outline, self.world.plant.ground_z + obj.height)
            time.sleep(0.1)
            res = self.call(n.optimize_cli, n.trigger_request(), 30.0, "form_optimizer/optimize")
            if res.success:
                return res
            if "no outline" not in res.message or time.monotonic() > end:
                raise MissionError(f"form optimisation failed: {res.message}")

    def grasp(self, target: np.ndarray, yaw: float) -> None:
        """Wait until the CoG is over the grasp pose, ask the simulator, retry while refused;
        then payload feed-forward on (mass, CoG offset in the CoG frame)."""
        n, p = self.node, self.p
        self.wait_until(lambda: self.position_error() <= p.grasp_position_tolerance and
                        self.yaw_error() <= p.grasp_yaw_tolerance, p.phase_timeout,
                        "the CoG at the grasp pose")
        end = time.monotonic() + p.grasp_retry
        while True:
            res = self.call(n.grasp_cli, n.set_bool_request(True), 10.0, "simulator/grasp")
            if res.success:
                break
            if time.monotonic() > end:
                raise MissionError(f"grasp refused: {res.message}")
            time.sleep(0.1)
        self.print(f"           simulator: {res.message}")
        if p.feed_forward:
            cog, _ = self.current()
            s = n.snapshot()
            R = quat_to_matrix(s["odom"][2] / np.linalg.norm(s["odom"][2]))
            obj_cog = self.object_cog()
            offset = R.T @ np.array([obj_cog[0] - cog[0], obj_cog[1] - cog[1], 0.0])
            offset[2] = 0.0
            self.set_payload(self.world.obj.mass, offset)

    def object_cog(self) -> np.ndarray:
        obj = self.world.obj
        if obj.cog is not None:
            return np.asarray(obj.cog, dtype=float)
        from halo_ros.core.geometry import Polygon

        return Polygon.from_points(obj.outline).centroid

    def set_payload(self, mass: float, offset: np.ndarray) -> None:
        if not self.p.feed_forward and mass > 0.0:
            return
        res = self.call(self.node.param_cli, self.node.payload_request(mass, offset), 10.0,
                        "flight_controller/set_parameters")
        bad = [r.reason for r in res.results if not r.successful]
        if bad:
            raise MissionError(f"payload feed-forward refused: {bad[0]}")

    def land(self, ground: float) -> None:
        n, p = self.node, self.p
        pos, yaw = self.setpoint()
        seg = Segment.plan(time.monotonic(), pos, yaw,
                           np.array([pos[0], pos[1], ground - p.land_depth]), yaw, p)
        n.move(seg)

        def landed() -> bool:
            s = n.snapshot()
            return (seg.done(time.monotonic()) and s["cog"] is not None
                    and s["cog"][2] <= ground + 0.02
                    and float(np.linalg.norm(s["odom"][3])) <= p.landed_speed)

        self.wait_until(landed, seg.duration + p.phase_timeout, "touchdown")
        self.hold_for(0.5)


# ------------------------------------------------------------------------ analysis
def analyse(bag: Path, out_dir: Path, config: Config, params: MissionParams, completed: bool
            ) -> tuple[str, bool]:
    """Bag -> plots in ``out_dir``, the summary text and whether every figure passed."""
    from halo_ros.tools.analysis import (
        error_series,
        format_summary,
        load_flight,
        phase_table,
        plot_flight,
    )

    data = load_flight(bag, config.robot)
    series = error_series(data)
    table = phase_table(data, 0.0, series)
    settled = phase_table(data, params.hover_settle, series)
    plots = plot_flight(data, out_dir, series=series)
    checks = evaluate(table, settled, params, completed)
    text = "\n".join([format_summary(table), "", format_checks(checks), "",
                      *(f"plot: {p}" for p in plots), f"bag: {bag}"])
    return text, all(c.passed for c in checks)


# ------------------------------------------------------------------------------ main
def _raise_interrupted(*_: Any) -> None:
    raise Interrupted()


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="demo", description="HALO in simulation: aerial "
                                 "transformation and shape-adaptive grasping (paper Sec. V).")
    ap.add_argument("-o", "--output", default=None,
                    help="output folder (default ./demo_output/<timestamp>)")
    ap.add_argument("--short", action="store_true",
                    help="shorter holds and hover with the object (for tests)")
    ap.add_argument("--config", default=None, help="halo.yaml (default: the installed one)")
    ap.add_argument("--domain-id", type=int, default=None,
                    help="ROS_DOMAIN_ID of the demo's processes (default: a private one)")
    ap.add_argument("--keep-going", action="store_true",
                    help="analyse the bag even when the mission failed")
    from rclpy.utilities import remove_ros_args

    return ap.parse_args(remove_ros_args(sys.argv if argv is None else ["demo", *argv])[1:])


def main(argv: list[str] | None = None) -> int:
    """Entry point (see the module docstring)."""
    args = parse_args(argv)
    try:
        config = load_config(args.config)
        params = MissionParams.from_dict(dict(config.nodes.get(NAME, {})))
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    if args.short:
        params = params.shortened()
    out = Path(args.output or Path("demo_output") / datetime.now().strftime("%Y%m%d-%H%M%S"))
    if out.exists() and any(out.iterdir()):
        print(f"demo: output folder {out} exists and is not empty", file=sys.stderr)
        return 2
    (out / "logs").mkdir(parents=True, exist_ok=True)
    domain = args.domain_id if args.domain_id is not None else 120 + os.getpid() % 80
    env = ros_env(domain)
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    port = free_udp_port()
    cfg_args = ["-p", f"config_file:={config.path}"] if config.path else []
    children = Children(env, out / "logs")
    old = {s: signal.signal(s, _raise_interrupted) for s in (signal.SIGINT, signal.SIGTERM)}
    code = 2
    node = None
    executor = None
    spin: threading.Thread | None = None
    completed = False
    print(f"demo: output {out}, ROS_DOMAIN_ID {domain}, board link udp 127.0.0.1:{port}"
          + (" (short)" if args.short else ""), flush=True)
    load0 = os.getloadavg()[0]
    os.nice(int(params.background_nice))  # the mission node is not in the control loop
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    context = None
    cpu: dict[str, float] = {}
    cpu0, t_start = time.process_time(), time.monotonic()
    try:
        from halo_ros.nodes.bag_recorder import DEFAULT_TOPICS

        bg = int(params.background_nice)
        children.start("bag_recorder", "halo_ros.nodes.bag_recorder",
                       [*DEFAULT_TOPICS, *EXTRA_TOPICS, "-o", str(out / "bag"), "--ros-args",
                        *cfg_args, "-p", "progress_interval:=0.0"], nice=bg)
        for name in NODES:
            extra = []
            if name == "simulator":
                extra = ["-p", f"mavlink_url:=udpin:127.0.0.1:{port}"]
            elif name == "hardware_bridge":
                extra = ["-p", f"mavlink_url:=udpout:127.0.0.1:{port}", "-p",
                         f"thrust_timeout:={params.bridge_thrust_timeout:g}"]
            elif name == "flight_controller":
                to = f"{params.controller_input_timeout:g}"
                extra = ["-p", f"odom_timeout:={to}", "-p", f"joint_timeout:={to}"]
            elif name == "transformation_planner" and params.planner_speed_fraction > 0.0:
                extra = ["-p", f"speed_fraction:={params.planner_speed_fraction:g}"]
            elif name == "form_optimizer":  # it optimises in the octagon: no joint_states needed
                extra = ["-p", "use_joint_states:=false"]
            children.start(name, f"halo_ros.nodes.{name}", ["--ros-args", *cfg_args, *extra],
                           nice=0 if name in REALTIME else bg)
        (out / "processes.txt").write_text("".join(
            f"{c.name} {c.proc.pid}\n" for c in children.children.values()))
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        node = _node_class()(RobotModel(config.robot), context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        spin = threading.Thread(target=executor.spin, name="demo-spin", daemon=True)
        spin.start()
        mission = Mission(node, children, config, params,
                          out=lambda s: print(s, flush=True))
        try:
            mission.wait_ready()
            mission.run()
            completed = mission.completed
        except MissionError as exc:
            print(f"demo: mission failed: {exc}", file=sys.stderr, flush=True)
            mission.phase_name and mission.node.mark(f"aborted: {mission.phase_name}")
            with contextlib.suppress(Exception):
                node.hold(*mission.current())
        code = 0 if completed else 2
        if completed or args.keep_going:
            time.sleep(0.5)  # the last messages reach the recorder
    except Interrupted:
        print("demo: interrupted, stopping every node", file=sys.stderr, flush=True)
        code = 130
    finally:
        for s, h in old.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the clean-up is not interrupted
        cpu = children.cpu_usage()
        if node is not None:
            cpu["demo"] = 100.0 * (time.process_time() - cpu0) / max(time.monotonic() - t_start,
                                                                      1e-9)
        codes = children.stop_all(first=("bag_recorder",))
        if executor is not None:
            executor.shutdown(timeout_sec=2.0)
        if node is not None:
            node.destroy_node()
        if context is not None:
            context.try_shutdown()
        if spin is not None:
            spin.join(timeout=2.0)
        signal.signal(signal.SIGINT, old.get(signal.SIGINT) or signal.SIG_DFL)
    bad = {k: v for k, v in codes.items() if v not in (0, None)}
    if bad:
        print("demo: nodes exited with " + ", ".join(f"{k}={v}" for k, v in bad.items())
              + f" (logs in {out / 'logs'})", file=sys.stderr)
    if code == 130 or not (completed or args.keep_going):
        return code
    bag = out / "bag"
    try:
        text, passed = analyse(bag, out, config, params, completed)
    except Exception as exc:  # noqa: BLE001 - report any analysis failure, do not hide it
        print(f"demo: analysis of {bag} failed: {exc}", file=sys.stderr)
        return 2
    text += "\ncpu (% of one core): " + ", ".join(f"{k} {v:.0f}" for k, v in cpu.items())
    text += (f"\nload average: {load0:.2f} at the start, {os.getloadavg()[0]:.2f} at the end "
             f"({os.cpu_count()} cores)")
    (out / "summary.txt").write_text(text + "\n")
    print()
    print(text, flush=True)
    if not completed:
        return 2
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())
