"""rosbag2 bags without ROS: write, inspect, read and time the replay of recorded topics.

Pure Python over `rosbags` (never imports rclpy), shared by the ``bag_recorder`` and
``bag_player`` nodes and by :mod:`halo_ros.tools.analysis`.

Format
- A rosbag2 folder, metadata version 9 (what ROS 2 Jazzy writes), storage ``mcap`` (default) or
  ``sqlite3``. Each topic carries its message definition (``ros2msg`` text), its RIHS01 type hash
  and the QoS profiles its publishers offered, so ``ros2 bag info``/``ros2 bag play`` and rosbags
  read it.
- Timestamps are integers in nanoseconds (the recorder's receive time on its ROS clock); message
  payloads are the serialized CDR bytes exactly as they came off the wire.

Every failure to open or read a bag raises :class:`BagError` with a one-line message.
"""

from __future__ import annotations

import datetime as _dt
import os
import sys
import threading
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Self

from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

#: rmw's "infinite" duration (deadline, lifespan, liveliness lease), ns.
INFINITE_NS = 2**63 - 1
#: rosbag2 metadata version written (ROS 2 Jazzy's).
BAG_VERSION = 9
STORAGES = ("mcap", "sqlite3")


class BagError(Exception):
    """A bag cannot be written, opened or read; the message is one line naming the bag."""


# ----------------------------------------------------------------------------- QoS
@dataclass(frozen=True)
class QosSpec:
    """A QoS profile without rclpy. Durations in ns (INFINITE_NS = infinite).

    ``history`` is ``keep_last``/``keep_all``/``unknown`` (publishers' offered profiles report
    ``unknown`` with depth 0, as in bags written by ``ros2 bag record``).
    """

    reliability: str = "reliable"  # reliable | best_effort
    durability: str = "volatile"  # volatile | transient_local
    history: str = "keep_last"
    depth: int = 10
    deadline_ns: int = INFINITE_NS
    lifespan_ns: int = INFINITE_NS
    liveliness: str = "automatic"  # automatic | manual_by_topic
    liveliness_lease_ns: int = INFINITE_NS
    avoid_ros_namespace_conventions: bool = False

    def to_rosbags(self) -> Qos:
        """The rosbags Qos record stored in the bag."""
        return Qos(
            history=_enum(QosHistory, self.history),
            depth=int(self.depth),
            reliability=_enum(QosReliability, self.reliability),
            durability=_enum(QosDurability, self.durability),
            deadline=_qtime(self.deadline_ns),
            lifespan=_qtime(self.lifespan_ns),
            liveliness=_enum(QosLiveliness, self.liveliness),
            liveliness_lease_duration=_qtime(self.liveliness_lease_ns),
            avoid_ros_namespace_conventions=bool(self.avoid_ros_namespace_conventions),
        )

    @classmethod
    def from_rosbags(cls, q: Qos) -> QosSpec:
        """From a rosbags Qos record read from a bag."""
        return cls(
            reliability=q.reliability.name.lower(), durability=q.durability.name.lower(),
            history=q.history.name.lower(), depth=int(q.depth),
            deadline_ns=_ns(q.deadline), lifespan_ns=_ns(q.lifespan),
            liveliness=q.liveliness.name.lower(), liveliness_lease_ns=_ns(
                q.liveliness_lease_duration),
            avoid_ros_namespace_conventions=bool(q.avoid_ros_namespace_conventions),
        )


def _enum(kind: Any, name: str) -> Any:
    try:
        return kind[name.upper()]
    except KeyError:
        return kind.UNKNOWN


def _qtime(ns: int) -> QosTime:
    sec, nsec = divmod(int(min(max(ns, 0), INFINITE_NS)), 1_000_000_000)
    return QosTime(sec, nsec)


def _ns(t: QosTime) -> int:
    return min(int(t.sec) * 1_000_000_000 + int(t.nsec), INFINITE_NS)


def recording_qos(offered: Sequence[QosSpec], depth: int) -> QosSpec:
    """The QoS a recorder subscribes with to receive from every offered publisher.

    Reliable only when all publishers are reliable; transient-local only when all are (so latched
    samples published before the recorder started are delivered too); keep-last ``depth``.
    """
    reliable = bool(offered) and all(q.reliability == "reliable" for q in offered)
    latched = bool(offered) and all(q.durability == "transient_local" for q in offered)
    return QosSpec(reliability="reliable" if reliable else "best_effort",
                   durability="transient_local" if latched else "volatile",
                   history="keep_last", depth=depth)


