"""`ros2 run halo_ros visualizer`: the robot live in RViz / Foxglove and on a local web page.

Thin wiring of :class:`halo_ros.tools.web_view.LiveView` (markers, transforms and the page's
state are built there, without ROS; see :mod:`halo_ros.tools.live_view`). Every 1 / ``rate_hz``
s (node clock, so ``use_sim_time`` drives it; on a frame thread of its own, so the executor
wakes only for the 1 Hz diagnostics, the parameter services and the page's calls) it
publishes:

- ``visualizer/markers`` (visualization_msgs/MarkerArray, a DELETEALL then the scene, sent as
  the bytes :func:`~halo_ros.tools.live_view.marker_array_cdr` builds): links, rotors coloured
  by thrust fraction with thrust arrows, guard circles, grippers by magnet state, CoG, target
  pose, the target form as a ghost, the object outline, the planned grasp form, the path
  trail and the phase; robot markers in ``base_link``, the rest in ``world``
  (the flight controller's ``base_frame`` / ``world_frame``);
- ``visualizer/tracking_error`` (std_msgs/Float64MultiArray): [CoG position error m, attitude
  error rad] against ``target_pose`` (Foxglove's plot), while both are known;
- ``/tf`` (tf2_msgs/TFMessage): ``world -> base_link -> link<i>``, when tf2_msgs is installed
  (without it, one log line and no TF);
- the web page's state, served by :class:`~halo_ros.tools.web_view.WebServer` on
  ``web_host``:``web_port`` (docs/live_view.md); its buttons call ``mission/start|pause|resume|
  abort`` when the request carries the token logged at start-up (``web_token``).

Subscribes ``odom``, ``joint_states``, ``rotor_thrusts``, ``grippers/state``, ``target_pose``,
``target_form``, ``joint_targets``, ``form_optimizer/object``, ``form_optimizer/form``,
``form_optimizer/grasp_pose``, ``mission/phase`` (keep-last 1) and ``diagnostics`` (keep-last
:data:`DIAGNOSTICS_DEPTH`), on the companion node ``visualizer_inputs`` that no executor spins:
each frame takes the newest sample of each input (its bytes, read by :mod:`halo_ros.tools.cdr`)
and every ``diagnostics`` message, so nothing wakes the process between frames. Publishes
``diagnostics`` (1 Hz: ``visualizer: live view``, with the ticks, TF on/off, the page's URL and
requests and the input samples that did not decode). Parameters:
:class:`halo_ros.tools.live_view.VisualizerParams`.
"""

from __future__ import annotations

import math
import sys
import threading
from typing import Any

import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from std_srvs.srv import Trigger

from halo_ros.core.joints import match_joints
from halo_ros.core.model import RobotModel
from halo_ros.nodes import interfaces as itf
from halo_ros.nodes.common import (
    OK,
    SchemaParams,
    diagnostic_array,
    diagnostic_status,
    flight_frames,
    load_node_config,
    run_node,
)
from halo_ros.tools import cdr
from halo_ros.tools.cdr import CdrError
from halo_ros.tools.live_view import (
    ERROR_TOPIC,
    MARKER_TOPIC,
    NODE,
    Frames,
    VisualizerParams,
    marker_array_cdr,
    tf_message_cdr,
)
from halo_ros.tools.web_view import COMMANDS, CommandGate, LiveView, WebServer

try:  # apt ros-jazzy-tf2-msgs; not among the pip ROS wheels
    from tf2_msgs.msg import TFMessage
except ImportError:  # pragma: no cover - depends on the environment
    TFMessage = None

PARAMS = VisualizerParams
#: ``diagnostics`` samples kept between two frames (all of them are read, every status counts).
DIAGNOSTICS_DEPTH = 100
#: Under ``use_sim_time`` the frame thread looks at the clock every this fraction of a period.
SIM_POLL = 0.25
#: How long stopping waits for the frame thread, s.
FRAME_JOIN = 2.0
#: The TF topic (tf2's, not a row of the interface table: its name is fixed by tf2).
TF_TOPIC = "/tf"


