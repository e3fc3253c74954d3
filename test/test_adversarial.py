"""Attacks on the safety boundaries of the cores, each with numbers (fake clocks, no ROS).

Each test here found a defect (the fix is in the core it names) or holds a boundary an attack
could not break and that no other test pins with these numbers.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_mission_core import DT, Run, fast_params

from halo_ros.core.config import load_config
from halo_ros.core.model import RobotModel
from halo_ros.hardware.bridge import BridgeCore, BridgeParams
from halo_ros.hardware.protocols.messages import (
    FLAG_ESC_ARMED,
    ROLE_BOARD,
    Heartbeat,
    JointState,
    JointTargets,
)
from halo_ros.planning import mission_core as M
from halo_ros.planning.planner import key_forms, project_to_closed


@pytest.fixture(scope="module")
def config():
    return load_config()


# ------------------------------------------------------------------------- mission
@pytest.mark.parametrize("what", ["tracking", "disarmed"])
def test_a_paused_mission_keeps_its_in_flight_guard(config, what):
    """Paused in the hover, the robot pushed 2 m off its setpoint (an unstable loop, a snag)
    or disarmed by the flight controller: the mission aborts within tracking_timeout (1 s) +
    two steps, unpaused, naming why. (The pause stopped the guard and the tracking timer: it
    held ``paused: hover`` for ever.)"""
    r = Run(config, fast_params(experiments=[], settle=30.0))
    r.start()
    r.until(lambda: r.core.phase == M.HOVER)
    ok, msg = r.core.pause(r.t)
    assert ok, msg
    t0 = r.t
    while not r.core.aborting and r.t < t0 + 5.0:
        if what == "tracking":
            r.robot.cog = r.robot.setpoint[0] + [2.0, 0.0, 0.0]  # held there
        else:
            r.robot.armed = False
        r.step()
    assert r.core.aborting and not r.core.paused, r.names()
    assert r.core.abort_reason.endswith("(while paused)"), r.core.abort_reason
    if what == "tracking":
        assert r.core.abort_reason.startswith(f"{M.HOVER}: tracking lost: the CoG is 2.00 m")
        assert 1.0 <= r.t - t0 <= 1.0 + 3 * DT
        assert r.names()[-1] == M.ABORT_HOLD
    else:
        assert "disarmed during the flight" in r.core.abort_reason
        assert r.t - t0 <= 2 * DT
    r.until(lambda: not r.core.running, limit=30.0)
    assert r.core.result.startswith("aborted: ") and not r.robot.armed


# ---------------------------------------------------------------------- bridge gate
def _gate_core(config):
    """A bridge core with the link up and the servos measured in the octagon, its first target
    the octagon at t = 0."""
    core = BridgeCore(BridgeParams.from_values(config.robot, {}), 0.0)
    core.on_message(Heartbeat(ROLE_BOARD, FLAG_ESC_ARMED), 0.0)
    octagon = dict(key_forms(config))["octagon"]
    core.on_message(JointState(1, tuple(octagon), (0.0,) * len(octagon)), 0.0)
    assert core.on_joint_targets([], list(octagon), 0.0)
    return core


def _max_gap(model, qs) -> float:
    return max(float(np.hypot(*model.closure_residual(np.asarray(q))[:2])) for q in qs)


def test_a_far_target_after_a_pause_is_refused_when_its_servo_path_opens_the_ring(config):
    """2 s after the last target (the planner quiet), a key form sent straight to
    ``joint_targets`` (the bean from the octagon, 1.15 rad): closed itself and within the
    servos' allowance (0.1 + 1 rad/s x 2 s), but the servos walk the straight line to it,
    which opens the ring by 47 mm on the way. Refused (counted, the reason names the gap);
    the servo setpoint stays in the octagon. A step after the same pause whose path stays
    closed (0.13 rad, < 1 mm) is still followed."""
    core = _gate_core(config)
    model = RobotModel(config.robot)
    octagon = np.asarray(dict(key_forms(config))["octagon"])
    bean = np.asarray(dict(key_forms(config))["bean"])
    assert _max_gap(model, [bean]) < 1e-9
    assert _max_gap(model, [octagon + s * (bean - octagon) for s in np.linspace(0, 1, 21)]) \
        > 0.045
    assert not core.on_joint_targets([], list(bean), 2.0)
    assert core.c.joint_targets_open_path == 1 and core.c.joint_targets_rejected == 1
    assert core.last_refusal.startswith("the servo path to it opens the ring by 4"), \
        core.last_refusal
    sent = []
    for k in range(1, 301):  # 3 s of ticks: the servos are never sent through an open ring
        for m in core.tick(2.0 + 0.01 * k):
            if isinstance(m, JointTargets):
                sent.append(m.positions)
    assert sent and _max_gap(model, sent) < 1e-9
    np.testing.assert_allclose(sent[-1], octagon, atol=1e-12)
    near = project_to_closed(model, octagon + np.array([0.13, -0.13, 0, 0, 0, 0, 0, 0]))
    jump = float(np.max(np.abs(near - octagon)))
    assert 0.1 < jump < 0.2 and _max_gap(model, [octagon + s * (near - octagon)
                                                 for s in np.linspace(0, 1, 21)]) < 1e-3
    assert core.on_joint_targets([], list(near), 5.0), core.last_refusal
