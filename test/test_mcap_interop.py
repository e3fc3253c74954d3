"""MCAP interop with the official ``mcap`` library both ways, compressed chunks, damage in them.

Files the ``mcap`` library writes (no compression, zstd, lz4; chunked or not; with a full summary,
without chunk or message indexes, without any summary) read with our reader: no damage, the same
messages. Files our writer writes (each compression) pass the library's readers with CRC checks
(chunks; the data section with the non-seeking reader) and decode with ``mcap_ros2``; rosbags
reads them. A flipped byte in a zstd chunk is counted as that chunk's loss.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader
from mcap.stream_reader import CRCValidationError
from mcap.writer import CompressionType, IndexType, Writer
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from halo_ros.tools import bags
from halo_ros.tools.bag_logic import RecorderParams
from halo_ros.tools.bags import BagError, BagReader, BagWriter, QosSpec, bag_info, read_messages
from halo_ros.tools.mcap import COMPRESSIONS, McapError, McapFile, McapWriter

TS = bags.jazzy_typestore()
JOINTS = "sensor_msgs/msg/JointState"
STRING = "std_msgs/msg/String"
STREAM = QosSpec(history="unknown", depth=0)
LIBRARY_COMPRESSION = {"none": CompressionType.NONE, "zstd": CompressionType.ZSTD,
                       "lz4": CompressionType.LZ4}
#: Writer options of the official library for each layout tested.
LAYOUTS = {
    "summary+indexes": {},
    "no-message-index": {"index_types": IndexType.CHUNK},
    "no-index": {"index_types": IndexType.NONE},
    "no-summary": {"index_types": IndexType.NONE, "repeat_schemas": False,
                   "repeat_channels": False, "use_statistics": False,
                   "use_summary_offsets": False},
    "unchunked": {"use_chunking": False},
}


def _joints(i: int) -> bytes:
    Header = TS.types["std_msgs/msg/Header"]
    Time = TS.types["builtin_interfaces/msg/Time"]
    msg = TS.types[JOINTS](
        header=Header(stamp=Time(sec=i, nanosec=7), frame_id="base_link"),
        name=[f"joint{k}" for k in range(1, 9)], position=np.sin(0.01 * i + np.arange(8)),
        velocity=np.zeros(8), effort=np.zeros(0))
    return bytes(TS.serialize_cdr(msg, JOINTS))


def _string(text: str) -> bytes:
    return bytes(TS.serialize_cdr(TS.types[STRING](data=text), STRING))


def _stream(n: int = 600) -> list[tuple[str, int, bytes]]:
    """(topic, log time ns, CDR) at 200 Hz joints with a phase string every 50th, time order."""
    out = []
    for k in range(n):
        t = 1_000_000_000 + k * 5_000_000
        out.append(("/joint_states", t, _joints(k)))
        if k % 50 == 0:
            out.append(("/phase", t + 1, _string(f"phase {k // 50}")))
    return out


def _library_file(path: Path, compression: str, layout: str,
                  stream: list[tuple[str, int, bytes]]) -> None:
    """``stream`` written by the official ``mcap`` writer (ros2 profile, 8 KiB chunks)."""
    with path.open("wb") as f:
        w = Writer(f, chunk_size=8192, compression=LIBRARY_COMPRESSION[compression],
                   **LAYOUTS[layout])
        w.start(profile="ros2", library="mcap-interop-test")
        ids = {}
        for topic, msgtype in (("/joint_states", JOINTS), ("/phase", STRING)):
            sid = w.register_schema(msgtype, "ros2msg",
                                    bags.type_definition(msgtype)[0].encode())
            ids[topic] = w.register_channel(topic, "cdr", sid)
        for seq, (topic, t, data) in enumerate(stream):
            w.add_message(ids[topic], log_time=t, data=data, publish_time=t, sequence=seq)
        w.finish()


def _ours(path: Path) -> list[tuple[str, int, bytes]]:
    """What our reader gets: (topic, time, data), after asserting it saw no damage."""
    f = McapFile(path)
    try:
        assert f.damage.ok, f.damage.describe()
        assert f.finished
        topics = {cid: ch.topic for cid, ch in f.channels.items()}
        got = [(topics[cid], t, d) for cid, t, d in f.messages()]
        assert sum(f.counts().values()) == len(got)
        return got
    finally:
        f.close()


@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_files_of_the_official_library_read_without_damage(tmp_path, compression, layout):
    if layout == "unchunked" and compression != "none":
        pytest.skip("an unchunked file has nothing to compress")
    stream = _stream()
    path = tmp_path / "lib.mcap"
    _library_file(path, compression, layout, stream)
    assert _ours(path) == stream
    with BagReader(path) as r:  # the bag layer: topics, types, counts, decoding
        assert r.info.message_count == len(stream) and not r.info.damaged
        assert {t: (i.msgtype, i.count) for t, i in r.info.topics.items()} == {
            "/joint_states": (JOINTS, 600), "/phase": (STRING, 12)}
        first = next(iter(r.messages(["/phase"])))
        assert r.deserialize(first).data == "phase 0"


def test_the_library_file_really_has_the_layouts_tested(tmp_path):
    """The layouts differ where the reader must cope: chunk compression, summary, indexes."""
    stream = _stream(200)
    seen = {}
    for layout in LAYOUTS:
        path = tmp_path / f"{layout}.mcap"
        _library_file(path, "zstd", layout, stream)
        with path.open("rb") as fh:
            summary = make_reader(fh).get_summary()
        seen[layout] = (summary is not None and bool(summary.chunk_indexes),
                        summary is not None and bool(summary.channels))
    assert seen == {"summary+indexes": (True, True), "no-message-index": (True, True),
                    "no-index": (False, True), "no-summary": (False, False),
                    "unchunked": (False, True)}


def _bag(path: Path, compression: str, stream: list[tuple[str, int, bytes]],
         chunk_size: int = 8192) -> BagWriter:
    """A bag written by our recorder's writer (flushed on size only), left open."""
    w = BagWriter(path, flush_interval=0.0, chunk_size=chunk_size, fsync=False,
                  compression=compression)
    w.add_topic("/joint_states", JOINTS, [STREAM])
    w.add_topic("/phase", STRING, [STREAM])
    for topic, t, data in stream:
        w.write(topic, t, data)
    return w


