"""`ros2 run halo_ros bag_player <bag>`: replay a rosbag2 bag (rosbags, no rosbag2 C++).

Usage: ``bag_player BAG [--rate R] [--start-offset S] [--topics T ...] [--loop] [--clock [HZ]]
[--delay S] [--wait-for-subscribers [T ...]] [--ros-args ...]``

- Publishes the recorded serialized bytes unchanged, with the original spacing between messages
  divided by ``--rate``, starting ``--start-offset`` s into the bag, after ``--delay`` s (time for
  subscribers to match; default from halo.yaml). Discovery between processes can take over a
  second: ``--wait-for-subscribers`` waits until the given topics have a matched subscriber.
- QoS per topic from the recorded offered profiles (transient-local stays transient-local, see
  :func:`halo_ros.tools.bags.playback_qos`), keep-last ``qos_depth``.
- ``--clock [HZ]`` publishes rosgraph_msgs/Clock on ``/clock`` with the bag time at HZ (default
  ``clock_rate``), and then skips a recorded ``/clock``.
- Topic names are the recorded (absolute) names; remap with ``--ros-args -r /odom:=/other``.
- Exit 0 when done (or on SIGINT/SIGTERM), 1 for an unreadable bag or bad topic list, 2 for bad
  arguments. ``--help`` prints usage without starting ROS.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from halo_ros.core.config import ConfigError
from halo_ros.nodes.bag_common import StopFlag, message_class, profile_from_spec
from halo_ros.nodes.common import declare_params, load_node_config
from halo_ros.tools.bags import BagError, BagInfo, BagReader, Timeline, playback_qos

DEFAULTS: dict[str, Any] = {
    "rate": 1.0,
    "start_delay": 0.5,
    "clock_rate": 100.0,
    "qos_depth": 100,
    "ack_timeout": 2.0,
    "wait_timeout": 30.0,
}
SPECS = {
    "rate": ("playback speed factor (2 = twice as fast)", 1e-3, 1e3),
    "start_delay": ("s to wait after creating the publishers before the first message", 0.0,
                    60.0),
    "clock_rate": ("Hz of /clock with --clock", 1.0, 10000.0),
    "qos_depth": ("keep-last depth of each replay publisher", 1, 100000),
    "ack_timeout": ("s to wait at the end for reliable subscribers to acknowledge", 0.0, 60.0),
    "wait_timeout": ("s --wait-for-subscribers waits at most", 0.0, 3600.0),
}
CLOCK_TOPIC = "/clock"


def build_parser() -> argparse.ArgumentParser:
    """The command line (ROS arguments are removed before parsing)."""
    ap = argparse.ArgumentParser(prog="bag_player",
                                 description="Replay a rosbag2 bag with its original timing.")
    ap.add_argument("bag", help="bag folder (or a single .mcap / .db3 file)")
    ap.add_argument("-r", "--rate", type=float, help="speed factor (default 1)")
    ap.add_argument("--start-offset", type=float, default=0.0,
                    help="start this many s after the first message")
    ap.add_argument("--topics", nargs="+", help="replay only these topics")
    ap.add_argument("-l", "--loop", action="store_true", help="replay until interrupted")
    ap.add_argument("--clock", nargs="?", type=float, const=0.0, default=None, metavar="HZ",
                    help="publish /clock with the bag time (HZ default: clock_rate)")
    ap.add_argument("-d", "--delay", type=float, help="s before the first message")
    ap.add_argument("--wait-for-subscribers", nargs="*", metavar="TOPIC", default=None,
                    help="before playing, wait (up to wait_timeout s) until these topics (none "
                    "given: every replayed topic) have a matched subscriber")
    return ap


def parse_args(argv: list[str]) -> argparse.Namespace:
    """Parse the non-ROS arguments of ``argv`` (argv[0] excluded); checks the numbers."""
    ap = build_parser()
    opts = ap.parse_args(remove_ros_args(["bag_player", *argv])[1:])
    if opts.rate is not None and not opts.rate > 0.0:
        ap.error(f"--rate must be > 0, got {opts.rate}")
    if opts.start_offset < 0.0:
        ap.error(f"--start-offset must be >= 0, got {opts.start_offset}")
    if opts.delay is not None and opts.delay < 0.0:
        ap.error(f"--delay must be >= 0, got {opts.delay}")
    return opts


def select_topics(info: BagInfo, wanted: list[str] | None) -> list[str]:
    """The bag topics to replay; relative names match ``/name``. BagError for unknown ones."""
    if not wanted:
        return sorted(info.topics)
    names = [w if w.startswith("/") else "/" + w for w in wanted]
    missing = [n for n in names if n not in info.topics]
    if missing:
        raise BagError(f"{info.path}: no topic {', '.join(missing)} in the bag (it has "
                       f"{', '.join(sorted(info.topics))})")
    return sorted(set(names))


class BagPlayer(Node):
    """Publishers for the replayed topics and the paced playback loop."""

    def __init__(self, options: argparse.Namespace, reader: BagReader,
                 stop: StopFlag | None = None, context: Any = None) -> None:
        super().__init__("bag_player", context=context)
        p = declare_params(self, DEFAULTS, load_node_config(self), SPECS)
        self.reader = reader
        self.info = reader.info
        self.stop = stop or StopFlag()
        self.rate = float(options.rate if options.rate is not None else p["rate"])
        self.delay = float(options.delay if options.delay is not None else p["start_delay"])
        self.loop = bool(options.loop)
        self.ack_timeout = float(p["ack_timeout"])
        self.wait_timeout = float(p["wait_timeout"])
        self.wait_for = None if options.wait_for_subscribers is None else select_topics(
            self.info, options.wait_for_subscribers)
        self.start_ns = self.info.start_ns + round(options.start_offset * 1e9)
        self.clock_hz = None
        if options.clock is not None:
            self.clock_hz = float(options.clock or p["clock_rate"])
        topics = select_topics(self.info, options.topics)
        if self.clock_hz is not None and CLOCK_TOPIC in topics:
            topics.remove(CLOCK_TOPIC)
            self.get_logger().info("--clock: not replaying the recorded /clock")
        self._pubs: dict[str, Any] = {}
        self.published: dict[str, int] = {}
        for name in topics:
            self._make_publisher(name, int(p["qos_depth"]))
        self.clock_pub = None
        if self.clock_hz is not None:
            from rosgraph_msgs.msg import Clock

            self._clock_cls = Clock
            self.clock_pub = self.create_publisher(Clock, CLOCK_TOPIC, QoSProfile(depth=1))

    def _make_publisher(self, name: str, depth: int) -> None:
        t = self.info.topics[name]
        try:
            cls = message_class(t.msgtype)
        except (ImportError, AttributeError, ValueError) as exc:
            self.get_logger().error(f"not replaying {name}: no Python type {t.msgtype} ({exc})")
            return
        qos = playback_qos(t.qos, depth)
        self._pubs[name] = self.create_publisher(cls, name, profile_from_spec(qos))
        self.published[name] = 0
        print(f"[bag_player] {name} ({t.msgtype}, {t.count} msgs, {qos.reliability}, "
              f"{qos.durability})", flush=True)

    def publish_clock(self, bag_ns: int) -> None:
        """One /clock message with bag time ``bag_ns``."""
        msg = self._clock_cls()
        msg.clock.sec, msg.clock.nanosec = divmod(int(bag_ns), 1_000_000_000)
        self.clock_pub.publish(msg)

    def wait_until(self, deadline: float, timeline: Timeline, t_start: float) -> bool:
        """Wait for monotonic ``deadline`` while ticking /clock; False if stopped."""
        while True:
            now = time.monotonic()
            if self.stop.is_set:
                return False
            if now >= deadline:
                return True
            step = deadline - now
            if self.clock_pub is not None:
                self.publish_clock(timeline.bag_time_ns(now - t_start))
                step = min(step, 1.0 / self.clock_hz)
            if self.stop.wait(step):
                return False

    def wait_for_subscribers(self) -> bool:
        """Wait until every ``wait_for`` topic has a matched subscriber (bounded); False if
        stopped. Discovery between processes can take over a second."""
        topics = [t for t in self.wait_for if t in self._pubs]
        deadline = time.monotonic() + self.wait_timeout
        while any(self._pubs[t].get_subscription_count() == 0 for t in topics):
            if time.monotonic() >= deadline:
                missing = [t for t in topics if self._pubs[t].get_subscription_count() == 0]
                self.get_logger().warning(f"no subscriber on {', '.join(missing)} after "
                                          f"{self.wait_timeout:g} s; playing anyway")
                return True
            if self.stop.wait(0.02):
                return False
        return True

    def play_once(self) -> bool:
        """Replay the selected topics once; False if interrupted."""
        timeline = Timeline(self.start_ns, self.rate)
        t_start = time.monotonic()
        if self.clock_pub is not None:
            self.publish_clock(timeline.start_ns)
        for msg in self.reader.messages(self._pubs, start_ns=self.start_ns):
            if not self.wait_until(t_start + timeline.due_s(msg.timestamp_ns), timeline,
                                   t_start):
                return False
            if self.clock_pub is not None:
                self.publish_clock(msg.timestamp_ns)
            self._pubs[msg.topic].publish(msg.data)
            self.published[msg.topic] += 1
        return True

    def play(self) -> None:
        """Wait ``delay``, replay (repeatedly with --loop), wait for reliable acks."""
        if self.wait_for is not None and not self.wait_for_subscribers():
            return
        if self.stop.wait(self.delay):
            return
        matched = {n: p.get_subscription_count() for n, p in self._pubs.items()}
        print(f"[bag_player] playing at rate {self.rate:g}; matched subscribers: "
              + ", ".join(f"{n} {c}" for n, c in sorted(matched.items())), flush=True)
        while self.play_once() and self.loop:
            pass
        if self.ack_timeout > 0.0:
            deadline = time.monotonic() + self.ack_timeout
            for pub in self._pubs.values():
                left = max(0.0, deadline - time.monotonic())
                pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))

    def summary(self) -> str:
        """Messages published per topic."""
        total = sum(self.published.values())
        lines = [f"[bag_player] published {total} messages from {self.info.path}"]
        lines += [f"  {n}  {c}" for n, c in sorted(self.published.items())]
        return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    """Entry point."""
    args = list(sys.argv[1:] if argv is None else argv)
    options = parse_args(args)
    try:
        reader = BagReader(options.bag)
    except BagError as exc:
        print(f"bag_player: error: {exc}", file=sys.stderr)
        sys.exit(1)
    sys.exit(run(options, reader, args))


def run(options: argparse.Namespace, reader: BagReader, args: list[str]) -> int:
    """Init ROS without its signal handlers and play; one-line errors, exit code."""
    stop = StopFlag()
    stop.install()
    rclpy.init(args=["bag_player", *args], signal_handler_options=SignalHandlerOptions.NO)
    node = None
    code = 0
    try:
        node = BagPlayer(options, reader, stop)
        node.play()
        print(node.summary(), flush=True)
    except ConfigError as exc:
        print(f"bag_player: config error: {exc}", file=sys.stderr)
        code = 2
    except BagError as exc:
        print(f"bag_player: error: {exc}", file=sys.stderr)
        code = 1
    finally:
        reader.close()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    main()
