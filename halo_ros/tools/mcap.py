"""MCAP (ros2 profile) files written to survive a crash and read back with their damage counted.

Pure Python, no clock: the writer is told the time (``now``, s, any monotonic origin).

Layout written (MCAP v0, https://mcap.dev/spec; what ``rosbags``, ``ros2 bag`` and the ``mcap``
library read)
- Magic, Header (profile ``ros2``). Schema and Channel records at the top level of the data
  section, each written and flushed when the topic is added (so a crash never loses a topic).
- Messages are collected into a Chunk that is closed when it holds ``chunk_size`` bytes of
  records (before compression) or when ``flush_interval`` s have passed since its first message
  (:meth:`McapWriter.poll`): the Chunk record, compressed with one of :data:`CODECS`
  (``none`` by default), with ``uncompressed_crc`` = CRC-32 of its records, and its
  MessageIndex records are written in one piece, flushed, and (``fsync``) synced. A ``kill -9``
  therefore loses at most the open chunk: the last ``flush_interval`` s, compressed or not.
- :meth:`McapWriter.close` writes DataEnd (CRC of the data section), the summary (schemas,
  channels, chunk indexes, the rosbag2 metadata record, statistics, summary offsets) and the
  Footer with the summary CRC.

Reading (:class:`McapFile`): any ros2-profile file, from this writer or another (chunked or not,
compressed with any of :data:`CODECS`, with or without summary and indexes).
- With a footer whose summary has chunk indexes, they give every chunk and its message count per
  channel. Otherwise (an unfinished file, a summary without chunk indexes, no summary, messages
  outside chunks) the data section is scanned record by record; a record that does not parse is
  skipped by searching for the next chunk whose CRC verifies.
- Every chunk is decompressed and its CRC checked at open. A damaged chunk is skipped: its
  messages are counted as lost (from the chunk index or the MessageIndex records after it;
  ``None`` when neither survived) and listed in :attr:`McapFile.damage`. Schema and Channel
  records inside chunks (where other writers put them) are read too.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import heapq
import mmap
import os
import struct
import zlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import BinaryIO

import lz4.frame
import zstandard

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 1, 2, 3, 4, 5, 6
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_STATISTICS, OP_METADATA = 7, 8, 11, 12
OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_DATA_END = 13, 14, 15
_KNOWN_OPS = set(range(1, 16))
#: Largest record accepted while scanning, bytes (a longer length field is garbage).
MAX_RECORD = 1 << 32
#: Messages outside chunks are read in runs of about this many bytes (like a chunk).
BARE_RUN = 1 << 20


class McapError(Exception):
    """A file is not a readable MCAP file (message: one line, without the path)."""


# ------------------------------------------------------------------------ compression
@dataclass(frozen=True)
class Codec:
    """A chunk compression: its name in the Chunk record and its two directions.
    ``decompress(data, limit)`` gives at most ``limit + 1`` bytes: a chunk that holds more
    than its record says is damaged, and is never decompressed whole (a few KB of zstd can
    make gigabytes)."""

    field: str                                  # the Chunk record's ``compression`` string
    compress: Callable[[bytes], bytes]
    decompress: Callable[[bytes, int], bytes]


#: Output of a chunk decompressed per step, bytes (the size field may be garbage: never
#: allocated at once).
_STEP = 1 << 24


def _zstd_decompress(data: bytes, limit: int) -> bytes:
    # streaming: a frame without a content size needs no output bound, a damaged size field
    # allocates nothing, and the output stops past ``limit``
    reader = zstandard.ZstdDecompressor().stream_reader(data)
    out = bytearray()
    while len(out) <= limit and (part := reader.read(min(_STEP, limit + 1 - len(out)))):
        out += part
    return bytes(out)


def _lz4_decompress(data: bytes, limit: int) -> bytes:
    dec = lz4.frame.LZ4FrameDecompressor()
    out = bytearray(dec.decompress(data, max_length=min(_STEP, limit + 1)))
    while len(out) <= limit and not dec.eof and not dec.needs_input:
        out += dec.decompress(b"", max_length=min(_STEP, limit + 1 - len(out)))
    return bytes(out)


#: Chunk compressions by their user-facing name (the recorder's ``compression`` parameter).
CODECS: dict[str, Codec] = {
    "none": Codec("", bytes, lambda d, _limit: bytes(d)),
    "zstd": Codec("zstd", lambda d: zstandard.ZstdCompressor().compress(d), _zstd_decompress),
    "lz4": Codec("lz4", lz4.frame.compress, _lz4_decompress),
}
COMPRESSIONS = tuple(CODECS)
_BY_FIELD = {c.field: name for name, c in CODECS.items()}


def codec(name: str) -> Codec:
    """The codec of a user-facing name (``none``, ``zstd``, ``lz4``); McapError otherwise."""
    if name not in CODECS:
        raise McapError(f"unknown compression {name!r} (choose {', '.join(COMPRESSIONS)})")
    return CODECS[name]


def compression_name(field_value: str) -> str:
    """The user-facing name of a Chunk record's ``compression`` string; McapError if unknown."""
    if field_value not in _BY_FIELD:
        raise McapError(f"unsupported chunk compression {field_value!r}")
    return _BY_FIELD[field_value]


