"""halo_ros.tools.bags without ROS: real rosbag2 files written and read back, QoS rules, errors."""

from __future__ import annotations

import datetime as dt
import os
import shutil
import struct
import zlib
from pathlib import Path

import pytest
import yaml
from harness import FullDisk
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import ReaderError
from rosbags.typesys import Stores, get_typestore

from halo_ros.tools import bags
from halo_ros.tools.bags import (
    INFINITE_NS,
    BagError,
    BagReader,
    BagWriter,
    QosSpec,
    Timeline,
    bag_info,
    playback_qos,
    read_messages,
    recording_qos,
    recover_bag,
)
from halo_ros.tools.mcap import McapFile

#: One worker runs the tests of the group 'processes' in turn (see .ci/run-tests.sh): at most two
#: process/DDS tests run at once, one per group.
pytestmark = pytest.mark.xdist_group("processes")

TS = bags.jazzy_typestore()
STRING = "std_msgs/msg/String"
JOINTS = "sensor_msgs/msg/JointState"
LATCHED = QosSpec(durability="transient_local", history="unknown", depth=0)
STREAM = QosSpec(history="unknown", depth=0)


def _string(text: str) -> bytes:
    return bytes(TS.serialize_cdr(TS.types[STRING](data=text), STRING))


def _joints(i: int) -> bytes:
    import numpy as np

    Header = TS.types["std_msgs/msg/Header"]
    Time = TS.types["builtin_interfaces/msg/Time"]
    msg = TS.types[JOINTS](
        header=Header(stamp=Time(sec=i, nanosec=7), frame_id="base_link"),
        name=[f"joint{k}" for k in range(1, 9)], position=np.full(8, 0.1 * i),
        velocity=np.zeros(8), effort=np.zeros(0))
    return bytes(TS.serialize_cdr(msg, JOINTS))


def _write_sample(path: Path, storage: str = "mcap", n: int = 50) -> list[tuple[str, int, bytes]]:
    """Interleaved /phase (String, latched) and /joint_states messages; returns what was written."""
    written = []
    with BagWriter(path, storage) as w:
        w.add_topic("/phase", STRING, [LATCHED])
        w.add_topic("/joint_states", JOINTS, [STREAM, STREAM])
        for i in range(n):
            t = 1_000_000_000 + i * 10_000_000
            topic, data = ("/phase", _string(f"p{i}")) if i % 5 == 0 else ("/joint_states",
                                                                         _joints(i))
            w.write(topic, t, data)
            written.append((topic, t, data))
    return written


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_batched_writes_give_the_same_bag_as_single_ones(tmp_path, storage):
    """write_many (one lock, one storage call) = the same file, chunk for chunk (a small chunk
    size: several chunks close inside one batch), and the same metadata."""
    msgs = [("/phase", _string(f"p{i}")) if i % 5 == 0 else ("/joint_states", _joints(i))
            for i in range(300)]
    files = []
    for name, batch in (("single", 0), ("batched", 64)):
        path = tmp_path / name / "bag"
        path.parent.mkdir()
        with BagWriter(path, storage, chunk_size=4096) as w:
            w.add_topic("/phase", STRING, [LATCHED])
            w.add_topic("/joint_states", JOINTS, [STREAM, STREAM])
            rows = [(topic, 1_000_000_000 + i * 10_000_000, data)
                    for i, (topic, data) in enumerate(msgs)]
            if batch:
                for k in range(0, len(rows), batch):
                    w.write_many(rows[k:k + batch])
            else:
                for row in rows:
                    w.write(*row)
        files.append(path / f"bag{'.mcap' if storage == 'mcap' else '.db3'}")
        assert [(m.topic, m.timestamp_ns, m.data) for m in read_messages(path)] == rows
    if storage == "mcap":
        assert files[0].read_bytes() == files[1].read_bytes()
        f = McapFile(files[0])
        try:
            assert f.finished and len(f.chunks) > 3
        finally:
            f.close()
    meta = [yaml.safe_load((f.parent / "metadata.yaml").read_text()) for f in files]
    assert meta[0] == meta[1]


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_roundtrip_is_byte_identical_in_order_with_metadata(tmp_path, storage):
    path = tmp_path / "bag"
    written = _write_sample(path, storage)
    got = read_messages(path)
    assert [(m.topic, m.timestamp_ns, m.data) for m in got] == written
    info = bag_info(path)
    assert info.storage == storage
    assert info.message_count == 50
    assert info.topics["/phase"].count == 10 and info.topics["/joint_states"].count == 40
    assert info.start_ns == 1_000_000_000
    assert info.duration_s == pytest.approx(0.49)
    assert info.topics["/phase"].qos == (LATCHED,)
    assert info.topics["/joint_states"].qos == (STREAM, STREAM)
    assert info.topics["/joint_states"].type_hash == TS.hash_rihs01(JOINTS)
    meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9
    assert meta["storage_identifier"] == storage
    topics = {t["topic_metadata"]["name"]: t["topic_metadata"]
              for t in meta["topics_with_message_count"]}
    assert topics["/phase"]["offered_qos_profiles"][0]["durability"] == "transient_local"
    assert topics["/phase"]["type_description_hash"].startswith("RIHS01_")
    # A plain rosbags reader with an EMPTY typestore decodes it: the definitions are in the bag.
    with AnyReader([path], default_typestore=get_typestore(Stores.EMPTY)) as r:
        conn = next(c for c in r.connections if c.topic == "/joint_states")
        assert "float64[] position" in conn.msgdef.data
        raw = next(raw for c, _, raw in r.messages([conn]))
        msg = r.deserialize(raw, JOINTS)
        assert list(msg.name) == [f"joint{k}" for k in range(1, 9)]
        assert msg.position[0] == pytest.approx(0.1)


