"""The visualizer node over DDS: its markers at rate_hz, the tracking error, the web page's
state following the robot and its buttons calling the mission's services (only with the token),
over HTTP and in a real headless Chromium (Debian's, driven by playwright).

A helper node here plays the robot (odom moving on a circle, joints, thrusts, a target, the
phase) and the mission (a ``mission/abort`` server that counts its calls and, accepting the
first, publishes the mission's abort phase).
"""

from __future__ import annotations

import json
import math
import re
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

pytestmark = pytest.mark.xdist_group("processes")

pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from harness import node_process, stop_process
from nav_msgs.msg import Odometry
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.time import Time
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from halo_ros.core.model import RobotModel
from halo_ros.nodes.interfaces import joint_state
from halo_ros.planning.mission_core import ABORT_HOLD
from halo_ros.tools.web_view import TOKEN_HEADER

CONFIG = Path(__file__).resolve().parent.parent / "config" / "halo.yaml"
CHROMIUM = "/usr/bin/chromium"
NAMES = [f"joint{i}" for i in range(1, 9)]
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


class Robot:
    """The helper node: publishes a moving robot, serves mission/abort (counting calls)."""

    def __init__(self, ros, phase: str = "hover") -> None:
        self.node = ros.node("fake_robot")
        self.aborts = 0
        self.t0 = time.monotonic()
        q = [float(v) for v in RobotModel().regular_polygon()]
        odom = self.node.create_publisher(Odometry, "odom", 10)
        joints = self.node.create_publisher(JointState, "joint_states", 10)
        thrusts = self.node.create_publisher(Float64MultiArray, "rotor_thrusts", 10)
        self.phase = self.node.create_publisher(String, "mission/phase", LATCHED)
        self.phase.publish(String(data=phase))

        def publish() -> None:
            t = time.monotonic() - self.t0
            m = Odometry()
            m.header.frame_id, m.child_frame_id = "world", "base_link"
            p = m.pose.pose.position
            p.x, p.y, p.z = math.cos(0.5 * t), math.sin(0.5 * t), 1.0
            m.pose.pose.orientation.w = 1.0
            odom.publish(m)
            joints.publish(joint_state(NAMES, q, self.node.get_clock().now().to_msg()))
            thrusts.publish(Float64MultiArray(data=[8.0 + 4.0 * math.sin(t + i)
                                                    for i in range(8)]))

        self.node.create_timer(0.02, publish)
        target = self.node.create_publisher(PoseStamped, "target_pose", 10)

        def publish_target() -> None:
            m = PoseStamped()
            m.header.frame_id = "world"
            m.pose.position.z, m.pose.orientation.w = 1.0, 1.0
            target.publish(m)

        self.node.create_timer(0.1, publish_target)

        def abort(req, res):  # as the mission's: accepted once, the phase goes to its hold
            self.aborts += 1
            res.success = self.aborts == 1
            if res.success:
                res.message = "aborting: abort requested"
                self.phase.publish(String(data=ABORT_HOLD))
            else:
                res.message = "refused: already aborting"
            return res

        self.node.create_service(Trigger, "mission/abort", abort)


class Visualizer:
    """The visualizer executable on a free port; the page's URL and token from its log."""

    def __init__(self, proc) -> None:
        self.proc = proc
        self.lines: list[str] = []
        self.url = ""
        self.token = ""
        self._found = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line)
            m = re.search(r"(http://127\.0\.0\.1:\d+/)#token=(\S+)", line)
            if m:
                self.url, self.token = m.group(1), m.group(2)
                self._found.set()

    def wait(self, timeout: float) -> bool:
        return self._found.wait(timeout)

    def state(self) -> dict:
        with urllib.request.urlopen(self.url + "state", timeout=10) as r:
            return json.loads(r.read())

    def post(self, command: str, token: str | None) -> tuple[int, dict]:
        headers = {TOKEN_HEADER: token} if token is not None else {}
        req = urllib.request.Request(self.url + f"command/{command}", data=b"", method="POST",
                                     headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=15) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read())


def _visualizer():
    return node_process(["-m", "halo_ros.nodes.visualizer", "--ros-args",
                         "-p", f"config_file:={CONFIG}", "-p", "web_port:=0"])


def _spin_in_background(ros) -> None:
    """The helper node answers while the test blocks on HTTP or the browser."""
    threading.Thread(target=ros.executor.spin, daemon=True).start()


