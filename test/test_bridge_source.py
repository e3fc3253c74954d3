"""The bridge's command lock on a fake clock: one flight controller commands the motors.

Each message's sender and the graph are passed as :class:`Endpoint` (GID, node), as the node
does; every number is on the core's clock (s). A and B are two controllers of the same node name
in two processes (participants ``01..`` and ``02..``); ``A_T`` / ``B_T`` their rotor_thrusts
publishers.
"""

from __future__ import annotations

import pytest

from halo_ros.core.config import RobotParams
from halo_ros.hardware.bridge import BridgeCore, BridgeParams, Endpoint, ThrustCurve
from halo_ros.hardware.protocols.base import CodecStats
from halo_ros.hardware.protocols.messages import FLAG_ESC_ARMED, ROLE_BOARD, Heartbeat, MotorCommand

A = Endpoint("01" * 12 + "00001303", "/flight_controller")
B = Endpoint("02" * 12 + "00001303", "/flight_controller")
A_T = Endpoint(A.participant + "00002403", A.node)   # A's rotor_thrusts publisher
B_T = Endpoint(B.participant + "00002403", B.node)
HOVER = [8.34] * 8                        # N per rotor
U_HOVER = float(ThrustCurve().command(8.34))
DT = 1.0 / 256.0


def cmds(msgs) -> list[tuple[float, ...]]:
    return [m.commands for m in msgs if isinstance(m, MotorCommand)]


def core_at(t: float = 0.0) -> BridgeCore:
    core = BridgeCore(BridgeParams(), t, robot=RobotParams())
    core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED), t)
    return core


def hovering(t_end: float = 1.0) -> BridgeCore:
    """Armed by A (its only publisher), A's tagged hover thrusts every DT up to ``t_end``."""
    core = core_at()
    core.set_armed(True, 0.0, A)
    t = 0.0
    while t < t_end:
        t += DT
        core.on_thrusts(HOVER, t, A_T)
        core.tick(t)
        if t % 1.0 < DT:
            core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED), t)
    assert core.armed and core.lock.source == A and core.lock.thrust_source == A_T
    return core


def commands_status(core: BridgeCore, t: float):
    return next(s for s in core.diagnostics(t, CodecStats(), 0, 0.0, 0.0, "test")
                if s.name == "commands")


def test_a_second_controller_mid_hover_cannot_disarm_or_command_the_first():
    """B starts at 1 s (latched armed=false, zero thrusts at 256 Hz): both refused, counted,
    reported once each; for 2 s every motor command stays A's hover command."""
    core = hovering(1.0)
    core.take_events()
    assert core.set_armed(False, 1.0, B) == []
    assert core.armed
    sent, t = [], 1.0
    for k in range(round(2.0 / DT)):
        t = 1.0 + (k + 1) * DT
        sent += cmds(core.on_thrusts([0.0] * 8, t, B_T))
        sent += cmds(core.on_thrusts(HOVER, t, A_T))
        sent += cmds(core.tick(t))
        if k % 256 == 0:
            core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED), t)
    assert len(sent) >= 512
    assert all(c == pytest.approx((U_HOVER,) * 8) for c in sent)
    assert core.lock.armed_refused == 1 and core.lock.thrusts_refused == 512
    events = [e.text for e in core.take_events()]
    assert len(events) == 2, events  # one line per foreign sender, not per message
    assert f"flight_controller/armed from /flight_controller (gid {B.gid}) refused" in events[0]
    assert f"rotor_thrusts from /flight_controller (gid {B_T.gid}) refused" in events[1]
    core.graph(t, [A, B])                         # B shows in the graph: warned already
    assert core.take_events() == []
    st = commands_status(core, t)
    assert st.level == 1 and B_T.gid in st.message  # WARN with the one-line reason
    assert st.values["armed_refused_foreign"] == 1
    assert st.values["thrusts_refused_foreign"] == 512


def test_two_controllers_started_together_exactly_one_is_followed():
    """A's and B's latched armed=false arrive within 1 ms, both in the graph: the first one
    heard (A) is locked on; B's messages are refused (counted, one warning line); A arms and
    flies, B can neither arm nor command."""
    core = core_at()
    core.take_events()
    assert core.set_armed(False, 0.100, A) == [] and core.lock.source == A
    assert core.set_armed(False, 0.101, B) == []
    assert core.lock.armed_refused == 1
    core.graph(0.25, [A, B])
    events = [e.text for e in core.take_events()]
    assert len(events) == 1 and events[0].startswith("flight_controller/armed from "
                                                     f"/flight_controller (gid {B.gid}) refused")
    core.set_armed(True, 0.3, A)
    assert core.set_armed(True, 0.31, B) == [] and core.armed
    assert core.on_thrusts([0.0] * 8, 0.32, B_T) == []
    (cmd,) = cmds(core.on_thrusts(HOVER, 0.33, A_T))
    assert cmd == pytest.approx((U_HOVER,) * 8)
    assert core.lock.armed_refused == 2 and core.lock.thrusts_refused == 1
    assert len(core.take_events()) == 1               # B's thrust publisher: one more line


