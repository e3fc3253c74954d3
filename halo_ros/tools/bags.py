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
- MCAP is written by :mod:`halo_ros.tools.mcap` (uncompressed chunks with real CRC-32s), sqlite3
  directly (rosbag2 schema 4); both are read back by plain rosbags.

Crash safety and damage
- :class:`BagWriter` flushes on a time bound of the clock the caller passes in (``now``) and on a
  size bound: a killed writer loses at most the last ``flush_interval`` s. Its bag has no
  ``metadata.yaml`` (and an MCAP file without footer); :class:`BagReader` refuses it naming
  the command, ``halo_bag_recover BAG`` (:func:`recover_bag`, like ``ros2 bag reindex``) keeps
  every chunk that verifies and rebuilds the index, summary and metadata.yaml.
- Every MCAP chunk's CRC is checked at open; a damaged chunk is skipped and counted
  (``BagInfo.damage``: chunks, lost messages). A recovery that left damaged parts out records
  that in metadata.yaml's custom_data, so the recovered bag still reads as damaged. sqlite3 keeps
  no checksums: only damage that breaks the database structure (``PRAGMA quick_check``) is seen.

Every failure to open or read a bag raises :class:`BagError` with a one-line message.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import os
import shutil
import sqlite3
import sys
import threading
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Self

import yaml
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2.metadata import dump_qos_v9
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from halo_ros.tools.mcap import (
    COMPRESSIONS,
    Damage,
    DamagedChunk,
    McapError,
    McapFile,
    McapWriter,
    being_written,
    compression_name,
)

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
def default_bag_name(now: _dt.datetime) -> str:
    """``rosbag2_YYYY_MM_DD-HH_MM_SS`` of ``now`` (the caller's local time), as ``ros2 bag
    record`` names a bag."""
    return now.strftime("rosbag2_%Y_%m_%d-%H_%M_%S")


@dataclass
class TopicRecord:
    """What a writer knows about one recorded topic (``connection``: its storage id)."""

    name: str
    msgtype: str
    type_hash: str
    qos: tuple[QosSpec, ...]
    count: int = 0
    connection: Any = field(default=None, repr=False)


def _qos_dicts(qos: Iterable[QosSpec]) -> list[dict[str, Any]]:
    return dump_qos_v9([q.to_rosbags() for q in qos])


def _qos_text(qos: Iterable[QosSpec]) -> str:
    """Offered QoS profiles as the YAML text rosbag2 stores per topic."""
    return yaml.safe_dump(_qos_dicts(qos), default_flow_style=False, sort_keys=False).strip()


def _qos_from_dict(d: dict[str, Any]) -> QosSpec:
    def t(key: str) -> int:
        v = d.get(key) or {}
        return _ns(QosTime(int(v.get("sec", 0)), int(v.get("nsec", 0))))

    return QosSpec(
        reliability=str(d.get("reliability", "reliable")),
        durability=str(d.get("durability", "volatile")),
        history=str(d.get("history", "unknown")), depth=int(d.get("depth", 0)),
        deadline_ns=t("deadline"), lifespan_ns=t("lifespan"),
        liveliness=str(d.get("liveliness", "automatic")),
        liveliness_lease_ns=t("liveliness_lease_duration"),
        avoid_ros_namespace_conventions=bool(d.get("avoid_ros_namespace_conventions", False)))


def _qos_from_text(text: str) -> tuple[QosSpec, ...]:
    try:
        items = yaml.safe_load(text) or []
        return tuple(_qos_from_dict(d) for d in items if isinstance(d, dict))
    except (yaml.YAMLError, TypeError, ValueError, AttributeError):
        return ()


#: metadata.yaml custom_data keys of a bag recovered with damaged parts left out.
DAMAGE_KEY, LOST_KEY = "halo_recovery_damage", "halo_recovery_lost_messages"


def metadata_dict(storage: str, file_name: str, topics: Sequence[TopicRecord],
                  start_ns: int | None, end_ns: int | None,
                  custom_data: dict[str, str] | None = None) -> dict[str, Any]:
    """The ``metadata.yaml`` content of a bag (rosbag2 version 9), counts from ``topics``."""
    count = sum(t.count for t in topics)
    start = int(start_ns or 0) if count else 0
    duration = max(0, int(end_ns or 0) - start) if count else 0
    return {"rosbag2_bagfile_information": {
        "version": BAG_VERSION, "storage_identifier": storage,
        "relative_file_paths": [file_name],
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": count,
        "topics_with_message_count": [
            {"topic_metadata": {"name": t.name, "type": t.msgtype,
                                "serialization_format": "cdr",
                                "offered_qos_profiles": _qos_dicts(t.qos),
                                "type_description_hash": t.type_hash},
             "message_count": t.count} for t in topics],
        "compression_format": "", "compression_mode": "",
        "files": [{"path": file_name, "starting_time": {"nanoseconds_since_epoch": start},
                   "duration": {"nanoseconds": duration}, "message_count": count}],
        "custom_data": custom_data or None, "ros_distro": "jazzy",
    }}