def test_markers_at_rate_and_the_buttons_need_the_token(ros):
    robot = Robot(ros)
    user = ros.node("user")
    markers = ros.subscribe(user, MarkerArray, "visualizer/markers")
    errors = ros.subscribe(user, Float64MultiArray, "visualizer/tracking_error")
    monitor = ros.node("monitor", namespace="/elsewhere")  # a namespaced reader: the absolute name
    diagnostics = ros.subscribe(monitor, DiagnosticArray, "/diagnostics")
    with _visualizer() as proc:
        viz = Visualizer(proc)
        assert viz.wait(60.0), "".join(viz.lines)
        assert any("tf2_msgs is not installed" in ln or "TF on" in ln for ln in viz.lines)
        full = {"links", "rotors", "thrust", "guards", "grippers", "cog", "target", "trail",
                "phase"}

        def complete() -> bool:
            return bool(markers.msgs) and full <= {m.ns for m in markers.last.markers}

        assert ros.spin_until(complete, 60.0), {m.ns for m in markers.last.markers}
        n0, t0 = len(markers), markers.times[-1]
        ros.spin_until(lambda: markers.times[-1] - t0 > 3.0, 10.0)
        rate = (len(markers) - n0) / (markers.times[-1] - t0)
        assert 6.0 < rate < 14.0, rate  # rate_hz 10 (wall clock, loaded machine: wide bounds)
        last = markers.last.markers
        assert last[0].action == last[0].DELETEALL
        frames = {m.ns: m.header.frame_id for m in last[1:]}
        assert frames["links"] == frames["rotors"] == "base_link"
        assert frames["trail"] == frames["target"] == "world"
        links = next(m for m in last if m.ns == "links")
        assert math.dist((links.points[0].x, links.points[0].y),
                         (links.points[-1].x, links.points[-1].y)) < 1e-3
        assert ros.spin_until(lambda: len(errors) > 0, 10.0)
        assert len(errors.last.data) == 2 and 0.0 <= errors.last.data[0] < 2.5
        assert ros.spin_until(lambda: len(diagnostics) > 0, 10.0)
        status = diagnostics.last.status[0]
        assert (status.name, status.hardware_id, status.level) == ("visualizer: live view",
                                                                   "halo", b"\x00")
        values = {kv.key: kv.value for kv in status.values}
        assert int(values["ticks"]) > 0 and values["url"] == viz.url
        assert values["undecodable"] == "0"  # every input sample's bytes decoded

        _spin_in_background(ros)
        s1 = viz.state()
        deadline = time.monotonic() + 10.0
        while viz.state()["seq"] < s1["seq"] + 5 and time.monotonic() < deadline:
            time.sleep(0.05)  # polling the page as the browser does
        s2 = viz.state()
        assert s1["phase"] == s2["phase"] == "hover"
        assert s1["robot"]["position"] != s2["robot"]["position"]  # the robot moves
        assert len(s2["robot"]["joints"]) == 9 and len(s2["history"]["thrusts"][-1]) == 8
        assert s2["robot"]["thrust_fraction"] != [None] * 8 and s2["target"] is not None
        # /diagnostics is read too: the page's health lists the visualizer's own status
        assert {"name": "visualizer: live view", "level": "OK", "message": "publishing",
                "stale": False} in s2["health"]

        status, body = viz.post("abort", None)
        assert status == 403 and body["message"].startswith("read-only"), body
        assert viz.post("abort", viz.token + "x")[0] == 403
        assert robot.aborts == 0
        status, body = viz.post("abort", viz.token)
        assert status == 200 and body == {"ok": True,
                                          "message": "mission/abort: aborting: abort requested"}
        assert robot.aborts == 1
        code, _, err = stop_process(proc)
    assert code == 0, err


