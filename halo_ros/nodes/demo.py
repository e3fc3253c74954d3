"""`ros2 run halo_ros demo`: the whole system in simulation, both experiments of the paper (Sec. V).

Usage: ``demo [-o DIR] [--short] [--config YAML] [--sim-time] [--lockstep [--seed N]]
[--servos halo_board|dynamixel] [--link mavlink|serial] [--mocap odom|pose] [--domain-id N]
[--keep-going] [--no-plots]``

DDS demo (default), the same code path as on the robot:

1. Starts the processes of the process graph (:mod:`halo_ros.tools.process_graph`, which
   also gives their parameters, readiness and stop order): ``bag_recorder``, ``simulator``,
   ``hardware_bridge``, ``flight_controller``, ``transformation_planner``, ``form_optimizer``
   (only when ``mission.experiments`` has the grasp) and ``mission``, each as its own process
   (their console-script entry points, so the 200 Hz loops spread over the cores), on a private
   ROS_DOMAIN_ID with localhost-only discovery and a free UDP port for the wire-level board link
   (MAVLink between the bridge and the simulator's emulated boards). Their output goes to
   ``DIR/logs/<name>.log``. Children are in their own session (a Ctrl-C in the terminal reaches
   the demo, which stops them in order) and get SIGTERM if the demo dies.
2. Waits until every node is up, calls ``mission/start`` (retried while it is refused for stale
   streams during start-up) and follows ``mission/phase``, one line per phase, until ``done`` or
   ``aborted``. The mission is the ``mission`` node's (:mod:`halo_ros.planning.mission_core`), its
   object the simulator's (the demo passes the simulator's ``object_*`` to it).
3. Stops every process (bag recorder first, so the bag is closed), analyses the bag with
   :mod:`halo_ros.tools.analysis` (Fig. 12 / Fig. 13 style PNGs, per-phase table) and prints the
   one-screen summary with PASS/FAIL per figure (:mod:`halo_ros.tools.demo_checks`; also written to
   ``DIR/summary.txt``), followed by the simulator's plant/disturbance parameters that differ from
   their defaults and the injected faults (``simulator.fault_*``, each with what the robot did
   after it: :mod:`halo_ros.tools.faults`) (``--config FILE`` flies with that file's). With
   faults configured the bag is analysed even when the mission aborted (exit code 2 still).

``--sim-time``: the same DDS run on simulated time: the simulator publishes ``/clock``
(``publish_clock``, paced at its ``real_time_factor``, waiting for the flight controller and
the bridge: ``sync_lead``) and every other node, the recorder included, runs with
``use_sim_time:=true``; the bag has simulated stamps. On a loaded machine the run is slower than
real time, not different.

``--servos dynamixel``: the joints on a Dynamixel bus instead of the link board: the simulator
serves an emulated Protocol 2.0 bus (``servo_bus: dynamixel``, on a pty ``DIR/dxl``) driven by
its servo plant, the bridge drives it with its ``dynamixel`` servo backend; with
``--lockstep`` the bus runs on the in-process SDK port on simulated time.

``--link serial``: the bridge talks to the emulated link board over the project's serial protocol
(what the reference firmware speaks) on a pty ``DIR/board`` the simulator makes, instead of
MAVLink 2 over UDP.

``--lockstep``: the same mission through the same cores in simulated time, without DDS, as fast as
the CPU allows and deterministic for ``--seed`` (default: ``simulator.seed``)
(:mod:`halo_ros.tools.lockstep`); the bag has simulated stamps, the summary and plots are made
the same way.

``--mocap pose``: the simulator publishes poses only (``mocap_output: pose``,
geometry_msgs/PoseStamped on ``mocap/pose``, as a real mocap driver) and ``mocap_bridge``
estimates the twist (docs/mocap.md); the lock-step run also reports the estimate's error
against the plant's true twist. Default: ``simulator.mocap_output`` (odom).

Output: ``DIR`` (default ``./demo_output/<YYYYmmdd-HHMMSS>``) holds ``bag/``, the PNGs,
``summary.txt``, and for the DDS demo ``processes.txt`` (pid per child) and ``logs/``. Exit code
0 when every figure passes, 1 when one fails, 2 when the mission could not be flown, 130 on
Ctrl-C / SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO


@contextlib.contextmanager
def paused_collector() -> Iterator[None]:
    """No cyclic garbage collection inside, and what was made inside frozen at the exit (out of
    the collector's sight, not scanned by the collection its allocations would trigger next);
    the collector's state is restored. For the set-up and the analysis, whose objects live to
    the end of the process or are few (the figures' cycles, a few MB); the lock-step run
    collects (``Lockstep.run``: it unfreezes them at its end)."""
    collecting = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        gc.freeze()
        if collecting:
            gc.enable()


with paused_collector():  # these imports make long-lived objects only
    from halo_ros.core.config import Config, ConfigError, load_config
    from halo_ros.planning.mission_core import ABORTED, DONE
    from halo_ros.tools import process_graph as graph
    from halo_ros.tools.demo_checks import (
        Settings,
        format_checks,
        judge,
        settings,
    )

if TYPE_CHECKING:
    from halo_ros.tools.analysis import FlightData

NAME = "demo"
#: The demo's processes (:data:`halo_ros.tools.process_graph.GRAPH`), in start order.
NODES = tuple(p.name for p in graph.simulated())


def nodes_for(experiments: tuple[str, ...] | list[str], mocap: str = graph.ODOM
              ) -> tuple[str, ...]:
    """The processes to start for ``experiments`` and the simulator's ``mocap`` output, in
    order (the form optimizer only for grasp, mocap_bridge only for pose)."""
    return tuple(p.name for p in graph.simulated(experiments, mocap))


def services_for(nodes: tuple[str, ...]) -> tuple[str, ...]:
    """The services to wait for when ``nodes`` run."""
    return graph.services(graph.by_name(n) for n in nodes)


def ros_args(params: dict[str, Any]) -> list[str]:
    """``-p name:=value`` for each of ``params``."""
    return [a for k, v in params.items() for a in ("-p", f"{k}:={ros_value(v)}")]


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


# -------------------------------------------------------------------------- settings
def ros_value(v: Any) -> str:
    """A ``-p name:=value`` value (YAML)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(ros_value(x) for x in v) + "]"
    if isinstance(v, str):
        return f"'{v}'"
    return repr(float(v)) if isinstance(v, float) else str(v)


def plant_lines(config: Config) -> list[str]:
    """The simulator's plant/disturbance parameters that differ from their defaults."""
    from halo_ros.sim import world

    values = config.node_params("simulator")
    diff = getattr(world, "plant_differences", None)
    items = list(diff(values)) if diff is not None else []
    if not items:
        return [("simulator plant: as the model (no plant/disturbance parameter differs from its "
                 "default)")]
    out = ["simulator plant/disturbance parameters that differ from their defaults:"]
    for it in items:
        if isinstance(it, str):
            out.append(f"  {it}")
        elif isinstance(it, (tuple, list)) and len(it) >= 3:
            out.append(f"  {it[0]} = {it[1]} (default {it[2]})")
        elif isinstance(it, (tuple, list)) and len(it) == 2:
            out.append(f"  {it[0]} = {it[1]}")
        else:
            out.append(f"  {it}")
    return out


def fault_schedule(config: Config) -> Any:
    """The simulator's injected faults (``simulator.fault_*``) of ``config``."""
    from halo_ros.sim.faults import FaultSchedule

    return FaultSchedule.from_values(config.node_params("simulator"), config.robot.n_links)


def fault_lines(data: Any, config: Config) -> list[str]:
    """The summary's fault section: each injected fault and what the robot did after it (none
    without faults: the ground truth is then not read)."""
    schedule = fault_schedule(config)
    if not schedule:
        return []
    from halo_ros.tools.faults import fault_reports, format_faults

    return format_faults(fault_reports(data, schedule))


# ------------------------------------------------------------------------ analysis
def object_mass(config: Config) -> float:
    """The simulated object's mass, kg (``simulator.object_mass``): the payload's truth."""
    from halo_ros.sim.world import simulator_params

    return simulator_params(config.node_params("simulator")).object_mass


def analyse(bag: Path, out_dir: Path, config: Config, s: Settings, completed: bool,
            plots: bool = True, data: FlightData | None = None) -> tuple[str, bool]:
    """Bag -> plots in ``out_dir`` (unless not ``plots``), the summary text and whether every
    figure passed. ``data``: the bag's flight as :func:`~halo_ros.tools.analysis.load_flight`
    makes it, when the caller has it already (the lock-step's FlightTap)."""
    from halo_ros.tools.analysis import format_summary, load_flight, plot_flight

    if data is None:
        data = load_flight(bag, config.robot)
    table, series, checks = judge(data, s, completed)
    pngs = plot_flight(data, out_dir, series=series,
                       object_mass=object_mass(config)) if plots else []
    faults = fault_lines(data, config)
    text = "\n".join([format_summary(table), "", format_checks(checks), "",
                      *plant_lines(config), *faults, *(f"plot: {p}" for p in pngs),
                      f"bag: {bag}"])
    return text, all(c.passed for c in checks)


def finish(out: Path, bag: Path, config: Config, s: Settings, completed: bool,
           extra: list[str], plots: bool = True, data: FlightData | None = None) -> int:
    """Analyse, print and write the summary; the exit code."""
    try:
        with paused_collector():
            text, passed = analyse(bag, out, config, s, completed, plots, data)
    except Exception as exc:  # noqa: BLE001 - report any analysis failure, do not hide it
        print(f"demo: analysis of {bag} failed: {exc}", file=sys.stderr)
        return 2
    text = "\n".join([text, *extra])
    (out / "summary.txt").write_text(text + "\n")
    print()
    print(text, flush=True)
    if not completed:
        return 2
    return 0 if passed else 1


# ------------------------------------------------------------------------ lock-step
def run_lockstep(args: argparse.Namespace, config: Config, s: Settings, out: Path) -> int:
    """``demo --lockstep``: the mission on the cores in simulated time."""
    with paused_collector():  # the set-up's objects (modules, cores) live to the end
        from halo_ros.tools.lockstep import FlightTap, Lockstep

        sim: dict[str, Any] = {} if args.seed is None else {"seed": int(args.seed)}
        sim["mocap_output"] = mocap_output(args, config)
        seed = args.seed if args.seed is not None else \
            config.node_params("simulator").get("seed", 0)
        print(f"demo: lock-step, output {out}, seed {seed}" + (" (short)" if args.short else ""),
              flush=True)
        out.mkdir(parents=True, exist_ok=True)
        flight = FlightTap(config.robot)  # what the analysis would read back from the bag
        run = Lockstep(config, s.mission, bag=out / "bag", sim_values=sim,
                       out=lambda line: print(line, flush=True), servos=args.servos, tap=flight)
    res = run.run()
    with paused_collector():  # the rest: the flight's arrays, the analysis
        print(f"demo: mission {res.result}", flush=True)
        extra = [(f"lock-step: {res.sim_time:.1f} s simulated in {res.wall_time:.1f} s "
                  f"({res.wall_time / max(res.sim_time, 1e-9):.3f} of real time; cpu "
                  f"{res.cpu_time:.1f} s), seed {seed}, servos {args.servos}")]
        if res.mocap:
            m = res.mocap
            extra.append(f"mocap_bridge twist vs the plant's (armed, {m['samples']:.0f} samples): "
                         f"velocity rms {m['velocity_rms']:.4f} m/s, max {m['velocity_max']:.3f}; "
                         f"angular rms {m['angular_rms']:.4f} rad/s, max {m['angular_max']:.3f}")
        if not (res.completed or args.keep_going or fault_schedule(config)):
            print(f"demo: mission failed: {res.result}", file=sys.stderr)
            return 2
        return finish(out, out / "bag", config, s, res.completed, extra, not args.no_plots,
                      flight.flight(source=str(out / "bag")))


# ----------------------------------------------------------------------- DDS demo
def _demo_node(context: Any, services: tuple[str, ...]) -> Any:
    """The demo's own node: mission/start client, mission/phase follower, probes of
    ``services``."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.node import Node
    from std_srvs.srv import Trigger

    from halo_ros.nodes import interfaces as itf

    class DemoNode(Node):
        def __init__(self) -> None:
            super().__init__(NAME, context=context)
            self.phases: list[tuple[float, str]] = []
            self.lock = threading.Lock()
            itf.subscription(self, "mission/phase", self._on_phase)
            self.start_cli = itf.client(self, "mission/start")
            self.probes = {name: (self.create_client(SetParameters, name)
                                  if name.endswith("set_parameters") else itf.client(self, name))
                           for name in services if name != "mission/start"}
            self.trigger = Trigger

        def _on_phase(self, msg: Any) -> None:
            with self.lock:
                self.phases.append((time.monotonic(), str(msg.data)))

        def take_phases(self) -> list[tuple[float, str]]:
            with self.lock:
                out, self.phases = self.phases, []
            return out

    return DemoNode()


class Flight:
    """Start the mission over DDS and follow it (main thread; the node spins in another)."""

    def __init__(self, node: Any, children: Children, s: Settings,
                 out: Callable[[str], None]) -> None:
        self.node, self.children, self.s, self.print = node, children, s, out
        self.t0 = time.monotonic()
        self.completed = False
        self.last = ""

    def check_children(self) -> None:
        dead = self.children.dead()
        if dead:
            name, code = dead[0]
            raise MissionError(f"node {name} exited (code {code}); see "
                               f"{self.children.children[name].log_path}")

    def wait_until(self, pred: Callable[[], bool], timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        while not pred():
            self.check_children()
            if time.monotonic() > end:
                raise MissionError(f"timed out after {timeout:g} s waiting for {what}")
            time.sleep(0.05)

    def wait_ready(self) -> None:
        n, t = self.node, self.s.demo.startup_timeout
        self.wait_until(n.start_cli.service_is_ready, t, "mission/start")
        for name, cli in n.probes.items():
            self.wait_until(cli.service_is_ready, t, name)
        started = tuple(self.children.children)
        for r in graph.READY:  # the recorder and the consumers have subscribed, ...
            count = r.count(started)
            counter = n.count_subscribers if r.kind == graph.SUBSCRIBERS else n.count_publishers
            self.wait_until(lambda r=r, count=count, counter=counter: counter(r.topic) >= count,
                            t, f"{count} {r.kind} on {r.topic} "
                            f"({', '.join(b for b in r.by if b in {*started, NAME})})")
        self.print(f"[{time.monotonic() - self.t0:6.1f} s] all nodes up")

    def start(self) -> None:
        """mission/start, retried while it is refused for streams that do not flow yet."""
        n = self.node
        end = time.monotonic() + self.s.demo.startup_timeout
        while True:
            fut = n.start_cli.call_async(n.trigger.Request())
            self.wait_until(fut.done, 30.0, "the mission/start answer")
            res = fut.result()
            if res.success:
                self.print(f"[{time.monotonic() - self.t0:6.1f} s] mission/start: "
                           f"{res.message}")
                return
            if "stale" not in res.message or time.monotonic() > end:
                raise MissionError(f"mission/start: {res.message}")
            time.sleep(0.5)

    def follow(self) -> None:
        """Print each phase until ``done`` or ``aborted``."""
        while True:
            for t, name in self.node.take_phases():
                self.last = name
                self.print(f"[{t - self.t0:6.1f} s] {name}")
                if name == DONE:
                    self.completed = True
                    return
                if name.startswith(ABORTED):
                    raise MissionError(f"the mission ended in {name!r} (see "
                                       f"{self.children.children['mission'].log_path})")
            self.check_children()
            time.sleep(0.05)


def _raise_interrupted(*_: Any) -> None:
    raise Interrupted()


def mocap_output(args: argparse.Namespace, config: Config) -> str:
    """The simulator's mocap output: ``--mocap``, else ``simulator.mocap_output``."""
    if args.mocap:
        return str(args.mocap)
    from halo_ros.sim.world import simulator_params

    return simulator_params(config.node_params("simulator")).mocap_output


def run_dds(args: argparse.Namespace, config: Config, s: Settings, out: Path) -> int:
    """The DDS demo (see the module docstring)."""
    (out / "logs").mkdir(parents=True, exist_ok=True)
    domain = args.domain_id if args.domain_id is not None else 120 + os.getpid() % 80
    env = ros_env(domain)
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    port = free_udp_port()
    cfg_args = ["-p", f"config_file:={config.path}"] if config.path else []
    children = Children(env, out / "logs")
    old = {sig: signal.signal(sig, _raise_interrupted) for sig in (signal.SIGINT, signal.SIGTERM)}
    code = 2
    node = executor = context = None
    spin: threading.Thread | None = None
    completed = False
    link = f"udp 127.0.0.1:{port}" if args.link == "mavlink" else f"serial {out / 'board'}"
    print(f"demo: output {out}, ROS_DOMAIN_ID {domain}, board link {link}"
          + (f", Dynamixel bus {out / 'dxl'}" if args.servos == "dynamixel" else "")
          + (" (short)" if args.short else ""), flush=True)
    load0 = os.getloadavg()[0]
    d = s.demo
    os.nice(int(d.background_nice))  # the demo node is not in the control loop
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    cpu: dict[str, float] = {}
    cpu0, t_start = time.process_time(), time.monotonic()
    codes: dict[str, int | None] = {}
    try:
        mocap = mocap_output(args, config)
        mode = graph.Mode(simulated=True, sim_time=args.sim_time, demo=d,
                          mission_values=s.mission_overrides,
                          runtime={"port": port, "bag": out / "bag", "mocap": mocap,
                                   "servo_port": str((out / "dxl").absolute()),
                                   "board_port": str((out / "board").absolute())},
                          servos=args.servos, link=args.link)
        processes = graph.simulated(s.mission.experiments, mocap)
        for p in processes:
            children.start(p.name, f"halo_ros.nodes.{p.executable}",
                           [*graph.arguments(p, mode), "--ros-args", *cfg_args,
                            *ros_args(graph.parameters(p, mode))],
                           nice=0 if p.realtime else int(d.background_nice))
        (out / "processes.txt").write_text("".join(
            f"{c.name} {c.proc.pid}\n" for c in children.children.values()))
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        node = _demo_node(context, graph.services(processes))
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        spin = threading.Thread(target=executor.spin, name="demo-spin", daemon=True)
        spin.start()
        flight = Flight(node, children, s, out=lambda line: print(line, flush=True))
        try:
            flight.wait_ready()
            flight.start()
            flight.follow()
            completed = flight.completed
        except MissionError as exc:
            print(f"demo: mission failed: {exc}", file=sys.stderr, flush=True)
        code = 0 if completed else 2
        if completed or args.keep_going or fault_schedule(config):
            time.sleep(0.5)  # the last messages reach the recorder
    except Interrupted:
        print("demo: interrupted, stopping every node", file=sys.stderr, flush=True)
        code = 130
    finally:
        for sig, h in old.items():
            signal.signal(sig, h if h is not None else signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the clean-up is not interrupted
        cpu = children.cpu_usage()
        if node is not None:
            cpu["demo"] = 100.0 * (time.process_time() - cpu0) / max(time.monotonic() - t_start,
                                                                      1e-9)
        codes = children.stop_all(first=tuple(p.name for p in graph.GRAPH if p.stop_first))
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
    if code == 130 or not (completed or args.keep_going or fault_schedule(config)):
        return code
    extra = ["cpu (% of one core): " + ", ".join(f"{k} {v:.0f}" for k, v in cpu.items()),
             (f"load average: {load0:.2f} at the start, {os.getloadavg()[0]:.2f} at the end "
              f"({os.cpu_count()} cores)")]
    return finish(out, out / "bag", config, s, completed, extra, not args.no_plots)


# ------------------------------------------------------------------------------ main
HELP = """\
Input: the robot, the mission and the simulator from --config (halo.yaml, default the
installed one).
Output, in the output folder: bag/ (rosbag2, MCAP), the PNG plots (flight.png, hover_object.png,
thrusts.png, top_view.png, form_metrics.png, payload.png, thrust_fraction.png), summary.txt
(the per-phase table and PASS/FAIL per figure, also printed); over DDS also processes.txt
(pid per node) and logs/<node>.log.

Exit codes:
  0    every figure passes
  1    a figure fails
  2    the mission could not be flown (or bad config, or the output folder is not empty)
  130  interrupted (Ctrl-C / SIGTERM)
"""


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="demo", description="HALO in simulation: aerial "
                                 "transformation and shape-adaptive grasping (paper Sec. V).",
                                 epilog=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-o", "--output", default=None,
                    help="output folder (default ./demo_output/<timestamp>)")
    ap.add_argument("--short", action="store_true",
                    help="shorter holds and hover with the object (for tests)")
    ap.add_argument("--config", default=None, help="halo.yaml (default: the installed one)")
    ap.add_argument("--sim-time", action="store_true",
                    help="DDS run on simulated time: the simulator publishes /clock "
                    "(publish_clock) and every other node runs with use_sim_time:=true")
    ap.add_argument("--lockstep", action="store_true",
                    help="fly the mission on the cores in simulated time, without DDS")
    ap.add_argument("--servos", choices=tuple(graph.SERVO_OPTIONS), default="halo_board",
                    help="who serves the joints: halo_board (the emulated link board) or "
                    "dynamixel (an emulated Dynamixel bus behind the bridge's Dynamixel "
                    "backend: a pty in the DDS demo, the in-process SDK port in --lockstep)")
    ap.add_argument("--link", choices=tuple(graph.LINK_OPTIONS), default="mavlink",
                    help="the bridge's link to the emulated link board in the DDS run: "
                    "mavlink (MAVLink 2 over UDP) or serial (the reference firmware's serial "
                    "protocol on a pty DIR/board); the lock-step run always uses serial")
    ap.add_argument("--seed", type=int, default=None,
                    help="simulator noise seed (default: simulator.seed)")
    ap.add_argument("--mocap", choices=(graph.ODOM, graph.POSE), default=None,
                    help="the simulator's mocap output: odom (Odometry with twist) or pose "
                    "(PoseStamped only, mocap_bridge estimates the twist); default "
                    "simulator.mocap_output")
    ap.add_argument("--domain-id", type=int, default=None,
                    help="ROS_DOMAIN_ID of the demo's processes (default: a private one)")
    ap.add_argument("--keep-going", action="store_true",
                    help="analyse the bag even when the mission failed")
    ap.add_argument("--no-plots", action="store_true",
                    help="write no PNGs (the summary and the bag only; for tests)")
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--ros-args" in argv:  # `ros2 run` may append ROS arguments: not ours
        argv = argv[:argv.index("--ros-args")]
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Entry point (see the module docstring)."""
    args = parse_args(argv)
    try:
        with paused_collector():
            config = load_config(args.config)
            s = settings(config, args.short)
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.output or Path("demo_output") / datetime.now().strftime("%Y%m%d-%H%M%S"))
    if out.exists() and any(out.iterdir()):
        print(f"demo: output folder {out} exists and is not empty", file=sys.stderr)
        return 2
    if args.lockstep:
        try:
            return run_lockstep(args, config, s, out)
        except KeyboardInterrupt:
            print("demo: interrupted", file=sys.stderr)
            return 130
    return run_dds(args, config, s, out)


if __name__ == "__main__":
    sys.exit(main())
