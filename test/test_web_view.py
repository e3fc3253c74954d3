"""The live web page without ROS: its state model, the token gate, the command -> service
mapping and the HTTP server, fed by a lock-step closed-loop mission (tools/web_view.py).

The browser test of the same page over the node is in test_visualizer_node.py.
"""

import http.client
import json
import math
import threading
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from halo_ros.core.config import load_config
from halo_ros.core.interface_spec import SERVICES
from halo_ros.core.model import RobotModel
from halo_ros.core.params import build
from halo_ros.core.rotation import quat_from_euler
from halo_ros.planning import mission_core as M
from halo_ros.sim.runner import ClosedLoop
from halo_ros.tools.live_view import LiveInputs, LiveTap, Trail, VisualizerParams
from halo_ros.tools.web_view import (
    COMMANDS,
    TOKEN_HEADER,
    CommandGate,
    History,
    LiveView,
    WebServer,
    host_allowed,
    page_state,
)

CONFIG = Path(__file__).resolve().parent.parent / "config" / "halo.yaml"
MODEL = RobotModel(load_config(CONFIG).robot)


def test_every_command_calls_a_mission_trigger_service():
    assert COMMANDS == {"start": "mission/start", "pause": "mission/pause",
                        "resume": "mission/resume", "abort": "mission/abort"}
    for service in COMMANDS.values():
        assert SERVICES[service].type == "std_srvs/srv/Trigger"


def test_the_gate_needs_the_token():
    gate = CommandGate("s3cret")
    d = gate.decide("abort", None)
    assert (d.status, d.service) == (403, None) and d.reason.startswith("read-only")
    assert "\n" not in d.reason
    d = gate.decide("abort", "")
    assert (d.status, d.service) == (403, None)
    d = gate.decide("abort", "s3cre")
    assert (d.status, d.service) == (403, None) and "wrong token" in d.reason
    d = gate.decide("launch", "s3cret")
    assert (d.status, d.service) == (404, None) and "start, pause, resume, abort" in d.reason
    for cmd, service in COMMANDS.items():
        assert gate.decide(cmd, "s3cret").service == service
        assert gate.decide(cmd, "s3cret").status == 200


def test_a_random_token_is_drawn_when_none_is_given():
    a, b = CommandGate(), CommandGate()
    assert len(a.token) >= 20 and a.token != b.token
    assert a.decide("start", a.token).service == "mission/start"
    assert a.decide("start", b.token).service is None


@pytest.mark.parametrize(("host", "bound", "ok"), [
    ("127.0.0.1:8765", "127.0.0.1", True), ("localhost:8765", "127.0.0.1", True),
    ("localhost", "127.0.0.1", True), ("[::1]:8765", "::1", True),
    ("evil.example:8765", "127.0.0.1", False), (None, "127.0.0.1", False),
    ("127.0.0.1.evil.example", "127.0.0.1", False),
    ("robot.lan:8765", "0.0.0.0", True), ("10.0.0.5:8765", "10.0.0.5", True)])
def test_a_loopback_server_answers_loopback_names_only(host, bound, ok):
    assert host_allowed(host, bound) is ok


def test_history_keeps_the_last_span():
    h = History(30.0, 8)
    for k in range(80):  # 40 s at 2 Hz (binary-exact times)
        h.add(0.5 * k, (0.01 * k, 0.001 * k), np.full(8, float(k)))
    s = h.series()
    assert (s["t"][0], s["t"][-1]) == (9.5, 39.5)  # the last 30 s, both ends in
    assert len(s["t"]) == 61
    assert np.array(s["thrusts"]).shape == (61, 8) and s["thrusts"][0][0] == 19.0
    h.add(40.0, None, None)  # no target / no thrusts yet: gaps (null), not zeros
    s = h.series()
    assert s["position_error"][-1] is None and s["thrusts"][-1] == [None] * 8
    json.dumps(s, allow_nan=False)


