"""Recorder and player logic without ROS and without a clock: the cores of ``bag_recorder`` and
``bag_player``.

- :class:`RecorderCore`: which topics to record and with which QoS (from the graph the node
  polls), the time-bounded flushes of the bag (``tick(now)``), progress lines, health.
- :func:`replay_refusal`: whether the player may publish into the graph it found (robot
  inputs and commands never go into a graph that has a live publisher of them or an armed
  controller).
- :class:`Playback`: the replay timeline — messages due at ``elapsed`` s after playback started,
  scaled by ``rate``, from a start offset, looped — and what was published.

Times are passed in: ``now`` in s on the node's clock (sim time with use_sim_time), bag stamps in
ns. The nodes only talk to the graph, create subscriptions/publishers and move bytes.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

from halo_ros.core import interface_spec
from halo_ros.core.params import param
from halo_ros.core.status import OK, WARN, Status
from halo_ros.tools.bags import (
    COMPRESSIONS,
    STORAGES,
    BagInfo,
    BagMessage,
    BagWriter,
    QosSpec,
    Timeline,
    playback_qos,
    recording_qos,
)

#: What halo_ros publishes and subscribes (every recordable topic of the interface table,
#: :mod:`halo_ros.core.interface_spec`), ``demo/phase`` (the phase marks older demos publish; the
#: analysis reads them when a bag has no ``mission/phase``), and /clock.
DEFAULT_TOPICS = interface_spec.recorded_topics()
#: Period of the recorder's flush/progress timer (:meth:`RecorderCore.tick`), s (node clock).
TICK_PERIOD = 0.1


@dataclass(frozen=True)
class RecorderParams:
    """Parameters of ``bag_recorder``."""

    topics: tuple[str, ...] = param(
        list(DEFAULT_TOPICS), kind="str[]",
        desc="topics recorded when none are given on the command line (relative names resolve "
             "in the node namespace)")
    storage: str = param("mcap", choices=STORAGES, desc="storage plugin")
    discovery_interval: float = param(0.25, lo=0.05, hi=60.0, unit="s",
                                      desc="time between graph polls for new topics")
    qos_depth: int = param(10000, lo=1, hi=100000,
                           desc="keep-last depth of each recording subscription")
    flush_interval: float = param(
        1.0, lo=0.0, hi=60.0, unit="s",
        desc="longest time a message waits in memory before it is written to disk (what a "
             "crash can lose; 0 = only the chunk_size bound)")
    chunk_size: int = param(1 << 20, lo=4096, hi=1 << 30, unit="B",
                            desc="MCAP chunk / sqlite transaction size that forces a flush")
    fsync: bool = param(True, desc="sync each flush to the disk (survives power loss too)")
    compression: str = param("none", choices=COMPRESSIONS,
                             desc="compression of MCAP chunks (sqlite3: none only); a crash "
                                  "still loses at most flush_interval")
    progress_interval: float = param(5.0, lo=0.0, hi=3600.0, unit="s",
                                     desc="time between progress lines on stdout (0 = none)")
    diagnostics_period: float = param(1.0, lo=0.0, hi=60.0, unit="s",
                                      desc="time between diagnostics messages (0 = none)")


@dataclass(frozen=True)
class PlayerParams:
    """Parameters of ``bag_player``."""

    rate: float = param(1.0, lo=1e-3, hi=1e3, desc="playback speed factor (2 = twice as fast)")
    start_delay: float = param(0.5, lo=0.0, hi=60.0, unit="s",
                               desc="wait after creating the publishers before the first message")
    clock_rate: float = param(100.0, lo=1.0, hi=10000.0, unit="Hz", desc="rate of /clock with "
                              "--clock")
    qos_depth: int = param(100, lo=1, hi=100000, desc="keep-last depth of each replay publisher")
    ack_timeout: float = param(2.0, lo=0.0, hi=60.0, unit="s",
                               desc="wait at the end for reliable subscribers to acknowledge")
    wait_timeout: float = param(30.0, lo=0.0, hi=3600.0, unit="s",
                                desc="longest wait of --wait-for-subscribers")
    discovery_wait: float = param(3.0, lo=0.0, hi=60.0, unit="s",
                                  desc="no robot input or command is published sooner than "
                                       "this after start-up: the time discovery has to show "
                                       "the graph's publishers and armed controllers")


# ------------------------------------------------------------------------ recorder
@dataclass(frozen=True)
class Publisher:
    """One publisher of a topic as the graph reports it."""

    msgtype: str
    qos: QosSpec
    type_hash: str = ""


@dataclass(frozen=True)
class SubscribePlan:
    """A topic to start recording: its type, the publishers' offered QoS, the QoS to use."""

    name: str
    msgtype: str
    offered: tuple[QosSpec, ...]
    qos: QosSpec
    type_hash: str | None
    note: str = ""   # e.g. several types on the topic


