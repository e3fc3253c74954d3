"""The end-to-end demo: setpoint segments and figures (fast), one short DDS mission (the
transformation experiment: every process, the wire-level board link, the mission node, the bag),
the whole shortened DDS demo judged from its recorded bag and a clean stop on Ctrl-C (slow; the
whole mission's figures are asserted by default on the lock-step run, test_lockstep.py)."""

from __future__ import annotations

import gc
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from halo_ros.core.config import ConfigError, load_config
from halo_ros.core.flight_core import FlightParams
from halo_ros.core.params import build
from halo_ros.nodes.demo import paused_collector, ros_value, settings
from halo_ros.planning.mission_core import MIN_JERK_PEAK, MissionParams, Segment, min_jerk
from halo_ros.tools.analysis import PhaseStats
from halo_ros.tools.demo_checks import (
    HOVER_OBJECT,
    DemoParams,
    evaluate,
    format_checks,
    mission_values_from_simulator,
)

#: One worker runs the tests of the group 'processes' in turn (see .ci/run-tests.sh): at most two
#: process/DDS tests run at once, one per group.
pytestmark = pytest.mark.xdist_group("processes")

ROOT = Path(__file__).resolve().parent.parent


def demo_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    return env


# ----------------------------------------------------------------------- mission core
def test_min_jerk_segment_respects_the_peak_speeds():
    p = build(MissionParams, {"cruise_speed": 0.4, "vertical_speed": 0.3, "yaw_rate": 0.4})
    seg = Segment.plan(10.0, np.zeros(3), 3.0, np.array([2.0, 1.0, -0.5]), -3.0, p)
    ts = np.linspace(10.0, seg.t_end, 2001)
    pts = np.array([seg.at(t)[0] for t in ts])
    yaws = np.array([seg.at(t)[1] for t in ts])
    dt = ts[1] - ts[0]
    v = np.diff(pts, axis=0) / dt
    assert np.max(np.hypot(v[:, 0], v[:, 1])) <= 0.4 + 1e-3
    assert np.max(np.abs(v[:, 2])) <= 0.3 + 1e-3
    # shortest turn from 3 to -3 rad is +0.283 rad, not -6 rad
    assert yaws[-1] - yaws[0] == pytest.approx(2 * math.pi - 6.0)
    assert np.max(np.abs(np.diff(yaws))) / dt <= 0.4 + 1e-3
    assert np.allclose(seg.at(seg.t_end + 5)[0], [2.0, 1.0, -0.5])
    assert np.allclose(seg.at(0.0)[0], 0.0)
    # the horizontal move is the limiting one: its peak is reached
    assert np.max(np.hypot(v[:, 0], v[:, 1])) == pytest.approx(0.4, rel=1e-3)
    assert min_jerk(0.5) == pytest.approx(0.5) and MIN_JERK_PEAK == pytest.approx(1.875)


def stats(name: str, pos_max: float = 0.01, z_max: float = 0.005, yaw: float = 0.01,
          tilt: float = 0.01, duration: float = 12.0) -> PhaseStats:
    return PhaseStats(name=name, start=0.0, end=duration, samples=100, pos_err_max=pos_max,
                      pos_err_rms=pos_max / 2, pos_err_max_xyz=(pos_max, pos_max, z_max),
                      pos_err_rms_xyz=(0.0, 0.0, 0.0), att_err_max_rpy=(tilt, tilt, yaw),
                      att_err_rms_rpy=(0.0, 0.0, 0.0), closure_err_max=0.0,
                      closure_heading_err_max=0.0, min_circle_distance=0.5,
                      saturation_time=0.0, saturation_fraction=0.0)


