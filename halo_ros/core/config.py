"""Load and validate ``config/halo.yaml``: the robot, the data sections and the node overrides.

The file is a ROS 2 parameter file (layout: docs/configuration.md):

- ``/**: ros__parameters:`` holds what all nodes share: the ``robot`` block
  (:class:`RobotParams`);
- data sections no node declares as parameters: ``key_forms`` and ``object_samples``, and
  ``dynamixel`` (the servo bus, :data:`SECTION_SCHEMAS`);
- ``grasp_object`` (:class:`GraspObjectParams`, the object of the grasp experiment, read by the
  simulator, the mission and the form optimizer) and a section per node hold only the values
  that differ from the schema defaults.

Every schema is a dataclass of :func:`~halo_ros.core.params.param` fields; :data:`NODE_SCHEMAS`
names the schema of each node section (from the installed entry points that setup.py writes).
Loading never imports rclpy.
"""

from __future__ import annotations

import contextlib
import importlib
import math
import os
import sys
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import yaml

try:  # a sourced ROS workspace; absent in a plain venv
    # module level, an optional dependency
    from ament_index_python.packages import get_package_share_directory  # import ok
except ImportError:  # pragma: no cover - depends on the environment
    get_package_share_directory = None

from halo_ros.core.params import ConfigError, as_values, build, check_fields, param, specs

__all__ = [
    "DATA_SECTIONS",
    "GRASP_OBJECT_KEYS",
    "GRASP_OBJECT_READERS",
    "NODE_SCHEMAS",
    "SCHEMA_GROUP",
    "SECTION_SCHEMAS",
    "Config",
    "ConfigError",
    "GraspObjectParams",
    "RobotParams",
    "config_from_dict",
    "default_config_path",
    "load_config",
    "node_schema",
    "robot_from_dict",
]

PACKAGE = "halo_ros"
SHARED = "/**"

#: The entry-point group naming each node's parameter schema (written by setup.py from its
#: EXECUTABLES table; pip wheel, pip editable and colcon installs all record it).
SCHEMA_GROUP = "halo_ros.node_schemas"


class _NodeSchemas(Mapping[str, str]):
    """Node name -> its schema ``"module:Class"``, read once from the installed distribution's
    :data:`SCHEMA_GROUP` entry points (stdlib metadata: no rclpy, no schema imported)."""

    def __init__(self) -> None:
        self._table: dict[str, str] | None = None

    def _load(self) -> dict[str, str]:
        if self._table is None:
            try:
                dist = metadata.distribution(PACKAGE)
            except metadata.PackageNotFoundError:
                dist = None
            points = dist.entry_points.select(group=SCHEMA_GROUP) if dist is not None else ()
            table = {ep.name: ep.value for ep in points}
            if not table:
                raise ConfigError(f"{PACKAGE} is not installed (no '{SCHEMA_GROUP}' entry "
                                  f"points): pip install -e . or colcon build")
            self._table = table
        return self._table

    def __getitem__(self, node: str) -> str:
        return self._load()[node]

    def __iter__(self) -> Iterator[str]:
        return iter(self._load())

    def __len__(self) -> int:
        return len(self._load())


#: The parameter schema of each node section of halo.yaml ("module:Class", imported on demand
#: by :func:`node_schema`; the node module names the same class as ``PARAMS``), derived from
#: the installed entry points: setup.py's ``EXECUTABLES`` is the one table of the nodes.
NODE_SCHEMAS: Mapping[str, str] = _NodeSchemas()
GRASP_OBJECT_SECTION = "grasp_object"
#: Sections with a schema that no node declares as its parameters: read by the nodes that use
#: them (the Dynamixel bus: the bridge's dynamixel servo backend, the simulator, halo_hw).
SECTION_SCHEMAS: dict[str, str] = {
    "dynamixel": "halo_ros.hardware.dynamixel:DynamixelParams",
}
#: Sections that hold data, not node parameters.
DATA_SECTIONS = ("key_forms", "object_samples", GRASP_OBJECT_SECTION, *SECTION_SCHEMAS)