def test_reader_filters_topics_and_decodes(tmp_path):
    path = tmp_path / "bag"
    _write_sample(path)
    with BagReader(path) as r:
        phases = list(r.messages(["/phase"]))
        assert [r.deserialize(m).data for m in phases] == [f"p{i}" for i in range(0, 50, 5)]
        late = list(r.messages(start_ns=1_000_000_000 + 400_000_000))
        assert len(late) == 10 and late[0].timestamp_ns == 1_400_000_000
        assert list(r.messages(["/nothing"])) == []


def test_writer_never_overwrites(tmp_path):
    path = tmp_path / "bag"
    path.mkdir()
    (path / "keep.txt").write_text("x")
    with pytest.raises(BagError, match="already exists"):
        BagWriter(path)
    assert (path / "keep.txt").read_text() == "x"


def test_empty_bag_is_valid(tmp_path):
    path = tmp_path / "bag"
    with BagWriter(path) as w:
        w.add_topic("/phase", STRING, [LATCHED])
    info = bag_info(path)
    assert info.message_count == 0 and info.topics["/phase"].count == 0


def test_write_after_close_is_an_error(tmp_path):
    w = BagWriter(tmp_path / "bag")
    w.add_topic("/a", STRING)
    w.close()
    w.close()  # idempotent
    with pytest.raises(BagError, match="closed"):
        w.write("/a", 1, _string("x"))


def test_type_definitions_from_installed_msg_files_match_the_typestore():
    store = get_typestore(Stores.EMPTY)
    bags._register_from_share(store, "visualization_msgs/msg/MarkerArray")
    assert store.hash_rihs01("visualization_msgs/msg/MarkerArray") == \
        TS.hash_rihs01("visualization_msgs/msg/MarkerArray")
    with pytest.raises(BagError, match="unknown message type"):
        bags._register_from_share(store, "no_such_pkg/msg/Nothing")


def test_default_name_is_ros2_bag_style():
    assert bags.default_bag_name(dt.datetime(2024, 3, 5, 7, 8, 9)) == \
        "rosbag2_2024_03_05-07_08_09"


def test_qos_rules():
    best = QosSpec(reliability="best_effort")
    assert recording_qos([LATCHED, LATCHED], 100) == QosSpec(
        reliability="reliable", durability="transient_local", depth=100)
    rq = recording_qos([LATCHED, STREAM], 100)
    assert (rq.reliability, rq.durability) == ("reliable", "volatile")
    assert recording_qos([best, STREAM], 5).reliability == "best_effort"
    pq = playback_qos([LATCHED], 7)
    assert (pq.reliability, pq.durability, pq.depth) == ("reliable", "transient_local", 7)
    assert playback_qos([best], 7).reliability == "best_effort"
    mixed = playback_qos([best, LATCHED], 7)
    assert (mixed.reliability, mixed.durability) == ("reliable", "volatile")
    assert playback_qos([], 3) == QosSpec(depth=3)
    finite = playback_qos([QosSpec(deadline_ns=50_000_000)], 3)
    assert finite.deadline_ns == 50_000_000 and finite.lifespan_ns == INFINITE_NS
    # rosbags round trip of the infinite durations
    assert QosSpec.from_rosbags(LATCHED.to_rosbags()) == LATCHED


def test_timeline():
    tl = Timeline(start_ns=2_000_000_000, rate=2.0)
    assert tl.due_s(3_000_000_000) == pytest.approx(0.5)
    assert tl.bag_time_ns(0.5) == 3_000_000_000
    with pytest.raises(ValueError):
        Timeline(0, rate=0.0)


# ----------------------------------------------------------- corrupt / truncated files
def _storage_file(path: Path) -> Path:
    return next(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))


def _assert_clean_error(path: Path) -> str:
    with pytest.raises(BagError) as err, BagReader(path) as r:
        for m in r.messages():
            r.deserialize(m)
    text = str(err.value)
    assert "\n" not in text and str(path) in text
    return text


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
@pytest.mark.parametrize("keep", [0.0, 0.1, 0.5, 0.95])
def test_truncated_bag_is_a_clean_error(tmp_path, storage, keep):
    good = tmp_path / "good"
    _write_sample(good, storage, n=2000)
    bad = tmp_path / "bad"
    shutil.copytree(good, bad)
    f = _storage_file(bad)
    f.write_bytes(f.read_bytes()[: int(f.stat().st_size * keep)])
    _assert_clean_error(bad)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_overwritten_header_is_a_clean_error(tmp_path, storage):
    good = tmp_path / "good"
    _write_sample(good, storage, n=2000)
    bad = tmp_path / "bad"
    shutil.copytree(good, bad)
    f = _storage_file(bad)
    data = bytearray(f.read_bytes())
    data[0:4096] = b"\xff" * 4096
    f.write_bytes(bytes(data))
    _assert_clean_error(bad)


