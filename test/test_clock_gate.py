"""The simulator's clock gate: /clock waits for the nodes it drives (pure logic, fake times)."""

from __future__ import annotations

import pytest

from halo_ros.sim.clock_gate import ClockGate


def test_an_unheard_stream_never_holds_and_a_heard_one_holds_beyond_the_lead():
    gate = ClockGate(lead=0.02, timeout=0.5)
    assert gate.holding(10.0, wall=0.0) == []  # nobody followed yet: the clock runs
    gate.heard("wrench_cmd", 1.000)
    assert gate.holding(1.020, wall=0.0) == []  # exactly the lead behind: go
    assert gate.holding(1.022, wall=0.0) == ["wrench_cmd"]
    gate.heard("wrench_cmd", 1.005)
    assert gate.holding(1.022, wall=0.001) == []
    gate.heard("wrench_cmd", 0.5)  # an old, reordered message does not move the time back
    assert gate.holding(1.024, wall=0.002) == []


def test_every_stream_must_keep_up():
    gate = ClockGate(lead=0.02, timeout=0.5)
    gate.heard("wrench_cmd", 2.0)
    gate.heard("joint_states", 1.95)
    assert gate.holding(2.01, wall=0.0) == ["joint_states"]
    gate.heard("joint_states", 1.995)
    assert gate.holding(2.01, wall=0.0) == []
    assert gate.holding(2.03, wall=0.0) == ["wrench_cmd", "joint_states"]


def test_a_silent_stream_is_let_go_after_the_timeout_until_its_next_message():
    """A disarmed controller stops wrench_cmd: the world waits timeout wall s once, then runs."""
    gate = ClockGate(lead=0.02, timeout=0.5)
    gate.heard("wrench_cmd", 3.0)
    assert gate.holding(3.1, wall=10.0) == ["wrench_cmd"]
    assert gate.holding(3.1, wall=10.5) == ["wrench_cmd"]  # not yet beyond 0.5 s
    assert gate.holding(3.1, wall=10.51) == []  # released
    assert gate.streams["wrench_cmd"].releases == 1
    assert gate.holding(50.0, wall=11.0) == []  # stays released while silent
    gate.heard("wrench_cmd", 60.0)  # back (re-armed): followed again
    assert gate.holding(60.01, wall=12.0) == []
    assert gate.holding(60.03, wall=12.0) == ["wrench_cmd"]
    assert gate.holding(60.03, wall=12.4) == ["wrench_cmd"]  # a new wait starts its own timeout
    assert gate.streams["wrench_cmd"].releases == 1


def test_disabled_gate_and_counters():
    off = ClockGate(lead=0.0)
    off.heard("wrench_cmd", 0.0)
    assert not off.enabled and off.holding(100.0, wall=0.0) == []
    gate = ClockGate(lead=0.02, timeout=0.5)
    gate.heard("joint_states", 1.0)
    held = gate.holding(1.05, wall=0.0)
    gate.count_holds(held)
    gate.waited(0.004)
    gate.waited(0.0)  # a step that did not wait is not a wait
    st = gate.status()
    assert st["sync_waits"] == 1 and st["sync_wait_time"] == pytest.approx(0.004)
    assert st["sync_joint_states_held"] == 1 and st["sync_joint_states_active"] is True
    assert st["sync_joint_states_lag"] == pytest.approx(0.05)
