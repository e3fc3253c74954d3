"""The system's process graph, declared once: which executables run, with which parameters,
remappings and per-mode overrides, in which order, and when the graph is up.

One description, three uses:

- ``demo`` (DDS): every process of :data:`GRAPH` (the form optimizer only when the grasp is
  flown, ``mocap_bridge`` only with ``--mocap pose``), started in order, each with its
  ``parameters``, its ``simulated`` overrides (values of the ``demo`` section where they are
  :class:`Setting`), its ``runtime`` values (the demo's
  free UDP port, its output folder) and, with ``--sim-time``, its ``sim_time`` overrides; the
  mission gets the demo's mission values (the simulator's object, ``--short``). It waits for
  every :data:`READY` condition and the processes' ``services``, and stops the
  ``stop_first`` processes first.
- ``launch/sim.launch.py``: the same simulated graph without the runtime values (the nodes'
  default board link and bag folder, the simulator's own ``mocap_output``: odom, so no
  ``mocap_bridge``); launch argument ``sim_time`` switches the ``sim_time`` overrides.
- ``launch/robot.launch.py``: the onboard processes with their ``parameters`` only; the
  ground processes (the form optimizer) and the processes of a mocap input
  (``mocap_bridge``, for a pose-only mocap driver) with launch argument ``<name>:=true``.

The launch files are generated from this description (:mod:`halo_ros.tools.launch_files`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from halo_ros.tools.bag_logic import DEFAULT_TOPICS
from halo_ros.tools.demo_checks import DemoParams

SIM, ROBOT, GROUND = "sim", "robot", "ground"  # where a process runs
SUBSCRIBERS, PUBLISHERS = "subscribers", "publishers"
#: The demo's own node: counted where it subscribes.
DEMO = "demo"
#: The simulator's mocap outputs (``simulator.mocap_output``); the demo's ``--mocap``.
ODOM, POSE = "odom", "pose"
#: Follows the simulator's /clock under ``--sim-time``.
FOLLOWS_CLOCK: Mapping[str, bool] = {"use_sim_time": True}


@dataclass(frozen=True)
class Setting:
    """A parameter value taken from the ``demo`` section (:class:`DemoParams` field ``name``);
    left out when ``omit_zero`` and the setting is 0 (the node's own value stays)."""

    name: str
    omit_zero: bool = False


@dataclass(frozen=True)
class Process:
    """One executable of the graph (its node has the executable's name)."""

    executable: str
    where: str = ROBOT
    parameters: Mapping[str, Any] = field(default_factory=dict)   # every graph
    simulated: Mapping[str, Any] = field(default_factory=dict)    # demo and sim.launch.py
    sim_time: Mapping[str, bool] = field(default_factory=lambda: dict(FOLLOWS_CLOCK))
    # ^ --sim-time / sim_time:=true
    runtime: Mapping[str, str] = field(default_factory=dict)      # the demo: "{port}" templates
    args: tuple[str, ...] = ()        # the demo: arguments before --ros-args ("{bag}" templates)
    remappings: tuple[tuple[str, str], ...] = ()
    realtime: bool = False            # in the control loop: niceness 0 in the demo
    needed_by: str | None = None      # the experiment without which the demo leaves it out
    mocap: str | None = None          # runs only when the mocap stream is this (POSE)
    services: tuple[str, ...] = ()    # the demo waits for them
    mission_values: bool = False      # gets the demo's mission values
    stop_first: bool = False          # the demo stops it before the others

    @property
    def name(self) -> str:
        return self.executable


@dataclass(frozen=True)
class Ready:
    """The graph is up when ``topic`` has as many ``kind`` as the started ones of ``by``."""

    topic: str
    kind: str
    by: tuple[str, ...]

    def count(self, started: Iterable[str]) -> int:
        names = {*started, DEMO}
        return sum(1 for n in self.by if n in names)


#: Recorded in the simulated graph: the recorder's defaults and the simulator's object.
RECORDED = tuple(dict.fromkeys([*DEFAULT_TOPICS, "simulator/grasped", "simulator/object"]))

#: Every process, in start order (the recorder first, so it sees every stream from the start).
GRAPH: tuple[Process, ...] = (
    Process("bag_recorder", simulated={"topics": list(RECORDED), "progress_interval": 0.0},
            args=("-o", "{bag}"), stop_first=True),
    Process("simulator", where=SIM, realtime=True,
            runtime={"mavlink_url": "udpin:127.0.0.1:{port}", "mocap_output": "{mocap}"},
            sim_time={"publish_clock": True}),  # the time source; every other node follows
    Process("mocap_bridge", realtime=True, mocap=POSE),  # poses -> odom (docs/mocap.md)
    Process("hardware_bridge", realtime=True,
            runtime={"mavlink_url": "udpout:127.0.0.1:{port}"},
            simulated={"thrust_timeout": Setting("bridge_thrust_timeout")},
            services=("grippers/set",)),
    Process("flight_controller", realtime=True,
            simulated={"odom_timeout": Setting("controller_input_timeout"),
                       "joint_timeout": Setting("controller_input_timeout")},
            services=("flight_controller/arm", "flight_controller/set_parameters")),
    Process("transformation_planner",
            simulated={"speed_fraction": Setting("planner_speed_fraction", omit_zero=True)}),
    Process("form_optimizer", where=GROUND, needed_by="grasp",
            simulated={"use_joint_states": False},  # it optimises in the octagon
            services=("form_optimizer/optimize",)),
    Process("mission", mission_values=True, services=("mission/start",)),
)

#: When the simulated graph is up, besides the services: the recorder and the consumers have
#: subscribed (no mark or setpoint is lost), the planner publishes joint targets.
READY: tuple[Ready, ...] = (
    Ready("mission/phase", SUBSCRIBERS, ("bag_recorder", DEMO)),
    Ready("target_pose", SUBSCRIBERS, ("flight_controller", "bag_recorder")),
    Ready("target_form", SUBSCRIBERS, ("transformation_planner", "bag_recorder")),
    Ready("form_optimizer/object", SUBSCRIBERS, ("form_optimizer", "mission", "bag_recorder")),
    Ready("joint_targets", PUBLISHERS, ("transformation_planner",)),
    Ready("mocap/pose", SUBSCRIBERS, ("mocap_bridge",)),
)


#: ``demo --servos NAME``: who serves the joints, and the parameters that sets per process
#: (``"{servo_port}"``: the runtime pty path of the emulated bus). ``halo_board``: the emulated
#: link board (the defaults); ``dynamixel``: the simulator serves a Dynamixel bus on a pty, the
#: bridge drives it with its Dynamixel backend.
SERVO_OPTIONS: Mapping[str, Mapping[str, Mapping[str, Any]]] = {
    "halo_board": {},
    "dynamixel": {
        "simulator": {"servo_bus": "dynamixel", "dynamixel_pty": "{servo_port}"},
        # the emulated bus answers from a process that shares the machine: a longer wait;
        # the bus cycled at the link board's JointState rate (simulator feedback_rate,
        # 100 Hz) rather than the 50 Hz default: joint feedback as fresh as the board's
        "hardware_bridge": {"servo_backend": "dynamixel", "dynamixel.port": "{servo_port}",
                            "dynamixel.read_timeout_ms": 50.0, "joint_command_rate": 100.0},
    },
}


#: Who the bridge talks to the link board with, and the parameters that sets per process
#: (``"{board_port}"``: the runtime path of the board's pty). ``mavlink``: MAVLink 2 over UDP
#: (the defaults); ``serial``: the project's serial protocol (the reference link board's
#: firmware speaks it over USB or a UART) on a pty the simulator makes.
LINK_OPTIONS: Mapping[str, Mapping[str, Mapping[str, Any]]] = {
    "mavlink": {},
    "serial": {
        "simulator": {"transport": "serial", "serial_port": "{board_port}"},
        "hardware_bridge": {"transport": "serial", "serial_port": "{board_port}"},
    },
}


def by_name(name: str) -> Process:
    """The process ``name`` of :data:`GRAPH`."""
    return next(p for p in GRAPH if p.name == name)


def simulated(experiments: Iterable[str] | None = None, mocap: str = ODOM
              ) -> tuple[Process, ...]:
    """The simulated graph in start order with the simulator's ``mocap`` output; with
    ``experiments``, without the processes only an experiment not flown needs."""
    exps = None if experiments is None else set(experiments)
    return tuple(p for p in GRAPH if (exps is None or p.needed_by in (None, *exps))
                 and p.mocap in (None, mocap))


def onboard() -> tuple[Process, ...]:
    """The robot's graph (onboard and ground processes, the mocap bridge) in start order."""
    return tuple(p for p in GRAPH if p.where in (ROBOT, GROUND))


def optional(p: Process) -> bool:
    """On the robot, ``p`` starts only when asked (a ground process, a mocap input's)."""
    return p.where == GROUND or p.mocap is not None


@dataclass(frozen=True)
class Mode:
    """How a graph runs: simulated (with the demo's settings) or on the robot, on simulated
    time, with the demo's runtime values (None in a launch file)."""

    simulated: bool
    sim_time: bool = False
    demo: DemoParams = field(default_factory=DemoParams)
    mission_values: Mapping[str, Any] = field(default_factory=dict)
    runtime: Mapping[str, Any] | None = None
    servos: str = "halo_board"   # a key of SERVO_OPTIONS (its values need runtime's servo_port)
    link: str = "mavlink"        # a key of LINK_OPTIONS (its values need runtime's board_port)


def _value(v: Any, demo: DemoParams) -> Any:
    if isinstance(v, Setting):
        x = getattr(demo, v.name)
        return None if v.omit_zero and not x else x
    return v


def parameters(p: Process, mode: Mode) -> dict[str, Any]:
    """The parameter overrides of ``p`` in ``mode`` (beyond the config file). An empty list is
    left out (it has no type: the node's default stays)."""
    out: dict[str, Any] = dict(p.parameters)
    if mode.simulated:
        out.update((k, _value(v, mode.demo)) for k, v in p.simulated.items())
        if p.mission_values:
            out.update(mode.mission_values)
        if mode.runtime is not None:
            out.update((k, v.format(**mode.runtime)) for k, v in p.runtime.items())
            for options in (SERVO_OPTIONS[mode.servos], LINK_OPTIONS[mode.link]):
                out.update((k, v.format(**mode.runtime) if isinstance(v, str) else v)
                           for k, v in options.get(p.name, {}).items())
        if mode.sim_time:
            out.update(p.sim_time)
    return {k: v for k, v in out.items()
            if v is not None and not (isinstance(v, (list, tuple)) and not v)}


def arguments(p: Process, mode: Mode) -> list[str]:
    """The arguments of ``p`` before ``--ros-args`` (the demo's only)."""
    return [a.format(**mode.runtime) for a in p.args] if mode.simulated and mode.runtime \
        is not None else []


def services(processes: Iterable[Process]) -> tuple[str, ...]:
    """The services of ``processes``, in order."""
    return tuple(s for p in processes for s in p.services)
