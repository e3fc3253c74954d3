"""FormOptimizerCore: no outline, bad outlines, the latest-outline rule, cancellation."""

import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from halo_ros.core.config import ConfigError, load_config
from halo_ros.core.model import RobotModel
from halo_ros.core.params import build, specs
from halo_ros.core.status import ERROR, OK, WARN
from halo_ros.planning.form_optimizer import FormParams
from halo_ros.planning.form_optimizer_core import (
    FormOptimizerCore,
    FormOptimizerParams,
    object_samples,
    run_here,
)

#: One worker runs the tests of the group 'processes' in turn (see .ci/run-tests.sh): at most two
#: process/DDS tests run at once, one per group.
pytestmark = pytest.mark.xdist_group("processes")

CFG = load_config(Path(__file__).resolve().parent.parent / "config" / "halo.yaml")
SAMPLES = object_samples(CFG)
PARAMS = build(FormOptimizerParams, CFG.node_params("form_optimizer"), "form_optimizer")
SQUARE = SAMPLES["square"].vertices
#: Convergence is bounded by the iteration caps, not by the machine's load (wall-clock budget).
ROOMY = {"time_budget": 120.0}
#: A real optimisation that cannot converge (no form fits a 1.05 m square, though it passes the
#: necessary checks) nor end on its own soon (budgets far out, no early give-up).
TIGHT = np.array([(0.0, 0.0), (1.05, 0.0), (1.05, 1.05), (0.0, 1.05)])
ENDLESS = {k: v for k, v in {"time_budget": 600.0, "max_iterations": 100000,
                             "stall_iterations": 100000, "max_starts": 1000,
                             "give_up_shortfall": 0.0}.items() if k in specs(FormOptimizerParams)}


class SlowRunner:
    """Stands in for the optimizer where only the service's rules are under test: works until
    ``should_stop`` says stop (or ``release`` is set), then returns a real optimizer result."""

    def __init__(self):
        self.started = threading.Event()
        self.release = threading.Event()
        self.stopped_by_service = False

    def __call__(self, model, params, polygon, object_cog, initial_q, should_stop):
        self.started.set()
        while not self.release.wait(0.001):
            if should_stop():
                self.stopped_by_service = True
                break
        return run_here(model, replace(params, max_iterations=1), polygon, object_cog,
                        initial_q, lambda: False)


@pytest.fixture(scope="module")
def model():
    return RobotModel(CFG.robot)


def service(model, **changes):
    params = build(FormOptimizerParams, changes, "form_optimizer", base=PARAMS)
    return FormOptimizerCore(model, params, SAMPLES)


def test_no_outline_yet(model):
    a = service(model).optimize(1.0)
    assert not a.success and a.q is None and a.grasp is None and not a.publishable
    assert a.message == ("no outline yet: publish a geometry_msgs/PolygonStamped on "
                         "form_optimizer/object")
    diag = service(model).diagnostics(0.0)[0]
    assert diag.level == WARN and diag.message == "no outline yet"


@pytest.mark.parametrize("points, reason", [
    ([(0, 0), (1, 0)], "needs at least 3 vertices, got 2"),
    ([(0, 0), (2, 2), (2, 0), (0, 1)], "self-intersecting"),
    ([(0, 0), (1, 0), (float("nan"), 1)], "NaN"),
    ([(0, 0), (1, 0), (2, 0)], "zero area"),
])
def test_bad_outlines_are_refused_with_the_reason(model, points, reason):
    svc = service(model)
    assert svc.outline(0.0, SQUARE) == ""
    err = svc.outline(1.0, points)
    assert reason in err
    a = svc.optimize(2.0)  # never an answer for the good outline before it
    assert not a.success and a.message == f"bad outline: {err}" and a.outline.seq == 2
    diag = svc.diagnostics(2.0)[0]
    assert diag.level == ERROR and reason in diag.message and diag.values["outlines_refused"] == 1


def test_a_huge_outline_is_refused_by_its_vertex_count(model):
    svc = service(model)
    phi = np.linspace(0.0, 2.0 * np.pi, 10000, endpoint=False)
    circle = np.c_[np.cos(phi), np.sin(phi)]
    err = svc.outline(0.0, circle)
    assert err == ("outline has 10000 vertices, more than max_outline_vertices = 100: "
                   "simplify it")
    assert svc.latest.polygon is None and svc.latest.vertices == 10000
    assert service(model, max_outline_vertices=10000).params.max_outline_vertices == 10000
    assert svc.outline(1.0, circle[::125]) == ""  # 80 vertices: fine


def test_optimize_answers_for_the_latest_outline(model):
    svc = service(model, **ROOMY)
    svc.outline(0.0, SAMPLES["rectangle"].vertices, "world", 0.0)
    svc.outline(0.5, SQUARE + 1.0, "table", 0.3)
    a = svc.optimize(1.0)
    assert a.success and a.publishable, a.message
    assert a.message.startswith("converged; CoG distance") and a.message.endswith(
        "object mass 1.25 kg")
    assert a.outline.seq == 2 and a.outline.frame_id == "table"
    centre = SQUARE.mean(axis=0) + 1.0  # the object CoG; the grasp is the robot's, near it
    assert np.hypot(a.grasp.x - centre[0], a.grasp.y - centre[1]) < PARAMS.cog_tolerance
    assert (a.grasp.x, a.grasp.y) == tuple(a.result.robot_cog)
    assert a.grasp.z == 0.3 and a.grasp.frame_id == "table"
    r = model.closure_residual(a.q)
    assert np.max(np.abs(r)) < PARAMS.closure_tolerance
    assert a.result.cog_distance < PARAMS.cog_tolerance
    diag = svc.diagnostics(1.5)[0]
    assert diag.level == OK and diag.values["converged"] is True


