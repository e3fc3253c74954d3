"""`ros2 run halo_ros bag_recorder`: record topics into a rosbag2 bag (rosbags, no rosbag2 C++).

Usage: ``bag_recorder [TOPIC ...] [-a] [-o PATH] [-s {mcap,sqlite3}] [--ros-args ...]``

- Topics: the positional names, else the ``topics`` parameter (halo.yaml; default
  ``DEFAULT_TOPICS``: every topic halo_ros publishes or subscribes, and ``/clock``). Relative
  names resolve against the node namespace. ``-a`` records every topic in the graph.
- Types and offered QoS come from the graph; a topic is subscribed (raw CDR) once it has a
  publisher, with reliability/durability matching its publishers (transient-local samples are
  recorded too). The graph is polled every ``discovery_interval`` s, so later topics are picked up.
  The decisions are :class:`halo_ros.tools.bag_logic.RecorderCore`'s.
- Output: ``rosbag2_<YYYY_MM_DD-HH_MM_SS>`` in the working directory, or ``-o PATH``; an existing
  path is an error. Timestamps are receive times on the node clock (sim time with use_sim_time).
- Crash safety: messages reach the disk within ``flush_interval`` s of the node clock (or
  ``chunk_size`` bytes); a ``kill -9`` loses at most that. The killed bag has no metadata.yaml:
  ``halo_bag_recover BAG`` makes it whole.
- SIGINT/SIGTERM: stop subscribing, take what is still queued, close the bag (valid), print the
  summary, exit 0. Exit 1 for a bag error, 2 for a configuration error.
- A write error (disk full, the folder unwritable or gone): recording stops, the bag keeps every
  message up to the last complete write (closed with its index when the disk takes it, else
  left for ``halo_bag_recover``), one line on stderr says why and what was kept, exit 1.
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import rclpy
from rclpy.experimental import EventsExecutor
from rclpy.node import Node

from halo_ros.core.config import ConfigError
from halo_ros.core.params import specs
from halo_ros.nodes import interfaces
from halo_ros.nodes.bag_common import (
    EXIT_BAG_ERROR,
    EXIT_CONFIG_ERROR,
    EXIT_OK,
    StopFlag,
    cli_args,
    message_class,
    profile_from_spec,
    run_node,
    spec_from_profile,
)
from halo_ros.nodes.common import (
    SchemaParams,
    load_node_config,
    node_time,
    status_array,
)
from halo_ros.tools.bag_logic import (
    DEFAULT_TOPICS,
    TICK_PERIOD,
    Publisher,
    RecorderCore,
    RecorderParams,
)
from halo_ros.tools.bags import (
    STORAGES,
    BagError,
    BagWriter,
    bag_info,
    default_bag_name,
    format_info,
)

PARAMS = RecorderParams
__all__ = ["DEFAULT_TOPICS", "PARAMS", "BagRecorder", "main", "run"]
#: Longest time spent taking queued messages after the stop signal, s (wall).
DRAIN_TIMEOUT = 3.0
#: The drain ends once no message arrived for this long, s (wall).
DRAIN_QUIET = 0.25


def build_parser() -> argparse.ArgumentParser:
    """The command line (ROS arguments are removed before parsing)."""
    ap = argparse.ArgumentParser(
        prog="bag_recorder", description="Record topics into a rosbag2 bag (MCAP or sqlite3).",
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=(
            "Input: the topics of the ROS graph (types and QoS as offered).\n"
            "Output: a rosbag2 bag folder (metadata.yaml and one .mcap or .db3 file; receive\n"
            "times on the node clock); a summary line on stdout when it stops.\n\n"
            "Exit codes:\n"
            f"  {EXIT_OK}  stopped (SIGINT/SIGTERM), the bag closed and valid\n"
            f"  {EXIT_BAG_ERROR}  bag error: the output exists, a write failed (what was kept "
            "is on stderr)\n"
            f"  {EXIT_CONFIG_ERROR}  bad command line or configuration\n"))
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
    """Parse the non-ROS arguments of ``argv`` (argv[0] excluded); the intervals are checked
    against their parameters' ranges (a usage error, exit 2, before anything is made)."""
    ap = build_parser()
    opts = ap.parse_args(cli_args("bag_recorder", argv))
    schema = specs(RecorderParams)
    for name in ("discovery_interval", "progress_interval"):
        value = getattr(opts, name)
        if value is not None:
            try:
                schema[name].coerce(value)
            except ConfigError as exc:
                ap.error(f"--{name.replace('_', '-')}: {exc}")
    return opts


