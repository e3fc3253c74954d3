"""hardware_bridge node over real DDS, with the board emulator on UDP loopback (MAVLink) or a pty.

Deadline checks measure at the emulator (its receive times) and allow stated slack for a loaded
2-core machine; they never assert speed, only that a deadline is met.
"""

from __future__ import annotations

import math
import os
import struct
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("rclpy")

from harness import start_process, stop_process

from halo_ros.hardware.bridge import ThrustCurve
from halo_ros.hardware.protocols.messages import FLAG_ESC_ARMED
from halo_ros.sim.emulator import make_emulator

ROOT = Path(__file__).resolve().parent.parent
ENV = {"PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", ""))
                                     if p)}
NAMES = [f"joint{i}" for i in range(1, 9)]
CURVE = ThrustCurve()
# s, scheduling slack on a shared, loaded 2-core machine (exact deadlines: test_bridge.py)
SLACK = 0.25


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


@pytest.fixture(params=["mavlink", "serial"])
def rig(request, ros, tmp_path, config_path):
    """``make(**params) -> (bridge node, emulator)``; everything is torn down afterwards."""
    from rclpy.parameter import Parameter

    from halo_ros.nodes.hardware_bridge import HardwareBridge

    made = []

    def make(emu_key: str = "", **params):
        if request.param == "mavlink":
            emu = make_emulator("mavlink", "udpin:127.0.0.1:0", signing_key=emu_key)
            link = {"transport": "mavlink",
                    "mavlink_url": f"udpout:127.0.0.1:{emu.transport.link.address[1]}"}
        else:
            emu = make_emulator("serial", pty=str(tmp_path / f"board{len(made)}"))
            link = {"transport": "serial", "serial_port": str(tmp_path / f"board{len(made)}")}
        emu.start()
        overrides = [Parameter(k, value=v) for k, v in
                     {"config_file": str(config_path), **link, **params}.items()]
        node = HardwareBridge(context=ros.context, parameter_overrides=overrides)
        made.append((node, emu))
        ros.add(node)
        return node, emu

    make.protocol = request.param
    yield make
    for node, emu in made:
        if node.runner is not None:
            node.runner.stop()
        emu.stop()


class Driver:
    """Test-side node: latched arm state, thrust and joint-target publishers, collectors."""

    def __init__(self, ros, collect: bool = True) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Bool, Float64MultiArray

        from halo_ros.nodes.common import LATCHED_QOS

        self.ros = ros
        self.node = ros.node("driver")
        self.armed = self.node.create_publisher(Bool, "flight_controller/armed", LATCHED_QOS)
        self.thrust = self.node.create_publisher(Float64MultiArray, "rotor_thrusts", 50)
        self.targets = self.node.create_publisher(JointState, "joint_targets", 10)
        if collect:
            self.joint_states = ros.subscribe(self.node, JointState, "joint_states")
            self.diagnostics = ros.subscribe(self.node, DiagnosticArray, "diagnostics")
        self.Bool, self.F64, self.JS = Bool, Float64MultiArray, JointState

    def arm(self, value: bool) -> None:
        self.armed.publish(self.Bool(data=value))

    def send_thrust(self, values) -> None:
        self.thrust.publish(self.F64(data=[float(v) for v in values]))

    def send_targets(self, q) -> None:
        self.targets.publish(self.JS(name=NAMES, position=[float(v) for v in q]))

    def status(self, name: str):
        """The latest DiagnosticStatus named ``hardware_bridge: <name>`` (or None)."""
        for arr in reversed(self.diagnostics.msgs):
            for st in arr.status:
                if st.name == f"hardware_bridge: {name}":
                    return st
        return None

    def value(self, name: str, key: str):
        st = self.status(name)
        return None if st is None else {kv.key: kv.value for kv in st.values}.get(key)


def ready(ros, node, emu, driver: Driver, timeout: float = 15.0) -> None:
    """Armed, link up and ESCs armed (the board has seen its run of safe commands)."""
    driver.arm(True)
    ok = ros.spin_until(lambda: node.core.link_up and node.core.armed and emu.esc_armed
                        and bool((node.core.board_flags or 0) & FLAG_ESC_ARMED), timeout)
    assert ok, (node.core.link_up, node.core.armed, emu.esc_armed, node.core.board_flags)


def stream(driver: Driver, values_of, count: int, rate: float = 200.0) -> threading.Thread:
    """Publish ``values_of(k)`` for k < count at ``rate`` Hz from a thread (absolute schedule)."""
    def run() -> None:
        t0 = time.monotonic()
        for k in range(count):
            delay = t0 + k / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            driver.send_thrust(values_of(k))

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


# ---------------------------------------------------------------- behaviour