def playback_qos(recorded: Sequence[QosSpec], depth: int) -> QosSpec:
    """The QoS a player publishes a topic with, from the profiles recorded for it.

    Same rule as ``ros2 bag play``: keep the recorded reliability and durability when all the
    recorded publishers agree (so a transient-local topic stays transient-local), else fall back to
    the most compatible (reliable, volatile). History is keep-last ``depth``; finite recorded
    deadline/lifespan are kept.
    """
    if not recorded:
        return QosSpec(depth=depth)
    rel = {q.reliability for q in recorded}
    dur = {q.durability for q in recorded}
    first = recorded[0]
    finite = {  # keep a duration only when every publisher offered the same finite value
        name: v for name in ("deadline_ns", "lifespan_ns")
        if len(vals := {getattr(q, name) for q in recorded}) == 1
        and 0 < (v := vals.pop()) < INFINITE_NS
    }
    return replace(
        QosSpec(depth=depth, **finite),
        reliability=rel.pop() if len(rel) == 1 and first.reliability in (
            "reliable", "best_effort") else "reliable",
        durability=dur.pop() if len(dur) == 1 and first.durability in (
            "volatile", "transient_local") else "volatile",
    )


# ----------------------------------------------------------------- message types
_JAZZY: Typestore | None = None
_LOCK = threading.Lock()


def jazzy_typestore() -> Typestore:
    """The shared rosbags typestore of ROS 2 Jazzy's standard interfaces (+ loaded extras)."""
    global _JAZZY
    with _LOCK:
        if _JAZZY is None:
            _JAZZY = get_typestore(Stores.ROS2_JAZZY)
        return _JAZZY


def _share_msg_file(msgtype: str) -> Path | None:
    """``<prefix>/share/<pkg>/msg/<Name>.msg`` of an installed interface package, if any.

    Prefixes: ``AMENT_PREFIX_PATH`` (a sourced ROS install), then this interpreter's prefix (the
    ROS wheels in a venv put ``share/`` there).
    """
    pkg, _, name = msgtype.split("/")
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    for prefix in prefixes:
        path = Path(prefix) / "share" / pkg / "msg" / f"{name}.msg"
        if path.is_file():
            return path
    return None


def _register_from_share(store: Typestore, msgtype: str, depth: int = 0) -> None:
    """Register ``msgtype`` (and the types it uses) from installed .msg files."""
    if msgtype in store.fielddefs or depth > 32:
        return
    path = _share_msg_file(msgtype)
    if path is None:
        raise BagError(f"unknown message type {msgtype!r}: not a standard Jazzy interface and "
                       "no installed share/<pkg>/msg file defines it")
    typs = get_types_from_msg(path.read_text(encoding="utf-8"), msgtype)
    store.register(typs)
    for fields in typs.values():
        for _, desc in fields[1]:
            for ref in _referenced(desc):
                _register_from_share(store, ref, depth + 1)


def _referenced(desc: Any) -> Iterator[str]:
    """Message type names a rosbags field description refers to."""
    if isinstance(desc, tuple):
        kind, rest = desc[0], desc[1]
        if getattr(kind, "name", "") == "NAME":
            yield str(rest)
        elif isinstance(rest, tuple) and rest and isinstance(rest[0], tuple):
            yield from _referenced(rest[0])  # array / sequence of (element desc, size)


def type_definition(msgtype: str) -> tuple[str, str]:
    """(message definition text, RIHS01 hash) of ``msgtype``, e.g. ``nav_msgs/msg/Odometry``.

    From the Jazzy typestore, else from the installed interface package's .msg files.
    """
    store = jazzy_typestore()
    with _LOCK:
        if msgtype not in store.fielddefs:
            _register_from_share(store, msgtype)
        msgdef, _ = store.generate_msgdef(msgtype, ros_version=2)
        return msgdef, store.hash_rihs01(msgtype)


# ---------------------------------------------------------------------- writing
def default_bag_name(now: _dt.datetime | None = None) -> str:
    """``rosbag2_YYYY_MM_DD-HH_MM_SS`` (local time), the name ``ros2 bag record`` picks."""
    return (now or _dt.datetime.now()).strftime("rosbag2_%Y_%m_%d-%H_%M_%S")


