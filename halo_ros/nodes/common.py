"""What every halo_ros node shares: start-up, parameters from halo.yaml, diagnostics, stamps.

Nodes are thin: this module and the message conversions in :mod:`halo_ros.nodes.convert` hold
the ROS plumbing, the core modules hold the behaviour.
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.time import Time

from halo_ros.core.config import Config, ConfigError, load_config
from halo_ros.core.params import ParamSpec, as_values, build, specs
from halo_ros.core.status import Status

OK = DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR
STALE = DiagnosticStatus.STALE

#: Parameters rclpy itself declares or reads (not refused as unknown overrides).
ROS_OWN_PARAMETERS = frozenset({"use_sim_time", "start_type_description_service",
                                "start_parameter_event_publisher"})
ROS_OWN_PREFIXES = ("qos_overrides.",)
#: s one ``spin_once`` of a single-threaded node's executor waits at most before the loop looks
#: at the context again (a shutdown wakes it at once).
SPIN_SLICE = 0.5


def load_node_config(node: Node) -> Config:
    """Declare ``config_file`` (default: the installed halo.yaml), load + validate it, and
    declare the robot block as read-only ``robot.<name>`` parameters (what the node flies with,
    with range and unit for ``ros2 param describe``). The robot comes from the file only: a
    ``robot.*`` override is refused (one node on another robot than the rest is no robot)."""
    path = node.declare_parameter(
        "config_file", "", ParameterDescriptor(description="halo.yaml to read the robot and "
                                               "this node's defaults from ('' = installed copy)")
    ).value
    config = load_config(path or None)
    overrides = getattr(node, "_parameter_overrides", {}) or {}
    robot_overrides = sorted(n for n in overrides if n.startswith("robot."))
    if robot_overrides:
        raise ConfigError(f"{robot_overrides[0]}: the robot is read from config_file "
                          f"(halo.yaml), not from node parameters")
    values = as_values(config.robot)
    for name, spec in specs(type(config.robot)).items():
        d = _descriptor(spec)
        d.read_only = True
        node.declare_parameter(f"robot.{name}", values[name], d)
    return config


def flight_frames(config: Config) -> tuple[str, str]:
    """(world, base) frame names of the flight controller (its ``world_frame`` and
    ``base_frame`` in ``config``): the frames other nodes stamp their setpoints, outlines and
    markers with, so the controller takes them."""
    from halo_ros.core.flight_core import FlightParams

    fc = build(FlightParams, config.node_params("flight_controller"), "flight_controller")
    return fc.world_frame, fc.base_frame


def _descriptor(spec: ParamSpec) -> ParameterDescriptor:
    d = ParameterDescriptor(description=spec.describe(), read_only=not spec.runtime)
    if spec.kind.endswith("[]") and not spec.default:
        d.dynamic_typing = True  # an empty list has no type to infer; the schema checks the kind
    if spec.lo is not None and spec.hi is not None and not spec.kind.endswith("[]"):
        if spec.kind == "int":
            d.integer_range = [IntegerRange(from_value=int(spec.lo), to_value=int(spec.hi),
                                            step=0)]
        elif spec.kind == "float":
            d.floating_point_range = [FloatingPointRange(from_value=float(spec.lo),
                                                         to_value=float(spec.hi), step=0.0)]
    return d


def armed_refusal(specs_: dict[str, ParamSpec], changes: Iterable[str], armed: bool) -> str:
    """Why a run-time change of ``changes`` is refused because the robot is ``armed`` ('' = it
    is not): only fields marked ``while_armed`` may change in flight."""
    if not armed:
        return ""
    critical = sorted(n for n in changes if n in specs_ and not specs_[n].while_armed)
    if not critical:
        return ""
    return f"{', '.join(critical)}: refused while armed (flight-critical; land and disarm first)"


class SchemaParams:
    """A node's ROS parameters declared from one schema dataclass (see halo_ros.core.params).

    Defaults come from the schema, overridden by the node's halo.yaml section, then by
    ``--ros-args``; everything is validated by the schema (a bad value is a one-line
    ConfigError naming ``node.key``). Run-time changes (fields with ``runtime=True``) are
    validated as a whole in the on-set callback (refused with the reason, nothing changed) and
    applied in the post-set callback, which calls ``on_change(new_params)``. With ``armed`` (a
    callable giving the robot's armed state), a change of a field not marked ``while_armed`` is
    refused while armed, with one logged line.
    """

    def __init__(self, node: Node, cls: type, config: Config,
                 on_change: Callable[[Any], None] | None = None,
                 section: str | None = None,
                 armed: Callable[[], bool] | None = None) -> None:
        self.cls = cls
        self.section = section or node.get_name()
        self.specs = specs(cls)
        yaml_params = build(cls, config.node_params(self.section), self.section)
        defaults = as_values(yaml_params)
        for name, spec in self.specs.items():
            try:
                node.declare_parameter(name, defaults[name], _descriptor(spec))
            except Exception as exc:  # rclpy: wrong type or range of a --ros-args override
                raise ConfigError(f"{self.section}.{name}: {exc}") from exc
        self._refuse_unknown_overrides(node)
        self.value = build(cls, {n: node.get_parameter(n).value for n in self.specs},
                           self.section)
        self._on_change = on_change
        self._armed = armed
        self._logger = node.get_logger()
        node.add_on_set_parameters_callback(self._validate)
        node.add_post_set_parameters_callback(self._apply)

    def _refuse_unknown_overrides(self, node: Node) -> None:
        """A ``-p`` / ``--params-file`` value for a parameter the node does not have is refused
        (it would be ignored without a word): ConfigError naming ``node.key``."""
        overrides = getattr(node, "_parameter_overrides", {}) or {}
        unknown = sorted(n for n in overrides
                         if not node.has_parameter(n) and n not in ROS_OWN_PARAMETERS
                         and not n.startswith(ROS_OWN_PREFIXES))
        if not unknown:
            return
        name = unknown[0]
        raise ConfigError(f"{self.section}.{name}: unknown parameter; known: "
                          f"{', '.join(sorted(self.specs))}")

    def _changes(self, params: list[Any]) -> dict[str, Any]:
        return {p.name: p.value for p in params if p.name in self.specs}

    def _validate(self, params: list[Any]) -> SetParametersResult:
        changes = self._changes(params)
        fixed = [n for n in changes if not self.specs[n].runtime]
        if fixed:
            return SetParametersResult(successful=False,
                                       reason=f"{', '.join(fixed)}: fixed at start")
        reason = armed_refusal(self.specs, changes, self._armed is not None and self._armed())
        if reason:
            self._logger.warning(f"parameter change refused: {reason}")
            return SetParametersResult(successful=False, reason=reason)
        try:
            build(self.cls, changes, self.section, base=self.value)
        except ConfigError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _apply(self, params: list[Any]) -> None:
        changes = self._changes(params)
        if not changes:
            return
        self.value = build(self.cls, changes, self.section, base=self.value)
        if self._on_change is not None:
            self._on_change(self.value)


def twins(node: Node) -> list[str]:
    """Other nodes in the graph with ``node``'s name and namespace (fully qualified), one entry
    each: a node that must run once per robot refuses to act while this is not empty."""
    me = (node.get_name(), node.get_namespace())
    n = sum(1 for nn in node.get_node_names_and_namespaces() if tuple(nn) == me)
    return [node.get_fully_qualified_name()] * max(0, n - 1)


def key_values(values: dict[str, Any]) -> list[KeyValue]:
    """Diagnostic key/values, floats with 6 significant digits."""
    out = []
    for k, v in values.items():
        s = f"{v:.6g}" if isinstance(v, float) else str(v)
        out.append(KeyValue(key=str(k), value=s))
    return out


def diagnostic_status(node: Node, level: bytes, message: str, values: dict[str, Any],
                      name: str = "") -> DiagnosticStatus:
    """One DiagnosticStatus named ``<node>: <name>``."""
    return DiagnosticStatus(level=level, name=f"{node.get_name()}: {name or 'status'}",
                            message=message, hardware_id="halo", values=key_values(values))


def diagnostic_array(node: Node, statuses: Iterable[DiagnosticStatus]) -> DiagnosticArray:
    """A stamped DiagnosticArray of ``statuses``."""
    msg = DiagnosticArray()
    msg.header.stamp = node.get_clock().now().to_msg()
    msg.status = list(statuses)
    return msg


def status_array(node: Node, statuses: Iterable[Status]) -> DiagnosticArray:
    """A core's :class:`~halo_ros.core.status.Status` reports as one stamped DiagnosticArray,
    each named ``<node>: <status name>``."""
    return diagnostic_array(node, [diagnostic_status(node, bytes([s.level]), s.message, s.values,
                                                     s.name) for s in statuses])


def node_time(node: Node) -> float:
    """The node clock in s (simulated time under ``use_sim_time``): the ``now`` of its core.
    Read through the node's :func:`clock_reader`, made at the first call."""
    reader = node.__dict__.get("_halo_clock_reader")
    if reader is None:
        reader = node.__dict__["_halo_clock_reader"] = clock_reader(node)
    return reader()


def clock_reader(node: Any) -> Callable[[], float]:
    """A function that reads ``node``'s clock in s, as ``get_clock().now()`` does (the same
    rcl clock, under its lock, ``/clock`` under ``use_sim_time``) without building an rclpy
    ``Time`` for each reading (half of its 6 us, at 1-2 kHz in the controller and the bridge).
    Falls back to ``now()`` on a clock without rclpy's (Jazzy) rcl clock handle."""
    clock = node.get_clock()
    rcl = getattr(clock, "_Clock__clock", None)
    guard = getattr(clock, "handle", None)
    if rcl is None or guard is None or not hasattr(rcl, "get_now"):
        return lambda: clock.now().nanoseconds * 1e-9

    def now() -> float:
        with guard:
            return rcl.get_now().nanoseconds * 1e-9

    return now


def stamp_to_sec(stamp: Any) -> float:
    """builtin_interfaces/Time to seconds."""
    return stamp.sec + stamp.nanosec * 1e-9


def scheduled_call_time(node: Node, timer: Any) -> Time:
    """The due time of the ``timer`` call being served, on the node clock (call it from the
    timer's callback). rcl has already moved the timer to its next due time; a call that came
    late (a loaded machine) or stood for skipped ones is the latest due time, not the time it
    ran. Under ``use_sim_time`` two equal clock readings around the query make it exact while
    /clock moves on; the wall clock moves between any two readings, and one reading after the
    query is late by the few microseconds between them."""
    clock = node.get_clock()
    period = int(timer.timer_period_ns)
    if not getattr(clock, "ros_time_is_active", False):
        until = int(timer.time_until_next_call() or 0)
        now = clock.now()
        return Time(nanoseconds=now.nanoseconds + until - period, clock_type=now.clock_type)
    for _ in range(10):
        before = clock.now()
        until = int(timer.time_until_next_call() or 0)
        after = clock.now()
        if before.nanoseconds == after.nanoseconds:
            break
    return Time(nanoseconds=after.nanoseconds + until - period, clock_type=after.clock_type)


class RosArgsLoader(yaml.SafeLoader):
    """YAML of ``--params-file`` / ``-p`` as rcl reads it: safe, plus the ``!!python/tuple``
    sequence launch_ros writes for every list parameter (``yaml.dump`` of a tuple; rcl ignores
    the tag and reads the sequence)."""


RosArgsLoader.add_constructor("tag:yaml.org,2002:python/tuple",
                              lambda loader, node: loader.construct_sequence(node))


def check_ros_args(argv: Sequence[str]) -> None:
    """Refuse, before rcl sees them, the ``--ros-args`` that rcl would fail on with a traceback:
    a ``--params-file`` that cannot be read, is not YAML or is not ``{node: {ros__parameters:
    {...}}}``, and a ``-p name:=value`` whose value is not YAML. ConfigError (one line)."""
    ros, i = False, 0
    while i < len(argv):
        arg = argv[i]
        if arg == "--ros-args":
            ros = True
        elif arg == "--":
            ros = False
        elif ros and arg == "--params-file" and i + 1 < len(argv):
            i += 1
            _check_params_file(argv[i])
        elif ros and arg in ("-p", "--param") and i + 1 < len(argv):
            i += 1
            name, sep, value = argv[i].partition(":=")
            if not sep:
                raise ConfigError(f"-p {argv[i]}: expected name:=value")
            try:
                yaml.load(value, Loader=RosArgsLoader)
            except yaml.YAMLError as exc:
                raise ConfigError(f"-p {name}: the value is not YAML ({_first_line(exc)})") \
                    from exc
        i += 1


def _first_line(exc: Exception) -> str:
    return " ".join(str(exc).split())[:160]


def _check_params_file(path: str) -> None:
    try:
        with open(path, encoding="utf-8") as f:
            data = yaml.load(f, Loader=RosArgsLoader)
    except OSError as exc:
        raise ConfigError(f"--params-file {path}: cannot read it ({exc.strerror})") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"--params-file {path}: not YAML ({_first_line(exc)})") from exc
    if not isinstance(data, dict) or not all(
            isinstance(v, dict) and isinstance(v.get("ros__parameters"), dict)
            for v in data.values()):
        raise ConfigError(f"--params-file {path}: must map node names to "
                          "{ros__parameters: {name: value}}")


