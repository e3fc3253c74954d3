"""Adversarial tests of the processes and the operator: the real executables started twice, fed
malformed input over DDS or a bag of another robot (the pure cores' attacks are in
test_adversarial.py). Each test names the hazard the refusal stops.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

#: One worker runs the tests of the group 'processes_b' in turn (see .ci/run-tests.sh): at most two
#: process/DDS tests run at once, one per group.
pytestmark = pytest.mark.xdist_group("processes_b")

pytest.importorskip("rclpy")

from harness import start_process, wait_process

from halo_ros.sim.emulator import make_emulator

ROOT = Path(__file__).resolve().parent.parent
ENV = {"PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", ""))
                                     if p)}


def test_a_second_bridge_on_the_boards_serial_port_is_refused(ros, tmp_path, config_path):
    """Without the lock two hardware_bridges on one serial port both open it: the board's frames
    are split between them (each reads what the other does not: the link flaps lost/back) and
    their motor commands interleave (one bridge's safe command between the other's flight
    thrusts). The second exits 2, one line; the first keeps the board link."""
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState

    from halo_ros.nodes.hardware_bridge import HardwareBridge

    port = str(tmp_path / "board")
    emu = make_emulator("serial", pty=port)
    emu.start()
    try:
        first = ros.add(HardwareBridge(context=ros.context, parameter_overrides=[
            Parameter("config_file", value=str(config_path)),
            Parameter("transport", value="serial"), Parameter("serial_port", value=port)]))
        listener = ros.node("listener")
        js = ros.subscribe(listener, JointState, "joint_states")
        assert ros.spin_until(lambda: first.core.link_up and len(js) > 0, 15.0)
        code, _, err = wait_process(start_process(
            ["-m", "halo_ros.nodes.hardware_bridge", "--ros-args", "-p", "transport:=serial",
             "-p", f"serial_port:={port}"], **ENV), timeout=60.0)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
        assert "already open by another link (flock): one link per serial port" in lines[0]
        seen = len(js)
        assert ros.spin_until(lambda: len(js) > seen + 20, 10.0)
        assert first.core.link_up
        first.runner.stop()
    finally:
        emu.stop()
