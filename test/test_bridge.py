"""Bridge core without ROS: thrust curve, clamps, gates, failsafes, link state, grippers, runner.

Deadlines are asserted on the core (and on the core + emulator in lock-step over real wire
bytes) with a fake clock; the threaded runner tests are smoke tests with loose bounds.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from halo_ros.core.config import ConfigError, RobotParams, load_config
from halo_ros.core.model import RobotModel
from halo_ros.core.params import build
from halo_ros.core.status import ERROR, OK, STALE, WARN
from halo_ros.hardware.bridge import (
    BridgeCore,
    BridgeParams,
    BridgeRunner,
    Endpoint,
    FeedbackOut,
    GripperOut,
    ThrustCurve,
)
from halo_ros.hardware.protocols.base import CodecStats
from halo_ros.hardware.protocols.messages import (
    FLAG_ESC_ARMED,
    ROLE_BOARD,
    GripperCommand,
    GripperState,
    Heartbeat,
    ImuSample,
    JointState,
    JointTargets,
    MotorCommand,
    TimeSync,
)
from halo_ros.hardware.transport import TransportSettings, open_transport
from halo_ros.planning.planner import project_to_closed
from halo_ros.sim.emulator import EmulatorParams, LockstepLink, make_emulator

#: One worker runs the tests of the group 'processes_b' in turn (see .ci/run-tests.sh): at most two
#: process/DDS tests run at once, one per group.
pytestmark = pytest.mark.xdist_group("processes_b")

CURVE = ThrustCurve()
MODEL = RobotModel()
OCTAGON = tuple(MODEL.regular_polygon())
ROBOT_KEYS = ("servo_speed", "joint_min", "joint_max", "thrust_min", "thrust_max")


def closed(dq) -> tuple[float, ...]:
    """A closed ring near octagon + ``dq`` (rad)."""
    return tuple(project_to_closed(MODEL, np.asarray(OCTAGON) + np.asarray(dq, dtype=float)))


def levels(statuses) -> dict[str, int]:
    return {s.name: s.level for s in statuses}


def cmds(msgs) -> list[tuple[float, ...]]:
    return [m.commands for m in msgs if isinstance(m, MotorCommand)]


def make_core(t: float = 0.0, **kw) -> BridgeCore:
    """A core with parameters ``kw`` (robot numbers among them go to the robot block)."""
    robot = RobotParams(**{k: kw.pop(k) for k in ROBOT_KEYS if k in kw})
    return BridgeCore(BridgeParams(**kw), t, robot=robot)


def live_core(t: float = 0.0, armed: bool = True, **kw) -> BridgeCore:
    """A core whose link is up (board heartbeat with ESCs armed) and, by default, armed."""
    core = make_core(t, **kw)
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


def test_thrust_curve_commands_invert_the_curve_within_the_thrust_range():
    """Linear, quadratic and range-limited curves: T(u(t)) is t clamped to what the range and the
    curve reach; the array form has the input's shape and the same values."""
    t = [-3.0, 0.0, 1e-9, 0.3, 7.25, 16.5, 40.0, *np.linspace(0.0, 17.0, 97).tolist()]
    for curve in (CURVE, ThrustCurve((0.5, 16.0, 0.0)), ThrustCurve((0.2, 0.0, 12.0), 0.5, 9.0)):
        u = np.array(curve.commands(t))
        assert np.all((u >= 0.0) & (u <= 1.0))
        lo = max(curve.thrust_min, curve.coeffs[0])
        hi = min(curve.thrust_max, float(curve.thrust(1.0)))
        assert curve.thrust(u) == pytest.approx(np.clip(t, lo, hi), abs=1e-9)
        assert curve.command(np.reshape(t, (8, -1)))[1].tolist() == list(u[13:26])
        assert curve.command(7.25).shape == () and float(curve.command(7.25)) == u[4]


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


def test_motor_command_of_a_held_setpoint_is_the_curve_of_it_recomputed_on_change():
    """The tick's command of an unchanged setpoint is the curve's commands of it (reused, not
    recomputed); a new setpoint, equal or not, or a new curve gives its own commands."""
    core = live_core()
    calls = []
    real = ThrustCurve.commands

    class Counting(ThrustCurve):
        def commands(self, thrust):
            calls.append(tuple(thrust))
            return real(self, thrust)

    core.curve = Counting(CURVE.coeffs, CURVE.thrust_min, CURVE.thrust_max)
    (first,) = cmds(core.on_thrusts([4.0] * 8, 0.01))
    assert first == CURVE.commands([4.0] * 8) and len(calls) == 1
    for k in range(5):  # held: the same commands, the curve not asked again
        assert core.motor_command(0.011 + 0.001 * k) == first
    assert len(calls) == 1
    (second,) = cmds(core.on_thrusts([9.0] * 8, 0.02))
    assert second == CURVE.commands([9.0] * 8) and second != first and len(calls) == 2
    cmds(core.on_thrusts([9.0] * 8, 0.021))  # the same values again: a new setpoint
    assert len(calls) == 3
    core.curve = ThrustCurve((0.5, 16.0, 0.0), CURVE.thrust_min, CURVE.thrust_max)
    assert core.motor_command(0.022) == core.curve.commands([9.0] * 8) != second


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
    """3 N a rotor (24 N, less than half the 67 N weight: not flying): the safe command one
    tick after the timeout, kept alive."""
    core = live_core(thrust_timeout=0.1, command_rate=100.0)
    core.on_thrusts([3.0] * 8, 0.0)
    t, first_safe = 0.0, None
    while t < 0.3 and first_safe is None:
        t = round(t + 0.01, 6)
        if (0.0,) * 8 in cmds(core.tick(t)):
            first_safe = t
    assert first_safe == pytest.approx(0.11)           # timeout + one 10 ms tick
    assert core.c.thrust_timeouts == 1 and core.timeout_safe_sent == (0.0, pytest.approx(0.11))
    assert cmds(core.tick(0.115)) == []                  # not resent every tick ...
    assert cmds(core.tick(0.17)) == [(0.0,) * 8]         # ... but kept alive
    assert core.c.thrust_timeout_handovers == 0 and not core.handover