def test_commands_reach_the_board_and_feedback_comes_back(ros, rig):
    node, emu = rig(diagnostics_rate=5.0)
    d = Driver(ros)
    ready(ros, node, emu, d)
    thrust = [1.0, 2.0, 4.0, 6.0, 8.0, 12.0, 16.5, 30.0]
    expected = tuple(f32(u) for u in CURVE.command(thrust))

    def board_has_it() -> bool:
        d.send_thrust(thrust)
        last = emu.last_command()
        return last is not None and last.commands == expected and last.accepted

    assert ros.spin_until(board_has_it, 10.0)
    assert emu.outputs == pytest.approx(expected, abs=1e-7)
    d.send_targets([0.6, 0.5, 0.4, 0.3, 0.2, 0.1, 0.0, 2.0])  # last one clamps to pi/2
    target = (0.6, 0.5, 0.4, 0.3, 0.2, 0.1, 0.0, math.pi / 2)
    assert ros.spin_until(lambda: emu.last_joint_targets is not None and
                          emu.last_joint_targets == pytest.approx(target, abs=1e-6), 10.0)
    assert ros.spin_until(lambda: d.joint_states.last is not None and
                          d.joint_states.last.position[0] == pytest.approx(0.6, abs=0.01), 10.0)
    js = d.joint_states.last
    assert list(js.name) == NAMES and len(js.velocity) == 8
    assert js.header.stamp.sec > 0
    recent = [tuple(f32(v) for v in q) for _, q in list(emu.feedback_log)[-50:]]
    assert any(tuple(f32(v) for v in js.position) == q for q in recent)
    assert ros.spin_until(lambda: d.value("motor 1", "rpm") is not None and
                          d.value("link", "rtt_median_ms") not in (None, "n/a"), 10.0)
    link = d.status("link")
    vals = {kv.key: kv.value for kv in link.values}
    assert link.level == b"\x00" and vals["link"] == "up"
    # traffic flows and nothing is lost or corrupted (the rate itself depends on the machine's
    # load here: the board sends ~130 frames/s; the bridge's throughput has its own test)
    assert float(vals["rx_rate_hz"]) > 10.0 and int(vals["rx_frames"]) > 50
    assert (vals["crc_errors"], vals["seq_gaps"], vals["dropped"]) == ("0", "0", "0")
    assert float(vals["rtt_median_ms"]) < 1000.0
    assert float(d.value("motor 7", "rpm")) > 0.0


# ------------------------------------------- deadlines: the bridge as its own process (as deployed)
# Timing is measured at the emulator (its receive times, this process's monotonic clock) and the
# bridge is observed from outside, through its diagnostics: a busy test process cannot delay the
# bridge's own timers.

class ProcessRig:
    """The emulator here, ``hardware_bridge`` as a subprocess, a :class:`Driver` with collectors."""

    def __init__(self, ros, tmp_path, config_path, protocol: str, **params) -> None:
        if protocol == "mavlink":
            self.emu = make_emulator("mavlink", "udpin:127.0.0.1:0")
            link = {"transport": "mavlink",
                    "mavlink_url": f"udpout:127.0.0.1:{self.emu.transport.link.address[1]}"}
        else:
            self.emu = make_emulator("serial", pty=str(tmp_path / "board"))
            link = {"transport": "serial", "serial_port": str(tmp_path / "board")}
        self.emu.start()
        args = [a for k, v in {"config_file": config_path, "diagnostics_rate": 10.0, **link,
                               **params}.items() for a in ("-p", f"{k}:={v}")]
        self.proc = start_process(["-m", "halo_ros.nodes.hardware_bridge", "--ros-args", *args],
                                  **ENV)
        self.ros, self.d = ros, Driver(ros)

    def ready(self, armed: bool = True, timeout: float = 30.0) -> None:
        """Link up, ESCs armed, and the bridge has seen the board say so (diagnostics)."""
        self.d.arm(armed)
        ok = self.ros.spin_until(
            lambda: self.emu.esc_armed and bool(self.emu.bridge_flags & 1) == armed
            and self.d.value("commands", "esc_armed") == "True"
            and self.d.value("link", "link") == "up", timeout)
        assert ok, (self.emu.esc_armed, self.emu.bridge_flags, self.d.status("commands"),
                    self.proc.poll() is None or self.proc.stderr.read())

    def counter(self, name: str, key: str) -> int:
        v = self.d.value(name, key)
        return -1 if v is None else int(v)

    def close(self) -> tuple[int, str]:
        code, _, err = stop_process(self.proc)
        self.emu.stop()
        return code, err


