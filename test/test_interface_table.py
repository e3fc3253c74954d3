"""One interface table: every node reaches the public topics and services through it.

``halo_ros.nodes.interfaces`` holds each public name, type and QoS once; a node that calls
``create_publisher(..., "odom", ...)`` itself could drift from it (type, QoS). The table in
docs/interfaces.md is generated from it, so the documentation cannot drift either.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
NODES = ROOT / "halo_ros" / "nodes"
CREATE = {"create_publisher": 1, "create_subscription": 1, "create_service": 1,
          "create_client": 1}


@pytest.fixture(scope="module")
def table():
    pytest.importorskip("rclpy")
    from halo_ros.nodes import interfaces

    return interfaces


def test_the_contract_names_and_types(table):
    expected = {
        "odom": "nav_msgs/Odometry", "joint_states": "sensor_msgs/JointState",
        "target_pose": "geometry_msgs/PoseStamped", "rotor_thrusts": "std_msgs/Float64MultiArray",
        "wrench_cmd": "geometry_msgs/WrenchStamped", "target_form": "sensor_msgs/JointState",
        "joint_targets": "sensor_msgs/JointState",
        "form_optimizer/object": "geometry_msgs/PolygonStamped",
        "form_optimizer/form": "sensor_msgs/JointState",
        "form_optimizer/grasp_pose": "geometry_msgs/PoseStamped",
        "form_optimizer/markers": "visualization_msgs/MarkerArray",
        "flight_controller/armed": "std_msgs/Bool",
        "diagnostics": "diagnostic_msgs/DiagnosticArray",
        "grippers/command": "std_msgs/UInt8MultiArray",
        "grippers/state": "std_msgs/UInt8MultiArray",
        "mission/phase": "std_msgs/String",
        "battery": "sensor_msgs/BatteryState",
    }
    got = {n: t.type_name for n, t in table.TOPICS.items() if n in expected}
    assert got == expected
    latched = {n for n, t in table.TOPICS.items() if t.kind == table.LATCHED}
    assert {"form_optimizer/form", "form_optimizer/grasp_pose", "flight_controller/armed",
            "mission/phase"} <= latched
    services = {n: s.type_name for n, s in table.SERVICES.items()}
    assert services == {"form_optimizer/optimize": "std_srvs/Trigger",
                        "flight_controller/arm": "std_srvs/SetBool",
                        "flight_controller/land": "std_srvs/Trigger",
                        "grippers/set": "std_srvs/SetBool", "mission/start": "std_srvs/Trigger",
                        "mission/abort": "std_srvs/Trigger", "mission/pause": "std_srvs/Trigger",
                        "mission/resume": "std_srvs/Trigger"}
    assert all(not n.startswith("/") for n in [*table.TOPICS, *table.SERVICES])


def test_nodes_create_public_endpoints_only_through_the_table(table):
    public = set(table.TOPICS) | set(table.SERVICES)
    bad = []
    for path in sorted(NODES.glob("*.py")):
        if path.name == "interfaces.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                    and node.func.attr in CREATE and len(node.args) > CREATE[node.func.attr]):
                continue
            name = node.args[CREATE[node.func.attr]]
            if isinstance(name, ast.Constant) and name.value in public:
                bad.append(f"{path.name}:{node.lineno} creates {name.value!r} directly")
    assert bad == [], "\n".join(bad)
