"""`ros2 run halo_ros bag_player <bag>`: replay a rosbag2 bag (rosbags, no rosbag2 C++).

Usage: ``bag_player BAG [--rate R] [--start-offset S] [--topics T ...] [--loop] [--clock [HZ]]
[--delay S] [--wait-for-subscribers [T ...]] [--recover] [--ros-args ...]``

- Publishes the recorded serialized bytes unchanged, with the original spacing between messages
  divided by ``--rate``, starting ``--start-offset`` s into the bag, after ``--delay`` s (time for
  subscribers to match; default from halo.yaml). Discovery between processes can take over a
  second: ``--wait-for-subscribers`` waits until the given topics have a matched subscriber.
  The timeline is :class:`halo_ros.tools.bag_logic.Playback`'s, paced by the wall clock.
- QoS per topic from the recorded offered profiles (transient-local stays transient-local, see
  :func:`halo_ros.tools.bags.playback_qos`), keep-last ``qos_depth``.
- ``--clock [HZ]`` publishes rosgraph_msgs/Clock on ``/clock`` with the bag time at HZ (default
  ``clock_rate``), and then skips a recorded ``/clock``.
- Topic names are the recorded (absolute) names; remap with ``--ros-args -r /odom:=/other``.
- A damaged bag (chunks failing their CRC) is played without the damaged parts, the loss is
  reported on stderr, and the exit code is 3. An unfinished bag (recorder killed) is refused
  with the recovery command; ``--recover`` recovers it first (``halo_bag_recover``).
- Never into a live robot: robot inputs and commands (``odom``, ``joint_states``, ``imu``,
  ``rotor_thrusts``, ``flight_controller/armed``, ``joint_targets``, ``grippers/*``, under any
  namespace) are not published while the graph has another publisher of the same (remapped)
  topic or an armed flight controller in that namespace
  (:func:`halo_ros.tools.bag_logic.replay_refusal`). The arm state is each publisher's own
  (latched) ``<namespace>/flight_controller/armed``, followed from start-up by GID
  (:mod:`halo_ros.nodes.sender`; not remapped); a publisher whose state has not arrived within
  ``ARM_STATE_WAIT`` s counts as armed, and the first message waits (at most that long) for
  every publisher's state. Checked after ``--delay`` (and no sooner than ``discovery_wait`` s
  after start-up, the time discovery has to show the graph) before the first message and every
  ``GUARD_PERIOD`` s while playing; a refusal is one line on stderr and exit 4 (what was
  published before a late-discovered publisher stays published). Remapped where nothing
  publishes them and nothing is armed (``-r /odom:=/replay/odom``), they are played.
- Exit 0 when done (or on SIGINT/SIGTERM), 1 for an unreadable bag or bad topic list, 2 for bad
  arguments or configuration, 3 when messages of the bag were lost to damage, 4 when refused
  (live graph). ``--help`` prints usage without starting ROS.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any

from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import QoSProfile

from halo_ros.nodes import interfaces as itf
from halo_ros.nodes.bag_common import (
    EXIT_BAG_ERROR,
    EXIT_CONFIG_ERROR,
    EXIT_DATA_LOST,
    EXIT_OK,
    EXIT_REFUSED,
    StopFlag,
    cli_args,
    message_class,
    profile_from_spec,
    run_node,
)
from halo_ros.nodes.common import SchemaParams, load_node_config
from halo_ros.nodes.sender import SenderSubscription
from halo_ros.tools.bag_logic import (
    Playback,
    PlayerParams,
    live_namespace,
    publisher_qos,
    replay_refusal,
)
from halo_ros.tools.bag_logic import select_topics as _select
from halo_ros.tools.bags import BagError, BagInfo, BagReader, recover_bag, type_definition

PARAMS = PlayerParams
CLOCK_TOPIC = "/clock"
#: s (wall) between looks at the graph while playing (the live-graph guard).
GUARD_PERIOD = 0.25
#: s (wall) a publisher of flight_controller/armed has to deliver its latched arm state before
#: the guard counts it as armed.
ARM_STATE_WAIT = 2.0
#: Arm messages the guard's subscription keeps: every publisher's latched state, even when
#: several arrive at once.
ARM_STATE_HISTORY = 16
ARMED = itf.TOPICS["flight_controller/armed"]


def build_parser() -> argparse.ArgumentParser:
    """The command line (ROS arguments are removed before parsing)."""
    ap = argparse.ArgumentParser(
        prog="bag_player", description="Replay a rosbag2 bag with its original timing.",
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=(
            "Input: a rosbag2 bag (folder with metadata.yaml, or its .mcap / .db3 file).\n"
            "Output: the recorded messages published on their recorded topics and QoS;\n"
            "with --clock, rosgraph_msgs/Clock on /clock.\n\n"
            "Exit codes:\n"
            f"  {EXIT_OK}  done (or stopped by SIGINT/SIGTERM)\n"
            f"  {EXIT_BAG_ERROR}  unreadable or unfinished bag, bad topic list\n"
            f"  {EXIT_CONFIG_ERROR}  bad command line or configuration\n"
            f"  {EXIT_DATA_LOST}  played, but messages of the bag were lost to damage\n"
            f"  {EXIT_REFUSED}  refused: robot topics would be published into a live graph\n"))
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
    ap.add_argument("--allow-commands", action="store_true",
                    help="also replay the topics that command a robot (armed, rotor_thrusts, "
                    "joint_targets, target_pose, target_form, grippers/command); without it they "
                    "are only replayed when named in --topics")
    ap.add_argument("--recover", action="store_true",
                    help="first make an unfinished bag (recorder killed) whole, as "
                    "halo_bag_recover does; a complete bag is left as it is")
    return ap


def parse_args(argv: list[str]) -> argparse.Namespace:
    """Parse the non-ROS arguments of ``argv`` (argv[0] excluded); checks the numbers."""
    ap = build_parser()
    opts = ap.parse_args(cli_args("bag_player", argv))
    if opts.rate is not None and not (math.isfinite(opts.rate) and opts.rate > 0.0):
        ap.error(f"--rate must be a finite number > 0, got {opts.rate}")
    for name, v in (("--start-offset", opts.start_offset), ("--delay", opts.delay)):
        if v is not None and not (math.isfinite(v) and v >= 0.0):
            ap.error(f"{name} must be a finite number >= 0, got {v}")
    if opts.clock and not (math.isfinite(opts.clock) and opts.clock > 0.0):
        ap.error(f"--clock must be a finite rate > 0 Hz, got {opts.clock}")
    return opts


def select_topics(info: BagInfo, wanted: list[str] | None,
                  allow_commands: bool = False) -> list[str]:
    """The bag topics to replay; relative names match ``/name``. BagError for unknown ones."""
    try:
        return _select(info, wanted, allow_commands)
    except ValueError as exc:
        raise BagError(str(exc)) from None


class BagPlayer(Node):
    """Publishers for the replayed topics; paces the core's timeline on the wall clock."""

    def __init__(self, options: argparse.Namespace, reader: BagReader,
                 stop: StopFlag | None = None, context: Any = None) -> None:
        super().__init__("bag_player", context=context)
        self._started = time.monotonic()
        p: PlayerParams = SchemaParams(self, PlayerParams, load_node_config(self)).value
        self.reader = reader
        self.info = reader.info
        self.stop = stop or StopFlag()
        self.rate = float(options.rate if options.rate is not None else p.rate)
        self.delay = float(options.delay if options.delay is not None else p.start_delay)
        self.loop = bool(options.loop)
        self.ack_timeout = p.ack_timeout
        self.wait_timeout = p.wait_timeout
        self.discovery_wait = p.discovery_wait
        self.wait_for = None if options.wait_for_subscribers is None else select_topics(
            self.info, options.wait_for_subscribers)
        self.start_ns = self.info.start_ns + round(options.start_offset * 1e9)
        self.clock_hz = None
        if options.clock is not None:
            self.clock_hz = float(options.clock or p.clock_rate)
        topics = select_topics(self.info, options.topics, options.allow_commands)
        held = sorted(set(self.info.topics) - set(topics)) if not options.topics else []
        if held:
            print(f"[bag_player] not replaying robot commands {', '.join(held)} "
                  f"(--allow-commands or --topics to replay them)", flush=True)
        if self.clock_hz is not None and CLOCK_TOPIC in topics:
            topics.remove(CLOCK_TOPIC)
            self.get_logger().info("--clock: not replaying the recorded /clock")
        self._pubs: dict[str, Any] = {}
        for name in topics:
            self._make_publisher(name, p.qos_depth, named=bool(options.topics))
        self.playback = Playback(lambda start: self.reader.messages(self._pubs, start_ns=start),
                                 self.start_ns, self.rate, self.loop)
        self.refused = ""
        self._watch_arm_states()
        self.clock_pub = None
        if self.clock_hz is not None:
            from rosgraph_msgs.msg import Clock

            self._clock_cls = Clock
            self.clock_pub = self.create_publisher(Clock, CLOCK_TOPIC, QoSProfile(depth=1))

    @property
    def published(self) -> dict[str, int]:
        """Messages published per topic (every replayed topic listed)."""
        return {**dict.fromkeys(self._pubs, 0), **self.playback.published}

    def _make_publisher(self, name: str, depth: int, named: bool = False) -> None:
        """A publisher of the bag topic ``name``; a topic without a Python type is left out
        with an error line, or, when named in --topics, refused (BagError)."""
        t = self.info.topics[name]
        try:
            cls = message_class(t.msgtype)
            why = definition_mismatch(t.msgtype, t.type_hash)
        except (ImportError, AttributeError, ValueError) as exc:
            why = f"no Python type {t.msgtype} ({exc})"
        if why:
            if named:
                raise BagError(f"{self.info.path}: cannot replay {name}: {why}")
            self.get_logger().error(f"not replaying {name}: {why}")
            return
        qos = publisher_qos(self.info, name, depth)
        self._pubs[name] = self.create_publisher(cls, name, profile_from_spec(qos))
        print(f"[bag_player] {name} ({t.msgtype}, {t.count} msgs, {qos.reliability}, "
              f"{qos.durability})", flush=True)

    def _watch_arm_states(self) -> None:
        """Subscribe (by GID, from now on) to ``flight_controller/armed`` in every namespace a
        replayed robot input or command goes to, on a node without the command line's remaps
        (the real controller's topic, whatever the replay is remapped to)."""
        self._arm_subs: dict[str, SenderSubscription] = {}
        self._arm_state: dict[str, dict[str, bool]] = {}   # topic -> publisher GID -> armed
        self._unheard: dict[str, float] = {}               # GID -> first seen without a state
        spaces = {live_namespace(p.topic_name) for p in self._pubs.values()} - {None}
        if not spaces:
            self._watch_node = None
            return
        self._watch_node = Node("bag_player_guard", context=self.context,
                                use_global_arguments=False, start_parameter_services=False)
        qos = ARMED.sub_qos()
        qos.depth = ARM_STATE_HISTORY
        for ns in sorted(spaces):  # type: ignore[type-var]
            topic = f"{ns.rstrip('/')}/{ARMED.spec.name}"
            self._arm_subs[topic] = SenderSubscription(self._watch_node, ARMED.type, topic,
                                                       qos, None)
            self._arm_state[topic] = {}

    def _foreign(self, topic: str) -> list[Any]:
        """The graph's publishers of ``topic`` but this node's."""
        me = (self.get_name(), self.get_namespace())
        return [i for i in self.get_publishers_info_by_topic(topic)
                if (i.node_name, i.node_namespace) != me]

    def arm_states(self, now: float) -> tuple[list[str], int]:
        """(namespaces with an armed controller, publishers whose state is still awaited) at
        monotonic ``now``: a publisher silent for ``ARM_STATE_WAIT`` s counts as armed."""
        armed, awaited = [], 0
        for topic, sub in self._arm_subs.items():
            states = self._arm_state[topic]
            while (got := sub.take()) is not None:
                states[got[1]] = bool(got[0].data)
            for i in self._foreign(topic):
                gid = bytes(i.endpoint_gid).hex()
                on = states.get(gid)
                if on is None and now - self._unheard.setdefault(gid, now) < ARM_STATE_WAIT:
                    awaited += 1
                elif on is None or on:
                    armed.append(live_namespace(topic) or "/")
        return armed, awaited

    def graph_refusal(self, wait: bool = False) -> str:
        """The live-graph guard: "" or why the robot inputs / commands about to be replayed
        must not be (see :func:`~halo_ros.tools.bag_logic.replay_refusal`). ``wait``: first
        wait (at most ``ARM_STATE_WAIT`` s) for the arm state of every publisher of it."""
        names = [p.topic_name for p in self._pubs.values()]
        if not any(live_namespace(n) is not None for n in names):
            return ""
        settled = self._started + self.discovery_wait
        while wait and (left := settled - time.monotonic()) > 0.0:
            if self.stop.wait(left):
                return ""
        armed, awaited = self.arm_states(time.monotonic())
        while wait and awaited and not self.stop.wait(0.02):
            armed, awaited = self.arm_states(time.monotonic())
        counts = {n: len(self._foreign(n)) for n in names if live_namespace(n) is not None}
        return replay_refusal(names, counts, armed)

    def _guard(self, first: bool = False) -> bool:
        """False (and ``refused`` set, one line on stderr) when the guard refuses."""
        why = self.graph_refusal(wait=first)
        if why:
            self.refused = why
            print(f"bag_player: {why} (exit {EXIT_REFUSED})", file=sys.stderr, flush=True)
        return not why

    def publish_clock(self, bag_ns: int) -> None:
        """One /clock message with bag time ``bag_ns``."""
        msg = self._clock_cls()
        msg.clock.sec, msg.clock.nanosec = divmod(int(bag_ns), 1_000_000_000)
        self.clock_pub.publish(msg)

    def wait_until(self, deadline: float, t_start: float) -> bool:
        """Wait for monotonic ``deadline`` while ticking /clock; False if stopped."""
        while True:
            now = time.monotonic()
            if self.stop.is_set:
                return False
            if now >= deadline:
                return True
            step = deadline - now
            if self.clock_pub is not None:
                self.publish_clock(self.playback.bag_time_ns(now - t_start))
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

    def play_timeline(self) -> bool:
        """Publish the core's timeline paced on the wall clock; False if interrupted."""
        t_start = time.monotonic()
        if self.clock_pub is not None:
            self.publish_clock(self.start_ns)
        next_guard = t_start + GUARD_PERIOD
        while (due := self.playback.next_due()) is not None:
            while t_start + due > next_guard:
                if not self.wait_until(next_guard, t_start):
                    return False
                if not self._guard():
                    return False
                next_guard += GUARD_PERIOD
            if not self.wait_until(t_start + due, t_start):
                return False
            for msg in self.playback.step(time.monotonic() - t_start):
                if self.clock_pub is not None:
                    self.publish_clock(msg.timestamp_ns)
                self._pubs[msg.topic].publish(msg.data)
        return True

    def play(self) -> None:
        """Wait ``delay``, replay (repeatedly with --loop), wait for reliable acks."""
        if self.wait_for is not None and not self.wait_for_subscribers():
            return
        if self.stop.wait(self.delay):
            return
        if not self._guard(first=True):
            return
        matched = {n: p.get_subscription_count() for n, p in self._pubs.items()}
        print(f"[bag_player] playing at rate {self.rate:g}; matched subscribers: "
              + ", ".join(f"{n} {c}" for n, c in sorted(matched.items())), flush=True)
        if not self.play_timeline():
            return
        if self.ack_timeout > 0.0:
            deadline = time.monotonic() + self.ack_timeout
            for pub in self._pubs.values():
                left = max(0.0, deadline - time.monotonic())
                pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))

    def destroy_node(self) -> None:
        for sub in self._arm_subs.values():
            sub.destroy()
        if self._watch_node is not None:
            self._watch_node.destroy_node()
        super().destroy_node()

    def summary(self) -> str:
        """Messages published per topic."""
        total = sum(self.published.values())
        lines = [f"[bag_player] published {total} messages from {self.info.path}"]
        lines += [f"  {n}  {c}" for n, c in sorted(self.published.items())]
        return "\n".join(lines)


