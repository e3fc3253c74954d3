"""package.xml, setup.py and the imports agree, and every rosdep key resolves.

Every third-party top-level import in ``halo_ros/`` maps (:data:`IMPORTS`) to a setup.py
requirement and a package.xml key; every test import to a ``test`` extra and a key; every
package.xml key is a rosdistro key (the snapshot in ``test/data/rosdistro_keys.txt``) or one of
``rosdep/halo_ros.yaml``.
"""

from __future__ import annotations

import ast
import functools
import re
import shutil
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
ROS = "ros-jazzy-rclpy"          # the ROS wheels of the `ros` extra (rclpy and its messages)
IFACES = "ros-jazzy-common-interfaces"
APT_ONLY = ""  # no wheel on PyPI: an optional import, declared in package.xml only

#: Top-level module -> (pip requirement name in setup.py, rosdep key in package.xml).
IMPORTS: dict[str, tuple[str, str]] = {
    "numpy": ("numpy", "python3-numpy"),
    "scipy": ("scipy", "python3-scipy"),
    "yaml": ("pyyaml", "python3-yaml"),
    "matplotlib": ("matplotlib", "python3-matplotlib"),
    "osqp": ("osqp", "python3-osqp-pip"),
    "daqp": ("daqp", "python3-daqp-pip"),
    "pymavlink": ("pymavlink", "python3-pymavlink-pip"),
    "rosbags": ("rosbags", "python3-rosbags-pip"),
    "zstandard": ("zstandard", "python3-zstandard"),
    "lz4": ("lz4", "python3-lz4"),
    "setuptools": ("setuptools", "python3-setuptools"),
    "dynamixel_sdk": ("dynamixel-sdk", "dynamixel_sdk"),
    "rclpy": (ROS, "rclpy"),
    "rcl_interfaces": (ROS, "rcl_interfaces"),          # rclpy's own dependencies
    "builtin_interfaces": (ROS, "builtin_interfaces"),
    "rosgraph_msgs": (ROS, "rosgraph_msgs"),
    "ament_index_python": (ROS, "ament_index_python"),
    **{m: (IFACES, m) for m in ("std_msgs", "std_srvs", "geometry_msgs", "nav_msgs",
                                "sensor_msgs", "diagnostic_msgs", "visualization_msgs")},
    "tf2_msgs": (APT_ONLY, "tf2_msgs"),  # the visualizer's optional TF (apt: ros-jazzy-tf2-msgs)
    "launch": (ROS, "launch"),          # the launch files (ros2 launch brings them)
    "launch_ros": (ROS, "launch_ros"),
    # halo_campaign (the campaign extra)
    "pandas": ("pandas", "python3-pandas"),
    "pyarrow": ("pyarrow", "python3-pyarrow-pip"),
    "distributed": ("distributed", "python3-distributed-pip"),
    # tests only
    "pytest": ("pytest", "python3-pytest"),
    "hypothesis": ("hypothesis", "python3-hypothesis"),
    "mcap": ("mcap", "python3-mcap-pip"),
    "mcap_ros2": ("mcap-ros2-support", "mcap-ros2-support"),
}
#: Modules the tests import that are not packages: the Pico firmware and its MicroPython shim.
FIRMWARE = {p.stem for p in (ROOT / "firmware").rglob("*.py")}
MICROPYTHON = {"machine", "utime", "micropython"}