def write_metadata(folder: Path, meta: dict[str, Any]) -> None:
    """Write ``metadata.yaml`` atomically (temporary file, then rename)."""
    tmp = folder / "metadata.yaml.tmp"
    tmp.write_text(yaml.safe_dump(meta, default_flow_style=False, sort_keys=False),
                   encoding="utf-8")
    tmp.replace(folder / "metadata.yaml")


class _McapStorage:
    """Topics and messages into ``<bag>/<bag>.mcap`` (:class:`halo_ros.tools.mcap.McapWriter`)."""

    suffix = ".mcap"

    def __init__(self, file: Path, flush_interval: float, chunk_size: int, fsync: bool,
                 compression: str = "none") -> None:
        self.w = McapWriter(file, chunk_size=chunk_size, flush_interval=flush_interval,
                            fsync=fsync, compression=compression)
        self.schema_ids: dict[str, int] = {}
        self.write = self.w.write  # (connection, t ns, data, now): straight to the writer
        self.write_many = self.w.write_many  # [(connection, t ns, data)]

    def add(self, rec: TopicRecord, msgdef: str) -> int:
        if rec.msgtype not in self.schema_ids:
            enc = "ros2idl" if msgdef.startswith("=" * 80 + "\nIDL: ") else "ros2msg"
            self.schema_ids[rec.msgtype] = self.w.add_schema(rec.msgtype, enc, msgdef)
        return self.w.add_channel(rec.name, self.schema_ids[rec.msgtype], "cdr", {
            "offered_qos_profiles": _qos_text(rec.qos), "topic_type_hash": rec.type_hash})

    def write(self, conn: int, t: int, data: bytes, now: float | None) -> None:
        self.w.write(conn, t, data, now)

    def poll(self, now: float) -> bool:
        return self.w.poll(now)

    @property
    def pending(self) -> int:
        return self.w.pending

    def close(self, metadata_text: str) -> None:
        self.w.close(metadata_text)

    def abandon(self) -> None:
        self.w.abandon()


class _SqliteStorage:
    """Topics and messages into ``<bag>/<bag>.db3`` (rosbag2 sqlite3 schema 4), committed every
    ``flush_interval`` s of ``now`` (and every ``chunk_size`` bytes)."""

    suffix = ".db3"  # uncompressed: __init__ takes ``compression`` "none" only
    SCHEMA = """
    CREATE TABLE schema(schema_version INTEGER PRIMARY KEY, ros_distro TEXT NOT NULL);
    CREATE TABLE metadata(id INTEGER PRIMARY KEY, metadata_version INTEGER NOT NULL,
                          metadata TEXT NOT NULL);
    CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,
                        serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL,
                        type_description_hash TEXT NOT NULL);
    CREATE TABLE message_definitions(id INTEGER PRIMARY KEY, topic_type TEXT NOT NULL,
                                     encoding TEXT NOT NULL,
                                     encoded_message_definition TEXT NOT NULL,
                                     type_description_hash TEXT NOT NULL);
    CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL,
                          timestamp INTEGER NOT NULL, data BLOB NOT NULL);
    CREATE INDEX timestamp_idx ON messages (timestamp ASC);
    INSERT INTO schema(schema_version, ros_distro) VALUES (4, 'jazzy');
    """

    def __init__(self, file: Path, flush_interval: float, chunk_size: int, fsync: bool,
                 compression: str = "none") -> None:
        if file.exists():
            raise FileExistsError(file)
        self.conn = sqlite3.connect(str(file), isolation_level=None, check_same_thread=False)
        self.conn.execute(f"PRAGMA synchronous={'FULL' if fsync else 'OFF'}")
        self.conn.executescript(self.SCHEMA)
        self.flush_interval, self.chunk_size = float(flush_interval), int(chunk_size)
        self.types: set[str] = set()
        self._open_at: float | None = None
        self._pending = 0
        self._bytes = 0
        self.counts: dict[int, int] = {}   # committed messages per topic id
        self._open_counts: dict[int, int] = {}  # in the open transaction

    def add(self, rec: TopicRecord, msgdef: str) -> int:
        self.commit()
        cid = self.conn.execute("SELECT COUNT(*) FROM topics").fetchone()[0] + 1
        with self.conn:
            self.conn.execute("BEGIN")
            if rec.msgtype not in self.types:
                self.types.add(rec.msgtype)
                self.conn.execute(
                    "INSERT INTO message_definitions (topic_type, encoding, "
                    "encoded_message_definition, type_description_hash) VALUES(?, ?, ?, ?)",
                    (rec.msgtype, "ros2msg", msgdef, rec.type_hash))
            self.conn.execute("INSERT INTO topics VALUES(?, ?, ?, ?, ?, ?)",
                              (cid, rec.name, rec.msgtype, "cdr", _qos_text(rec.qos),
                               rec.type_hash))
        return cid

    def write_many(self, messages: Sequence[tuple[int, int, bytes]]) -> None:
        for conn, t, data in messages:
            self.write(conn, t, data, None)

    def write(self, conn: int, t: int, data: bytes, now: float | None) -> None:
        try:
            if not self._pending:
                self.conn.execute("BEGIN")
                self._open_at = now
            self.conn.execute("INSERT INTO messages (topic_id, timestamp, data) "
                              "VALUES(?, ?, ?)", (conn, t, data))
        except sqlite3.Error:
            self._rollback()
            raise
        self._pending += 1
        self._open_counts[conn] = self._open_counts.get(conn, 0) + 1
        self._bytes += len(data)
        if self._bytes >= self.chunk_size:
            self.commit()
        elif now is not None:
            self.poll(now)

    def _rollback(self) -> None:
        """After a failed write (disk full, I/O error): the open transaction is lost (sqlite
        may already have rolled it back); ``counts`` keeps what was committed."""
        with contextlib.suppress(sqlite3.Error):
            self.conn.execute("ROLLBACK")
        self._pending, self._bytes, self._open_at = 0, 0, None
        self._open_counts = {}

    def poll(self, now: float) -> bool:
        if not self._pending or self.flush_interval <= 0.0:
            return False
        if self._open_at is None:
            self._open_at = now
        if 0.0 <= now - self._open_at < self.flush_interval:  # (a clock jump back flushes)
            return False
        self.commit()
        return True

    def commit(self) -> None:
        if self._pending:
            try:
                self.conn.execute("COMMIT")
            except sqlite3.Error:
                self._rollback()
                raise
            for conn, n in self._open_counts.items():
                self.counts[conn] = self.counts.get(conn, 0) + n
        self._pending, self._bytes, self._open_at = 0, 0, None
        self._open_counts = {}

    @property
    def pending(self) -> int:
        return self._pending

    def close(self, metadata_text: str) -> None:
        self.commit()
        with self.conn:
            self.conn.execute("INSERT INTO metadata(metadata_version, metadata) VALUES(?, ?)",
                              (BAG_VERSION, metadata_text))
        self.conn.close()

    def abandon(self) -> None:
        # as after a kill -9: the open transaction is never committed
        if self._pending:
            self.conn.execute("ROLLBACK")
        self._pending = 0
        self.conn.close()