def definition_mismatch(msgtype: str, type_hash: str) -> str:
    """Why bytes recorded with ``type_hash`` (RIHS01) must not be published as the installed
    ``msgtype`` (another version of its definition: a subscriber would decode them wrongly);
    "" when the hashes agree or the bag or the installed type has none to compare."""
    if not type_hash.startswith("RIHS01_"):
        return ""
    try:
        installed = type_definition(msgtype)[1]
    except BagError:
        return ""
    if installed == type_hash:
        return ""
    return (f"recorded with type hash {type_hash}, the installed {msgtype} has {installed} "
            "(another version of its definition)")


def damage_line(info: BagInfo) -> str:
    """The stderr line of a damaged bag."""
    return (f"bag_player: DAMAGED bag {info.path}: {info.damage.describe()}; the rest was "
            f"played (exit {EXIT_DATA_LOST})")


def open_bag(options: argparse.Namespace) -> BagReader:
    """Open the bag (recovering it first with --recover); BagError if it cannot be read."""
    if options.recover:
        print(recover_bag(options.bag).describe(), flush=True)
    return BagReader(options.bag)


def main(argv: list[str] | None = None) -> None:
    """Entry point."""
    args = list(sys.argv[1:] if argv is None else argv)
    options = parse_args(args)
    try:
        reader = open_bag(options)
    except BagError as exc:
        print(f"bag_player: error: {exc}", file=sys.stderr)
        sys.exit(EXIT_BAG_ERROR)
    sys.exit(run(options, reader, args))


def run(options: argparse.Namespace, reader: BagReader, args: list[str]) -> int:
    """Play; one-line errors; exit code (3 when the bag is damaged)."""
    if reader.info.damaged:
        print(damage_line(reader.info).replace("; the rest was played", "; playing the rest"),
              file=sys.stderr, flush=True)

    def body(node: BagPlayer, stop: StopFlag) -> int:
        node.play()
        print(node.summary(), flush=True)
        if node.refused:
            return EXIT_REFUSED
        if reader.info.damaged:
            print(damage_line(reader.info), file=sys.stderr, flush=True)
            return EXIT_DATA_LOST
        return 0

    def finish(_node: BagPlayer | None) -> int:
        reader.close()
        return 0

    return run_node("bag_player", args, lambda stop: BagPlayer(options, reader, stop), body,
                    finish)


if __name__ == "__main__":
    main()