@functools.cache
def source_imports(text: str, name: str) -> frozenset[str]:
    """Top-level modules imported (absolute imports) by the source ``text`` (parsed once per
    text: the tests' copies of the tree parse only what they changed)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(text, name)):
        if isinstance(node, ast.Import):
            out.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return frozenset(out)


def imports(tree: Path) -> set[str]:
    """Top-level modules imported (absolute imports) by the .py files under ``tree``."""
    out: set[str] = set()
    for path in tree.rglob("*.py"):
        out |= source_imports(path.read_text(), path.name)
    return out


def third_party(mods: set[str], local: set[str]) -> set[str]:
    return {m for m in mods if m not in sys.stdlib_module_names and m not in local}


def setup_requirements(root: Path) -> tuple[set[str], dict[str, set[str]]]:
    """(install_requires names, extra -> names) of ``root/setup.py``, without running it."""
    def names(reqs: list[str]) -> set[str]:
        return {re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].lower() for r in reqs}

    for node in ast.walk(ast.parse((root / "setup.py").read_text())):
        if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "setup":
            kw = {k.arg: k.value for k in node.keywords}
            install = names(ast.literal_eval(kw["install_requires"]))
            extras = {k: names(v) for k, v in ast.literal_eval(kw["extras_require"]).items()}
            return install, extras
    raise AssertionError("setup.py has no setup() call")


def package_keys(root: Path) -> dict[str, set[str]]:
    """package.xml: dependency tag -> keys."""
    out: dict[str, set[str]] = {}
    for el in ET.parse(root / "package.xml").getroot():
        if el.tag.endswith("depend"):
            out.setdefault(el.tag, set()).add((el.text or "").strip())
    return out


def rosdistro_keys() -> set[str]:
    lines = (ROOT / "test" / "data" / "rosdistro_keys.txt").read_text().splitlines()
    return {ln.split()[0] for ln in lines if ln.strip() and not ln.startswith("#")}


def problems(root: Path) -> list[str]:
    """Where ``root``'s imports, setup.py, package.xml and rosdep files disagree."""
    out = []
    install, extras = setup_requirements(root)
    runtime_pip = (install | extras.get("ros", set()) | extras.get("dynamixel", set())
                   | extras.get("campaign", set()))
    keys = package_keys(root)
    exec_keys = keys.get("exec_depend", set()) | keys.get("depend", set())
    build_keys = keys.get("buildtool_depend", set()) | keys.get("build_depend", set())
    test_keys = keys.get("test_depend", set())
    shipped = set(yaml.safe_load((root / "rosdep" / "halo_ros.yaml").read_text()) or {})
    local_tests = {p.stem for p in (root / "test").glob("*.py")} | FIRMWARE | MICROPYTHON
    package = third_party(imports(root / "halo_ros"), {"halo_ros"})
    package |= third_party(imports(root / "launch"), set())
    tests = third_party(imports(root / "test"), local_tests | {"halo_ros"}) - package
    for where, mods, pips, tags in (
            ("halo_ros", package, runtime_pip, exec_keys),
            ("test", tests, runtime_pip | extras.get("test", set()), exec_keys | test_keys)):
        for m in sorted(mods):
            if m not in IMPORTS:
                out.append(f"{where}: import {m}: undeclared (add it to IMPORTS, setup.py "
                           "and package.xml)")
                continue
            pip, key = IMPORTS[m]
            if pip != APT_ONLY and pip not in pips:
                out.append(f"{where}: import {m}: pip {pip} is not a setup.py requirement")
            if key not in tags:
                out.append(f"{where}: import {m}: rosdep key {key} is not in package.xml")
    if "python3-setuptools" not in build_keys:
        out.append("package.xml: setup.py imports setuptools: buildtool_depend "
                   "python3-setuptools")
    known = rosdistro_keys() | shipped
    for tag, ks in sorted(keys.items()):
        out += [f"package.xml: {tag} {k}: no such rosdep key (neither rosdistro's nor "
                "rosdep/halo_ros.yaml's)" for k in sorted(ks - known)]
    return out


def test_imports_setup_py_and_package_xml_agree():
    assert problems(ROOT) == []


def test_the_mapping_covers_what_is_imported():
    assert {"osqp", "daqp", "zstandard", "lz4", "rcl_interfaces", "ament_index_python",
            "builtin_interfaces"} <= imports(ROOT / "halo_ros")


def _copy(tmp_path: Path) -> Path:
    root = tmp_path / "pkg"
    for name in ("halo_ros", "launch", "test", "rosdep", "firmware"):
        shutil.copytree(ROOT / name, root / name,
                        ignore=shutil.ignore_patterns("__pycache__", "*.png"))
    for name in ("package.xml", "setup.py"):
        shutil.copy(ROOT / name, root / name)
    return root


def test_a_planted_undeclared_import_fails(tmp_path):
    root = _copy(tmp_path)
    (root / "halo_ros" / "core" / "planted.py").write_text("import serial\n")
    assert problems(root) == [("halo_ros: import serial: undeclared (add it to IMPORTS, "
                               "setup.py and package.xml)")]


def test_a_missing_requirement_or_key_fails(tmp_path):
    root = _copy(tmp_path)
    setup = root / "setup.py"
    setup.write_text(setup.read_text().replace('"daqp>=0.11", ', ""))
    xml = root / "package.xml"
    xml.write_text(xml.read_text().replace("<exec_depend>rcl_interfaces</exec_depend>", ""))
    assert problems(root) == [
        "halo_ros: import daqp: pip daqp is not a setup.py requirement",
        "halo_ros: import rcl_interfaces: rosdep key rcl_interfaces is not in package.xml"]


def test_a_key_rosdep_cannot_resolve_fails(tmp_path):
    root = _copy(tmp_path)
    xml = root / "package.xml"
    xml.write_text(xml.read_text().replace("python3-pymavlink-pip", "python3-pymavlink"))
    assert problems(root) == [
        "halo_ros: import pymavlink: rosdep key python3-pymavlink-pip is not in package.xml",
        ("package.xml: exec_depend python3-pymavlink: no such rosdep key (neither rosdistro's "
         "nor rosdep/halo_ros.yaml's)")]


def test_the_shipped_rosdep_file_defines_ubuntu_for_every_key():
    data = yaml.safe_load((ROOT / "rosdep" / "halo_ros.yaml").read_text())
    assert data and not (set(data) & rosdistro_keys())  # only what rosdistro lacks
    for key, rules in data.items():
        ubuntu = rules["ubuntu"]
        assert isinstance(ubuntu, list) or ubuntu["pip"]["packages"], key
        if key.endswith("-pip"):
            assert all("pip" in r for r in rules.values()), key