def test_thrust_timeout_in_flight_stops_the_commands_for_the_boards_failsafe():
    """8 N a rotor (64 N of the 67 N weight: flying): after the timeout no motor command at
    all (the safe command would feed the boards' watchdog and stop the motors in the air;
    silent, the boards' failsafe descent takes over), counted, one event, diagnostics ERROR.
    Fresh thrust resumes the commands; a disarm sends the safe command at once."""
    core = live_core(thrust_timeout=0.1, command_rate=100.0)
    safe0 = core.c.safe_commands_sent  # (the arming's)
    core.on_thrusts([8.0] * 8, 0.0)
    sent = [cmds(core.tick(round(0.01 * k, 6))) for k in range(1, 60)]
    assert sent[9] != [] and all(c == [] for c in sent[10:])   # the last at 0.10 s
    assert core.handover and core.c.thrust_timeout_handovers == 1
    assert core.c.safe_commands_sent == safe0 and core.timeout_safe_sent is None
    assert [e.text for e in core.take_events()][-1].endswith(
        "motor commands stopped, the boards' failsafe descent lands it")
    st = {s.name: s for s in core.diagnostics(0.6, CodecStats(), 0, 0.0, 0.0, "x")}
    assert st["commands"].level == ERROR and "failsafe" in st["commands"].message
    assert cmds(core.on_thrusts([8.0] * 8, 0.6))[0][0] > 0.5 and not core.handover
    for k in range(61, 80):
        core.tick(round(0.01 * k, 6))
    assert core.handover
    assert cmds(core.set_armed(False, 0.8)) == [(0.0,) * 8] and not core.handover
    # the controller's process gone from the graph: the lock is released without the safe
    # command (the boards go on descending); the next controller's arming ends it
    fc = Endpoint("ab" * 16, "/flight_controller")
    core = live_core(armed=False, thrust_timeout=0.1, command_rate=100.0)
    core.set_armed(True, 0.0, fc)
    core.on_thrusts([8.0] * 8, 0.0, fc)
    for k in range(1, 30):
        core.tick(round(0.01 * k, 6))
    assert core.handover
    assert cmds(core.graph(0.3, [])) == [] and not core.armed and core.lock.source is None
    assert cmds(core.tick(0.31)) == [] and core.handover
    new = Endpoint("cd" * 16, "/flight_controller")  # stopped until its first thrust
    assert cmds(core.set_armed(True, 0.4, new)) == [] and core.handover
    assert cmds(core.on_thrusts([8.0] * 8, 0.41, new))[0][0] > 0.5 and not core.handover


def test_nonfinite_and_wrong_length_thrusts():
    """3 N a rotor (24 N of the 67 N weight: on the ground): a non-finite thrust sends the
    safe command at once."""
    core = live_core()
    core.on_thrusts([3.0] * 8, 0.0)
    assert cmds(core.on_thrusts([3.0] * 7 + [math.nan], 0.01)) == [(0.0,) * 8]
    assert cmds(core.on_thrusts([math.inf] * 8, 0.02)) == [(0.0,) * 8]
    assert core.on_thrusts([3.0] * 5, 0.03) == []
    assert cmds(core.tick(0.04)) in ([], [(0.0,) * 8])   # stays safe until a good message
    assert core.c.thrust_nonfinite == 2 and core.c.thrust_bad_length == 1
    assert cmds(core.on_thrusts([3.0] * 8, 0.05))[0][0] > 0.0


def test_nonfinite_thrusts_in_flight_hand_over_to_the_boards_failsafe():
    """8 N a rotor (64 N of the 67 N weight: flying), then only NaN from the controller: the
    safe command would stop the motors in the air and, valid, keep the boards' watchdog fed.
    Each NaN is counted and ignored: the last thrusts go on until thrust_timeout, then no
    motor command at all (the handover), so the boards' failsafe descent lands the robot."""
    core = live_core(thrust_timeout=0.1, command_rate=100.0)
    safe0 = core.c.safe_commands_sent  # (the arming's)
    hover = cmds(core.on_thrusts([8.0] * 8, 0.0))[0]
    sent = []
    for k in range(1, 40):
        t = round(0.01 * k, 6)
        sent.append(cmds(core.on_thrusts([math.nan] * 8, t)) + cmds(core.tick(t)))
    assert all(c in ([], [hover]) for c in sent) and any(c == [hover] for c in sent[:9])
    assert all(c == [] for c in sent[10:])
    assert core.handover and core.c.thrust_timeout_handovers == 1
    assert core.c.thrust_nonfinite == 39 and core.c.safe_commands_sent == safe0
    assert core.last_refusal == "non-finite rotor_thrusts in flight: ignored"
    assert cmds(core.on_thrusts([8.0] * 8, 0.5))[0] == hover and not core.handover


def test_unarmed_escs_get_the_safe_command_until_the_board_reports_armed():
    core = make_core()
    core.on_message(Heartbeat(ROLE_BOARD, 0), 0.0)
    core.set_armed(True, 0.0)
    assert cmds(core.on_thrusts([8.0] * 8, 0.01)) == [(0.0,) * 8]
    assert core.c.esc_rearm_commands == 1
    core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED), 0.02)
    assert cmds(core.on_thrusts([8.0] * 8, 0.03))[0][0] > 0.0


