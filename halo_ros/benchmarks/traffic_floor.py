"""The rclpy floor of a graph's traffic: bare nodes that publish and take what the real ones do.

:func:`observe` reads a running graph for ``seconds``: every topic's publishers and
subscriptions by node, the messages per second each topic carries and one sample of its bytes.
:func:`plan` turns that into one :class:`FloorNode` per process (the named nodes; every other
node of the graph is one ``world`` process), and ``python -m halo_ros.benchmarks.traffic_floor``
runs one of them: a node of the same name with the same publishers (QoS reliability and
durability as observed, :func:`halo_ros.nodes.bag_common.spec_from_profile`) publishing the
sampled bytes at the observed rates (one timer per rate, as a node that publishes its outputs
in one cycle), and the same subscriptions taking each message raw into a callback that does
nothing, on rclpy's ``EventsExecutor`` as the project's nodes spin. What it costs is what any
rclpy node pays for that traffic: transport, executor and the Python callback, none of the
work.
"""

from __future__ import annotations

import json
import sys
import time
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from typing import Any

#: Topics every rclpy node has of its own (the floor nodes make their own).
OWN_TOPICS = ("/rosout", "/parameter_events")
#: Hz below which a topic is not published by the floor (latched state, events).
MIN_RATE = 0.5
#: Rates within this fraction of each other share one timer (at the highest of them).
RATE_GROUP = 0.1


@dataclass
class Endpoint:
    """One publisher or subscription of a floor node."""

    topic: str
    type: str            # pkg/msg/Name
    reliability: str     # reliable | best_effort (QosSpec's names)
    durability: str      # volatile | transient_local
    rate: float = 0.0    # Hz published (publishers)
    sample: str = ""     # hex of one message's CDR bytes (publishers)


@dataclass
class FloorNode:
    """A process of the floor: its node name, publishers and subscriptions."""

    name: str
    publishers: list[Endpoint] = field(default_factory=list)
    subscriptions: list[Endpoint] = field(default_factory=list)

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> FloorNode:
        d = json.loads(text)
        return cls(d["name"], [Endpoint(**e) for e in d["publishers"]],
                   [Endpoint(**e) for e in d["subscriptions"]])


@dataclass
class Traffic:
    """A graph read by :func:`observe`: per topic its type, rate (Hz), sample bytes and its
    publishers and subscriptions as (node name, reliability, durability)."""

    types: dict[str, str]
    rates: dict[str, float]
    samples: dict[str, bytes]
    publishers: dict[str, list[tuple[str, str, str]]]
    subscriptions: dict[str, list[tuple[str, str, str]]]


def _endpoints(infos: Any, skip: str) -> list[tuple[str, str, str]]:
    from halo_ros.nodes.bag_common import spec_from_profile

    specs = [(i.node_name, spec_from_profile(i.qos_profile)) for i in infos
             if i.node_name != skip]
    return [(n, q.reliability, q.durability) for n, q in specs]


def observe(context: Any, seconds: float, name: str = "traffic_observer") -> Traffic:
    """Count every topic's messages for ``seconds`` (wall) from a node of its own in
    ``context`` (best-effort, so it matches every publisher), and read the graph."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from halo_ros.nodes.interfaces import ros_type

    node = Node(name, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        types = {t: ts[0] for t, ts in node.get_topic_names_and_types()
                 if t not in OWN_TOPICS and ts}
        counts: dict[str, int] = defaultdict(int)
        samples: dict[str, bytes] = {}

        def counter(topic: str):
            def take(data: bytes) -> None:
                counts[topic] += 1
                samples[topic] = data
            return take

        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
        for topic, type_name in types.items():
            node.create_subscription(ros_type(type_name), topic, counter(topic), qos, raw=True)
        executor.spin_once(timeout_sec=1.0)   # matching
        counts.clear()
        start = time.monotonic()
        while time.monotonic() - start < seconds:
            executor.spin_once(timeout_sec=0.1)
        wall = time.monotonic() - start
        pubs = {t: _endpoints(node.get_publishers_info_by_topic(t), name) for t in types}
        subs = {t: _endpoints(node.get_subscriptions_info_by_topic(t), name) for t in types}
        return Traffic(types, {t: counts[t] / wall for t in types}, samples, pubs, subs)
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()


def plan(traffic: Traffic, names: tuple[str, ...], world: str = "world") -> list[FloorNode]:
    """One floor node per name in ``names`` and one ``world`` for every other node."""
    nodes = {n: FloorNode(n) for n in (*names, world)}
    for topic, type_name in traffic.types.items():
        sample = traffic.samples.get(topic, b"").hex()
        owners: dict[str, list[tuple[str, str]]] = defaultdict(list)
        for node, reliability, durability in traffic.publishers[topic]:
            owners[node if node in names else world].append((reliability, durability))
        # the topic's rate shared by its publishers (every node's diagnostics, ...); the
        # world's several publishers of one topic: one stands for them
        rate = traffic.rates.get(topic, 0.0) / max(1, len(traffic.publishers[topic]))
        for owner, qos in owners.items():
            share = rate * len(qos)
            nodes[owner].publishers.append(Endpoint(topic, type_name, *qos[0], share, sample))
        for node, reliability, durability in traffic.subscriptions[topic]:
            owner = node if node in names else world
            nodes[owner].subscriptions.append(Endpoint(topic, type_name, reliability,
                                                       durability))
    return list(nodes.values())


def _qos(e: Endpoint) -> Any:
    """The endpoint's profile, keep-last 10."""
    from halo_ros.nodes.bag_common import profile_from_spec
    from halo_ros.tools.bags import QosSpec

    return profile_from_spec(QosSpec(reliability=e.reliability, durability=e.durability))


def serve(spec: FloorNode, seconds: float) -> None:
    """Run one floor node for ``seconds`` (wall)."""
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node

    from halo_ros.nodes.interfaces import ros_type

    rclpy.init()
    node = Node(spec.name)
    pubs = [(e, node.create_publisher(ros_type(e.type), e.topic, _qos(e)))
            for e in spec.publishers]
    by_rate: dict[float, list[tuple[Any, bytes]]] = defaultdict(list)
    for e, pub in sorted(pubs, key=lambda ep: -ep[0].rate):
        if e.rate < MIN_RATE or not e.sample:
            continue
        rate = next((r for r in by_rate if e.rate >= r * (1.0 - RATE_GROUP)), e.rate)
        by_rate[rate].append((pub, bytes.fromhex(e.sample)))
    for rate, group in by_rate.items():
        def cycle(group: list[tuple[Any, bytes]] = group) -> None:
            for pub, data in group:
                pub.publish(data)
        node.create_timer(1.0 / rate, cycle)
    for e in spec.subscriptions:
        node.create_subscription(ros_type(e.type), e.topic, lambda _data: None, _qos(e),
                                 raw=True)
    executor = EventsExecutor()
    executor.add_node(node)
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.5)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    serve(FloorNode.from_json(sys.stdin.read()), float(sys.argv[1]))