# ------------------------------------------------------------------------- encoding
def _u16(v: int) -> bytes:
    return struct.pack("<H", v)


def _u32(v: int) -> bytes:
    return struct.pack("<I", v)


def _u64(v: int) -> bytes:
    return struct.pack("<Q", v)


def _str(s: str) -> bytes:
    b = s.encode()
    return _u32(len(b)) + b


def _map(d: dict[str, str]) -> bytes:
    body = b"".join(_str(k) + _str(v) for k, v in d.items())
    return _u32(len(body)) + body


#: a message record's opcode, length and fixed fields (channel, sequence, log and publish time)
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_FIELDS = 2 + 4 + 8 + 8  # bytes of the fixed fields


def record(op: int, body: bytes) -> bytes:
    """One MCAP record: opcode, u64 length, body."""
    return bytes([op]) + _u64(len(body)) + body


def _schema_body(sid: int, name: str, encoding: str, data: bytes) -> bytes:
    return _u16(sid) + _str(name) + _str(encoding) + _u32(len(data)) + data


def _channel_body(cid: int, sid: int, topic: str, encoding: str,
                  metadata: dict[str, str]) -> bytes:
    return _u16(cid) + _u16(sid) + _str(topic) + _str(encoding) + _map(metadata)


class _Cursor:
    """Little-endian field reader over a buffer; IndexError/struct.error/UnicodeError on junk."""

    def __init__(self, buf: bytes | memoryview, pos: int = 0, end: int | None = None) -> None:
        self.buf, self.pos = buf, pos
        self.end = len(buf) if end is None else end

    def take(self, n: int) -> bytes:
        if n < 0 or self.pos + n > self.end:
            raise McapError("record shorter than its fields")
        out = bytes(self.buf[self.pos:self.pos + n])
        self.pos += n
        return out

    def u16(self) -> int:
        return struct.unpack("<H", self.take(2))[0]

    def u32(self) -> int:
        return struct.unpack("<I", self.take(4))[0]

    def u64(self) -> int:
        return struct.unpack("<Q", self.take(8))[0]

    def str(self) -> str:
        return self.take(self.u32()).decode()

    def map(self) -> dict[str, str]:
        sub = _Cursor(self.take(self.u32()))
        out = {}
        while sub.pos < sub.end:
            k = sub.str()
            out[k] = sub.str()
        return out


# -------------------------------------------------------------------------- writing
@dataclass
class _OpenChunk:
    start_ns: int = 2**63 - 1
    end_ns: int = 0
    opened_at: float | None = None  # `now` of its first message
    body: bytearray = field(default_factory=bytearray)
    index: dict[int, list[tuple[int, int]]] = field(default_factory=dict)
    count: int = 0


@dataclass(frozen=True)
class ChunkRef:
    """Where a chunk is and what it holds. Times ns, offsets/lengths bytes, counts per channel."""

    offset: int
    length: int            # whole Chunk record (opcode + length + body)
    start_ns: int
    end_ns: int
    counts: dict[int, int] | None  # messages per channel id, None if unknown
    index_offsets: dict[int, int] = field(default_factory=dict)
    index_length: int = 0
    compression: str = ""
    compressed_size: int = 0
    uncompressed_size: int = 0
    bare: bool = False  # Message records outside any Chunk (offset/length span them)

    @property
    def message_count(self) -> int | None:
        return None if self.counts is None else sum(self.counts.values())


