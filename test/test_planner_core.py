"""PlannerCore on a fake clock: waiting, pending, stale hold, refusal, reached, stalled."""

import itertools
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from halo_ros.core.config import load_config
from halo_ros.core.model import RobotModel
from halo_ros.core.status import ERROR, OK, WARN
from halo_ros.planning.planner import PlannerParams, key_forms
from halo_ros.planning.planner_core import PlannerCore

CFG = load_config(Path(__file__).resolve().parent.parent / "config" / "halo.yaml")
FORMS = dict(key_forms(CFG))
OCTAGON, OVAL, BEAN = FORMS["octagon"], FORMS["oval"], FORMS["bean"]
DT = 0.05  # s, one cycle at 20 Hz


@pytest.fixture(scope="module")
def model():
    return RobotModel(CFG.robot)


@pytest.fixture
def core(model):
    return PlannerCore(model, PlannerParams.from_mapping(
        CFG.node_params("transformation_planner")))


def run(core, t, steps, feed=True):
    """``steps`` cycles from time t; perfect servos (the output is measured back) if feed."""
    outs = []
    for _ in range(steps):
        t += DT
        out = core.step(t)
        outs.append(out)
        if feed and out.joint_targets is not None:
            core.joint_states(t, out.joint_targets)
    return t, outs


def test_waiting_until_joint_states_then_a_pending_target_starts(core):
    assert core.step(0.0).joint_targets is None and core.state == "waiting"
    assert core.target(0.1, OVAL) == []  # accepted before any form is known: kept
    out = core.step(0.15)
    assert out.joint_targets is None and out.state == "waiting"
    diag = {s.name: s for s in core.diagnostics(0.15)}
    assert diag["plan"].level == WARN and "accepted, waiting" in diag["plan"].message
    core.joint_states(0.2, OCTAGON)
    out = core.step(0.25)
    assert out.state == "moving" and out.changed
    assert any("accepted: joint error" in e.text for e in out.events)
    step_max = core.planner.step_max
    assert 0 < np.max(np.abs(out.joint_targets - OCTAGON)) <= step_max + 1e-12


def test_only_stale_joint_states_is_still_waiting(core):
    core.joint_states(0.0, OCTAGON)
    assert core.step(0.6).state == "waiting"  # 0.6 s old > 0.5 s: no form adopted from it
    assert core.planner.q is None


def test_stale_exactly_after_the_timeout_holds_and_republishes(core):
    timeout = core.params.joint_state_timeout
    assert timeout == 0.5
    core.joint_states(0.0, OCTAGON)
    core.step(0.0)
    core.target(0.0, OVAL)
    out = core.step(0.25)
    assert out.state == "moving"
    held = out.joint_targets
    at_timeout = core.step(timeout)  # exactly the timeout: still fresh, still moving
    assert at_timeout.state == "moving"
    held = at_timeout.joint_targets
    after = core.step(timeout + 1e-9)
    assert after.state == "stale" and after.changed
    assert any(e.level == WARN and "stale" in e.text for e in after.events)
    np.testing.assert_array_equal(after.joint_targets, held)  # the held form, republished
    for k in range(5):
        again = core.step(timeout + 0.05 * (k + 1))
        assert again.state == "stale" and not again.changed
        np.testing.assert_array_equal(again.joint_targets, held)
    plan = {s.name: s for s in core.diagnostics(0.8)}["plan"]
    assert plan.level == WARN and plan.values["joint_states_age_s"] == pytest.approx(0.8)
    core.joint_states(0.81, held)
    back = core.step(0.85)
    assert back.state == "moving" and any("resuming" in e.text for e in back.events)
    assert np.max(np.abs(back.joint_targets - held)) > 0


def test_a_refused_target_cancels_the_plan_and_holds(core):
    core.joint_states(0.0, OCTAGON)
    core.step(0.0)
    assert core.target(0.0, OVAL) == []
    t, outs = run(core, 0.0, 10)
    assert outs[-1].state == "moving"
    q_hold = outs[-1].joint_targets
    bad = OVAL.copy()
    bad[0] += 0.2  # ring opened
    reasons = core.target(t, bad)
    assert reasons and "ring not closed" in reasons[0]
    events = core.take_events()
    assert events[-1].level == ERROR and "target refused: ring not closed" in events[-1].text
    diag = {s.name: s for s in core.diagnostics(t)}
    assert diag["target"].level == ERROR and diag["target"].values["refused"] == 1
    assert diag["plan"].message == "holding (no target)"
    t, outs = run(core, t, 5)
    for out in outs:
        assert out.state == "idle"
        np.testing.assert_array_equal(out.joint_targets, q_hold)
    assert core.target(t, None, "missing joints: joint3") == ["missing joints: joint3"]
    assert core.target(t, np.full(8, math.pi / 2)) != []  # outside the range shrunk by q_s


