"""Monte Carlo campaigns (halo_ros.tools.campaign): spec validation, sampling, runs flown on a
local pool (and, in the slow set, on Dask) with the demo's figures, resume, the report.

The flown campaign is three runs of a short transformation-only mission (key forms octagon ->
oval -> octagon, about 6 s simulated each) on a 2-process pool; with its seed one run's wind
makes the transformation figure fail, so passed and failed rows are both checked.
"""

from __future__ import annotations

import copy
import io
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from halo_ros.core.config import default_config_path, load_config
from halo_ros.tools import campaign as C
from halo_ros.tools.analysis import load_flight
from halo_ros.tools.campaign_report import (
    read_results,
    sensitivity_plots,
    wilson,
    write_report,
)
from halo_ros.tools.demo_checks import judge, settings

pytestmark = pytest.mark.xdist_group("campaign")

#: The short mission every run flies (m, s, m/s, rad/s).
QUICK = {"mission.experiments": ["transformation"], "mission.cruise_speed": 1.0,
         "mission.vertical_speed": 1.0, "mission.yaw_rate": 1.0, "mission.settle": 0.2,
         "mission.key_form_hold": 0.2, "mission.steady_time": 0.3}
SAMPLE = {
    "simulator.plant_mass_scale": {"uniform": [0.9, 1.1]},
    "simulator.wind_force": {"uniform": [[-1.0, -1.0, 0.0], [1.0, 1.0, 0.0]]},
    "simulator.plant_rotor_gains": {"normal": {"mean": 1.0, "std": 0.02, "size": 8}},
    "mission.hover_height": {"choice": [0.3, 0.5]},
}


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """The installed halo.yaml with a shorter key-form sequence."""
    raw = yaml.safe_load(default_config_path().read_text())
    raw["key_forms"]["ros__parameters"]["sequence"] = ["octagon", "oval", "octagon"]
    path = tmp_path_factory.mktemp("base") / "halo.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def spec_dict(base: Path, **over) -> dict:
    d = {"runs": 3, "seed": 1, "config": str(base), "set": dict(QUICK),
         "sample": copy.deepcopy(SAMPLE)}
    d.update(over)
    return d


def write_spec(folder: Path, d: dict) -> Path:
    p = folder / "spec.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