class McapWriter:
    """Streaming ros2-profile MCAP writer with time- and size-bounded chunks (see module doc).

    ``flush_interval`` s (0 = only the size bound) and ``chunk_size`` bytes (of records, before
    compression) bound what a crash can lose; ``fsync`` also syncs each closed chunk to the disk
    (power loss, not only a crash). ``compression`` is a key of :data:`CODECS`.
    """

    def __init__(self, path: str | Path, chunk_size: int = 1 << 20, flush_interval: float = 1.0,
                 fsync: bool = True, library: str = "halo_ros", compression: str = "none") -> None:
        self.codec = codec(compression)
        self.path = Path(path)
        self.chunk_size = int(chunk_size)
        self.flush_interval = float(flush_interval)
        self.fsync = bool(fsync)
        # unbuffered: a failed write (disk full) leaves nothing half-buffered; _emit cuts the
        # file back to the last complete record
        self._f: BinaryIO = self.path.open("xb", buffering=0)
        # held until the file is closed: a recovery does not rebuild the file under its writer
        # (a file system without locks: no lock)
        with contextlib.suppress(OSError):
            fcntl.lockf(self._f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        self._crc = 0
        self._pos = 0
        self.schemas: dict[int, bytes] = {}    # id -> Schema record body
        self.channels: dict[int, bytes] = {}   # id -> Channel record body
        self.chunks: list[ChunkRef] = []
        self.counts: dict[int, int] = {}
        self.start_ns = 2**63 - 1
        self.end_ns = 0
        self._chunk = _OpenChunk()
        self.closed = False
        self._emit(MAGIC + record(OP_HEADER, _str("ros2") + _str(library)), sync=True)

    # -- low level
    def _emit(self, data: bytes, sync: bool = False) -> None:
        """Write ``data`` whole or not at all: on an OSError (a full disk) the file is cut back
        to where it was, so it ends with the last complete record, and the error is raised.
        A file deleted under the writer (its folder removed) is an OSError too: the writes
        would succeed into a file no one can open."""
        if os.fstat(self._f.fileno()).st_nlink == 0:
            raise OSError(errno.ENOENT, "the file was deleted while being written")
        view = memoryview(data)
        try:
            while view:
                n = self._f.write(view)
                if not n:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                view = view[n:]
            if sync and self.fsync:
                os.fsync(self._f.fileno())
        except OSError:
            with contextlib.suppress(OSError):
                self._f.truncate(self._pos)
                self._f.seek(self._pos)
            raise
        self._crc = zlib.crc32(data, self._crc)
        self._pos += len(data)

    # -- topics
    def add_schema(self, name: str, encoding: str, data: str | bytes) -> int:
        """Register a schema (e.g. ``ros2msg`` text); written at once. Returns its id (1, 2...)."""
        sid = len(self.schemas) + 1
        raw = data.encode() if isinstance(data, str) else bytes(data)
        self.schemas[sid] = _schema_body(sid, name, encoding, raw)
        self._emit(record(OP_SCHEMA, self.schemas[sid]), sync=True)
        return sid

    def add_channel(self, topic: str, schema_id: int, encoding: str = "cdr",
                    metadata: dict[str, str] | None = None) -> int:
        """Register a channel (topic); written at once. Returns its id (1, 2...)."""
        cid = len(self.channels) + 1
        self.channels[cid] = _channel_body(cid, schema_id, topic, encoding, metadata or {})
        self.counts[cid] = 0
        self._emit(record(OP_CHANNEL, self.channels[cid]), sync=True)
        return cid

    # -- messages
    def write(self, channel_id: int, log_time_ns: int, data: bytes,
              now: float | None = None) -> None:
        """Append one message (log time ns). ``now`` (s) starts the chunk's flush clock and
        closes the chunk when it is due (also see :meth:`poll`)."""
        if self.closed:
            raise McapError("writer is closed")
        if channel_id not in self.channels:
            raise McapError(f"unknown channel id {channel_id}")
        c = self._chunk
        t = int(log_time_ns)
        body = c.body
        entries = c.index.get(channel_id)
        if entries is None:
            entries = c.index[channel_id] = []
        entries.append((t, len(body)))
        # record(OP_MESSAGE, u16 channel, u32 sequence 0, u64 log time, u64 publish time, data)
        body += _MESSAGE_HEAD.pack(OP_MESSAGE, _MESSAGE_FIELDS + len(data), channel_id, 0, t, t)
        body += data
        c.start_ns = min(c.start_ns, t)
        c.end_ns = max(c.end_ns, t)
        c.count += 1
        if c.opened_at is None:
            c.opened_at = now
        self.counts[channel_id] += 1
        self.start_ns = min(self.start_ns, t)
        self.end_ns = max(self.end_ns, t)
        if len(body) >= self.chunk_size:
            self.close_chunk()
        elif now is not None:
            self.poll(now)

    def write_many(self, messages: Sequence[tuple[int, int, bytes]]) -> None:
        """:meth:`write` of each (channel id, log time ns, data) in turn, without ``now``: the
        same records, chunks and index as the single writes."""
        if self.closed:
            raise McapError("writer is closed")
        channels, counts, limit = self.channels, self.counts, self.chunk_size
        pack = _MESSAGE_HEAD.pack
        c = self._chunk
        body, index = c.body, c.index
        for channel_id, log_time_ns, data in messages:
            if channel_id not in channels:
                raise McapError(f"unknown channel id {channel_id}")
            t = int(log_time_ns)
            entries = index.get(channel_id)
            if entries is None:
                entries = index[channel_id] = []
            entries.append((t, len(body)))
            body += pack(OP_MESSAGE, _MESSAGE_FIELDS + len(data), channel_id, 0, t, t)
            body += data
            c.start_ns = min(c.start_ns, t)
            c.end_ns = max(c.end_ns, t)
            c.count += 1
            counts[channel_id] += 1
            self.start_ns = min(self.start_ns, t)
            self.end_ns = max(self.end_ns, t)
            if len(body) >= limit:
                self.close_chunk()
                c = self._chunk
                body, index = c.body, c.index

    def flush_due(self, now: float) -> bool:
        """True when the open chunk has messages older than ``flush_interval`` s at ``now``."""
        c = self._chunk
        if not c.count or self.flush_interval <= 0.0:
            return False
        if c.opened_at is None:
            c.opened_at = now
        # a clock that jumped back (sim time reset) flushes at once rather than never
        return now - c.opened_at >= self.flush_interval or now < c.opened_at

    def poll(self, now: float) -> bool:
        """Close the open chunk if it is due at ``now`` (s); True if one was written."""
        if self.closed or not self.flush_due(now):
            return False
        self.close_chunk()
        return True

    def close_chunk(self) -> None:
        """Write the open chunk (if any messages) and its message indexes, flushed and synced."""
        c = self._chunk
        if not c.count:
            return
        records = bytes(c.body)
        body = self.codec.compress(records)
        head = (_u64(c.start_ns) + _u64(c.end_ns) + _u64(len(records))
                + _u32(zlib.crc32(records)) + _str(self.codec.field) + _u64(len(body)))
        chunk = record(OP_CHUNK, head + body)
        offset = self._pos
        index_offsets: dict[int, int] = {}
        indexes = bytearray()
        for cid, entries in sorted(c.index.items()):
            index_offsets[cid] = offset + len(chunk) + len(indexes)
            arr = struct.pack(f"<{2 * len(entries)}Q", *(v for e in entries for v in e))
            indexes += record(OP_MESSAGE_INDEX, _u16(cid) + _u32(len(arr)) + arr)
        ref = ChunkRef(offset, len(chunk), c.start_ns, c.end_ns,
                       {cid: len(e) for cid, e in c.index.items()}, index_offsets, len(indexes),
                       self.codec.field, len(body), len(records))
        self._chunk = _OpenChunk()  # written or, on a write error, lost (never half-written)
        try:
            self._emit(chunk + bytes(indexes), sync=True)
        except OSError:
            for cid, entries in c.index.items():
                self.counts[cid] -= len(entries)
            raise
        self.chunks.append(ref)

    @property
    def pending(self) -> int:
        """Messages in the open chunk (what a crash now would lose)."""
        return self._chunk.count

    # -- closing
    def close(self, rosbag2_metadata: str = "") -> None:
        """Write the open chunk, DataEnd, the summary and the footer; close the file."""
        if self.closed:
            return
        self.close_chunk()
        meta_index = []
        if rosbag2_metadata:  # what ros2 bag's MCAP plugin stores: the metadata.yaml text
            at = self._pos
            rec = record(OP_METADATA, _str("rosbag2")
                         + _map({"serialized_metadata": rosbag2_metadata}))
            self._emit(rec)
            meta_index.append(_u64(at) + _u64(len(rec)) + _str("rosbag2"))
        self._emit(record(OP_DATA_END, _u32(self._crc)))
        summary = bytearray()
        groups: list[tuple[int, int, int]] = []
        start = self._pos

        def group(op: int, bodies: list[bytes]) -> None:
            if bodies:
                at = start + len(summary)
                for b in bodies:
                    summary.extend(record(op, b))
                groups.append((op, at, start + len(summary) - at))

        group(OP_SCHEMA, list(self.schemas.values()))
        group(OP_CHANNEL, list(self.channels.values()))
        group(OP_CHUNK_INDEX, [_chunk_index_body(c) for c in self.chunks])
        group(OP_METADATA_INDEX, meta_index)
        meta_count = len(meta_index)
        n = sum(self.counts.values())
        stats = (_u64(n) + _u16(len(self.schemas)) + _u32(len(self.channels)) + _u32(0)
                 + _u32(meta_count) + _u32(len(self.chunks))
                 + _u64(self.start_ns if n else 0) + _u64(self.end_ns if n else 0))
        counts = b"".join(_u16(cid) + _u64(k) for cid, k in sorted(self.counts.items()))
        group(OP_STATISTICS, [stats + _u32(len(counts)) + counts])
        offsets_start = start + len(summary)
        for op, at, length in groups:
            summary.extend(record(OP_SUMMARY_OFFSET, bytes([op]) + _u64(at) + _u64(length)))
        footer_head = bytes([OP_FOOTER]) + _u64(20) + _u64(start) + _u64(offsets_start)
        crc = zlib.crc32(footer_head, zlib.crc32(bytes(summary)))
        self._emit(bytes(summary) + footer_head + _u32(crc) + MAGIC, sync=True)
        self._f.close()
        self.closed = True

    def abandon(self) -> None:
        """Close the file as a crash would leave it (no open chunk, no summary). For tests."""
        if not self.closed:
            self._f.close()
            self.closed = True


def _chunk_index_body(c: ChunkRef) -> bytes:
    offs = b"".join(_u16(cid) + _u64(o) for cid, o in sorted(c.index_offsets.items()))
    return (_u64(c.start_ns) + _u64(c.end_ns) + _u64(c.offset) + _u64(c.length)
            + _u32(len(offs)) + offs + _u64(c.index_length) + _str(c.compression)
            + _u64(c.compressed_size) + _u64(c.uncompressed_size))


def being_written(path: str | Path) -> bool:
    """True while an :class:`McapWriter` of another process has the file open (its lock)."""
    with open(path, "rb") as f:
        try:
            fcntl.lockf(f.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError as exc:  # held, or a file system without locks (then: not known)
            return exc.errno in (errno.EAGAIN, errno.EACCES)
        fcntl.lockf(f.fileno(), fcntl.LOCK_UN)
    return False


# -------------------------------------------------------------------------- reading
@dataclass(frozen=True)
class Schema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class Channel:
    id: int
    schema_id: int
    topic: str
    encoding: str
    metadata: dict[str, str]


@dataclass(frozen=True)
class DamagedChunk:
    """A chunk that failed its check: where, why, how many messages it held (None: unknown)."""

    offset: int
    reason: str
    messages: int | None


@dataclass
class Damage:
    """What a file lost: damaged chunks, messages in them, unreadable bytes, a cut-off tail."""

    chunks: list[DamagedChunk] = field(default_factory=list)
    skipped_bytes: int = 0      # bytes that parsed as no record (resynchronised past)
    truncated_bytes: int = 0    # an incomplete record at the end of an unfinished file
    earlier: str = ""           # damage an earlier recovery left out (its describe() line)
    earlier_lost: int = 0       # messages that recovery left out

    @property
    def lost_messages(self) -> int:
        """Messages counted in damaged chunks (a lower bound if some counts are unknown)."""
        return sum(c.messages or 0 for c in self.chunks) + self.earlier_lost

    @property
    def unknown_loss(self) -> bool:
        """True when bytes were lost whose message count is not known."""
        return self.skipped_bytes > 0 or any(c.messages is None for c in self.chunks)

    @property
    def ok(self) -> bool:
        return not self.chunks and not self.skipped_bytes and not self.earlier

    def describe(self) -> str:
        """One line: damaged chunks and lost messages."""
        if self.ok:
            return "no damage"
        if self.earlier and not self.chunks and not self.skipped_bytes:
            return f"{self.earlier} (left out when the bag was recovered)"
        n = self.lost_messages
        lost = str(n) if not self.unknown_loss else f"at least {n}" if n else "an unknown number of"
        text = f"{len(self.chunks)} damaged chunk(s), {lost} message(s) lost"
        if self.skipped_bytes:
            text += f", {self.skipped_bytes} unreadable bytes skipped"
        if self.earlier:
            text += f"; earlier: {self.earlier}"
        return text


class McapFile:
    """An MCAP file opened for reading: schemas, channels, verified chunks, damage, messages.

    ``finished`` is False for a file without a valid footer (its writer never closed it).
    ``rosbag2_metadata``: the text of its ``rosbag2`` Metadata record (what ``ros2 bag`` and
    :meth:`McapWriter.close` store: the metadata.yaml content), "" without one.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._fh = self.path.open("rb")
        size = os.fstat(self._fh.fileno()).st_size
        self.buf: bytes | mmap.mmap = (mmap.mmap(self._fh.fileno(), 0, access=mmap.ACCESS_READ)
                                       if size else b"")
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.chunks: list[ChunkRef] = []
        self.damage = Damage()
        self.finished = False
        self.rosbag2_metadata = ""
        self._bad: set[int] = set()
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    # -- structure
    def _open(self) -> None:
        buf = self.buf
        if len(buf) < len(MAGIC) or bytes(buf[:8]) != MAGIC:
            raise McapError("not an MCAP file (bad magic)" if len(buf) else "empty file")
        if len(buf) < 17 or buf[8] != OP_HEADER:
            raise McapError("no MCAP header record")
        cur = _Cursor(buf, 9)
        n = cur.u64()
        hdr = _Cursor(cur.take(n))
        if hdr.str() != "ros2":
            raise McapError("MCAP profile is not ros2")
        self.data_start = cur.pos
        footer = self._footer()
        indexed = False
        if footer is not None:
            try:
                indexed = self._read_summary(*footer)
                self.finished = True
            except (McapError, struct.error, UnicodeError):
                self.schemas.clear()
                self.channels.clear()
                self.chunks.clear()
        if not indexed:
            self._scan(len(buf) if footer is None else footer[0] or footer[1])
        self._verify()

    def _footer(self) -> tuple[int, int] | None:
        """(summary start, 0 when there is no summary; footer start) from a valid footer."""
        buf = self.buf
        if len(buf) < self.data_start + 37 or bytes(buf[-8:]) != MAGIC:
            return None
        f = len(buf) - 37
        if buf[f] != OP_FOOTER or struct.unpack_from("<Q", buf, f + 1)[0] != 20:
            return None
        start, offsets, crc = struct.unpack_from("<QQI", buf, f + 9)
        if (start and not self.data_start <= start <= f) or (offsets and not start <= offsets <= f):
            return None
        if crc and zlib.crc32(bytes(buf[start or f:f + 25])) != crc:
            return None  # summary (or footer) damaged: scan the data section instead
        return start, f

    def _read_summary(self, start: int, end: int) -> bool:
        """Schemas, channels and chunk indexes of the summary; True if it indexes chunks."""
        if not start:
            return False
        cur = _Cursor(self.buf, start, end)
        while cur.pos < end:
            op = cur.take(1)[0]
            body = _Cursor(cur.take(cur.u64()))
            if op == OP_SCHEMA:
                self._schema(body)
            elif op == OP_CHANNEL:
                self._channel(body)
            elif op == OP_CHUNK_INDEX:
                self.chunks.append(self._chunk_index(body))
            elif op == OP_METADATA_INDEX:
                at, length = body.u64(), body.u64()
                if body.str() == "rosbag2" and at + length <= len(self.buf):
                    self._metadata(_Cursor(self.buf, at + 9, at + length))
        return bool(self.chunks)

    def _metadata(self, c: _Cursor) -> None:
        """A Metadata record's body: keeps ``rosbag2``'s serialized metadata."""
        if c.str() == "rosbag2":
            self.rosbag2_metadata = c.map().get("serialized_metadata", "")

    def _schema(self, c: _Cursor) -> None:
        sid = c.u16()
        name, enc = c.str(), c.str()
        self.schemas[sid] = Schema(sid, name, enc, c.take(c.u32()))

    def _channel(self, c: _Cursor) -> None:
        cid, sid = c.u16(), c.u16()
        topic, enc = c.str(), c.str()
        self.channels[cid] = Channel(cid, sid, topic, enc, c.map())

    @staticmethod
    def _chunk_index(c: _Cursor) -> ChunkRef:
        start, end, offset, length = c.u64(), c.u64(), c.u64(), c.u64()
        sub = _Cursor(c.take(c.u32()))
        offs = {}
        while sub.pos < sub.end:
            cid = sub.u16()
            offs[cid] = sub.u64()
        index_length = c.u64()
        compression = c.str()
        compressed, uncompressed = c.u64(), c.u64()
        # message counts from the MessageIndex record lengths (15 + 16 n bytes each); unknown
        # (counted at open) when the writer wrote no message indexes
        bounds = sorted((o, cid) for cid, o in offs.items())
        ends = [o for o, _ in bounds[1:]] + [offset + length + index_length]
        counts = {cid: (e - o - 15) // 16
                  for (o, cid), e in zip(bounds, ends, strict=True)} if offs else None
        return ChunkRef(offset, length, start, end, counts, offs, index_length, compression,
                        compressed, uncompressed)

    def _scan(self, end: int) -> None:
        """Walk the data section record by record (no summary to trust)."""
        buf, pos = self.buf, self.data_start
        last: ChunkRef | None = None
        while pos < end:
            if end - pos < 9:
                self.damage.truncated_bytes = end - pos
                return
            op = buf[pos]
            length = struct.unpack_from("<Q", buf, pos + 1)[0]
            if op not in _KNOWN_OPS or length > MAX_RECORD:
                nxt = self._skip_damage(pos, end)
                if nxt is None:
                    return
                last, pos = None, nxt
                continue
            if pos + 9 + length > end:
                # an incomplete last record: the writer was cut off (or the length is garbage)
                nxt = self._next_chunk(pos + 1, end)
                if nxt is None:
                    self.damage.truncated_bytes = end - pos
                    return
                self._lose(pos, nxt)
                last, pos = None, nxt
                continue
            body = _Cursor(buf, pos + 9, pos + 9 + length)
            try:
                if op == OP_SCHEMA:
                    self._schema(body)
                elif op == OP_CHANNEL:
                    self._channel(body)
                elif op == OP_CHUNK:
                    last = self._scanned_chunk(pos, 9 + length)
                    self.chunks.append(last)
                elif op == OP_MESSAGE_INDEX and last is not None:
                    cid = body.u16()
                    counts = {**(last.counts or {}), cid: body.u32() // 16}
                    self.chunks[-1] = last = replace(
                        last, counts=counts, index_offsets={**last.index_offsets, cid: pos},
                        index_length=last.index_length + 9 + length)
                elif op == OP_MESSAGE:
                    last = None
                    self._bare_message(pos, 9 + length)
                elif op == OP_METADATA:
                    self._metadata(body)
                elif op == OP_DATA_END:
                    return
            except (McapError, struct.error, UnicodeError):
                nxt = self._skip_damage(pos, end)
                if nxt is None:
                    return
                last, pos = None, nxt
                continue
            pos += 9 + length

    def _bare_message(self, pos: int, length: int) -> None:
        """Add a Message record outside any chunk to the run of such records it ends."""
        if length < 9 + _MESSAGE_FIELDS:
            raise McapError("message record too short")
        t = struct.unpack_from("<Q", self.buf, pos + 9 + 6)[0]
        run = self.chunks[-1] if self.chunks else None
        if (run is not None and run.bare and run.offset + run.length == pos
                and run.length < BARE_RUN):
            self.chunks[-1] = replace(run, length=run.length + length,
                                      start_ns=min(run.start_ns, t), end_ns=max(run.end_ns, t))
        else:
            self.chunks.append(ChunkRef(pos, length, t, t, None, bare=True))

    def _lose(self, pos: int, nxt: int | None) -> None:
        self.damage.skipped_bytes += (nxt if nxt is not None else len(self.buf)) - pos

    def _skip_damage(self, pos: int, end: int) -> int | None:
        """Count the bytes from a damaged record at ``pos`` to the next chunk that verifies as
        lost; that chunk's offset, or None when there is none before ``end``."""
        nxt = self._next_chunk(pos + 1, end)
        self._lose(pos, nxt)
        return nxt

    def _scanned_chunk(self, pos: int, length: int) -> ChunkRef:
        c = _Cursor(self.buf, pos + 9, pos + length)
        start, end, usize = c.u64(), c.u64(), c.u64()
        c.u32()
        comp = c.str()
        csize = c.u64()
        if c.pos + csize != pos + length:
            raise McapError("chunk data length does not match its record")
        return ChunkRef(pos, length, start, end, None, {}, 0, comp, csize, usize)

    def _next_chunk(self, pos: int, end: int) -> int | None:
        """Offset of the next Chunk record at/after ``pos`` whose CRC verifies, else None."""
        buf = self.buf
        while True:
            pos = buf.find(bytes([OP_CHUNK]), pos, end)
            if pos < 0:
                return None
            try:
                length = struct.unpack_from("<Q", buf, pos + 1)[0]
                if 40 <= length <= end - pos - 9:
                    ref = self._scanned_chunk(pos, 9 + length)
                    if self._check(ref) is None:
                        return pos
            except (McapError, struct.error, UnicodeError, ValueError):
                pass
            pos += 1

    def _chunk_records(self, ref: ChunkRef) -> bytes:
        """The uncompressed records of a chunk (or run of bare messages); McapError if it fails
        its checks."""
        buf = self.buf
        if ref.bare:
            return bytes(buf[ref.offset:ref.offset + ref.length])
        if ref.offset + ref.length > len(buf) or buf[ref.offset] != OP_CHUNK:
            raise McapError("chunk record missing")
        c = _Cursor(buf, ref.offset + 9, ref.offset + ref.length)
        if struct.unpack_from("<Q", buf, ref.offset + 1)[0] != ref.length - 9:
            raise McapError("chunk length differs from its index")
        c.u64()
        c.u64()
        usize, crc = c.u64(), c.u32()
        decompress = CODECS[compression_name(c.str())].decompress
        data = decompress(c.take(c.u64()), usize)
        if len(data) != usize:
            raise McapError("chunk size mismatch")
        if crc and zlib.crc32(data) != crc:
            raise McapError("chunk CRC mismatch")
        return data

    def _load(self, ref: ChunkRef) -> tuple[bytes | None, str | None]:
        """(records, None) of a chunk that passes its checks, else (None, why)."""
        try:
            return self._chunk_records(ref), None
        except McapError as exc:
            return None, str(exc)
        except Exception as exc:  # noqa: BLE001 - decompressors raise their own types
            return None, f"{type(exc).__name__}: {exc}"

    def _check(self, ref: ChunkRef) -> str | None:
        return self._load(ref)[1]

    def _verify(self) -> None:
        """Check every chunk; count the messages of those without a usable index."""
        for i, ref in enumerate(self.chunks):
            data, why = self._load(ref)
            if data is not None and (ref.counts is None
                                     or not ref.counts.keys() <= self.channels.keys()):
                try:
                    self.chunks[i] = replace(ref, counts=self._index_records(data))
                except (McapError, struct.error, UnicodeError) as exc:
                    why = str(exc) or type(exc).__name__
            if why is not None:
                self._bad.add(i)
                self.damage.chunks.append(DamagedChunk(ref.offset, why, ref.message_count))

    def _index_records(self, data: bytes) -> dict[int, int]:
        """Messages per channel in a chunk's records; its Schema and Channel records are read."""
        counts: dict[int, int] = {}
        for op, body, end in _records(data):
            if op == OP_MESSAGE:
                cid = struct.unpack_from("<H", data, body)[0]
                counts[cid] = counts.get(cid, 0) + 1
            elif op == OP_SCHEMA:
                self._schema(_Cursor(data, body, end))
            elif op == OP_CHANNEL:
                self._channel(_Cursor(data, body, end))
        return counts

    # -- contents
    @property
    def good_chunks(self) -> list[ChunkRef]:
        """Chunks that passed their checks, in file order."""
        return [c for i, c in enumerate(self.chunks) if i not in self._bad]

    def counts(self) -> dict[int, int]:
        """Readable messages per channel id."""
        out = dict.fromkeys(self.channels, 0)
        for c in self.good_chunks:
            for cid, n in (c.counts or {}).items():
                out[cid] = out.get(cid, 0) + n
        return out

    def time_range(self) -> tuple[int, int] | None:
        """(first, last) log time of the readable messages, ns; None if none."""
        good = [c for c in self.good_chunks if c.message_count]
        if not good:
            return None
        return min(c.start_ns for c in good), max(c.end_ns for c in good)

    def _iter_chunk(self, ref: ChunkRef) -> Iterator[tuple[int, int, bytes]]:
        data = self._chunk_records(ref)
        for op, body, end in _records(data):
            if op == OP_MESSAGE:
                cid, _seq, t = struct.unpack_from("<HIQ", data, body)
                yield cid, t, data[body + _MESSAGE_FIELDS:end]

    def messages(self, channel_ids: set[int] | None = None, start_ns: int | None = None,
                 stop_ns: int | None = None) -> Iterator[tuple[int, int, bytes]]:
        """(channel id, log time ns, data) of the readable messages in log-time order,
        optionally of some channels and within [start_ns, stop_ns). Damaged chunks are skipped."""
        lo = -1 if start_ns is None else start_ns
        hi = 2**64 if stop_ns is None else stop_ns

        def source(ref: ChunkRef) -> Iterator[tuple[int, int, int, bytes]]:
            yield ref.start_ns, -1, 0, b""  # decompressed only when the merge reaches it
            msgs = [(t, k, cid, d) for k, (cid, t, d) in enumerate(self._iter_chunk(ref))
                    if lo <= t < hi and (channel_ids is None or cid in channel_ids)]
            msgs.sort()
            yield from msgs

        wanted = [c for c in self.good_chunks if c.end_ns >= lo and c.start_ns < hi and (
            channel_ids is None or c.counts is None
            or any(c.counts.get(i) for i in channel_ids))]
        for t, k, cid, data in heapq.merge(*(source(c) for c in wanted)):
            if k >= 0:
                yield cid, t, data

    def close(self) -> None:
        """Release the file."""
        if isinstance(self.buf, mmap.mmap):
            self.buf.close()
        self.buf = b""
        self._fh.close()


def _records(data: bytes) -> Iterator[tuple[int, int, int]]:
    """(opcode, body start, body end) of the records in a chunk's uncompressed data; McapError
    on a record that runs past the end or a message record shorter than its fields."""
    pos, size = 0, len(data)
    while pos < size:
        if size - pos < 9:
            raise McapError("record runs past the end of its chunk")
        op, n = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        body, pos = pos + 9, pos + 9 + n
        if pos > size:
            raise McapError("record runs past the end of its chunk")
        if op == OP_MESSAGE and n < _MESSAGE_FIELDS:
            raise McapError("message record too short")
        yield op, body, pos