def test_page_state_is_the_ring_in_world_from_above():
    inp = LiveInputs(Trail(10, 0.0))
    q = MODEL.regular_polygon()
    yaw = 0.5
    inp.odom([1.0, 2.0, 1.5], quat_from_euler(0.0, 0.0, yaw))
    inp.q, inp.thrusts, inp.phase = q, np.full(8, 8.25), "hover"
    inp.health["flight_controller: control"] = (2, "saturated", 0.0)
    st = page_state(MODEL, inp, History(30.0, 8), now=10.0, seq=7, health_timeout=5.0)
    json.dumps(st, allow_nan=False)
    r = st["robot"]
    kin = MODEL.kinematics(q)
    c, s = math.cos(yaw), math.sin(yaw)
    expect = np.array([1.0, 2.0]) + kin.joints @ np.array([[c, s], [-s, c]])
    np.testing.assert_allclose(r["joints"], expect, atol=1e-4)
    assert r["yaw"] == pytest.approx(yaw, abs=1e-4)
    assert r["thrust_fraction"] == [0.5] * 8
    assert r["rotor_colours"] == ["rgba(255, 217, 0, 1)"] * 8
    assert [g[2] for g in r["grippers"]] == [-1] * 8  # no grippers/state yet
    assert st["phase"] == "hover" and st["seq"] == 7 and st["errors"] is None
    assert st["health"] == [{"name": "flight_controller: control", "level": "ERROR",
                             "message": "saturated", "stale": True}]
    assert page_state(MODEL, LiveInputs(Trail(2, 0.0)), History(1.0, 8), 0.0, 0, 5.0)["robot"] \
        is None


def test_the_served_state_is_the_page_state():
    view = LiveView(MODEL, VisualizerParams())
    inp = view.inputs
    inp.q, inp.thrusts = MODEL.regular_polygon(), np.arange(8.0)
    inp.target = (np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0, 1.0]))
    for k in range(20):
        inp.odom([0.01 * k, 0.0, 1.0], [0, 0, 0, 1])
        view.tick(0.1 * k)
    served = json.loads(view.state())
    assert served == page_state(MODEL, inp, view.history, 1.9, 20, 5.0)
    assert served["history"]["thrusts"][-1] == list(range(8))
    assert len(served["history"]["t"]) == 20


def test_the_state_is_built_at_a_tick_only_when_one_was_asked_for():
    """No page, no page JSON per frame: the first request builds the state (the last tick's
    seq and time), and from then on each tick builds it while requests keep coming."""
    view = LiveView(MODEL, VisualizerParams())
    builds = []
    build_json = view._page_json
    view._page_json = lambda *a, **k: builds.append(a[:2]) or build_json(*a, **k)  # a spy
    view.inputs.q = MODEL.regular_polygon()
    for k in range(1, 4):
        view.inputs.odom([0.1 * k, 0.0, 1.0], [0, 0, 0, 1])
        view.tick(float(k))
    assert builds == []  # nobody asked
    served = json.loads(view.state())
    assert (served["seq"], served["t"]) == (3, 3.0) and builds == [(3.0, 3)]
    assert served == page_state(MODEL, view.inputs, view.history, 3.0, 3, 5.0)
    view.tick(4.0)  # asked for since the last tick: built here
    assert builds[-1] == (4.0, 4) and json.loads(view.state())["seq"] == 4 and len(builds) == 2
    view.tick(5.0)
    view.tick(6.0)  # nobody asked since 5.0
    assert [b[1] for b in builds] == [3, 4, 5]
    assert json.loads(view.state())["seq"] == 6 and len(builds) == 4


def _get(url, host=None):
    req = urllib.request.Request(url, headers={"Host": host} if host else {})
    with urllib.request.urlopen(req, timeout=10) as r:
        return r.status, r.read()