def test_reached_within_the_bound_on_the_core_clock(core):
    core.joint_states(0.0, OCTAGON)
    core.step(0.0)
    core.target(0.0, OVAL)
    bound = core.planner.step_bound(OCTAGON, OVAL)
    t, outs = run(core, 0.0, bound)
    states = [o.state for o in outs]
    assert "reached" in states, states[-3:]
    k = states.index("reached")
    # simulated seconds to the goal against the servo-speed minimum (0.9 x 1 rad/s on the
    # joint that moves most): within 3x that plus one second of the final approach
    fastest = float(np.max(np.abs(OVAL - OCTAGON))) / (0.9 * CFG.robot.servo_speed)
    assert (k + 1) * DT <= 3.0 * fastest + 1.0, ((k + 1) * DT, fastest)
    np.testing.assert_allclose(outs[k].joint_targets, OVAL, atol=0)
    reached = [e for e in outs[k].events if "reached the target" in e.text]
    assert reached and reached[0].level == OK and f"({(k + 1) * DT:.2f} s)" in reached[0].text
    for a, b in itertools.pairwise(outs):
        assert np.max(np.abs(b.joint_targets - a.joint_targets)) <= core.planner.step_max + 1e-12
    assert all(o.state == "reached" and not o.changed for o in outs[k + 1:])
    diag = {s.name: s for s in core.diagnostics(t)}["plan"]
    assert diag.level == OK and diag.values["reached"] is True


def test_stalled_is_reported_not_reached(model):
    params = replace(PlannerParams(), stall_steps=3, stall_progress=10.0)
    core = PlannerCore(model, params)
    core.joint_states(0.0, OCTAGON)
    core.step(0.0)
    core.target(0.0, BEAN)
    _, outs = run(core, 0.0, 6)
    states = [o.state for o in outs]
    assert "stalled" in states
    k = states.index("stalled")
    assert k + 1 == 4  # 3 steps without 10 rad of progress after the first best
    assert any(e.level == WARN and "not reached" in e.text for e in outs[k].events)
    diag = {s.name: s for s in core.diagnostics(1.0)}["plan"]
    assert diag.level == WARN and diag.values["reached"] is False


def test_tracking_error_warns_and_runtime_params(core):
    core.joint_states(0.0, OCTAGON)
    core.step(0.0)
    core.joint_states(0.01, OCTAGON + 0.25)  # servos 0.25 rad off the commanded form
    plan = {s.name: s for s in core.diagnostics(0.02)}["plan"]
    assert plan.level == WARN and "servos not following" in plan.message
    core.set_params(replace(core.params, tracking_warn=0.3, joint_state_timeout=2.0))
    plan = {s.name: s for s in core.diagnostics(0.02)}["plan"]
    assert plan.level == OK
    assert core.step(1.5).state == "idle"  # 1.49 s old, timeout now 2 s: fresh
    with pytest.raises(ValueError, match="fixed at start: rate_hz"):
        core.set_params(replace(core.params, rate_hz=10.0))


def test_a_jump_is_never_published(core):
    core.joint_states(0.0, OCTAGON)
    first = core.step(0.0).joint_targets
    core.planner.reset(OVAL)  # something moved the commanded form by 0.4 rad at once
    out = core.step(0.05)
    np.testing.assert_array_equal(out.joint_targets, first)
    assert core.jumps_refused == 1 and out.events[0].level == ERROR


def test_a_clock_that_goes_back_counts_as_stale_until_fresh_joint_states(core):
    core.joint_states(100.0, OCTAGON)
    assert core.step(100.0).state == "idle"
    assert core.step(10.0).state == "stale"  # the simulated clock restarted at 10 s
    core.joint_states(10.01, OCTAGON)
    assert core.step(10.05).state == "idle"


def test_the_first_hold_is_the_measured_form_closed(core):
    """Sensor offsets of a few mrad open the measured ring by ~1 mm; the bridge refuses open
    forms, so the planner starts from the nearest closed one."""
    offsets = np.array([0.003, -0.002, 0.001, 0.0, -0.003, 0.002, 0.0, 0.001])
    measured = OCTAGON + offsets
    r = core.planner.model.closure_residual(measured)
    assert np.hypot(r[0], r[1]) > 1e-3  # open by more than the bridge's 1 mm
    core.joint_states(0.0, measured)
    out = core.step(0.0)
    r = core.planner.model.closure_residual(out.joint_targets)
    assert np.max(np.abs(r)) < 1e-9
    assert np.max(np.abs(out.joint_targets - measured)) < 0.01


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_joint_state_is_ignored(core, bad):
    q = np.array(OCTAGON, dtype=float)
    q[5] = bad
    core.joint_states(0.0, q)
    assert core.measured is None
    out = core.step(0.05)
    assert out.state == "waiting"
    assert any("ignoring joint_states" in e.text and e.level == WARN for e in out.events)
    core.joint_states(0.1, OCTAGON)  # a finite one is taken
    assert np.array_equal(core.measured, OCTAGON)
