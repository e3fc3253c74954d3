"""The live view of the robot as data: markers and transforms from the latest inputs (no ROS).

:class:`LiveInputs` holds the latest value of every topic the ``visualizer`` node listens to
(the node's subscriptions and :class:`LiveTap`, the closed loop's tap, write the same fields).
From it, pure functions of the inputs build

- :func:`scene`: the markers of ``visualizer/markers`` as :class:`MarkerSpec`: links with their
  real length, rotors coloured by thrust fraction (:func:`thrust_colours`) with thrust arrows
  of length ``thrust * arrow_scale``, guard circles, grippers with their magnet state, the CoG,
  the target pose, the target form as a ghost, the object outline, the planned grasp form and
  the path trail;
- :func:`transforms`: ``world -> base_link`` (the odom pose) and ``base_link -> link<i>`` (link
  i's frame: origin at its start joint, x along the link), composing to the model's forward
  kinematics;
- :func:`marker_array_cdr` / :func:`tf_message_cdr`: the visualization_msgs/MarkerArray and
  tf2_msgs/TFMessage the node publishes, as their serialized bytes (one buffer per frame, no
  message objects).

:class:`FrameData` computes what a frame derives from the inputs (kinematics, colours, CoG,
errors) once, for the markers, the transforms and the web page alike.

Frames: ``Frames.world`` (odom header) and ``Frames.base`` (odom child, link 1's frame; the
ring lies in its x-y plane). Lengths m, angles rad, thrust N, colours RGBA in [0, 1].
"""

from __future__ import annotations

import math
import struct
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from halo_ros.core.interface_spec import TOPICS
from halo_ros.core.model import Kinematics, RobotModel
from halo_ros.core.params import param
from halo_ros.core.rotation import quat_normalize, quat_to_matrix, so3_log
from halo_ros.sim.runner import Tap
from halo_ros.tools.cdr import CDR_LE, PAD, STAMP, U32, cdr_string

#: The node's name (its halo.yaml section and its topics' prefix).
NODE = "visualizer"
#: The marker topic and the tracking-error topic.
MARKER_TOPIC = f"{NODE}/markers"
ERROR_TOPIC = f"{NODE}/tracking_error"
#: TF frame of link i (1-based).
LINK_FRAME = "link{}"


@dataclass(frozen=True)
class VisualizerParams:
    """Parameters of the ``visualizer`` node (markers, TF and the live web page)."""

    rate_hz: float = param(10.0, lo=0.5, hi=60.0, unit="Hz",
                           desc="markers, TF and web-page state per second")
    trail_length: int = param(300, lo=2, hi=10000,
                              desc="odom positions kept in the path trail")
    trail_step: float = param(0.02, lo=0.0, hi=1.0, unit="m",
                              desc="least distance between two trail points")
    arrow_scale: float = param(0.02, lo=0.001, hi=1.0, unit="m/N",
                               desc="thrust arrow length per newton")
    history: float = param(30.0, lo=1.0, hi=600.0, unit="s",
                           desc="time span of the web page's plots")
    health_timeout: float = param(5.0, lo=0.1, hi=600.0, unit="s",
                                  desc="a diagnostics status older than this shows as stale")
    tf: bool = param(True, desc="publish world -> base_link -> link<i> on /tf (when tf2_msgs "
                                "is installed)")
    web: bool = param(True, desc="serve the live web page")
    web_host: str = param("127.0.0.1", desc="address the web page listens on (loopback; read "
                                            "docs/live_view.md before binding another)")
    web_port: int = param(8780, lo=0, hi=65535, desc="web page port (0 = a free one, logged; "
                                                    "foxglove_bridge takes 8765)")
    web_token: str = param("", desc="token that unlocks the page's mission buttons ('' = a "
                                    "random one, logged at start-up)")
    service_timeout: float = param(5.0, lo=0.1, hi=60.0, unit="s",
                                   desc="how long a page button waits for the mission's answer")


@dataclass(frozen=True)
class Frames:
    """Frame names: the fixed frame and the base link (link 1)."""

    world: str = "world"
    base: str = "base_link"

    def link(self, i: int) -> str:
        """Frame of link ``i`` (1-based)."""
        return LINK_FRAME.format(i)


