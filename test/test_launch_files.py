"""launch/sim.launch.py and launch/robot.launch.py against the process graph
(halo_ros/tools/process_graph.py), read with ``ast`` (the ``launch`` package is not needed):
every Node names an executable, a node name, parameters and remappings the description has,
and every process of the description is there; the files are the generator's text."""

from __future__ import annotations

import ast
from pathlib import Path
from typing import Any

import pytest
import yaml
from harness import node_class, setup_executables

from halo_ros.core.config import load_config
from halo_ros.core.params import build
from halo_ros.tools import launch_files
from halo_ros.tools import process_graph as graph
from halo_ros.tools.demo_checks import DemoParams

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / "launch"


def _literal(node: ast.AST) -> Any:
    """A parameter value: a literal, ("launch_arg", name) for LaunchConfiguration(name), or
    ("name", NAME) for a module-level name (``CONFIG``)."""
    if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "LaunchConfiguration":
        return ("launch_arg", ast.literal_eval(node.args[0]))
    if isinstance(node, ast.Name):
        return ("name", node.id)
    return ast.literal_eval(node)


def read_launch(path: Path) -> dict[str, dict[str, Any]]:
    """name -> {executable, package, parameters, remappings, condition, config} per Node."""
    tree = ast.parse(path.read_text(), str(path))
    config_ok = any(isinstance(n, ast.Assign) and getattr(n.targets[0], "id", "") == "CONFIG"
                    and "get_package_share_directory('halo_ros')" in ast.unparse(n.value)
                    and "'halo.yaml'" in ast.unparse(n.value) for n in tree.body)
    out: dict[str, dict[str, Any]] = {}
    for call in ast.walk(tree):
        if not (isinstance(call, ast.Call) and getattr(call.func, "id", "") == "Node"):
            continue
        kw = {k.arg: k.value for k in call.keywords}
        params: dict[str, Any] = {}
        files = []
        for item in getattr(kw.get("parameters"), "elts", []):
            if isinstance(item, ast.Dict):
                params.update({ast.literal_eval(k): _literal(v)
                               for k, v in zip(item.keys, item.values, strict=True)})
            else:
                files.append(ast.unparse(item))
        cond = kw.get("condition")
        node = {"package": ast.literal_eval(kw["package"]),
                "executable": ast.literal_eval(kw["executable"]),
                "parameters": params, "files": files,
                "remappings": [tuple(r) for r in ast.literal_eval(kw["remappings"])]
                if "remappings" in kw else [],
                "condition": ast.unparse(cond) if cond is not None else None,
                "config": config_ok}
        out[ast.literal_eval(kw["name"])] = node
    return out


def launch_defaults(path: Path) -> dict[str, str]:
    """Launch argument -> default_value of every DeclareLaunchArgument of the file."""
    out = {}
    for call in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(call, ast.Call) and getattr(call.func, "id", "") == \
                "DeclareLaunchArgument":
            kw = {k.arg: k.value for k in call.keywords}
            out[ast.literal_eval(call.args[0])] = ast.literal_eval(kw["default_value"])
    return out


def launch_arguments(node: dict[str, Any], defaults: dict[str, str], names: dict[str, str],
                     tmp: Path) -> list[str]:
    """The command line launch_ros gives a parsed Node's executable: ``--ros-args``, the node
    name, each parameter file, then the parameter dict in a file of its own under ``/**`` (as
    launch_ros writes it: every list a tuple, by ``yaml.dump``, so a ``!!python/tuple``
    sequence); launch arguments at their defaults, module-level names (``CONFIG``) from
    ``names``."""
    def value(v: Any) -> Any:
        if isinstance(v, tuple) and v[0] == "launch_arg":
            return yaml.safe_load(defaults[v[1]])
        if isinstance(v, tuple) and v[0] == "name":
            return names[v[1]]
        return tuple(v) if isinstance(v, tuple | list) else v

    params = tmp / f"{node['executable']}_params.yaml"
    params.write_text(yaml.dump(
        {"/**": {"ros__parameters": {k: value(v) for k, v in node["parameters"].items()}}},
        default_flow_style=False))
    args = ["--ros-args", "-r", f"__node:={node['executable']}"]
    for f in node["files"]:
        args += ["--params-file", names[f]]
    return [*args, "--params-file", str(params)]