class RecorderCore:
    """Decides what to record and keeps the bag flushed; the node wires the graph and bytes.

    ``wanted``: absolute topic names (ignored with ``record_all``). Call :meth:`plan` with the
    graph on each discovery poll, then :meth:`start` (or :meth:`skip`) for each plan;
    :meth:`on_message` for every received message; :meth:`tick` every :data:`TICK_PERIOD` s.
    """

    def __init__(self, params: RecorderParams, writer: BagWriter, wanted: Sequence[str],
                 record_all: bool = False) -> None:
        self.params = params
        self.writer = writer
        self.wanted = sorted(set(wanted))
        self.record_all = record_all
        self.recording: dict[str, SubscribePlan] = {}
        self.skipped: dict[str, str] = {}
        self.received = 0
        self.started_at: float | None = None
        self._next_progress: float | None = None

    def wants(self, name: str) -> bool:
        """True when ``name`` is to be recorded and is not yet recorded or skipped."""
        if name in self.recording or name in self.skipped:
            return False
        return self.record_all or name in self.wanted

    def plan(self, graph: dict[str, Sequence[Publisher]]) -> list[SubscribePlan]:
        """Topics of ``graph`` (name -> its publishers) to subscribe to now: wanted, not yet
        recorded or skipped, and with at least one publisher (its offered QoS is needed)."""
        out = []
        for name in sorted(graph):
            pubs = list(graph[name])
            if not pubs or not self.wants(name):
                continue
            msgtype = pubs[0].msgtype
            types = sorted({p.msgtype for p in pubs})
            offered = tuple(p.qos for p in pubs if p.msgtype == msgtype)
            h = pubs[0].type_hash
            out.append(SubscribePlan(
                name, msgtype, offered, recording_qos(offered, self.params.qos_depth),
                h if h.startswith("RIHS01_") else None,
                f"several types {types}; recording {msgtype}" if len(types) > 1 else ""))
        return out

    def start(self, plan: SubscribePlan) -> None:
        """Register the topic in the bag (written and flushed at once); BagError if it cannot."""
        self.writer.add_topic(plan.name, plan.msgtype, plan.offered, plan.type_hash)
        self.recording[plan.name] = plan

    def skip(self, name: str, why: str) -> None:
        """Never record ``name`` (e.g. no Python type for it); reported in the health."""
        self.skipped[name] = why

    def on_message(self, topic: str, data: bytes, stamp_ns: int, now: float) -> None:
        """Write one received message stamped ``stamp_ns`` (node clock) at ``now`` s."""
        self.writer.write(topic, stamp_ns, data, now)
        self.received += 1

    def tick(self, now: float) -> str | None:
        """Flush what would be overdue before the next tick (``now`` + :data:`TICK_PERIOD`
        s): no message waits in memory longer than ``flush_interval``, however quiet its
        topic. Returns a progress line when one is due."""
        self.writer.poll(now + TICK_PERIOD)
        if self.started_at is None:
            self.started_at = now
        if self.params.progress_interval <= 0.0:
            return None
        if self._next_progress is None:
            self._next_progress = now + self.params.progress_interval
        if now < self._next_progress:
            return None
        self._next_progress = now + self.params.progress_interval
        return self.progress(now)

    def failure_line(self) -> str:
        """After a write error (disk full, folder gone): one line with the reason and what the
        bag on disk keeps (every message up to the last complete write, or nothing when its
        folder is gone); "" without one."""
        w = self.writer
        if not w.failed:
            return ""
        if not w.path.exists():
            return f"{w.failed}; recording stopped; {w.path} is gone: nothing of it is on disk"
        kept = (f"{w.message_count} messages kept in {w.path}, closed and readable"
                if w.closed_whole else
                f"{w.message_count} messages kept in {w.path} up to the last complete write, "
                f"unfinished (no room for its index): halo_bag_recover {w.path}")
        return f"{w.failed}; recording stopped; {kept}"

    def counts(self) -> dict[str, int]:
        """Messages written per topic."""
        return {n: r.count for n, r in self.writer.topics.items()}

    def progress(self, now: float) -> str:
        """One progress line: elapsed time, total, messages per topic."""
        per = "  ".join(f"{n}:{c}" for n, c in sorted(self.counts().items()))
        elapsed = now - (self.started_at if self.started_at is not None else now)
        return f"[bag_recorder] {elapsed:7.1f} s  {self.received:7d} msgs  {per}"

    def status(self) -> list[Status]:
        """Health: messages, topics, skipped topics, messages not yet on disk."""
        values = {"bag": str(self.writer.path), "messages": self.received,
                  "topics": len(self.recording), "skipped": len(self.skipped),
                  "unflushed": self.writer.pending}
        if self.skipped:
            return [Status(WARN, "status", "some topics cannot be recorded", values)]
        return [Status(OK, "status", "recording", values)]


