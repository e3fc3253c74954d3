"""docs/benchmarks.md is generated from docs/benchmarks.json; a partial rerun keeps the rest."""

from __future__ import annotations

from pathlib import Path

import pytest

from halo_ros.tools import bench_results

ROOT = Path(__file__).resolve().parent.parent
JSON = ROOT / "docs" / "benchmarks.json"


def test_the_page_is_the_generated_one():
    page = (ROOT / "docs" / "benchmarks.md").read_text(encoding="utf-8")
    assert page == bench_results.markdown(bench_results.load(JSON)), (
        "docs/benchmarks.md is stale: run `python -m halo_ros.tools.docgen`")


def test_every_row_has_seven_cells_and_a_run_note():
    data = bench_results.load(JSON)
    table = bench_results.markdown(data).split("## Results")[1]
    rows = [line for line in table.splitlines() if line.startswith("| ")][1:]
    assert len(rows) == len(data["rows"]) > 50
    assert {line.replace("\\|", "").count("|") for line in rows} == {8}
    assert {r["area"] for r in data["rows"]} == set(data["runs"])


def test_a_planted_change_in_the_source_makes_the_page_stale():
    data = bench_results.load(JSON)
    data["rows"][0] = {**data["rows"][0], "median": data["rows"][0]["median"] + 1.0}
    page = (ROOT / "docs" / "benchmarks.md").read_text(encoding="utf-8")
    assert page != bench_results.markdown(data)


def test_record_replaces_only_the_areas_that_ran():
    data = {"runs": {"a": {"date": "d1"}, "b": {"date": "d1"}},
            "rows": [{"area": "a", "name": "x", "median": 1.0, "p99": 2.0, "unit": "µs",
                      "target": "", "note": ""},
                     {"area": "b", "name": "y", "median": 3.0, "p99": 4.0, "unit": "µs",
                      "target": "", "note": ""}]}
    new = [{"area": "b", "name": "z", "median": 5.0, "p99": 6.0, "unit": "ms", "target": "t",
            "note": "n"}]
    out = bench_results.record(data, new, {"date": "d2"})
    assert [(r["area"], r["name"]) for r in out["rows"]] == [("a", "x"), ("b", "z")]
    assert out["runs"] == {"a": {"date": "d1"}, "b": {"date": "d2"}}


def test_the_traffic_floor_gives_each_process_its_own_endpoints_and_shares_rates():
    """The floor's plan from an observed graph: a named node keeps its publishers and
    subscriptions, everything else is the world; a topic several nodes publish (diagnostics)
    splits its rate among them; a spec survives its JSON round trip."""
    from halo_ros.benchmarks.traffic_floor import FloorNode, Traffic, plan

    traffic = Traffic(
        types={"/rotor_thrusts": "std_msgs/msg/Float64MultiArray",
               "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
               "/odom": "nav_msgs/msg/Odometry"},
        rates={"/rotor_thrusts": 200.0, "/diagnostics": 3.0, "/odom": 100.0},
        samples={"/rotor_thrusts": b"\x00\x01\x00\x00", "/odom": b"\x00\x01"},
        publishers={"/rotor_thrusts": [("flight_controller", "reliable", "volatile")],
                    "/diagnostics": [("flight_controller", "reliable", "volatile"),
                                     ("hardware_bridge", "reliable", "volatile"),
                                     ("simulator", "reliable", "volatile")],
                    "/odom": [("simulator", "reliable", "volatile"),
                              ("mocap_twin", "reliable", "volatile")]},
        subscriptions={"/rotor_thrusts": [("hardware_bridge", "best_effort", "volatile"),
                                          ("bag_recorder", "reliable", "volatile")],
                       "/diagnostics": [("bag_recorder", "reliable", "volatile")],
                       "/odom": [("flight_controller", "best_effort", "volatile")]})
    nodes = {n.name: n for n in plan(traffic, ("flight_controller", "hardware_bridge",
                                               "bag_recorder"))}
    assert set(nodes) == {"flight_controller", "hardware_bridge", "bag_recorder", "world"}
    fc = {e.topic: e for e in nodes["flight_controller"].publishers}
    assert fc["/rotor_thrusts"].rate == 200.0 and fc["/rotor_thrusts"].sample == "00010000"
    assert fc["/diagnostics"].rate == pytest.approx(1.0)         # 3 Hz over 3 publishers
    world = {e.topic: e for e in nodes["world"].publishers}
    assert world["/odom"].rate == pytest.approx(100.0)           # its two publishers as one
    assert [e.topic for e in nodes["hardware_bridge"].subscriptions] == ["/rotor_thrusts"]
    assert nodes["hardware_bridge"].subscriptions[0].reliability == "best_effort"
    assert sorted(e.topic for e in nodes["bag_recorder"].subscriptions) == [
        "/diagnostics", "/rotor_thrusts"]
    again = FloorNode.from_json(nodes["flight_controller"].to_json())
    assert again == nodes["flight_controller"]