@pytest.fixture(params=["mavlink", "serial"])
def proc_rig(request, ros, tmp_path, config_path):
    """``make(**bridge params) -> ProcessRig``; the bridge must exit 0 on SIGINT afterwards."""
    made: list[ProcessRig] = []

    def make(**params) -> ProcessRig:
        made.append(ProcessRig(ros, tmp_path, config_path, request.param, **params))
        return made[-1]

    yield make
    for r in made:
        code, err = r.close()
        assert code == 0, err


def test_disarmed_bridge_never_spins_the_motors(proc_rig):
    r = proc_rig()
    r.ready(armed=False)
    n0, thrust0 = len(r.emu.commands), r.counter("commands", "thrust_msgs")
    th = stream(r.d, lambda k: [10.0] * 8, 100)
    r.ros.spin_until(lambda: not th.is_alive(), 10.0)
    # the bridge received (most of) the stream, and the board got a command stream meanwhile
    assert r.ros.spin_until(lambda: r.counter("commands", "thrust_msgs") >= thrust0 + 50, 5.0)
    seen = list(r.emu.commands)[n0:]
    assert len(seen) >= 10
    assert all(c.commands == (0.0,) * 8 for c in seen)
    assert r.emu.outputs == pytest.approx((0.0,) * 8)


def test_thrust_stream_stop_gives_the_safe_command_within_the_timeout(proc_rig):
    r = proc_rig(thrust_timeout=0.1, command_rate=100.0)
    r.ready()
    th = stream(r.d, lambda k: [6.0 + 0.01 * k] * 8, 60)
    r.ros.spin_until(lambda: not th.is_alive(), 10.0)
    assert r.ros.spin_until(lambda: r.emu.last_command().commands == (0.0,) * 8, 3.0)
    cmds = list(r.emu.commands)
    final = next(c.commands for c in reversed(cmds) if c.commands != (0.0,) * 8)
    assert final[0] > 0.0  # thrust did reach the board while the stream ran
    # from the first arrival of the last thrust (the bridge repeats it at command_rate) ...
    t_last = next(c.t for c in cmds if c.commands == final)
    # ... to the first safe command after it: timeout + one 10 ms tick (+ slack)
    t_safe = next(c.t for c in cmds if c.t > t_last and c.commands == (0.0,) * 8)
    assert 0.1 - 0.02 <= t_safe - t_last <= 0.1 + 0.01 + SLACK, t_safe - t_last
    assert r.ros.spin_until(lambda: r.counter("commands", "thrust_timeouts") >= 1, 3.0)
    # WARN: motors safe, no fresh thrust (once the last late sample, if any, has aged out)
    assert r.ros.spin_until(lambda: r.d.status("commands").level == b"\x01", 5.0), \
        r.d.status("commands")


def test_board_heartbeat_loss_takes_the_link_down_and_stales_joint_states(proc_rig):
    # 1.5 s: above the board's 1 s heartbeat period plus jitter (1.0 would flap the link)
    r = proc_rig(heartbeat_timeout=1.5, command_rate=100.0)
    r.ready()
    assert r.ros.spin_until(lambda: len(r.d.joint_states) > 5, 10.0)
    r.emu.heartbeat_enabled = False
    last_hb = r.emu.last_heartbeat_sent
    # the bridge stops commanding the board once the link is down ...
    assert r.ros.spin_until(lambda: r.d.value("link", "link") == "down", 5.0)
    cmds = list(r.emu.commands)
    t_stop = cmds[-1].t
    # ... heartbeat_timeout after the last heartbeat: not before (minus one 50 ms keepalive
    # period: without a thrust stream the safe command is repeated at 20 Hz), not much after
    assert 1.5 - 0.06 <= t_stop - last_hb <= 1.5 + 0.01 + SLACK, t_stop - last_hb
    assert r.d.status("link").level == b"\x02"           # ERROR
    assert r.d.status("joint_states").level == b"\x03"   # STALE
    assert r.d.status("commands").level == b"\x02"       # commands stopped
    published = r.counter("joint_states", "published")
    withheld = r.counter("joint_states", "withheld_link_down")
    n_diag = len(r.d.diagnostics)
    assert r.ros.spin_until(lambda: len(r.d.diagnostics) >= n_diag + 5, 5.0)  # 0.5 s at 10 Hz
    assert r.counter("joint_states", "published") == published   # nothing passed on as fresh
    assert r.counter("joint_states", "withheld_link_down") > withheld + 10
    assert len(r.emu.commands) == len(cmds)                     # commands stayed stopped
    n_js = len(r.d.joint_states)
    r.emu.heartbeat_enabled = True                              # the board comes back
    assert r.ros.spin_until(lambda: r.d.value("link", "link") == "up"
                            and len(r.d.joint_states) > n_js + 5, 5.0)
    # up again: one more up than losses (a stalled test process may add a flap before)
    losses = r.counter("link", "link_losses")
    assert losses >= 1 and r.counter("link", "link_ups") == losses + 1