# -------------------------------------------------------------------------- player
#: Topics that move or arm a robot (marked ``commands_robot`` in the interface table). A replay
#: into a live graph would fly the recording: they are left out unless named in ``--topics`` or
#: ``--allow-commands`` is given (a namespace prefix, ``/robot1/rotor_thrusts``, is matched too).
COMMAND_TOPICS = interface_spec.command_topics()


def is_command_topic(name: str) -> bool:
    """True for a topic that commands the robot (see :data:`COMMAND_TOPICS`)."""
    return any(name == "/" + c or name.endswith("/" + c) for c in COMMAND_TOPICS)


#: Topics a live robot's graph has one publisher of: its sensor inputs and its commands. The
#: player never publishes one of them (after remapping) while the graph has another publisher
#: of it or a controller is armed (:func:`replay_refusal`).
LIVE_TOPICS = ("odom", "joint_states", "imu", "battery", "rotor_thrusts",
               "flight_controller/armed", "joint_targets", "grippers/")


def live_namespace(name: str) -> str | None:
    """The namespace of a robot input or command topic (:data:`LIVE_TOPICS`; ``grippers/`` =
    every gripper topic): ``/robot1/odom`` -> ``/robot1``, ``/odom`` -> ``/``; None for any
    other topic."""
    for t in LIVE_TOPICS:
        if t.endswith("/"):
            k = name.find("/" + t)
            if k >= 0:
                return name[:k] or "/"
        elif name == "/" + t or name.endswith("/" + t):
            return name[:-len(t) - 1] or "/"
    return None


def replay_refusal(topics: Sequence[str], publishers: dict[str, int],
                   armed_namespaces: Sequence[str] = ()) -> str:
    """Why the player must not publish ``topics`` (resolved names, after remapping) into a
    graph with ``publishers`` other publishers per topic (the player's own not counted) and an
    armed flight controller in each of ``armed_namespaces`` (its ``flight_controller/armed``
    says true); "" when it may.

    Refused: a robot input or command (:func:`live_namespace`) that has a live publisher in
    the graph, or whose namespace has an armed controller. Remapped into a namespace where
    nothing publishes them and nothing is armed, they are played."""
    live = sorted((t, ns) for t in topics if (ns := live_namespace(t)) is not None)
    armed = sorted(t for t, ns in live if ns in set(armed_namespaces))
    first = live[0][0] if live else "/odom"
    hint = f"remap them where nothing publishes them, e.g. --ros-args -r {first}:=/replay{first}"
    if armed:
        return (f"refusing to replay {', '.join(armed)}: a flight controller is armed in this "
                f"graph ({hint})")
    busy = [f"{t} ({publishers[t]} publisher{'s' if publishers[t] > 1 else ''})"
            for t, _ in live if publishers.get(t, 0) > 0]
    if busy:
        return (f"refusing to replay {', '.join(busy)}: the graph already has a live "
                f"publisher ({hint})")
    return ""