# ---------------------------------------------------------------- link state

def test_link_down_stops_commands_and_withholds_joint_states():
    core = live_core(heartbeat_timeout=3.0)
    js = lambda t_us: JointState(t_us, (0.1,) * 8, (0.0,) * 8)  # noqa: E731
    assert core.on_message(js(1), 1.0)[0] is not None
    assert cmds(core.on_thrusts([8.0] * 8, 2.9))
    assert core.link_up
    out = core.tick(3.01)
    assert not core.link_up and core.c.link_losses == 1
    assert cmds(out) == [] and not any(isinstance(m, JointTargets) for m in out)
    assert any(isinstance(m, Heartbeat) for m in core.tick(4.0))   # our heartbeat goes on
    assert core.on_thrusts([8.0] * 8, 3.02) == []
    assert core.on_message(js(2), 3.03)[0] is None                 # not published as fresh
    assert core.c.joint_states_dropped_link_down == 1
    lv = levels(core.diagnostics(3.05, CodecStats(), 0, 0.0, 0.0, "test"))
    assert lv["link"] == ERROR and lv["joint_states"] == STALE
    assert lv["commands"] == ERROR
    core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED), 3.5)     # board is back
    assert core.link_up and core.c.link_ups == 2
    assert core.on_message(js(3), 3.51)[0] is not None


def test_no_link_at_start_means_no_commands():
    core = make_core()
    core.set_armed(True, 0.0)
    out = core.on_thrusts([8.0] * 8, 0.0) + core.tick(0.01)
    assert cmds(out) == [] and [type(m).__name__ for m in out] == ["Heartbeat", "TimeSync"]
    st = core.diagnostics(0.02, CodecStats(), 0, 0, 0, "x")[0]
    assert st.level == ERROR and "no board heartbeat" in st.message
    assert st.values["link"] == "down"


def test_timesync_round_trip_and_reply():
    core = live_core()
    req = next(m for m in core.tick(0.0) if isinstance(m, TimeSync))
    assert req.is_request
    core.on_message(TimeSync(remote_ns=5, origin_ns=req.origin_ns), 0.0042)
    assert core.rtt[-1] == pytest.approx(0.0042)
    _, replies = core.on_message(TimeSync(0, 777), 1.0)
    assert replies == [TimeSync(remote_ns=int(1e9), origin_ns=777)]
    vals = core.diagnostics(1.0, CodecStats(), 0, 0, 0, "x")[0].values
    assert vals["rtt_last_ms"] == pytest.approx(4.2)


# ---------------------------------------------------------------- joint targets

NAMES = [f"joint{i}" for i in range(1, 9)]


def joint_cmds(msgs):
    return [m.positions for m in msgs if isinstance(m, JointTargets)]


def octagon_to_goal() -> tuple[BridgeCore, np.ndarray]:
    """A live core at 100 Hz (servo speed 1 rad/s) measured at the octagon, given one target:
    a closed form 0.43 rad away (max-norm)."""
    core = live_core(servo_speed=1.0, command_rate=100.0, joint_command_rate=100.0,
                     target_max_jump=1.0)
    core.on_message(JointState(0, OCTAGON, (0.0,) * 8), 0.0)
    goal = np.array(closed([0.6, -0.3, 0.2, 0, 0, 0, 0, 0]))
    assert core.on_joint_targets(NAMES, list(goal), 0.0)
    return core, goal


def test_joint_targets_rate_limited_from_measured():
    core, goal = octagon_to_goal()
    t, sent = 0.0, []
    while t < 2.5:
        t = round(t + 0.01, 6)
        servo = sent[-1] if sent else OCTAGON  # ideal servos: on the last setpoint, measured
        core.on_message(JointState(round(t * 1e6), tuple(servo), (0.0,) * 8), t)
        sent += joint_cmds(core.tick(t))
    q = np.array(sent)
    steps = np.abs(np.diff(q, axis=0))
    assert steps.max() <= 0.009 + 1e-9            # ≤ joint_speed_fraction · servo_speed · dt
    d = np.abs(goal - OCTAGON)
    # one straight segment: every joint arrives together, the largest at 0.9 rad/s
    first_at_target = int(np.argmax(np.all(np.abs(q - goal) < 1e-9, axis=1)))
    assert abs(first_at_target + 1 - d.max() / 0.009) <= 2
    k0 = int(np.argmax(d))
    for k in range(8):  # proportional to the largest joint all the way
        np.testing.assert_allclose((q[:, k] - OCTAGON[k]) * (goal[k0] - OCTAGON[k0]),
                                   (q[:, k0] - OCTAGON[k0]) * (goal[k] - OCTAGON[k]), atol=1e-9)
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


def _octagon_to_bean():
    """(world with servo plant, model, planner set from the octagon to the bean, bridge core
    armed with a board heartbeat and the first measured angles) for the stream tests."""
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
    core.on_message(JointState(1, tuple(w.plant.joint_angles()), (0.0,) * 8), 0.0)
    return w, model, planner, core


def _feedback(core, w, t: float) -> None:
    """The board's JointState of the servo plant's angles at ``t`` (s), to the core."""
    core.on_message(JointState(round(t * 1e6) + 1, tuple(w.plant.joint_angles()), (0.0,) * 8), t)


def _servo_cycle(core, w, t: float, link: bool = True) -> None:
    """One bridge cycle at ``t`` (s): the board's feedback in, the tick, its servo commands to
    the world's servos; ``link`` False: the board link is silent (neither reaches the other)."""
    if link:
        _feedback(core, w, t)
    for m in core.tick(t):
        if link and isinstance(m, JointTargets):
            w.apply_joint_targets(np.array(m.positions), t)