def expected(kind: str) -> dict[str, dict[str, Any]]:
    """What the description says a launch file of ``kind`` ("sim" / "robot") holds."""
    config = load_config(str(ROOT / "config" / "halo.yaml"))
    if kind == "sim":
        mode, procs = launch_files.sim_mode(config), graph.simulated()
    else:
        mode, procs = graph.Mode(simulated=False), graph.onboard()
    out = {}
    for p in procs:
        params = {"config_file": ("name", "CONFIG"), **graph.parameters(p, mode)}
        if kind == "sim":
            params.update((k, ("launch_arg", "sim_time")) for k in p.sim_time)
        cond = (f"IfCondition(LaunchConfiguration('{p.name}'))"
                if kind == "robot" and graph.optional(p) else None)
        out[p.name] = {"package": "halo_ros", "executable": p.executable, "parameters": params,
                       "files": [], "remappings": list(p.remappings),
                       "condition": cond, "config": True}
    return out


def problems(path: Path, kind: str) -> list[str]:
    """Where the launch file at ``path`` and the description differ ([] = equal)."""
    got, want = read_launch(path), expected(kind)
    out = [f"{path.name}: node {n} is not in the description" for n in got.keys() - want.keys()]
    out += [f"{path.name}: lacks node {n}" for n in want.keys() - got.keys()]
    for n in got.keys() & want.keys():
        g, w = got[n], want[n]
        out += [f"{path.name}: {n}: {k} {g[k]!r}, the description: {w[k]!r}"
                for k in ("package", "executable", "files", "remappings", "condition", "config")
                if g[k] != w[k]]
        gp, wp = g["parameters"], w["parameters"]
        out += [f"{path.name}: {n}: parameter {k} is not in the description"
                for k in gp.keys() - wp.keys()]
        out += [f"{path.name}: {n}: lacks parameter {k}" for k in wp.keys() - gp.keys()]
        out += [f"{path.name}: {n}: {k} = {gp[k]!r}, the description: {wp[k]!r}"
                for k in gp.keys() & wp.keys() if gp[k] != wp[k]]
    return out


@pytest.mark.parametrize("kind", ["sim", "robot"])
def test_the_launch_file_is_the_process_graph(kind):
    assert problems(LAUNCH / f"{kind}.launch.py", kind) == []


def test_the_launch_files_are_the_generated_text():
    for name, text in launch_files.generated().items():
        assert (LAUNCH / name).read_text() == text, \
            f"launch/{name} is stale: run `python -m halo_ros.tools.launch_files`"
    assert launch_files.main(["--check", str(LAUNCH)]) == 0


def test_the_robot_graph_is_the_onboard_set_and_the_sim_graph_the_demos():
    robot = read_launch(LAUNCH / "robot.launch.py")
    assert set(robot) == {"flight_controller", "hardware_bridge", "mission", "bag_recorder",
                          "transformation_planner", "form_optimizer", "mocap_bridge"}
    assert robot["form_optimizer"]["condition"] is not None
    assert robot["mocap_bridge"]["condition"] is not None  # for a pose-only mocap driver
    assert all(n["parameters"] == {"config_file": ("name", "CONFIG")} for n in robot.values())
    sim = read_launch(LAUNCH / "sim.launch.py")
    assert set(sim) == set(robot) - {"mocap_bridge"} | {"simulator"}  # it publishes odom
    assert sim["simulator"]["parameters"] == {"config_file": ("name", "CONFIG"),
                                              "publish_clock": ("launch_arg", "sim_time")}
    demo = build(DemoParams, load_config().node_params("demo"), "demo")
    assert sim["flight_controller"]["parameters"]["odom_timeout"] == \
        demo.controller_input_timeout


def _plant(tmp_path: Path, edit) -> Path:
    path = tmp_path / "sim.launch.py"
    path.write_text(edit((LAUNCH / "sim.launch.py").read_text()))
    return path


