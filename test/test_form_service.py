"""FormService: no outline, bad outlines, the answer-for-the-latest-outline rule, cancellation."""

import multiprocessing
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from halo_ros.core.config import ConfigError, load_config
from halo_ros.core.model import RobotModel
from halo_ros.core.params import build
from halo_ros.core.status import ERROR, OK, WARN
from halo_ros.planning.form_service import FormService, FormServiceParams, object_samples

CFG = load_config(Path(__file__).resolve().parent.parent / "config" / "halo.yaml")
SAMPLES = object_samples(CFG)
PARAMS = build(FormServiceParams, CFG.node_params("form_optimizer"), "form_optimizer")
SQUARE = SAMPLES["square"].vertices
#: An optimisation that cannot converge (the CoG is 10 m off the object) nor end on its own soon.
#: Convergence is bounded by the iteration caps, not by the machine's load (wall-clock budget).
ROOMY = {"time_budget": 120.0}
ENDLESS = {"time_budget": 600.0, "max_iterations": 100000, "stall_iterations": 100000,
           "object_cog": [10.0, 10.0]}


@pytest.fixture(scope="module")
def model():
    return RobotModel(CFG.robot)


def service(model, **changes):
    return FormService(model, build(FormServiceParams, changes, "form_optimizer", base=PARAMS),
                       SAMPLES)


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


def _start_endless(model):
    """A service running an endless optimisation in a thread; returns (svc, thread, box)."""
    svc = service(model, **ENDLESS)
    svc.outline(0.0, SQUARE)
    iterating = threading.Event()
    box = {}

    def hook():
        iterating.set()
        return False

    thread = threading.Thread(target=lambda: box.setdefault("a", svc.optimize(10.0, hook)))
    thread.start()
    assert iterating.wait(60.0), "the optimisation never started iterating"
    return svc, thread, box


def test_an_outline_during_the_run_cancels_it_and_the_answer_says_so(model):
    svc, thread, box = _start_endless(model)
    assert svc.running
    diag = svc.diagnostics(12.5)[0]
    assert diag.message == "optimising outline #1" and diag.values["running_s"] == 2.5
    assert svc.optimize(12.6).message == "an optimisation is already running"
    svc.outline(13.0, SQUARE + 0.5)
    thread.join(60.0)
    assert not thread.is_alive()
    a = box["a"]
    assert not a.success and a.superseded and not a.publishable and a.q is None
    assert a.message == ("outline changed during the optimisation (this run was for outline "
                         "#1, the latest is #2): nothing published; call optimize again")
    assert a.result is not None and a.result.reason.startswith("cancelled")
    assert svc.answers_superseded == 1 and not svc.running


def test_cancel_stops_a_running_optimisation(model):
    svc, thread, box = _start_endless(model)
    svc.cancel()
    thread.join(60.0)
    assert not thread.is_alive()
    a = box["a"]
    assert not a.success and not a.superseded and a.message.startswith("cancelled: failed: "
                                                                        "cancelled after 1")
    # The next call runs again (the flag is per run); a short budget ends it.
    svc.set_params(replace(svc.params, time_budget=0.05))
    b = svc.optimize(20.0)
    assert "time budget 0.05 s exhausted" in b.message


def test_the_schema_checks_the_node_and_optimizer_fields():
    with pytest.raises(ConfigError, match=r"form_optimizer.object_cog: must be \[x, y\]"):
        build(FormServiceParams, {"object_cog": [1.0, 2.0, 3.0]}, "form_optimizer")
    with pytest.raises(ConfigError, match="form_optimizer: contact_d_i"):
        build(FormServiceParams, {"contact_d_i": 0.01}, "form_optimizer")
    with pytest.raises(ConfigError, match="form_optimizer.time_budget: must be <= 600"):
        build(FormServiceParams, {"time_budget": 601.0}, "form_optimizer")
    p = build(FormServiceParams, {"object_cog": [0.5, 0.25]}, "form_optimizer")
    assert p.cog().tolist() == [0.5, 0.25] and PARAMS.cog() is None
    assert p.form_params().time_budget == PARAMS.time_budget == 3.0


def test_close_cancels_and_refuses_later_calls(model):
    svc, thread, box = _start_endless(model)
    svc.close()
    thread.join(60.0)
    assert not thread.is_alive() and box["a"].message.startswith("cancelled")
    assert svc.optimize(30.0).message == "shutting down"


def test_the_process_runner_answers_and_stops_its_child(model):
    from halo_ros.planning.form_service import ProcessRunner

    runner = ProcessRunner()
    try:
        svc = FormService(model, build(FormServiceParams, ROOMY, "form_optimizer", base=PARAMS),
                          SAMPLES, runner=runner)
        svc.outline(0.0, SQUARE)
        a = svc.optimize(1.0)
        assert a.success and a.result.cog_distance < PARAMS.cog_tolerance, a.message
        svc.set_params(build(FormServiceParams, ENDLESS, "form_optimizer", base=PARAMS))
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
        assert box["a"].superseded and box["a"].result.reason.startswith("cancelled")
        children = multiprocessing.active_children()
        assert children
    finally:
        svc.close()
    for child in children:
        child.join(10.0)
        assert not child.is_alive()