def _library_reads(file: Path) -> list[tuple[str, int, bytes]]:
    """Messages through both official readers with CRC validation (raises on a bad CRC)."""
    with file.open("rb") as fh:
        seeking = [(c.topic, m.log_time, m.data)
                   for _, c, m in make_reader(fh, validate_crcs=True).iter_messages()]
    with file.open("rb") as fh:  # reads the whole data section: checks the DataEnd CRC too
        streamed = [(c.topic, m.log_time, m.data)
                    for _, c, m in NonSeekingReader(fh, validate_crcs=True).iter_messages()]
    assert streamed == seeking
    return seeking


@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_our_files_pass_the_official_readers_with_crc_checks(tmp_path, compression):
    stream = _stream()
    w = _bag(tmp_path / "bag", compression, stream)
    w.close()
    file = w.file
    assert _library_reads(file) == stream
    with file.open("rb") as fh:
        reader = make_reader(fh, validate_crcs=True, decoder_factories=[DecoderFactory()])
        assert {ch.message_encoding for ch in reader.get_summary().channels.values()} == {"cdr"}
        assert {c.compression for c in reader.get_summary().chunk_indexes} == {
            "" if compression == "none" else compression}
        decoded = [(c.topic, m) for _, c, _, m in reader.iter_decoded_messages()]
    joints = [m for topic, m in decoded if topic == "/joint_states"]
    assert len(joints) == 600 and joints[3].name[7] == "joint8"
    assert joints[3].position == pytest.approx(np.sin(0.03 + np.arange(8)), abs=0.0)
    assert [m.data for topic, m in decoded if topic == "/phase"][-1] == "phase 11"
    # and rosbags reads the rosbag2 folder
    with AnyReader([w.path], default_typestore=get_typestore(Stores.EMPTY)) as r:
        assert [(c.topic, t, bytes(d)) for c, t, d in r.messages()] == stream


def test_the_crc_check_of_the_official_reader_catches_a_planted_error(tmp_path):
    """The interop test can fail: one record byte changed under an intact CRC is refused."""
    w = _bag(tmp_path / "bag", "none", _stream())
    chunk = w._store.w.chunks[3]
    w.close()
    data = bytearray(w.file.read_bytes())
    data[chunk.offset + chunk.length - 5] ^= 0x01  # inside the last message's data
    w.file.write_bytes(bytes(data))
    with pytest.raises(CRCValidationError):
        _library_reads(w.file)


def test_zstd_shrinks_the_file_and_keeps_every_message(tmp_path):
    stream = _stream(2000)
    sizes = {}
    for c in COMPRESSIONS:
        w = _bag(tmp_path / c, c, stream, chunk_size=1 << 20)
        w.close()
        sizes[c] = w.file.stat().st_size
        assert [(m.topic, m.timestamp_ns, m.data) for m in read_messages(w.path)] == stream
    assert sizes["zstd"] < 0.5 * sizes["none"] and sizes["lz4"] < sizes["none"]


