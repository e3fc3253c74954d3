"""The demo's mission in simulated time, without DDS, and its bag.

:class:`Lockstep` is the closed loop of :mod:`halo_ros.sim.runner` (the shipped cores around
the simulated world, stepped in lock-step on integer microseconds of simulated time: deterministic
for a seed) flying the ``mission`` section, with a :class:`BagTap` that writes everything the
nodes would publish to a rosbag2 bag through :class:`~halo_ros.tools.bags.BagWriter` (CDR from
rosbags' Jazzy typestore, no rclpy), stamped with simulated time (receive time = header stamp =
simulated s since the start), so the demo's analysis, summary and plots come out the same way.
The bag's topics are the interface table's recordable ones (:func:`bag_topics`) and the
simulator's ``simulator/grasped`` (:data:`SIMULATOR_TOPICS`).

:class:`FlightTap` keeps, instead of a bag, what the flight analysis reads from one (the same
float64 values and nanosecond stamps, the same time origin): its :meth:`FlightTap.flight` is the
:class:`~halo_ros.tools.analysis.FlightData` that ``load_flight`` would make of the bag, so the
demo's figures come out the same without writing or reading a bag (the campaigns' runs).
"""

from __future__ import annotations

import gc
import struct
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from halo_ros.core.config import Config, RobotParams
from halo_ros.core.interface_spec import LATCHED, TOPICS, TopicSpec
from halo_ros.core.joints import joint_names
from halo_ros.core.params import build
from halo_ros.hardware.bridge import BatteryOut, battery_fields
from halo_ros.planning import mission_core as M
from halo_ros.sim.runner import PROTOCOL, ClosedLoop, RunResult
from halo_ros.tools.analysis import TOPICS as ANALYSED_TOPICS
from halo_ros.tools.analysis import FlightData
from halo_ros.tools.bags import BagWriter, QosSpec, jazzy_typestore
from halo_ros.tools.cdr import (
    CDR_LE,
    NS_PER_S,
    CdrLayout,
    Float64ArrayCdr,
    JointStateCdr,
    WrenchStampedCdr,
    string_values,
)

#: The lock-step's default wire protocol (see :mod:`halo_ros.sim.runner`).
LOCKSTEP_PROTOCOL = PROTOCOL
#: The simulator node's topics the lock-step bag carries too: (name, type, QoS offered).
SIMULATOR_TOPICS = (("/simulator/grasped", "std_msgs/msg/Bool",
                     QosSpec(durability="transient_local", depth=1)),)
#: How a lock-step run went (:class:`halo_ros.sim.runner.RunResult`).
LockstepResult = RunResult


# ------------------------------------------------------------------------------ bag
def offered_qos(topic: TopicSpec) -> QosSpec:
    """The QoS recorded as offered for ``topic``: reliable; latched ones transient-local with
    depth 1."""
    if topic.kind == LATCHED:
        return QosSpec(durability="transient_local", depth=1)
    return QosSpec()


def bag_topics(topics: dict[str, TopicSpec] | None = None) -> tuple[tuple[str, str, QosSpec], ...]:
    """The lock-step bag's topics: (absolute name, type, QoS offered) of every recordable topic
    of the interface table."""
    table = TOPICS if topics is None else topics
    return tuple((t.path, t.type, offered_qos(t)) for t in table.values() if t.record)


_ZERO_COV = bytes(36 * 8)  # a zero 6 x 6 covariance (the doubles follow 8-aligned)
_TWIST = struct.Struct("<6d")
_UINT8S_HEAD = struct.Struct("<3I")  # UInt8MultiArray: dims 0, data_offset 0, data length
_POSE = "#PoseStamped"  # the layout key of every PoseStamped (in world)


