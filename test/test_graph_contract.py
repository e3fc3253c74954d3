"""The interface table against the graph the nodes really build, as ``ros2 node info`` shows it.

Each node executable of setup.py is constructed on defaults (the source tree's halo.yaml) in a
fresh context and its endpoints are read back from the ROS graph
(``get_publisher_names_and_types_by_node`` and its siblings). Then, for every public topic and
service of :mod:`halo_ros.core.interface_spec`:

- each endpoint on a table name has the table's type, and a publisher the table's QoS;
- each node the row names as a source publishes it (a service: serves it, as sink) and each node
  it names as a sink subscribes it (a service: calls it, as source); a name qualified in
  parentheses (``simulator (clock gate)``) is conditional and not required on defaults;
- each node's public endpoint is named in its row (as itself, or ``anyone`` for a sink): the
  ``from -> to`` columns of docs/interfaces.md are the graph, not a wish. The visualizer and the
  bag nodes, which read everything, are not listed as sinks.
"""

from __future__ import annotations

import re
import socket

import pytest
from harness import node_class, setup_executables

from halo_ros.core import interface_spec as spec

pytestmark = pytest.mark.xdist_group("processes_b")

#: Executables that are no graph node of their own on defaults (a supervisor, the bag tools).
NOT_GRAPH_NODES = {"demo", "bag_recorder", "bag_player"}
#: Nodes that subscribe to the whole interface to show it: not named as sinks in the table.
READS_EVERYTHING = {"visualizer"}
#: ROS's own endpoints every node has.
ROS_OWN = re.compile(r"^/(rosout|parameter_events)$|/(describe|get|list|set)_parameters"
                     r"(_atomically)?$|/get_parameter_types$|/get_type_description$")
NODES = sorted(set(setup_executables()) - NOT_GRAPH_NODES)


def claimed(text: str, candidates: set[str]) -> tuple[set[str], set[str]]:
    """(required, conditional) node names of a ``source`` / ``sink`` text, a list of parts
    split at commas and `` or `` (outside parentheses), each named by its first word:
    ``mission, user`` requires the mission; ``simulator (clock gate)`` names the simulator only
    conditionally; ``every node`` requires them all."""
    if text.startswith("every node"):
        return set(candidates), set()
    required, conditional = set(), set()
    for part in re.split(r"(?:,| or )(?![^(]*\))", text):
        word = part.strip().split(" ")[0].strip("`")
        if word in candidates:
            (conditional if "(" in part else required).add(word)
    return required, conditional


