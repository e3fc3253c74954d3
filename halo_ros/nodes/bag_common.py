"""ROS plumbing shared by ``bag_recorder`` and ``bag_player``: QoS and message-class conversions,
signal handling, and the run skeleton (ROS init without its signal handlers, one-line errors,
exit codes: 0 done, 1 bag error, 2 config error, 3 data lost, 4 refused: the player would
publish robot inputs or commands into a live graph)."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable
from typing import Any

import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from halo_ros.core.config import ConfigError
from halo_ros.core.signals import StopFlag
from halo_ros.nodes.common import check_ros_args
from halo_ros.tools.bags import INFINITE_NS, BagError, QosSpec

#: Exit codes of bag_recorder, bag_player and halo_bag_recover.
EXIT_OK, EXIT_BAG_ERROR, EXIT_CONFIG_ERROR, EXIT_DATA_LOST = 0, 1, 2, 3
#: Exit code of bag_player when it refuses to publish into a live graph.
EXIT_REFUSED = 4

_RELIABILITY = {"reliable": ReliabilityPolicy.RELIABLE,
                "best_effort": ReliabilityPolicy.BEST_EFFORT}
_DURABILITY = {"volatile": DurabilityPolicy.VOLATILE,
               "transient_local": DurabilityPolicy.TRANSIENT_LOCAL}
_LIVELINESS = {"automatic": LivelinessPolicy.AUTOMATIC,
               "manual_by_topic": LivelinessPolicy.MANUAL_BY_TOPIC}
_HISTORY_NAMES = {HistoryPolicy.KEEP_LAST: "keep_last", HistoryPolicy.KEEP_ALL: "keep_all"}


def _policy_name(value: Any) -> str:
    name = getattr(value, "name", str(value)).lower()
    return name


def _duration_ns(d: Duration) -> int:
    ns = int(d.nanoseconds)
    return INFINITE_NS if ns <= 0 or ns >= INFINITE_NS else ns


def spec_from_profile(q: QoSProfile) -> QosSpec:
    """An offered QoS profile (from the graph) as a :class:`QosSpec` to store in a bag.

    The graph reports durations of 0 or 2^63-1 ns for "infinite"; both are stored as infinite.
    """
    return QosSpec(
        reliability=_policy_name(q.reliability), durability=_policy_name(q.durability),
        history=_HISTORY_NAMES.get(q.history, "unknown"), depth=int(q.depth),
        deadline_ns=_duration_ns(q.deadline), lifespan_ns=_duration_ns(q.lifespan),
        liveliness=_policy_name(q.liveliness),
        liveliness_lease_ns=_duration_ns(q.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(q.avoid_ros_namespace_conventions),
    )


def profile_from_spec(s: QosSpec) -> QoSProfile:
    """The rclpy profile for a subscription/publisher: reliability, durability, keep-last depth,
    and the finite deadline/lifespan of ``s`` (infinite ones are left at the rmw default)."""
    q = QoSProfile(
        depth=max(1, int(s.depth)), history=HistoryPolicy.KEEP_LAST,
        reliability=_RELIABILITY.get(s.reliability, ReliabilityPolicy.RELIABLE),
        durability=_DURABILITY.get(s.durability, DurabilityPolicy.VOLATILE),
        liveliness=_LIVELINESS.get(s.liveliness, LivelinessPolicy.AUTOMATIC),
    )
    if 0 < s.deadline_ns < INFINITE_NS:
        q.deadline = Duration(nanoseconds=s.deadline_ns)
    if 0 < s.lifespan_ns < INFINITE_NS:
        q.lifespan = Duration(nanoseconds=s.lifespan_ns)
    return q


def message_class(msgtype: str) -> type:
    """The generated Python class of ``pkg/msg/Name`` (ImportError/AttributeError if absent)."""
    pkg, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def cli_args(name: str, argv: list[str]) -> list[str]:
    """``argv`` without its ROS arguments, for argparse; bad ``--ros-args`` (a params file that
    is not YAML, a non-YAML ``-p`` value) end the process with one line and exit code 2."""
    try:
        check_ros_args(argv)
    except ConfigError as exc:
        print(f"{name}: config error: {exc}", file=sys.stderr)
        sys.exit(EXIT_CONFIG_ERROR)
    return remove_ros_args([name, *argv])[1:]


def run_node(name: str, args: list[str], make: Callable[[StopFlag], Node],
             body: Callable[[Any, StopFlag], int],
             finish: Callable[[Any | None], int] | None = None) -> int:
    """Init ROS without its signal handlers (SIGINT/SIGTERM set a :class:`StopFlag`), build the
    node with ``make(stop)``, run ``body(node, stop)`` -> exit code; a ConfigError is exit 2, a
    BagError exit 1, each printed as one line. ``finish(node)`` always runs (node None if it was
    never built) and may return a non-zero code of its own; then the node and ROS are shut down.
    """
    try:
        check_ros_args(args)
    except ConfigError as exc:
        print(f"{name}: config error: {exc}", file=sys.stderr)
        return EXIT_CONFIG_ERROR
    stop = StopFlag()
    stop.install()
    rclpy.init(args=[name, *args], signal_handler_options=SignalHandlerOptions.NO)
    node = None
    code = EXIT_OK
    try:
        node = make(stop)
        code = body(node, stop)
    except ConfigError as exc:
        print(f"{name}: config error: {exc}", file=sys.stderr)
        code = EXIT_CONFIG_ERROR
    except BagError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        code = EXIT_BAG_ERROR
    finally:
        if finish is not None:
            code = finish(node) or code
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code
