"""The lock-step mission: the demo's mission on the cores in simulated time, without DDS.

One shortened mission (both experiments, lower hover, faster moves, short holds, 3 s hover with
the object, its z figure counted from 2 s in) is flown once and judged by the demo's figures from
its bag; a run of the same seed stopped part-way must have recorded byte-identical messages up to
where it stopped (the run is deterministic), and another seed must not (the check can fail). The
full mission is flown by the slow tests at the end.
"""

from __future__ import annotations

import gc

import numpy as np
import pytest

from halo_ros.core.config import load_config
from halo_ros.core.params import build
from halo_ros.nodes.demo import Settings, analyse
from halo_ros.planning import mission_core as M
from halo_ros.tools.bags import BagReader
from halo_ros.tools.demo_checks import DemoParams, mission_values_from_simulator
from halo_ros.tools.lockstep import BagTap, FlightTap, Lockstep

#: The shortened mission of the tests (m, s, rad/s): lower hover, faster moves, short holds.
QUICK = {"hover_height": 0.5, "cruise_speed": 1.0, "vertical_speed": 0.6, "yaw_rate": 1.0,
         "settle": 0.3, "key_form_hold": 0.2, "object_hover": 3.0, "steady_time": 0.5}
#: The demo's figures judge the hover with the object from this far into it (s; demo: 5 s of 8 s).
QUICK_HOVER_SETTLE = 2.0


#: One worker flies the module's mission fixture once (see .ci/run-tests.sh).
pytestmark = pytest.mark.xdist_group("lockstep")


@pytest.fixture(scope="module")
def config():
    return load_config()


def quick_settings(config) -> Settings:
    over = {**mission_values_from_simulator(config.node_params("simulator")), **QUICK}
    mission = build(M.MissionParams, {**config.node_params("mission"), **over}, "mission")
    demo = build(DemoParams, {**config.node_params("demo"), "hover_settle": QUICK_HOVER_SETTLE},
                 "demo")
    return Settings(demo, mission, over)


def messages(bag, until_ns: int) -> list[tuple[str, int, bytes]]:
    with BagReader(bag) as r:
        t0 = r.info.start_ns
        return [(m.topic, m.timestamp_ns, bytes(m.data)) for m in r.messages()
                if m.timestamp_ns - t0 <= until_ns]


@pytest.fixture(scope="module")
def flown(config, tmp_path_factory):
    s = quick_settings(config)
    out = tmp_path_factory.mktemp("lockstep")
    res = Lockstep(config, s.mission, bag=out / "bag").run(limit=300.0)
    return s, out, res