class Trail:
    """The last ``length`` positions (m, world), a new one kept when it is at least ``step`` m
    from the previous one. Each point's top view is encoded as JSON once, when added
    (:meth:`xy_json`)."""

    def __init__(self, length: int, step: float) -> None:
        self.points: deque[tuple[float, float, float]] = deque(maxlen=length)
        self.texts: deque[str] = deque(maxlen=length)  # "[x,y]" of each point, mm digits
        self.step2 = step * step
        self._array: np.ndarray | None = None  # of the points as they are

    def add(self, p: Sequence[float]) -> None:
        x, y, z = (float(v) for v in p[:3])
        if self.points:
            lx, ly, lz = self.points[-1]
            if (x - lx) ** 2 + (y - ly) ** 2 + (z - lz) ** 2 < self.step2:
                return
        self.points.append((x, y, z))
        self.texts.append(f"[{json_number(x, 3)},{json_number(y, 3)}]")
        self._array = None

    def array(self) -> np.ndarray:
        """(k, 3) m (read-only)."""
        if self._array is None:
            self._array = np.array(self.points, dtype=float).reshape(-1, 3)
            self._array.setflags(write=False)
        return self._array

    def xy_json(self) -> str:
        """JSON text of the points' (x, y) (k, 2), m rounded to mm."""
        return "[" + ",".join(self.texts) + "]"


def json_number(v: float, digits: int) -> str:
    """JSON text of ``v`` rounded to ``digits`` decimals (null for NaN / inf)."""
    return repr(round(v, digits)) if math.isfinite(v) else "null"  # a float's repr is JSON


@dataclass
class LiveInputs:
    """The latest value of each input (None: not received yet). World-frame quantities are in
    the odom header's frame; ``outline`` and ``grasp`` carry their own frame. A new message
    replaces a value, never changes it in place (:class:`FrameData` keeps what it derives
    from the same objects)."""

    trail: Trail
    position: np.ndarray | None = None   # base_link origin, m, world
    quat: np.ndarray | None = None       # base_link attitude [x, y, z, w], world
    q: np.ndarray | None = None          # measured joints, rad
    thrusts: np.ndarray | None = None    # per rotor, N
    grippers: np.ndarray | None = None   # per gripper 0 off, 1 on, 2 holding
    target: tuple[np.ndarray, np.ndarray] | None = None  # CoG position m, quat xyzw (world)
    target_form: np.ndarray | None = None    # goal joints, rad
    joint_targets: np.ndarray | None = None  # interpolated joints, rad
    outline: tuple[np.ndarray, str, float] | None = None  # (k, 2) m, frame, z m
    form: np.ndarray | None = None       # the planned grasp form, rad
    grasp: tuple[np.ndarray, float, str] | None = None  # CoG position m, heading rad, frame
    phase: str = ""
    health: dict[str, tuple[int, str, float]] = field(default_factory=dict)
    # ^ status name -> (level, message, receipt time s)

    def odom(self, position: Sequence[float], quat: Sequence[float]) -> bool:
        """Take an odom pose; a non-finite one or a quaternion far from unit is dropped."""
        p = np.asarray(position, dtype=float)
        qu = np.asarray(quat, dtype=float)
        n = math.hypot(*qu.tolist())
        if not (math.isfinite(n) and 0.9 < n < 1.1 and all(map(math.isfinite, p.tolist()))):
            return False
        self.position, self.quat = p, qu / n
        self.trail.add(p)
        return True

    def ghost(self) -> np.ndarray | None:
        """The form shown as the ghost: the goal (``target_form``), else the planner's target."""
        return self.target_form if self.target_form is not None else self.joint_targets


@dataclass
class MarkerSpec:
    """One marker: ``kind`` is a visualization_msgs/Marker type name (``LINE_STRIP``,
    ``SPHERE_LIST``, ``SPHERE``, ``CYLINDER``, ``ARROW``, ``TEXT_VIEW_FACING``); ``points``
    (k, 3) m in ``frame``; ``colors`` (k, 4) per point or None; ``position`` / ``orientation``
    (xyzw) the marker pose in ``frame``; ``scale`` as Marker.scale (m)."""

    ns: str
    id: int
    kind: str
    frame: str
    color: tuple[float, float, float, float]
    scale: tuple[float, float, float]
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    colors: np.ndarray | None = None
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    text: str = ""