@pytest.fixture(scope="module")
def graph(tmp_path_factory):
    """exe -> {"pub"|"sub"|"srv"|"cli": {name without '/': [types]}, "qos": {topic: (rel,
    dur)}, "names": node names}, for every node executable on defaults."""
    if not pytest.importorskip("rclpy"):
        return {}
    import os

    import rclpy
    from rclpy.parameter import Parameter

    from halo_ros.core.config import default_config_path

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the bridge's board: a mute port
    sink.bind(("127.0.0.1", 0))
    board = f"udpout:127.0.0.1:{sink.getsockname()[1]}"
    own = {"simulator": {"mavlink_url": "udpin:127.0.0.1:0"},
           "hardware_bridge": {"mavlink_url": board},
           "visualizer": {"web": False}}
    out = {}
    try:
        for exe in NODES:
            ctx = rclpy.Context()
            rclpy.init(context=ctx, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
            values = {"config_file": str(default_config_path()), **own.get(exe, {})}
            node = node_class(setup_executables()[exe][0])(
                context=ctx, parameter_overrides=[Parameter(k, value=v)
                                                  for k, v in values.items()])
            try:
                names = sorted(n for n, _ in node.get_node_names_and_namespaces()
                               if n == exe or n.startswith(exe + "_"))
                rec = {"names": names, "pub": {}, "sub": {}, "srv": {}, "cli": {}, "qos": {}}
                for n in names:
                    for kind, get in (("pub", node.get_publisher_names_and_types_by_node),
                                      ("sub", node.get_subscriber_names_and_types_by_node),
                                      ("srv", node.get_service_names_and_types_by_node),
                                      ("cli", node.get_client_names_and_types_by_node)):
                        for topic, types in get(n, node.get_namespace()):
                            if not ROS_OWN.search(topic):
                                rec[kind][topic.lstrip("/")] = types
                for topic in rec["pub"]:
                    for info in node.get_publishers_info_by_topic("/" + topic):
                        if info.node_name in names:
                            q = info.qos_profile
                            rec["qos"][topic] = (q.reliability.name.lower(),
                                                 q.durability.name.lower())
                out[exe] = rec
            finally:
                runner = getattr(node, "runner", None)
                if runner is not None:
                    runner.stop()
                node.destroy_node()
                ctx.try_shutdown()
    finally:
        sink.close()
    return out


def test_the_claim_parser_reads_required_and_conditional_names():
    assert claimed("mission, user", {"mission"}) == ({"mission"}, set())
    assert claimed("mocap_bridge or a mocap driver, simulator", {"mocap_bridge", "simulator"}) \
        == ({"mocap_bridge", "simulator"}, set())
    assert claimed("simulator (clock gate), anyone", {"simulator"}) == (set(), {"simulator"})
    assert claimed("hardware_bridge, mission, transformation_planner (parameter gate, armed)",
                   {"hardware_bridge", "mission", "transformation_planner"}) == (
        {"hardware_bridge", "mission"}, {"transformation_planner"})


def test_every_node_executable_is_a_node_of_that_name(graph):
    assert sorted(graph) == NODES
    for exe, rec in graph.items():
        assert exe in rec["names"], (exe, rec["names"])


def test_public_endpoints_have_the_table_types_and_qos(graph):
    bad = []
    for exe, rec in graph.items():
        for kind in ("pub", "sub"):
            for name, types in rec[kind].items():
                if name in spec.TOPICS and types != [spec.TOPICS[name].type]:
                    bad.append(f"{exe} {kind} {name}: {types} != {spec.TOPICS[name].type}")
        for kind in ("srv", "cli"):
            for name, types in rec[kind].items():
                if name in spec.SERVICES and types != [spec.SERVICES[name].type]:
                    bad.append(f"{exe} {kind} {name}: {types} != {spec.SERVICES[name].type}")
        for name, qos in rec["qos"].items():
            if name in spec.TOPICS:
                rule = spec.TOPICS[name].offered()
                if qos != (rule.reliability, rule.durability):
                    bad.append(f"{exe} offers {name} {qos} != {rule}")
    assert bad == [], "\n".join(bad)


def _mismatches(graph: dict, topics: dict, services: dict) -> list[str]:
    """Where the table's source / sink columns and the graph disagree."""
    nodes = set(graph)
    bad = []
    rows = [(t.key, t.source, t.sink, "pub", "sub") for t in topics.values()]
    rows += [(s.name, s.sink, s.source, "srv", "cli") for s in services.values()]
    for name, makers, takers, make, take in rows:
        for col, text, kind in (("source", makers, make), ("sink", takers, take)):
            required, conditional = claimed(text, nodes)
            for exe in sorted(required):
                if name not in graph[exe][kind]:
                    bad.append(f"{name}: table names {exe} ({col}), the node has no {kind}")
            for exe in sorted(nodes - required - conditional):
                if name not in graph[exe][kind]:
                    continue
                if kind in ("sub", "cli") and (exe in READS_EVERYTHING or "anyone" in text):
                    continue
                bad.append(f"{name}: {exe} has a {kind}, the table does not name it")
    return bad


def test_the_table_source_and_sink_columns_are_the_graph(graph):
    bad = _mismatches(graph, spec.TOPICS, spec.SERVICES)
    assert bad == [], "\n".join(bad)


def test_the_column_check_fails_on_a_planted_row(graph):
    """A sink the graph does not have, and a subscriber the row does not name, are found."""
    planted = dict(spec.TOPICS)
    planted["odom"] = spec.TopicSpec("odom", "nav_msgs/msg/Odometry", spec.STREAM,
                                     "mocap or simulator", "flight_controller, form_optimizer",
                                     "planted")
    got = _mismatches(graph, planted, spec.SERVICES)
    assert "odom: table names form_optimizer (sink), the node has no sub" in got
    assert "odom: mission has a sub, the table does not name it" in got