class VisualizerNode(Node):
    """ROS wrapper of :class:`LiveView` (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE, **kwargs)
        cfg = load_node_config(self)
        self.params = SchemaParams(self, PARAMS, cfg)
        p = self.params.value
        self.view = LiveView(RobotModel(cfg.robot), p, Frames(*flight_frames(cfg)))
        self.names = itf.joint_names(cfg.robot.n_links)
        self.frames = self.view.frames
        self.marker_pub = itf.publisher(self, MARKER_TOPIC)
        self.error_pub = itf.publisher(self, ERROR_TOPIC)
        self.diag_pub = itf.publisher(self, "diagnostics")
        self.tf_pub = None
        if p.tf and TFMessage is not None:
            self.tf_pub = self.create_publisher(TFMessage, TF_TOPIC, 100)
        elif p.tf:
            self.get_logger().info("tf2_msgs is not installed: no TF (apt install "
                                   "ros-jazzy-tf2-msgs); the markers are published")
        # Streams arrive at up to 200 Hz and only the latest counts at a frame: the inputs are
        # subscribed by a companion node that no executor spins, and each frame takes what
        # waits (module doc), so nothing wakes the process between frames.
        self.inputs_node = Node(f"{NODE}_inputs", context=self.context,
                                namespace=self.get_namespace(),
                                start_parameter_services=False, enable_rosout=False)
        readers = {"odom": self._on_odom, "joint_states": self._joints("q"),
                   "rotor_thrusts": self._on_thrusts, "grippers/state": self._on_grippers,
                   "target_pose": self._on_target, "target_form": self._joints("target_form"),
                   "joint_targets": self._joints("joint_targets"),
                   "form_optimizer/object": self._on_outline,
                   "form_optimizer/form": self._joints("form"),
                   "form_optimizer/grasp_pose": self._on_grasp, "mission/phase": self._on_phase}
        self._inputs = []  # (subscription, apply, every sample or the newest only)
        for topic, cb in readers.items():
            self._inputs.append((self._input(topic, 1), cb, False))
        self._inputs.append((self._input("diagnostics", DIAGNOSTICS_DEPTH),
                             self._on_diagnostics, True))  # every status counts
        self._buttons = MutuallyExclusiveCallbackGroup()
        self.clients_ = {s: itf.client(self, s, callback_group=self._buttons)
                         for s in COMMANDS.values()}
        self.ticks = 0
        self.undecodable = 0  # input samples whose bytes did not decode
        self.create_timer(1.0, self._publish_diagnostics)
        self.failure: BaseException | None = None  # what stopped the frames, if anything
        self._stop = threading.Event()
        self._frames = threading.Thread(target=self._frame_loop, name="visualizer-frames",
                                        daemon=True)
        self.web: WebServer | None = None
        if p.web:
            gate = CommandGate(p.web_token)
            self.web = WebServer(p.web_host, p.web_port, self.view.state, gate, self._call,
                                 self.view).start()
            self.get_logger().info(f"web page: {self.web.url} (read-only); with the buttons: "
                                   f"{self.web.url}#token={gate.token}")
        self.get_logger().info(f"visualizer ready: {MARKER_TOPIC} at {p.rate_hz:g} Hz, "
                               f"TF {'on' if self.tf_pub is not None else 'off'}")
        self._frames.start()

    def now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def destroy_node(self) -> None:
        """Stop the frames and the web server first (its port is free when the node is gone);
        a failure that stopped the frames is raised here (the process exits non-zero)."""
        self._stop.set()
        if self._frames.is_alive():
            self._frames.join(FRAME_JOIN)
        if self.web is not None:
            self.web.close()
            self.web = None
        self.inputs_node.destroy_node()
        super().destroy_node()
        if self.failure is not None:
            raise RuntimeError(f"visualizer frames stopped: {self.failure!r}") from self.failure

    # ---------------------------------------------------------------- inputs
    def _input(self, topic: str, depth: int) -> Any:
        """A subscription of the inputs node to ``topic``, keep-last ``depth``."""
        t = itf.TOPICS[topic]
        qos = t.sub_qos()
        qos.depth = depth
        return self.inputs_node.create_subscription(t.type, t.spec.name, lambda _m: None, qos)

    def _read_inputs(self) -> None:
        """Take the waiting samples of each input: the newest one's bytes, decoded by its
        reader (:mod:`halo_ros.tools.cdr`, no message objects), or for ``diagnostics`` every
        message. Bytes that do not decode are counted (``undecodable``) and dropped."""
        for sub, apply, every in self._inputs:
            newest = None
            with sub.handle:
                if every:
                    while (taken := sub.handle.take_message(sub.msg_type, False)) is not None:
                        apply(taken[0])
                else:  # keep-last 1: at most one waits
                    taken = sub.handle.take_message(sub.msg_type, True)
                    newest = None if taken is None else taken[0]
            if newest is not None:
                try:
                    apply(newest)
                except CdrError:
                    self.undecodable += 1

    def _on_odom(self, data: bytes) -> None:
        _, _, pos, quat = cdr.read_odometry_pose(data)
        with self.view.lock:
            self.view.inputs.odom(pos, quat)

    def _joints(self, key: str) -> Any:
        def cb(data: bytes) -> None:
            q, _ = match_joints(*cdr.read_joint_state(data), self.names)
            if q is not None:
                with self.view.lock:
                    setattr(self.view.inputs, key, q)
        return cb

    def _on_thrusts(self, data: bytes) -> None:
        t = cdr.read_float64_array(data)
        if np.all(np.isfinite(t)):
            with self.view.lock:
                self.view.inputs.thrusts = t

    def _on_grippers(self, data: bytes) -> None:
        states = cdr.read_uint8_array(data)
        with self.view.lock:
            self.view.inputs.grippers = states

    def _on_target(self, data: bytes) -> None:
        _, pos, quat = cdr.read_pose_stamped(data)
        if np.all(np.isfinite(pos)) and 0.9 < float(np.linalg.norm(quat)) < 1.1:
            with self.view.lock:
                self.view.inputs.target = (pos, quat)

    def _on_outline(self, data: bytes) -> None:
        frame, pts = cdr.read_polygon_stamped(data)
        z = float(np.mean(pts[:, 2])) if len(pts) else 0.0
        if np.all(np.isfinite(pts)) and math.isfinite(z):
            with self.view.lock:
                self.view.inputs.outline = (pts[:, :2], frame or self.frames.world, z)

    def _on_grasp(self, data: bytes) -> None:
        frame, pos, quat = cdr.read_pose_stamped(data)
        yaw = 2.0 * math.atan2(quat[2], quat[3])
        with self.view.lock:
            self.view.inputs.grasp = (pos, yaw, frame or self.frames.world)

    def _on_phase(self, data: bytes) -> None:
        phase = cdr.read_string(data)
        with self.view.lock:
            self.view.inputs.phase = phase

    def _on_diagnostics(self, msg: Any) -> None:
        now = self.now()
        with self.view.lock:
            for st in msg.status:
                level = st.level[0] if isinstance(st.level, bytes) else int(st.level)
                self.view.inputs.health[st.name] = (int(level), st.message, now)

    # ---------------------------------------------------------------- outputs
    def _frame_loop(self) -> None:
        """A frame every 1 / rate_hz s of the node clock, on this thread: it sleeps until the
        next one is due (under ``use_sim_time``, looking at the clock every
        :data:`SIM_POLL` of a period, as the simulated time runs at its own pace), so no
        executor wakes for it. A frame that falls behind skips the missed ones, as a timer."""
        period = round(1e9 / self.params.value.rate_hz)
        sim = bool(self.get_parameter("use_sim_time").value)
        clock, due = self.get_clock(), None
        try:
            while not self._stop.is_set():
                now = clock.now().nanoseconds
                if now == 0:  # use_sim_time before the first /clock
                    self._stop.wait(SIM_POLL * period * 1e-9)
                    continue
                if due is None or now < due - period:  # the start, or the clock went back
                    due = now
                if now >= due:
                    self._tick(now)
                    due = now - (now - due) % period + period  # the next on the grid
                    now = clock.now().nanoseconds
                wait = (due - now) * 1e-9
                self._stop.wait(min(wait, SIM_POLL * period * 1e-9) if sim else wait)
        except Exception as exc:  # noqa: BLE001 - reported, and the node is brought down
            if self._stop.is_set() or not self.context.ok():
                return  # shutting down: a publish after the context went is no failure
            self.failure = exc
            self.get_logger().error(f"frames stopped: {exc!r}")
            self.context.try_shutdown()

    def _tick(self, now: int) -> None:
        """One frame at ``now`` ns of the node clock."""
        self._read_inputs()
        markers, tfs = self.view.tick(now * 1e-9)
        self.ticks += 1
        sec, nanosec = divmod(now, 1_000_000_000)
        self.marker_pub.publish(marker_array_cdr(markers, sec, nanosec))
        if self.view.errors is not None:
            self.error_pub.publish(cdr.float64_array_cdr(self.view.errors))
        if self.tf_pub is not None and tfs:
            self.tf_pub.publish(tf_message_cdr(tfs, sec, nanosec))

    def _call(self, service: str) -> tuple[bool, str]:
        """Call a mission service from the web server's thread; wait for the answer."""
        timeout = self.params.value.service_timeout
        client = self.clients_[service]
        if not client.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f"not available within {timeout:g} s")
        done = threading.Event()
        future = client.call_async(Trigger.Request())
        future.add_done_callback(lambda _f: done.set())
        if not done.wait(timeout):
            future.cancel()
            raise TimeoutError(f"no answer within {timeout:g} s")
        res = future.result()
        self.get_logger().info(f"web page: {service}: {res.message}")
        return bool(res.success), str(res.message)

    def _publish_diagnostics(self) -> None:
        values: dict[str, Any] = {"ticks": self.ticks, "tf": self.tf_pub is not None,
                                  "undecodable": self.undecodable}
        if self.web is not None:
            values.update(url=self.web.url, requests=self.web.requests)
        self.diag_pub.publish(diagnostic_array(self, [
            diagnostic_status(self, OK, "publishing", values, "live view")]))


def main(args: list[str] | None = None) -> None:
    """Entry point."""
    sys.exit(run_node(VisualizerNode, args))


if __name__ == "__main__":
    main()