def test_bad_or_missing_metadata_is_a_clean_error(tmp_path):
    good = tmp_path / "good"
    _write_sample(good)
    bad = tmp_path / "bad"
    shutil.copytree(good, bad)
    (bad / "metadata.yaml").write_text("rosbag2_bagfile_information: [1, 2\n")
    assert "metadata" in _assert_clean_error(bad)
    (bad / "metadata.yaml").unlink()
    text = _assert_clean_error(bad)
    assert "no metadata.yaml" in text and f"halo_bag_recover {bad}" in text
    assert "no such bag" in _assert_clean_error(tmp_path / "missing")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    _assert_clean_error(junk)


# --------------------------------------------------------- CRCs, damage, crash recovery
def _record_stream(path: Path, storage: str = "mcap", seconds: float = 20.0, hz: float = 200.0,
                   **kw) -> tuple[BagWriter, list[tuple[float, int, bytes]]]:
    """A writer fed ``hz`` JointStates for ``seconds`` with the writer clock ``now`` = the
    message's time (s); left open. Returns it and the (now, stamp ns, bytes) written."""
    w = BagWriter(path, storage, **kw)
    w.add_topic("/joint_states", JOINTS, [STREAM])
    written = []
    for k in range(round(seconds * hz)):
        now = k / hz
        stamp, data = 5_000_000_000 + round(now * 1e9), _joints(k)
        w.write("/joint_states", stamp, data, now)
        written.append((now, stamp, data))
    return w, written


def test_every_chunk_carries_the_crc_of_its_records_and_rosbags_checks_it(tmp_path):
    path = tmp_path / "bag"
    w, written = _record_stream(path, seconds=5.0, chunk_size=16 * 1024)
    w.close()
    f = McapFile(_storage_file(path))
    try:
        assert f.finished and len(f.chunks) > 10 and f.damage.ok
        for ref in f.chunks:
            crc = struct.unpack_from("<I", f.buf, ref.offset + 9 + 24)[0]
            records = bytes(f.buf[ref.offset + ref.length - ref.uncompressed_size:
                                  ref.offset + ref.length])
            assert crc != 0 and crc == zlib.crc32(records)
    finally:
        f.close()
    # rosbags verifies non-zero chunk CRCs: it reads the file and gets every message
    with AnyReader([path], default_typestore=get_typestore(Stores.EMPTY)) as r:
        assert [raw for _, _, raw in r.messages()] == [d for _, _, d in written]


def test_4kb_of_garbage_in_the_middle_loses_exactly_the_damaged_chunk(tmp_path):
    path = tmp_path / "bag"
    w, written = _record_stream(path, seconds=20.0, flush_interval=0.0, chunk_size=32 * 1024)
    chunks = list(w._store.w.chunks)  # where each chunk went and what it holds
    w.close()
    f = _storage_file(path)
    data = bytearray(f.read_bytes())
    at = len(data) // 2
    data[at:at + 4096] = bytes((k * 37 + 11) % 256 for k in range(4096))
    f.write_bytes(bytes(data))
    hit = [c for c in chunks if c.offset < at + 4096 and c.offset + c.length > at]
    assert 1 <= len(hit) <= 2
    lost = {(t, d) for c in hit for _, t, d in written if c.start_ns <= t <= c.end_ns}
    assert len(lost) == sum(c.message_count for c in hit) > 0
    info = bag_info(path)
    assert info.damaged and len(info.damage.chunks) == len(hit)
    assert info.damage.lost_messages == len(lost) and not info.damage.unknown_loss
    assert info.message_count == len(written) - len(lost) == info.topics["/joint_states"].count
    got = [(m.timestamp_ns, m.data) for m in read_messages(path)]
    assert got == [(t, d) for _, t, d in written if (t, d) not in lost]  # the rest intact
    assert "damaged chunk" in bags.format_info(info)
    with pytest.raises(ReaderError), AnyReader([path]) as r:  # rosbags: the CRC stops the read
        list(r.messages())


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_crash_loses_at_most_the_last_flush_interval(tmp_path, storage):
    """20 s at 200 Hz, then the writer is abandoned as kill -9 would leave it."""
    path = tmp_path / "bag"
    w, written = _record_stream(path, storage, seconds=20.0, flush_interval=1.0)
    unflushed = w.pending
    w.abandon()
    assert not (path / "metadata.yaml").exists()
    assert f"halo_bag_recover {path}" in _assert_clean_error(path)
    with pytest.raises(Exception, match="metadata"):  # plain rosbags cannot open it either
        AnyReader([path]).open()
    rec = bags.recover_bag(path)
    assert rec.damage.ok and rec.recovered == len(written) - unflushed
    got = [(m.timestamp_ns, m.data) for m in read_messages(path)]
    assert got == [(t, d) for _, t, d in written[:len(got)]]  # a prefix, byte-identical
    last_now = written[-1][0]
    assert all(now > last_now - 1.0 for now, _, _ in written[len(got):])  # lost: < 1 s
    assert 0 < unflushed <= 200
    # plain rosbags opens the recovered bag
    with AnyReader([path], default_typestore=get_typestore(Stores.EMPTY)) as r:
        assert r.message_count == len(got)
    again = bags.recover_bag(path)
    assert again.already_complete and again.recovered == len(got)