def _start_slow(model):
    """A service whose optimisation runs in a thread until stopped: (svc, runner, thread, box)."""
    runner = SlowRunner()
    svc = FormOptimizerCore(model, PARAMS, SAMPLES, runner=runner)
    svc.outline(0.0, SQUARE)
    box = {}
    thread = threading.Thread(target=lambda: box.setdefault("a", svc.optimize(10.0)))
    thread.start()
    assert runner.started.wait(60.0), "the optimisation never started"
    return svc, runner, thread, box


def test_an_outline_during_the_run_cancels_it_and_the_answer_says_so(model):
    svc, runner, thread, box = _start_slow(model)
    assert svc.running
    diag = svc.diagnostics(12.5)[0]
    assert diag.message == "optimising outline #1" and diag.values["running_s"] == 2.5
    assert svc.optimize(12.6).message == "an optimisation is already running"
    svc.outline(13.0, SQUARE + 0.5)
    thread.join(60.0)
    assert not thread.is_alive() and runner.stopped_by_service
    a = box["a"]
    assert not a.success and a.superseded and not a.publishable and a.q is None
    assert a.message == ("outline changed during the optimisation (this run was for outline "
                         "#1, the latest is #2): nothing published; call optimize again")
    assert svc.answers_superseded == 1 and not svc.running


def test_a_run_ending_as_an_outline_arrives_is_not_answered_for_the_old_one(model):
    svc, runner, thread, box = _start_slow(model)
    with svc._lock:  # the optimizer returns while the new outline is being stored
        runner.release.set()
        svc._seq += 1
    thread.join(60.0)
    assert box["a"].superseded and not box["a"].publishable


def test_cancel_stops_a_running_optimisation(model):
    svc, runner, thread, box = _start_slow(model)
    svc.cancel()
    thread.join(60.0)
    assert not thread.is_alive() and runner.stopped_by_service
    a = box["a"]
    assert not a.success and not a.superseded and a.message.startswith("cancelled: ")
    runner.release.set()  # the next call runs again (the flag is per run)
    b = svc.optimize(20.0)
    assert not b.message.startswith("cancelled") and b.outline.seq == 1


def test_close_cancels_and_refuses_later_calls(model):
    svc, _runner, thread, box = _start_slow(model)
    svc.close()
    thread.join(60.0)
    assert not thread.is_alive() and box["a"].message.startswith("cancelled")
    assert svc.optimize(30.0).message == "shutting down"


def test_the_optimizer_itself_stops_when_asked(model):
    svc = service(model, **ENDLESS)
    assert svc.outline(0.0, TIGHT) == ""
    polls = []

    def hook():  # the service's own stop conditions stay false: this one ends the run
        polls.append(1)
        return len(polls) >= 5

    a = svc.optimize(1.0, hook)
    assert not a.success and "cancelled" in a.result.reason and len(polls) == 5


def test_the_schema_checks_the_node_and_optimizer_fields():
    with pytest.raises(ConfigError, match=r"form_optimizer.object_cog: must be \[x, y\]"):
        build(FormOptimizerParams, {"object_cog": [1.0, 2.0, 3.0]}, "form_optimizer")
    with pytest.raises(ConfigError, match="contact_d_i"):
        build(FormOptimizerParams, {"contact_d_i": 0.01}, "form_optimizer")
    with pytest.raises(ConfigError, match="form_optimizer.time_budget: must be <="):
        build(FormOptimizerParams, {"time_budget": 1e6}, "form_optimizer")
    p = build(FormOptimizerParams, {"object_cog": [0.5, 0.25]}, "form_optimizer")
    assert p.cog().tolist() == [0.5, 0.25] and PARAMS.cog() is None
    assert isinstance(p, FormParams) and p.time_budget == FormParams().time_budget


def test_the_process_runner_answers_and_stops_its_child(model):
    from halo_ros.planning.form_optimizer_core import ProcessRunner

    runner = ProcessRunner()
    try:
        params = build(FormOptimizerParams, ROOMY, "form_optimizer", base=PARAMS)
        svc = FormOptimizerCore(model, params, SAMPLES, runner=runner)
        svc.outline(0.0, SQUARE)
        a = svc.optimize(1.0)
        assert a.success and a.result.cog_distance < PARAMS.cog_tolerance, a.message
        svc.set_params(build(FormOptimizerParams, ENDLESS, "form_optimizer", base=PARAMS))
        svc.outline(1.5, TIGHT)
        box, polled = {}, threading.Event()

        def hook():
            polled.set()
            return False

        thread = threading.Thread(target=lambda: box.setdefault("a", svc.optimize(2.0, hook)))
        thread.start()
        assert polled.wait(60.0)  # the child is working
        svc.outline(3.0, SQUARE + 0.5)
        thread.join(60.0)
        assert not thread.is_alive()
        assert box["a"].superseded and "cancelled" in box["a"].result.reason
        children = list(runner._pool._processes.values())  # this runner's own child(ren)
        assert children and all(c.is_alive() for c in children)
    finally:
        svc.close()
    for child in children:
        child.join(10.0)  # returns when the child's end closes its sentinel
        assert not child.is_alive() or _ended(child.pid), child.pid


def _ended(pid: int) -> bool:
    """The process has ended: no such pid, or a zombie not yet reaped. (With the pool's manager
    thread, the reaper and this test all waiting on one child, a waitpid race can leave
    ``is_alive()`` true for a child that is gone; /proc says what the kernel knows.)"""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return True
    return stat.rsplit(") ", 1)[-1].split()[0] in ("Z", "X")