def select_topics(info: BagInfo, wanted: Sequence[str] | None,
                  allow_commands: bool = False) -> list[str]:
    """The bag topics to replay; relative names match ``/name``. ValueError for unknown ones.

    With no ``wanted`` list: every topic except the robot commands unless ``allow_commands``.
    """
    if not wanted:
        return sorted(t for t in info.topics if allow_commands or not is_command_topic(t))
    names = [w if w.startswith("/") else "/" + w for w in wanted]
    missing = [n for n in names if n not in info.topics]
    if missing:
        raise ValueError(f"{info.path}: no topic {', '.join(missing)} in the bag (it has "
                         f"{', '.join(sorted(info.topics))})")
    return sorted(set(names))


def publisher_qos(info: BagInfo, topic: str, depth: int) -> QosSpec:
    """The QoS to replay ``topic`` with (from its recorded offered profiles)."""
    return playback_qos(info.topics[topic].qos, depth)


@dataclass
class Playback:
    """The replay timeline of one bag: which messages are due ``elapsed`` s after the start.

    ``source(start_ns)`` yields the bag's messages (to replay) from bag time ``start_ns`` in
    time order. Pass k of a loop starts when pass k-1's last message was due (at least 1 ms
    later); without ``loop`` there is one pass.
    """

    source: Callable[[int], Iterator[BagMessage]]
    start_ns: int
    rate: float = 1.0
    loop: bool = False
    published: dict[str, int] = field(default_factory=dict)
    passes: int = 0

    def __post_init__(self) -> None:
        self.timeline = Timeline(self.start_ns, self.rate)
        self._offset = 0.0
        self._last_due = 0.0
        self._it: Iterator[BagMessage] | None = None
        self._next: BagMessage | None = None
        self._in_pass = 0
        self.done = False
        self._advance()

    def _advance(self) -> None:
        while True:
            if self._it is None:
                self._it = self.source(self.start_ns)
                self.passes += 1
                self._in_pass = 0
            self._next = next(self._it, None)
            if self._next is not None:
                self._in_pass += 1
                return
            self._it = None
            if not self.loop or self._in_pass == 0:  # done, or nothing to replay: never spin
                self.done = True
                return
            self._offset = max(self._last_due, self._offset + 1e-3)

    def next_due(self) -> float | None:
        """Elapsed s at which the next message is due; None when playback is over."""
        if self._next is None:
            return None
        return self._offset + self.timeline.due_s(self._next.timestamp_ns)

    def step(self, elapsed: float) -> list[BagMessage]:
        """The messages due by ``elapsed`` s after playback started (counted as published)."""
        out = []
        while (due := self.next_due()) is not None and due <= elapsed:
            msg = self._next
            assert msg is not None
            out.append(msg)
            self.published[msg.topic] = self.published.get(msg.topic, 0) + 1
            self._last_due = due
            self._advance()
        return out

    def bag_time_ns(self, elapsed: float) -> int:
        """Bag time at ``elapsed`` s (for /clock), within the current pass."""
        return self.timeline.bag_time_ns(max(0.0, elapsed - self._offset))

    def summary(self, path: object) -> str:
        """Messages published per topic."""
        total = sum(self.published.values())
        lines = [f"[bag_player] published {total} messages from {path}"]
        lines += [f"  {n}  {c}" for n, c in sorted(self.published.items())]
        return "\n".join(lines)