def test_figures_pass_and_fail_on_the_limits():
    p = DemoParams()
    good = [stats("transform: oval (2/4)", 0.05), stats("transform: grasp form", 0.09),
            stats(HOVER_OBJECT, 0.03, 0.015)]
    checks = evaluate(good, good, p, 12.0, completed=True)
    assert all(c.passed for c in checks), format_checks(checks)
    assert "RESULT: PASS" in format_checks(checks)
    cases = {
        "transformation: max position error": [stats("transform: bean (3/4)", 0.11)],
        "transformation: max yaw error": [stats("transform: bean (3/4)", yaw=math.radians(3.1))],
        "hover with object: max position error (stable)": [stats(HOVER_OBJECT, 0.12)],
        "hover with object: max roll/pitch error (stable)": [stats(HOVER_OBJECT,
                                                                   tilt=math.radians(6))],
        "hover with object: duration": [stats(HOVER_OBJECT, duration=5.0)],
    }
    for name, rows in cases.items():
        table = good[:1] + rows if "hover" in name else rows + good[2:]
        failed = [c.name for c in evaluate(table, table, p, 12.0, True) if not c.passed]
        assert failed == [name], (name, failed)
    # the z figure comes from the settled table only
    settled = [stats(HOVER_OBJECT, 0.03, 0.021)]
    failed = [c.name for c in evaluate(good, settled, p, 12.0, True) if not c.passed]
    assert failed == ["hover with object: max |z error| after 5 s"]
    assert not evaluate(good, good, p, 12.0, completed=False)[-1].passed
    # no transformation phase at all is a failure, not a vacuous pass
    assert not evaluate(good[2:], good[2:], p, 12.0, True)[0].passed


def test_settings_short_variant_and_the_simulators_object():
    config = load_config()
    full, short = settings(config, False), settings(config, True)
    assert full.mission.object_hover >= 10.0 and full.mission.hover_height == pytest.approx(1.0)
    d = full.demo
    assert short.mission.object_hover == d.short_object_hover
    assert short.mission.settle == d.short_settle
    assert short.mission.object_hover >= d.hover_settle + 2.0  # the z figure has data after 5 s
    # the mission's object is the simulator's, whatever the simulator section says
    sim = {"object_sample": "square", "object_position": [2.0, -1.0], "object_height": 0.1}
    over = mission_values_from_simulator(sim)
    assert (over["object_sample"], over["object_position"], over["object_height"]) == \
        ("square", [2.0, -1.0], 0.1)
    assert ros_value(over["object_position"]) == "[2.0, -1.0]"
    assert ros_value("square") == "'square'" and ros_value(True) == "true"
    with pytest.raises(ConfigError, match="object_outline"):
        mission_values_from_simulator({"object_outline": [0.0, 0.0, 1.0, 0.0, 1.0, 1.0]})
    with pytest.raises(ConfigError, match="demo.bogus: unknown parameter"):
        build(DemoParams, {"bogus": 1.0}, "demo")
    with pytest.raises(ConfigError, match="mission.cruise_speed"):
        build(MissionParams, {"cruise_speed": 0.0}, "mission")


# -------------------------------------------------------------------------- end to end
def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _pids(out: Path) -> dict[str, int]:
    return {name: int(pid) for name, pid in
            (line.split() for line in (out / "processes.txt").read_text().splitlines())}


