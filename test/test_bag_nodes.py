"""bag_recorder and bag_player as real processes over real DDS, with real rosbag2 files: smoke
tests of the wiring (the logic is tested on the cores in test_bags.py).

Nothing here asserts wall-clock speed: the player's pacing is checked only as a lower bound
(it may never publish a message before its due time), which load cannot break; the kill -9 test
allows the recorder 1 s of flush interval plus 2 s of delivery slack.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

#: One worker runs the tests of the group 'processes_b' in turn (see .ci/run-tests.sh): at most two
#: process/DDS tests run at once, one per group.
pytestmark = pytest.mark.xdist_group("processes_b")

pytest.importorskip("rclpy")

from harness import FullDisk, node_process, stop_process, wait_process

from halo_ros.tools.bags import BagWriter, QosSpec, bag_info, jazzy_typestore, read_messages

ROOT = Path(__file__).resolve().parent.parent
ENV = {"PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", ""))
                                     if p)}


def _latched():
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                      reliability=ReliabilityPolicy.RELIABLE)


def _recorder_subscribed(node, topic: str) -> bool:
    return any(i.node_name == "bag_recorder" for i in node.get_subscriptions_info_by_topic(topic))


def _wire(msg, msgtype: str) -> bytes:
    """Deterministic CDR bytes of a rosbags message (zeroed alignment gaps), padded with zeros to
    the 4-byte boundary FastDDS pads every payload to between processes."""
    data = bytes(jazzy_typestore().serialize_cdr(msg, msgtype))
    return data + b"\0" * (-len(data) % 4)


def _samples(i: int) -> dict[str, bytes]:
    """The messages of step ``i`` on the three streamed topics (only some steps have all)."""
    ts = jazzy_typestore()
    T = ts.types
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=i, nanosec=123),
                                      frame_id="base_link")
    out = {"/joint_states": _wire(T["sensor_msgs/msg/JointState"](
        header=header, name=[f"joint{k}" for k in range(1, 9)],
        position=np.array([0.01 * i + k for k in range(8)]), velocity=np.zeros(0),
        effort=np.zeros(0)), "sensor_msgs/msg/JointState")}
    if i % 10 == 0:
        out["/mission/phase"] = _wire(T["std_msgs/msg/String"](data=f"phase_{i // 10}"),
                                   "std_msgs/msg/String")
    if i % 3 == 0:
        odom = ts.deserialize_cdr(_wire(_zero_odom(), "nav_msgs/msg/Odometry"),
                                  "nav_msgs/msg/Odometry")
        odom.pose.pose.position.x = float(i)
        odom.header = header
        out["/odom"] = _wire(odom, "nav_msgs/msg/Odometry")
    return out


def _zero_odom():
    from nav_msgs.msg import Odometry
    from rclpy.serialization import serialize_message

    return jazzy_typestore().deserialize_cdr(serialize_message(Odometry()),
                                             "nav_msgs/msg/Odometry")


def _record(tmp_path: Path, *args: str, cwd: Path | None = None):
    """The recorder process as a context manager (killed if a test leaves it running)."""
    return node_process(["-m", "halo_ros.nodes.bag_recorder", *args], cwd=cwd, **ENV)


def test_recorder_live_recording_every_message_in_order_byte_identical(ros, tmp_path):
    """Known messages on three topics (one latched before the recorder starts, one appearing
    later), SIGINT right after the publishers' messages are acknowledged: all are in the bag,
    in order, byte for byte (the test publishes deterministic serialized bytes: rclpy's own
    serializer leaves alignment gaps uninitialised)."""
    from nav_msgs.msg import Odometry
    from rclpy.duration import Duration
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Bool, String

    node = ros.node("source")
    armed_pub = node.create_publisher(Bool, "flight_controller/armed", _latched())
    armed_pub.publish(Bool(data=True))  # before the recorder exists: transient-local must catch it
    types = {"/mission/phase": String, "/joint_states": JointState, "/odom": Odometry}
    pubs = {t: node.create_publisher(cls, t, 10) for t, cls in types.items() if t != "/odom"}
    out = tmp_path / "flight"
    with _record(tmp_path, "-o", str(out), "--progress-interval", "0.3") as proc:
        ok = ros.spin_until(lambda: all(_recorder_subscribed(node, t) for t in (
            "/mission/phase", "/joint_states", "/flight_controller/armed")), timeout=30.0)
        assert ok, "recorder never subscribed"
        # A topic that appears only now is picked up by the graph poll.
        pubs["/odom"] = node.create_publisher(Odometry, "odom", 10)
        other_pub = node.create_publisher(String, "not_in_the_list", 10)
        assert ros.spin_until(lambda: _recorder_subscribed(node, "/odom"), timeout=30.0)
        sent: dict[str, list[bytes]] = {t: [] for t in types}
        for i in range(300):
            for topic, data in _samples(i).items():
                pubs[topic].publish(data)  # serialized bytes, as the player does
                sent[topic].append(data)
            other_pub.publish(String(data="ignored"))
        for pub in pubs.values():
            assert pub.wait_for_all_acked(Duration(seconds=10))
        code, stdout, stderr = stop_process(proc, timeout=30.0)
    assert code == 0, stderr
    assert "Traceback" not in stderr
    info = bag_info(out)
    assert info.storage == "mcap"
    assert "/not_in_the_list" not in info.topics
    got: dict[str, list[bytes]] = {}
    for m in read_messages(out):
        got.setdefault(m.topic, []).append(m.data)
    assert {t: len(v) for t, v in got.items()} == {
        "/mission/phase": 30, "/joint_states": 300, "/odom": 100, "/flight_controller/armed": 1,
        **({"/diagnostics": len(got["/diagnostics"])} if "/diagnostics" in got else {})}
    for topic in types:
        assert got[topic] == sent[topic], f"{topic}: content or order differs"
    js = deserialize_message(got["/joint_states"][123], JointState)
    assert js.header.stamp.sec == 123 and js.position[7] == pytest.approx(1.23 + 7)
    assert deserialize_message(got["/flight_controller/armed"][0], Bool).data is True
    assert info.topics["/flight_controller/armed"].qos[0].durability == "transient_local"
    assert info.topics["/joint_states"].qos[0].durability == "volatile"
    assert info.topics["/odom"].type_hash == jazzy_typestore().hash_rihs01(
        "nav_msgs/msg/Odometry")
    # progress lines while recording, the per-topic summary at the end
    assert "[bag_recorder]" in stdout and "msgs" in stdout
    summary = stdout.split("topics:")[-1]
    assert any(line.split()[:2] == ["/joint_states", "300"] for line in summary.splitlines())


@pytest.mark.slow  # CLI/storage variants; the core rules are in test_bags.py
def test_recorder_sigterm_sqlite3_and_namespace(ros, tmp_path):
    """sqlite3 storage, SIGTERM, relative topic names resolved in the node namespace."""
    from rclpy.duration import Duration
    from std_msgs.msg import String

    node = ros.node("source")
    pub = node.create_publisher(String, "/robot1/mission/phase", 10)
    out = tmp_path / "ns_bag"
    with _record(tmp_path, "mission/phase", "-o", str(out), "-s", "sqlite3",
                   "--ros-args", "-r", "__ns:=/robot1") as proc:
        assert ros.spin_until(lambda: _recorder_subscribed(node, "/robot1/mission/phase"), 30.0)
        for i in range(20):
            pub.publish(String(data=str(i)))
        assert pub.wait_for_all_acked(Duration(seconds=10))
        proc.send_signal(signal.SIGTERM)
        _stdout, stderr = proc.communicate(timeout=30.0)
    assert proc.returncode == 0, stderr
    info = bag_info(out)
    assert info.storage == "sqlite3"
    assert set(info.topics) == {"/robot1/mission/phase"}
    assert info.topics["/robot1/mission/phase"].count == 20


def test_recorder_refuses_existing_output(tmp_path):
    out = tmp_path / "exists"
    out.mkdir()
    (out / "precious").write_text("keep")
    r = subprocess.run([sys.executable, "-m", "halo_ros.nodes.bag_recorder", "-o", str(out)],
                       check=False,
                       capture_output=True, text=True, timeout=60, env={**os.environ, **ENV})
    assert r.returncode == 1
    assert "already exists" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert (out / "precious").read_text() == "keep" and len(list(out.iterdir())) == 1


@pytest.mark.slow
def test_kill_9_of_the_recorder_loses_at_most_the_last_second(ros, tmp_path):
    """A fast topic (200 Hz) recorded for 4 s, then SIGKILL: the bag is refused with the
    recovery command, ``bag_player --recover``-style recovery keeps everything sent more than
    flush_interval (1 s) + 2 s slack before the kill (in practice all but the last ~1 s)."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import String

    from halo_ros.tools.bags import BagError, BagReader, recover_bag

    node = ros.node("fast_source")
    pub = node.create_publisher(String, "fast", QoSProfile(
        depth=2000, reliability=ReliabilityPolicy.RELIABLE))
    out = tmp_path / "killed"
    sent: list[float] = []
    with _record(tmp_path, "fast", "-o", str(out), "--progress-interval", "0") as proc:
        assert ros.spin_until(lambda: _recorder_subscribed(node, "/fast") and
                              pub.get_subscription_count() >= 1, timeout=30.0)
        t0 = time.monotonic()
        while (now := time.monotonic()) < t0 + 4.0:
            if now >= t0 + len(sent) / 200.0:
                pub.publish(String(data=str(len(sent))))
                sent.append(now)
            ros.spin_for(0.002)
        t_kill = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=30.0)
    assert proc.returncode == -signal.SIGKILL
    with pytest.raises(BagError, match="halo_bag_recover"):
        BagReader(out)
    rec = recover_bag(out)
    got = [int(deserialize_message(m.data, String).data) for m in read_messages(out, ["/fast"])]
    old = [i for i, t in enumerate(sent) if t < t_kill - 1.0 - 2.0]
    assert len(old) > 100
    assert set(old) <= set(got), f"lost {len(set(old) - set(got))} of {len(old)} old messages"
    assert got == sorted(got)
    print(f"kill -9 after {len(sent)} msgs: {rec.recovered} recovered, "
          f"{len(sent) - rec.recovered} lost (the last {(len(sent) - rec.recovered) / 200:.2f} s)")


