"""The public interface as data: every topic and service, its type name, QoS kind and roles.

The one table the whole package reads. :mod:`halo_ros.nodes.interfaces` turns it into rclpy
types and QoS profiles for the nodes; the recorder's default topics, the player's robot-command
topics, the lock-step bag and the analysis's inputs are derived from it here, so a topic added
to :data:`_T` is recorded, replayed and analysed without another edit.

Names are relative (a namespace or a remap moves them), except ``/diagnostics``, which is
absolute because diagnostic_aggregator and rqt_robot_monitor read it there. The tables are
keyed by the name without its leading slash (:attr:`TopicSpec.key`). Types are
``pkg/msg/Name`` strings (rosbag2 spelling). No rclpy here: the core and the tools may import
this module.

QoS kinds:

- ``STREAM``: published reliable, keep-last :data:`STREAM_HISTORY`; subscribed best-effort
  keep-last 10 (matches reliable and best-effort publishers alike and never stalls a 200 Hz loop
  on a retransmission);
- ``COMMAND``: commands that must not be lost or reordered: reliable both ways, keep-last 10;
- ``LATCHED``: reliable, transient-local, depth 1: a late subscriber gets the last value.
"""

from __future__ import annotations

from dataclasses import dataclass

STREAM = "stream"
COMMAND = "command"
LATCHED = "latched"
KINDS = (STREAM, COMMAND, LATCHED)

#: Publisher history of a stream: 1 s at the 200 Hz control rate. A reliable subscriber that is
#: starved for a while (the bag recorder on a loaded machine) then catches up instead of losing
#: the samples the writer would drop from a shorter history; best-effort subscribers never wait.
STREAM_HISTORY = 200
#: Hz of ``flight_controller/payload_estimate`` while armed.
PAYLOAD_ESTIMATE_RATE = 10.0


@dataclass(frozen=True)
class QosRule:
    """A QoS profile as plain data: reliability, durability, keep-last depth."""

    reliability: str  # reliable | best_effort
    durability: str   # volatile | transient_local
    depth: int


#: What a publisher of each kind offers.
_RELIABLE = QosRule("reliable", "volatile", 10)
_LATCHED = QosRule("reliable", "transient_local", 1)
PUBLISHER_QOS = {
    STREAM: QosRule("reliable", "volatile", STREAM_HISTORY),
    COMMAND: _RELIABLE,
    LATCHED: _LATCHED,
}
#: What a subscription of each kind asks for.
SUBSCRIPTION_QOS = {
    STREAM: QosRule("best_effort", "volatile", 10),
    COMMAND: _RELIABLE,
    LATCHED: _LATCHED,
}


@dataclass(frozen=True)
class TopicSpec:
    """One topic of the public interface.

    ``record``: the bag recorder records it by default (and the lock-step bag carries it);
    ``commands_robot``: it moves or arms a robot, so a replay leaves it out unless asked;
    ``analysed``: the flight analysis reads it from a bag.
    ``source`` / ``sink``: comma-separated parts (or ``a or b``), each a node executable, a role
    (``user``, ``anyone``) or ``every node``; a node qualified in parentheses
    (``simulator (clock gate)``) has the endpoint only in that mode. On defaults, the nodes named
    (unqualified) are exactly the graph's publishers and subscribers; the visualizer, which
    reads everything, is left out of the sinks.
    """

    name: str
    type: str                 # pkg/msg/Name
    kind: str                 # STREAM, COMMAND or LATCHED
    source: str               # who publishes
    sink: str                 # who subscribes
    meaning: str
    depth: int | None = None  # overrides the kind's keep-last depth
    sub_depth: int | None = None  # overrides the subscription's depth only
    record: bool = True
    commands_robot: bool = False
    analysed: bool = False

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"topic {self.name}: kind {self.kind!r} not in {KINDS}")
        if self.type.count("/") != 2:
            raise ValueError(f"topic {self.name}: type {self.type!r} is not pkg/msg/Name")

    @property
    def type_name(self) -> str:
        """``pkg/Msg`` as in the docs (``sensor_msgs/JointState``)."""
        pkg, _, msg = self.type.split("/")
        return f"{pkg}/{msg}"

    @property
    def key(self) -> str:
        """The table key: the name without a leading slash (``diagnostics``)."""
        return self.name.lstrip("/")

    @property
    def path(self) -> str:
        """The absolute name in the root namespace (``/odom``), as in a bag."""
        return self.name if self.name.startswith("/") else "/" + self.name

    def offered(self) -> QosRule:
        """QoS a publisher of this topic offers."""
        q = PUBLISHER_QOS[self.kind]
        return q if self.depth is None else QosRule(q.reliability, q.durability, self.depth)

    def requested(self) -> QosRule:
        """QoS a subscription to this topic asks for."""
        q = SUBSCRIPTION_QOS[self.kind]
        d = self.sub_depth or self.depth
        return q if d is None else QosRule(q.reliability, q.durability, d)