class BagWriter:
    """Thread-safe, crash-safe rosbag2 writer: topics can be added at any time, messages are raw
    CDR bytes.

    A crash loses at most the messages written in the last ``flush_interval`` s of ``now`` (the
    time passed to :meth:`write`/:meth:`poll`; without ``now`` only ``chunk_size`` bounds it):
    MCAP chunks are closed and flushed, sqlite transactions committed, on that time bound and on
    the ``chunk_size`` bytes bound. A killed recorder leaves a bag without ``metadata.yaml``;
    :func:`recover_bag` makes it whole. The output folder must not exist (never overwritten).
    Use as a context manager or call :meth:`close`; a closed bag is complete and valid.
    ``compression`` (one of :data:`halo_ros.tools.mcap.COMPRESSIONS`) compresses MCAP chunks;
    sqlite3 takes only ``none``.
    """

    def __init__(self, path: str | Path, storage: str = "mcap", flush_interval: float = 1.0,
                 chunk_size: int = 1 << 20, fsync: bool = True,
                 compression: str = "none") -> None:
        if storage not in STORAGES:
            raise BagError(f"unknown storage {storage!r} (choose {', '.join(STORAGES)})")
        if compression not in COMPRESSIONS or (storage != "mcap" and compression != "none"):
            raise BagError(f"compression {compression!r} is not one of "
                           f"{', '.join(COMPRESSIONS)} (mcap) or none (sqlite3)")
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"{self.path}: already exists, not overwriting")
        self.storage = storage
        self._lock = threading.Lock()
        self.topics: dict[str, TopicRecord] = {}
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        kind = _McapStorage if storage == "mcap" else _SqliteStorage
        self.file = self.path / f"{self.path.name}{kind.suffix}"
        try:
            self.path.mkdir(parents=True)
            self._store: _McapStorage | _SqliteStorage = kind(self.file, flush_interval,
                                                              chunk_size, fsync, compression)
        except Exception as exc:  # noqa: BLE001 - folder creation / storage errors: one line
            raise BagError(f"{self.path}: cannot create bag: {exc}") from None
        self._open = True
        self.failed = ""            # the one-line reason once a write failed
        self.closed_whole = False   # closed with index and metadata.yaml

    def add_topic(self, name: str, msgtype: str, qos: Iterable[QosSpec] = (),
                  type_hash: str | None = None) -> TopicRecord:
        """Register a topic (absolute name) and return its record; again for the same is a no-op.

        ``type_hash`` is the RIHS01 the publishers announced; when it differs from the installed
        definition's hash the announced one is stored (the definition text is still written).
        The topic is in the file (flushed) when this returns.
        """
        with self._lock:
            if name in self.topics:
                return self.topics[name]
            if not self._open:
                raise BagError(f"{self.path}: bag is closed")
            if self.failed:
                raise BagError(self.failed)
            msgdef, rihs = type_definition(msgtype)
            rec = TopicRecord(name, msgtype, type_hash or rihs, tuple(qos))
            try:
                rec.connection = self._store.add(rec, msgdef)
            except (OSError, sqlite3.Error) as exc:
                raise self._failed(exc) from None
            self.topics[name] = rec
            return rec

    def _failed(self, exc: BaseException) -> BagError:
        """A write error (disk full, I/O error): the writer takes no more messages; the file
        ends with the last complete write. Returns the one-line BagError to raise."""
        if not self.failed:
            why = getattr(exc, "strerror", None) or str(exc)
            self.failed = f"{self.path}: writing failed: {why}"
            # the lost chunk (MCAP) or transaction (sqlite3) is not counted
            counts = (self._store.w.counts if isinstance(self._store, _McapStorage)
                      else self._store.counts)
            for rec in self.topics.values():
                rec.count = counts.get(rec.connection, 0)
        return BagError(self.failed)

    def write(self, topic: str, timestamp_ns: int, data: bytes, now: float | None = None) -> None:
        """Append one serialized message of a registered topic. ``now`` (s, the writer's
        clock) drives the flush time bound. BagError once writing failed (see ``failed``)."""
        with self._lock:
            if not self._open:
                raise BagError(f"{self.path}: bag is closed")
            if self.failed:
                raise BagError(self.failed)
            rec = self.topics[topic]
            t = int(timestamp_ns)
            rec.count += 1
            try:
                self._store.write(rec.connection, t, bytes(data), now)
            except (OSError, sqlite3.Error) as exc:
                raise self._failed(exc) from None
            if self.first_ns is None or t < self.first_ns:
                self.first_ns = t
            if self.last_ns is None or t > self.last_ns:
                self.last_ns = t

    def write_many(self, messages: Sequence[tuple[str, int, bytes]]) -> None:
        """:meth:`write` of each (topic, timestamp ns, serialized message) in turn (no ``now``),
        under one lock and in one call to the storage: the same bag as the single writes (after
        a write error the bag's start and end times are those before the batch)."""
        with self._lock:
            if not self._open:
                raise BagError(f"{self.path}: bag is closed")
            if self.failed:
                raise BagError(self.failed)
            topics = self.topics
            first, last = self.first_ns, self.last_ns
            batch = []
            for topic, timestamp_ns, data in messages:
                rec = topics[topic]
                t = int(timestamp_ns)
                rec.count += 1
                batch.append((rec.connection, t, bytes(data)))
                if first is None or t < first:
                    first = t
                if last is None or t > last:
                    last = t
            try:
                self._store.write_many(batch)
            except (OSError, sqlite3.Error) as exc:
                raise self._failed(exc) from None
            self.first_ns, self.last_ns = first, last

    def poll(self, now: float) -> bool:
        """Flush what is older than ``flush_interval`` at ``now`` (s); True if something was
        written. Call it on a timer so a quiet topic's last messages are saved too."""
        with self._lock:
            if not self._open or self.failed:
                return False
            try:
                return self._store.poll(now)
            except (OSError, sqlite3.Error) as exc:
                raise self._failed(exc) from None

    @property
    def pending(self) -> int:
        """Messages not yet flushed (what a crash now would lose)."""
        return self._store.pending if self._open else 0

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        return sum(r.count for r in self.topics.values())

    def metadata(self) -> dict[str, Any]:
        """The metadata.yaml content for what was written so far."""
        return metadata_dict(self.storage, self.file.name, list(self.topics.values()),
                             self.first_ns, self.last_ns)

    def close(self) -> None:
        """Flush, write the index and metadata.yaml. Idempotent. After a write error it tries
        the same (without the messages that could not be written) and, if the disk still
        refuses, leaves the bag as a crash would (``halo_bag_recover`` makes it whole): True
        in ``closed_whole`` when the bag was closed with its index and metadata."""
        with self._lock:
            if not self._open:
                return
            self._open = False
            meta = self.metadata()
            try:
                self._store.close(yaml.safe_dump(meta["rosbag2_bagfile_information"],
                                                 default_flow_style=False,
                                                 sort_keys=False).strip())
                write_metadata(self.path, meta)
            except (OSError, sqlite3.Error) as exc:
                if not self.failed:
                    raise BagError(f"{self.path}: closing failed: "
                                   f"{getattr(exc, 'strerror', None) or exc}") from None
                with contextlib.suppress(Exception):
                    self._store.abandon()
                return
            self.closed_whole = True

    def abandon(self) -> None:
        """Stop as a crash would: what is not flushed is lost, no index, no metadata.yaml."""
        with self._lock:
            if self._open:
                self._open = False
                self._store.abandon()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------- reading