def _ring_gap(model, w) -> float:
    """The servo plant's ring gap now, m."""
    return float(np.linalg.norm(model.closure_residual(w.plant.joint_angles())[:2]))


@pytest.mark.parametrize("stalled", ["stream", "tick"])
def test_a_stalled_target_stream_keeps_the_ring_closed(stalled):
    """Octagon -> bean through the bridge core and the servos (position loop) with a 0.5 s stall
    of either the planner's stream (held back, then delivered at once) or the bridge's tick
    (targets keep arriving, nothing is sent to the servos): the measured ring stays closed
    (< 1 mm). Jumping to the newest target with each joint clipped on its own gives 113 mm for
    the stream stall; moving the setpoint from the message callback runs it ahead of a stalled
    tick (124 mm); commanding the full servo speed saturates the servos unevenly (1.2 mm)."""
    from halo_ros.planning.planner import key_forms

    w, model, planner, core = _octagon_to_bean()
    bean = np.asarray(dict(key_forms(load_config()))["bean"])
    t, closure, pending = 0.0, [], []
    refused = 0
    settled_at = math.inf  # the planner done and every joint within 1 mrad of the bean
    while t < min(6.0, settled_at + 0.5):  # 0.5 s more to see it stay (settled at ~2 s)
        t = round(t + 0.002, 6)
        if round(t * 1000) % 50 == 0:
            planner.step()
            pending.append(list(planner.q))
        stall = 1.0 <= t < 1.5
        if not (stall and stalled == "stream"):
            for q in pending:
                refused += not core.on_joint_targets(NAMES, q, t)
            pending = []
        if round(t * 1000) % 10 == 0 and not (stall and stalled == "tick"):
            _servo_cycle(core, w, t)
        w.advance_to(t)
        closure.append(_ring_gap(model, w))
        if settled_at == math.inf and planner.state == "reached" and \
                np.max(np.abs(w.plant.joint_angles() - bean)) < 1e-3:
            settled_at = t
    assert planner.state == "reached"
    np.testing.assert_allclose(w.plant.joint_angles(), bean, atol=1e-3)
    assert max(closure) < 0.001, max(closure)
    assert refused == 0  # the planner's stream passes the gate, stall and burst included


def test_a_joint_measured_just_outside_the_range_may_be_held_not_moved_further_out():
    """Joint 1 measured 0.02 rad above joint_max (accepted feedback, within
    joint_state_range_margin): the planner's hold of the measured form is a target the bridge
    takes (refused as out of range, the servos stood while the planner read the lag as a servo
    fault); a form moving joint 1 further out is refused, one moving it back in is taken."""
    meas = closed([0.25, -0.12, 0, 0, 0, 0, 0, 0])
    core = live_core(joint_max=meas[0] - 0.02, target_max_jump=1.0)
    core.on_message(JointState(1, meas, (0.0,) * 8), 0.0)
    assert core.c.joint_states_passed == 1
    assert core.on_joint_targets(NAMES, list(meas), 0.0), core.last_refusal
    further = closed([0.27, -0.13, 0, 0, 0, 0, 0, 0])
    assert further[0] > meas[0] + 0.01
    assert not core.on_joint_targets(NAMES, list(further), 0.05)
    assert core.last_refusal.startswith("outside the joint range") and \
        core.c.joint_targets_out_of_range == 1
    back = closed([0.2, -0.1, 0, 0, 0, 0, 0, 0])
    assert back[0] < meas[0] - 0.03
    assert core.on_joint_targets(NAMES, list(back), 0.1), core.last_refusal
    assert core.c.joint_targets_clamped == 0


def test_joint_feedback_alone_lost_the_board_still_talking_the_servo_path_goes_on():
    """The board's JointState lost for 1 s, its other messages (IMU) still coming: the servos
    get the commands, so the setpoint goes on along the path (no hold)."""
    core, goal = octagon_to_goal()
    t, sent = 0.0, []
    while t < 1.0:
        t = round(t + 0.01, 6)
        core.on_message(ImuSample(round(t * 1e6), (0.0,) * 3, (0.0, 0.0, 9.81)), t)
        sent += joint_cmds(core.tick(t))
    assert core.c.servo_holds == 0
    assert np.array(sent[-1]) == pytest.approx(goal)  # 0.43 rad at 0.9 rad/s: by 0.5 s


def test_a_link_loss_mid_transformation_holds_the_servos_and_resumes_without_a_jump():
    """Octagon -> bean, the board link lost from 1.0 s to 2.5 s (no feedback in, no servo
    command out; the planner's stream goes on). The setpoint is held servo_hold_after (0.1 s)
    after the last board message (one event, counted) and goes on from the measured angles when
    feedback is back: the ring stays closed (0.43 mm, < 1 mm) and the servos reach the bean. A
    setpoint that moves on meanwhile makes the servos cut straight to it at the link's return
    (3.5 mm)."""
    from halo_ros.hardware.protocols.messages import FLAG_ESC_ARMED, ROLE_BOARD, Heartbeat
    from halo_ros.planning.planner import key_forms

    w, model, planner, core = _octagon_to_bean()
    bean = np.asarray(dict(key_forms(load_config()))["bean"])
    t, closure = 0.0, []
    while t < 6.0:
        t = round(t + 0.002, 6)
        if round(t * 1000) % 50 == 0:
            planner.step()
            assert core.on_joint_targets(NAMES, list(planner.q), t)
        lost = 1.0 <= t < 2.5
        if round(t * 1000) % 10 == 0:
            if not lost:
                core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED), t)
            _servo_cycle(core, w, t, link=not lost)
        w.advance_to(t)
        closure.append(_ring_gap(model, w))
    np.testing.assert_allclose(w.plant.joint_angles(), bean, atol=1e-3)
    assert max(closure) < 0.001, max(closure)
    assert core.c.servo_holds == 1 and core.servo_held_since is None
    events = [e.text for e in core.take_events()]
    assert any(e.startswith("servo link silent for servo_hold_after 0.1 s (no joint "
                            "feedback): servo setpoint held") for e in events), events
    assert any(e.startswith("joint feedback back after 1.4") for e in events), events