@dataclass(frozen=True)
class ServiceSpec:
    """One service of the public interface."""

    name: str
    type: str                 # pkg/srv/Name
    source: str
    sink: str
    meaning: str
    depth: int = 10           # keep-last depth of requests (server) and responses (client)

    @property
    def type_name(self) -> str:
        """``pkg/Srv`` as in the docs (``std_srvs/Trigger``)."""
        pkg, _, srv = self.type.split("/")
        return f"{pkg}/{srv}"


#: Kinds of the reports on ``faults`` (each report reads ``<kind>: <detected>: <done>``).
ROTOR_LOSS = "rotor_loss"
TAKEOFF_REFUSED = "takeoff_refused"
JOINT_FEEDBACK_LOST = "joint_feedback_lost"
ODOM_LOST = "odom_lost"
SERVO_FAULT = "servo_fault"
TARGET_STREAM_LOST = "target_stream_lost"
BATTERY_LOW = "battery_low"
FAULT_KINDS = (ROTOR_LOSS, TAKEOFF_REFUSED, JOINT_FEEDBACK_LOST, ODOM_LOST, SERVO_FAULT,
               TARGET_STREAM_LOST, BATTERY_LOW)


def fault_kind(report: str) -> str:
    """The kind of a ``faults`` report ("" when it names none of :data:`FAULT_KINDS`)."""
    kind = report.split(":", 1)[0].strip()
    return kind if kind in FAULT_KINDS else ""