@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag (``count``: its readable messages)."""

    name: str
    msgtype: str
    count: int
    type_hash: str
    qos: tuple[QosSpec, ...]


@dataclass(frozen=True)
class BagInfo:
    """Summary of a bag (what ``ros2 bag info`` shows). Times in ns.

    ``damage`` lists what failed its checks (damaged chunks and the messages they held);
    ``message_count`` and the topic counts are the readable messages.
    """

    path: Path
    storage: str
    start_ns: int
    end_ns: int
    message_count: int
    topics: dict[str, TopicInfo]
    damage: Damage = field(default_factory=Damage)

    @property
    def duration_s(self) -> float:
        """Time between the first and the last message, s."""
        return max(0, self.end_ns - self.start_ns) * 1e-9

    @property
    def damaged(self) -> bool:
        """True when some of the bag could not be read (messages lost)."""
        return not self.damage.ok


@dataclass(frozen=True)
class BagMessage:
    """One recorded message: topic, type, receive time (ns) and the raw CDR bytes."""

    topic: str
    msgtype: str
    timestamp_ns: int
    data: bytes


#: What a user runs to make an unfinished (killed recorder) bag readable.
RECOVER_HINT = "recover it with: halo_bag_recover {path}  (or bag_player --recover {path})"


def _fail(path: Path, exc: BaseException) -> BagError:
    text = " ".join(str(exc).split()) or type(exc).__name__
    if len(text) > 200:
        text = text[:197] + "..."
    return BagError(f"{path}: not a readable rosbag2 bag ({type(exc).__name__}: {text})")


def _storage_file(path: Path) -> Path | None:
    if path.is_file():
        return path
    files = sorted(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
    return files[0] if files else None


def _check_one_file(path: Path, meta: dict[str, Any] | None) -> None:
    """BagError for a bag folder split into several MCAP files (``ros2 bag record
    --max-bag-size``): reading or recovering one of them would drop the others silently."""
    listed = [str(f) for f in (meta or {}).get("relative_file_paths") or []]
    files = sorted({*(p.name for p in path.iterdir() if p.suffix == ".mcap"),
                    *(f for f in listed if f.endswith(".mcap"))})
    if len(files) > 1:
        raise BagError(f"{path}: a bag split into {len(files)} files ({', '.join(files)}): "
                       "halo_ros reads bags of one MCAP file")


def _read_metadata(path: Path) -> dict[str, Any] | None:
    meta = path / "metadata.yaml"
    if not meta.is_file():
        return None
    try:
        data = yaml.safe_load(meta.read_text(encoding="utf-8"))
        info = data["rosbag2_bagfile_information"]
        if not isinstance(info, dict):
            raise TypeError("rosbag2_bagfile_information is not a mapping")
        return info
    except Exception as exc:  # noqa: BLE001 - any malformed YAML: one line
        raise BagError(f"{path}: bad metadata.yaml ({type(exc).__name__}: "
                       f"{' '.join(str(exc).split())[:150]}); halo_bag_recover {path} "
                       "rebuilds it") from None


class BagReader:
    """Open a rosbag2 bag (folder, or a single .mcap/.db3 file) for reading.

    MCAP through :class:`halo_ros.tools.mcap.McapFile`: every chunk's CRC is checked at open, a
    damaged chunk is skipped and counted in ``info.damage`` (the rest reads normally). sqlite3
    through rosbags (``PRAGMA quick_check`` at open). A folder without ``metadata.yaml`` is an
    unfinished bag: refused with the recovery command (see :func:`recover_bag`). Every error is
    a :class:`BagError`. Deserialization uses the standard Jazzy types, else the definitions
    stored in the bag.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise BagError(f"{self.path}: no such bag")
        if not self.path.is_dir() and not self.path.is_file():  # a device, a FIFO: never read
            raise BagError(f"{self.path}: neither a bag folder nor a file")
        self._mcap: McapFile | None = None
        self._reader: Any = None
        meta = None
        try:
            if self.path.is_dir():
                meta = _read_metadata(self.path)
                if meta is None:
                    hint = (" (its recorder was killed before closing it): "
                            + RECOVER_HINT.format(path=self.path)
                            ) if _storage_file(self.path) else ""
                    raise BagError(f"{self.path}: no metadata.yaml (not a rosbag2 bag, or "
                                   f"unfinished{hint})")
            file = _storage_file(self.path)
            if file is None:
                raise BagError(f"{self.path}: no .mcap or .db3 file in the bag")
            if self.path.is_dir():
                _check_one_file(self.path, meta)
        except OSError as exc:  # an unreadable folder (permissions)
            raise BagError(f"{self.path}: cannot read: {exc.strerror or exc}") from None
        try:
            if file.suffix == ".mcap" or (meta or {}).get("storage_identifier") == "mcap":
                self._mcap = McapFile(file)
                if not self._mcap.finished:
                    raise McapError("unfinished or truncated MCAP file (no valid footer): "
                                    + RECOVER_HINT.format(path=self.path))
                self.info = self._mcap_info(meta or _embedded_metadata(self._mcap))
            else:
                self.info = self._open_rosbags()
        except BagError:
            self.close()
            raise
        except Exception as exc:  # noqa: BLE001 - corrupt/truncated files raise many types
            self.close()
            raise _fail(self.path, exc) from None

    def _mcap_info(self, meta: dict[str, Any]) -> BagInfo:
        m = self._mcap
        assert m is not None
        hashes = {t["topic_metadata"]["name"]: t["topic_metadata"].get("type_description_hash",
                                                                       "")
                  for t in meta.get("topics_with_message_count") or []}
        counts = m.counts()
        topics = {}
        self._conns: dict[int, tuple[str, str]] = {}
        for cid, ch in sorted(m.channels.items()):
            if ch.encoding != "cdr":  # the ros2 profile's only message encoding
                raise BagError(f"{self.path}: {ch.topic}: message encoding {ch.encoding!r}, "
                               "not cdr (not a ROS 2 recording of it)")
            schema = m.schemas.get(ch.schema_id)
            msgtype = schema.name if schema else ""
            self._conns[cid] = (ch.topic, msgtype)
            prev = topics.get(ch.topic)
            if prev is not None and prev.msgtype != msgtype:
                raise BagError(f"{self.path}: {ch.topic}: recorded with several types "
                               f"({', '.join(sorted((prev.msgtype, msgtype)))}); halo_ros "
                               "reads one type per topic")
            qos = _qos_from_text(ch.metadata.get("offered_qos_profiles", ""))
            h = ch.metadata.get("topic_type_hash") or hashes.get(ch.topic, "")
            n = counts.get(cid, 0) + (prev.count if prev else 0)
            topics[ch.topic] = TopicInfo(ch.topic, msgtype, n, h,
                                         (prev.qos if prev else ()) + qos)
        span = m.time_range()
        count = sum(counts.values())
        start, end = span if span else (0, 0)
        return BagInfo(self.path, "mcap", start, end, count, topics,
                       _with_recorded_damage(m.damage, meta))

    def _open_rosbags(self) -> BagInfo:
        from rosbags.highlevel import AnyReader

        file = _storage_file(self.path)
        damage = Damage()
        if file is not None and file.suffix == ".db3":
            damage = _sqlite_check(file)
        self._reader = AnyReader([self.path], default_typestore=jazzy_typestore())
        self._reader.open()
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
        count = int(r.message_count)
        start = int(r.start_time) if count else 0
        end = int(r.end_time) - 1 if count else 0
        return BagInfo(self.path, "sqlite3", start, end, count, topics, damage)

    def messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                 stop_ns: int | None = None) -> Iterator[BagMessage]:
        """Readable messages in time order, optionally only some topics and [start_ns, stop_ns).
        Damaged MCAP chunks are skipped (they are counted in ``info.damage``)."""
        wanted = None if topics is None else set(topics)
        try:
            if self._mcap is not None:
                ids = {cid for cid, (t, _) in self._conns.items()
                       if wanted is None or t in wanted}
                if not ids:
                    return
                for cid, t, raw in self._mcap.messages(ids, start_ns, stop_ns):
                    topic, msgtype = self._conns[cid]
                    yield BagMessage(topic, msgtype, int(t), raw)
                return
            conns = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
            if not conns:
                return
            for conn, t, raw in self._reader.messages(conns, start=start_ns, stop=stop_ns):
                yield BagMessage(conn.topic, conn.msgtype, int(t), bytes(raw))
        except BagError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise _fail(self.path, exc) from None

    def _ensure_type(self, msgtype: str) -> None:
        store = jazzy_typestore()
        if msgtype in store.fielddefs or self._mcap is None:
            return
        schema = next((s for s in self._mcap.schemas.values() if s.name == msgtype), None)
        if schema is None:
            return
        with _LOCK:
            text = schema.data.decode()
            typs = (get_types_from_idl(text) if schema.encoding == "ros2idl"
                    else get_types_from_msg(text, msgtype))
            store.register(typs)

    def deserialize(self, msg: BagMessage) -> Any:
        """The rosbags message object of a recorded message (fields as in the .msg)."""
        try:
            if self._mcap is not None:
                self._ensure_type(msg.msgtype)
                return jazzy_typestore().deserialize_cdr(msg.data, msg.msgtype)
            return self._reader.deserialize(msg.data, msg.msgtype)
        except Exception as exc:  # noqa: BLE001
            raise BagError(f"{self.path}: cannot decode a {msg.msgtype} message on {msg.topic} "
                           f"at t={msg.timestamp_ns} ns ({type(exc).__name__}: {exc})") from None

    def close(self) -> None:
        """Release the files."""
        try:
            if self._mcap is not None:
                self._mcap.close()
            if self._reader is not None:
                self._reader.close()
        except Exception:  # noqa: BLE001,S110 - closing a broken reader must not mask the error
            pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _embedded_metadata(m: McapFile) -> dict[str, Any]:
    """The rosbag2 metadata an MCAP file carries in itself (a file read without its folder's
    metadata.yaml); {} when it has none that parses."""
    try:
        meta = yaml.safe_load(m.rosbag2_metadata) if m.rosbag2_metadata else {}
    except yaml.YAMLError:
        return {}
    return meta if isinstance(meta, dict) else {}