@pytest.mark.timeout(300)
def test_the_mission_completes_and_meets_the_figures(config, flown):
    s, out, res = flown
    assert res.completed, (res.result, res.log[-10:])
    names = [p for _, p in res.phases]
    assert names[0] == M.TAKEOFF and names[-1] == M.DONE
    for phase in (M.GRASP, M.PAYLOAD, M.HOVER_OBJECT, M.RELEASE, M.LAND, M.DISARM):
        assert phase in names
    # the bag read back (the plots of a flight: test_plots.py, test_analysis.py)
    text, passed = analyse(out / "bag", out, config, s, completed=True, plots=False)
    assert passed, text
    assert "RESULT: PASS (7/7 figures)" in text
    # the simulated flight really carried the object and put it back on the ground
    assert res.counters["thrust_cycles"] == pytest.approx(res.sim_time * 200, abs=2)
    assert res.counters["odom"] == pytest.approx(res.sim_time * 100, abs=2)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_same_seed_same_messages_other_seed_not(config, flown, tmp_path):
    s, out, _ = flown
    stop = 9.0  # s: take-off, hover, the key forms, the form optimisation
    again = Lockstep(config, s.mission, bag=tmp_path / "again").run(limit=stop)
    assert again.sim_time == pytest.approx(stop + 1e-3, abs=2e-3)
    window = int((stop - 0.5) * 1e9)
    a, b = messages(out / "bag", window), messages(tmp_path / "again", window)
    assert len(a) > 3000 and a == b
    Lockstep(config, s.mission, bag=tmp_path / "other", sim_values={"seed": 7}).run(limit=2.0)
    c = messages(tmp_path / "other", int(1.5e9))
    odom = [m for m in a if m[0] == "/odom"][:100]
    assert len(odom) == 100 and odom != [m for m in c if m[0] == "/odom"][:100]


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_mission_flies_on_poses_only_through_the_mocap_filter(config, tmp_path):
    """``simulator.mocap_output: pose``: the cores get the filter's twist (mocap_bridge's), the
    figures still pass and the twist is within 5 cm/s rms of the plant's."""
    s = quick_settings(config)
    res = Lockstep(config, s.mission, bag=tmp_path / "bag",
                   sim_values={"mocap_output": "pose"}).run(limit=300.0)
    assert res.completed, (res.result, res.log[-10:])
    text, passed = analyse(tmp_path / "bag", tmp_path, config, s, completed=True)
    assert passed and "RESULT: PASS (7/7 figures)" in text, text
    assert res.counters["mocap_poses"] == pytest.approx(res.sim_time * 100, abs=2)
    assert res.counters["odom"] == res.counters["mocap_poses"] - 1  # the first one primes
    m = res.mocap
    assert m["samples"] > 1000
    assert m["velocity_rms"] < 0.05, m
    assert m["angular_rms"] < 0.15, m
    with BagReader(tmp_path / "bag") as r:
        counts = {t: 0 for t in ("/mocap/pose", "/odom", "/simulator/grasped",
                                 "/flight_controller/payload_estimate")}
        for msg in r.messages(set(counts)):
            counts[msg.topic] += 1
    assert counts["/mocap/pose"] == counts["/odom"] + 1
    assert counts["/simulator/grasped"] >= 3  # false, true at the grasp, false at the release
    assert counts["/flight_controller/payload_estimate"] > 100


def test_bag_tap_struct_layouts_give_the_typestore_bytes(tmp_path):
    """The per-cycle messages packed with the struct layouts are the rosbags CDR bytes."""
    tap = BagTap(tmp_path / "bag", 8)
    got: list[tuple[str, int, bytes]] = []
    tap._put = lambda topic, t, data: got.append((topic, t, bytes(data)))  # what reaches the bag
    rng = np.random.default_rng(3)

    def both(fn, *args):
        out = []
        for fast in (True, False):
            got.clear()
            tap.fast = fast
            fn(*args)
            out.append(list(got))
        assert out[0] == out[1] and out[0], fn.__name__

    for t in (0, 1_500_000_123, 77_000_000_001):
        v3 = [rng.normal(size=3) for _ in range(3)]
        both(tap.odom, t, t - 5, v3[0], rng.normal(size=4), v3[1], v3[2])
        both(tap.joints, "/joint_states", t, rng.normal(size=8), rng.normal(size=8))
        both(tap.joints, "/joint_targets", t, rng.normal(size=8))
        both(tap.joints, "/target_form", t, rng.normal(size=8), [])
        both(tap.thrusts, t, rng.normal(size=8), rng.normal(size=6))
        both(tap.thrusts, t, rng.normal(size=8), None)
        both(tap.pose, "/target_pose", t, v3[0], rng.normal(size=4))
        both(tap.pose, "/mocap/pose", t, v3[0], rng.normal(size=4), t - 7)
        both(tap.wrench, "/flight_controller/payload_estimate", t, rng.normal(size=6))
        both(tap.uint8s, "/grippers/state", t, rng.integers(0, 3, 8))
        both(tap.uint8s, "/grippers/command", t, np.zeros(0))
    tap.close()