# --------------------------------------------------------------------------- player
START = 5_000_000_000


def _sample_bag(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    """1.0 s bag: /mission/phase every 50 ms, latched /flight_controller/armed at t=0, and
    a recorded /clock every 100 ms (to be dropped by --clock)."""
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Bool, String

    latched = QosSpec(durability="transient_local", history="unknown", depth=0)
    stream = QosSpec(history="unknown", depth=0)
    msgs: dict[str, list[tuple[int, bytes]]] = {"/mission/phase": [],
                                                "/flight_controller/armed": [], "/clock": []}
    with BagWriter(path) as w:
        w.add_topic("/flight_controller/armed", "std_msgs/msg/Bool", [latched])
        w.add_topic("/mission/phase", "std_msgs/msg/String", [stream])
        w.add_topic("/clock", "rosgraph_msgs/msg/Clock", [stream])
        data = serialize_message(Bool(data=True))
        w.write("/flight_controller/armed", START, data)
        msgs["/flight_controller/armed"].append((START, data))
        for i in range(21):
            t = START + i * 50_000_000
            data = serialize_message(String(data=f"phase_{i}"))
            w.write("/mission/phase", t, data)
            msgs["/mission/phase"].append((t, data))
            if i % 2 == 0:
                c = Clock()
                c.clock.sec = 1000 + i
                w.write("/clock", t, serialize_message(c))
                msgs["/clock"].append((t, serialize_message(c)))
    return msgs


#: The player's start-up discovery wait, shortened where a run is not the refusal under test.
QUICK = ("-p", "discovery_wait:=0.5")


def _play(*args: str):
    """The player process as a context manager (killed if a test leaves it running)."""
    return node_process(["-m", "halo_ros.nodes.bag_player", *args], **ENV)


def test_player_replays_bytes_timing_latched_qos_and_clock(ros, tmp_path):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Bool, String

    bag = tmp_path / "bag"
    sent = _sample_bag(bag)
    node = ros.node("listener")
    phase = ros.subscribe(node, String, "mission/phase", 100)
    clock = ros.subscribe(node, Clock, "/clock",
                          QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))
    with _play(str(bag), "--rate", "0.5", "--clock", "50", "--delay", "0", "--allow-commands",
               "--wait-for-subscribers", "/mission/phase", "/clock", "--ros-args",
               *QUICK) as proc:
        assert ros.spin_until(lambda: len(phase) >= 1, timeout=30.0)
        # Subscribing only now, well after it was published: transient-local delivers it anyway.
        late_armed = ros.subscribe(node, Bool, "flight_controller/armed", _latched())
        assert ros.spin_until(lambda: len(late_armed) >= 1, timeout=30.0), "not transient-local"
        assert ros.spin_until(lambda: len(phase) >= 21, timeout=30.0)
        code, out, err = wait_process(proc)
    assert code == 0, err
    assert [serialize_message(m) for m in phase.msgs] == [d for _, d in sent["/mission/phase"]]
    assert late_armed.msgs[0].data is True
    # Pacing: 1.0 s of bag at rate 0.5 is spread over >= 2.0 s (never early; upper bound loose).
    span = phase.times[-1] - phase.times[0]
    assert span >= 2.0 * 0.95, span
    assert span < 2.0 * 5
    # /clock: our bag time, monotonic, inside the bag's range; the recorded 1000+i clock dropped.
    stamps = [m.clock.sec * 10**9 + m.clock.nanosec for m in clock.msgs]
    assert len(stamps) >= 20
    assert stamps == sorted(stamps)
    assert START <= stamps[0] and stamps[-1] <= START + 1_000_000_000
    assert all(m.clock.sec < 1000 for m in clock.msgs)
    assert "published 22 messages" in out