_T = [
    TopicSpec("odom", "nav_msgs/msg/Odometry", STREAM,
              "mocap_bridge or a mocap driver, simulator", "flight_controller, mission",
              "pose and twist of link 1 (`base_link`) in `world`", analysed=True),
    TopicSpec("mocap/pose", "geometry_msgs/msg/PoseStamped", STREAM,
              "mocap driver (vrpn_mocap, mocap4r2) or simulator (`mocap_output: pose`)",
              "mocap_bridge", "pose of the tracked body (`base_link`) in `world`, no twist"),
    TopicSpec("joint_states", "sensor_msgs/msg/JointState", STREAM, "hardware_bridge",
              "flight_controller, transformation_planner, form_optimizer, mission, "
              "simulator (clock gate)",
              "measured angles, names `joint1`...`joint8`", analysed=True),
    TopicSpec("target_pose", "geometry_msgs/msg/PoseStamped", STREAM, "user, mission",
              "flight_controller", "desired CoG position and base-link attitude in `world`",
              commands_robot=True, analysed=True),
    TopicSpec("rotor_thrusts", "std_msgs/msg/Float64MultiArray", STREAM, "flight_controller",
              "hardware_bridge", "thrust per rotor in N, link order", sub_depth=5,
              commands_robot=True, analysed=True),
    TopicSpec("wrench_cmd", "geometry_msgs/msg/WrenchStamped", STREAM, "flight_controller",
              "simulator (clock gate), anyone", "desired wrench at the CoG"),
    TopicSpec("flight_controller/payload_estimate", "geometry_msgs/msg/WrenchStamped", STREAM,
              "flight_controller", "analysis, anyone",
              "estimated payload weight at the CoG (`base_link` axes), 10 Hz"),
    TopicSpec("target_form", "sensor_msgs/msg/JointState", COMMAND, "user, mission",
              "transformation_planner", "goal joint angles", commands_robot=True),
    TopicSpec("joint_targets", "sensor_msgs/msg/JointState", COMMAND, "transformation_planner",
              "hardware_bridge, flight_controller", "interpolated joint targets at 20 Hz",
              depth=50,
              commands_robot=True),
    TopicSpec("form_optimizer/object", "geometry_msgs/msg/PolygonStamped", COMMAND,
              "user, mission", "form_optimizer, mission", "object outline (flat, 2-D)"),
    TopicSpec("form_optimizer/form", "sensor_msgs/msg/JointState", LATCHED, "form_optimizer",
              "mission", "the optimised form (the mission sends it on `target_form` when its "
              "sequence is there)"),
    TopicSpec("form_optimizer/grasp_pose", "geometry_msgs/msg/PoseStamped", LATCHED,
              "form_optimizer", "mission",
              "where the CoG and base heading must be to grasp (the mission flies there on "
              "`target_pose`)"),
    TopicSpec("form_optimizer/markers", "visualization_msgs/msg/MarkerArray", LATCHED,
              "form_optimizer", "RViz", "links, guards, contacts, object"),
    TopicSpec("flight_controller/armed", "std_msgs/msg/Bool", LATCHED, "flight_controller",
              "hardware_bridge, mission, simulator (clock gate), transformation_planner "
              "(parameter gate)",
              "the arm state the bridge follows", commands_robot=True, analysed=True),
    TopicSpec("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", STREAM, "every node",
              "diagnostic_aggregator, rqt_robot_monitor, anyone",
              "health, rates, saturation, link errors; statuses named `<node>: <what>`"),
    TopicSpec("grippers/command", "std_msgs/msg/UInt8MultiArray", COMMAND, "mission, user",
              "hardware_bridge", "per gripper 0 off / 1 on (one entry per gripper)",
              commands_robot=True),
    TopicSpec("grippers/state", "std_msgs/msg/UInt8MultiArray", STREAM, "hardware_bridge",
              "mission, anyone", "per gripper 0 off, 1 on, 2 on and holding; a change at "
              "once, else every `gripper_state_period`"),
    TopicSpec("mission/phase", "std_msgs/msg/String", LATCHED, "mission",
              "anyone (analysis keys on it)", "the phase now running", analysed=True),
    TopicSpec("imu", "sensor_msgs/msg/Imu", STREAM, "hardware_bridge", "flight_controller",
              "board IMU of `base_link`: rates rad/s, specific force m/s^2 (FLU), 400 Hz, "
              "no orientation (not recorded by default: name it in the recorder's topics)",
              record=False),
    TopicSpec("simulator/ground_truth", "nav_msgs/msg/Odometry", STREAM, "simulator",
              "analysis only (no robot node)",
              "the plant's true `base_link` pose and twist in `world` at the mocap rate (also "
              "while mocap is lost), no noise", analysed=True),
    TopicSpec("simulator/faults", "std_msgs/msg/String", LATCHED, "simulator",
              "analysis only (no robot node)",
              "each injected fault (`simulator.fault_*`) as it strikes and ends, and the "
              "boards' failsafe steps", depth=20, analysed=True),
    # live view
    TopicSpec("visualizer/markers", "visualization_msgs/msg/MarkerArray", STREAM, "visualizer",
              "RViz, Foxglove", "the robot live: links, rotors and thrusts, guards, grippers, "
              "CoG, target, object, grasp form, trail (`world`, `base_link`)", depth=10,
              record=False),
    TopicSpec("visualizer/tracking_error", "std_msgs/msg/Float64MultiArray", STREAM,
              "visualizer", "Foxglove, anyone",
              "[CoG position error m, attitude error rad] against `target_pose`", record=False),
    TopicSpec("faults", "std_msgs/msg/String", COMMAND, "flight_controller, "
              "transformation_planner", "mission, anyone",
              "one report per detected fault, `<kind>: <detected>: <done>` (kinds: "
              f"{', '.join(FAULT_KINDS)})", depth=50),
    TopicSpec("battery", "sensor_msgs/msg/BatteryState", STREAM, "hardware_bridge",
              "flight_controller, anyone",
              "the flight pack from the ESC telemetry: voltage V (the ESCs' mean input), "
              "current A (their sum), `cell_voltage` empty; NaN where the ESCs do not measure"),
]
_S = [
    ServiceSpec("form_optimizer/optimize", "std_srvs/srv/Trigger", "user, mission",
                "form_optimizer", "optimise for the latest outline"),
    ServiceSpec("flight_controller/arm", "std_srvs/srv/SetBool", "user, mission",
                "flight_controller", "no thrust is ever sent while disarmed", depth=100),
    ServiceSpec("flight_controller/land", "std_srvs/srv/Trigger", "user", "flight_controller",
                "land where it is now (level, land_speed, disarm at touchdown), whatever "
                "target_pose says; refused while disarmed"),
    ServiceSpec("grippers/set", "std_srvs/srv/SetBool", "mission, user", "hardware_bridge",
                "all magnet grippers on / off"),
    ServiceSpec("mission/start", "std_srvs/srv/Trigger", "user", "mission",
                "run the configured experiment(s)"),
    ServiceSpec("mission/abort", "std_srvs/srv/Trigger", "user", "mission",
                "stop: hold, land where it is, disarm"),
    ServiceSpec("mission/pause", "std_srvs/srv/Trigger", "user", "mission",
                "hold the current setpoint"),
    ServiceSpec("mission/resume", "std_srvs/srv/Trigger", "user", "mission",
                "go on after a pause"),
]

