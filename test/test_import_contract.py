"""The layout is an import contract: each folder of ``halo_ros`` imports only the folders below it.

ROS layer (``nodes``, ``benchmarks``) -> ``tools`` -> ``sim`` -> ``hardware`` / ``planning`` ->
``core``. Only the ROS layer imports rclpy or ROS message packages. Checked on the source (ast),
including imports inside functions, so a lazy import cannot slip past.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parent.parent / "halo_ros"

ALLOWED: dict[str, set[str]] = {
    "core": {"core"},
    "planning": {"core", "planning"},
    "hardware": {"core", "hardware"},
    "sim": {"core", "planning", "hardware", "sim"},
    "tools": {"core", "planning", "hardware", "sim", "tools"},
    "nodes": {"core", "planning", "hardware", "sim", "tools", "nodes"},
    "benchmarks": {"core", "planning", "hardware", "sim", "tools", "nodes", "benchmarks"},
}
ROS_TOP = {"rclpy", "rosidl_runtime_py", "std_msgs", "std_srvs", "geometry_msgs", "nav_msgs",
           "sensor_msgs", "diagnostic_msgs", "visualization_msgs", "rosgraph_msgs",
           "builtin_interfaces", "rcl_interfaces"}
ROS_OK = {"nodes", "benchmarks"}


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
            if node.module == "halo_ros":
                out += [(node.lineno, f"halo_ros.{a.name}") for a in node.names]
    return out


def _modules() -> list[tuple[str, Path]]:
    return [(p.relative_to(PKG).parts[0], p) for p in sorted(PKG.rglob("*.py"))
            if len(p.relative_to(PKG).parts) > 1]


def test_every_module_lives_in_a_known_folder():
    folders = {top for top, _ in _modules()}
    assert folders == set(ALLOWED), folders ^ set(ALLOWED)
    loose = [p.name for p in PKG.glob("*.py") if p.name != "__init__.py"]
    assert loose == [], f"modules outside the role folders: {loose}"


@pytest.mark.parametrize("folder", sorted(ALLOWED))
def test_folder_imports_only_what_it_may(folder: str):
    bad = []
    for top, path in _modules():
        if top != folder:
            continue
        for line, mod in _imports(path):
            parts = mod.split(".")
            if parts[0] == "halo_ros" and len(parts) > 1 and parts[1] not in ALLOWED[folder]:
                bad.append(f"{path.relative_to(PKG)}:{line} imports {mod}")
            if parts[0] in ROS_TOP and folder not in ROS_OK:
                bad.append(f"{path.relative_to(PKG)}:{line} imports {mod} (ROS)")
    assert bad == [], "\n".join(bad)


def test_every_folder_says_what_it_may_import():
    for folder in ALLOWED:
        doc = ast.get_docstring(ast.parse((PKG / folder / "__init__.py").read_text()))
        assert doc and "May import" in doc, f"halo_ros/{folder}/__init__.py needs a docstring"