def _with_recorded_damage(damage: Damage, meta: dict[str, Any]) -> Damage:
    """``damage`` plus what a recovery left out (recorded in metadata.yaml's custom_data), so a
    recovered bag still says it lost messages."""
    custom = meta.get("custom_data") or {}
    if not isinstance(custom, dict) or DAMAGE_KEY not in custom:
        return damage
    try:
        lost = int(custom.get(LOST_KEY, "0"))
    except ValueError:
        lost = 0
    return replace(damage, earlier=str(custom[DAMAGE_KEY]), earlier_lost=lost)


def _sqlite_check(file: Path) -> Damage:
    """sqlite's own page check of a .db3 (read-only); damage as unknown loss."""
    try:
        con = sqlite3.connect(f"file:{file}?mode=ro", uri=True)
        try:
            rows = con.execute("PRAGMA quick_check").fetchall()
        finally:
            con.close()
    except sqlite3.DatabaseError as exc:
        return Damage(chunks=[DamagedChunk(0, f"sqlite: {exc}", None)])
    if rows == [("ok",)]:
        return Damage()
    return Damage(chunks=[DamagedChunk(0, f"sqlite: {rows[0][0]}", None)])


def bag_info(path: str | Path) -> BagInfo:
    """Summary of a bag (topics, types, counts, offered QoS, time range, damage)."""
    with BagReader(path) as r:
        return r.info