#: Every public topic, by name, in table order.
TOPICS: dict[str, TopicSpec] = {t.key: t for t in _T}
#: Every public service, by name, in table order.
SERVICES: dict[str, ServiceSpec] = {s.name: s for s in _S}

#: The phase topic older demos published; the analysis reads it when a bag has no
#: ``mission/phase``, and the recorder records it.
LEGACY_PHASE_TOPIC = "demo/phase"
#: Recorded besides the table: the legacy phase marks and the simulation clock.
EXTRA_RECORDED = (LEGACY_PHASE_TOPIC, "/clock")


def recorded_topics(topics: dict[str, TopicSpec] | None = None) -> tuple[str, ...]:
    """The recorder's default topics: every recordable table topic, then
    :data:`EXTRA_RECORDED`."""
    table = TOPICS if topics is None else topics
    return (*(t.name for t in table.values() if t.record), *EXTRA_RECORDED)


def command_topics(topics: dict[str, TopicSpec] | None = None) -> tuple[str, ...]:
    """Topics that move or arm a robot (a replay leaves them out unless asked)."""
    table = TOPICS if topics is None else topics
    return tuple(t.name for t in table.values() if t.commands_robot)


def analysed_topics(topics: dict[str, TopicSpec] | None = None) -> tuple[str, ...]:
    """Topics the flight analysis reads, then the legacy phase topic."""
    table = TOPICS if topics is None else topics
    return (*(t.name for t in table.values() if t.analysed), LEGACY_PHASE_TOPIC)


def markdown_table() -> str:
    """The interface table of docs/interfaces.md, from :data:`TOPICS` and :data:`SERVICES`."""
    rows = ["| name | type | from → to | meaning |", "|---|---|---|---|"]
    for t in TOPICS.values():
        extra = ", transient-local" if t.kind == LATCHED else ""
        rows.append(f"| `{t.name}` | {t.type_name}{extra} | {t.source} → {t.sink} | "
                    f"{t.meaning} |")
    for s in SERVICES.values():
        rows.append(f"| `{s.name}` | {s.type_name} (service) | {s.source} → {s.sink} | "
                    f"{s.meaning} |")
    return "\n".join(rows)