def test_the_flush_clock_runs_without_new_messages(tmp_path):
    path = tmp_path / "bag"
    w = BagWriter(path, flush_interval=1.0)
    w.add_topic("/phase", STRING, [LATCHED])
    for k in range(10):
        w.write("/phase", 1_000 + k, _string(f"p{k}"), now=10.0 + 0.01 * k)
    assert not w.poll(10.9) and w.pending == 10
    assert w.poll(11.0) and w.pending == 0
    w.write("/phase", 2_000, _string("after"), now=20.0)
    assert w.poll(3.0) and w.pending == 0  # a clock that jumped back flushes at once
    w.abandon()
    assert bags.recover_bag(path).recovered == 11


def test_a_truncated_bag_is_recovered_up_to_the_last_whole_chunk(tmp_path):
    path = tmp_path / "bag"
    w, written = _record_stream(path, seconds=10.0, flush_interval=0.0, chunk_size=32 * 1024)
    chunks = list(w._store.w.chunks)
    w.close()
    f = _storage_file(path)
    cut = f.stat().st_size // 2
    f.write_bytes(f.read_bytes()[:cut])
    assert "halo_bag_recover" in _assert_clean_error(path)
    whole = [c for c in chunks if c.offset + c.length <= cut]
    rec = bags.recover_bag(path)
    assert rec.recovered == sum(c.message_count for c in whole) > 0
    assert rec.damage.truncated_bytes > 0 and rec.damage.ok
    assert [m.data for m in read_messages(path)] == [d for _, _, d in written[:rec.recovered]]


