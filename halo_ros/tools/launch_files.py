"""``launch/sim.launch.py`` and ``launch/robot.launch.py``, generated from the process graph.

``python -m halo_ros.tools.launch_files [--check] [DIR]`` writes both files into ``DIR``
(default: the checkout's ``launch/``); ``--check`` only compares and exits 1 when one differs.
The simulated graph's :class:`~halo_ros.tools.process_graph.Setting` values and the mission's
values come from the ``demo``, ``simulator`` and ``mission`` sections of ``config`` (default
the checkout's ``config/halo.yaml``), resolved when the files are generated. The files use the
standard ``launch`` / ``launch_ros`` API; each node gets ``config_file`` = the installed
halo.yaml (the node reads the robot and its own section from it, as under ``demo``), then its
overrides. halo.yaml is not given as a ROS parameter file: its shared ``robot`` block would
reach every node as ``robot.*`` overrides, which the nodes refuse (the robot is read from
``config_file`` only).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from halo_ros.core.config import Config, load_config
from halo_ros.core.params import build
from halo_ros.tools import process_graph as graph
from halo_ros.tools.demo_checks import DemoParams, mission_values_from_simulator

LAUNCH_DIR = Path(__file__).resolve().parent.parent.parent / "launch"
SIM_TIME = "sim_time"  # sim.launch.py's launch argument: the --sim-time overrides

HEADER = '''"""`ros2 launch halo_ros {file}`{usage}

{what}

Generated from halo_ros/tools/process_graph.py by `python -m halo_ros.tools.launch_files`:
edit the description and regenerate, not this file.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
{conditions}from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

CONFIG = os.path.join(get_package_share_directory("halo_ros"), "config", "halo.yaml")


def generate_launch_description():
    return LaunchDescription([
'''


class Name:
    """A Python name (``CONFIG``) as a value in a generated file."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __repr__(self) -> str:
        return self.name


#: The config_file every node of a launch file gets: the installed halo.yaml.
CONFIG_FILE = Name("CONFIG")


class Arg:
    """A ``LaunchConfiguration(name)`` value in a generated file."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __repr__(self) -> str:
        return f'LaunchConfiguration("{self.name}")'


def _value(v: Any, indent: int) -> str:
    text = repr(v) if not isinstance(v, (list, tuple)) else repr(list(v))
    if isinstance(v, str):
        text = f'"{v}"' if '"' not in v else text
    if isinstance(v, (list, tuple)) and indent + len(text) > 90:
        pad = " " * (indent + 4)
        return "[\n" + "".join(f"{pad}{_value(x, indent + 4)},\n" for x in v) + " " * indent + "]"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x, indent) for x in v) + "]"
    return text


def _node(p: graph.Process, params: dict[str, Any], condition: str | None = None) -> str:
    i = " " * 12
    lines = ["        Node(", f'{i}package="halo_ros",', f'{i}executable="{p.executable}",',
             f'{i}name="{p.name}",']
    lines.append(f"{i}parameters=[{{")
    lines += [f'{i}    "{k}": {_value(v, 16)},'
              for k, v in {"config_file": CONFIG_FILE, **params}.items()]
    lines.append(f"{i}}}],")
    lines.append(f"{i}remappings={_value([tuple(r) for r in p.remappings], 12)},")
    if condition:
        lines.append(f"{i}condition=IfCondition(LaunchConfiguration(\"{condition}\")),")
    lines += [f'{i}output="screen",', "        ),"]
    return "\n".join(lines) + "\n"


def _argument(name: str, default: str, description: str) -> str:
    return (f'        DeclareLaunchArgument(\n            "{name}", default_value="{default}",\n'
            f'            description="{description}"),\n')


def sim_mode(config: Config) -> graph.Mode:
    """The simulated graph's mode of ``config`` (no runtime values; wall clock)."""
    demo = build(DemoParams, config.node_params("demo"), "demo")
    return graph.Mode(simulated=True, demo=demo,
                      mission_values=mission_values_from_simulator(
                          config.node_params("simulator")))


def sim_launch(config: Config) -> str:
    """The text of ``sim.launch.py``."""
    mode = sim_mode(config)
    out = HEADER.format(file="sim.launch.py", usage=" [sim_time:=true]", conditions="",
                        what="The simulated system as `demo` runs it over DDS, on the nodes' "
                             "default board link\nand bag folder.")
    out += _argument(SIM_TIME, "false", "true: the simulator publishes /clock, the others run "
                     "on it")
    for p in graph.simulated():
        params = graph.parameters(p, mode)
        params.update((k, Arg(SIM_TIME)) for k in p.sim_time)
        out += _node(p, params)
    return out + "    ])\n"


def robot_launch() -> str:
    """The text of ``robot.launch.py``."""
    mode = graph.Mode(simulated=False)
    asked = [p for p in graph.onboard() if graph.optional(p)]

    def why(p: graph.Process) -> str:
        return "a ground process" if p.where == graph.GROUND else \
            f"for a {p.mocap}-only mocap driver: docs/mocap.md"

    out = HEADER.format(file="robot.launch.py",
                        usage="".join(f" [{p.name}:=true]" for p in asked),
                        conditions="from launch.conditions import IfCondition\n"
                        if asked else "",
                        what="The robot's onboard processes"
                        + "".join(f";\n{p.name} ({why(p)}) with {p.name}:=true"
                                  for p in asked) + ".")
    for p in asked:
        out += _argument(p.name, "false", f"true: start {p.name} too ({why(p)})")
    for p in graph.onboard():
        out += _node(p, graph.parameters(p, mode), p.name if graph.optional(p) else None)
    return out + "    ])\n"


def generated(config: Config | None = None) -> dict[str, str]:
    """File name -> text of both launch files."""
    config = config or load_config(str(LAUNCH_DIR.parent / "config" / "halo.yaml"))
    return {"sim.launch.py": sim_launch(config), "robot.launch.py": robot_launch()}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m halo_ros.tools.launch_files",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("dir", nargs="?", default=str(LAUNCH_DIR))
    ap.add_argument("--check", action="store_true", help="compare only; exit 1 on a difference")
    args = ap.parse_args(argv)
    out, stale = Path(args.dir), []
    for name, text in generated().items():
        path = out / name
        if args.check:
            if not path.is_file() or path.read_text() != text:
                stale.append(str(path))
        else:
            out.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
    for path in stale:
        print(f"{path} differs from the process graph", file=sys.stderr)
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
