"""A bad config file stops a node with one line naming the key, exit code 2, no traceback.

Each executable is run as its own process with a copy of the shipped halo.yaml that has one bad
value in its section (out of range, NaN, wrong type, a thrust-giving safe command), and once with
the robot block missing. The node must refuse to start rather than fly on a value it did not mean.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent

SLOW = pytest.mark.slow  # the same SchemaParams path as the default cases, other nodes
CASES = [
    ("flight_controller", "rate_hz", math.nan, "flight_controller.rate_hz: must be finite"),
    pytest.param("flight_controller", "rate_hz", "fast",
                 "flight_controller.rate_hz: must be a number", marks=SLOW),
    ("transformation_planner", "rate_hz", -20.0, "transformation_planner.rate_hz"),
    # the bridge's own rule, refused the same way from a -p override by default:
    # test_bridge_node.py::test_unsafe_safe_command_is_a_one_line_config_error
    pytest.param("hardware_bridge", "safe_command", 1.0, "hardware_bridge.safe_command",
                 marks=SLOW),
    pytest.param("form_optimizer", "w_closure", [1.0, 2.0], "form_optimizer.w_closure",
                 marks=SLOW),
    pytest.param("bag_recorder", "flush_interval", -1.0, "bag_recorder.flush_interval",
                 marks=SLOW),
]


def _start(exe: str, config: Path, *ros_args: str) -> subprocess.CompletedProcess:
    if not (BIN / exe).exists():
        pytest.skip(f"{exe} is not installed in this venv")
    return subprocess.run([str(BIN / exe), "--ros-args", "-p", f"config_file:={config}",
                           *ros_args],
                          capture_output=True, text=True, timeout=120, check=False,
                          cwd=str(config.parent))


def _config(tmp_path: Path, change) -> Path:
    raw = yaml.safe_load((ROOT / "config" / "halo.yaml").read_text())
    change(raw)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def _one_line_error(r: subprocess.CompletedProcess) -> str:
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in r.stderr, r.stderr
    assert len(lines) == 1, r.stderr
    return lines[0]


def _id(case) -> str:
    values = case.values if hasattr(case, "values") else case
    return f"{values[0]}.{values[1]}={values[2]!r}"


@pytest.mark.parametrize(("exe", "key", "value", "expected"), CASES, ids=[_id(c) for c in CASES])
def test_a_bad_node_parameter_is_one_line_naming_the_key(tmp_path, exe, key, value, expected):
    pytest.importorskip("rclpy")
    path = _config(tmp_path, lambda raw: raw.setdefault(exe, {}).setdefault(
        "ros__parameters", {}).__setitem__(key, value))
    r = _start(exe, path)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert expected in _one_line_error(r)


def test_a_missing_robot_block_is_refused(tmp_path):
    pytest.importorskip("rclpy")
    path = _config(tmp_path, lambda raw: raw["/**"]["ros__parameters"].pop("robot"))
    r = _start("flight_controller", path)
    assert r.returncode == 2
    assert "robot:" in _one_line_error(r)


@pytest.mark.parametrize("source", ["-p", "--params-file", "robot"])
def test_an_unknown_override_is_one_line_naming_the_key(tmp_path, source):
    """A -p or --params-file value for a parameter the node does not have would be ignored by
    ROS without a word: it is refused, naming node.key."""
    pytest.importorskip("rclpy")
    config = ROOT / "config" / "halo.yaml"
    expected = "flight_controller.kp_poss: unknown parameter"
    if source == "robot":  # the robot comes from config_file only
        args: tuple[str, ...] = ("-p", "robot.link_mass:=1.0")
        expected = "robot.link_mass: the robot is read from config_file"
    elif source == "-p":
        args = ("-p", "kp_poss:=[1.0, 1.0, 1.0]")
    else:
        params = tmp_path / "params.yaml"
        params.write_text("flight_controller:\n  ros__parameters:\n    kp_poss: [1.0, 1.0, 1.0]\n")
        args = ("--params-file", str(params))
    r = _start("flight_controller", config, *args)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert expected in _one_line_error(r)


@pytest.mark.parametrize("exe", ["flight_controller", pytest.param("bag_recorder", marks=SLOW)])
def test_a_params_file_that_is_not_yaml_is_one_line(tmp_path, exe):
    """rcl would fail on it inside rclpy.init with a traceback: refused before, exit 2."""
    pytest.importorskip("rclpy")
    params = tmp_path / "params.yaml"
    params.write_text("this: is: not: yaml: [\n")
    r = _start(exe, ROOT / "config" / "halo.yaml", "--params-file", str(params))
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert f"--params-file {params}: not YAML" in _one_line_error(r)


@pytest.mark.parametrize(("argv", "expected"), [
    (["--ros-args", "--params-file", "/nonexistent/p.yaml"], "cannot read it"),
    (["--ros-args", "-p", "rate_hz:=[1, 2"], "-p rate_hz: the value is not YAML"),
    (["--ros-args", "-p", "rate_hz"], "expected name:=value"),
    (["--ros-args", "--params-file", "{list}"], "must map node names"),
])
def test_bad_ros_args_are_refused_before_rcl_sees_them(tmp_path, argv, expected):
    common = pytest.importorskip("halo_ros.nodes.common")
    listed = tmp_path / "list.yaml"
    listed.write_text("- a\n- b\n")
    argv = [a.replace("{list}", str(listed)) for a in argv]
    with pytest.raises(common.ConfigError, match=expected):
        common.check_ros_args(["node", *argv])


def test_good_ros_args_and_plain_arguments_pass(tmp_path):
    common = pytest.importorskip("halo_ros.nodes.common")
    good = tmp_path / "good.yaml"
    good.write_text("/**:\n  ros__parameters:\n    rate_hz: 100.0\n")
    common.check_ros_args(["node", "-p", "not:ros", "--ros-args", "--params-file", str(good),
                           "-p", "rate_hz:=100.0", "--", "-p", "[unparsed"])


def test_a_params_file_as_launch_ros_writes_it_passes_and_rcl_reads_its_lists(tmp_path):
    """launch_ros writes a Node's parameter dict with ``yaml.dump`` after turning every list
    into a tuple: ``!!python/tuple`` sequences, which rcl reads as arrays."""
    common = pytest.importorskip("halo_ros.nodes.common")
    rclpy = pytest.importorskip("rclpy")
    import yaml
    from rclpy.node import Node

    params = tmp_path / "launch_params"
    params.write_text(yaml.dump({"/**": {"ros__parameters": {
        "object_position": (1.4, 0.0), "topics": ("odom", "/clock")}}},
        default_flow_style=False))
    assert "!!python/tuple" in params.read_text()
    argv = ["node", "--ros-args", "--params-file", str(params),
            "-p", f"extra:={yaml.dump((1, 2)).strip()}"]
    common.check_ros_args(argv)
    ctx = rclpy.Context()
    rclpy.init(args=argv[:4], context=ctx)
    try:
        node = Node("node", context=ctx, automatically_declare_parameters_from_overrides=True)
        assert list(node.get_parameter("object_position").value) == [1.4, 0.0]
        assert list(node.get_parameter("topics").value) == ["odom", "/clock"]
        node.destroy_node()
    finally:
        ctx.try_shutdown()