def _run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], check=False, capture_output=True,
                          text=True,
                          timeout=60, env={**os.environ, **ENV})


@pytest.mark.slow  # CLI/storage variants; the core rules are in test_bags.py
def test_player_cli_errors_are_one_line(tmp_path):
    bag = tmp_path / "bag"
    _sample_bag(bag)
    r = _run_cli("halo_ros.nodes.bag_player", "--help")
    assert r.returncode == 0 and "usage: bag_player" in r.stdout and "--start-offset" in r.stdout
    r = _run_cli("halo_ros.nodes.bag_player", str(bag), "--topics", "/nope")
    assert r.returncode == 1 and "no topic /nope" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    broken = tmp_path / "broken"
    shutil.copytree(bag, broken)
    f = next(broken.glob("*.mcap"))
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    for exe in ("halo_ros.nodes.bag_player", "halo_ros.tools.analysis"):
        r = _run_cli(exe, str(broken))
        assert r.returncode == 1, (exe, r.stderr)
        assert "Traceback" not in r.stderr, exe
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and str(broken) in lines[0], (exe, r.stderr)
    r = _run_cli("halo_ros.nodes.bag_player", str(bag), "--rate", "0")
    assert r.returncode == 2 and "--rate must be a finite number > 0" in r.stderr


@pytest.mark.slow
def test_player_reports_a_damaged_bag_and_recovers_an_unfinished_one(tmp_path):
    """4 KB of garbage in the middle: the rest is played, the loss reported, exit 3. A bag
    without metadata.yaml (recorder killed): refused naming the command; --recover plays it."""
    from halo_ros.tools.bags import recover_bag

    bag = tmp_path / "bag"
    w = BagWriter(bag, chunk_size=8 * 1024)
    w.add_topic("/mission/phase", "std_msgs/msg/String", [QosSpec(history="unknown", depth=0)])
    for i in range(2000):
        w.write("/mission/phase", START + i * 100_000, _wire(jazzy_typestore().types[
            "std_msgs/msg/String"](data=f"phase_{i:04d}_" + "x" * 40), "std_msgs/msg/String"))
    chunks = list(w._store.w.chunks)
    w.close()
    f = next(bag.glob("*.mcap"))
    data = bytearray(f.read_bytes())
    at = len(data) // 2
    data[at:at + 4096] = b"\x5a" * 4096
    f.write_bytes(bytes(data))
    lost = sum(c.message_count for c in chunks if c.offset < at + 4096 and c.offset + c.length > at)
    r = _run_cli("halo_ros.nodes.bag_player", str(bag), "--rate", "1000", "--delay", "0")
    assert r.returncode == 3, r.stderr
    assert f"{lost} message(s) lost" in r.stderr and "DAMAGED" in r.stderr
    assert f"published {2000 - lost} messages" in r.stdout
    (bag / "metadata.yaml").unlink()
    f.write_bytes(f.read_bytes()[:-200])  # no footer: as a killed recorder leaves it
    r = _run_cli("halo_ros.nodes.bag_player", str(bag))
    assert r.returncode == 1 and f"halo_bag_recover {bag}" in r.stderr
    r = _run_cli("halo_ros.nodes.bag_player", str(bag), "--recover", "--rate", "1000",
                 "--delay", "0")
    assert r.returncode == 3 and "recovered" in r.stdout, r.stderr  # the damage is still lost
    assert recover_bag(bag).already_complete