@pytest.mark.slow
def test_frames_follow_the_simulated_clock(ros):
    """Under use_sim_time a frame comes every 0.1 s of /clock (rate_hz 10), none before the
    first /clock: with the clock at half real time, 5 frames a wall second (a wall-clock 10 Hz
    would give 20 a simulated second)."""
    from rosgraph_msgs.msg import Clock

    Robot(ros)
    user = ros.node("user")
    markers = ros.subscribe(user, MarkerArray, "visualizer/markers")
    sim = ros.node("sim_clock")
    clock = sim.create_publisher(Clock, "/clock", 10)
    t_ns = [1_000 * 10**9]
    start: list[float] = []  # wall time (monotonic, s) at which the clock starts

    def step() -> None:  # every 10 ms: half the wall time since the start, however late
        if start:
            t_ns[0] = 1_000 * 10**9 + int(0.5e9 * (time.monotonic() - start[0]))
            clock.publish(Clock(clock=Time(nanoseconds=t_ns[0]).to_msg()))

    sim.create_timer(0.01, step)
    args = ["-m", "halo_ros.nodes.visualizer", "--ros-args", "-p", f"config_file:={CONFIG}",
            "-p", "web_port:=0", "-p", "use_sim_time:=true"]
    with node_process(args) as proc:
        viz = Visualizer(proc)
        assert viz.wait(60.0), "".join(viz.lines)
        ros.spin_for(0.5)  # 5 frames at a wall-clock 10 Hz
        assert len(markers) == 0  # no /clock yet: no frame
        start.append(time.monotonic())
        assert ros.spin_until(lambda: len(markers) > 2, 30.0)
        n0, w0, t0 = len(markers), time.monotonic(), t_ns[0]
        ros.spin_until(lambda: t_ns[0] - t0 >= 2 * 10**9, 30.0)
        n, wall, simulated = len(markers) - n0, time.monotonic() - w0, (t_ns[0] - t0) * 1e-9
        stamps = [m.markers[1].header.stamp for m in markers.msgs[n0:]]
        code, _, err = stop_process(proc)
    assert code == 0, err
    assert simulated / wall < 0.7, (simulated, wall)  # the clock ran slower than the wall
    assert n / simulated == pytest.approx(10.0, rel=0.15), (n, simulated, wall)
    span = (stamps[-1].sec - stamps[0].sec) + (stamps[-1].nanosec - stamps[0].nanosec) * 1e-9
    # stamped in simulated time: they span the simulated window (the wall one is twice it)
    assert span == pytest.approx(simulated, abs=0.3), (span, simulated, wall)


def test_a_failing_frame_brings_the_node_down(ros_context):
    """A frame that raises stops the frames, shuts the node's context down (its spin returns)
    and is raised again when the node is destroyed: the process exits non-zero."""
    from rclpy.parameter import Parameter

    from halo_ros.nodes.visualizer import VisualizerNode

    node = VisualizerNode(context=ros_context, parameter_overrides=[
        Parameter("config_file", value=str(CONFIG)), Parameter("web", value=False)])
    try:
        deadline = time.monotonic() + 10.0
        while node.ticks < 2 and time.monotonic() < deadline:
            time.sleep(0.01)  # the frame thread runs on its own
        assert node.ticks >= 2 and node.failure is None

        def broken(now):
            raise ValueError("planted")

        node.view.tick = broken
        while ros_context.ok() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not ros_context.ok() and isinstance(node.failure, ValueError)
    finally:
        with pytest.raises(RuntimeError, match="frames stopped: ValueError"):
            node.destroy_node()


#: Least page updates per second during a run (the node's states arrive at rate_hz, 10).
PAGE_RATE_MIN = 5.0
#: Window over which the page's updates are counted, s.
PAGE_RATE_WINDOW = 3.0
#: Least distance the robot's drawn CoG moves over the window, m (the helper flies a 1 m circle
#: at 0.5 rad/s: a 1.36 m chord in 3 s).
DRAWN_MOVE_MIN = 0.5
#: How far the drawn CoG (the centre of its dot's pixels, back in world metres through the
#: page's transform) may lie from the state's, m (a pixel is about 6 mm).
DRAWN_TOLERANCE = 0.02

#: In the page: the CoG dot's pixels (#03c, fully opaque) on the top view, their centre in
#: world metres, and what the page drew it from (one synchronous read: the state is drawn).
READ_PAGE = """() => {
  const c = document.getElementById("top"), h = window.halo, t = h.top;
  const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
  let n = 0, su = 0, sw = 0;
  for (let i = 0; i < d.length; i += 4) {
    if (d[i] === 0 && d[i + 1] === 51 && d[i + 2] === 204 && d[i + 3] === 255) {
      n += 1; su += (i / 4) % c.width + 0.5; sw += Math.floor(i / 4 / c.width) + 0.5;
    }
  }
  const drawn = n ? [t.cx + (su / n - c.width / 2) / t.s, t.cy - (sw / n - c.height / 2) / t.s]
                  : null;
  return { pixels: n, drawn, cog: h.state.robot.cog, updates: h.updates, seq: h.state.seq,
           renderMs: h.renderMs, failures: h.failures };
}"""