def node_schema(node: str) -> type:
    """The schema dataclass of ``node``'s section (:data:`NODE_SCHEMAS`, or
    :data:`SECTION_SCHEMAS` for a data section with a schema)."""
    module, name = {**NODE_SCHEMAS, **SECTION_SCHEMAS}[node].split(":")
    return getattr(importlib.import_module(module), name)


@dataclass(frozen=True)
class RobotParams:
    """HALO's description (the ``robot`` block of halo.yaml). Lengths m, masses kg, angles rad,
    thrust N. The defaults are HALO's; a robot with another ``n_links`` gives its own
    ``tilt_signs``, ``spin_dirs`` and grippers."""

    n_links: int = param(8, lo=3, hi=16, desc="links (= joints = rotors) of the closed ring")
    link_length: float = param(0.6, lo=0.05, hi=3.0, unit="m", desc="joint-to-joint length")
    joint_min: float = param(-math.pi / 2, lo=-math.pi, hi=math.pi, unit="rad",
                             desc="lower end of every joint's range")
    joint_max: float = param(math.pi / 2, lo=-math.pi, hi=math.pi, unit="rad",
                             desc="upper end of every joint's range")
    rotor_tilt: float = param(math.radians(20.0), lo=0.0, hi=1.5, unit="rad",
                              desc="rotor tilt from the link's vertical")
    tilt_axis: str = param("lateral", choices=("lateral", "longitudinal"),
                           desc="axis the rotors tilt about: lateral (link y) or longitudinal "
                                "(link x)")
    tilt_signs: tuple[int, ...] = param([1, -1, 1, -1, 1, -1, 1, -1], lo=-1, hi=1,
                                        desc="tilt direction per rotor, +1 or -1")
    spin_dirs: tuple[int, ...] = param([1, -1, 1, -1, 1, -1, 1, -1], lo=-1, hi=1,
                                       desc="spin per rotor: +1 CCW seen from above, -1 CW")
    thrust_min: float = param(0.0, lo=0.0, hi=50.0, unit="N", desc="least rotor thrust")
    thrust_max: float = param(16.5, lo=0.1, hi=50.0, unit="N", desc="largest rotor thrust")
    guard_radius: float = param(0.19, lo=0.01, hi=1.0, unit="m",
                                desc="collision circle radius at the rotor")
    link_mass: float = param(0.85, lo=0.01, hi=10.0, unit="kg",
                             desc="mass per link, at the link midpoint")
    kappa: float = param(0.016, lo=0.0, hi=0.1, unit="m",
                         desc="rotor drag-torque / thrust ratio")
    servo_speed: float = param(1.0, lo=0.01, hi=20.0, unit="rad/s", desc="joint servo speed")
    gravity: float = param(9.80665, lo=9.7, hi=9.9, unit="m/s^2", desc="gravity")
    gripper_links: tuple[int, ...] = param([1, 2, 3, 4, 5, 6, 7, 8], lo=1, hi=16,
                                           desc="link (1-based) each gripper hangs under")
    gripper_offsets: tuple[float, ...] = param([0.6] * 8, lo=0.0, hi=3.0, unit="m",
                                               desc="gripper k's distance from its link's "
                                                    "start")
    battery_cells: int = param(6, lo=0, hi=16,
                               desc="LiPo cells in series of the flight pack (6S: 25.2 V full; "
                                    "0 = no battery monitoring)")

    def __post_init__(self) -> None:
        check_fields(self, "robot")
        n = self.n_links
        for key in ("tilt_signs", "spin_dirs"):
            signs = getattr(self, key)
            if len(signs) != n:
                raise ConfigError(f"robot.{key}: has {len(signs)} entries but n_links is {n}")
            if any(s not in (-1, 1) for s in signs):
                raise ConfigError(f"robot.{key}: entries must be +1 or -1, got {list(signs)}")
        if not self.joint_min < self.joint_max:
            raise ConfigError(f"robot.joint_max: joint range is empty: joint_min="
                              f"{self.joint_min} >= joint_max={self.joint_max}")
        if not self.thrust_min < self.thrust_max:
            raise ConfigError(f"robot.thrust_max: thrust range must satisfy thrust_min < "
                              f"thrust_max, got [{self.thrust_min}, {self.thrust_max}]")
        links, offsets = self.gripper_links, self.gripper_offsets
        if not links:
            raise ConfigError("robot.gripper_links: needs at least one gripper")
        if len(links) != len(offsets):
            raise ConfigError(f"robot.gripper_offsets: has {len(offsets)} entries but "
                              f"gripper_links has {len(links)}")
        if any(not 1 <= k <= n for k in links):
            raise ConfigError(f"robot.gripper_links: links are 1-based and must be in 1..{n}, "
                              f"got {list(links)}")
        if any(not 0.0 <= s <= self.link_length for s in offsets):
            raise ConfigError(f"robot.gripper_offsets: offsets must be in [0, link_length], "
                              f"got {list(offsets)}")
        weight = self.total_mass * self.gravity
        lift = n * self.thrust_max * math.cos(self.rotor_tilt)
        if weight >= lift:
            raise ConfigError(f"robot.link_mass: the ring's weight {weight:.4g} N "
                              f"(n_links x link_mass x gravity) is not below its rotors' lift "
                              f"{lift:.4g} N (n_links x thrust_max x cos rotor_tilt): the "
                              f"controller would command full thrust whatever the robot weighs")

    @property
    def total_mass(self) -> float:
        """Total mass, kg."""
        return self.n_links * self.link_mass

    def replace(self, **changes: Any) -> RobotParams:
        """A validated copy with some fields changed."""
        return build(RobotParams, changes, "robot", base=self)