def test_a_hold_of_the_measured_form_drops_the_queued_path():
    """Octagon -> bean with the bridge's tick stalled 0.5 s (its setpoint lags the planner's
    stream by 0.25 rad), then the planner holds the measured form (a servo fault: the closed
    ring nearest the measured angles, republished every 50 ms). The servos stop there (0.015
    rad past the held form, <= 0.05) and the ring stays closed (< 1 mm). Finishing the queued
    targets first (the hold refused as a jump until the gate's allowance grows) takes them
    0.22 rad on toward the bean and back."""
    from halo_ros.planning.planner import project_to_closed

    w, model, planner, core = _octagon_to_bean()
    t, held, after, closure, refused = 0.0, None, [], [], 0
    while t < 3.0:
        t = round(t + 0.002, 6)
        if round(t * 1000) % 50 == 0:
            if t >= 1.6 and held is None:  # the servo fault: hold the measured form
                held = project_to_closed(model, w.plant.joint_angles())
                lag = float(np.max(np.abs(planner.q - held)))
            if held is None:
                planner.step()
            refused += not core.on_joint_targets(NAMES, list(planner.q if held is None else held),
                                                 t)
        if round(t * 1000) % 10 == 0 and not 1.0 <= t < 1.5:
            _servo_cycle(core, w, t)
        w.advance_to(t)
        closure.append(_ring_gap(model, w))
        if held is not None:
            after.append(float(np.max(np.abs(w.plant.joint_angles() - held))))
    assert lag > 0.2  # the setpoint lagged the stream: a long queue when the hold came
    assert max(after) < 0.05, (lag, max(after))
    assert after[-1] < 1e-3
    assert max(closure) < 0.001, max(closure)
    assert refused == 0  # the hold is followed at once (a jump from the stream, not the servos)
    values = {k: v for st in core.diagnostics(t, CodecStats(), 0, 0, 0, "x")
              for k, v in st.values.items()}
    assert values["joint_path_restarts"] == 1


def test_joint_targets_by_name_any_order_and_rejections():
    core = live_core(joint_command_rate=100.0)
    core.on_message(JointState(0, OCTAGON, (0.0,) * 8), 0.0)
    q = closed([0.01 * (i + 1) for i in range(8)])
    assert core.on_joint_targets(NAMES[::-1], list(q[::-1]), 0.0)
    assert core._target == pytest.approx(q)
    for names, pos in ((NAMES[:7], list(q[:7])), (NAMES, [math.nan, *q[1:]]),
                       (NAMES[:7] + ["joint1"], list(q)), ([], list(q[:5]))):
        assert not core.on_joint_targets(names, pos, 0.1)
    assert core.c.joint_targets_rejected == 4
    assert core.on_joint_targets([], list(q), 0.2)             # unnamed: link order


def test_joint_targets_gate_refuses_absurd_open_and_jumping_targets():
    """A target with 1e300 (clamped to the range and followed, it opens the ring by 1.1 m), an
    open ring and a jump beyond the servos are refused with the reason, and the servo setpoint
    never moves toward them."""
    core = live_core(joint_command_rate=100.0)
    core.on_message(JointState(0, OCTAGON, (0.0,) * 8), 0.0)
    assert core.on_joint_targets(NAMES, list(closed([0.02] + [0.0] * 7)), 0.0)
    for t in np.arange(1, 51) * 0.01:
        core.tick(round(float(t), 6))
    before = core.setpoint
    bad = [([1e300, *OCTAGON[1:]], "joint_targets_out_of_range", "outside the joint range"),
           ([OCTAGON[0] + 0.2, *OCTAGON[1:]], "joint_targets_open", "ring not closed"),
           (list(closed([0.75, -0.75, 0, 0, 0, 0, 0, 0])), "joint_targets_jump", "jump of")]
    for q, counter, reason in bad:
        assert not core.on_joint_targets(NAMES, q, 0.5)
        assert getattr(core.c, counter) == 1 and reason in core.last_refusal, core.last_refusal
    for t in np.arange(51, 101) * 0.01:
        core.tick(round(float(t), 6))
    np.testing.assert_allclose(core.setpoint, before, atol=1e-12)
    assert core.c.joint_targets_rejected == 3
    # the planner's tolerance: a ring open by 0.5 mm passes, by 2 mm does not
    q = np.array(OCTAGON)
    r = MODEL.closure_jacobian(q)
    for gap, ok in ((0.0005, True), (0.002, False)):
        dq = np.linalg.pinv(r) @ np.array([gap, 0.0, 0.0])
        assert core.on_joint_targets(NAMES, list(q + dq), 1.0) == ok, gap
    # after a pause the allowed step grows with servo_speed x the time since the last target,
    # as long as the straight servo path to it stays closed (test_adversarial.py)
    far = list(closed([0.13, -0.13, 0, 0, 0, 0, 0, 0]))
    assert not core.on_joint_targets(NAMES, far, 1.01)
    assert core.on_joint_targets(NAMES, far, 1.6)
    farther = list(closed([0.4, -0.4, 0, 0, 0, 0, 0, 0]))  # 0.26 rad on: a 2.8 mm bulge
    assert not core.on_joint_targets(NAMES, farther, 2.6)
    assert core.c.joint_targets_open_path == 1 and "opens the ring by 2.79 mm" in core.last_refusal