def test_a_planted_launch_file_fails(tmp_path):
    """An executable or a parameter the description does not name, a node it has that the file
    lacks: each is found."""
    text = (LAUNCH / "sim.launch.py").read_text()
    start = text.index("        Node(\n")
    end = text.index("        ),\n", start) + len("        ),\n")
    recorder = text[start:end]
    teleop = recorder.replace('"bag_recorder"', '"teleop"')
    p = _plant(tmp_path, lambda t: t.replace(recorder, recorder + teleop))
    assert problems(p, "sim") == ["sim.launch.py: node teleop is not in the description"]
    tt = f'"thrust_timeout": {expected("sim")["hardware_bridge"]["parameters"]["thrust_timeout"]},'
    assert tt in text
    p = _plant(tmp_path, lambda t: t.replace(tt, tt + '\n"arm_on_start": True,'))
    assert problems(p, "sim") == [
        "sim.launch.py: hardware_bridge: parameter arm_on_start is not in the description"]
    p = _plant(tmp_path, lambda t: t.replace(recorder, ""))
    assert problems(p, "sim") == ["sim.launch.py: lacks node bag_recorder"]
    p = _plant(tmp_path, lambda t: t.replace('executable="simulator"', 'executable="sim"'))
    assert problems(p, "sim") == [
        "sim.launch.py: simulator: executable 'sim', the description: 'simulator'"]
    p = _plant(tmp_path, lambda t: t.replace(tt, '"thrust_timeout": 12.5,'))
    assert problems(p, "sim") == [
        f"sim.launch.py: hardware_bridge: thrust_timeout = 12.5, the description: {tt[18:-1]}"]
    assert launch_files.main(["--check", str(tmp_path)]) == 1  # and it is not the generated text


def test_the_serial_link_option_sets_both_ends_and_the_default_sets_neither():
    """``Mode(link="serial")``: the simulator's board and the bridge speak the serial protocol
    on the runtime pty; the default link leaves both on their MAVLink defaults."""
    runtime = {"port": 14600, "bag": "b", "mocap": graph.ODOM, "servo_port": "dxl",
               "board_port": "/tmp/x/board"}
    serial = graph.Mode(simulated=True, runtime=runtime, link="serial")
    for name in ("simulator", "hardware_bridge"):
        values = graph.parameters(graph.by_name(name), serial)
        assert (values["transport"], values["serial_port"]) == ("serial", "/tmp/x/board")
        default = graph.parameters(graph.by_name(name), graph.Mode(simulated=True,
                                                                   runtime=runtime))
        assert "transport" not in default and "serial_port" not in default
    assert set(graph.LINK_OPTIONS["serial"]) == {"simulator", "hardware_bridge"}


@pytest.mark.parametrize("kind", ["sim", "robot"])
def test_every_launched_node_starts_with_the_arguments_launch_gives_it(kind, tmp_path):
    """What ``ros2 launch halo_ros <kind>.launch.py`` runs, short of the launch package: each
    Node's executable gets its file's parameters the way launch_ros passes them, passes the
    command-line check and builds its node on them, reading the robot and its section from
    ``config_file``. The one change: the board link of the simulator and the bridge on free
    ports (their defaults are the fixed 14600 other tests may hold)."""
    rclpy = pytest.importorskip("rclpy")
    import os
    import socket

    from halo_ros.core.config import ConfigError
    from halo_ros.nodes.bag_recorder import BagRecorder, parse_args
    from halo_ros.nodes.common import RosArgsLoader, check_ros_args

    path = LAUNCH / f"{kind}.launch.py"
    config = str(ROOT / "config" / "halo.yaml")
    mute = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mute.bind(("127.0.0.1", 0))
    free = {"simulator": "udpin:127.0.0.1:0",
            "hardware_bridge": f"udpout:127.0.0.1:{mute.getsockname()[1]}"}
    started, refused = [], []
    try:
        for name, launched in read_launch(path).items():
            exe = launched["executable"]
            args = launch_arguments(launched, launch_defaults(path), {"CONFIG": config},
                                    tmp_path)
            given = yaml.load(Path(args[-1]).read_text(),
                              Loader=RosArgsLoader)["/**"]["ros__parameters"]
            if exe in free:
                args += ["-p", f"mavlink_url:={free[exe]}"]
            ctx = rclpy.Context()
            try:
                check_ros_args([exe, *args])
                rclpy.init(args=[exe, *args], context=ctx,
                           domain_id=int(os.environ["ROS_DOMAIN_ID"]))
                if exe == "bag_recorder":
                    node = BagRecorder(parse_args(args), tmp_path / "bag", context=ctx)
                else:
                    node = node_class(setup_executables()[exe][0])(context=ctx)
                try:
                    assert node.get_name() == name
                    assert node.get_parameter("config_file").value == config
                    for key, want in given.items():
                        got = node.get_parameter(key).value
                        assert (list(got) if isinstance(want, list) else got) == want, key
                    started.append(name)
                finally:
                    runner = getattr(node, "runner", None)
                    if runner is not None:
                        runner.stop()
                    node.destroy_node()
            except ConfigError as exc:
                refused.append(f"{name}: {exc}")
            finally:
                ctx.try_shutdown()
    finally:
        mute.close()
    assert refused == []
    assert sorted(started) == sorted(read_launch(path))