@dataclass(frozen=True)
class GraspObjectParams:
    """The object of the grasp experiment (the ``grasp_object`` section of halo.yaml): one
    description read by the simulator (the object it simulates), the mission (where it flies to
    grasp) and the form optimizer (mass and CoG). The defaults are the paper's 1.25 kg object
    (Sec. V-B) as the ``demo`` sample outline. Each reader holds these as its ``object_*`` /
    ``grasp_height`` parameters (:data:`GRASP_OBJECT_KEYS`): their values come from here
    unless a ``-p`` override changes one node's copy."""

    sample: str = param("demo", desc="object_samples outline of the object ('' = none: the "
                                     "simulator has no object, the mission takes the latest "
                                     "outline on form_optimizer/object)")
    position: tuple[float, float] = param([1.4, 0.0], lo=-100.0, hi=100.0, length=2, unit="m",
                                          desc="world xy of the outline's origin")
    yaw: float = param(0.0, lo=-math.pi, hi=math.pi, unit="rad",
                       desc="world yaw of the outline")
    height: float = param(0.05, lo=0.0, hi=1.0, unit="m",
                          desc="object thickness (it lies on the ground: top at ground_z + this)")
    mass: float = param(1.25, lo=0.01, hi=5.0, unit="kg",
                        desc="object mass (the robot lifts at most about 5 kg)")
    cog: tuple[float, ...] = param([], kind="float[]", lo=-100.0, hi=100.0, unit="m",
                                   desc="[x, y] object CoG in the outline frame ([] = area "
                                        "centroid)")
    grasp_height: float = param(0.25, lo=0.0, hi=2.0, unit="m",
                                desc="gripper (ring) height above the object's top to grasp")

    def __post_init__(self) -> None:
        check_fields(self, GRASP_OBJECT_SECTION)
        if len(self.cog) not in (0, 2):
            raise ConfigError(f"{GRASP_OBJECT_SECTION}.cog: must be [x, y] or [], got "
                              f"{list(self.cog)}")