class BagRecorder(Node):
    """Polls the graph, subscribes (raw) as the core decides, hands every message to the core."""

    def __init__(self, options: argparse.Namespace, output: Path, context: Any = None) -> None:
        super().__init__("bag_recorder", context=context)
        p: RecorderParams = SchemaParams(self, RecorderParams, load_node_config(self)).value
        if options.progress_interval is not None:
            p = replace(p, progress_interval=max(0.0, options.progress_interval))
        names = list(options.topics) or list(p.topics)
        storage = options.storage or p.storage
        self.output = output
        writer = BagWriter(output, storage, flush_interval=p.flush_interval,
                           chunk_size=p.chunk_size, fsync=p.fsync, compression=p.compression)
        self.core = RecorderCore(p, writer, [self.resolve_topic_name(n) for n in names],
                                 bool(options.all))
        self._subs: dict[str, Any] = {}
        self._recording = True
        self.failure = ""  # a write error (disk full ...): recording stops, exit 1
        interval = options.discovery_interval or p.discovery_interval
        self._timers = [self.create_timer(interval, self.discover),
                        self.create_timer(TICK_PERIOD, self.tick)]
        self._diag_pub = None
        if p.diagnostics_period > 0.0:
            self._diag_pub = interfaces.publisher(self, "diagnostics")
            self._timers.append(self.create_timer(p.diagnostics_period,
                                                  self.publish_diagnostics))
        what = "every topic" if options.all else ", ".join(self.core.wanted)
        print(f"[bag_recorder] recording {what} into {output} ({storage}, flushed every "
              f"{p.flush_interval:g} s)", flush=True)
        self.discover()

    @property
    def writer(self) -> BagWriter:
        return self.core.writer

    @property
    def received(self) -> int:
        return self.core.received

    # ------------------------------------------------------------ discovery
    def discover(self) -> None:
        """Subscribe to every wanted topic that now has a publisher."""
        if not self._recording:
            return
        graph = {}
        for name, _types in self.get_topic_names_and_types():
            if name in self._subs or not self.core.wants(name):
                continue
            graph[name] = [Publisher(i.topic_type, spec_from_profile(i.qos_profile),
                                     str(i.topic_type_hash))
                           for i in self.get_publishers_info_by_topic(name)]
        for plan in self.core.plan(graph):
            if plan.note:
                self.get_logger().warning(f"{plan.name}: {plan.note}")
            try:
                cls = message_class(plan.msgtype)
                self.core.start(plan)
            except (ImportError, AttributeError, ValueError, BagError) as exc:
                if self.writer.failed:  # the disk refused the topic: recording stops
                    self.failure = self.writer.failed
                    return
                self.core.skip(plan.name, f"{plan.msgtype}: {exc}")
                self.get_logger().error(f"not recording {plan.name}: {plan.msgtype}: {exc}")
                continue
            self._subs[plan.name] = self.create_subscription(
                cls, plan.name, lambda data, topic=plan.name: self._on_message(topic, data),
                profile_from_spec(plan.qos), raw=True)
            print(f"[bag_recorder] + {plan.name} ({plan.msgtype}, {plan.qos.reliability}, "
                  f"{plan.qos.durability})", flush=True)

    def _on_message(self, topic: str, data: bytes) -> None:
        if self.failure:
            return
        ns = self.get_clock().now().nanoseconds
        try:
            self.core.on_message(topic, data, ns, ns * 1e-9)
        except BagError as exc:
            self.failure = str(exc)

    def tick(self) -> None:
        """Flush what is due; print a progress line when one is due."""
        if self.failure:
            return
        try:
            line = self.core.tick(node_time(self))
        except BagError as exc:
            self.failure = str(exc)
            return
        if line:
            print(line, flush=True)

    def publish_diagnostics(self) -> None:
        """Recorder health from the core."""
        self._diag_pub.publish(status_array(self, self.core.status()))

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


def resolve_output(options: argparse.Namespace, now: dt.datetime) -> Path:
    """The bag folder to create (default named after ``now``); BagError if it exists."""
    out = Path(options.output) if options.output else Path.cwd() / default_bag_name(now)
    if out.exists():
        raise BagError(f"{out}: already exists, not overwriting (pick another -o PATH)")
    return out


def main(argv: list[str] | None = None) -> None:
    """Entry point: record until SIGINT/SIGTERM."""
    args = list(sys.argv[1:] if argv is None else argv)
    options = parse_args(args)
    try:
        output = resolve_output(options, dt.datetime.now())
    except BagError as exc:
        print(f"bag_recorder: error: {exc}", file=sys.stderr)
        sys.exit(EXIT_BAG_ERROR)
    sys.exit(run(options, output, args))


def run(options: argparse.Namespace, output: Path, args: list[str]) -> int:
    """Record until the stop signal, drain the queues, close the bag and print its summary."""

    def body(node: BagRecorder, stop: StopFlag) -> int:
        executor = EventsExecutor()
        executor.add_node(node)
        while not stop.is_set and rclpy.ok() and not node.failure:
            executor.spin_once(timeout_sec=0.1)
        node.stop_recording()
        if node.failure:
            return EXIT_BAG_ERROR
        drain(executor, node)
        return 0

    def finish(node: BagRecorder | None) -> int:
        if node is None:
            return 0
        try:
            node.close_bag()
        except BagError as exc:
            print(f"bag_recorder: error: {exc}", file=sys.stderr, flush=True)
            return EXIT_BAG_ERROR
        if node.failure:
            print(f"bag_recorder: error: {node.core.failure_line()}", file=sys.stderr,
                  flush=True)
            return EXIT_BAG_ERROR
        return report(node.output)

    return run_node("bag_recorder", args, lambda stop: BagRecorder(options, output), body,
                    finish)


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
        return EXIT_BAG_ERROR
    print("\n" + format_info(info), flush=True)
    return 0


if __name__ == "__main__":
    main()
