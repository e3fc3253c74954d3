"""`ros2 run halo_ros bag_recorder`: record topics into a rosbag2 bag (rosbags, no rosbag2 C++).

Usage: ``bag_recorder [TOPIC ...] [-a] [-o PATH] [-s {mcap,sqlite3}] [--ros-args ...]``

- Topics: the positional names, else the ``topics`` parameter (halo.yaml; default: every topic
  halo_ros publishes or subscribes, plus ``demo/phase`` and ``/clock``). Relative names resolve
  against the node namespace. ``-a`` records every topic in the graph.
- Types and offered QoS come from the graph; a topic is subscribed (raw CDR) once it has a
  publisher, with reliability/durability matching its publishers (transient-local samples are
  recorded too). The graph is polled every ``discovery_interval`` s, so later topics are picked up.
- Output: ``rosbag2_<YYYY_MM_DD-HH_MM_SS>`` in the working directory, or ``-o PATH``; an existing
  path is an error. Timestamps are receive times on the node clock (sim time with use_sim_time).
- SIGINT/SIGTERM: stop subscribing, take what is still queued, close the bag (valid), print the
  summary, exit 0.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from halo_ros.core.config import ConfigError
from halo_ros.nodes.bag_common import StopFlag, message_class, profile_from_spec, spec_from_profile
from halo_ros.nodes.common import (
    OK,
    WARN,
    declare_params,
    diagnostic_array,
    diagnostic_status,
    load_node_config,
)
from halo_ros.tools.bags import (
    STORAGES,
    BagError,
    BagWriter,
    bag_info,
    default_bag_name,
    format_info,
    recording_qos,
)

#: What halo_ros publishes and subscribes (DESIGN.md §2), the demo's phase marks, and /clock.
DEFAULT_TOPICS = [
    "odom", "joint_states", "target_pose", "rotor_thrusts", "wrench_cmd", "target_form",
    "joint_targets", "form_optimizer/object", "form_optimizer/form", "form_optimizer/grasp_pose",
    "form_optimizer/markers", "flight_controller/armed", "diagnostics", "demo/phase", "/clock",
]

DEFAULTS: dict[str, Any] = {
    "topics": DEFAULT_TOPICS,
    "storage": "mcap",
    "discovery_interval": 0.25,
    "qos_depth": 10000,
    "progress_interval": 5.0,
    "diagnostics_period": 1.0,
}
SPECS = {
    "topics": ("topics to record (relative names resolve in the node namespace)", None, None),
    "storage": ("mcap | sqlite3", None, None),
    "discovery_interval": ("s between graph polls for new topics", 0.05, 60.0),
    "qos_depth": ("keep-last depth of each recording subscription", 1, 100000),
    "progress_interval": ("s between progress lines on stdout (0 = none)", 0.0, 3600.0),
    "diagnostics_period": ("s between diagnostics messages (0 = none)", 0.0, 60.0),
}
#: Longest time spent taking queued messages after the stop signal, s.
DRAIN_TIMEOUT = 3.0
#: The drain ends once no message arrived for this long, s.
DRAIN_QUIET = 0.25


def build_parser() -> argparse.ArgumentParser:
    """The command line (ROS arguments are removed before parsing)."""
    ap = argparse.ArgumentParser(
        prog="bag_recorder", description="Record topics into a rosbag2 bag (MCAP or sqlite3).")
    ap.add_argument("topics", nargs="*", help="topics to record (default: the halo_ros topics "
                    "from halo.yaml)")
    ap.add_argument("-a", "--all", action="store_true", help="record every topic in the graph")
    ap.add_argument("-o", "--output", help="bag folder to create (default: "
                    "./rosbag2_<date>-<time>); never overwritten")
    ap.add_argument("-s", "--storage", choices=STORAGES, help="storage plugin (default mcap)")
    ap.add_argument("--discovery-interval", type=float, help="s between graph polls")
    ap.add_argument("--progress-interval", type=float, help="s between progress lines (0 = off)")
    return ap


def parse_args(argv: list[str]) -> argparse.Namespace:
    """Parse the non-ROS arguments of ``argv`` (argv[0] excluded)."""
    return build_parser().parse_args(remove_ros_args(["bag_recorder", *argv])[1:])


class BagRecorder(Node):
    """Subscribes (raw) to the requested topics as they appear and writes every message."""

    def __init__(self, options: argparse.Namespace, output: Path, context: Any = None) -> None:
        super().__init__("bag_recorder", context=context)
        config = load_node_config(self)
        p = declare_params(self, DEFAULTS, config, SPECS)
        self.record_all = bool(options.all)
        names = list(options.topics) or [str(t) for t in p["topics"]]
        self.wanted = sorted({self.resolve_topic_name(n) for n in names})
        storage = options.storage or str(p["storage"])
        if storage not in STORAGES:
            raise ConfigError(f"bag_recorder.storage: must be one of {STORAGES}, got {storage!r}")
        self.qos_depth = int(p["qos_depth"])
        self.output = output
        self.writer = BagWriter(output, storage)
        self.received = 0
        self.skipped: dict[str, str] = {}  # topic -> why it is not recorded
        self._subs: dict[str, Any] = {}
        self._t0 = time.monotonic()
        self._recording = True
        interval = options.discovery_interval or float(p["discovery_interval"])
        progress = (options.progress_interval if options.progress_interval is not None
                    else float(p["progress_interval"]))
        self._timers = [self.create_timer(interval, self.discover)]
        if progress > 0.0:
            self._timers.append(self.create_timer(progress, self.print_progress))
        self._diag_pub = None
        if float(p["diagnostics_period"]) > 0.0:
            self._diag_pub = self.create_publisher(
                DiagnosticArray, "diagnostics", 10)
            self._timers.append(self.create_timer(float(p["diagnostics_period"]),
                                                  self.publish_diagnostics))
        what = "every topic" if self.record_all else ", ".join(self.wanted)
        print(f"[bag_recorder] recording {what} into {output} ({storage})", flush=True)
        self.discover()

    # ------------------------------------------------------------ discovery
    def discover(self) -> None:
        """Subscribe to every wanted topic that now has a publisher."""
        if not self._recording:
            return
        for name, types in self.get_topic_names_and_types():
            if name in self._subs or name in self.skipped:
                continue
            if not self.record_all and name not in self.wanted:
                continue
            self._subscribe(name, types)

    def _subscribe(self, name: str, types: list[str]) -> None:
        infos = self.get_publishers_info_by_topic(name)
        if not infos:
            return  # only subscribers so far: no offered QoS, nothing to record yet
        msgtype = infos[0].topic_type
        if len({i.topic_type for i in infos}) > 1:
            self.get_logger().warning(f"{name}: several types {sorted(types)}; recording "
                                      f"{msgtype}")
        offered = [spec_from_profile(i.qos_profile) for i in infos if i.topic_type == msgtype]
        type_hash = str(infos[0].topic_type_hash)
        try:
            cls = message_class(msgtype)
            self.writer.add_topic(name, msgtype, offered,
                                  type_hash if type_hash.startswith("RIHS01_") else None)
        except (ImportError, AttributeError, ValueError, BagError) as exc:
            self.skipped[name] = f"{msgtype}: {exc}"
            self.get_logger().error(f"not recording {name}: {self.skipped[name]}")
            return
        qos = recording_qos(offered, self.qos_depth)
        self._subs[name] = self.create_subscription(
            cls, name, lambda data, topic=name: self._on_message(topic, data),
            profile_from_spec(qos), raw=True)
        print(f"[bag_recorder] + {name} ({msgtype}, {qos.reliability}, {qos.durability})",
              flush=True)

    def _on_message(self, topic: str, data: bytes) -> None:
        self.writer.write(topic, self.get_clock().now().nanoseconds, data)
        self.received += 1

    # -------------------------------------------------------------- output
    def counts(self) -> dict[str, int]:
        """Messages written per topic."""
        return {n: r.count for n, r in self.writer.topics.items()}

    def print_progress(self) -> None:
        """One progress line on stdout: elapsed time, total, messages per topic."""
        per = "  ".join(f"{n}:{c}" for n, c in sorted(self.counts().items()))
        print(f"[bag_recorder] {time.monotonic() - self._t0:7.1f} s  {self.received:7d} msgs  "
              f"{per}", flush=True)

    def publish_diagnostics(self) -> None:
        """Recorder health: messages, topics, skipped topics."""
        values = {"bag": str(self.output), "messages": self.received,
                  "topics": len(self._subs), "skipped": len(self.skipped)}
        level, text = (WARN, "some topics cannot be recorded") if self.skipped else (
            OK, "recording")
        self._diag_pub.publish(diagnostic_array(self, [diagnostic_status(self, level, text,
                                                                         values)]))

    # ------------------------------------------------------------ shutdown
    def stop_recording(self) -> None:
        """Stop discovering and reporting; subscriptions stay until the queues are drained."""
        self._recording = False
        for t in self._timers:
            self.destroy_timer(t)
        self._timers.clear()

    def close_bag(self) -> None:
        """Destroy the subscriptions and close the bag (idempotent)."""
        for sub in self._subs.values():
            self.destroy_subscription(sub)
        self._subs.clear()
        self.writer.close()


def resolve_output(options: argparse.Namespace) -> Path:
    """The bag folder to create; BagError if it exists."""
    out = Path(options.output) if options.output else Path.cwd() / default_bag_name()
    if out.exists():
        raise BagError(f"{out}: already exists, not overwriting (pick another -o PATH)")
    return out


def main(argv: list[str] | None = None) -> None:
    """Entry point: record until SIGINT/SIGTERM."""
    args = list(sys.argv[1:] if argv is None else argv)
    options = parse_args(args)
    try:
        output = resolve_output(options)
    except BagError as exc:
        print(f"bag_recorder: error: {exc}", file=sys.stderr)
        sys.exit(1)
    sys.exit(run(options, output, args))


def run(options: argparse.Namespace, output: Path, args: list[str]) -> int:
    """Init ROS without its signal handlers, record, drain on the stop signal, close."""
    stop = StopFlag()
    stop.install()
    rclpy.init(args=["bag_recorder", *args], signal_handler_options=SignalHandlerOptions.NO)
    node = None
    code = 0
    try:
        node = BagRecorder(options, output)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while not stop.is_set and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
        node.stop_recording()
        drain(executor, node)
    except ConfigError as exc:
        print(f"bag_recorder: config error: {exc}", file=sys.stderr)
        code = 2
    except BagError as exc:
        print(f"bag_recorder: error: {exc}", file=sys.stderr)
        code = 1
    finally:
        if node is not None:
            node.close_bag()
            code = code or report(node.output)
            node.destroy_node()
        rclpy.try_shutdown()
    return code


def drain(executor: Any, node: Any) -> None:
    """Take the messages still queued in the subscriptions (bounded by DRAIN_TIMEOUT)."""
    end = time.monotonic() + DRAIN_TIMEOUT
    last_count, quiet_since = node.received, time.monotonic()
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.02)
        if node.received != last_count:
            last_count, quiet_since = node.received, time.monotonic()
        elif time.monotonic() - quiet_since > DRAIN_QUIET:
            break


def report(path: Path) -> int:
    """Re-open the closed bag and print its summary; 1 if it does not read back."""
    try:
        info = bag_info(path)
    except BagError as exc:
        print(f"bag_recorder: error: the bag does not read back: {exc}", file=sys.stderr)
        return 1
    print("\n" + format_info(info), flush=True)
    return 0


if __name__ == "__main__":
    main()