def spin(node: Node, threads: int = 1, stop: Callable[[], bool] = lambda: False) -> None:
    """Run ``node``'s callbacks until its context shuts down or ``stop()`` is true (checked
    between callbacks, at least every :data:`SPIN_SLICE` s).

    ``threads`` > 1: rclpy's MultiThreadedExecutor with that many threads (no node uses it: it
    rebuilds its wait set in Python on every wake-up, a ``/clock`` step included, and its
    ``shutdown`` (rclpy 7.1) returns without waiting for running callbacks, which then fail on
    the destroyed node; a node with a long callback answers it on a thread of its own,
    :mod:`halo_ros.nodes.worker_service`). One thread: rclpy's
    EventsExecutor (:func:`rclpy.experimental.EventsExecutor`), which the middleware wakes per
    ready entity, where the SingleThreadedExecutor rebuilds a wait set of every subscription,
    timer, service and QoS event handler at each wake-up (most of a 200 Hz node's CPU). Timers
    on the ROS clock follow ``/clock`` under ``use_sim_time`` (the executor re-checks them on
    each clock jump). It is spun by ``spin_once(SPIN_SLICE)`` in a loop: its ``spin()`` without
    a timeout (rclpy 7.1, Jazzy) spins on the clock without dispatching, a node then answers no
    further service and fires no timer (test_mission_node.py holds the loop to it). Guard
    conditions are not supported by it (no node creates one).
    """
    if threads > 1:
        executor = MultiThreadedExecutor(num_threads=threads, context=node.context)
        executor.add_node(node)
        try:
            while node.context.ok() and not stop():
                executor.spin_once(timeout_sec=SPIN_SLICE)
        finally:
            executor.shutdown()
        return
    executor = EventsExecutor(context=node.context)
    executor.add_node(node)
    try:
        while node.context.ok() and not stop():
            executor.spin_once(timeout_sec=SPIN_SLICE)
    finally:
        executor.shutdown(timeout_sec=SPIN_SLICE)