def test_recover_command_exit_codes(tmp_path, capsys):
    crashed = tmp_path / "crashed"
    w, _ = _record_stream(crashed, seconds=3.0)
    w.abandon()
    assert bags.recover_main([str(crashed)]) == 0
    assert "recovered" in capsys.readouterr().out
    damaged = tmp_path / "damaged"
    w, _ = _record_stream(damaged, seconds=10.0, flush_interval=0.0, chunk_size=32 * 1024)
    hit = w._store.w.chunks[len(w._store.w.chunks) // 2]
    unflushed = w.pending
    w.abandon()
    f = _storage_file(damaged)
    data = bytearray(f.read_bytes())
    at = hit.offset + hit.length // 2 - 2048  # inside one chunk's records
    data[at:at + 4096] = b"\xa5" * 4096
    f.write_bytes(bytes(data))
    assert bags.recover_main([str(damaged)]) == 3
    info = bag_info(damaged)  # the recovered bag still says what it lost
    assert info.damaged and info.damage.lost_messages == hit.message_count > 0
    assert info.message_count == 2000 - hit.message_count - unflushed
    assert "recovered" in info.damage.describe()
    with pytest.raises(BagError, match="DAMAGED"):
        from halo_ros.tools.analysis import load_flight

        load_flight(damaged)
    assert bags.recover_main([str(tmp_path / "nothing")]) == 1


def test_analysis_refuses_a_damaged_bag_or_flags_its_figures(tmp_path, capsys):
    from halo_ros.tools import analysis

    path = tmp_path / "bag"
    w, _ = _record_stream(path, seconds=5.0, hz=100.0, flush_interval=0.0,
                          chunk_size=16 * 1024)
    w.close()
    assert analysis.main([str(path), "--no-plots"]) == 0
    f = _storage_file(path)
    data = bytearray(f.read_bytes())
    data[len(data) // 2:len(data) // 2 + 4096] = b"\x00" * 4096
    f.write_bytes(bytes(data))
    capsys.readouterr()
    assert analysis.main([str(path), "--no-plots"]) == 1
    assert "DAMAGED" in capsys.readouterr().err
    with pytest.raises(BagError, match="DAMAGED"):
        analysis.load_flight(path)
    assert analysis.main([str(path), "--no-plots", "--allow-damaged"]) == 3
    out = capsys.readouterr().out
    assert out.startswith("DAMAGED BAG") and "PASS" not in out
    assert analysis.load_flight(path, allow_damaged=True).damage.startswith("1 damaged")


# ------------------------------------------------------- recorder / player cores (fake clock)
def test_recorder_core_picks_topics_matches_qos_and_flushes_on_its_clock(tmp_path):
    from halo_ros.core.params import build
    from halo_ros.tools.bag_logic import Publisher, RecorderCore, RecorderParams

    p = build(RecorderParams, {"qos_depth": 50, "progress_interval": 2.0, "flush_interval": 0.5})
    core = RecorderCore(p, BagWriter(tmp_path / "bag", flush_interval=p.flush_interval),
                        ["/phase", "/joint_states", "/later"])
    best = QosSpec(reliability="best_effort")
    graph = {"/phase": [Publisher(STRING, LATCHED, "RIHS01_" + "0" * 64)],
             "/joint_states": [Publisher(JOINTS, STREAM), Publisher(JOINTS, best)],
             "/later": [],                       # only subscribers so far: no offered QoS
             "/other": [Publisher(STRING, STREAM)]}  # not wanted
    plans = {pl.name: pl for pl in core.plan(graph)}
    assert sorted(plans) == ["/joint_states", "/phase"]
    assert (plans["/phase"].qos.durability, plans["/phase"].qos.reliability) == (
        "transient_local", "reliable")
    assert plans["/joint_states"].qos.reliability == "best_effort"
    assert plans["/joint_states"].qos.depth == 50 and plans["/joint_states"].type_hash is None
    core.start(plans["/phase"])
    core.skip("/joint_states", "no Python type")
    assert core.plan(graph) == []  # recorded or skipped topics are not planned again
    assert core.status()[0].level == 1 and core.status()[0].values["skipped"] == 1
    assert core.tick(100.0) is None
    core.on_message("/phase", _string("a"), 7, 100.1)
    assert core.writer.pending == 1 and core.tick(100.4) is None and core.writer.pending == 1
    # written at the last tick before it is 0.5 s old (the next one would be late)
    assert core.tick(100.5) is None and core.writer.pending == 0
    line = core.tick(102.0)
    assert line is not None and "/phase:1" in line and "2.0 s" in line
    assert core.tick(103.9) is None and core.tick(104.0) is not None
    core.writer.close()
    assert bag_info(tmp_path / "bag").topics["/phase"].type_hash == "RIHS01_" + "0" * 64


def _playback(tmp_path, rate=1.0, offset_s=0.0, loop=False):
    from halo_ros.tools.bag_logic import Playback

    path = tmp_path / "bag"
    if not path.exists():
        with BagWriter(path) as w:
            w.add_topic("/phase", STRING, [LATCHED])
            for k in range(5):  # at 1.0, 1.1, ... 1.4 s
                w.write("/phase", 1_000_000_000 + k * 100_000_000, _string(f"p{k}"))
    reader = BagReader(path)
    start = reader.info.start_ns + round(offset_s * 1e9)
    return reader, Playback(lambda s: reader.messages(["/phase"], start_ns=s), start, rate, loop)


def test_playback_timeline_rate_and_start_offset(tmp_path):
    reader, pb = _playback(tmp_path, rate=2.0)
    assert pb.next_due() == 0.0
    assert [m.timestamp_ns for m in pb.step(0.0)] == [1_000_000_000]
    assert pb.next_due() == pytest.approx(0.05)
    assert pb.step(0.049) == [] and len(pb.step(0.1)) == 2
    assert len(pb.step(10.0)) == 2 and pb.done and pb.next_due() is None
    assert pb.published == {"/phase": 5} and "published 5 messages" in pb.summary("bag")
    assert pb.bag_time_ns(0.1) == 1_200_000_000
    reader.close()
    reader, pb = _playback(tmp_path, offset_s=0.25)
    assert [reader.deserialize(m).data for m in pb.step(10.0)] == ["p3", "p4"]
    reader.close()


def test_playback_loop_restarts_where_the_pass_ended_and_never_spins(tmp_path):
    reader, pb = _playback(tmp_path, loop=True)
    names = [[reader.deserialize(m).data for m in pb.step(t)] for t in (0.35, 0.4, 0.8)]
    # pass 2 starts when pass 1's last message (0.4 s) was due: its first is due at 0.4 s too
    assert names == [["p0", "p1", "p2", "p3"], ["p4", "p0"], ["p1", "p2", "p3", "p4", "p0"]]
    assert pb.passes == 3 and not pb.done and pb.next_due() == pytest.approx(0.9)
    assert pb.bag_time_ns(0.85) == 1_050_000_000  # within pass 3
    reader.close()
    from halo_ros.tools.bag_logic import Playback

    empty = Playback(lambda s: iter(()), 0, 1.0, loop=True)
    assert empty.done and empty.next_due() is None and empty.step(1e9) == []


_KILLED_WRITER = """
import os, signal, sys
sys.path.insert(0, {test_dir!r})
from test_bags import JOINTS, STREAM, _joints
from halo_ros.tools.bags import BagWriter
w = BagWriter({path!r}, {storage!r}, flush_interval=1.0)
w.add_topic("/joint_states", JOINTS, [STREAM])
for k in range(4000):
    w.write("/joint_states", 5_000_000_000 + k * 5_000_000, _joints(k), k / 200)
print(w.pending, flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_writer_process_killed_mid_chunk_is_recovered(tmp_path, storage):
    """A real SIGKILL of a process writing 20 s at 200 Hz (writer clock = message time): the
    open MCAP chunk / the uncommitted sqlite transaction (hot journal) is all that is lost."""
    import subprocess
    import sys

    path = tmp_path / "bag"
    code = _KILLED_WRITER.format(test_dir=str(Path(__file__).parent), path=str(path),
                                 storage=storage)
    root = str(Path(__file__).resolve().parent.parent)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       check=False, env={**os.environ, "PYTHONPATH": root})
    assert r.returncode == -9, r.stderr
    unflushed = int(r.stdout.split()[-1])
    assert 0 < unflushed <= 200  # at most the last 1 s of the writer clock
    rec = bags.recover_bag(path)
    assert rec.recovered == 4000 - unflushed and rec.damage.ok
    assert [m.data for m in read_messages(path)] == [_joints(k) for k in range(rec.recovered)]


def test_the_player_leaves_robot_commands_out_unless_asked(tmp_path):
    """A flight bag replayed into a live graph must not arm the bridge or fly the recording."""
    from halo_ros.tools.bag_logic import select_topics

    path = tmp_path / "flight"
    with BagWriter(path) as w:
        for topic in ("/odom_like", "/flight_controller/armed", "/robot1/rotor_thrusts",
                      "/joint_targets", "/grippers/command", "/target_pose", "/joint_states"):
            w.add_topic(topic, JOINTS, [STREAM])
            w.write(topic, 1, _joints(0))
    info = bag_info(path)
    assert select_topics(info, None) == ["/joint_states", "/odom_like"]
    assert len(select_topics(info, None, allow_commands=True)) == 7
    assert select_topics(info, ["/robot1/rotor_thrusts"]) == ["/robot1/rotor_thrusts"]


# ------------------------------------------------------------------ live-graph guard
def test_replay_refusal_keeps_a_replay_out_of_a_live_robot():
    """The player's rule: robot inputs / commands never go into a graph that has another
    publisher of them or an armed controller in their namespace; remapped where nothing
    publishes them they are played; other topics always are."""
    from halo_ros.tools.bag_logic import live_namespace, replay_refusal

    assert [live_namespace(t) for t in ("/odom", "/robot1/joint_states", "/grippers/command",
                                        "/r2/grippers/state", "/imu", "/diagnostics",
                                        "/mission/phase", "/flight_controller/armed")] == \
        ["/", "/robot1", "/", "/r2", "/", None, None, "/"]
    live = {"/odom": 1, "/joint_states": 1}   # a simulator publishes both
    why = replay_refusal(["/odom", "/joint_states", "/diagnostics"], live)
    assert why.startswith("refusing to replay /joint_states (1 publisher), /odom (1 publisher):")
    assert "\n" not in why and "-r /joint_states:=/replay/joint_states" in why
    assert replay_refusal(["/diagnostics", "/mission/phase"], live) == ""
    assert replay_refusal(["/replay/odom", "/replay/joint_states"], live) == ""
    # an armed controller: no robot topic in its namespace even without another publisher
    why = replay_refusal(["/rotor_thrusts", "/flight_controller/armed"], {}, ["/"])
    assert why.startswith("refusing to replay /flight_controller/armed, /rotor_thrusts: a "
                          "flight controller is armed")
    assert replay_refusal(["/replay/rotor_thrusts"], {}, ["/"]) == ""
    assert replay_refusal(["/grippers/command"], {"/grippers/command": 2}) \
        .startswith("refusing to replay /grippers/command (2 publishers)")
    assert replay_refusal(["/odom"], {"/odom": 0}, ["/robot2"]) == ""
    # an old pack voltage into a live controller would hide the real one
    assert replay_refusal(["/battery"], {"/battery": 1}).startswith(
        "refusing to replay /battery (1 publisher)")
    assert live_namespace("/r3/battery") == "/r3"


# ------------------------------------------------------------------ disk full
@pytest.mark.parametrize("room_after_close", [False, True])
def test_a_full_disk_keeps_the_bag_up_to_the_last_complete_write(tmp_path, room_after_close):
    """MCAP, flushed every 0.1 s of ``now``: 3 chunks of 10 messages written, the disk fills in
    the 4th. The write raises one BagError line, later writes are refused, close() does not
    raise; the bag holds exactly the 30 messages of the complete chunks, closed and readable
    when the disk takes the index, else readable after halo_bag_recover."""
    path = tmp_path / "bag"
    w = BagWriter(path, flush_interval=0.1, fsync=False)
    w.add_topic("/odom_like", "std_msgs/msg/String", [QosSpec()])
    data = bytes(range(256)) * 4
    store = w._store.w
    for k in range(30):
        w.write("/odom_like", k, data, now=k * 0.01 + 0.001)
    w.poll(0.5)
    assert w.pending == 0
    real = store._f
    store._f = FullDisk(real, 1500)            # room for ~1.5 more messages
    for k in range(30, 39):
        w.write("/odom_like", k, data, now=0.5 + (k - 30) * 0.01)
    with pytest.raises(BagError) as err:
        w.write("/odom_like", 39, data, now=0.62)  # the chunk is due: its write fails
    assert str(err.value) == f"{path}: writing failed: No space left on device"
    with pytest.raises(BagError):
        w.write("/odom_like", 40, data, now=0.63)
    assert w.topics["/odom_like"].count == 30
    if room_after_close:
        store._f = real
    w.close()
    assert w.closed_whole is room_after_close
    if not room_after_close:
        recover_bag(path)
    got = read_messages(path)
    assert [m.timestamp_ns for m in got] == list(range(30))
    assert all(m.data == data for m in got)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
@pytest.mark.parametrize("text", [b"", b"- 1\n", b"\xff\xfe garbage",
                                  b"rosbag2_bagfile_information: [1"])
def test_recovery_rebuilds_a_metadata_yaml_that_does_not_parse(tmp_path, storage, text):
    """A bag whose metadata.yaml is empty or garbage is refused by every reader; the recovery
    rebuilds it (it does not call the bag complete) and the bag then reads every message."""
    path = tmp_path / "bag"
    written = _write_sample(path, storage)
    (path / "metadata.yaml").write_bytes(text)
    assert "metadata.yaml" in _assert_clean_error(path)
    rec = recover_bag(path)
    assert not rec.already_complete and rec.recovered == len(written)
    assert [(m.topic, m.timestamp_ns, m.data) for m in read_messages(path)] == written


def test_a_full_sqlite_disk_counts_only_the_committed_messages(tmp_path):
    """sqlite3, committed every 0.1 s of ``now``; the database may not grow past a few pages
    (sqlite's max_page_count: SQLITE_FULL, what a full disk gives). The writer stops with one
    BagError line and the count it reports (the recorder's "N messages kept") is exactly what
    the bag holds after the recovery: the messages of the transaction sqlite rolled back are
    not counted."""
    path = tmp_path / "bag"
    w = BagWriter(path, "sqlite3", flush_interval=0.1, fsync=False)
    w.add_topic("/x", STRING, [QosSpec()])
    w._store.conn.execute("PRAGMA max_page_count=40")
    data = _string("y" * 3000)
    with pytest.raises(BagError, match="writing failed: database or disk is full"):
        for k in range(10_000):
            w.write("/x", k, data, now=k * 0.01)
    w.close()
    if not w.closed_whole:
        recover_bag(path)
    got = read_messages(path)
    assert 0 < len(got) == w.message_count == w.topics["/x"].count
    assert [m.timestamp_ns for m in got] == list(range(len(got)))


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_bag_folder_removed_while_recording_stops_the_recording(tmp_path, storage):
    """The bag folder is deleted (rm -r) mid-recording, flushed every 0.1 s of ``now``: the
    next flush fails with one BagError line (the open file would take every write into the
    void until close), and the recorder's failure line says nothing of the bag is left."""
    from halo_ros.tools.bag_logic import RecorderCore, RecorderParams

    path = tmp_path / "bag"
    w = BagWriter(path, storage, flush_interval=0.1, fsync=False)
    core = RecorderCore(RecorderParams(), w, ["/x"])
    w.add_topic("/x", STRING, [QosSpec()])
    data = _string("z" * 100)
    for k in range(20):
        core.on_message("/x", data, k, k * 0.01)
    shutil.rmtree(path)
    with pytest.raises(BagError, match=f"{path}: writing failed: ") as err:
        for k in range(20, 40):
            core.on_message("/x", data, k, k * 0.01)
    assert "\n" not in str(err.value)
    w.close()
    assert not w.closed_whole and not path.exists()
    line = core.failure_line()
    assert line.startswith(f"{w.failed}; recording stopped; ") and "\n" not in line
    assert f"{path} is gone: nothing of it is on disk" in line, line


def test_a_recovery_interrupted_at_its_last_rename_can_be_run_again(tmp_path, monkeypatch):
    """The recovery is stopped (Ctrl-C, kill) just before the rebuilt file takes the bag
    file's name: the bag folder still has a .mcap (the original), and the same command then
    recovers every flushed message."""
    path = tmp_path / "bag"
    w, written = _record_stream(path, seconds=3.0)
    flushed = len(written) - w.pending
    w.abandon()
    real = Path.replace

    def stopped(self, target):
        if Path(target).suffix == ".mcap":
            raise KeyboardInterrupt
        return real(self, target)

    monkeypatch.setattr(Path, "replace", stopped)
    with pytest.raises(KeyboardInterrupt):
        recover_bag(path)
    monkeypatch.setattr(Path, "replace", real)
    assert (path / "bag.mcap").is_file()
    assert recover_bag(path).recovered == flushed > 0
    assert [m.data for m in read_messages(path)] == [d for _, _, d in written[:flushed]]


def test_a_topic_that_is_not_cdr_is_refused_naming_it(tmp_path):
    """A ros2-profile file with a JSON channel (a hand-made or foreign file): its bytes were
    handed out as CDR (the player would publish them as such); refused in one line naming the
    topic and its encoding, whichever reader."""
    from halo_ros.tools.mcap import McapWriter

    path = tmp_path / "json.mcap"
    w = McapWriter(path, fsync=False)
    ok = w.add_channel("/phase", w.add_schema(STRING, "ros2msg", "string data\n"))
    js = w.add_channel("/odom", w.add_schema("nav_msgs/msg/Odometry", "jsonschema", "{}"),
                       "json")
    w.write(ok, 1, _string("a"))
    w.write(js, 2, b'{"pose": 1}')
    w.close()
    text = _assert_clean_error(path)
    assert "/odom: message encoding 'json', not cdr" in text, text


def test_a_bag_split_into_several_mcap_files_is_refused_not_read_in_part(tmp_path):
    """A rosbag2 folder of two MCAP files (``ros2 bag record --max-bag-size`` splits so):
    only the first was read, half the messages with no word; refused in one line naming the
    files."""
    a, b = tmp_path / "a", tmp_path / "b"
    _write_sample(a, n=20)
    _write_sample(b, n=30)
    split = tmp_path / "split"
    split.mkdir()
    shutil.copy(a / "a.mcap", split / "split_0.mcap")
    shutil.copy(b / "b.mcap", split / "split_1.mcap")
    meta = yaml.safe_load((b / "metadata.yaml").read_text())
    meta["rosbag2_bagfile_information"]["relative_file_paths"] = ["split_0.mcap",
                                                                  "split_1.mcap"]
    (split / "metadata.yaml").write_text(yaml.safe_dump(meta))
    text = _assert_clean_error(split)
    assert "split into 2 files (split_0.mcap, split_1.mcap)" in text, text
    with pytest.raises(BagError, match="split into 2 files"):
        recover_bag(split)  # (it rebuilt the bag from split_0.mcap alone)
    assert sorted(p.name for p in split.iterdir()) == ["metadata.yaml", "split_0.mcap",
                                                       "split_1.mcap"]


def test_a_topic_recorded_with_two_types_is_refused_naming_both(tmp_path):
    """One topic on two channels of different types (two publishers that disagree, written
    by another tool): the bag said the topic was of the last channel's type, and the player
    would have published the other channel's bytes as that type. Refused in one line."""
    from halo_ros.tools.mcap import McapWriter

    path = tmp_path / "two.mcap"
    w = McapWriter(path, fsync=False)
    s1 = w.add_channel("/phase", w.add_schema(STRING, "ros2msg", "string data\n"))
    s2 = w.add_channel("/phase", w.add_schema("std_msgs/msg/Bool", "ros2msg", "bool data\n"))
    w.write(s1, 1, _string("a"))
    w.write(s2, 2, b"\x00\x01\x00\x00\x01")
    w.close()
    text = _assert_clean_error(path)
    assert f"/phase: recorded with several types (std_msgs/msg/Bool, {STRING})" in text, text


def test_a_lone_unfinished_mcap_file_is_recovered_as_the_hint_says(tmp_path):
    """A killed recording's .mcap taken out of its folder, with a damaged chunk: the reader
    refuses it naming ``halo_bag_recover FILE``, which answered "not a bag folder". It
    recovers the file in place, and the recovered file still says what it lost (the
    recovery's note travels in the file's rosbag2 metadata record, there is no
    metadata.yaml)."""
    path = tmp_path / "bag"
    w, written = _record_stream(path, seconds=10.0, flush_interval=0.0, chunk_size=32 * 1024)
    hit = w._store.w.chunks[3]
    flushed = len(written) - w.pending
    w.abandon()
    lone = tmp_path / "lone.mcap"
    data = bytearray(_storage_file(path).read_bytes())
    at = hit.offset + hit.length // 2
    data[at:at + 64] = b"\xa5" * 64
    lone.write_bytes(bytes(data))
    assert f"halo_bag_recover {lone}" in _assert_clean_error(lone)
    rec = recover_bag(lone)
    assert rec.recovered == flushed - hit.message_count > 0
    info = bag_info(lone)
    assert info.message_count == rec.recovered
    assert info.damaged and info.damage.lost_messages == hit.message_count
    assert (tmp_path / "lone.mcap.orig").read_bytes() == bytes(data)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag", "lone.mcap", "lone.mcap.orig"]


def test_a_path_that_is_neither_a_folder_nor_a_file_is_refused_without_blocking(tmp_path):
    """/dev/null and a FIFO named like a bag file: an OSError out of the folder listing
    (halo_analyze printed it as a plot folder it could not write), or a read that waits for
    a writer for ever. Refused in one line."""
    fifo = tmp_path / "fifo.mcap"
    os.mkfifo(fifo)
    for path in (Path("/dev/null"), fifo):
        assert "neither a bag folder nor a file" in _assert_clean_error(path)


def test_a_quiet_topic_is_on_disk_before_it_is_flush_interval_old(tmp_path):
    """One message and then nothing, the recorder's flush timer ticking every TICK_PERIOD:
    the message was written at the first tick after it was flush_interval old, up to a tick
    period later (a kill in between lost a message 1.05 s old of a 1 s bound). It is on
    disk by the last tick before it is flush_interval old."""
    from halo_ros.core.params import build
    from halo_ros.tools.bag_logic import TICK_PERIOD, Publisher, RecorderCore, RecorderParams

    p = build(RecorderParams, {"flush_interval": 1.0})
    core = RecorderCore(p, BagWriter(tmp_path / "bag", flush_interval=p.flush_interval),
                        ["/phase"])
    core.start(core.plan({"/phase": [Publisher(STRING, STREAM)]})[0])
    t_msg = 0.05
    core.on_message("/phase", _string("a"), 1, t_msg)
    ticks = [k * TICK_PERIOD for k in range(1, 30)]
    for t in ticks:
        core.tick(t)
        if core.writer.pending == 0:
            break
        # still in memory: the next tick must come before the message is flush_interval old
        assert t + TICK_PERIOD - t_msg < p.flush_interval + 1e-9, t
    assert core.writer.pending == 0 and t - t_msg <= p.flush_interval
    core.writer.close()


_LIVE_WRITER = """
import sys
from halo_ros.tools.bags import BagWriter, QosSpec
w = BagWriter(sys.argv[1], flush_interval=0.1, fsync=False)
w.add_topic("/x", "std_msgs/msg/String", [QosSpec()])
for k in range(20):
    w.write("/x", k, bytes(8), now=k * 0.01)
w.poll(1.0)
print("recording", flush=True)
sys.stdin.read()
for k in range(20, 40):
    w.write("/x", k, bytes(8), now=1.0 + k * 0.01)
w.close()
"""


def test_a_bag_still_being_recorded_is_not_recovered_under_its_recorder(tmp_path):
    """halo_bag_recover on a bag whose recorder is still writing it: the recovery renamed a
    rebuilt file over it, the recorder went on into the old one (now .mcap.orig) and its
    metadata.yaml then counted messages the bag file did not hold. Refused in one line
    while the writer holds the file; the recorder's bag is whole afterwards."""
    import subprocess
    import sys

    path = tmp_path / "bag"
    child = subprocess.Popen([sys.executable, "-c", _LIVE_WRITER, str(path)],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline() == "recording\n"
        with pytest.raises(BagError, match=f"{path}: .* is being written"):
            recover_bag(path)
    finally:
        child.communicate("", timeout=60)
    assert child.returncode == 0
    assert [m.timestamp_ns for m in read_messages(path)] == list(range(40))