class BagTap:
    """Serialises the run's messages (rosbags typestore CDR) into a bag, stamped with simulated
    time (header stamp = receive time). The per-cycle messages (odom, joints, thrusts, wrench)
    are packed with precompiled structs of their CDR layout on little-endian machines (the
    same bytes as the typestore's serialiser, checked by the tests). Messages reach the bag in
    batches of :attr:`BATCH` (in order; :meth:`flush`, :meth:`close` write the rest)."""

    #: messages serialised before they are handed to the bag writer at once
    BATCH = 512

    def __init__(self, path: Path | None, n: int, world_frame: str = "world",
                 base_frame: str = "base_link",
                 sink: Callable[[str, int, Any], None] | None = None) -> None:
        # no fsync per chunk: a simulated run's bag is whole once closed (the same bytes)
        self.writer = None if path is None else BagWriter(path, fsync=False)
        self.sink = sink  # without a bag: (topic, t_ns, typestore message) of every message
        self.store = jazzy_typestore()
        topics = (*bag_topics(), *SIMULATOR_TOPICS)
        if self.writer is not None:
            for name, msgtype, qos in topics:
                self.writer.add_topic(name, msgtype, (qos,))
        T = self.store.types
        self.T = T
        self.names = joint_names(n)
        self.world, self.base = world_frame, base_frame
        self._layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
        self._types = {name: msgtype for name, msgtype, _ in topics}
        self._serializers: dict[str, tuple[Callable, Callable]] = {}
        # the struct layouts are little-endian; without a bag the messages are built
        self.fast = sys.byteorder == "little" and self.writer is not None
        self._layouts: dict[str, tuple[struct.Struct, tuple]] = {}
        # the messages the nodes publish as bytes, through the same writers
        self._joints_cdr = JointStateCdr(self.names)
        self._wrench_cdr = WrenchStampedCdr(base_frame)   # every WrenchStamped: in base_link
        self._thrusts_cdr: dict[int, Float64ArrayCdr] = {}   # no dims, offset 0; by count
        self._pending: list[tuple[str, int, bytes]] = []  # serialised, not yet in the bag

    def _put(self, topic: str, t_ns: int, data: bytes) -> None:
        """Queue one serialised message for the bag (written every :attr:`BATCH`)."""
        pending = self._pending
        pending.append((topic, t_ns, data))
        if len(pending) >= self.BATCH:
            self.flush()

    def flush(self) -> None:
        """Hand the queued messages to the bag writer."""
        if self._pending and self.writer is not None:
            batch, self._pending = self._pending, []
            self.writer.write_many(batch)

    def _header(self, t_ns: int, frame: str = "") -> Any:
        T = self.T
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
            sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000), frame_id=frame)

    def _write(self, topic: str, t_ns: int, msg: Any) -> None:
        if self.writer is None:
            if self.sink is not None:
                self.sink(topic, t_ns, msg)
            return
        self._put(topic, t_ns, self._cdr(topic, msg))

    def _cdr(self, topic: str, msg: Any) -> bytearray:
        """CDR bytes of ``msg``, as ``typestore.serialize_cdr`` makes them (4-byte encapsulation
        header, then the body in the machine's byte order), with the topic's size and serialize
        functions looked up once."""
        fns = self._serializers.get(topic)
        little = sys.byteorder == "little"
        if fns is None:
            md = self.store.get_msgdef(self._types[topic])
            fns = md.getsize_cdr, (md.serialize_cdr_le if little else md.serialize_cdr_be)
            self._serializers[topic] = fns
        size = 4 + fns[0](0, msg, self.store)
        raw = bytearray(size)
        raw[1] = 1 if little else 0
        end = fns[1](memoryview(raw)[4:], 0, msg, self.store)
        if end + 4 != size:
            raise RuntimeError(f"{topic}: CDR size {end + 4} != {size}")
        return raw

    def _pose(self, p: np.ndarray, q: np.ndarray) -> Any:
        T = self.T
        return T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
            orientation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]),
                                                          z=float(q[2]), w=float(q[3])))

    def _vec(self, v: np.ndarray) -> Any:
        return self.T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def _layout_of(self, topic: str) -> tuple[struct.Struct, tuple]:
        """(struct, constant values) of ``topic``'s CDR body (``/odom`` or :data:`_POSE`)."""
        got = self._layouts.get(topic)
        if got is not None:
            return got
        L = CdrLayout().i32().u32()  # header stamp: sec, nanosec
        if topic == "/odom":  # up to the pose (the covariances and the twist follow)
            L.string(self.world).string(self.base).f64(7)
            consts: tuple = (*string_values(self.world), *string_values(self.base))
        else:  # _POSE: PoseStamped in world
            L.string(self.world).f64(7)
            consts = string_values(self.world)
        got = self._layouts[topic] = (L.struct(), consts)
        return got

    def odom(self, t_ns: int, stamp_ns: int, pos: np.ndarray, quat: np.ndarray,
             lin: np.ndarray, ang: np.ndarray, topic: str = "/odom") -> None:
        """An Odometry ``world`` -> ``base_link`` on ``topic`` (``/odom``, or the simulator's
        ground truth)."""
        if self.fast:  # header, frames and pose; zero covariance; twist; zero covariance
            st, consts = self._layout_of("/odom")
            self._put(topic, t_ns, b"".join((
                CDR_LE, st.pack(stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000, *consts,
                                 *_values(pos), *_values(quat)),
                _ZERO_COV, _TWIST.pack(*_values(lin), *_values(ang)), _ZERO_COV)))
            return
        T = self.T
        cov = np.zeros(36)
        msg = T["nav_msgs/msg/Odometry"](
            header=self._header(stamp_ns, self.world), child_frame_id=self.base,
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=self._pose(pos, quat),
                                                           covariance=cov),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](linear=self._vec(lin),
                                                   angular=self._vec(ang)),
                covariance=cov))
        self._write(topic, t_ns, msg)

    def joints(self, topic: str, t_ns: int, q: np.ndarray, qd: np.ndarray | None = None
               ) -> None:
        pos = _floats(q)
        vel = None if qd is None else _floats(qd)
        n = len(self.names)
        if self.fast and len(pos) == n and (vel is None or len(vel) in (0, n)):
            sec, nanosec = divmod(t_ns, NS_PER_S)
            self._put(topic, t_ns, self._joints_cdr.pack(sec, nanosec, pos, vel or None))
            return
        msg = self.T["sensor_msgs/msg/JointState"](
            header=self._header(t_ns), name=self.names, position=np.asarray(q, float),
            velocity=np.asarray(qd if qd is not None else [], float), effort=np.zeros(0))
        self._write(topic, t_ns, msg)

    def pose(self, topic: str, t_ns: int, pos: np.ndarray, quat: np.ndarray,
             stamp_ns: int | None = None) -> None:
        if self.fast:
            st, consts = self._layout_of(_POSE)
            stamp = t_ns if stamp_ns is None else stamp_ns
            p, q = _values(pos), _values(quat)
            self._put(topic, t_ns, CDR_LE + st.pack(
                stamp // 1_000_000_000, stamp % 1_000_000_000, *consts, *p[:3], *q[:4]))
            return
        msg = self.T["geometry_msgs/msg/PoseStamped"](
            header=self._header(t_ns if stamp_ns is None else stamp_ns, self.world),
            pose=self._pose(pos, quat))
        self._write(topic, t_ns, msg)

    def thrusts(self, t_ns: int, thrusts: np.ndarray, wrench: np.ndarray | None) -> None:
        if self.fast:
            u = _floats(thrusts)
            writer = self._thrusts_cdr.get(len(u))
            if writer is None:
                writer = self._thrusts_cdr[len(u)] = Float64ArrayCdr((), len(u))
            self._put("/rotor_thrusts", t_ns, writer.pack(u))
            if wrench is not None:
                self.wrench("/wrench_cmd", t_ns, wrench)
            return
        T = self.T
        self._write("/rotor_thrusts", t_ns, T["std_msgs/msg/Float64MultiArray"](
            layout=self._layout, data=np.asarray(thrusts, float)))
        if wrench is not None:
            self._write("/wrench_cmd", t_ns, T["geometry_msgs/msg/WrenchStamped"](
                header=self._header(t_ns, self.base), wrench=T["geometry_msgs/msg/Wrench"](
                    force=self._vec(wrench[:3]), torque=self._vec(wrench[3:]))))

    def wrench(self, topic: str, t_ns: int, wrench: np.ndarray) -> None:
        """A WrenchStamped in ``base_link`` ([f N, tau N m])."""
        if self.fast:
            sec, nanosec = divmod(t_ns, NS_PER_S)
            self._put(topic, t_ns, self._wrench_cdr.pack(sec, nanosec, _floats(wrench)[:6]))
            return
        w = np.asarray(wrench, float)
        self._write(topic, t_ns, self.T["geometry_msgs/msg/WrenchStamped"](
            header=self._header(t_ns, self.base), wrench=self.T["geometry_msgs/msg/Wrench"](
                force=self._vec(w[:3]), torque=self._vec(w[3:6]))))

    def polygon(self, t_ns: int, outline: np.ndarray, z: float) -> None:
        T = self.T
        pts = [T["geometry_msgs/msg/Point32"](x=float(x), y=float(y), z=float(z))
               for x, y in np.asarray(outline)[:, :2]]
        self._write("/form_optimizer/object", t_ns, T["geometry_msgs/msg/PolygonStamped"](
            header=self._header(t_ns, self.world), polygon=T["geometry_msgs/msg/Polygon"](
                points=pts)))

    def boolean(self, topic: str, t_ns: int, value: bool) -> None:
        self._write(topic, t_ns, self.T["std_msgs/msg/Bool"](data=bool(value)))

    def string(self, topic: str, t_ns: int, value: str) -> None:
        self._write(topic, t_ns, self.T["std_msgs/msg/String"](data=str(value)))

    def uint8s(self, topic: str, t_ns: int, values: np.ndarray) -> None:
        if self.fast:  # layout (no dims, offset 0), then the bytes
            data = np.asarray(values, dtype=np.uint8).reshape(-1).tobytes()
            self._put(topic, t_ns, CDR_LE + _UINT8S_HEAD.pack(0, 0, len(data)) + data)
            return
        self._write(topic, t_ns, self.T["std_msgs/msg/UInt8MultiArray"](
            layout=self._layout, data=np.asarray(values, dtype=np.uint8)))

    def battery(self, t_ns: int, b: BatteryOut) -> None:
        """``battery`` as the bridge node publishes it (header stamp = receipt)."""
        none = np.zeros(0, dtype=np.float32)  # (the typestore's float32[]: arrays)
        fields = {**battery_fields(b), "cell_voltage": none, "cell_temperature": none}
        self._write(_TOPIC["battery"], t_ns, self.T["sensor_msgs/msg/BatteryState"](
            header=self._header(t_ns), **fields))

    def close(self) -> None:
        if self.writer is not None:
            self.flush()
            self.writer.close()


_TOPIC = {name: TOPICS[name].path for name in ("odom", "target_pose", "joint_states",
                                               "mission/phase", "flight_controller/armed",
                                               "form_optimizer/object", "battery")}


#: The analysed topics as the bag names them (absolute) -> as FlightData.series keys them.
_ANALYSED = {"/" + t.lstrip("/"): t for t in ANALYSED_TOPICS}
_ODOM, _JOINT_STATES = _TOPIC["odom"], _TOPIC["joint_states"]
_F64 = np.dtype(float)


def _floats(x: np.ndarray | list[float]) -> list[float]:
    """A vector (any shape, flattened) as a list of Python floats."""
    if type(x) is np.ndarray and x.dtype is _F64 and x.ndim == 1:
        return x.tolist()
    return np.asarray(x, dtype=float).reshape(-1).tolist()


def _values(x: np.ndarray | list[float]) -> tuple[float, ...]:
    """A vector (any shape, flattened) as a tuple of Python floats (a tuple of floats is left
    alone by the garbage collector: a run's worth of them costs no collection time)."""
    if type(x) is np.ndarray and x.dtype is _F64 and x.ndim == 1:
        return tuple(x.tolist())
    return tuple(np.asarray(x, dtype=float).reshape(-1).tolist())


class _Series(Mapping):
    """:attr:`FlightData.series` of a :class:`FlightTap`: each analysed topic's messages,
    (s since the first message, typestore message) as ``load_flight`` deserialises them, built
    on first access of the topic."""

    def __init__(self, tap: FlightTap, t0: int) -> None:
        self._tap, self._t0 = tap, t0
        self._built: dict[str, list] = {}

    def __getitem__(self, key: str) -> list:
        if key not in self._built:
            if key not in ANALYSED_TOPICS:
                raise KeyError(key)
            out: list = []
            t0 = self._t0

            def sink(topic: str, t_ns: int, msg: Any) -> None:
                if _ANALYSED.get(topic) == key:
                    out.append(((t_ns - t0) * 1e-9, msg))

            builder = BagTap(None, self._tap.robot.n_links, self._tap.world, self._tap.base,
                             sink=sink)
            for name, args in self._tap.calls.get(key, ()):
                getattr(builder, name)(*args)
            self._built[key] = out
        return self._built[key]

    def __iter__(self):
        return iter(ANALYSED_TOPICS)

    def __len__(self) -> int:
        return len(ANALYSED_TOPICS)


class FlightTap:
    """The analysed part of the bag, in memory (module docstring): odom pose, measured joints,
    ``target_pose``, rotor thrusts, armed state and phase marks as arrays, with receive stamps
    in ns, and every analysed topic's messages for :attr:`FlightData.series`; the time origin
    and end are the first and last message of every topic the bag would hold."""

    def __init__(self, robot: RobotParams, world_frame: str = "world",
                 base_frame: str = "base_link") -> None:
        self.robot = robot
        self.world, self.base = world_frame, base_frame
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        self.odom_ns: list[int] = []
        self.odom_pose: list[tuple[float, ...]] = []  # x, y, z, qx, qy, qz, qw
        self.joint_ns: list[int] = []
        self.joint_q: list[tuple[float, ...]] = []
        self.target_ns: list[int] = []
        self.target_pose: list[tuple[float, ...]] = []
        self.thrust_ns: list[int] = []
        self.thrust_u: list[tuple[float, ...]] = []
        self.armed_ns: list[int] = []
        self.armed: list[bool] = []
        self.marks: list[tuple[int, str]] = []
        #: series key -> the tap calls (method, arguments) of its messages
        self.calls: dict[str, list[tuple[str, tuple]]] = {}

    def _at(self, t_ns: int) -> None:
        if self.first_ns is None or t_ns < self.first_ns:
            self.first_ns = t_ns
        if self.last_ns is None or t_ns > self.last_ns:
            self.last_ns = t_ns

    def _keep(self, topic: str, name: str, args: tuple) -> None:
        key = _ANALYSED.get(topic)
        if key is not None:
            self.calls.setdefault(key, []).append((name, args))

    def odom(self, t_ns: int, stamp_ns: int, pos: np.ndarray, quat: np.ndarray,
             lin: np.ndarray, ang: np.ndarray, topic: str = "/odom") -> None:
        self._at(t_ns)
        pos, quat = _values(pos), _values(quat)
        self._keep(topic, "odom", (t_ns, stamp_ns, pos, quat, _values(lin), _values(ang),
                                   topic))
        if topic == _ODOM:
            self.odom_ns.append(t_ns)
            self.odom_pose.append(pos + quat)

    def joints(self, topic: str, t_ns: int, q: np.ndarray, qd: np.ndarray | None = None
               ) -> None:
        self._at(t_ns)
        q = _values(q)
        self._keep(topic, "joints", (topic, t_ns, q, None if qd is None else _values(qd)))
        if topic == _JOINT_STATES:
            self.joint_ns.append(t_ns)
            self.joint_q.append(q)

    def pose(self, topic: str, t_ns: int, pos: np.ndarray, quat: np.ndarray,
             stamp_ns: int | None = None) -> None:
        self._at(t_ns)
        pos, quat = _values(pos), _values(quat)
        self._keep(topic, "pose", (topic, t_ns, pos, quat, stamp_ns))
        if topic == _TOPIC["target_pose"]:
            self.target_ns.append(t_ns)
            self.target_pose.append(pos[:3] + quat[:4])

    def thrusts(self, t_ns: int, thrusts: np.ndarray, wrench: np.ndarray | None) -> None:
        self._at(t_ns)
        u = _values(thrusts)
        w = None if wrench is None else _values(wrench)
        args = (t_ns, u, w)
        self._keep("/rotor_thrusts", "thrusts", args)
        self._keep("/wrench_cmd", "thrusts", args)
        self.thrust_ns.append(t_ns)
        self.thrust_u.append(u)

    def wrench(self, topic: str, t_ns: int, wrench: np.ndarray) -> None:
        self._at(t_ns)
        self._keep(topic, "wrench", (topic, t_ns, np.array(wrench, float)))

    def polygon(self, t_ns: int, outline: np.ndarray, z: float) -> None:
        self._at(t_ns)
        self._keep(_TOPIC["form_optimizer/object"], "polygon",
                   (t_ns, np.array(outline, float), float(z)))

    def boolean(self, topic: str, t_ns: int, value: bool) -> None:
        self._at(t_ns)
        self._keep(topic, "boolean", (topic, t_ns, bool(value)))
        if topic == _TOPIC["flight_controller/armed"]:
            self.armed_ns.append(t_ns)
            self.armed.append(bool(value))

    def string(self, topic: str, t_ns: int, value: str) -> None:
        self._at(t_ns)
        self._keep(topic, "string", (topic, t_ns, str(value)))
        if topic == _TOPIC["mission/phase"]:
            self.marks.append((t_ns, str(value)))

    def uint8s(self, topic: str, t_ns: int, values: np.ndarray) -> None:
        self._at(t_ns)
        self._keep(topic, "uint8s", (topic, t_ns, np.array(values, dtype=np.uint8)))

    def battery(self, t_ns: int, b: BatteryOut) -> None:
        """Not analysed (the figures do not read ``battery``)."""

    def close(self) -> None:
        pass

    def flight(self, source: str = "") -> FlightData:
        """The :class:`FlightData` ``load_flight`` makes of the bag of the same run."""
        t0 = self.first_ns or 0
        n = self.robot.n_links

        def rel(ns: list[int]) -> list[float]:
            return [(t - t0) * 1e-9 for t in ns]

        odom = np.asarray(self.odom_pose, float).reshape(-1, 7)
        target = np.asarray(self.target_pose, float).reshape(-1, 7)
        thr = [(t, u) for t, u in zip(self.thrust_ns, self.thrust_u, strict=True) if len(u) == n]
        joints = [(t, q[:n]) for t, q in zip(self.joint_ns, self.joint_q, strict=True)
                  if len(q) >= n]
        return FlightData(
            robot=self.robot, odom_t=rel(self.odom_ns), base_pos=odom[:, :3],
            base_quat=odom[:, 3:], joint_t=rel([t for t, _ in joints]),
            q=[q for _, q in joints], target_t=rel(self.target_ns),
            target_pos=target[:, :3], target_quat=target[:, 3:],
            thrust_t=rel([t for t, _ in thr]), thrusts=[u for _, u in thr],
            armed_t=rel(self.armed_ns), armed=self.armed,
            phase_marks=[((t - t0) * 1e-9, name) for t, name in self.marks],
            end_t=((self.last_ns or 0) - t0) * 1e-9, source=source,
            series=_Series(self, t0))


class TeeTap:
    """Every message to each of ``taps`` in turn (a bag and a :class:`FlightTap`)."""

    def __init__(self, *taps: Any) -> None:
        self.taps = taps

    def __getattr__(self, name: str) -> Callable[..., None]:
        fns = [getattr(t, name) for t in self.taps]
        if len(fns) == 2:
            first, second = fns

            def call(*args: Any, **kwargs: Any) -> None:
                first(*args, **kwargs)
                second(*args, **kwargs)
        else:
            def call(*args: Any, **kwargs: Any) -> None:
                for fn in fns:
                    fn(*args, **kwargs)

        setattr(self, name, call)  # looked up once per method
        return call


class Lockstep(ClosedLoop):
    """The demo's mission on the shipped cores in simulated time (see the module docstring).

    ``mission``: the mission's parameters (default: the ``mission`` section); ``bag``: folder to
    write (None = no bag); ``sim_values`` override the ``simulator`` section (``{"seed": 3}``);
    ``out`` gets the progress lines; ``protocol``: the boards' wire protocol, ``"serial"`` or
    ``"mavlink"`` (None = ``simulator.transport``); ``servos``: ``"halo_board"`` or
    ``"dynamixel"`` (None = ``simulator.servo_bus``; see :class:`ClosedLoop`); ``tap``: where
    the messages also go (a :class:`FlightTap`; None = only to the bag, if any). :meth:`run`
    flies it.
    """

    def __init__(self, config: Config, mission: M.MissionParams | None = None,
                 bag: Path | None = None, sim_values: dict[str, Any] | None = None,
                 out: Callable[[str], None] | None = None,
                 protocol: str | None = LOCKSTEP_PROTOCOL, servos: str | None = None,
                 tap: Any = None) -> None:
        mp = mission or build(M.MissionParams, config.node_params("mission"), "mission")
        super().__init__(config, mp, sim_values=sim_values, out=out, protocol=protocol,
                         servos=servos)
        self.bag = None if bag is None else BagTap(bag, self.n, self.sim.world_frame,
                                                   self.sim.base_frame)
        if isinstance(tap, FlightTap):  # its messages name the bag's frames
            tap.world, tap.base = self.sim.world_frame, self.sim.base_frame
        self.tap = self.bag if tap is None else tap if self.bag is None else TeeTap(self.bag, tap)

    def run(self, *args: Any, **kwargs: Any) -> RunResult:
        """:meth:`ClosedLoop.run <halo_ros.sim.runner.ClosedLoop.run>`, with every object that
        exists before the run (modules, the cores, the typestore) moved out of the garbage
        collector's sight for its duration: the collections the run triggers then scan only
        what the run itself made (the same run, less collection time)."""
        gc.collect()
        gc.freeze()
        try:
            return super().run(*args, **kwargs)
        finally:
            gc.unfreeze()