@pytest.mark.timeout(600)
def test_dds_transformation_mission_smoke(tmp_path):
    """The robot's nodes and the mission node as processes over DDS, flying the transformation
    experiment (`demo --short --sim-time --no-plots`, mission.experiments [transformation]
    through octagon, oval, octagon, climbing and descending at 0.8 m/s, 0.5 s of steady inputs
    before arming, short holds: about 6 s armed) on the simulator's /clock, which waits for the
    controller and the bridge: a loaded machine makes the run slower, not different. Exit 0,
    PASS, the phases in order in the recorded bag, the bag on simulated time, not one control
    cycle skipped while armed (after the first, see below), no process left. Bounded only by
    the test's timeout. The full key-form sequence is flown by the slow full demo and, in the
    default set, by the lock-step tests."""
    import yaml

    from halo_ros.nodes.common import stamp_to_sec
    from halo_ros.tools.bags import BagReader

    raw = yaml.safe_load((ROOT / "config" / "halo.yaml").read_text())
    mission = raw.setdefault("mission", {}).setdefault("ros__parameters", {})
    mission.update(experiments=["transformation"], vertical_speed=0.8, steady_time=0.5, settle=0.3,
                   key_form_hold=0.2, hover_height=0.6)
    raw["key_forms"]["ros__parameters"]["sequence"] = ["octagon", "oval", "octagon"]
    config_file = tmp_path / "halo.yaml"
    config_file.write_text(yaml.safe_dump(raw))
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "halo_ros.nodes.demo", "--short", "--sim-time",
                           "--no-plots", "--config", str(config_file), "-o", str(out)],
                          env=demo_env(),
                          capture_output=True, text=True, timeout=550, check=False)
    logs = "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}"
                     for p in sorted((out / "logs").glob("*.log"))) if out.exists() else ""
    assert proc.returncode == 0, f"{proc.stdout}\n{proc.stderr}\n{logs}"
    assert "RESULT: PASS" in proc.stdout
    with BagReader(out / "bag") as bag:  # simulated stamps: /clock starts at 0
        first = next(iter(bag.messages(["/odom"])))
        assert first.timestamp_ns < 600 * 10**9, first.timestamp_ns
        cycles = np.array([stamp_to_sec(bag.deserialize(m).header.stamp)
                           for m in bag.messages(["/wrench_cmd"])])
        names = [bag.deserialize(m).data for m in bag.messages(["/mission/phase"])]
    config = load_config(config_file)
    period = 1.0 / build(FlightParams, config.node_params("flight_controller"),
                         "flight_controller").rate_hz
    # the controller's due times while armed (one arming in this run). The gate follows
    # wrench_cmd from its first message: the clock may have run on before it arrived, so the
    # controller's timer may skip once between its first and second armed cycle, never later
    gaps = np.diff(cycles)
    assert len(cycles) > 5.0 / period and gaps[0] < 1.0, gaps[:3]
    assert np.allclose(gaps[1:], period, atol=1e-6), \
        f"{len(cycles)} cycles; gaps after the first: max {gaps[1:].max() * 1e3:.1f} ms"
    assert [n for n in names if n != "idle"] == [
        "takeoff", "hover", "transform: octagon (1/3)", "transform: oval (2/3)",
        "transform: octagon (3/3)", "land", "disarm", "done"]
    left = [name for name, pid in _pids(out).items() if _alive(pid)]
    assert not left, f"still running: {left}"


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_short_demo_meets_the_figures_from_its_bag(tmp_path):
    """`demo --short` (the robot's nodes and the mission node, each its own process): exit 0,
    every figure checked again here from the recorded bag through halo_ros.tools.analysis, the
    phases in order, the object carried, PNGs written, no process left. The run takes ~70 s
    of mission; it is bounded only by the test's timeout (> 5x nominal)."""
    from halo_ros.tools.analysis import error_series, load_flight, phase_table
    from halo_ros.tools.bags import BagReader

    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "halo_ros.nodes.demo", "--short", "-o",
                           str(out)], env=demo_env(), capture_output=True, text=True,
                          timeout=850, check=False)
    logs = "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}"
                     for p in sorted((out / "logs").glob("*.log"))) if out.exists() else ""
    assert proc.returncode == 0, f"{proc.stdout}\n{proc.stderr}\n{logs}"
    assert "RESULT: PASS" in proc.stdout

    config = load_config()
    s = settings(config, short=True)
    data = load_flight(out / "bag", config.robot)
    series = error_series(data)
    table = phase_table(data, 0.0, series)
    settled = phase_table(data, s.demo.hover_settle, series)
    names = [r.name for r in table]
    expected = ["takeoff", "hover", "transform: octagon (1/4)", "transform: oval (2/4)",
                "transform: bean (3/4)", "transform: octagon (4/4)", "optimize form",
                "transform: grasp form", "fly to object", "descend", "grasp",
                "payload feed-forward", "lift", HOVER_OBJECT, "put down", "release", "return",
                "land", "disarm", "done"]
    assert [n for n in names if n not in ("(start)", "idle")] == expected
    rows = {r.name: r for r in table}
    deg = 180 / math.pi
    for name in expected[2:6] + ["transform: grasp form"]:
        r = rows[name]
        assert r.samples > 0, name
        assert r.pos_err_max <= 0.10, f"{name}: max position error {r.pos_err_max:.3f} m"
        assert r.att_err_max_rpy[2] * deg <= 3.0, f"{name}: yaw error {r.att_err_max_rpy[2]}"
    hover = {r.name: r for r in settled}[HOVER_OBJECT]
    assert hover.samples > 100  # after 5 s of an 8 s hover at 100 Hz
    assert hover.pos_err_max_xyz[2] <= 0.02, f"|z error| {hover.pos_err_max_xyz[2]:.4f} m"
    assert rows[HOVER_OBJECT].duration >= s.mission.object_hover - 0.5
    checks = evaluate(table, settled, s.demo, s.mission.object_hover, completed=True)
    assert all(c.passed for c in checks), format_checks(checks)

    # the object was really carried: every gripper held (grippers/state 2) through the hover,
    # its outline hung above the ground meanwhile, and it was put down and released at the end
    hover_t = (rows[HOVER_OBJECT].start, rows[HOVER_OBJECT].end)
    obj_z, grips = [], []
    with BagReader(out / "bag") as r:
        t0 = r.info.start_ns
        for m in r.messages({"/simulator/object", "/grippers/state"}):
            t = (m.timestamp_ns - t0) * 1e-9
            msg = r.deserialize(m)
            if m.topic == "/simulator/object":
                obj_z.append((t, msg.polygon.points[0].z))
            else:
                grips.append((t, list(msg.data)))
    in_hover = [g for t, g in grips if hover_t[0] + 0.5 < t < hover_t[1] - 0.5]
    assert in_hover and all(g == [2] * 8 for g in in_hover)
    assert grips[-1][1] == [0] * 8
    assert obj_z, "the simulator published no simulator/object outline"
    z_hover = [z for t, z in obj_z if hover_t[0] + 1 < t < hover_t[1]]
    assert z_hover and min(z_hover) > 0.5  # lifted with the ring to ~1 m
    assert obj_z[-1][1] == pytest.approx(0.05, abs=1e-6)  # resting on the ground at the end
    for png in ("flight.png", "hover_object.png", "thrusts.png"):
        assert (out / png).stat().st_size > 10_000, png
    assert "RESULT: PASS" in (out / "summary.txt").read_text()
    left = [name for name, pid in _pids(out).items() if _alive(pid)]
    assert not left, f"still running: {left}"


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_ctrl_c_stops_every_process(tmp_path):
    """SIGINT to the demo once its nodes are up: exit code 130, every child gone."""
    out = tmp_path / "demo"
    proc = subprocess.Popen([sys.executable, "-m", "halo_ros.nodes.demo", "--short", "-o",
                             str(out)], env=demo_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        end = time.monotonic() + 120
        line = ""
        while time.monotonic() < end and "all nodes up" not in line:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                break
        assert "all nodes up" in line, proc.stderr.read() if proc.poll() is not None else ""
        pids = _pids(out)
        assert len(pids) == 7 and all(_alive(p) for p in pids.values())
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and any(_alive(p) for p in pids.values()):
        time.sleep(0.05)
    assert not [n for n, p in pids.items() if _alive(p)]
    # the bag was closed properly by the recorder (readable)
    from halo_ros.tools.bags import BagReader

    with BagReader(out / "bag") as r:
        assert r.info.message_count > 0


def test_the_form_optimizer_is_started_only_for_the_grasp():
    from halo_ros.nodes.demo import NODES, nodes_for, services_for

    assert nodes_for(["transformation", "grasp"]) == NODES
    only = nodes_for(["transformation"])
    assert "form_optimizer" not in only and len(only) == len(NODES) - 1
    assert "form_optimizer/optimize" not in services_for(only)
    assert {"mission/start", "flight_controller/arm", "grippers/set"} <= set(services_for(only))
    assert "form_optimizer/optimize" in services_for(NODES)


def test_paused_collector_collects_nothing_inside_and_restores_the_collector():
    """Inside, 50 k new containers trigger no collection (after it, the same 50 k do); then
    the collector is on again with what was made inside frozen; a caller's disabled collector
    stays disabled."""
    starts: list[int] = []

    def count(phase: str, info: dict) -> None:
        if phase == "start":
            starts.append(info["generation"])

    gc.callbacks.append(count)
    try:
        with paused_collector():
            assert not gc.isenabled()
            inside = [[] for _ in range(50_000)]
            during = len(starts)
        assert gc.isenabled()
        assert gc.get_freeze_count() >= len(inside)
        after = [[] for _ in range(50_000)]
        outside = len(starts) - during
        gc.disable()
        with paused_collector():
            pass
        still_off = not gc.isenabled()
    finally:
        gc.enable()
        gc.callbacks.remove(count)
        gc.unfreeze()
    assert during == 0 and outside > 0 and len(after) == len(inside)
    assert still_off