def test_board_feedback_nan_out_of_range_and_replays_are_refused():
    """A NaN in the first board feedback (taken, it makes the servo setpoint NaN for good), a
    2.18e14 rad joint state and replayed (not increasing) board time stamps are refused."""
    core = live_core(joint_command_rate=100.0)
    nan = JointState(1, (math.nan, *OCTAGON[1:]), (0.0,) * 8)
    huge = JointState(2, (2.18e14, *OCTAGON[1:]), (0.0,) * 8)
    assert core.on_message(nan, 0.0)[0] is None and core.c.joint_states_bad == 1
    assert core.on_message(huge, 0.01)[0] is None and core.c.joint_states_out_of_range == 1
    assert core.measured is None
    # no measurement yet: a first target could be anywhere from where the servos are
    assert not core.on_joint_targets(NAMES, list(OCTAGON), 0.02)
    assert core.c.joint_targets_no_measurement == 1 and core.setpoint is None
    good = JointState(10, OCTAGON, (0.0,) * 8)
    assert isinstance(core.on_message(good, 0.04)[0], FeedbackOut)
    assert core.on_joint_targets(NAMES, list(OCTAGON), 0.041)
    core.tick(0.042)
    assert np.all(np.isfinite(core.setpoint))
    assert core.on_message(good, 0.05)[0] is None                      # same board time
    assert core.on_message(JointState(5, OCTAGON, (0.0,) * 8), 0.06)[0] is None   # older
    assert core.c.feedback_stale_time == 2
    assert core.on_message(JointState(11, OCTAGON, (0.0,) * 8), 0.07)[0] is not None
    # the board restarted (time back to 0) after 0.5 s of silence: a new time base, logged
    core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED), 0.5)
    core.take_events()
    assert core.on_message(JointState(3, OCTAGON, (0.0,) * 8), 0.6)[0] is not None
    assert core.c.board_time_resets == 1
    assert "board restarted" in core.take_events()[0].text


def test_link_lost_and_back_are_events_once_each():
    core = make_core(heartbeat_timeout=1.0)
    texts = []
    t = 0.0
    for k in range(600):  # 6 s at 100 Hz; board heartbeats 0-2 s and 4-6 s
        t = round(k * 0.01, 6)
        if k % 50 == 0 and not 200 <= k < 400:
            core.on_message(Heartbeat(ROLE_BOARD, 0), t)
        core.tick(t)
        texts += [(e.level, e.text) for e in core.take_events()]
    assert [lv for lv, _ in texts] == ["info", "warn", "info"], texts
    assert texts[0][1] == "board link up"
    assert texts[1][1].startswith("board link lost: no board heartbeat for 1 s")
    assert texts[2][1].startswith("board link back after 1.5 s down")


def test_params_validation_and_from_values():
    p = BridgeParams.from_values(RobotParams(), {"thrust_timeout": 0.2,
                                                 "thrust_curve": [0.0, 2.0, 14.5]})
    core = BridgeCore(p, 0.0)
    assert p.thrust_timeout == 0.2 and core.curve.thrust(1.0) == pytest.approx(16.5)
    assert core.joint_names == tuple(NAMES) and core.n_grippers == 8
    for values, key in (({"thrust_timeout": 0.0}, "thrust_timeout"),
                        ({"safe_command": 2.0}, "safe_command"),
                        ({"thrust_curve": [0.0, -1.0, 1.0]}, "thrust_curve"),
                        ({"transport": "can"}, "transport"), ({"colour": 1}, "colour")):
        with pytest.raises(ConfigError, match=key) as err:
            build(BridgeParams, values, "hardware_bridge")
        assert "\n" not in str(err.value)


def test_safe_command_can_never_be_thrust():
    """A safe command giving more than thrust_min (``safe_command: 1.0`` is full throttle on a
    bridge whose diagnostics say 'motors safe') is a one-line config error, and a disarmed
    bridge's commands give at most thrust_min."""
    for safe in (1.0, 0.5, 0.01):
        with pytest.raises(ConfigError, match="hardware_bridge.safe_command") as err:
            BridgeCore(BridgeParams(safe_command=safe), 0.0)
        assert "\n" not in str(err.value) and "thrust_min" in str(err.value)
    # a curve with a dead band: a small throttle below c0 is still no thrust, allowed
    lifted = RobotParams(thrust_min=1.0)
    core = BridgeCore(BridgeParams(safe_command=0.05, thrust_curve=(0.0, 15.0, 1.5)), 0.0,
                      robot=lifted)
    core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED), 0.0)
    out = core.on_thrusts([10.0] * 8, 0.01) + core.tick(0.02)
    assert cmds(out) and all(max(core.curve.thrust(np.array(c))) <= 1.0 for c in cmds(out))


# ---------------------------------------------------------------- core + emulator, lock-step

def run(link: LockstepLink, t_end: float, dt: float = 0.001, each=None) -> list:
    """Step the lock-step link to ``t_end``; ``each(t)`` before every step. Returns outputs."""
    outs = []
    t = link.now
    while t < t_end - 1e-12:
        t = round(t + dt, 9)
        if each is not None:
            each(t)
        outs += [(t, o) for o in link.step(t)]
    return outs


@pytest.fixture(params=["mavlink", "serial"])
def lockstep(request) -> LockstepLink:
    link = LockstepLink(request.param)
    run(link, 0.3)  # link up, ESCs armed on the safe command
    assert link.core.link_up and link.emulator.esc_armed
    return link