def read_messages(path: str | Path, topics: Iterable[str] | None = None) -> list[BagMessage]:
    """Every readable message of a bag (optionally some topics), in time order."""
    with BagReader(path) as r:
        return list(r.messages(topics))


def format_info(info: BagInfo) -> str:
    """A ``ros2 bag info``-like text block (with a damage line when the bag is damaged)."""
    lines = [f"bag:       {info.path}", f"storage:   {info.storage}",
             f"duration:  {info.duration_s:.3f} s", f"messages:  {info.message_count}"]
    if info.damaged:
        lines.append(f"DAMAGED:   {info.damage.describe()}")
    lines.append("topics:")
    width = max((len(n) for n in info.topics), default=0)
    for name in sorted(info.topics):
        t = info.topics[name]
        dur = t.qos[0].durability if t.qos else "-"
        lines.append(f"  {name:<{width}}  {t.count:>7}  {t.msgtype}  ({dur})")
    return "\n".join(lines)


# -------------------------------------------------------------------- recovery
@dataclass(frozen=True)
class Recovery:
    """What :func:`recover_bag` found and kept. Counts are messages."""

    path: Path
    storage: str
    recovered: int
    damage: Damage
    already_complete: bool = False

    def describe(self) -> str:
        """One line for the user."""
        if self.already_complete:
            return f"{self.path}: already complete ({self.recovered} messages), nothing to do"
        tail = f", {self.damage.truncated_bytes} bytes of an unfinished chunk dropped" if (
            self.damage.truncated_bytes) else ""
        dmg = "" if self.damage.ok else f", {self.damage.describe()}"
        return f"{self.path}: recovered {self.recovered} messages ({self.storage}){dmg}{tail}"