# ------------------------------------------------- replay into the transformation planner
def _distinct(seq: list[np.ndarray], tol: float = 1e-12) -> list[np.ndarray]:
    """The sequence with consecutive repeats (holds) removed."""
    out = [seq[0]]
    for q in seq[1:]:
        if np.max(np.abs(q - out[-1])) > tol:
            out.append(q)
    return out


def _drop(ros, node) -> None:
    """Remove one node from the harness before the test ends (the rest is torn down later)."""
    ros.executor.remove_node(node)
    ros.nodes.remove(node)
    node.destroy_node()


@pytest.mark.slow
def test_replay_into_planner_reproduces_its_live_output(ros, tmp_path):
    """Live: joint_states (50 Hz, from octagon servos that follow the planner's joint_targets) and
    one target_form (oval) into a planner; the recorder records inputs and the planner's
    joint_targets. Replay: the bag's inputs into a fresh planner; its joint_targets must be the
    recorded ones: same moving sequence, same final form."""
    from rclpy.duration import Duration
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState

    from halo_ros.core.config import load_config
    from halo_ros.nodes.transformation_planner import TransformationPlannerNode
    from halo_ros.planning.planner import key_forms
    from halo_ros.tools.bags import BagReader

    config = ROOT / "config" / "halo.yaml"
    forms = dict(key_forms(load_config(config)))
    names = [f"joint{i}" for i in range(1, 9)]

    def planner():
        return ros.add(TransformationPlannerNode(
            context=ros.context, parameter_overrides=[Parameter("config_file",
                                                                value=str(config))]))

    def joint_state(q):
        return JointState(name=names, position=[float(v) for v in q])

    # ---- live run
    live = planner()
    source = ros.node("servo_source")
    js_pub = source.create_publisher(JointState, "joint_states", 10)
    target_pub = source.create_publisher(JointState, "target_form", 5)
    servo = {"q": forms["octagon"]}  # servos that follow the planner's joint_targets
    source.create_subscription(JointState, "joint_targets",
                               lambda m: servo.update(q=np.array(m.position)), 10)
    source.create_timer(0.02, lambda: js_pub.publish(joint_state(servo["q"])))
    out = tmp_path / "live"
    with _record(tmp_path, "joint_states", "target_form", "joint_targets", "-o", str(out)) as proc:
        assert ros.spin_until(lambda: all(_recorder_subscribed(source, t) for t in (
            "/joint_states", "/target_form", "/joint_targets")), timeout=30.0)
        assert ros.spin_until(lambda: live.state == "idle", timeout=15.0), live.state
        # Matched on the writers' side too (discovery is two-sided), then some held outputs.
        assert ros.spin_until(lambda: target_pub.get_subscription_count() >= 2 and
                              live.pub_targets.get_subscription_count() >= 1, timeout=15.0)
        ros.spin_for(0.3)
        target_pub.publish(joint_state(forms["oval"]))
        assert ros.spin_until(lambda: live.state == "reached", timeout=60.0), live.state
        ros.spin_for(1.0)  # held targets after reaching: the replay has inputs beyond its end
        for pub in (js_pub, target_pub):
            assert pub.wait_for_all_acked(Duration(seconds=10))
        code, _, err = stop_process(proc, timeout=30.0)
    assert code == 0, err
    _drop(ros, live)
    _drop(ros, source)
    with BagReader(out) as r:
        recorded = [np.array(r.deserialize(m).position) for m in r.messages(["/joint_targets"])]
        assert r.info.topics["/target_form"].count == 1
    live_moves = _distinct(recorded)
    assert len(live_moves) > 5  # it really moved (octagon -> oval is ~10 steps and more)
    np.testing.assert_allclose(live_moves[0], forms["octagon"], atol=1e-12)

    # ---- replay into a fresh planner
    replay = planner()
    listener = ros.node("listener")
    outputs = ros.subscribe(listener, JointState, "joint_targets", 100)
    with _play(str(out), "--topics", "/joint_states", "/target_form", "--delay", "0",
                 "--wait-for-subscribers", "--ros-args", *QUICK) as proc:
        assert ros.spin_until(lambda: proc.poll() is not None, timeout=60.0)
        code, out_, err = wait_process(proc)
        # (the node itself reports "stale" once the bag's joint_states end; its plan is done)
        assert ros.spin_until(lambda: replay.planner.state == "reached", timeout=30.0), \
            (replay.planner.state, code, out_, err)
    assert code == 0, err
    replay_moves = _distinct([np.array(m.position) for m in outputs.msgs])
    assert len(replay_moves) == len(live_moves)
    for a, b in zip(replay_moves, live_moves, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    np.testing.assert_allclose(replay_moves[-1], forms["oval"], atol=1e-3)


def _odom_bag(path: Path, seconds: float) -> int:
    """A bag of /odom at 50 Hz for ``seconds``; returns the message count."""
    stream = QosSpec(history="unknown", depth=0)
    n = round(seconds * 50)
    with BagWriter(path) as w:
        w.add_topic("/odom", "nav_msgs/msg/Odometry", [stream])
        for i in range(n):
            w.write("/odom", START + i * 20_000_000, _wire(_zero_odom(), "nav_msgs/msg/Odometry"))
    return n


def test_player_never_publishes_robot_inputs_into_a_live_graph(ros, tmp_path):
    """A live /odom publisher: the player refuses before the first message (one line, exit 4);
    remapped to /replay/odom it plays everything. Started into an empty graph, it stops once a
    live /odom publisher appears (exit 4), long before the 20 s bag ends."""
    from nav_msgs.msg import Odometry

    bag = tmp_path / "bag"
    _odom_bag(bag, 20.0)
    short = tmp_path / "short"
    n_short = _odom_bag(short, 0.5)
    node = ros.node("mocap")
    live = node.create_publisher(Odometry, "odom", 10)
    heard = ros.subscribe(node, Odometry, "odom", 100)
    replay = ros.subscribe(node, Odometry, "/replay/odom", 100)
    with _play(str(bag), "--delay", "1.0") as proc:
        code, out, err = wait_process(proc, timeout=60.0)
    assert code == 4, (out, err)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(
        "bag_player: refusing to replay /odom (1 publisher): the graph already has a live "
        "publisher"), err
    assert len(heard) == 0 and live.get_subscription_count() >= 1
    with _play(str(short), "--wait-for-subscribers", "--ros-args", "-r",
               "/odom:=/replay/odom", *QUICK) as proc:
        code, out, err = wait_process(proc, timeout=60.0)
        assert code == 0, err
    assert ros.spin_until(lambda: len(replay) == n_short, 10.0), len(replay)
    _drop(ros, node)
    listener = ros.node("listener")
    heard = ros.subscribe(listener, Odometry, "odom", 1000)
    with _play(str(bag), "--delay", "0.5", "--ros-args", *QUICK) as proc:
        assert ros.spin_until(lambda: len(heard) >= 5, 30.0)
        late = listener.create_publisher(Odometry, "odom", 10)
        code, out, err = wait_process(proc, timeout=30.0)
    assert late is not None and code == 4, (out, err)
    assert "refusing to replay /odom (1 publisher)" in err
    assert len(heard) < 20 * 50 // 2  # stopped well before the bag's end


@pytest.mark.slow
def test_player_waits_for_discovery_before_the_first_robot_input(ros, tmp_path):
    """An armed controller that joins the graph 1 s after the player has made its publishers
    (no --delay) is still seen before the first /odom message: refused, exit 4, nothing heard.
    Without the start-up discovery wait the player would be playing by then."""
    from nav_msgs.msg import Odometry
    from std_msgs.msg import Bool

    from halo_ros.nodes import interfaces as itf

    bag = tmp_path / "bag"
    _odom_bag(bag, 5.0)
    with _play(str(bag), "--delay", "0") as proc:
        while "[bag_player] /odom" not in (line := proc.stdout.readline()):
            assert line, "the player exited before making its publishers"
        ros.spin_for(1.0)
        fc = ros.node("flight_controller")
        heard = ros.subscribe(fc, Odometry, "odom", 100)
        itf.publisher(fc, "flight_controller/armed").publish(Bool(data=True))
        code, out, err = wait_process(proc, timeout=60.0)
    assert code == 4, (out, err)
    assert "refusing to replay /odom: a flight controller is armed" in err, err
    ros.spin_for(0.5)
    assert len(heard) == 0


@pytest.fixture
def tiny_disk(tmp_path):
    """A 1 MiB tmpfs (skipped when it cannot be mounted: needs root)."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
                       check=False, capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {r.stderr.strip() or r.returncode}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False, capture_output=True)


def test_recorder_on_a_full_disk_stops_with_one_line_and_keeps_the_bag(ros, tmp_path,
                                                                       tiny_disk):
    """30 KB messages at 100 Hz into a 1 MiB tmpfs: the recorder stops by itself with exit 1
    and one stderr line (no traceback) saying what was kept; the bag (copied off the full disk,
    recovered if it had no room for its index) reads back every message it counts."""
    from std_msgs.msg import String

    from halo_ros.tools.bags import recover_bag

    node = ros.node("big_source")
    pub = node.create_publisher(String, "big", 100)
    payload = "x" * 30_000
    node.create_timer(0.01, lambda: pub.publish(String(data=payload)))
    out = tiny_disk / "bag"
    with _record(tmp_path, "/big", "-o", str(out), "--ros-args", "-p",
                 "flush_interval:=0.1") as proc:
        assert ros.spin_until(lambda: proc.poll() is not None, 60.0)  # stops by itself
        code, stdout, err = wait_process(proc, timeout=10.0)
    assert code == 1, (stdout, err)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"bag_recorder: error: {out}: writing failed: No space left on "
                               f"device; recording stopped; "), lines[0]
    kept = int(lines[0].split("recording stopped; ")[1].split(" messages")[0])
    assert kept >= 10
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    if "halo_bag_recover" in lines[0]:
        recover_bag(copy)
    got = read_messages(copy)
    assert len(got) == kept and all(len(m.data) > 30_000 for m in got)


def test_recorder_into_an_unwritable_folder_is_one_line_exit_1(tmp_path):
    r = subprocess.run([sys.executable, "-m", "halo_ros.nodes.bag_recorder", "/odom", "-o",
                        "/proc/halo_bag"], check=False, capture_output=True, text=True,
                       timeout=60, env={**os.environ, **ENV})
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 1 and len(lines) == 1, r.stderr
    assert lines[0].startswith("bag_recorder: error: /proc/halo_bag: cannot create bag:")


@pytest.mark.slow  # (the rule is also tested without processes, in less than a second)
def test_player_never_publishes_robot_inputs_while_a_controller_is_armed(ros, tmp_path):
    """No other /odom publisher, but /flight_controller/armed (latched) says true: the player
    refuses before its first message (one line, exit 4). Remapped into /replay, whose namespace
    has no armed controller, it plays everything; once the controller is disarmed, /odom plays
    too."""
    from nav_msgs.msg import Odometry
    from std_msgs.msg import Bool

    from halo_ros.nodes import interfaces as itf

    bag = tmp_path / "bag"
    n = _odom_bag(bag, 0.5)
    fc = ros.node("flight_controller")
    armed = itf.publisher(fc, "flight_controller/armed")
    armed.publish(Bool(data=True))
    heard = ros.subscribe(fc, Odometry, "odom", 100)
    replay = ros.subscribe(fc, Odometry, "/replay/odom", 100)
    with _play(str(bag), "--delay", "0.5") as proc:
        code, out, err = wait_process(proc, timeout=60.0)
    assert code == 4, (out, err)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(
        "bag_player: refusing to replay /odom: a flight controller is armed"), err
    ros.spin_for(0.5)
    assert len(heard) == 0
    with _play(str(bag), "--wait-for-subscribers", "--ros-args", "-r",
               "/odom:=/replay/odom", *QUICK) as proc:
        code, out, err = wait_process(proc, timeout=60.0)
    assert code == 0, err
    assert ros.spin_until(lambda: len(replay) == n, 10.0), len(replay)
    armed.publish(Bool(data=False))
    with _play(str(bag), "--wait-for-subscribers", "--ros-args", *QUICK) as proc:
        code, out, err = wait_process(proc, timeout=60.0)
    assert code == 0, err
    assert ros.spin_until(lambda: len(heard) == n, 10.0), len(heard)


def _custom_type_bag(path: Path) -> Path:
    """A single MCAP file: /foo of a type no installed package defines (its definition in the
    file) and /phase (std_msgs/String), 5 messages each."""
    from halo_ros.tools.mcap import McapWriter

    ts = jazzy_typestore()
    w = McapWriter(path, fsync=False)
    foo = w.add_channel("/foo", w.add_schema("custom_msgs/msg/Foo", "ros2msg", "int32 x\n"))
    phase = w.add_channel("/phase", w.add_schema("std_msgs/msg/String", "ros2msg",
                                                 "string data\n"))
    for i in range(5):
        w.write(foo, START + i * 10**8, b"\x00\x01\x00\x00" + i.to_bytes(4, "little"))
        w.write(phase, START + i * 10**8 + 1, bytes(ts.serialize_cdr(
            ts.types["std_msgs/msg/String"](data=f"p{i}"), "std_msgs/msg/String")))
    w.close()
    return path


def test_player_refuses_a_named_topic_it_cannot_publish(tmp_path):
    """--topics /foo, a type without a Python class here: the player published nothing and
    exited 0 (an ERROR log line only); refused in one line, exit 1, before anything plays."""
    bag = _custom_type_bag(tmp_path / "custom.mcap")
    r = _run_cli("halo_ros.nodes.bag_player", str(bag), "--topics", "/foo", "-d", "0",
                 "--ros-args", "-p", "discovery_wait:=0.0")
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 1 and len(lines) == 1, r.stderr
    assert lines[0].startswith(f"bag_player: error: {bag}: cannot replay /foo: no Python type "
                               "custom_msgs/msg/Foo"), lines[0]
    assert "published" not in r.stdout


def test_recorder_stops_when_the_disk_refuses_a_new_topic(ros, tmp_path):
    """The disk is full when a topic appears: its definition cannot be written. The recorder
    skipped the topic with an ERROR log line and went on recording nothing, never stopping;
    it stops with the write error (exit 1 and the failure line), as for a message."""
    from std_msgs.msg import String

    from halo_ros.nodes.bag_recorder import BagRecorder, parse_args

    node = ros.node("late_source")
    out = tmp_path / "bag"
    rec = ros.add(BagRecorder(parse_args(["/late", "--progress-interval", "0"]), out,
                              context=ros.context))
    store = rec.writer._store.w
    store._f = FullDisk(store._f, 0)
    node.create_publisher(String, "late", 10)
    assert ros.spin_until(lambda: rec.failure != "" or "/late" in rec.core.skipped, 30.0)
    assert rec.failure == f"{out}: writing failed: No space left on device", rec.core.skipped
    rec.stop_recording()
    rec.close_bag()
    line = rec.core.failure_line()
    assert line.startswith(f"{rec.failure}; recording stopped; 0 messages kept in {out}")


def test_player_refuses_a_topic_recorded_with_another_definition(tmp_path):
    """/phase recorded with a type hash that is not the installed std_msgs/String's (another
    version of the definition): its bytes were published as the installed type's, which a
    subscriber decodes wrongly without a word. Named in --topics: refused in one line, exit 1;
    among the others: left out with an error line, the rest played."""
    from std_msgs.msg import Bool, String

    from halo_ros.tools.bags import type_definition

    bag = tmp_path / "bag"
    other = "RIHS01_" + "ab" * 32
    assert other != type_definition("std_msgs/msg/String")[1]
    with BagWriter(bag) as w:
        w.add_topic("/phase", "std_msgs/msg/String", [QosSpec()], type_hash=other)
        w.add_topic("/ok", "std_msgs/msg/Bool", [QosSpec()])
        from rclpy.serialization import serialize_message

        w.write("/phase", START, serialize_message(String(data="x")))
        w.write("/ok", START + 1, serialize_message(Bool(data=True)))
    args = ("-d", "0", "--ros-args", "-p", "discovery_wait:=0.0", "-p", "ack_timeout:=0.0")
    r = _run_cli("halo_ros.nodes.bag_player", str(bag), "--topics", "/phase", *args)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 1 and len(lines) == 1, r.stderr
    assert lines[0].startswith(f"bag_player: error: {bag}: cannot replay /phase: recorded "
                               f"with type hash {other}"), lines[0]
    r = _run_cli("halo_ros.nodes.bag_player", str(bag), *args)
    assert r.returncode == 0, r.stderr
    assert "not replaying /phase: recorded with type hash" in r.stderr
    assert "published 1 messages" in r.stdout and "/ok  1" in r.stdout, r.stdout


@pytest.mark.parametrize("args, message", [
    (["--start-offset", "nan"], "--start-offset must be a finite number >= 0, got nan"),
    (["--start-offset", "inf"], "--start-offset must be a finite number >= 0, got inf"),
    (["--delay", "nan"], "--delay must be a finite number >= 0, got nan"),
    (["--delay", "inf"], "--delay must be a finite number >= 0, got inf"),
    (["--rate", "inf"], "--rate must be a finite number > 0, got inf"),
    (["--clock", "nan"], "--clock must be a finite rate > 0 Hz, got nan"),
    (["--clock", "-5"], "--clock must be a finite rate > 0 Hz, got -5.0"),
])
def test_player_refuses_non_finite_or_negative_numbers(args, message, capsys):
    """NaN and infinite offsets and delays ended in a ValueError / OverflowError traceback
    (or, --delay nan, no delay at all), a negative --clock published /clock without pause:
    a usage error, exit 2."""
    from halo_ros.nodes.bag_player import parse_args

    with pytest.raises(SystemExit) as stop:
        parse_args(["bag", *args])
    assert stop.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("args, message", [
    (["--discovery-interval", "nan"], "--discovery-interval: discovery_interval: must be "),
    (["--discovery-interval", "-1"], "--discovery-interval: discovery_interval: must be >= 0.05"),
    (["--discovery-interval", "inf"], "--discovery-interval: discovery_interval: must be "),
    (["--progress-interval", "nan"], "--progress-interval: progress_interval: must be "),
])
def test_recorder_refuses_intervals_outside_their_parameter_range(args, message, capsys):
    """A NaN, negative or infinite --discovery-interval ended in a traceback after the bag
    folder was made (left without metadata.yaml); a NaN --progress-interval turned the
    progress lines off. Checked against the parameter's range first: exit 2, nothing made."""
    from halo_ros.nodes.bag_recorder import parse_args

    with pytest.raises(SystemExit) as stop:
        parse_args(["/odom", *args])
    assert stop.value.code == 2
    assert message in capsys.readouterr().err
