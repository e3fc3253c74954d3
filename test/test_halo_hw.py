"""``halo_hw`` against the Dynamixel bus emulator over a pty and the link-board emulator.

Every subcommand runs through ``main`` with a scripted ``Env`` (typed answers, the ROS arming
answer) and the real SDK on the emulator's pty; ``spin`` talks to the board emulator over a
serial pty; ``fit`` recovers known coefficients from a synthetic CSV.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from halo_ros.core.config import load_config
from halo_ros.hardware.dynamixel import POSITION_UNIT, DynamixelParams, ticks_to_joint
from halo_ros.planning.planner import key_forms
from halo_ros.sim.dynamixel_bus import DynamixelPtyServer, EmulatedBus
from halo_ros.sim.emulator import EmulatorParams, make_emulator
from halo_ros.tools import halo_hw
from halo_ros.tools.halo_hw import EXIT_FAILED, EXIT_OK, EXIT_REFUSED, EXIT_USAGE, Env

pytest.importorskip("dynamixel_sdk")
pytestmark = pytest.mark.xdist_group("processes_b")  # the pty emulators answer on a real clock

IDS = list(range(1, 9))


class Script(Env):
    """An Env whose answers are scripted and whose output is kept."""

    def __init__(self, answers=(), armed=None) -> None:
        super().__init__()
        self.lines: list[str] = []
        self.out = self.lines.append
        self._answers = list(answers)
        self.asked: list[str] = []
        self.ask = self._ask
        self.armed_query = None if armed is None else (lambda timeout: armed)

    def _ask(self, prompt: str) -> str:
        self.asked.append(prompt)
        if not self._answers:
            raise EOFError
        return self._answers.pop(0)


@pytest.fixture
def bus(tmp_path):
    b = EmulatedBus.of(IDS, return_delay=0, now=time.monotonic())
    with DynamixelPtyServer(b, symlink=str(tmp_path / "dxl")) as server:
        yield b, server


def run(args, env):
    return halo_hw.main(args, env)


def no_link(tmp_path):
    """Board-link options pointing at a serial device nobody serves (not checked, quickly)."""
    return ["--transport", "serial", "--link", str(tmp_path / "no_board"), "--link-wait", "0.2"]


def test_every_subcommand_help_names_inputs_outputs_and_exit_codes(capsys):
    for sub in ("scan", "set-id", "set-baud", "calibrate", "move", "spin", "fit"):
        with pytest.raises(SystemExit) as exc:
            halo_hw.parser().parse_args([sub, "--help"])
        assert exc.value.code == 0
        text = capsys.readouterr().out
        assert "Exit codes: 0 done, 1 failed" in text and "3 refused" in text, sub
        assert "Output" in text or "Output:" in text, sub
    assert run(["nope"], Script()) == EXIT_USAGE


def test_scan_lists_ids_models_firmware_and_baud(bus, tmp_path):
    _, server = bus
    env = Script()
    assert run(["scan", "--port", server.path], env) == EXIT_OK
    assert env.lines[:2] == ["id 1: XM430-W350 (model number 1020), firmware 48, 1000000 baud",
                             "id 2: XM430-W350 (model number 1020), firmware 48, 1000000 baud"]
    assert env.lines[-1] == f"8 servo(s) on {server.path}"


@pytest.mark.slow  # (10 s: the SDK's broadcast ping waits longer at the low rates)
def test_scan_all_bauds_skips_a_rate_the_port_lacks_and_goes_on(tmp_path):
    """--all-bauds tries every Dynamixel rate: one the port cannot set (a pty has no 4.5 Mbaud)
    is one line and skipped, not the end of the scan. (The pty emulator ignores the line's
    speed: the servos answer at every rate the port takes.)"""
    b = EmulatedBus.of(IDS, return_delay=0, now=time.monotonic())
    with DynamixelPtyServer(b, symlink=str(tmp_path / "dxl")) as server:
        env = Script()
        assert run(["scan", "--port", server.path, "--all-bauds"], env) == EXIT_OK, env.lines
        assert [ln for ln in env.lines if "skipped" in ln] == [
            f"4500000 baud skipped: cannot set {server.path} to 4500000 baud"]
        found = [ln for ln in env.lines if ln.startswith("id ")]
        assert sum(ln.endswith(", 1000000 baud") for ln in found) == len(IDS)
        assert env.lines[-1] == f"{len(found)} servo(s) on {server.path}"


def test_scan_of_an_empty_bus_fails(tmp_path):
    with DynamixelPtyServer(EmulatedBus.of([]), symlink=str(tmp_path / "e")) as server:
        env = Script()
        assert run(["scan", "--port", server.path], env) == EXIT_FAILED
        assert env.lines[-1] == f"0 servo(s) on {server.path}"


def test_set_id_needs_the_typed_confirmation_and_a_free_id(bus, tmp_path):
    b, server = bus
    base = ["set-id", "--port", server.path, *no_link(tmp_path)]
    env = Script(["no"])
    assert run([*base, "3", "20"], env) == EXIT_REFUSED
    assert b.servo(3).id == 3 and "Type 'yes'" in env.asked[0]
    assert run([*base, "3", "4"], Script(["yes"])) == EXIT_REFUSED       # 4 is taken
    assert run([*base, "3", "20"], Script(["yes"], armed=True)) == EXIT_REFUSED
    assert b.servo(3).id == 3
    b.servo(5).write(64, bytes([1]))                                    # torque on
    assert run([*base, "5", "21"], Script(["yes"])) == EXIT_REFUSED
    env = Script(["yes"], armed=False)
    assert run([*base, "3", "20"], env) == EXIT_OK
    assert env.lines[-1] == "servo id 3 is now id 20"
    assert "flight_controller/armed: not armed" in env.lines
    assert b.servo(20).get("model_number") == 1020


def test_set_baud_writes_the_register_after_confirmation(bus, tmp_path):
    b, server = bus
    base = ["set-baud", "--port", server.path, *no_link(tmp_path)]
    assert run([*base, "2", "57600"], Script([""])) == EXIT_REFUSED
    assert b.servo(2).get("baud_rate") == 3
    assert run([*base, "2", "12345"], Script(["yes"])) == EXIT_REFUSED
    env = Script(["yes"])
    assert run([*base, "2", "57600"], env) == EXIT_OK
    assert b.servo(2).get("baud_rate") == 1 and env.lines[-1] == \
        "servo id 2 is now at 57600 baud"


def test_calibrate_writes_offsets_that_read_the_known_form(bus, tmp_path):
    b, server = bus
    config = load_config()
    octagon = np.asarray(dict(key_forms(config))["octagon"])
    ticks = [2048 + 37 * k - 100 for k in range(8)]
    for k, t in enumerate(ticks):    # the servos' plant holds them there (servo frame, rad)
        b.plant.pos[k] = (t - 2048) * POSITION_UNIT
    cfg = tmp_path / "halo.yaml"
    cfg.write_text(Path(config.path).read_text())
    env = Script()
    assert run(["calibrate", "--port", server.path, "--config", str(cfg), "--form",
                "octagon"], env) == EXIT_OK
    assert env.lines[0].startswith("joint 1 (id 1): position 1948 ticks")
    written = load_config(str(cfg))
    dp = DynamixelParams.from_values(written.robot, written.node_params("dynamixel"))
    q = [ticks_to_joint(t, o, s) for t, o, s in zip(ticks, dp.offsets, dp.signs, strict=True)]
    assert q == pytest.approx(octagon, abs=1e-6)
    assert all(-math.pi <= o < math.pi for o in dp.offsets)
    text = cfg.read_text()
    assert "# halo_hw calibrate: the ring held in octagon" in text
    assert "key_forms:" in text and "# Key forms of the transformation" in text  # kept
    # a second calibration replaces the key, it does not add one
    assert run(["calibrate", "--port", server.path, "--config", str(cfg), "--form",
                "octagon"], Script()) == EXIT_OK
    assert cfg.read_text().count("\n    offsets:") == 1


def test_move_goes_slowly_within_the_limits_and_refuses_while_armed(bus, tmp_path):
    b, server = bus
    base = ["move", "--port", server.path, *no_link(tmp_path)]
    assert run([*base, "2", "1.7"], Script()) == EXIT_REFUSED           # beyond pi/2
    assert run([*base, "2", "0.3"], Script(armed=True)) == EXIT_REFUSED
    assert not b.servo(2).torque
    env = Script()
    t0 = time.monotonic()
    assert run([*base, "--speed", "0.5", "2", "0.3"], env) == EXIT_OK, env.lines
    took = time.monotonic() - t0
    assert abs(b.servo(2).position - 0.3) <= 0.02 and b.servo(2).torque
    assert took >= 0.3 / 0.5 * 0.9                                      # at the profile speed
    assert b.servo(2).get("profile_velocity") == round(0.5 / (0.229 * 2 * math.pi / 60))
    assert env.lines[-1].startswith("joint 2 (id 2): +0.0000 -> +0.")
    assert float(env.lines[-1].split("-> ")[1].split()[0]) == pytest.approx(0.3, abs=0.02)
    assert abs(b.servo(1).position) < POSITION_UNIT                      # the others stay


@pytest.fixture
def board(tmp_path):
    config = load_config()
    emu = make_emulator("serial", pty=str(tmp_path / "board"), robot=config.robot,
                        params=EmulatorParams.from_robot(config.robot))
    emu.start()
    yield emu, ["--transport", "serial", "--link", str(tmp_path / "board")]
    emu.stop()


def test_spin_one_esc_for_at_most_three_seconds_after_confirmation(board):
    emu, link = board
    assert run(["spin", *link, "3", "0.2", "--seconds", "4"], Script(["spin"])) == \
        EXIT_REFUSED
    env = Script(["nope"])
    assert run(["spin", *link, "3", "0.2"], env) == EXIT_REFUSED
    assert "PROPELLERS OFF?" in env.asked[0]
    assert not any(any(c.commands) for c in emu.commands)                # nothing spun
    env = Script(["spin"])
    assert run(["spin", *link, "3", "0.2", "--seconds", "0.5"], env) == EXIT_OK, env.lines
    spun = [c for c in emu.commands if c.accepted and c.commands[2] == pytest.approx(0.2)]
    assert spun and all(c.commands[k] == 0.0 for c in spun for k in range(8) if k != 2)
    assert 0.4 <= spun[-1].t - spun[0].t <= 0.6
    assert emu.last_command().commands == (0.0,) * 8                   # ends on the safe one
    assert "link board: ESCs not armed" in env.lines


def test_spin_refused_while_the_link_reports_armed(board):
    emu, link = board
    with emu.lock:
        emu.esc_armed = True
    env = Script(["spin"])
    assert run(["spin", *link, "1", "0.1"], env) == EXIT_REFUSED
    assert not env.asked


def test_fit_recovers_known_coefficients_and_writes_the_curve(tmp_path):
    c = (0.2, 2.0, 14.0)
    u = np.linspace(0.0, 1.0, 21)
    rows = "\n".join(f"{x:.4f},{c[0] + c[1] * x + c[2] * x * x:.9f}" for x in u)
    data = tmp_path / "load_cell.csv"
    data.write_text("command,thrust_N\n" + rows + "\n")
    cfg = tmp_path / "halo.yaml"
    cfg.write_text(Path(load_config().path).read_text())
    env = Script()
    assert run(["fit", str(data), "--write", str(cfg)], env) == EXIT_OK
    coeffs = [float(v) for v in env.lines[0].split("[")[1].split("]")[0].split(",")]
    assert coeffs == pytest.approx(c, abs=1e-6)
    section = yaml.safe_load(cfg.read_text())["hardware_bridge"]["ros__parameters"]
    assert section["thrust_curve"] == pytest.approx(c, abs=1e-6)
    assert load_config(str(cfg)).node_params("hardware_bridge")["thrust_curve"] == \
        pytest.approx(c, abs=1e-6)
    falling = tmp_path / "falling.csv"
    falling.write_text("\n".join(f"{x},{10 - 5 * x}" for x in u))
    assert run(["fit", str(falling)], Script()) == EXIT_FAILED
    bad = tmp_path / "bad.csv"
    bad.write_text("0.1,1\n1.5,2\n")
    assert run(["fit", str(bad)], Script()) == EXIT_REFUSED


@pytest.mark.parametrize("lost, found", [(0, True), (halo_hw.PING_TRIES - 1, True),
                                         (halo_hw.PING_TRIES, False)])
def test_a_servo_is_pinged_again_before_it_counts_as_not_answering(bus, lost, found):
    """Servo 2's first ``lost`` status packets arrive with a bad CRC: it is found while one of
    the PING_TRIES pings comes back whole, and counts as not answering after that many lost."""
    b, server = bus
    b.servo(2).corrupt_replies = lost
    port = halo_hw.ServoPort(server.path, 1_000_000)
    try:
        assert (port.ping(2) is not None) == found
    finally:
        port.close()


@pytest.mark.parametrize("lost, read", [(0, True), (halo_hw.PING_TRIES - 1, True),
                                        (halo_hw.PING_TRIES, False)])
def test_a_register_read_is_asked_again_before_it_fails(bus, lost, read):
    """A READ whose first ``lost`` status packets come back with a bad CRC returns the
    register while one of PING_TRIES tries is whole; after that many it fails with the SDK's
    reason."""
    b, server = bus
    port = halo_hw.ServoPort(server.path, 1_000_000)
    try:
        table = port.table(2)
        expected = port.read(2, "present_position", table)
        b.servo(2).corrupt_replies = lost
        if read:
            assert port.read(2, "present_position", table) == expected
        else:
            with pytest.raises(halo_hw.Failed, match="read of present_position from id 2"):
                port.read(2, "present_position", table)
    finally:
        port.close()