def test_a_disarm_from_a_publisher_the_graph_does_not_show_is_refused():
    """B publishes armed=false once and leaves before the bridge takes the message (or is not
    discovered yet): the graph shows only A, but the message's own GID is B's. Refused, counted
    and reported; A keeps the motors for 2 s of hover."""
    core = hovering(1.0)
    core.take_events()
    core.graph(1.0, [A])
    stranger = Endpoint(B.gid)                        # what the node passes: GID, no node name
    assert core.set_armed(False, 1.0, stranger) == []
    assert core.armed and core.lock.armed_refused == 1
    (line,) = [e.text for e in core.take_events()]
    assert line == (f"flight_controller/armed from (not in the graph yet) (gid {B.gid}) "
                    f"refused: following /flight_controller (gid {A.gid}) only")
    assert core.on_thrusts([0.0] * 8, 1.001, Endpoint(B_T.gid)) == []
    assert core.lock.thrusts_refused == 1
    sent, t = [], 1.0
    for k in range(512):
        t = 1.0 + (k + 1) * DT
        sent += cmds(core.on_thrusts(HOVER, t, A_T))
        sent += cmds(core.tick(t))
        if k % 128 == 0:
            core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED), t)
            core.graph(t, [A])
    assert core.armed and len(sent) >= 512
    assert all(c == pytest.approx((U_HOVER,) * 8) for c in sent)


def test_the_lock_is_released_only_when_the_controller_left_and_the_motors_are_safe():
    """A dies at 1 s: while its last thrusts are fresh (< thrust_timeout 0.1 s) the lock holds
    and B cannot arm; after the timeout the graph poll disarms and releases, and B's arm is
    then followed. (A hovered: no safe command, the boards' failsafe has the motors until B's
    first thrust.)"""
    core = hovering(1.0)
    core.take_events()
    assert core.graph(1.05, []) == []             # gone, but thrust fresh: lock kept
    assert core.lock.source == A and core.armed
    assert core.set_armed(True, 1.06, B) == []     # the new one cannot take over yet
    assert core.lock.armed_refused == 1
    out = core.graph(1.25, [B])
    assert cmds(out) == [] and not core.armed and core.lock.source is None and core.handover
    assert any("left the graph while armed" in e.text for e in core.take_events())
    core.set_armed(True, 1.3, B)
    assert core.armed and core.lock.source == B
    (cmd,) = cmds(core.on_thrusts(HOVER, 1.31, B_T))
    assert cmd == pytest.approx((U_HOVER,) * 8)


def test_a_disarmed_controller_keeps_the_lock_while_it_is_in_the_graph():
    core = hovering(0.5)
    core.set_armed(False, 0.6, A)
    assert not core.armed
    core.graph(1.0, [A, B])
    assert core.lock.source == A
    core.set_armed(True, 1.1, B)
    assert not core.armed
    core.graph(1.2, [B])                          # A gone, motors safe: released
    assert core.lock.source is None
    core.set_armed(True, 1.3, B)
    assert core.armed and core.lock.source == B


def test_an_arm_state_from_a_publisher_not_yet_in_the_graph_is_applied_once_it_shows():
    core = core_at()
    assert core.set_armed(True, 0.0, Endpoint(A.gid)) == [] and not core.armed
    core.graph(0.25, [Endpoint(A.gid)])           # listed, node not named yet: still held
    assert not core.armed and core.lock.source is None
    core.graph(0.5, [A, B])
    assert core.armed and core.lock.source == A
    assert core.lock.armed_refused == 0


def test_a_held_arm_state_is_dropped_and_counted_when_another_controller_locks_first():
    core = core_at()
    core.set_armed(True, 0.0, Endpoint(B.gid))
    core.set_armed(False, 0.01, A)
    assert core.lock.source == A and core.lock.armed_refused == 1
    core.graph(0.25, [A, B])
    assert not core.armed and core.lock.source == A


def test_thrusts_are_used_only_from_the_locked_node_in_the_locked_participant():
    """Same node name in another process (B_T), another node in A's process, or a publisher
    the graph does not name yet: refused; A's own thrust publisher: used."""
    core = core_at()
    core.set_armed(True, 0.0, A)
    core.take_events()
    for k, other in enumerate((B_T, Endpoint(A.participant + "00003503", "/other_node"),
                               Endpoint(A_T.gid))):
        assert core.on_thrusts(HOVER, 0.01 + k * 0.001, other) == []
    assert core.lock.thrusts_refused == 3 and core.lock.thrust_source is None
    (cmd,) = cmds(core.on_thrusts(HOVER, 0.02, A_T))
    assert cmd == pytest.approx((U_HOVER,) * 8) and core.lock.thrust_source == A_T


def test_without_the_graph_the_core_follows_every_message():
    """Callers that pass no graph (lock-step runs) keep the plain rule."""
    core = core_at()
    core.set_armed(True, 0.0)
    (cmd,) = cmds(core.on_thrusts(HOVER, 0.01))
    assert cmd == pytest.approx((U_HOVER,) * 8)
    core.set_armed(False, 0.02)
    assert not core.armed