def recover_bag(path: str | Path) -> Recovery:
    """Make an unfinished bag (recorder killed) whole, like ``ros2 bag reindex``.

    MCAP: the chunks that survived (CRC verified) are rewritten into a complete file with
    summary, index and footer, compressed as the original (an incomplete last chunk is dropped;
    the original file is kept as ``<name>.mcap.orig``); ``path`` may be such a file alone
    (no metadata.yaml is written then). sqlite3: the database (sqlite rolls back an
    uncommitted transaction) gets its metadata row. Then ``metadata.yaml`` is rebuilt.
    A bag that already has a ``metadata.yaml`` that parses and a complete file is left alone.
    """
    path = Path(path)
    lone = path.is_file() and path.suffix == ".mcap"
    if not path.is_dir() and not lone:
        raise BagError(f"{path}: not a bag folder (nor a .mcap file)")
    file = path if lone else _storage_file(path)
    if file is None:
        raise BagError(f"{path}: no .mcap or .db3 file to recover")
    has_meta = not lone and _has_metadata(path)
    if not lone:
        _check_one_file(path, _read_metadata(path) if has_meta else None)
    if file.suffix == ".db3":
        return _recover_sqlite(path, file, has_meta)
    if being_written(file):
        raise BagError(f"{path}: {file.name} is being written (its recorder is still running): "
                       "stop the recorder, it closes the bag itself")
    try:
        src = McapFile(file)
    except McapError as exc:
        raise BagError(f"{path}: cannot recover {file.name}: {exc}") from None
    try:
        if src.finished and (has_meta or lone):
            return Recovery(path, "mcap", sum(src.counts().values()), src.damage, True)
        tmp = file.with_suffix(".mcap.recovering")
        tmp.unlink(missing_ok=True)
        out = McapWriter(tmp, flush_interval=0.0, fsync=False, compression=_compression_of(src))
        sid_map = {sid: out.add_schema(s.name, s.encoding, s.data)
                   for sid, s in sorted(src.schemas.items())}
        cid_map: dict[int, int] = {}
        recs: dict[int, TopicRecord] = {}
        for cid, ch in sorted(src.channels.items()):
            cid_map[cid] = out.add_channel(ch.topic, sid_map.get(ch.schema_id, 0), ch.encoding,
                                           ch.metadata)
            schema = src.schemas.get(ch.schema_id)
            recs[cid] = TopicRecord(ch.topic, schema.name if schema else "",
                                    ch.metadata.get("topic_type_hash", ""),
                                    _qos_from_text(ch.metadata.get("offered_qos_profiles", "")))
        first = last = None
        for cid, t, data in src.messages():
            if cid not in cid_map:
                continue
            out.write(cid_map[cid], t, data)
            recs[cid].count += 1
            first = t if first is None else min(first, t)
            last = t if last is None else max(last, t)
        custom = None if src.damage.ok else {DAMAGE_KEY: src.damage.describe(),
                                             LOST_KEY: str(src.damage.lost_messages)}
        meta = metadata_dict("mcap", file.name, list(recs.values()), first, last, custom)
        out.close(yaml.safe_dump(meta["rosbag2_bagfile_information"], default_flow_style=False,
                                 sort_keys=False).strip())
        damage = src.damage
    finally:
        src.close()
    orig = file.with_suffix(".mcap.orig")
    if not orig.exists():  # the original under a second name; the bag keeps its file
        try:
            os.link(file, orig)
        except OSError:  # a file system without hard links
            shutil.copy2(file, orig)
    tmp.replace(file)  # one rename: the bag has its old or its new file at every moment
    if not lone:
        write_metadata(path, meta)
    return Recovery(path, "mcap", sum(r.count for r in recs.values()), damage)


