"""The public interface for the nodes: the table's rclpy types, QoS profiles and converters.

The table itself (names, type names, QoS kinds, roles) is
:mod:`halo_ros.core.interface_spec`, free of rclpy; this module resolves each type name to its
message class and each QoS kind to a ``QoSProfile``. Every node creates its publishers,
subscriptions, services and clients through it (:func:`publisher`, :func:`subscription`,
:func:`service`, :func:`client`), so a name, a type or a QoS is written once; the interface table of
docs/interfaces.md is generated from :data:`TOPICS` and :data:`SERVICES`
(``python -m halo_ros.tools.docgen``) and a test keeps the two equal.

QoS rules (see the spec module): streams are published reliable and subscribed best-effort (the
bridge keeps only the newest rotor_thrusts: after a stall, older setpoints are stale and must not
be replayed to the motors as fresh); commands are reliable both ways (joint_targets depth 50: the
bridge walks every target in order); latched state is reliable, transient-local, depth 1.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from geometry_msgs.msg import Point32, PolygonStamped, PoseStamped
from nav_msgs.msg import Odometry
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

from halo_ros.core import interface_spec as spec
from halo_ros.core.interface_spec import (  # noqa: F401 - re-exported
    COMMAND,
    LATCHED,
    STREAM,
    STREAM_HISTORY,
    QosRule,
    ServiceSpec,
    TopicSpec,
    markdown_table,
)
from halo_ros.core.joints import joint_names, match_joints  # noqa: F401 - re-exported
from halo_ros.tools.cdr import VIEWS, CdrError


def _profile(rule: QosRule) -> QoSProfile:
    return QoSProfile(
        depth=rule.depth,
        reliability=(ReliabilityPolicy.RELIABLE if rule.reliability == "reliable"
                     else ReliabilityPolicy.BEST_EFFORT),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if rule.durability == "transient_local"
                    else DurabilityPolicy.VOLATILE))


#: QoS of a private latched topic (``simulator/grasped``); public ones take theirs from the table.
LATCHED_QOS = _profile(spec.PUBLISHER_QOS[LATCHED])


def ros_type(type_name: str) -> type:
    """The Python class of ``pkg/msg/Name`` or ``pkg/srv/Name``."""
    pkg, sub, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.{sub}"), name)


@dataclass(frozen=True)
class Topic:
    """One topic of the public interface with its rclpy type."""

    spec: TopicSpec
    type: type

    def __getattr__(self, name: str) -> Any:  # name, kind, source, sink, meaning, depth ...
        return getattr(self.spec, name)

    @property
    def type_name(self) -> str:
        """``pkg/Msg`` as in the docs (``sensor_msgs/JointState``)."""
        return self.spec.type_name

    def pub_qos(self) -> QoSProfile:
        """QoS of a publisher of this topic."""
        return _profile(self.spec.offered())

    def sub_qos(self) -> QoSProfile:
        """QoS of a subscription to this topic."""
        return _profile(self.spec.requested())


@dataclass(frozen=True)
class Service:
    """One service of the public interface with its rclpy type."""

    spec: ServiceSpec
    type: type

    def __getattr__(self, name: str) -> Any:
        return getattr(self.spec, name)

    @property
    def type_name(self) -> str:
        """``pkg/Srv`` as in the docs (``std_srvs/Trigger``)."""
        return self.spec.type_name

    def qos(self) -> QoSProfile:
        """QoS of the server and its clients: reliable, keep-last ``depth`` (requests beyond
        the depth in flight at once would be dropped unanswered)."""
        return QoSProfile(depth=self.spec.depth, reliability=ReliabilityPolicy.RELIABLE)


#: Every public topic, by name.
TOPICS: dict[str, Topic] = {n: Topic(t, ros_type(t.type)) for n, t in spec.TOPICS.items()}
#: Every public service, by name.
SERVICES: dict[str, Service] = {n: Service(s, ros_type(s.type))
                                for n, s in spec.SERVICES.items()}


def publisher(node: Any, name: str, **kw: Any) -> Any:
    """A publisher of the public topic ``name`` with its type and QoS."""
    t = TOPICS[name]
    return node.create_publisher(t.type, t.spec.name, t.pub_qos(), **kw)


def subscription(node: Any, name: str, callback: Callable[[Any], None], **kw: Any) -> Any:
    """A subscription to the public topic ``name`` with its type and QoS.

    A type with a view reader (:data:`halo_ros.tools.cdr.VIEWS`: Odometry, Imu, JointState,
    Float64MultiArray, the 100-400 Hz inputs) is taken raw and ``callback`` gets the view: the
    message's field names and nesting, arrays as tuples or lists of float, decoded in one pass
    instead of rclpy's conversion (several times the cost). Bytes that do not decode are
    dropped with a throttled warning."""
    t = TOPICS[name]
    read = VIEWS.get(t.spec.type)
    if read is None:
        return node.create_subscription(t.type, t.spec.name, callback, t.sub_qos(), **kw)
    logger = node.get_logger()

    def on_bytes(data: bytes) -> None:
        try:
            msg = read(data)
        except CdrError as exc:
            logger.warning(f"{name}: dropped a message that does not decode ({exc})",
                           throttle_duration_sec=5.0)
            return
        callback(msg)

    return node.create_subscription(t.type, t.spec.name, on_bytes, t.sub_qos(), raw=True, **kw)


def service(node: Any, name: str, callback: Callable[[Any, Any], Any], **kw: Any) -> Any:
    """A server of the public service ``name`` with its QoS."""
    s = SERVICES[name]
    return node.create_service(s.type, name, callback, qos_profile=s.qos(), **kw)


def client(node: Any, name: str, **kw: Any) -> Any:
    """A client of the public service ``name`` with its QoS."""
    s = SERVICES[name]
    return node.create_client(s.type, name, qos_profile=s.qos(), **kw)


# ------------------------------------------------------------------------- converters
def joint_vector(msg: JointState, names: Sequence[str]) -> tuple[np.ndarray | None, str]:
    """Positions (rad) in ``names`` order from a JointState, or (None, reason): the one rule set
    of :func:`halo_ros.core.joints.match_joints` (by name, order free, each joint once, finite)."""
    return match_joints(msg.name, msg.position, names)


def joint_state(names: Sequence[str], q: Sequence[float], stamp: Any,
                velocity: Sequence[float] | None = None) -> JointState:
    """A JointState of ``q`` (rad) named ``names``, stamped ``stamp``."""
    msg = JointState()
    msg.header.stamp = stamp
    msg.name = list(names)
    msg.position = [float(v) for v in q]
    if velocity is not None:
        msg.velocity = [float(v) for v in velocity]
    return msg


def odometry(stamp: Any, frame: str, child: str, position: Sequence[float],
             quat: Sequence[float], linear: Sequence[float], angular: Sequence[float],
             pose_var: Sequence[float], twist_var: Sequence[float]) -> Odometry:
    """An Odometry: pose of ``child`` in ``frame`` (m, quaternion x y z w), twist in ``child``
    axes (m/s, rad/s), covariance diagonals ``pose_var`` / ``twist_var`` (6 variances each)."""
    msg = Odometry()
    msg.header.stamp = stamp
    msg.header.frame_id = frame
    msg.child_frame_id = child
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    p.x, p.y, p.z = (float(x) for x in position)
    q.x, q.y, q.z, q.w = (float(x) for x in quat)
    tw = msg.twist.twist
    tw.linear.x, tw.linear.y, tw.linear.z = (float(x) for x in linear)
    tw.angular.x, tw.angular.y, tw.angular.z = (float(x) for x in angular)
    pc, tc = [0.0] * 36, [0.0] * 36
    for i in range(6):
        pc[7 * i], tc[7 * i] = float(pose_var[i]), float(twist_var[i])
    msg.pose.covariance, msg.twist.covariance = pc, tc
    return msg


def pose_stamped(stamp: Any, frame: str, position: Sequence[float], quat: Sequence[float]
                 ) -> PoseStamped:
    """A PoseStamped in ``frame`` (m, quaternion x y z w)."""
    msg = PoseStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame
    p, q = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z = (float(x) for x in position)
    q.x, q.y, q.z, q.w = (float(x) for x in quat)
    return msg


def polygon(stamp: Any, frame: str, points: Any) -> PolygonStamped:
    """A PolygonStamped of ``points`` ((n, 3) m in ``frame``)."""
    msg = PolygonStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame
    msg.polygon.points = [Point32(x=float(x), y=float(y), z=float(z)) for x, y, z in points]
    return msg