def test_nonfinite_thrust_is_safe_and_counted(ros, rig):
    node, emu = rig(diagnostics_rate=10.0)
    d = Driver(ros)
    ready(ros, node, emu, d)
    assert ros.spin_until(lambda: (d.send_thrust([7.0] * 8) or True) and
                          emu.last_command().commands[0] > 0.3, 5.0)
    d.send_thrust([7.0] * 7 + [math.nan])
    assert ros.spin_until(lambda: emu.last_command().commands == (0.0,) * 8, 2.0)
    # counted once (the wait is long: under load the shared executor takes its inputs late)
    assert ros.spin_until(lambda: d.value("commands", "thrust_nonfinite") not in (None, "0"),
                          15.0), d.status("commands")
    assert d.value("commands", "thrust_nonfinite") == "1"


@pytest.mark.parametrize("seconds", [pytest.param(2.0, id="2s"),
                                     pytest.param(10.0, id="10s", marks=pytest.mark.slow)])
def test_200hz_thrust_stream_loses_nothing(proc_rig, seconds: float):
    """Distinct thrusts at 200 Hz (2 s by default, 10 s with -m slow: on CI the 10 s run once saw
    the test process stall past the emulated board's 0.3 s watchdog, which then rejected
    commands), each one at the board, in order. The bridge as its own process (as deployed);
    the emulator and the publisher here."""
    r = proc_rig()
    r.ready()  # linked, armed, and the bridge has seen the board's ESCs armed
    emu, d = r.emu, r.d
    count = int(200 * seconds)
    thrust = [1.0 + 0.001 * k for k in range(count)]
    expected = {f32(float(u)): k for k, u in enumerate(CURVE.command(thrust))}
    n0 = len(emu.commands)
    th = stream(d, lambda k: [thrust[k]] + [5.0] * 7, count)
    r.ros.spin_until(lambda: not th.is_alive(), seconds + 30.0)
    last = f32(float(CURVE.command([thrust[-1]])[0]))
    r.ros.spin_until(lambda: emu.last_command().commands[0] == last, 5.0)
    got = [expected.get(c.commands[0]) for c in list(emu.commands)[n0:] if c.accepted]
    got = [k for k in got if k is not None]
    missing = sorted(set(range(count)) - set(got))
    if missing:  # say where they were lost: DDS (bridge never saw them) or the link
        n_diag = len(d.diagnostics)
        r.ros.spin_until(lambda: len(d.diagnostics) > n_diag + 2, 5.0)
        pytest.fail(f"{len(missing)} of {count} lost, first {missing[:10]}; bridge received "
                    f"{d.value('commands', 'thrust_msgs')}; board link {emu.transport.stats}; "
                    f"board watchdog trips {emu.watchdog_trips}")
    assert got == sorted(got)                 # in order (keepalive repeats allowed)
    st = emu.transport.stats
    assert st.dropped == 0 and st.seq_gaps == 0


@pytest.mark.parametrize("rig", ["mavlink"], indirect=True)  # signing is a MAVLink feature
def test_signing_key_parameter(ros, rig):
    node, _ = rig(emu_key="shared secret", signing_key="shared secret")
    assert ros.spin_until(lambda: node.core.link_up, 10.0)
    bad, bad_emu = rig(emu_key="shared secret", signing_key="wrong")
    ros.spin_for(1.5)
    assert not bad.core.link_up
    assert bad.transport.stats.signature_errors > 0 and bad_emu.transport.stats.signature_errors > 0


# ---------------------------------------------------------------- defaults, as processes

def test_defaults_find_each_other(ros):
    """`hardware_bridge` and `python -m halo_ros.sim.emulator`, both without arguments."""
    from sensor_msgs.msg import JointState

    emu = start_process(["-m", "halo_ros.sim.emulator"], **ENV)
    bridge = None
    try:
        end = time.monotonic() + 20
        while emu.poll() is None and time.monotonic() < end:
            line = emu.stdout.readline()
            if "halo board emulator:" in line:
                break
        if emu.poll() is not None:
            err = emu.stderr.read()
            if "Address already in use" in err:
                pytest.skip("default port 14600 busy (another run uses the defaults)")
            pytest.fail(err)
        bridge = start_process(["-m", "halo_ros.nodes.hardware_bridge"], **ENV)
        listener = ros.node("listener")
        js = ros.subscribe(listener, JointState, "joint_states")
        assert ros.spin_until(lambda: len(js) >= 5, 30.0), \
            stop_process(bridge)[2] if bridge.poll() is not None else "no joint_states"
        assert list(js.last.name) == NAMES
    finally:
        if bridge is not None:
            code, _, err = stop_process(bridge)
            assert code == 0 and "Traceback" not in err, err
        stop_process(emu)