#: grasp_object key -> the parameter that holds it in a reader's schema.
GRASP_OBJECT_KEYS = {"sample": "object_sample", "position": "object_position",
                     "yaw": "object_yaw", "height": "object_height", "mass": "object_mass",
                     "cog": "object_cog", "grasp_height": "grasp_height"}
#: node -> the grasp_object keys it reads.
GRASP_OBJECT_READERS = {"simulator": tuple(GRASP_OBJECT_KEYS), "mission": tuple(GRASP_OBJECT_KEYS),
                        "form_optimizer": ("mass", "cog")}


@dataclass(frozen=True)
class Config:
    """A loaded configuration: the robot, the grasp object and the raw parameter dict of each
    node and data section."""

    robot: RobotParams
    shared: dict[str, Any] = field(default_factory=dict)
    nodes: dict[str, dict[str, Any]] = field(default_factory=dict)
    path: str = ""
    grasp_object: GraspObjectParams = field(default_factory=GraspObjectParams)

    def node_params(self, node: str) -> dict[str, Any]:
        """Parameters for ``node``: the shared ones (minus ``robot``), the grasp object's values
        it reads (:data:`GRASP_OBJECT_READERS`), overlaid by its section."""
        merged = {k: v for k, v in self.shared.items() if k != "robot"}
        obj = as_values(self.grasp_object)
        merged.update({GRASP_OBJECT_KEYS[k]: obj[k] for k in GRASP_OBJECT_READERS.get(node, ())})
        merged.update(self.nodes.get(node, {}))
        return merged


def robot_from_dict(data: dict[str, Any]) -> RobotParams:
    """Validate a ``robot`` mapping and build :class:`RobotParams` (missing keys take defaults)."""
    if not isinstance(data, dict):
        raise ConfigError(f"robot: must be a mapping, got {type(data).__name__}")
    return build(RobotParams, data, "robot")


def installed_share_paths(*parts: str) -> list[Path]:
    """``share/halo_ros/<parts>`` of every installation that may hold it, in the order to try:
    the ament index's, ``sys.prefix``'s, then each ``AMENT_PREFIX_PATH`` prefix's."""
    out = []
    with contextlib.suppress(Exception):  # the package may not be in the ament index
        if get_package_share_directory is not None:
            out.append(Path(get_package_share_directory(PACKAGE), *parts))
    out.append(Path(sys.prefix, "share", PACKAGE, *parts))
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if prefix:
            out.append(Path(prefix, "share", PACKAGE, *parts))
    return out


def default_config_path() -> Path:
    """The halo.yaml a node reads when no ``config_file`` is given.

    Run from a source checkout (an editable install, or PYTHONPATH): the checkout's
    ``config/halo.yaml``, so an edit takes effect at once. Installed (colcon, pip): the installed
    ``share/halo_ros/config/halo.yaml``.
    """
    source = Path(__file__).resolve().parents[2]
    if (source / "package.xml").is_file() and (source / "config" / "halo.yaml").is_file():
        return source / "config" / "halo.yaml"
    candidates = installed_share_paths("config", "halo.yaml")
    candidates.append(source / "config" / "halo.yaml")
    for c in candidates:
        if c.is_file():
            return c
    raise ConfigError("config: halo.yaml not found in " + ", ".join(str(c) for c in candidates))