def _has_metadata(path: Path) -> bool:
    """True when the bag folder has a metadata.yaml that parses (one that does not is
    rebuilt by the recovery like a missing one)."""
    try:
        return _read_metadata(path) is not None
    except BagError:
        return False


def _compression_of(src: McapFile) -> str:
    """The compression of a file's first readable chunk (what its recovery keeps)."""
    return next((compression_name(c.compression) for c in src.good_chunks if not c.bare), "none")


def _recover_sqlite(path: Path, file: Path, has_meta: bool) -> Recovery:
    try:
        con = sqlite3.connect(str(file))  # a hot journal is rolled back here
        try:
            topics = con.execute("SELECT id, name, type, offered_qos_profiles, "
                                 "type_description_hash FROM topics ORDER BY id").fetchall()
            counts = dict(con.execute("SELECT topic_id, COUNT(*) FROM messages GROUP BY "
                                      "topic_id").fetchall())
            lo, hi = con.execute("SELECT MIN(timestamp), MAX(timestamp) FROM messages").fetchone()
            recs = []
            for tid, name, msgtype, qos_text, type_hash in topics:
                recs.append(TopicRecord(name, msgtype, type_hash, _qos_from_text(qos_text),
                                        int(counts.get(tid, 0))))
            meta = metadata_dict("sqlite3", file.name, recs, lo, hi)
            total = sum(r.count for r in recs)
            if has_meta:
                return Recovery(path, "sqlite3", total, Damage(), True)
            if not con.execute("SELECT COUNT(*) FROM metadata").fetchone()[0]:
                with con:
                    con.execute("INSERT INTO metadata(metadata_version, metadata) VALUES(?, ?)",
                                (BAG_VERSION, yaml.safe_dump(meta["rosbag2_bagfile_information"],
                                                             sort_keys=False).strip()))
        finally:
            con.close()
    except sqlite3.DatabaseError as exc:
        raise BagError(f"{path}: cannot recover {file.name}: sqlite: {exc}") from None
    write_metadata(path, meta)
    return Recovery(path, "sqlite3", total, _sqlite_check(file))


def recover_main(argv: list[str] | None = None) -> int:
    """``halo_bag_recover BAG [BAG ...]``: rebuild unfinished bags. Exit 0 all recovered and
    undamaged, 3 recovered with damaged parts skipped, 1 a bag could not be recovered."""
    import argparse

    ap = argparse.ArgumentParser(
        prog="halo_bag_recover", formatter_class=argparse.RawDescriptionHelpFormatter,
        description=("Make bags left by a killed recorder readable again (rebuild the MCAP "
                     "index/summary or the sqlite metadata, and metadata.yaml), like ros2 bag "
                     "reindex."),
        epilog=("Input: rosbag2 bag folders (MCAP .mcap or sqlite3 .db3 storage), e.g. left by\n"
                "a killed bag_recorder, or lone .mcap files. Output: each bag rewritten in place\n"
                "(index, summary, metadata.yaml of a folder; the original kept as .mcap.orig);\n"
                "one line per bag on stdout saying what was recovered.\n\n"
                "Exit codes:\n"
                "  0  every bag recovered, nothing damaged\n"
                "  1  a bag could not be recovered (the reason on stderr)\n"
                "  2  bad command line\n"
                "  3  recovered, with damaged parts skipped (their messages are lost)\n"))
    ap.add_argument("bags", nargs="+", help="bag folders (or .mcap files)")
    args = ap.parse_args(argv)
    code = 0
    for bag in args.bags:
        try:
            rec = recover_bag(bag)
        except BagError as exc:
            print(f"halo_bag_recover: error: {exc}", file=sys.stderr)
            code = 1
            continue
        print(rec.describe(), flush=True)
        if not rec.damage.ok and code == 0:
            code = 3
    return code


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
