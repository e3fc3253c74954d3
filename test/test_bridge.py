"""Bridge core without ROS: thrust curve, clamps, rate limit, failsafes, link state, runner."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from halo_ros.core.config import ConfigError, RobotParams, load_config
from halo_ros.hardware.bridge import (
    ERROR,
    OK,
    STALE,
    WARN,
    BridgeCore,
    BridgeParams,
    BridgeRunner,
    ThrustCurve,
)
from halo_ros.hardware.protocols.base import CodecStats
from halo_ros.hardware.protocols.messages import (
    FLAG_ESC_ARMED,
    ROLE_BOARD,
    Heartbeat,
    JointState,
    JointTargets,
    MotorCommand,
    TimeSync,
)
from halo_ros.hardware.transport import TransportSettings, open_transport
from halo_ros.sim.emulator import EmulatorParams, make_emulator

CURVE = ThrustCurve()


def cmds(msgs) -> list[tuple[float, ...]]:
    return [m.commands for m in msgs if isinstance(m, MotorCommand)]


def live_core(t: float = 0.0, armed: bool = True, **kw) -> BridgeCore:
    """A core whose link is up (board heartbeat with ESCs armed) and, by default, armed."""
    core = BridgeCore(BridgeParams(**kw), t)
    core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED), t)
    core.set_armed(armed, t)
    return core


# ---------------------------------------------------------------- thrust curve

def test_thrust_curve_inverts_and_clamps():
    u = np.linspace(0.0, 1.0, 101)
    assert CURVE.command(CURVE.thrust(u)) == pytest.approx(u, abs=1e-12)
    assert CURVE.thrust(1.0) == pytest.approx(16.5)
    assert CURVE.command([-3.0, 0.0, 16.5, 40.0]) == pytest.approx([0.0, 0.0, 1.0, 1.0])
    assert np.all(np.diff(CURVE.command(np.linspace(0, 16.5, 200))) > 0)
    lin = ThrustCurve((0.5, 16.0, 0.0))
    assert lin.command([0.2, 8.5]) == pytest.approx([0.0, 0.5])   # below c0: motor off
    for bad in ((0.0, -1.0, 5.0), (0.0, 0.0, 0.0), (0.0, 1.0), (0.0, math.nan, 1.0)):
        with pytest.raises(ConfigError):
            ThrustCurve(bad)


def test_thrust_curve_from_the_shipped_config():
    curve = ThrustCurve.from_config(load_config())
    assert curve.coeffs == (0.0, 1.5, 15.0) and curve.thrust_max == 16.5


# ---------------------------------------------------------------- commands and failsafes

def test_armed_thrusts_become_curve_commands_with_clamp():
    core = live_core()
    thrust = [0.0, 2.0, 4.0, 8.0, 16.5, 20.0, -1.0, 5.0]
    (cmd,) = cmds(core.on_thrusts(thrust, 0.01))
    assert cmd == pytest.approx(tuple(CURVE.command(np.clip(thrust, 0, 16.5))))
    assert cmd[5] == 1.0 and cmd[6] == 0.0 and core.c.thrust_clamped == 1


def test_disarmed_never_spins_and_disarm_is_immediate():
    core = live_core(armed=False)
    for k in range(50):
        out = core.on_thrusts([10.0] * 8, 0.01 * k) + core.tick(0.01 * k + 0.005)
        assert all(c == (0.0,) * 8 for c in cmds(out))
    core.set_armed(True, 1.0)
    assert cmds(core.on_thrusts([10.0] * 8, 1.0))[0][0] > 0.5
    assert cmds(core.set_armed(False, 1.001)) == [(0.0,) * 8]
    assert cmds(core.on_thrusts([10.0] * 8, 1.002)) == [(0.0,) * 8]


def test_thrust_timeout_sends_safe_within_one_tick():
    core = live_core(thrust_timeout=0.1, command_rate=100.0)
    core.on_thrusts([8.0] * 8, 0.0)
    t, first_safe = 0.0, None
    while t < 0.3 and first_safe is None:
        t = round(t + 0.01, 6)
        if (0.0,) * 8 in cmds(core.tick(t)):
            first_safe = t
    assert first_safe == pytest.approx(0.11)           # timeout + one 10 ms tick
    assert core.c.thrust_timeouts == 1 and core.timeout_safe_sent == (0.0, pytest.approx(0.11))
    assert cmds(core.tick(0.115)) == []                  # not resent every tick ...
    assert cmds(core.tick(0.17)) == [(0.0,) * 8]         # ... but kept alive


def test_nonfinite_and_wrong_length_thrusts():
    core = live_core()
    core.on_thrusts([8.0] * 8, 0.0)
    assert cmds(core.on_thrusts([8.0] * 7 + [math.nan], 0.01)) == [(0.0,) * 8]
    assert cmds(core.on_thrusts([math.inf] * 8, 0.02)) == [(0.0,) * 8]
    assert core.on_thrusts([8.0] * 5, 0.03) == []
    assert cmds(core.tick(0.04)) in ([], [(0.0,) * 8])   # stays safe until a good message
    assert core.c.thrust_nonfinite == 2 and core.c.thrust_bad_length == 1
    assert cmds(core.on_thrusts([8.0] * 8, 0.05))[0][0] > 0.0


def test_unarmed_escs_get_the_safe_command_until_the_board_reports_armed():
    core = BridgeCore(BridgeParams(), 0.0)
    core.on_message(Heartbeat(ROLE_BOARD, 0), 0.0)
    core.set_armed(True, 0.0)
    assert cmds(core.on_thrusts([8.0] * 8, 0.01)) == [(0.0,) * 8]
    assert core.c.esc_rearm_commands == 1
    core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED), 0.02)
    assert cmds(core.on_thrusts([8.0] * 8, 0.03))[0][0] > 0.0


# ---------------------------------------------------------------- link state

def test_link_down_stops_commands_and_withholds_joint_states():
    core = live_core(heartbeat_timeout=3.0)
    js = JointState(1, (0.1,) * 8, (0.0,) * 8)
    assert core.on_message(js, 1.0)[0] is not None
    assert cmds(core.on_thrusts([8.0] * 8, 2.9))
    assert core.link_up
    out = core.tick(3.01)
    assert not core.link_up and core.c.link_losses == 1
    assert cmds(out) == [] and not any(isinstance(m, JointTargets) for m in out)
    assert any(isinstance(m, Heartbeat) for m in core.tick(4.0))   # our heartbeat goes on
    assert core.on_thrusts([8.0] * 8, 3.02) == []
    assert core.on_message(js, 3.03)[0] is None                    # not published as fresh
    assert core.c.joint_states_dropped_link_down == 1
    levels = {name: level for level, name, _, _ in
              core.diagnostics(3.05, CodecStats(), 0, 0.0, 0.0, "test")}
    assert levels["link"] == ERROR and levels["joint_states"] == STALE
    assert levels["commands"] == ERROR
    core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED), 3.5)     # board is back
    assert core.link_up and core.c.link_ups == 2
    assert core.on_message(js, 3.51)[0] is not None


def test_no_link_at_start_means_no_commands():
    core = BridgeCore(BridgeParams(), 0.0)
    core.set_armed(True, 0.0)
    out = core.on_thrusts([8.0] * 8, 0.0) + core.tick(0.01)
    assert cmds(out) == [] and [type(m).__name__ for m in out] == ["Heartbeat", "TimeSync"]
    level, _, message, values = core.diagnostics(0.02, CodecStats(), 0, 0, 0, "x")[0]
    assert level == ERROR and "no board heartbeat" in message and values["link"] == "down"


def test_timesync_round_trip_and_reply():
    core = live_core()
    req = next(m for m in core.tick(0.0) if isinstance(m, TimeSync))
    assert req.is_request
    core.on_message(TimeSync(remote_ns=5, origin_ns=req.origin_ns), 0.0042)
    assert core.rtt[-1] == pytest.approx(0.0042)
    _, replies = core.on_message(TimeSync(0, 777), 1.0)
    assert replies == [TimeSync(remote_ns=int(1e9), origin_ns=777)]
    vals = core.diagnostics(1.0, CodecStats(), 0, 0, 0, "x")[0][3]
    assert vals["rtt_last_ms"] == pytest.approx(4.2)


# ---------------------------------------------------------------- joint targets

NAMES = [f"joint{i}" for i in range(1, 9)]


def joint_cmds(msgs):
    return [m.positions for m in msgs if isinstance(m, JointTargets)]


def test_joint_targets_clamped_rate_limited_from_measured():
    core = live_core(servo_speed=1.0, command_rate=100.0, joint_command_rate=100.0)
    core.on_message(JointState(0, (0.0,) * 8, (0.0,) * 8), 0.0)
    assert core.on_joint_targets(NAMES, [1.0, -3.0, 0.2, 0, 0, 0, 0, 0], 0.0)
    assert core.c.joint_targets_clamped == 1
    t, sent = 0.0, []
    while t < 2.5:
        t = round(t + 0.01, 6)
        sent += joint_cmds(core.tick(t))
    q = np.array(sent)
    steps = np.abs(np.diff(q, axis=0))
    assert steps.max() <= 0.009 + 1e-9            # ≤ joint_speed_fraction · servo_speed · dt
    goal = np.array([1.0, -math.pi / 2, 0.2, 0, 0, 0, 0, 0])
    # one straight segment: every joint arrives together, the largest (pi/2) at 0.9 rad/s
    first_at_target = int(np.argmax(np.all(np.abs(q - goal) < 1e-9, axis=1)))
    assert 173 <= first_at_target <= 176                     # pi/2 / 0.9 s = 174.5 ticks
    for k in (1, 2):  # proportional to joint 1 all the way
        np.testing.assert_allclose(q[:, k] * goal[0], q[:, 0] * goal[k], atol=1e-9)
    assert q[-1] == pytest.approx(goal)


def test_joint_path_walks_every_target_of_a_burst_in_order():
    """Targets arriving late and all at once (a stalled publisher) are followed one by one on
    straight segments at the servo speed, so the setpoint never cuts a chord from its position
    to the newest target; a stalled caller resumes without a jump."""
    from halo_ros.hardware.bridge import JointPath

    path = JointPath(speed=1.0, max_step=0.05)
    path.start(np.zeros(2), 0.0)
    corner = [np.array([0.1 * k, 0.0]) for k in range(1, 6)] + \
        [np.array([0.5, 0.1 * k]) for k in range(1, 6)]   # an L: along x, then along y
    for k, wp in enumerate(corner):
        path.add(wp, 0.001 * k)                            # a burst, 1 ms apart
    t, out = 0.01, []
    while t < 2.0:
        out.append(path.advance(t).copy())
        t = round(t + 0.01, 6)
    q = np.array(out)
    assert np.max(np.abs(np.diff(q, axis=0))) <= 0.01 + 1e-9   # ≤ speed · dt, max-norm
    # on the L: y stays 0 until x has reached 0.5, x stays 0.5 afterwards
    assert np.all((np.abs(q[:, 1]) < 1e-12) | (np.abs(q[:, 0] - 0.5) < 1e-12))
    np.testing.assert_allclose(q[-1], [0.5, 0.5], atol=1e-12)
    assert 98 <= int(np.argmax(np.all(np.abs(q - [0.5, 0.5]) < 1e-12, axis=1))) <= 100
    # a caller stalled for 1 s moves at most max_step of motion on its next call
    before = path.setpoint.copy()
    path.add(np.array([0.5, 1.5]), 2.0)
    assert np.max(np.abs(path.advance(3.0) - before)) <= 0.05 + 1e-12
    # a full queue drops its oldest target (counted) and keeps the newest ones
    small = JointPath(speed=1.0, max_step=0.05, max_queue=3)
    small.start(np.zeros(2), 0.0)
    for k in range(1, 6):
        small.add(np.array([0.1 * k, 0.0]), 0.0)
    assert small.dropped == 2
    t = 0.0
    while t < 1.0:
        t = round(t + 0.01, 6)
        small.advance(t)
    np.testing.assert_allclose(small.setpoint, [0.5, 0.0], atol=1e-12)


@pytest.mark.parametrize("stalled", ["stream", "tick"])
def test_a_stalled_target_stream_keeps_the_ring_closed(stalled):
    """Octagon -> bean through the bridge core and the servos (position loop) with a 0.5 s stall
    of either the planner's stream (held back, then delivered at once) or the bridge's tick
    (targets keep arriving, nothing is sent to the servos): the measured ring stays closed
    (< 1 mm). Jumping to the newest target with each joint clipped on its own gave 113 mm for
    the stream stall; moving the setpoint from the message callback ran it ahead of a stalled
    tick (124 mm); commanding the full servo speed saturated the servos unevenly (1.2 mm)."""
    from halo_ros.hardware.bridge import BridgeCore, BridgeParams
    from halo_ros.hardware.protocols.messages import FLAG_ESC_ARMED, ROLE_BOARD, Heartbeat
    from halo_ros.planning.planner import PlannerParams, TransformationPlanner, key_forms
    from halo_ros.sim.world import SimWorld, WorldConfig

    cfg = load_config()
    w = SimWorld(cfg.robot, WorldConfig(servo_time_constant=0.05))
    model = w.plant.model
    planner = TransformationPlanner(model, PlannerParams.from_mapping(
        dict(cfg.node_params("transformation_planner"))))
    planner.reset(w.plant.joint_angles())
    planner.set_target(dict(key_forms(cfg))["bean"])
    core = BridgeCore(BridgeParams.from_values(cfg.robot, {}), 0.0)
    core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED), 0.0)
    t, closure, pending = 0.0, [], []
    while t < 6.0:
        t = round(t + 0.002, 6)
        if round(t * 1000) % 50 == 0:
            planner.step()
            pending.append(list(planner.q))
        stall = 1.0 <= t < 1.5
        if not (stall and stalled == "stream"):
            for q in pending:
                core.on_joint_targets(NAMES, q, t)
            pending = []
        if round(t * 1000) % 10 == 0 and not (stall and stalled == "tick"):
            for m in core.tick(t):
                if isinstance(m, JointTargets):
                    w.apply_joint_targets(np.array(m.positions), t)
        w.advance_to(t)
        closure.append(np.linalg.norm(model.closure_residual(w.plant.joint_angles())[:2]))
    assert planner.state == "reached"
    np.testing.assert_allclose(w.plant.joint_angles(), dict(key_forms(cfg))["bean"], atol=1e-3)
    assert max(closure) < 0.001, max(closure)


def test_joint_targets_by_name_any_order_and_rejections():
    core = live_core(joint_command_rate=100.0)
    core.on_message(JointState(0, (0.0,) * 8, (0.0,) * 8), 0.0)
    shuffled = NAMES[::-1]
    assert core.on_joint_targets(shuffled, [0.01 * (8 - i) for i in range(8)], 0.0)
    assert core._target == pytest.approx([0.01 * (i + 1) for i in range(8)])
    for names, pos in ((NAMES[:7], [0.0] * 7), (NAMES, [math.nan] + [0.0] * 7),
                       (NAMES[:7] + ["joint1"], [0.0] * 8), ([], [0.0] * 5)):
        assert not core.on_joint_targets(names, pos, 0.1)
    assert core.c.joint_targets_rejected == 4
    assert core.on_joint_targets([], [0.0] * 8, 0.2)           # unnamed: link order


def test_params_validation_and_from_values():
    p = BridgeParams.from_values(RobotParams(), {"thrust_timeout": 0.2,
                                                 "thrust_curve": [0.0, 2.0, 14.5]})
    assert p.thrust_timeout == 0.2 and p.curve.thrust(1.0) == pytest.approx(16.5)
    assert p.joint_names == tuple(NAMES)
    with pytest.raises(ConfigError, match="thrust_timeout"):
        BridgeParams(thrust_timeout=0.0)
    with pytest.raises(ConfigError, match="safe_command"):
        BridgeParams(safe_command=2.0)


# ---------------------------------------------------------------- runner + emulator, no ROS

def _wait(pred, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


@pytest.fixture(params=["mavlink", "serial"])
def live(request, tmp_path):
    """(runner, emulator, feedback list) linked over UDP loopback or a pty, threads running."""
    if request.param == "mavlink":
        emu = make_emulator("mavlink", "udpin:127.0.0.1:0")
        url = f"udpout:127.0.0.1:{emu.transport.link.address[1]}"
    else:
        emu = make_emulator("serial", pty=str(tmp_path / "board"))
        url = f"{tmp_path / 'board'}:921600"
    emu.start()
    fb: list = []
    # 1.5 s: above the board's 1 s heartbeat period plus jitter (1.0 would flap the link)
    core = BridgeCore(BridgeParams(heartbeat_timeout=1.5), time.monotonic())
    runner = BridgeRunner(core, open_transport(TransportSettings(protocol=request.param,
                                                                 url=url)), fb.append)
    runner.start()
    yield runner, emu, fb
    runner.stop()
    emu.stop()


# s: wall-clock scheduling slack for a loaded 2-core machine (threads in the test process; a
# 0.14 s stall was seen with a CPU hog). The exact deadline, timeout + one tick, is checked on a
# fake clock above.
SLACK = 0.25

def test_runner_end_to_end_commands_feedback_and_failsafes(live):
    runner, emu, fb = live
    core = runner.core
    assert _wait(lambda: core.link_up, 5.0)
    runner.set_armed(True)
    assert _wait(lambda: emu.esc_armed, 3.0)
    runner.joint_targets(NAMES, [0.5] * 8)
    for k in range(40):
        runner.thrusts([2.0 + 0.1 * k] * 8)
        time.sleep(0.005)
    expected = tuple(CURVE.command([2.0 + 0.1 * 39] * 8))
    assert _wait(lambda: emu.last_command().commands == pytest.approx(expected, abs=1e-6), 2.0)
    # thrust stream stopped: safe command at the board within timeout + tick (+ slack),
    # measured from the first arrival of the last thrust (keepalive repeats it every 50 ms)
    last_live = next(c.t for c in list(emu.commands)
                     if c.commands == pytest.approx(expected, abs=1e-6))
    assert _wait(lambda: emu.last_command().commands == (0.0,) * 8, 2.0)
    safe_at = next(c.t for c in emu.commands if c.t > last_live and c.commands == (0.0,) * 8)
    assert safe_at - last_live <= 0.1 + 0.01 + SLACK  # timeout + tick + slack, at the board
    last_rx, sent = core.timeout_safe_sent          # and on the bridge's clock
    assert 0.1 <= sent - last_rx <= 0.1 + 0.01 + SLACK
    # joint feedback comes back, moving toward the rate-limited targets
    assert _wait(lambda: fb and abs(fb[-1].positions[0] - 0.5) < 0.01, 3.0)
    assert emu.last_joint_targets == pytest.approx((0.5,) * 8, abs=1e-6)
    # board heartbeat stops: link down within the timeout (+ one tick, + slack)
    emu.heartbeat_enabled = False
    last_hb = emu.last_heartbeat_sent
    assert _wait(lambda: not core.link_up, 4.0)
    assert 1.5 <= core.link_down_at - core.board_hb_time <= 1.5 + 0.01 + SLACK
    assert core.link_down_at - last_hb <= 1.5 + 0.01 + SLACK   # timeout + tick + slack
    assert core.c.link_losses >= 1 and not core.link_up
    n_fb, n_cmd = len(fb), len(emu.commands)
    time.sleep(0.3)
    assert len(fb) == n_fb                  # feedback withheld while the link is down
    assert len(emu.commands) == n_cmd       # and no commands go out
    assert runner.transport.stats.dropped == 0 and emu.transport.stats.dropped == 0


def test_runner_signing_wrong_key_never_links():
    emu = make_emulator("mavlink", "udpin:127.0.0.1:0", signing_key="board key")
    url = f"udpout:127.0.0.1:{emu.transport.link.address[1]}"
    emu.start()
    runners = []
    try:
        for key in ("board key", "wrong key"):
            core = BridgeCore(BridgeParams(), time.monotonic())
            r = BridgeRunner(core, open_transport(TransportSettings(url=url, signing_key=key)))
            r.start()
            runners.append(r)
            linked = _wait(lambda c=core: c.link_up, 3.0)
            assert linked == (key == "board key")
            if key == "board key":
                r.stop()
        assert runners[1].transport.stats.signature_errors > 0   # the board's frames, rejected
        assert emu.transport.stats.signature_errors > 0          # and the wrong bridge's
    finally:
        runners[-1].stop()
        emu.stop()


def test_emulator_params_follow_the_robot():
    p = EmulatorParams.from_robot(RobotParams(servo_speed=0.5), command_timeout=1.0)
    assert p.servo_speed == 0.5 and p.command_timeout == 1.0 and p.n == 8
    assert WARN == 1 and OK == 0


def test_link_warns_only_while_new_errors_arrive():
    core = live_core()
    st = CodecStats()
    level = lambda: core.diagnostics(0.1, st, 0, 0, 0, "x")[0][0]  # noqa: E731
    assert level() == OK
    st.crc_errors += 2
    st.seq_gaps += 1
    assert level() == WARN
    assert level() == OK     # nothing new since the last report


def test_runner_survives_garbage_on_the_wire(live):
    """Random bytes, corrupt, truncated, oversized and duplicated frames from the board side:
    the bridge counts them, keeps its threads and keeps publishing the good feedback."""
    runner, emu, fb = live
    assert _wait(lambda: runner.core.link_up and len(fb) > 5, 5.0)
    rng = np.random.default_rng(1)
    codec = emu.transport.codec
    for i in range(200):
        frame = bytearray(codec.encode(JointState(10**9 + i, (0.1,) * 8, (0.0,) * 8)))
        kind = i % 5
        if kind == 0:
            data = rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
        elif kind == 1:
            frame[int(rng.integers(0, len(frame)))] ^= 0x04
            data = bytes(frame)
        elif kind == 2:
            data = bytes(frame[: len(frame) // 2])
        elif kind == 3:
            data = b"\x55" * 700
        else:
            data = bytes(frame) * 2      # the second copy is a duplicate
        emu.transport.send_raw(data)
        time.sleep(0.001)
    n = len(fb)
    assert _wait(lambda: len(fb) > n + 20, 5.0)          # good frames still get through
    assert runner.core.link_up and all(t.is_alive() for t in runner._threads)
    st = runner.transport.stats
    assert st.crc_errors + st.framing_errors > 0 and st.duplicates > 0
    assert st.garbage_bytes + st.oversized + st.truncated > 0