@dataclass
class TopicRecord:
    """What a writer knows about one recorded topic."""

    name: str
    msgtype: str
    type_hash: str
    qos: tuple[QosSpec, ...]
    count: int = 0
    connection: Any = field(default=None, repr=False)


class BagWriter:
    """Thread-safe rosbag2 writer: topics can be added at any time, messages are raw CDR bytes.

    The output folder must not exist (never overwritten). Use as a context manager or call
    :meth:`close`; a closed bag is complete and valid.
    """

    def __init__(self, path: str | Path, storage: str = "mcap") -> None:
        if storage not in STORAGES:
            raise BagError(f"unknown storage {storage!r} (choose {', '.join(STORAGES)})")
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"{self.path}: already exists, not overwriting")
        self.storage = storage
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self._writer = Writer(self.path, version=BAG_VERSION, storage_plugin=plugin)
        self._lock = threading.Lock()
        self.topics: dict[str, TopicRecord] = {}
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        try:
            self._writer.open()
        except Exception as exc:  # noqa: BLE001 - folder creation / storage errors: one line
            raise BagError(f"{self.path}: cannot create bag: {exc}") from None
        self._open = True

    def add_topic(self, name: str, msgtype: str, qos: Iterable[QosSpec] = (),
                  type_hash: str | None = None) -> TopicRecord:
        """Register a topic (absolute name) and return its record; again for the same is a no-op.

        ``type_hash`` is the RIHS01 the publishers announced; when it differs from the installed
        definition's hash the announced one is stored (the definition text is still written).
        """
        with self._lock:
            if name in self.topics:
                return self.topics[name]
            msgdef, rihs = type_definition(msgtype)
            offered = tuple(qos)
            conn = self._writer.add_connection(
                name, msgtype, msgdef=msgdef, rihs01=type_hash or rihs,
                offered_qos_profiles=[q.to_rosbags() for q in offered])
            rec = TopicRecord(name, msgtype, type_hash or rihs, offered, connection=conn)
            self.topics[name] = rec
            return rec

    def write(self, topic: str, timestamp_ns: int, data: bytes) -> None:
        """Append one serialized message of a registered topic."""
        with self._lock:
            if not self._open:
                raise BagError(f"{self.path}: bag is closed")
            rec = self.topics[topic]
            self._writer.write(rec.connection, int(timestamp_ns), bytes(data))
            rec.count += 1
            self.first_ns = timestamp_ns if self.first_ns is None else min(self.first_ns,
                                                                          timestamp_ns)
            self.last_ns = timestamp_ns if self.last_ns is None else max(self.last_ns,
                                                                        timestamp_ns)

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        return sum(r.count for r in self.topics.values())

    def close(self) -> None:
        """Flush, write the index and metadata.yaml. Idempotent."""
        with self._lock:
            if not self._open:
                return
            self._open = False
            self._writer.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------- reading