def test_a_flipped_byte_in_a_zstd_chunk_loses_that_chunk_only(tmp_path):
    stream = _stream()
    w = _bag(tmp_path / "bag", "zstd", stream)
    chunks = list(w._store.w.chunks)
    w.close()
    hit = chunks[len(chunks) // 2]
    assert len(chunks) > 5 and hit.compression == "zstd"
    assert hit.compressed_size < hit.uncompressed_size
    data = bytearray(w.file.read_bytes())
    data[hit.offset + hit.length - hit.compressed_size // 2] ^= 0x10  # inside the zstd frame
    w.file.write_bytes(bytes(data))
    info = bag_info(w.path)
    assert info.damaged and len(info.damage.chunks) == 1
    assert info.damage.chunks[0].offset == hit.offset
    assert info.damage.lost_messages == hit.message_count > 0 and not info.damage.unknown_loss
    lost = [m for m in stream if hit.start_ns <= m[1] <= hit.end_ns]
    assert len(lost) == hit.message_count
    got = [(m.topic, m.timestamp_ns, m.data) for m in read_messages(w.path)]
    assert got == [m for m in stream if m not in lost]
    assert info.message_count == len(stream) - len(lost)


def test_a_killed_zstd_recording_loses_at_most_the_open_chunk(tmp_path):
    """kill -9 with compressed chunks: the closed chunks are whole on disk, the open one is lost;
    recovery keeps the compression."""
    path = tmp_path / "bag"
    w = BagWriter(path, flush_interval=1.0, compression="zstd")
    w.add_topic("/joint_states", JOINTS, [STREAM])
    written = []
    for k in range(2000):  # 10 s at 200 Hz, `now` = the message time
        now, t = k / 200, 5_000_000_000 + k * 5_000_000
        w.write("/joint_states", t, _joints(k), now)
        written.append((now, t))
    unflushed = w.pending
    w.abandon()
    assert 0 < unflushed <= 200
    rec = bags.recover_bag(path)
    assert rec.damage.ok and rec.recovered == len(written) - unflushed
    assert all(now > written[-1][0] - 1.0 for now, _ in written[rec.recovered:])
    f = McapFile(w.file)
    try:
        assert {c.compression for c in f.chunks} == {"zstd"} and f.damage.ok
    finally:
        f.close()


def test_compression_is_checked_where_it_is_chosen(tmp_path):
    assert COMPRESSIONS == ("none", "zstd", "lz4") and RecorderParams().compression == "none"
    with pytest.raises(BagError, match="compression 'gzip'"):
        BagWriter(tmp_path / "a", compression="gzip")
    with pytest.raises(BagError, match="none \\(sqlite3\\)"):
        BagWriter(tmp_path / "b", "sqlite3", compression="zstd")
    with pytest.raises(McapError, match="unknown compression"):
        McapWriter(tmp_path / "c.mcap", compression="brotli")
    assert not (tmp_path / "c.mcap").exists()


_BOMB_READER = """
import resource, sys
from halo_ros.tools.mcap import McapFile
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
f = McapFile(sys.argv[1])
grew = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
print(grew // 1024, len(f.damage.chunks), f.damage.chunks[0].reason if f.damage.chunks else "")
"""


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_a_chunk_that_decompresses_past_its_size_is_damage_not_a_memory_bomb(tmp_path,
                                                                             compression):
    """A chunk of a few KB (zstd) that decompresses to 400 MB while its header says 100
    bytes: the reader decompressed all of it before comparing sizes (400 MB for a 9 KB
    chunk; a larger one ends in the OOM killer). It stops past the stated size: the chunk
    is damaged, the reader's memory stays small."""
    import struct
    import subprocess
    import sys
    import zlib

    from halo_ros.tools.mcap import CODECS, OP_CHUNK, McapWriter, record

    path = tmp_path / "bomb.mcap"
    w = McapWriter(path, fsync=False)
    w.add_channel("/x", w.add_schema("std_msgs/msg/String", "ros2msg", "string data\n"))
    w.abandon()
    body = CODECS[compression].compress(bytes(400_000_000))
    head = struct.pack("<QQQI", 0, 0, 100, zlib.crc32(b"")) + struct.pack(
        "<I", len(compression)) + compression.encode() + struct.pack("<Q", len(body))
    with path.open("ab") as f:
        f.write(record(OP_CHUNK, head + body))
    r = subprocess.run([sys.executable, "-c", _BOMB_READER, str(path)], capture_output=True,
                       text=True, timeout=120, check=True)
    grew_mb, damaged, reason = r.stdout.split(maxsplit=2)
    assert int(damaged) == 1 and "size" in reason, r.stdout
    assert int(grew_mb) < 100, f"the reader grew by {grew_mb} MB"