#: libyaml's safe loader when PyYAML has it (about 10x faster than the pure-Python one).
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def load_config(path: str | os.PathLike | None = None) -> Config:
    """Read and validate a configuration file (default: :func:`default_config_path`)."""
    p = Path(path) if path else default_config_path()
    try:
        with open(p, encoding="utf-8") as f:
            raw = yaml.load(f, Loader=_YAML_LOADER)
    except OSError as exc:
        raise ConfigError(f"config: cannot read {p}: {exc}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"config: {p} is not valid YAML: {exc}") from exc
    return config_from_dict(raw, str(p))


def config_from_dict(raw: Any, path: str = "<dict>") -> Config:
    """Validate an already-parsed parameter-file mapping: the robot block, the grasp object,
    section names (a node of :data:`NODE_SCHEMAS` or a data section) and that no node section
    restates a grasp-object value (each node's own values are validated by its schema when
    the node starts, and by test_param_schemas for the shipped file)."""
    if not isinstance(raw, dict):
        raise ConfigError(f"config: {path} must be a mapping of node sections")
    sections: dict[str, dict[str, Any]] = {}
    for name, body in raw.items():
        if not isinstance(body, dict) or not isinstance(body.get("ros__parameters", {}), dict):
            raise ConfigError(f"{name}: section must hold a 'ros__parameters' mapping")
        sections[name] = body.get("ros__parameters", {}) or {}
    shared = sections.pop(SHARED, {})
    unknown = sorted(set(sections) - set(NODE_SCHEMAS) - set(DATA_SECTIONS))
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown section (known: {SHARED}, "
                          f"{', '.join([*NODE_SCHEMAS, *DATA_SECTIONS])})")
    if "robot" not in shared:
        raise ConfigError(f"robot: {path} has no '/**: ros__parameters: robot:' block (a robot "
                          f"flown on defaults it was not described with is refused)")
    robot = robot_from_dict(shared["robot"])
    obj = build(GraspObjectParams, sections.get(GRASP_OBJECT_SECTION, {}), GRASP_OBJECT_SECTION)
    for node, keys in GRASP_OBJECT_READERS.items():
        for k in keys:
            if GRASP_OBJECT_KEYS[k] in sections.get(node, {}):
                raise ConfigError(f"{node}.{GRASP_OBJECT_KEYS[k]}: the grasp object is "
                                  f"described once, in {GRASP_OBJECT_SECTION}.{k}")
    return Config(robot=robot, shared=shared, nodes=sections, path=path, grasp_object=obj)


def check_file(text: str) -> list[str]:
    """Problems of a halo.yaml's text, one line each (empty = none): what :func:`config_from_dict`
    refuses, and in every node section and in ``grasp_object`` a key unknown to the schema, a
    value of the wrong kind or range, a value equal to the schema default (a default is written
    once, in the schema) and a key without a comment on its line giving the reason."""
    try:
        raw = yaml.load(text, Loader=_YAML_LOADER)
        config_from_dict(raw)
    except (ConfigError, yaml.YAMLError) as exc:
        return [str(exc).splitlines()[0]]
    problems = []
    for node in (*NODE_SCHEMAS, *SECTION_SCHEMAS, GRASP_OBJECT_SECTION):
        section = (raw.get(node) or {}).get("ros__parameters") or {}
        if not section:
            continue
        schema = GraspObjectParams if node == GRASP_OBJECT_SECTION else node_schema(node)
        sp = specs(schema)
        try:
            build(schema, section, node)
        except ConfigError as exc:
            problems.append(str(exc))
        for key, value in section.items():
            if key not in sp:
                continue
            try:
                v = sp[key].coerce(value, node)
            except ConfigError:
                continue  # reported by build
            if v == sp[key].default:
                problems.append(f"{node}.{key}: restates its schema default {value!r} (a default "
                                f"is written once, in the schema)")
            if not _commented(text, node, key):
                problems.append(f"{node}.{key}: needs a comment on its line giving the reason")
    return problems


def _commented(text: str, section: str, key: str) -> bool:
    """Whether ``key``'s line inside top-level ``section`` of ``text`` carries a # comment."""
    inside = False
    for line in text.splitlines():
        if line and not line[0].isspace() and not line.startswith("#"):
            inside = line.split(":")[0].strip().strip("'\"") == section
            continue
        if inside and line.strip().startswith(f"{key}:"):
            return "#" in line
    return False