def _drawn_cog(page) -> tuple[dict, float]:
    """The page read (:data:`READ_PAGE`) and the monotonic time of the read."""
    got = page.evaluate(READ_PAGE)
    w = time.monotonic()
    assert got["pixels"] > 30, got  # the CoG dot (5 px radius) is drawn
    assert math.dist(got["drawn"], got["cog"][:2]) < DRAWN_TOLERANCE, got  # where the state says
    return got, w


@pytest.mark.slow  # about 20 s (node and browser start-up); the HTTP test above is its fast twin
@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian's chromium is not installed")
def test_the_page_in_a_headless_browser(ros):
    sync_api = pytest.importorskip("playwright.sync_api")
    robot = Robot(ros, phase="grasp: descend")
    _spin_in_background(ros)
    with _visualizer() as proc:
        viz = Visualizer(proc)
        assert viz.wait(60.0), "".join(viz.lines)
        assert viz.url.startswith("http://127.0.0.1:")  # loopback by default
        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
            requests, foreign = [], []

            def only_the_node(route):  # no internet: anything else is recorded and refused
                url = route.request.url
                requests.append(url)
                if url.startswith(viz.url):
                    route.continue_()
                else:
                    foreign.append(url)
                    route.abort()

            context = browser.new_context()
            context.route("**/*", only_the_node)
            page = context.new_page()
            page.goto(viz.url)
            page.wait_for_function(
                "document.getElementById('phase').textContent === 'grasp: descend'",
                timeout=30000)
            page.wait_for_function("window.halo.state && window.halo.state.robot !== null",
                                   timeout=30000)
            a, w1 = _drawn_cog(page)
            page.wait_for_timeout(1000 * PAGE_RATE_WINDOW)
            b, w2 = _drawn_cog(page)
            rate, node_rate = (b["updates"] - a["updates"]) / (w2 - w1), \
                (b["seq"] - a["seq"]) / (w2 - w1)
            assert rate >= PAGE_RATE_MIN, (rate, node_rate, b["renderMs"])
            moved = math.dist(a["drawn"], b["drawn"])  # the robot moves on the top view
            assert moved > DRAWN_MOVE_MIN, (a, b)
            assert moved == pytest.approx(math.dist(a["cog"][:2], b["cog"][:2]),
                                          abs=2 * DRAWN_TOLERANCE)
            assert b["failures"] == 0 and page.inner_text("#conn") == "live"
            assert page.inner_text("#phase") == "grasp: descend"
            assert page.inner_text("#position").startswith("x ")
            assert foreign == [], foreign  # every asset is the node's
            assert {u[len(viz.url) - 1:] for u in requests} >= {"/", "/style.css", "/app.js",
                                                                "/events"}

            page.click("#cmd-abort")  # read-only: no token
            page.wait_for_function("document.getElementById('result').textContent"
                                   ".startsWith('403')", timeout=15000)
            assert "read-only" in page.inner_text("#result")
            page.fill("#token", viz.token + "x")
            page.click("#cmd-abort")
            page.wait_for_function("document.getElementById('result').textContent"
                                   ".startsWith('403 wrong token')", timeout=15000)
            assert robot.aborts == 0
            # the URL logged at start-up carries the token: the page takes it, hides it (here
            # into the open page, as a hash change; a fresh load takes it the same way)
            page.fill("#token", "")
            page.goto(f"{viz.url}#token={viz.token}")
            page.wait_for_function("location.hash === ''", timeout=5000)
            assert page.input_value("#token") == viz.token
            page.click("#cmd-abort")
            page.wait_for_function("document.getElementById('result').textContent"
                                   ".startsWith('200')", timeout=15000)
            assert page.inner_text("#result") == "200 mission/abort: aborting: abort requested"
            assert robot.aborts == 1
            page.wait_for_function(f"document.getElementById('phase').textContent === "
                                   f"'{ABORT_HOLD}'", timeout=15000)  # the mission aborts
            fresh = context.new_page()
            fresh.goto(f"{viz.url}#token={viz.token}")
            fresh.wait_for_function("location.hash === ''", timeout=5000)
            assert fresh.input_value("#token") == viz.token
            assert foreign == [], foreign
            browser.close()
        print(f"page updates: {rate:.1f} /s over {w2 - w1:.1f} s (node states {node_rate:.1f} "
              f"/s, last render {b['renderMs']:.1f} ms); drawn CoG moved {moved:.2f} m")
        code, _, err = stop_process(proc)
    assert code == 0, err