def test_the_flight_tap_keeps_nothing_the_garbage_collector_scans(config):
    """What a run's FlightTap accumulates (poses, joints, thrusts, the kept calls) is tuples of
    numbers: untracked by the collector once collected (a tuple of tuples on the pass after its
    items), so a run's worth of them makes no later collection slower (a tuple holding a list
    stays tracked: the planted sample)."""
    tap = FlightTap(config.robot)
    for k in range(50):
        t = k * 5_000_000
        tap.odom(t, t, np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0, 1.0]),
                 np.zeros(3), np.zeros(3))
        tap.joints("/joint_states", t, np.full(8, 0.78), np.zeros(8))
        tap.thrusts(t, np.full(8, 8.0), np.arange(6.0))
        tap.pose("/target_pose", t, np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0, 1.0]))
    gc.collect()
    gc.collect()
    kept = [*tap.odom_pose, *tap.joint_q, *tap.thrust_u, *tap.target_pose,
            *(args for calls in tap.calls.values() for _, args in calls)]
    assert len(kept) > 300
    tracked = [x for x in kept if gc.is_tracked(x)]
    assert not tracked, tracked[:3]
    planted = [(0.0, [1.0])]
    gc.collect()
    gc.collect()
    assert gc.is_tracked(planted[0])


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_abort_in_the_hover_with_the_object_lands_holding_then_disarms(config):
    """On the real cores (the fake-clock version is in test_mission_core.py)."""
    s = quick_settings(config)
    mission = build(M.MissionParams, {"experiments": ["grasp"], "object_hover": 30.0},
                    base=s.mission)
    seen: dict[str, object] = {}
    track: list[tuple[float, float, bool, bool, bool]] = []  # t, CoG z, armed, held, carried

    def operator(run: Lockstep) -> None:
        core, obj = run.mission, run.world.object
        if core.phase == M.HOVER_OBJECT and "abort" not in seen and \
                run.now - core.history[-1][0] > 2.0:
            seen["abort"] = core.abort(run.now)
            seen["x"] = core.cog.copy()
        if "abort" in seen and core.cog is not None:
            held = core.holding()
            track.append((run.now, float(core.cog[2]), bool(run.obs.armed), held,
                          bool(obj.carried)))
            seen["last"] = core.cog.copy()

    res = Lockstep(config, mission).run(limit=200.0, on_step=operator)
    assert seen["abort"] == (True, "aborting: abort requested")
    names = [p for _, p in res.phases]
    assert names[-4:] == [M.ABORT_HOLD, M.ABORT_LAND, M.ABORT_DISARM, M.ABORTED], names
    assert res.result == "aborted: abort requested" and not res.completed
    # held all the way down: at touchdown still armed and holding, the object resting again
    ground = [x for x in track if x[1] <= 0.02]
    assert ground, track[-3:]
    t_down, _, armed, held, carried = ground[0]
    assert armed and held and not carried
    airborne = [x for x in track if x[1] > 0.4]
    assert airborne and all(x[3] and x[4] for x in airborne)  # carried until it touched down
    # then disarmed, then released (in that order), on the ground
    t_disarm = next(t for t, _, armed, _, _ in track if not armed)
    t_release = next(t for t, _, _, held, _ in track if not held)
    assert t_down < t_disarm <= t_release
    # landed where it was when the abort came, disarmed and released
    d = seen["last"] - seen["x"]
    assert track[-1][1] <= 0.02 and float(np.hypot(d[0], d[1])) < 0.05
    assert track[-1][2] is False and track[-1][3] is False


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_demo_lockstep_full_mission_twice_gives_the_same_summary(tmp_path, capsys):
    """`demo --lockstep`, the full mission, twice with the same seed: exit 0 both times, every
    figure passes, identical summaries (but for the run-time line)."""
    from halo_ros.nodes.demo import main

    texts = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        assert main(["--lockstep", "-o", str(out)]) == 0, capsys.readouterr().out[-3000:]
        texts.append((out / "summary.txt").read_text())
    strip = [[ln for ln in t.splitlines() if not ln.startswith(("lock-step:", "plot:", "bag:"))]
             for t in texts]
    assert strip[0] == strip[1]
    assert "RESULT: PASS (7/7 figures)" in texts[0]


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_lockstep_full_mission_takes_at_most_a_fifth_of_its_simulated_time(config):
    """The target: CPU time of the full mission <= 1/5 of its simulated duration."""
    res = Lockstep(config).run()
    assert res.completed, res.result
    assert res.cpu_time <= res.sim_time / 5.0, (res.cpu_time, res.sim_time)