def run_node(factory: Callable[..., Node], args: list[str] | None = None,
             threads: int = 1) -> int:
    """Init rclpy, spin the node until Ctrl-C / shutdown, clean up. Returns the exit code.

    SIGINT/SIGTERM are taken by a Python handler of this function, not by rclpy's (rclpy is
    initialised without its signal handlers): a first SIGINT while the node is being built
    raises KeyboardInterrupt there (the build is abandoned); once the node spins, a signal only
    asks the spin loop to end, after the callback running, within :data:`SPIN_SLICE`; then the
    node is destroyed and only then the context shut down. So no callback runs on a shut-down
    context (rclpy's handler shuts it down from its own thread while a callback may be
    publishing: "publisher's context is invalid", logged FATAL by the executor), no
    KeyboardInterrupt is raised inside a callback (logged FATAL with a traceback) nor by a later
    signal in ``destroy_node`` (``ros2 launch`` without a terminal on stdin sends each process a
    SIGINT of its own after the one a Ctrl-C gives the process group: traceback, exit -2). A
    take that fails while rclpy shuts down after a signal is a clean stop, not an error.
    """
    stop_signals: list[int] = []
    spinning = False

    def _record(sig: int, frame: Any) -> None:
        first = not stop_signals
        stop_signals.append(sig)
        if sig == signal.SIGINT and first and not spinning:
            signal.default_int_handler(sig, frame)  # KeyboardInterrupt: abandon the build

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _record)
    argv = args if args is not None else sys.argv
    try:
        check_ros_args(argv)
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        node = factory()
        spinning = True
        spin(node, threads, stop=lambda: bool(stop_signals))
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        if rclpy.ok() and not stop_signals:  # a real error, not a take in flight at shutdown
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0