def test_lockstep_grippers_set_true_all_on_within_0_1_s(lockstep):
    """``grippers/set true``: every magnet on, as seen in the board's gripper state, within
    one feedback period (10 ms at 100 Hz) of the call; the requirement is 0.1 s."""
    link, t0 = lockstep, lockstep.now
    reply = link.core.set_grippers(True, t0)
    assert reply.ok and reply.messages == [GripperCommand(1, (1,) * 8)]
    link.send(reply.messages)
    outs = run(link, t0 + 0.2)
    on_at = next(t for t, o in outs if isinstance(o, GripperOut) and all(o.states))
    assert 0.0 < on_at - t0 <= 0.011 + 1e-9    # the next feedback (100 Hz) + one step
    assert link.core.gripper_pending is None and link.core.c.gripper_commands_confirmed == 1
    assert link.core.c.gripper_commands_sent == 1       # confirmed: no retransmission
    grip = [o for _, o in outs if isinstance(o, GripperOut)]
    assert 18 <= len(grip) <= 21                          # published at the feedback rate


def test_lockstep_lost_gripper_frame_is_repeated_not_replayed(lockstep):
    """The first command frame is lost: repeated (same id) after gripper_retry_period until
    confirmed. A command whose link went down is given up and never sent again."""
    link, t0 = lockstep, lockstep.now
    reply = link.core.command_grippers([1, 0] * 4, t0)    # not sent: the frame is 'lost'
    outs = run(link, t0 + 0.2)
    on_at = next(t for t, o in outs if isinstance(o, GripperOut) and o.states == (1, 0) * 4)
    assert reply.ok and 0.05 <= on_at - t0 <= 0.07
    assert link.emulator.gripper_commands_applied == 1
    # a command, then the board's heartbeat stops: the link goes down, the command is
    # given up; when the link comes back it is not replayed as fresh
    link.emulator.heartbeat_enabled = False
    link.emulator.feedback_enabled = False
    run(link, link.now + 4.0)
    assert not link.core.link_up
    assert not link.core.set_grippers(False, link.now).ok   # refused while the link is down
    link.emulator.heartbeat_enabled = True
    link.emulator.feedback_enabled = True
    run(link, link.now + 1.5)
    assert link.core.link_up and link.emulator.gripper_commands_applied == 1
    assert tuple(link.emulator.gripper_state(link.now)) == (1, 0) * 4   # the board kept them


def test_lockstep_link_loss_keeps_the_grippers_and_says_so(lockstep):
    link = lockstep
    link.send(link.core.set_grippers(True, link.now).messages)
    run(link, link.now + 0.1)
    link.emulator.heartbeat_enabled = False
    run(link, link.now + 3.5)
    assert not link.core.link_up
    st = {s.name: s for s in link.core.diagnostics(link.now, CodecStats(), 0, 0, 0, "x")}
    assert st["grippers"].level == WARN
    assert st["grippers"].message == ("link down: the board keeps its last gripper state "
                                      "[1, 1, 1, 1, 1, 1, 1, 1]")
    lost = [e.text for e in link.events if e.text.startswith("board link lost")]
    assert len(lost) == 1 and "keeps its grippers at [1, 1, 1, 1, 1, 1, 1, 1]" in lost[0]
    assert tuple(link.emulator.gripper_state(link.now)) == (1,) * 8


def test_armed_release_of_holding_grippers_is_refused_with_the_reason():
    core = live_core()
    core.on_message(GripperState(1, 0, (2, 2, 1, 0, 0, 0, 0, 0)), 0.0)
    reply = core.set_grippers(False, 0.01)
    assert not reply.ok and reply.messages == []
    assert reply.reason == ("armed and gripper(s) 1, 2 hold an object: release through "
                            "grippers/command")
    assert core.command_grippers([0, 0, 1, 0, 0, 0, 0, 0], 0.02).ok   # the mission's release
    core.set_armed(False, 0.03)
    assert core.set_grippers(False, 0.04).ok                         # disarmed: allowed
    for bad in ([1] * 7, [1] * 9, [2] + [0] * 7, [1, 0, 0, 0, 0, 0, 0, 255]):
        assert not core.command_grippers(bad, 0.05).ok
    assert core.c.gripper_requests_refused == 5 and core.c.gripper_requests == 7
    # bad or replayed gripper states from the board are refused
    assert core.on_message(GripperState(1, 0, (0,) * 8), 0.06)[0] is None   # time not newer
    assert core.on_message(GripperState(2, 0, (0,) * 7), 0.07)[0] is None   # wrong length
    assert core.c.gripper_states_bad == 1 and core.c.feedback_stale_time == 1


def test_lockstep_thrust_timeout_and_link_loss_deadlines_at_the_board(lockstep):
    """On the lock-step clock: the safe command reaches the board within thrust_timeout + one
    tick of the last thrust (3 N a rotor: not flying); link down within heartbeat_timeout + one
    tick of the last board heartbeat; the board's own watchdog stops the motors within its
    command_timeout."""
    link = lockstep
    core, emu = link.core, link.emulator
    core.set_armed(True, link.now)
    t0 = link.now
    run(link, t0 + 0.2, each=lambda t: link.send(core.on_thrusts([3.0] * 8, t)))
    last = link.now
    expected = tuple(float(u) for u in CURVE.command([3.0] * 8))
    assert emu.last_command().commands == pytest.approx(expected, abs=1e-6)
    run(link, last + 0.3)
    safe_at = next(c.t for c in emu.commands if c.t > last and c.commands == (0.0,) * 8)
    assert 0.1 < safe_at - last <= 0.1 + 0.01 + 1e-9
    emu.heartbeat_enabled = False
    last_hb = emu.last_heartbeat_sent
    run(link, link.now + 3.5)
    assert not core.link_up
    assert 3.0 < core.link_down_at - last_hb <= 3.0 + 0.01 + 1e-9
    run(link, link.now + 0.5)
    assert emu.watchdog_trips == 1 and not emu.esc_armed