@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag."""

    name: str
    msgtype: str
    count: int
    type_hash: str
    qos: tuple[QosSpec, ...]


@dataclass(frozen=True)
class BagInfo:
    """Summary of a bag (what ``ros2 bag info`` shows). Times in ns."""

    path: Path
    storage: str
    start_ns: int
    end_ns: int
    message_count: int
    topics: dict[str, TopicInfo]

    @property
    def duration_s(self) -> float:
        """Time between the first and the last message, s."""
        return max(0, self.end_ns - self.start_ns) * 1e-9


@dataclass(frozen=True)
class BagMessage:
    """One recorded message: topic, type, receive time (ns) and the raw CDR bytes."""

    topic: str
    msgtype: str
    timestamp_ns: int
    data: bytes


def _fail(path: Path, exc: BaseException) -> BagError:
    text = " ".join(str(exc).split()) or type(exc).__name__
    if len(text) > 200:
        text = text[:197] + "..."
    return BagError(f"{path}: not a readable rosbag2 bag ({type(exc).__name__}: {text})")


class BagReader:
    """Open a rosbag2 bag (folder, or a single .mcap/.db3 file) for reading.

    Wraps rosbags' AnyReader so every error, at open or while iterating, is a :class:`BagError`.
    Deserialization uses the definitions stored in the bag (standard Jazzy types otherwise).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise BagError(f"{self.path}: no such bag")
        if self.path.is_dir() and not (self.path / "metadata.yaml").is_file():
            raise BagError(f"{self.path}: no metadata.yaml (not a rosbag2 bag, or its recorder "
                           "was killed before closing it)")
        from rosbags.highlevel import AnyReader

        try:
            self._reader = AnyReader([self.path], default_typestore=jazzy_typestore())
            self._reader.open()
        except Exception as exc:  # noqa: BLE001 - corrupt/truncated files raise many types
            raise _fail(self.path, exc) from None
        try:
            self.info = self._summarize()
        except Exception as exc:  # noqa: BLE001
            self.close()
            raise _fail(self.path, exc) from None

    def _summarize(self) -> BagInfo:
        r = self._reader
        topics = {}
        for name, t in r.topics.items():
            qos: list[QosSpec] = []
            hashes = []
            for c in t.connections:
                qos.extend(QosSpec.from_rosbags(q) for q in getattr(c.ext, "offered_qos_profiles",
                                                                    []))
                hashes.append(c.digest)
            topics[name] = TopicInfo(name, t.msgtype or t.connections[0].msgtype, int(t.msgcount),
                                     hashes[0] if hashes else "", tuple(qos))
        storage = "mcap"
        files = [self.path] if self.path.is_file() else list(self.path.iterdir())
        if any(p.suffix == ".db3" for p in files):
            storage = "sqlite3"
        count = int(r.message_count)
        start = int(r.start_time) if count else 0
        end = int(r.end_time) if count else 0
        return BagInfo(self.path, storage, start, end, count, topics)

    def messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                 stop_ns: int | None = None) -> Iterator[BagMessage]:
        """Messages in time order, optionally only some topics and [start_ns, stop_ns)."""
        wanted = None if topics is None else set(topics)
        conns = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
        if not conns:
            return
        try:
            for conn, t, raw in self._reader.messages(conns, start=start_ns, stop=stop_ns):
                yield BagMessage(conn.topic, conn.msgtype, int(t), bytes(raw))
        except BagError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise _fail(self.path, exc) from None

    def deserialize(self, msg: BagMessage) -> Any:
        """The rosbags message object of a recorded message (fields as in the .msg)."""
        try:
            return self._reader.deserialize(msg.data, msg.msgtype)
        except Exception as exc:  # noqa: BLE001
            raise BagError(f"{self.path}: cannot decode a {msg.msgtype} message on {msg.topic} "
                           f"at t={msg.timestamp_ns} ns ({type(exc).__name__}: {exc})") from None

    def close(self) -> None:
        """Release the files."""
        try:
            self._reader.close()
        except Exception:  # noqa: BLE001,S110 - closing a broken reader must not mask the error
            pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def bag_info(path: str | Path) -> BagInfo:
    """Summary of a bag (topics, types, counts, offered QoS, time range)."""
    with BagReader(path) as r:
        return r.info


def read_messages(path: str | Path, topics: Iterable[str] | None = None) -> list[BagMessage]:
    """Every message of a bag (optionally some topics), in time order."""
    with BagReader(path) as r:
        return list(r.messages(topics))


def format_info(info: BagInfo) -> str:
    """A ``ros2 bag info``-like text block."""
    lines = [f"bag:       {info.path}", f"storage:   {info.storage}",
             f"duration:  {info.duration_s:.3f} s", f"messages:  {info.message_count}",
             "topics:"]
    width = max((len(n) for n in info.topics), default=0)
    for name in sorted(info.topics):
        t = info.topics[name]
        dur = t.qos[0].durability if t.qos else "-"
        lines.append(f"  {name:<{width}}  {t.count:>7}  {t.msgtype}  ({dur})")
    return "\n".join(lines)


# --------------------------------------------------------------------- playback
@dataclass(frozen=True)
class Timeline:
    """Maps bag time to playback (wall) time: original timing scaled by ``rate``.

    Playback starts at bag time ``start_ns`` (bag start + start offset); a message stamped
    ``t_ns`` is due ``(t_ns - start_ns) / rate`` seconds after playback started.
    """

    start_ns: int
    rate: float = 1.0

    def __post_init__(self) -> None:
        if not self.rate > 0.0:
            raise ValueError(f"rate must be > 0, got {self.rate}")

    def due_s(self, t_ns: int) -> float:
        """Seconds after playback start at which the message stamped ``t_ns`` is published."""
        return (t_ns - self.start_ns) * 1e-9 / self.rate

    def bag_time_ns(self, elapsed_s: float) -> int:
        """Bag time (ns) reached ``elapsed_s`` wall seconds after playback start."""
        return self.start_ns + round(elapsed_s * self.rate * 1e9)
