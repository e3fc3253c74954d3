"""Attacks on the safety boundaries of the cores, each with numbers (fake clocks, no ROS).

Each test here found a defect (the fix is in the core it names) or holds a boundary an attack
could not break and that no other test pins with these numbers.
"""

from __future__ import annotations

import pytest
from test_mission_core import DT, Run, fast_params

from halo_ros.core.config import load_config
from halo_ros.planning import mission_core as M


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