@dataclass(frozen=True)
class TransformSpec:
    """``child``'s pose in ``parent``: translation m, rotation [x, y, z, w]."""

    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]


#: Thrust colour stops: fraction -> RGB (blue idle, yellow half, red at the limit).
COLOUR_STOPS = ((0.0, (0.1, 0.3, 1.0)), (0.5, (1.0, 0.85, 0.0)), (1.0, (1.0, 0.0, 0.0)))
#: Gripper colours by state (0 off, 1 on, 2 holding), and for an unknown state.
GRIPPER_COLOURS = {0: (0.55, 0.55, 0.55, 1.0), 1: (1.0, 0.55, 0.0, 1.0),
                   2: (0.0, 0.8, 0.2, 1.0)}
UNKNOWN_COLOUR = (0.55, 0.55, 0.55, 0.3)
_STOP_FRACTIONS = np.array([f for f, _ in COLOUR_STOPS])
_STOP_RGB = np.array([rgb for _, rgb in COLOUR_STOPS])


def thrust_fraction(thrusts: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(thrust - lo) / (hi - lo), clipped to [0, 1]."""
    return np.clip((np.asarray(thrusts, dtype=float) - lo) / (hi - lo), 0.0, 1.0)


def thrust_colours(fractions: np.ndarray) -> np.ndarray:
    """RGBA (k, 4) of thrust fractions (k,): linear between :data:`COLOUR_STOPS`, clipped."""
    f = np.clip(np.asarray(fractions, dtype=float).reshape(-1), 0.0, 1.0)
    out = np.ones((len(f), 4))
    for c in range(3):
        out[:, c] = np.interp(f, _STOP_FRACTIONS, _STOP_RGB[:, c])
    return out


def thrust_colour(fraction: float) -> tuple[float, float, float, float]:
    """RGBA of one thrust fraction (:func:`thrust_colours`)."""
    return tuple(float(v) for v in thrust_colours([fraction])[0])


def _xyz(pts2: np.ndarray, z: float = 0.0) -> np.ndarray:
    pts2 = np.asarray(pts2, dtype=float).reshape(-1, 2)
    return np.hstack([pts2, np.full((len(pts2), 1), float(z))])


def placed_form(model: RobotModel, q: np.ndarray, cog_xy: Sequence[float], heading: float,
                kin: Kinematics | None = None) -> np.ndarray:
    """Joints (n+1, 2) m of form ``q`` with its CoG at ``cog_xy`` and base heading ``heading``
    rad (the grasp pose's convention), in that pose's frame (``kin``: ``q``'s, if known)."""
    kin = kin or model.kinematics(q)
    c, s = math.cos(heading), math.sin(heading)
    R = np.array([[c, -s], [s, c]])
    base = np.asarray(cog_xy[:2], dtype=float) - R @ model.cog(q, kin)[:2]
    return base + kin.joints @ R.T


class FrameData:
    """What one frame derives from ``inputs``, each part computed once, when first asked: the
    markers (:func:`scene`), the transforms, the errors and the web page share it. Body frame
    (m) unless said; None where an input is missing. The inputs must not change meanwhile.

    ``memo`` (a dict kept from frame to frame) carries the forms that change only with a new
    message (the ghost, the placed grasp form) to the next frame while their inputs are the
    same objects."""

    def __init__(self, model: RobotModel, inputs: LiveInputs,
                 memo: dict[str, tuple[tuple[Any, ...], Any]] | None = None) -> None:
        self.model, self.inputs = model, inputs
        self.memo = {} if memo is None else memo

    def _kept(self, key: str, sources: tuple[Any, ...], make: Callable[[], Any]) -> Any:
        """``make()``, or the value kept under ``key`` while its ``sources`` are the same
        objects (the inputs are replaced, never changed in place, when a message comes)."""
        kept = self.memo.get(key)
        if kept is not None and all(a is b for a, b in zip(kept[0], sources, strict=True)):
            return kept[1]
        value = make()
        self.memo[key] = (sources, value)
        return value

    @cached_property
    def kin(self) -> Kinematics | None:
        """Forward kinematics of the measured joints."""
        return None if self.inputs.q is None else self.model.kinematics(self.inputs.q)

    @cached_property
    def fraction(self) -> np.ndarray | None:
        """(n,) thrust fraction per rotor; None while the thrusts are unknown."""
        t, p = self.inputs.thrusts, self.model.params
        if t is None or len(t) != self.model.n:
            return None
        return thrust_fraction(t, p.thrust_min, p.thrust_max)

    @cached_property
    def rotor_colours(self) -> np.ndarray:
        """(n, 4) RGBA: by thrust fraction, :data:`UNKNOWN_COLOUR` while it is unknown."""
        if self.fraction is None:
            return np.tile(UNKNOWN_COLOUR, (self.model.n, 1))
        return thrust_colours(self.fraction)

    @cached_property
    def gripper_states(self) -> list[int]:
        """Each gripper's state (0 off, 1 on, 2 holding; -1 unknown)."""
        st, g = self.inputs.grippers, len(self.model.gripper_links)
        return [int(st[k]) if st is not None and k < len(st) else -1 for k in range(g)]

    @cached_property
    def gripper_colours(self) -> np.ndarray:
        """(g, 4) RGBA by :attr:`gripper_states`."""
        return np.array([GRIPPER_COLOURS.get(s, UNKNOWN_COLOUR) for s in self.gripper_states],
                        dtype=float).reshape(-1, 4)

    @cached_property
    def grippers(self) -> np.ndarray | None:
        """(g, 2) gripper points."""
        kin = self.kin
        return None if kin is None else self.model.gripper_points(kin.q, kin)

    @cached_property
    def cog(self) -> np.ndarray | None:
        """(3,) the CoG."""
        kin = self.kin
        return None if kin is None else self.model.cog(kin.q, kin)

    @cached_property
    def ghost_joints(self) -> np.ndarray | None:
        """(n+1, 2) joints of the ghost form (:meth:`LiveInputs.ghost`)."""
        ghost = self.inputs.ghost()
        if ghost is None:
            return None
        return self._kept("ghost", (ghost,), lambda: self.model.kinematics(ghost).joints)

    @cached_property
    def grasp_joints(self) -> np.ndarray | None:
        """(n+1, 2) joints of the planned grasp form placed on the grasp pose (its frame)."""
        form, grasp = self.inputs.form, self.inputs.grasp
        if form is None or grasp is None:
            return None
        gp, heading, _ = grasp
        return self._kept("grasp", (form, grasp),
                          lambda: placed_form(self.model, form, gp, heading))

    @cached_property
    def errors(self) -> tuple[float, float] | None:
        """(CoG position error m, attitude error rad) against ``target_pose``
        (:func:`tracking_errors`)."""
        inp = self.inputs
        if inp.position is None or inp.quat is None or self.cog is None or inp.target is None:
            return None
        tp, tq = inp.target
        R = quat_to_matrix(inp.quat)
        e_pos = float(np.linalg.norm(inp.position + R @ self.cog - tp))
        e_att = float(np.linalg.norm(so3_log(quat_to_matrix(quat_normalize(tq)).T @ R)))
        return e_pos, e_att


def scene(model: RobotModel, inputs: LiveInputs, frames: Frames, arrow_scale: float,
          data: FrameData | None = None) -> list[MarkerSpec]:
    """The markers of the inputs (module doc); a marker whose inputs are missing is left out
    (``data``: the frame's :class:`FrameData`, made here when not given)."""
    p = model.params
    d = data or FrameData(model, inputs)
    out: list[MarkerSpec] = []
    base, world = frames.base, frames.world
    kin = d.kin
    if kin is not None:
        out.append(MarkerSpec("links", 0, "LINE_STRIP", base, (0.15, 0.15, 0.15, 1.0),
                              (0.03, 0.0, 0.0), _xyz(kin.joints)))
        rotors = _xyz(kin.rotors)
        colours = d.rotor_colours
        out.append(MarkerSpec("rotors", 0, "SPHERE_LIST", base, (1.0, 1.0, 1.0, 1.0),
                              (0.08, 0.08, 0.08), rotors, colours))
        if d.fraction is not None:
            tips = rotors + (np.asarray(inputs.thrusts, dtype=float)[:, None] * arrow_scale
                             * model.thrust_directions(kin.q, kin))
            for i in range(model.n):
                out.append(MarkerSpec("thrust", i, "ARROW", base,
                                      tuple(colours[i].tolist()), (0.012, 0.03, 0.03),
                                      np.vstack([rotors[i], tips[i]])))
        dia = 2.0 * p.guard_radius
        for i, c in enumerate(rotors.tolist()):
            out.append(MarkerSpec("guards", i, "CYLINDER", base, (0.4, 0.6, 0.9, 0.3),
                                  (dia, dia, 0.01), position=tuple(c)))
        out.append(MarkerSpec("grippers", 0, "SPHERE_LIST", base, (1.0, 1.0, 1.0, 1.0),
                              (0.06, 0.06, 0.06), _xyz(d.grippers), d.gripper_colours))
        out.append(MarkerSpec("cog", 0, "SPHERE", base, (0.0, 0.2, 0.9, 1.0),
                              (0.07, 0.07, 0.07), position=tuple(d.cog.tolist())))
    if d.ghost_joints is not None:
        out.append(MarkerSpec("target_form", 0, "LINE_STRIP", base, (0.2, 0.8, 1.0, 0.35),
                              (0.02, 0.0, 0.0), _xyz(d.ghost_joints)))
    if inputs.target is not None:
        tp, tq = inputs.target
        x_axis = quat_to_matrix(quat_normalize(tq))[:, 0]
        out.append(MarkerSpec("target", 0, "ARROW", world, (0.1, 0.8, 0.1, 0.9),
                              (0.02, 0.05, 0.06), np.vstack([tp, tp + 0.3 * x_axis])))
        out.append(MarkerSpec("target", 1, "SPHERE", world, (0.1, 0.8, 0.1, 0.9),
                              (0.06, 0.06, 0.06), position=tuple(float(v) for v in tp)))
    if inputs.outline is not None:
        pts, frame, z = inputs.outline
        if len(pts):
            closed = np.vstack([pts, pts[:1]])
            out.append(MarkerSpec("object", 0, "LINE_STRIP", frame, (0.9, 0.1, 0.1, 1.0),
                                  (0.02, 0.0, 0.0), _xyz(closed, z)))
    if d.grasp_joints is not None:
        gp, _, frame = inputs.grasp
        out.append(MarkerSpec("grasp_form", 0, "LINE_STRIP", frame, (1.0, 0.6, 0.0, 0.6),
                              (0.02, 0.0, 0.0), _xyz(d.grasp_joints, float(gp[2]))))
    trail = inputs.trail.array()
    if len(trail) >= 2:
        out.append(MarkerSpec("trail", 0, "LINE_STRIP", world, (0.6, 0.2, 0.8, 0.8),
                              (0.01, 0.0, 0.0), trail))
    if inputs.phase and inputs.position is not None:
        above = inputs.position + np.array([0.0, 0.0, 0.6])
        out.append(MarkerSpec("phase", 0, "TEXT_VIEW_FACING", world, (1.0, 1.0, 1.0, 1.0),
                              (0.0, 0.0, 0.15), position=tuple(float(v) for v in above),
                              text=inputs.phase))
    return out


def _yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return 0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)


def transforms(model: RobotModel, position: np.ndarray | None, quat: np.ndarray | None,
               q: np.ndarray | None, frames: Frames, kin: Kinematics | None = None
               ) -> list[TransformSpec]:
    """``world -> base`` (when the pose is known) and ``base -> link<i>`` for i = 1..n (when
    the joints are known): link i's origin at joint i-1, rotated by its heading about z
    (``kin``: the kinematics of ``q``, if known)."""
    out = []
    if position is not None and quat is not None:
        out.append(TransformSpec(frames.world, frames.base,
                                 tuple(float(v) for v in position[:3]),
                                 tuple(float(v) for v in quat_normalize(quat))))
    if q is not None:
        kin = kin or model.kinematics(q)
        for i, ((x, y), h) in enumerate(zip(kin.joints[:-1].tolist(),
                                            kin.headings[:-1].tolist(), strict=True)):
            out.append(TransformSpec(frames.base, frames.link(i + 1), (x, y, 0.0),
                                     _yaw_quat(h)))
    return out


def cog_world(model: RobotModel, position: np.ndarray, quat: np.ndarray, q: np.ndarray
              ) -> np.ndarray:
    """The CoG (3,) m in world from the base-link pose and the joints."""
    return np.asarray(position, float) + quat_to_matrix(quat) @ model.cog(q)


def tracking_errors(model: RobotModel, inputs: LiveInputs) -> tuple[float, float] | None:
    """(CoG position error m, attitude error rad) against ``target_pose``; None while the pose,
    the joints or the target is missing."""
    return FrameData(model, inputs).errors


#: visualization_msgs/Marker type of each :attr:`MarkerSpec.kind`, and its actions.
MARKER_TYPES = {"ARROW": 0, "CUBE": 1, "SPHERE": 2, "CYLINDER": 3, "LINE_STRIP": 4,
                "LINE_LIST": 5, "SPHERE_LIST": 7, "POINTS": 8, "TEXT_VIEW_FACING": 9}
MARKER_ADD, MARKER_DELETEALL = 0, 3
_I3 = struct.Struct("<3i")
_D10F4 = struct.Struct("<10d4f")
_D7 = struct.Struct("<7d")
_DELETEALL_POSE = struct.pack("<7d3d4fiI?", 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, False)
_LIFETIME_LOCKED = struct.pack("<iI?", 0, 0, True)  # lifetime 0 (forever), frame_locked
_NO_TEXTURE = (  # texture_resource "", texture (stamp 0, frame "", format "", no data), no uv
    b"\x01\x00\x00\x00\x00\x00\x00\x00" + b"\x00" * 8 + b"\x01\x00\x00\x00\x00\x00\x00\x00"
    + b"\x01\x00\x00\x00\x00\x00\x00\x00" + b"\x00" * 8)
_NO_MESH = b"\x01\x00\x00\x00\x00\x00\x00\x00" * 2 + b"\x00" * 4 + b"\x00"
# ^ mesh_resource "", mesh_file (filename "", no data), mesh_use_embedded_materials false


def marker_array_cdr(markers: Sequence[MarkerSpec], sec: int, nanosec: int) -> bytes:
    """The serialized visualization_msgs/MarkerArray (CDR, as ``rclpy.serialization``
    makes it) of a DELETEALL marker then ``markers``, each stamped ``sec`` / ``nanosec``
    (ADD, frame-locked, lifetime 0: forever). Written inline into one buffer: padding to
    a multiple of k bytes from the body's start (4 bytes into the buffer) is
    ``PAD[(4 - len(buf)) % k]``."""
    buf = bytearray(CDR_LE)
    buf += U32.pack(len(markers) + 1)
    buf += _DELETEALL_MARKER
    stamp, pad = STAMP.pack(sec, nanosec), PAD
    for m in markers:
        buf += pad[-len(buf) % 4]
        buf += stamp
        buf += cdr_string(m.frame)
        buf += pad[-len(buf) % 4]
        buf += cdr_string(m.ns)
        buf += pad[-len(buf) % 4]
        buf += _I3.pack(m.id, MARKER_TYPES[m.kind], MARKER_ADD)
        buf += pad[(4 - len(buf)) % 8]
        buf += _D10F4.pack(*m.position, *m.orientation, *m.scale, *m.color)
        buf += _LIFETIME_LOCKED
        buf += pad[-len(buf) % 4]
        _marker_tail(buf, m.points, m.colors, m.text)
    return bytes(buf)


def _marker_tail(buf: bytearray, points: np.ndarray | None, colors: np.ndarray | None,
                 text: str) -> None:
    """A Marker's fields from ``points`` on (``buf`` 4-byte aligned)."""
    n = 0 if points is None else len(points)
    buf += U32.pack(n)
    if n:
        buf += PAD[(4 - len(buf)) % 8]
        buf += np.asarray(points, dtype="<f8").tobytes()
    k = 0 if colors is None else len(colors)
    buf += U32.pack(k)
    if k:
        buf += np.asarray(colors, dtype="<f4").tobytes()
    buf += _NO_TEXTURE
    buf += cdr_string(text)
    buf += PAD[-len(buf) % 4]
    buf += _NO_MESH


def _deleteall_marker() -> bytes:
    """The DELETEALL marker's bytes (every other field at its default) as they follow the
    array's count (body offset 4)."""
    buf = bytearray(CDR_LE + U32.pack(1))
    buf += STAMP.pack(0, 0) + cdr_string("")
    buf += PAD[-len(buf) % 4] + cdr_string("")
    buf += PAD[-len(buf) % 4] + _I3.pack(0, 0, MARKER_DELETEALL)
    buf += PAD[(4 - len(buf)) % 8] + _DELETEALL_POSE
    buf += PAD[-len(buf) % 4]
    _marker_tail(buf, None, None, "")
    return bytes(buf[8:])


_DELETEALL_MARKER = _deleteall_marker()


def tf_message_cdr(tfs: Sequence[TransformSpec], sec: int, nanosec: int) -> bytes:
    """The serialized tf2_msgs/TFMessage (CDR) of ``tfs``, each stamped ``sec`` / ``nanosec``."""
    buf = bytearray(CDR_LE)
    buf += U32.pack(len(tfs))
    stamp = STAMP.pack(sec, nanosec)
    for t in tfs:
        buf += PAD[-len(buf) % 4]
        buf += stamp
        buf += cdr_string(t.parent)
        buf += PAD[-len(buf) % 4]
        buf += cdr_string(t.child)
        buf += PAD[(4 - len(buf)) % 8]
        buf += _D7.pack(*t.translation, *t.rotation)
    return bytes(buf)


class LiveTap(Tap):
    """A closed-loop :class:`~halo_ros.sim.runner.Tap` that writes what the nodes would publish
    into :class:`LiveInputs`, as the visualizer node's subscriptions do (for a lock-step live
    view and its tests). Grasp poses are in ``frames.world``; phases go to ``inputs.phase``."""

    def __init__(self, inputs: LiveInputs, frames: Frames | None = None) -> None:
        self.inputs = inputs
        self.frames = frames or Frames()

    def odom(self, t_ns: int, stamp_ns: int, pos: np.ndarray, quat: np.ndarray,
             lin: np.ndarray, ang: np.ndarray, topic: str = "/odom") -> None:
        if topic == _path("odom"):  # what the robot sees, not the simulator's ground truth
            self.inputs.odom(pos, quat)

    def joints(self, topic: str, t_ns: int, q: np.ndarray, qd: np.ndarray | None = None
               ) -> None:
        key = {_path("joint_states"): "q", _path("target_form"): "target_form",
               _path("joint_targets"): "joint_targets",
               _path("form_optimizer/form"): "form"}.get(topic)
        if key is not None:
            setattr(self.inputs, key, np.array(q, dtype=float))

    def thrusts(self, t_ns: int, thrusts: np.ndarray, wrench: np.ndarray | None) -> None:
        self.inputs.thrusts = np.array(thrusts, dtype=float)

    def pose(self, topic: str, t_ns: int, pos: np.ndarray, quat: np.ndarray,
             stamp_ns: int | None = None) -> None:
        if topic == _path("target_pose"):
            self.inputs.target = (np.array(pos, float), np.array(quat, float))
        elif topic == _path("form_optimizer/grasp_pose"):
            yaw = 2.0 * math.atan2(float(quat[2]), float(quat[3]))
            self.inputs.grasp = (np.array(pos, float), yaw, self.frames.world)

    def polygon(self, t_ns: int, outline: np.ndarray, z: float) -> None:
        self.inputs.outline = (np.asarray(outline, float)[:, :2], self.frames.world, float(z))

    def boolean(self, topic: str, t_ns: int, value: bool) -> None:
        pass

    def string(self, topic: str, t_ns: int, value: str) -> None:
        if topic == _path("mission/phase"):
            self.inputs.phase = value

    def uint8s(self, topic: str, t_ns: int, values: np.ndarray) -> None:
        if topic == _path("grippers/state"):
            self.inputs.grippers = np.array(values, dtype=np.uint8)

    def battery(self, t_ns: int, b: Any) -> None:
        """Not shown (the page shows the robot, not its pack)."""

    def close(self) -> None:
        pass


def _path(name: str) -> str:
    return TOPICS[name].path
