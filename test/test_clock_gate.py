"""The simulator's clock gate: /clock waits for the nodes it drives (pure logic, fake times)."""

from __future__ import annotations

import numpy as np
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


def test_a_stream_can_have_its_own_lead():
    gate = ClockGate(lead=0.008, timeout=0.5, leads={"joint_states": 0.018})
    gate.heard("wrench_cmd", 1.0)
    gate.heard("joint_states", 1.0)
    assert gate.holding(1.008, wall=0.0) == []
    assert gate.holding(1.010, wall=0.0) == ["wrench_cmd"]
    gate.heard("wrench_cmd", 1.005)
    assert gate.holding(1.012, wall=0.0) == []
    assert gate.holding(1.020, wall=0.0) == ["wrench_cmd", "joint_states"]


def _timer_run(lead: float, seed: int, steps: int = 2000, h: float = 0.002,
               period: float = 0.005) -> tuple[list[float], int]:
    """A 500 Hz clock that follows a 200 Hz timer-driven publisher (rcl timer rules: it fires
    once when its view of the clock reaches the due time, then the next due time is the first
    period boundary after its view), which a loaded machine lets run only now and then.
    Returns the publisher's cycle times and the releases."""
    import random

    rng = random.Random(seed)
    gate = ClockGate(lead=lead, timeout=0.5)
    clock, view, due, wall = 0.0, 0.0, period, 0.0
    cycles: list[float] = []
    gate.heard("wrench_cmd", 0.0)  # followed from its first cycle, at 0
    k = 0
    while k < steps:
        if rng.random() < 0.3:  # the publisher gets the CPU: it sees the newest clock
            view = clock
            if view >= due - 1e-12:
                cycles.append(due)
                gate.heard("wrench_cmd", due)  # stamped with its due time
                due += period
                while due <= view + 1e-12:  # a due time already past is skipped
                    due += period
        wall += 0.001
        if not gate.holding((k + 1) * h, wall):
            k += 1
            clock = k * h
    return cycles, gate.streams["wrench_cmd"].releases


def test_the_default_lead_lets_a_starved_timer_skip_no_cycle_and_never_times_out():
    """7 ms <= lead < 10 ms for a 5 ms timer on 2 ms clock steps, stamped with its due times
    (module doc): every cycle runs; a lead of one period stalls until the timeout (the clock
    waits for a cycle it has not made due), one of two periods or more lets the timer skip."""
    for seed in range(5):
        cycles, releases = _timer_run(0.008, seed)
        assert releases == 0
        assert np.allclose(np.diff(cycles), 0.005), seed  # not one cycle skipped
        assert len(cycles) >= 4.0 / 0.005 - 1  # 4 s simulated: every 5 ms
    for seed in range(3):  # the default 200 Hz clock: one step per cycle
        cycles, releases = _timer_run(0.008, seed, steps=800, h=0.005)
        assert releases == 0 and np.allclose(np.diff(cycles), 0.005), seed
    assert _timer_run(0.005, 0)[1] > 0  # waits for a cycle the clock has not made due
    skipped = [np.max(np.diff(_timer_run(0.02, s)[0])) for s in range(5)]
    assert max(skipped) >= 0.01 - 1e-9  # a 20 ms lead: the timer skipped a cycle


def test_an_ended_stream_is_let_go_at_once_and_late_messages_do_not_revive_it():
    """At disarming the controller's wrench_cmd stops: no wait for the timeout; a cycle from
    before the disarm that arrives after it does not bring the wait back; a new arming does."""
    gate = ClockGate(lead=0.008, timeout=0.5)
    gate.heard("wrench_cmd", 5.000)
    gate.ended("wrench_cmd", 5.004)
    assert gate.holding(9.0, wall=0.0) == []
    gate.heard("wrench_cmd", 5.003)  # late: computed before the disarm
    assert gate.holding(9.0, wall=0.1) == [] and gate.streams["wrench_cmd"].releases == 0
    gate.heard("wrench_cmd", 9.005)  # armed again
    assert gate.holding(9.010, wall=0.2) == []
    assert gate.holding(9.020, wall=0.2) == ["wrench_cmd"]