def test_lockstep_link_with_signing_and_every_feedback_kind(lockstep):
    link = LockstepLink("mavlink", signing_key="halo secret")
    outs = run(link, 0.5)
    assert link.core.link_up and link.core.esc is not None and link.core.board_status
    assert sum(isinstance(o, FeedbackOut) for _, o in outs) >= 45
    assert link.bridge.stats.signature_errors == 0 and link.bridge.stats.dropped == 0


# ---------------------------------------------------------------- runner + emulator, threads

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
    grip: list = []
    # 1.5 s: above the board's 1 s heartbeat period plus jitter (1.0 would flap the link)
    core = BridgeCore(BridgeParams(heartbeat_timeout=1.5), time.monotonic())
    runner = BridgeRunner(core, open_transport(TransportSettings(protocol=request.param,
                                                                 url=url)), fb.append,
                          on_grippers=grip.append)
    runner.start()
    yield runner, emu, fb, grip
    runner.stop()
    emu.stop()


def test_runner_end_to_end_commands_feedback_grippers_and_failsafes(live):
    """Smoke test on real threads and the wall clock (deadlines: the lock-step tests above);
    bounds here are at least 5x the nominal times."""
    runner, emu, fb, grip = live
    core = runner.core
    assert _wait(lambda: core.link_up and fb, 5.0)
    runner.set_armed(True)
    assert _wait(lambda: emu.esc_armed, 3.0)
    target = closed([0.05, -0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert runner.joint_targets(NAMES, list(target))
    for k in range(40):  # (below half the weight: a stop is the safe command)
        runner.thrusts([2.0 + 0.02 * k] * 8)
        time.sleep(0.005)
    expected = tuple(CURVE.command([2.0 + 0.02 * 39] * 8))
    assert _wait(lambda: emu.last_command().commands == pytest.approx(expected, abs=1e-6), 2.0)
    # thrust stream stopped: the safe command follows (0.11 s nominal; bound 5x)
    assert _wait(lambda: emu.last_command().commands == (0.0,) * 8, 2.0)
    last_rx, sent = core.timeout_safe_sent
    assert 0.1 <= sent - last_rx <= 5 * 0.11
    # joint feedback comes back at the target; the grippers switch on
    assert _wait(lambda: fb and abs(fb[-1].positions[0] - target[0]) < 0.01, 5.0)
    assert runner.set_grippers(True).ok
    assert _wait(lambda: grip and all(grip[-1].states), 5 * 0.1)
    # board heartbeat stops: link down (1.5 s + tick nominal, bound 5x)
    emu.heartbeat_enabled = False
    assert _wait(lambda: not core.link_up, 5 * 1.51)
    assert core.c.link_losses >= 1
    n_fb, n_cmd = len(fb), len(emu.commands)
    time.sleep(0.3)
    assert len(fb) == n_fb                  # feedback withheld while the link is down
    assert len(emu.commands) == n_cmd       # and no commands go out
    assert runner.transport.stats.dropped == 0 and emu.transport.stats.dropped == 0


@pytest.mark.slow  # the codec-level signing tests cover the wrong key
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
        # the wrong key cannot complete the heartbeat exchange: never pinned, never answered
        assert emu.transport.stats.foreign_peer > 0 and emu.transport.link.pins == 1
        assert runners[1].transport.stats.rx_frames == 0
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
    level = lambda: core.diagnostics(0.1, st, 0, 0, 0, "x")[0].level  # noqa: E731
    assert level() == OK
    st.crc_errors += 2
    st.seq_gaps += 1
    assert level() == WARN
    assert level() == OK     # nothing new since the last report


def test_runner_survives_garbage_on_the_wire(live):
    """Random bytes, corrupt, truncated, oversized and duplicated frames from the board side:
    the bridge counts them, keeps its threads and keeps publishing the good feedback."""
    runner, emu, fb, _ = live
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


def test_a_clock_that_goes_back_is_no_fresh_thrust_and_no_live_link():
    core = live_core(10.0)
    assert cmds(core.on_thrusts([10.0] * 8, 10.0))[0][0] > 0.5
    assert core.motor_command(5.0) in (None, (0.0,) * 8)  # back 5 s: not fresh, not up
    core.tick(5.0)
    assert not core.link_up and not core.thrust_fresh(5.0)


def test_thrust_received_while_disarmed_is_not_sent_on_arming():
    core = live_core(armed=False)
    core.on_thrusts([10.0] * 8, 0.0)
    assert core.c.thrust_while_disarmed == 1
    assert all(c == (0.0,) * 8 for c in cmds(core.set_armed(True, 0.01)))


def test_gripper_states_go_out_on_change_at_once_and_unchanged_every_period():
    """100 Hz board states: a change goes out in the cycle it arrives, an unchanged state
    every 0.1 s (10 Hz, not 100); period 0 sends every one."""
    import itertools

    from halo_ros.hardware.bridge import GripperStateGate

    gate = GripperStateGate(0.1)
    t = [k * 0.01 for k in range(100)]                  # 1 s of board states at 100 Hz
    states = [(0,) * 8 if k < 42 else (2,) * 8 for k in range(100)]
    sent = [k for k in range(100) if gate.due(states[k], t[k])]
    assert sent[0] == 0 and 42 in sent                   # the first and the change at once
    unchanged = [b - a for a, b in itertools.pairwise(sent) if b != 42]
    assert all(d == 10 for d in unchanged), sent       # then every 0.1 s
    assert len(sent) == 11, sent
    every = GripperStateGate(0.0)
    assert all(every.due(states[k], t[k]) for k in range(100))