# ------------------------------------------------------------------- no flight
@pytest.mark.parametrize("edit, message", [
    (lambda d: d["sample"].update({"simulator.plant_mas_scale": {"uniform": [0.9, 1.1]}}),
     "simulator.plant_mas_scale: unknown parameter; did you mean simulator.plant_mass_scale?"),
    (lambda d: d["sample"].update({"simulater.wind_force": {"uniform": [0, 1]}}),
     "simulater.wind_force: unknown section 'simulater'; did you mean simulator?"),
    (lambda d: d["sample"].update({"simulator.plant_mass_scale": {"uniform": [0.05, 1.2]}}),
     "simulator.plant_mass_scale: must be >= 0.1, got 0.05 (uniform low bound)"),
    (lambda d: d["sample"].update({"simulator.mocap_latency": {"unifrom": [0.0, 0.1]}}),
     "simulator.mocap_latency: unknown distribution 'unifrom'; did you mean uniform?"),
    (lambda d: d["sample"].update({"simulator.plant_mass_scale": {"uniform": [0.9, 1.1],
                                                                  "size": 3}}),
     "simulator.plant_mass_scale: is a scalar float parameter"),
    (lambda d: d["sample"].update({"simulator.wind_force": {"uniform": [0.0, 1.0], "size": 4}}),
     "simulator.wind_force: must have 3 entries, got 4"),
    (lambda d: d["sample"].update({"simulator.plant_rotor_gains": {
        "normal": {"mean": 1.0, "std": 0.01, "size": 7}}}),
     "simulator.plant_rotor_gains: need [] or 8 values, got 7"),
    # a normal draw leaves the schema's range in some run: named with the run
    (lambda d: d["sample"].update({"simulator.mocap_dropout": {
        "normal": {"mean": 0.02, "std": 0.05}}}),
     r"simulator.mocap_dropout: must be >= 0.0, got -"),
    (lambda d: (d["set"].pop("mission.experiments"),
                d["sample"].update({"mission.experiments": {"choice": [["transform"]]}})),
     "mission.experiments: each of transformation, grasp at most once"),
    (lambda d: d["sample"].update({"simulator.seed": {"choice": [1, 2]}}),
     "simulator.seed: not sampled"),
    (lambda d: d.update(rnus=3), "rnus: unknown spec key; did you mean runs?"),
])
def test_a_bad_spec_is_refused_before_anything_runs_naming_the_key(base, tmp_path, edit,
                                                                  message, capsys):
    good = spec_dict(base)
    assert len(C.plan(C.spec_from_dict(good))) == 3  # the unedited spec is accepted
    d = spec_dict(base)
    edit(d)
    with pytest.raises(C.SpecError) as err:
        C.plan(C.spec_from_dict(d))
    assert message in str(err.value)
    assert "\n" not in str(err.value)
    out = tmp_path / "out"
    assert C.main([str(write_spec(tmp_path, d)), "--out", str(out), "--workers", "0"]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()  # nothing ran, nothing written


def test_sampling_is_a_pure_function_of_the_seed_the_run_and_the_key(base):
    spec = C.spec_from_dict(spec_dict(base, runs=4))
    seed5, v5 = C.draw(spec, 5)
    assert C.draw(C.spec_from_dict(spec_dict(base, runs=500)), 5) == (seed5, v5)
    assert C.draw(spec, 6) != (seed5, v5)
    assert C.draw(C.spec_from_dict(spec_dict(base, seed=12)), 5) != (seed5, v5)
    # another key leaves the others' values (and the run seed) alone
    more = spec_dict(base)
    more["sample"]["simulator.mocap_latency"] = {"log_uniform": [0.002, 0.03]}
    seed_m, vm = C.draw(C.spec_from_dict(more), 5)
    assert seed_m == seed5 and {k: vm[k] for k in v5} == v5
    assert 0.002 <= vm["simulator.mocap_latency"] <= 0.03
    # the values follow their distributions
    draws = [C.draw(spec, i)[1] for i in range(400)]
    m = np.array([d["simulator.plant_mass_scale"] for d in draws])
    assert m.min() >= 0.9 and m.max() <= 1.1 and abs(m.mean() - 1.0) < 0.01
    w = np.array([d["simulator.wind_force"] for d in draws])
    assert w.shape == (400, 3) and np.all(w[:, 2] == 0.0) and np.abs(w[:, :2]).max() <= 1.0
    g = np.array([d["simulator.plant_rotor_gains"] for d in draws])
    assert g.shape == (400, 8) and abs(g.std() - 0.02) < 0.002
    assert {d["mission.hover_height"] for d in draws} == {0.3, 0.5}


def test_wilson_interval():
    assert wilson(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    assert all(math.isnan(x) for x in wilson(0, 0))


# ------------------------------------------------------------------------ flown
@pytest.fixture(scope="module")
def flown(base, tmp_path_factory):
    folder = tmp_path_factory.mktemp("campaign")
    spec = write_spec(folder, spec_dict(base))
    out = folder / "out"
    err = io.StringIO()
    t0 = time.perf_counter()
    outcome = C.run_campaign(C.load_spec(spec), out, C.LocalExecutor(2), progress=err)
    wall = time.perf_counter() - t0
    write_report(out / "results.parquet", plots=False)  # the PNGs: one figure's, in the test
    return spec, out, outcome, err.getvalue(), wall


@pytest.mark.timeout(120)
def test_each_run_is_a_row_with_its_values_figures_and_verdict(base, flown):
    spec_path, out, outcome, progress, _ = flown
    assert (outcome.total, outcome.flown, outcome.skipped) == (3, 3, 0)
    df, meta = read_results(out / "results.parquet")
    assert list(df["run"]) == [0, 1, 2]
    spec = C.load_spec(spec_path)
    names = [f["name"] for f in meta["figures"]]
    assert names == ["transformation: max position error", "transformation: max yaw error",
                     "mission completed"]
    for _, r in df.iterrows():
        seed, values = C.draw(spec, int(r["run"]))
        assert r["seed"] == seed
        assert r["simulator.plant_mass_scale"] == values["simulator.plant_mass_scale"]
        assert [r[f"simulator.wind_force[{i}]"] for i in range(3)] == \
            values["simulator.wind_force"]
        assert [r[f"simulator.plant_rotor_gains[{i}]"] for i in range(8)] == \
            values["simulator.plant_rotor_gains"]
        figs_pass = all(r[f"{n} passed"] for n in names)
        assert bool(r["passed"]) == figs_pass
        assert (r["reason"] == "") == figs_pass
        assert r["cpu_time"] > 0.1 and r["sim_time"] > 3.0
        cfg = load_config(out / r["config"])
        assert cfg.node_params("simulator")["plant_mass_scale"] == \
            values["simulator.plant_mass_scale"]
        # a failed run's reason names its failing figure with the numbers the demo prints
        for n in names:
            if not r[f"{n} passed"]:
                assert re.search(rf"{re.escape(n)}: \d+\.\d\d [<>]= \d+\.\d\d", r["reason"])
    assert set(df["passed"]) == {True, False}  # this seed's winds: passed and failed rows
    assert progress.count("\n") == 3 and "3/3 runs" in progress and "ETA" in progress
    text = (out / "campaign_report.md").read_text()
    k = int(df["passed"].sum())
    lo, hi = wilson(k, 3)
    assert f"| every figure | {100 * k / 3:.1f} % ({k}/3) | {100 * lo:.1f} – {100 * hi:.1f} % |" \
        in text
    assert text.count("demo --lockstep --config") == 3
    # the sensitivity PNG of one figure (the others are drawn by the same loop)
    one = {**meta, "figures": meta["figures"][:1]}
    png, = sensitivity_plots(df, one, out)
    assert png.name == "sensitivity_transformation_max_position_error.png"
    assert png.stat().st_size > 5000


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_the_reproduce_command_prints_the_same_figures(flown, tmp_path):
    """The worst run flown again by `demo --lockstep --config ... --seed ...`: its summary prints
    the campaign's figures, and its bag's analysis gives them bit for bit."""
    from halo_ros.nodes.demo import main as demo_main

    _, out, _, _, _ = flown
    df, meta = read_results(out / "results.parquet")
    text = (out / "campaign_report.md").read_text()
    cmd = re.search(r"demo --lockstep (.*)", text).group(1).split()
    run = int(re.search(r"run_(\d{4})\.yaml", cmd[1]).group(1))
    r = df[df["run"] == run].iloc[0]
    replay = tmp_path / "replay"
    args = [*cmd[:cmd.index("-o")], "-o", str(replay)]
    buf = io.StringIO()
    with redirect_stdout(buf):
        code = demo_main(["--lockstep", *args])
    assert code == (0 if r["passed"] else 1)
    printed = buf.getvalue()
    for f in meta["figures"]:
        v = r[f["name"]] * f["scale"]
        assert re.search(rf"{'PASS' if r[f['name'] + ' passed'] else 'FAIL'}  "
                         rf"{re.escape(f['name'])}\s+{v:.2f} ", printed), (f, printed)
    config = load_config(out / r["config"])
    s = settings(config)
    checks = judge(load_flight(replay / "bag", config.robot), s, True)[2]
    assert [c.value for c in checks] == [r[f["name"]] for f in meta["figures"]]


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_lost_record_is_flown_again_alone_and_matches_bit_for_bit(flown):
    """Resume: finished runs are skipped; a run whose record is missing (its worker killed
    before it ended) is flown again, here alone on a 1-process pool, to the same row."""
    spec_path, out, _, _, _ = flown
    before, _ = read_results(out / "results.parquet")
    rec1 = json.loads(C.record_path(out, 1).read_text())
    again = C.run_campaign(C.load_spec(spec_path), out, C.LocalExecutor(2), progress=None)
    assert (again.flown, again.skipped) == (0, 3)
    C.record_path(out, 1).unlink()
    (out / "results.parquet").unlink()
    resumed = C.run_campaign(C.load_spec(spec_path), out, C.LocalExecutor(1), progress=None)
    assert (resumed.flown, resumed.skipped) == (1, 2)
    new1 = json.loads(C.record_path(out, 1).read_text())
    drop = set(C.TIMING_COLUMNS)
    assert {k: v for k, v in new1.items() if k not in drop} == \
        {k: v for k, v in rec1.items() if k not in drop}
    after, _ = read_results(out / "results.parquet")
    cols = [c for c in before.columns if c not in drop]
    pd.testing.assert_frame_equal(after[cols], before[cols])
    # another spec into the same folder is refused, naming the record
    other = C.spec_from_dict(spec_dict(Path(C.load_spec(spec_path).base), seed=12))
    with pytest.raises(C.SpecError, match=r"run_0000\.json: flown from another spec"):
        C.run_campaign(other, out, C.LocalExecutor(0), progress=None)


# ------------------------------------------------------------------------- slow
def _rows(out: Path):
    df, _ = read_results(out / "results.parquet")
    return df[[c for c in df.columns if c not in C.TIMING_COLUMNS]]


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_dask_local_cluster_gives_the_local_pools_results(flown, tmp_path):
    pytest.importorskip("distributed")
    from distributed import Client, LocalCluster

    spec_path, out, _, _, _ = flown
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=":0") as cluster, Client(cluster) as client:
        ex = C.DaskExecutor(cluster.scheduler_address, client=client)
        res = C.run_campaign(C.load_spec(spec_path), tmp_path / "dask", ex, progress=None)
    assert res.flown == 3
    pd.testing.assert_frame_equal(_rows(tmp_path / "dask"), _rows(out))


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_dask_scheduler_and_worker_processes_give_the_same_results(flown, tmp_path):
    pytest.importorskip("distributed")
    spec_path, out, _, _, _ = flown
    bindir = Path(sys.executable).parent
    sched_file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([str(bindir / "dask"), "scheduler", "--host", "127.0.0.1",
                               "--port", "0", "--dashboard-address", ":0",
                               "--scheduler-file", str(sched_file)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 60
        while not sched_file.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        procs.append(subprocess.Popen([str(bindir / "dask"), "worker", address, "--nworkers",
                                       "1", "--nthreads", "1", "--dashboard-address", ":0"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        code = C.main([str(spec_path), "--out", str(tmp_path / "cli"), "--scheduler", address,
                       "--no-report"])
        assert code == 0
    finally:
        for p in reversed(procs):
            p.terminate()
            p.wait(20)
    pd.testing.assert_frame_equal(_rows(tmp_path / "cli"), _rows(out))


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_ctrl_c_keeps_every_finished_run_and_the_same_command_resumes(flown, tmp_path):
    spec_path, out, _, _, _ = flown
    d = yaml.safe_load(Path(spec_path).read_text())
    d["runs"] = 6
    spec = write_spec(tmp_path, d)
    dst = tmp_path / "out"
    cmd = [sys.executable, "-m", "halo_ros.tools.campaign", str(spec), "--out", str(dst),
           "--workers", "2", "--no-report"]
    p = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 300
    while not list((dst / "runs").glob("run_*.json")) and time.monotonic() < deadline:
        time.sleep(0.1)
    os.killpg(p.pid, signal.SIGINT)  # Ctrl-C in the terminal reaches the whole group
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    kept = {int(x.stem[4:]) for x in (dst / "runs").glob("run_*.json")}
    assert 1 <= len(kept) < 6
    df, _ = read_results(dst / "results.parquet")
    assert set(df["run"]) == kept
    assert subprocess.run(cmd, check=False, capture_output=True, timeout=600).returncode == 0
    full = _rows(dst)
    assert list(full["run"]) == list(range(6))
    pd.testing.assert_frame_equal(full[full["run"] < 3].reset_index(drop=True), _rows(out))
    shutil.rmtree(dst)


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        out += [int(x) for x in (task / "children").read_text().split()]
    return out


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_killed_worker_loses_no_finished_run(flown, tmp_path):
    spec_path, out, _, _, _ = flown
    d = yaml.safe_load(Path(spec_path).read_text())
    d["runs"] = 6
    spec = write_spec(tmp_path, d)
    dst = tmp_path / "out"
    cmd = [sys.executable, "-m", "halo_ros.tools.campaign", str(spec), "--out", str(dst),
           "--workers", "2", "--no-report"]
    p = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not list((dst / "runs").glob("run_*.json")) and time.monotonic() < deadline:
        time.sleep(0.1)
    workers = _children(p.pid)
    assert workers
    os.kill(workers[0], signal.SIGKILL)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 3, err
    assert "a worker process died" in err
    kept = {int(x.stem[4:]) for x in (dst / "runs").glob("run_*.json")}
    assert 1 <= len(kept) < 6
    df, _ = read_results(dst / "results.parquet")
    assert set(df["run"]) == kept
    assert subprocess.run(cmd, check=False, capture_output=True, timeout=600).returncode == 0
    full = _rows(dst)
    assert list(full["run"]) == list(range(6))
    pd.testing.assert_frame_equal(full[full["run"] < 3].reset_index(drop=True), _rows(out))


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_the_flight_tap_holds_what_load_flight_reads_from_the_bag(base, tmp_path):
    """A take-off and landing flown with the bag and a FlightTap side by side: the same arrays,
    and every analysed topic's messages the same (their CDR bytes)."""
    import dataclasses

    from halo_ros.tools.bags import jazzy_typestore
    from halo_ros.tools.lockstep import FlightTap, Lockstep

    config = load_config(base)
    s = settings(config)
    mission = dataclasses.replace(s.mission, experiments=(), hover_height=0.5, settle=0.2,
                                  vertical_speed=1.0, steady_time=0.3)
    tap = FlightTap(config.robot)
    Lockstep(config, mission, bag=tmp_path / "bag", sim_values={"seed": 5}, tap=tap).run()
    a = load_flight(tmp_path / "bag", config.robot)
    b = tap.flight(source=str(tmp_path / "bag"))
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.shape == y.shape and np.array_equal(x, y), f.name
        elif f.name != "series":
            assert x == y, f.name
    store = jazzy_typestore()
    assert sorted(a.series) == sorted(b.series)
    assert len(a.series["odom"]) > 100 and a.series["mission/phase"]
    for key, msgs in a.series.items():
        got = b.series[key]
        assert [t for t, _ in got] == [t for t, _ in msgs], key
        assert [bytes(store.serialize_cdr(m, type(m).__msgtype__)) for _, m in got] == \
            [bytes(store.serialize_cdr(m, type(m).__msgtype__)) for _, m in msgs], key


def test_the_flight_tap_takes_every_message_the_closed_loop_publishes():
    """Each method of the closed loop's Tap protocol exists on FlightTap with its parameters."""
    import inspect

    from halo_ros.sim.runner import Tap
    from halo_ros.tools.lockstep import FlightTap

    names = [n for n, v in vars(Tap).items() if inspect.isfunction(v) and not n.startswith("_")]
    assert {"odom", "joints", "thrusts", "close"} <= set(names)
    for name in names:
        want = list(inspect.signature(getattr(Tap, name)).parameters)
        assert list(inspect.signature(getattr(FlightTap, name)).parameters) == want, name


@pytest.mark.parametrize("text, message", [
    # a key given twice: YAML keeps the last one without a word
    (("runs: 2\nsample:\n  simulator.plant_mass_scale: {uniform: [0.8, 1.2]}\n"
      "  simulator.plant_mass_scale: {uniform: [0.9, 0.9]}\n"),
     "simulator.plant_mass_scale: given twice in one mapping (line 4)"),
    ("runs: 2\nruns: 5\nsample:\n  simulator.plant_mass_scale: {uniform: [0.8, 1.2]}\n",
     "runs: given twice in one mapping (line 2)"),
    ("runs: 2\nset: [1, 2]\nsample:\n  simulator.plant_mass_scale: {uniform: [1.0, 1.0]}\n",
     "set: must be a mapping of section.parameter: value, got [1, 2]"),
    (("runs: 1\nsample:\n  simulator.plant_rotor_gains: "
      "{normal: {mean: 1.0, std: 0.0, size: 100000000000}}\n"),
     "simulator.plant_rotor_gains: size must be at most"),
    ("runs: [2\n", "is not valid YAML: "),
    ("runs: 1\nconfig: 2024-01-01\nsample:\n  simulator.plant_mass_scale: {choice: [1.0]}\n",
     "config: must be the path of a halo.yaml, got datetime.date(2024, 1, 1)"),
    ("runs: 1\nconfig: /\nsample:\n  simulator.plant_mass_scale: {choice: [1.0]}\n",
     "config: / is not a file"),
])
def test_a_spec_file_with_a_key_twice_or_a_wrong_shape_is_one_line(tmp_path, capsys, text,
                                                                   message):
    """Spec files that YAML or numpy take without complaint or with a traceback: a key given
    twice (the last one silently won), ``set`` as a list (AttributeError), a vector of 1e11
    values (numpy's MemoryError), broken YAML (a multi-line error), a config that is a date
    (TypeError) or a folder ("does not exist"). One line, exit 2."""
    spec = tmp_path / "spec.yaml"
    spec.write_text(text)
    with pytest.raises(C.SpecError) as err:
        C.load_spec(spec)
    assert message in str(err.value) and "\n" not in str(err.value)
    out = tmp_path / "out"
    assert C.main([str(spec), "--out", str(out), "--check"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not out.exists()



def test_an_out_folder_that_cannot_be_made_is_one_line(base, tmp_path, capsys):
    """--out under a regular file: nothing flies, one line naming the folder, exit 1."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    spec = write_spec(tmp_path, spec_dict(base))
    assert C.main([str(spec), "--out", str(blocker / "out"), "--workers", "0"]) == 1
    err = [ln for ln in capsys.readouterr().err.splitlines()
           if not ln.startswith(f"{C.PROG}: 3 runs")]
    assert len(err) == 1 and err[0].startswith(f"{C.PROG}: error: cannot write {blocker}"), err


def _parquet(path: Path, df: pd.DataFrame, meta: bytes | None = None) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df, preserve_index=False)
    if meta is not None:
        table = table.replace_schema_metadata({b"halo_campaign": meta})
    pq.write_table(table, path)
    return path


def test_the_report_of_something_else_than_a_campaign_table_is_one_line(tmp_path, capsys):
    """halo_campaign report on a folder without results.parquet, a file that is not parquet, a
    parquet of another program (a KeyError traceback) and one whose halo_campaign metadata is
    not JSON (an error that did not name the file): one line naming the file, exit 1."""
    empty = tmp_path / "empty"
    empty.mkdir()
    text = tmp_path / "text.parquet"
    text.write_text("not parquet at all")
    other = _parquet(tmp_path / "other.parquet", pd.DataFrame({"a": [1, 2]}))
    runs = pd.DataFrame({"run": [0], "seed": [1], "passed": [True], "reason": [""],
                         "config": ["configs/run_0000.yaml"]})
    badmeta = _parquet(tmp_path / "badmeta.parquet", runs, b"{not json")
    listmeta = _parquet(tmp_path / "listmeta.parquet", runs, b"[1, 2]")
    assert C.main(["report", str(_parquet(tmp_path / "bare.parquet", runs)),
                   "--no-plots"]) == 0  # the columns without the metadata: a report
    for path, why in ((empty, "no such file"), (text, "not a readable parquet file"),
                      (other, ("not a halo_campaign results table (no column run, seed, "
                               "passed, reason, config)")),
                      (badmeta, "bad halo_campaign metadata"),
                      (listmeta, "bad halo_campaign metadata")):
        capsys.readouterr()
        assert C.main(["report", str(path), "--no-plots"]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and why in err[0] and str(path) in err[0], err


@pytest.mark.timeout(120)
def test_a_second_campaign_on_the_same_out_is_refused(flown):
    """Another halo_campaign holds OUT (its lock): a second one into the same folder would fly
    the same runs again and overwrite the first one's records and table; refused, one line."""
    spec_path, out, _, _, _ = flown
    hold = ("import fcntl, sys; f = open(sys.argv[1], 'a'); fcntl.lockf(f.fileno(), "
            "fcntl.LOCK_EX); print('held', flush=True); sys.stdin.read()")
    holder = subprocess.Popen([sys.executable, "-c", hold, str(out / C.LOCK_FILE)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "held\n"
        with pytest.raises(C.SpecError, match=rf"{out}: in use by another halo_campaign"):
            C.run_campaign(C.load_spec(spec_path), out, C.LocalExecutor(0), progress=None)
    finally:
        holder.communicate("", timeout=30)
    again = C.run_campaign(C.load_spec(spec_path), out, C.LocalExecutor(0), progress=None)
    assert (again.flown, again.skipped) == (0, 3)  # released: the folder is usable again


@pytest.mark.timeout(120)
def test_a_record_that_is_not_a_run_record_is_flown_again(flown, tmp_path):
    """A record file that parses but is not a run record ({}, a list, another run's record
    under this run's name): a KeyError / TypeError traceback at resume, or another run's row
    twice; it is left out like an unreadable one, so the run is flown again."""
    _, out, _, _, _ = flown
    copy_ = tmp_path / "out"
    shutil.copytree(out / "runs", copy_ / "runs")
    good = C.load_records(copy_)
    assert sorted(good) == [0, 1, 2]
    C.record_path(copy_, 0).write_text("{}")
    C.record_path(copy_, 1).write_text("[1, 2]")
    shutil.copy(C.record_path(copy_, 2), C.record_path(copy_, 3))  # run 2's record as run 3
    C.record_path(copy_, 4).write_text(json.dumps({**good[2], "run": "4"}))
    assert C.load_records(copy_) == {2: good[2]}


def test_a_scheduler_that_cannot_be_reached_is_one_line(base, tmp_path, capsys):
    """--scheduler with an address Dask cannot use: a ValueError traceback; one line naming
    the address, exit 1, nothing written."""
    pytest.importorskip("distributed")
    spec = write_spec(tmp_path, spec_dict(base))
    out = tmp_path / "out"
    assert C.main([str(spec), "--out", str(out), "--scheduler", "notaurl"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"{C.PROG}: error: cannot reach the Dask scheduler notaurl: "), err
    assert not out.exists()


def test_a_run_whose_bag_cannot_be_written_is_not_a_result(base, tmp_path):
    """--bags into a folder where the run's bag cannot be written (here: under a regular
    file; in the field: a full disk): the run was recorded as a failed flight (reason
    "error: BagError ... No space left on device"), counted in the pass rate and never flown
    again. It is no result: RunAborted (an OSError, the campaign's one error line, exit 1),
    and no record."""
    spec = C.spec_from_dict(spec_dict(base, runs=1))
    task = C.plan(spec)[0]
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(C.RunAborted, match=rf"run_0000: {blocker}/bags/run_0000: cannot "
                                           "create bag"):
        C.fly(task, str(blocker / "bags"))


@pytest.mark.timeout(300)
def test_a_run_interrupted_with_its_bag_half_written_is_flown_again_cleanly(base, tmp_path):
    """--bags, the campaign stopped (Ctrl-C, a killed worker, a full disk) while a run wrote
    its bag: that run has no record, its bag folder stays. Flown again, it was recorded as a
    failed run ("error: BagError: ... already exists"); its leftover bag is replaced and the
    run is judged like any other."""
    spec = C.spec_from_dict(spec_dict(base, runs=1))
    task = C.plan(spec)[0]
    bags = tmp_path / "bags"
    (bags / task.name).mkdir(parents=True)
    (bags / task.name / f"{task.name}.mcap").write_bytes(b"\x89MCAP0\r\n")  # cut short
    rec = C.fly(task, str(bags))
    assert rec["result"] != "error" and "already exists" not in rec["reason"], rec["reason"]
    assert rec["figures"] and (bags / task.name / "metadata.yaml").is_file()


@pytest.mark.timeout(120)
def test_the_report_names_the_master_seed_a_spec_left_at_its_default(base, flown, tmp_path):
    """A spec without ``seed`` flies with seed 0; the report said "master seed ?"."""
    _, out, _, _, _ = flown
    d = spec_dict(base)
    del d["seed"]
    spec = C.spec_from_dict(d)
    assert spec.seed == 0
    C.write_results(tmp_path, C.load_records(out), spec)
    text = write_report(tmp_path / "results.parquet", plots=False).read_text()
    assert "master seed 0;" in text


@pytest.mark.timeout(120)
def test_the_temporary_files_of_a_killed_call_are_removed_by_the_next(flown, tmp_path):
    """A call killed while it wrote results.parquet or a record leaves its temporary file
    (one table-sized file per kill); the next call into the folder, which holds it alone,
    removes them and keeps everything else."""
    spec_path, out, _, _, _ = flown
    dst = tmp_path / "out"
    shutil.copytree(out, dst)
    stale = [dst / ".results.4242.parquet", dst / "runs" / ".run_0001.json.4242.tmp",
             dst / "configs" / ".run_0002.yaml.4242.tmp", dst / ".spec.yaml.4242.tmp"]
    for p in stale:
        p.write_bytes(b"half written")
    before = sorted(p.relative_to(dst) for p in dst.rglob("*") if p not in stale)
    again = C.run_campaign(C.load_spec(spec_path), dst, C.LocalExecutor(0), progress=None)
    assert (again.flown, again.skipped) == (0, 3)
    assert not any(p.exists() for p in stale)
    assert sorted(p.relative_to(dst) for p in dst.rglob("*")) == before