def _post(url, token=None):
    headers = {TOKEN_HEADER: token} if token is not None else {}
    req = urllib.request.Request(url, data=b"", method="POST", headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


@pytest.fixture
def lockstep_page():
    """The page served from a LiveView fed by a closed-loop mission at the visualizer's rate;
    the abort button records its service call."""
    cfg = load_config(CONFIG)
    params = VisualizerParams()
    view = LiveView(RobotModel(cfg.robot), params)
    mp = build(M.MissionParams, cfg.node_params("mission"), "mission")
    loop = ClosedLoop(cfg, mp, tap=LiveTap(view.inputs))
    loop.every(params.rate_hz, lambda lp: view.tick(lp.now))
    calls = []

    def call(service):
        calls.append(service)
        ok, msg = loop.mission.abort(loop.now)
        return ok, msg

    server = WebServer("127.0.0.1", 0, view.state, CommandGate("tok-123"), call,
                       view).start()
    yield loop, view, server, calls
    server.close()


def test_the_page_over_http_follows_a_lockstep_mission(lockstep_page):
    loop, _, server, calls = lockstep_page
    status, html = _get(server.url)
    assert status == 200 and b'<script src="/app.js">' in html
    assert _get(server.url + "app.js")[0] == 200
    loop.advance(4.0, start_at=1.0)
    st1 = json.loads(_get(server.url + "state")[1])
    loop.advance(5.0)
    st2 = json.loads(_get(server.url + "state")[1])
    assert st1["phase"] == st2["phase"] == "takeoff"
    assert st2["seq"] - st1["seq"] == 10  # one state per visualizer tick (10 Hz)
    z1, z2 = st1["robot"]["position"][2], st2["robot"]["position"][2]
    assert z2 - z1 > 0.05, (z1, z2)  # climbing
    assert st2["errors"]["position"] < 0.1
    assert len(st2["history"]["t"]) == 51 and st2["history"]["t"][-1] == pytest.approx(5.0)
    assert len(st2["history"]["thrusts"][-1]) == 8

    status, body = _post(server.url + "command/abort")
    assert status == 403 and body["message"].startswith("read-only")
    status, body = _post(server.url + "command/abort", "wrong")
    assert status == 403 and "wrong token" in body["message"]
    assert calls == []  # refused: no service called
    status, body = _post(server.url + "command/abort", "tok-123")
    assert status == 200 and body["ok"], body
    assert calls == ["mission/abort"]
    assert body["message"].startswith("mission/abort: ")
    assert loop.mission.aborting or loop.mission.result
    assert _post(server.url + "command/launch", "tok-123")[0] == 404


def test_the_long_poll_answers_with_the_next_state(lockstep_page):
    _, view, server, _ = lockstep_page
    view.tick(0.0)
    seq0 = view.seq
    assert json.loads(_get(server.url + f"state?after={seq0 - 1}")[1])["seq"] == seq0  # at once
    got = {}
    n = server.requests
    th = threading.Thread(target=lambda: got.update(
        json.loads(_get(server.url + f"state?after={seq0}")[1])))
    th.start()
    while server.requests == n and th.is_alive():
        th.join(0.01)  # until the server holds the request
    view.tick(0.1)
    th.join(10.0)
    assert got["seq"] == seq0 + 1 and got["t"] == 0.1


def test_the_event_stream_sends_each_new_state(lockstep_page):
    _, view, server, _ = lockstep_page
    view.tick(0.0)
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    conn.request("GET", "/events")
    resp = conn.getresponse()
    assert resp.status == 200 and resp.getheader("Content-Type") == "text/event-stream"

    def event():
        while True:
            line = resp.fp.readline()
            if line.startswith(b"data: "):
                return json.loads(line[6:])

    seq0 = event()["seq"]
    assert seq0 == view.seq
    view.tick(0.1)
    view.tick(0.2)
    got = [event()["seq"]]
    if got[0] != seq0 + 2:  # the two ticks may come as one event or as two
        got.append(event()["seq"])
    assert got[-1] == seq0 + 2 and got == sorted(set(got))
    conn.close()


def test_a_foreign_host_name_is_refused(lockstep_page):
    server = lockstep_page[2]
    with pytest.raises(urllib.error.HTTPError) as e:
        _get(server.url + "state", host="evil.example")
    assert e.value.code == 403
    with pytest.raises(urllib.error.HTTPError) as e:
        _get(server.url + "..%2Fweb_view.py")
    assert e.value.code == 404


def test_a_failing_service_is_answered_503():
    def call(service):
        raise TimeoutError("not available within 5 s")

    server = WebServer("127.0.0.1", 0, lambda: b"{}", CommandGate("t"), call).start()
    try:
        status, body = _post(server.url + "command/start", "t")
    finally:
        server.close()
    assert status == 503 and body["message"] == "mission/start: not available within 5 s"
