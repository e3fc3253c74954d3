"""The mission as a clocked state machine (no ROS, no clock): the paper's two experiments (Sec. V).

:class:`MissionCore` sequences one flight; the ``mission`` node and the lock-step run
(:mod:`halo_ros.tools.lockstep`) drive the same core. Every call takes ``now`` (s, the caller's
clock: the node clock, or simulated time); ``step(now, obs)`` takes what the robot reports
(:class:`MissionObs`) and returns what the mission asks for (:class:`MissionCommands`).

Phases (names as published on ``mission/phase``; the analysis keys on them):

1. ``takeoff``: odom and joint_states flowing without a gap > ``steady_gap`` for ``steady_time``
   s, arm (``flight_controller/arm``), climb to ``hover_height`` (CoG, m); ``hover``
   (``settle`` s);
2. experiment ``transformation``: ``transform: <form> (k/N)`` through the key forms of the
   ``key_forms`` section (each held
   ``key_form_hold`` s);
3. experiment ``grasp``: ``optimize form`` for the object outline (the configured one is sent on
   ``form_optimizer/object``; without one, the latest outline seen there), ``transform: grasp
   form``, ``fly to object`` (CoG over the grasp pose, base heading from the optimiser),
   ``descend`` to the grasp height, ``grasp`` (``grippers/set`` true, every gripper reporting 2 =
   holding on ``grippers/state`` within ``grasp_timeout``), ``payload feed-forward`` (the
   flight controller's ``payload_mass`` / ``payload_offset``), ``lift``, ``hover with object``
   (``object_hover`` s), ``put down`` (feed-forward off once the object rests), ``release``
   (``grippers/command`` all 0, every gripper 0 within ``release_timeout``), ``return``;
4. ``land`` (touchdown: CoG within ``landed_height`` of its take-off height, slower than
   ``landed_speed``), ``disarm``, ``done``.

Each phase has a precondition (checked when it starts) and a timeout (``phase_timeout`` plus the
time its planned moves and holds take); each wait inside a phase has its own timeout. A failed
precondition, a timeout, a refused request, stale odom / joint_states (``input_timeout``), a
disarm in flight, an object dropped while carried or the CoG farther than
``max_tracking_error`` from its setpoint for ``tracking_timeout`` (the robot is not following:
an unstable loop, a snag, a wrong model) aborts the mission with the reason.

Faults (reports on ``faults``, :attr:`MissionObs.faults`; kinds in
:data:`~halo_ros.core.interface_spec.FAULT_KINDS`): each is logged and counted in the
diagnostics (``faults``, ``last_fault``); a rotor loss in flight aborts at once
(``rotor_loss_action`` ``land``) or lets the current phase finish and aborts before the next
one (``finish_phase``: the diagnostics are WARN with the landing due meanwhile); every other
fault (take-off refused, lost joint feedback or odom, a stuck servo) aborts at once. A fault's
abort holds for no time (``abort: hold`` lasts 0 s). The abort's landing also ends when the
flight controller disarms (its failsafe landed the robot).

Abort (also ``mission/abort``): ``abort: hold`` (the current setpoint, ``abort_hold`` s),
``abort: land`` where it is, ``abort: disarm``, then the grippers are switched off (a carried
object stays held until the robot is on the ground and disarmed), ``aborted``. On the ground it
only disarms. Pause holds the current setpoint (mission time stops: moves, holds and timeouts
resume where they were; a transformation already sent to the planner completes); the phase reads
``paused: <phase>`` until resume. The in-flight guard still runs while paused (armed, fresh
inputs, the CoG within ``max_tracking_error`` of the held setpoint, timed on ``now``): a failure
aborts, reason ending ``(while paused)``.

Setpoints move along minimum-jerk segments (position and yaw together) whose duration keeps the
peak speeds within ``cruise_speed`` / ``vertical_speed`` / ``yaw_rate``. Frames: ``world`` (ENU),
CoG positions m, yaw rad (base-link heading).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Generator, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from halo_ros.core.clock import sample_age
from halo_ros.core.config import Config, ConfigError, GraspObjectParams, RobotParams
from halo_ros.core.geometry import Polygon, PolygonError, points_from_flat
from halo_ros.core.interface_spec import ROTOR_LOSS, TAKEOFF_REFUSED, fault_kind
from halo_ros.core.model import RobotModel
from halo_ros.core.params import param, reuse
from halo_ros.core.rotation import quat_to_matrix, vnorm, yaw_of
from halo_ros.core.status import ERROR, OK, WARN, Status
from halo_ros.planning.form_optimizer_core import RETRYABLE

#: np.max / np.all (with axis=None): the same ufunc reductions without their Python wrappers
#: (~2 us each on a few joints)
_amax = np.maximum.reduce
_all = np.logical_and.reduce

# ------------------------------------------------------------------------------- phases
IDLE = "idle"
TAKEOFF = "takeoff"
HOVER = "hover"
TRANSFORM = "transform"
OPTIMIZE = "optimize form"
GRASP_FORM = "transform: grasp form"
FLY_TO_OBJECT = "fly to object"
DESCEND = "descend"
GRASP = "grasp"
PAYLOAD = "payload feed-forward"
LIFT = "lift"
HOVER_OBJECT = "hover with object"
PUT_DOWN = "put down"
RELEASE = "release"
RETURN = "return"
LAND = "land"
DISARM = "disarm"
DONE = "done"
ABORT_HOLD = "abort: hold"
ABORT_LAND = "abort: land"
ABORT_DISARM = "abort: disarm"
ABORTED = "aborted"
PAUSED = "paused"  # prefix: "paused: <phase>"

EXPERIMENTS = ("transformation", "grasp")
ROTOR_LOSS_ACTIONS = ("land", "finish_phase")

# Request kinds (answered through MissionObs.answers).
ARM = "arm"              # flight_controller/arm, value: bool
OPTIMIZE_REQ = "optimize"  # form_optimizer/optimize, value: None
GRIPPERS = "grippers"    # grippers/set, value: bool
PAYLOAD_REQ = "payload"  # flight_controller payload_mass / payload_offset, value: (kg, (3,) m)

#: m/s: peak vertical setpoint speed of a landing (``vertical_speed`` if slower). Its setpoint
#: passes the ground (``land_depth`` above its end) still descending at a third of the peak
#: and the ring lags it: with vertical_speed 1.0 the ring touched down at 0.86 m/s, at 0.5 at
#: 0.25 m/s (0.26 with a 20 % heavier plant on 0.1 s rotors).
LAND_PEAK_SPEED = 0.5

#: Gripper states on ``grippers/state``.
GRIPPER_OFF, GRIPPER_ON, GRIPPER_HOLDING = 0, 1, 2


def key_form_phase(name: str, k: int, total: int) -> str:
    """Phase name of the k-th (1-based) key-form transformation."""
    return f"{TRANSFORM}: {name} ({k}/{total})"


# --------------------------------------------------------------------------- parameters
@dataclass(frozen=True)
class MissionParams:
    """The ``mission`` section of halo.yaml. m, s, rad."""

    rate_hz: float = param(25.0, lo=1.0, hi=200.0, unit="Hz",
                           desc="mission steps and target_pose setpoints per second")
    experiments: tuple = param(list(EXPERIMENTS), kind="str[]",
                               desc="experiments flown, in order: transformation, grasp")
    hover_height: float = param(1.0, lo=0.2, hi=5.0, unit="m", desc="CoG height of every hover")
    cruise_speed: float = param(0.4, lo=0.01, hi=2.0, unit="m/s",
                                desc="peak horizontal setpoint speed")
    vertical_speed: float = param(0.3, lo=0.01, hi=1.0, unit="m/s",
                                  desc="peak vertical setpoint speed (a landing's: at most "
                                       f"{LAND_PEAK_SPEED:g} m/s)")
    yaw_rate: float = param(0.4, lo=0.01, hi=2.0, unit="rad/s", desc="peak setpoint yaw rate")
    settle: float = param(2.0, lo=0.0, hi=600.0, unit="s", desc="held after each move")
    key_form_hold: float = param(1.0, lo=0.0, hi=600.0, unit="s", desc="held in each key form")
    form_tolerance: float = param(0.01, lo=1e-4, hi=1.0, unit="rad",
                                  desc="max |measured - goal| joint error = form reached")
    position_tolerance: float = param(0.05, lo=0.001, hi=1.0, unit="m",
                                      desc="CoG within this of a move's end = move done")
    grasp_position_tolerance: float = param(0.015, lo=0.001, hi=0.5, unit="m",
                                            desc="CoG error before the magnets are switched on")
    grasp_yaw_tolerance: float = param(0.02, lo=0.001, hi=1.0, unit="rad",
                                       desc="yaw error before the magnets are switched on")
    grasp_timeout: float = param(5.0, lo=0.1, hi=60.0, unit="s",
                                 desc="for every gripper to report holding after magnets on")
    release_timeout: float = param(5.0, lo=0.1, hi=60.0, unit="s",
                                   desc="for every gripper to report off after the release")
    putdown_depth: float = param(0.02, lo=0.0, hi=0.5, unit="m",
                                 desc="below the grasp height when putting the object down")
    object_hover: float = param(12.0, lo=0.0, hi=3600.0, unit="s", desc="hover with the object")
    land_depth: float = param(0.05, lo=0.0, hi=1.0, unit="m",
                              desc="below the take-off height where the landing setpoint ends")
    landed_height: float = param(0.02, lo=0.001, hi=0.5, unit="m",
                                 desc="CoG within this of its take-off height = on the ground")
    landed_speed: float = param(0.05, lo=0.001, hi=1.0, unit="m/s",
                                desc="slower than this on the ground = landed")
    phase_timeout: float = param(60.0, lo=1.0, hi=3600.0, unit="s",
                                 desc="longest wait of a phase beyond its planned moves and holds")
    answer_timeout: float = param(10.0, lo=0.1, hi=600.0, unit="s",
                                  desc="for the answer to a service request")
    optimize_timeout: float = param(30.0, lo=0.1, hi=600.0, unit="s",
                                    desc="for the form optimizer's answer, retries included")
    optimize_retries: int = param(10, lo=0, hi=1000,
                                  desc="a busy form optimizer (another optimisation running, "
                                       "outline changed meanwhile, no outline yet) is asked "
                                       "again at most this often within optimize_timeout")
    optimize_retry_delay: float = param(0.5, lo=0.0, hi=60.0, unit="s",
                                        desc="wait before asking a busy form optimizer again")
    max_tracking_error: float = param(0.5, lo=0.05, hi=100.0, unit="m",
                                      desc="CoG distance from the mission's setpoint that, held "
                                           "for tracking_timeout, aborts the mission")
    tracking_timeout: float = param(1.0, lo=0.0, hi=60.0, unit="s",
                                    desc="how long the CoG may stay beyond max_tracking_error")
    input_timeout: float = param(0.5, lo=0.01, hi=10.0, unit="s",
                                 desc="odom / joint_states older than this are stale (start "
                                      "refused, abort in flight)")
    gripper_state_timeout: float = param(1.0, lo=0.01, hi=10.0, unit="s",
                                         desc="grippers/state older than this is stale")
    steady_time: float = param(2.0, lo=0.0, hi=60.0, unit="s",
                               desc="odom and joint_states without a gap > steady_gap before "
                                    "arming")
    steady_gap: float = param(0.1, lo=0.01, hi=10.0, unit="s", desc="largest gap counted steady")
    abort_hold: float = param(1.0, lo=0.0, hi=60.0, unit="s",
                              desc="held at the current setpoint before the abort landing")
    feed_forward: bool = param(True, desc="payload feed-forward while the object is carried")
    rotor_loss_action: str = param("land", choices=ROTOR_LOSS_ACTIONS,
                                   desc="after a rotor loss the flight controller reports: "
                                        "land at once, or finish the current phase and land")
    # the object (grasp_object of halo.yaml, the one description the simulator reads too)
    object_sample: str = reuse(GraspObjectParams, "sample")
    object_position: tuple = reuse(GraspObjectParams, "position")
    object_yaw: float = reuse(GraspObjectParams, "yaw")
    object_height: float = reuse(GraspObjectParams, "height")
    object_mass: float = reuse(GraspObjectParams, "mass", desc="object mass (payload feed-forward)")
    object_cog: tuple = reuse(GraspObjectParams, "cog")
    grasp_height: float = reuse(GraspObjectParams, "grasp_height")
    ground_z: float = param(0.0, lo=-100.0, hi=100.0, unit="m",
                            desc="world height of the ground the object lies on")

    def __post_init__(self) -> None:
        bad = [e for e in self.experiments if e not in EXPERIMENTS]
        if bad or len(set(self.experiments)) != len(self.experiments):
            raise ConfigError(f"mission.experiments: each of {', '.join(EXPERIMENTS)} at most "
                              f"once, got {list(self.experiments)}")
        if len(self.object_cog) not in (0, 2):
            raise ConfigError(f"mission.object_cog: must be [x, y] or [], got "
                              f"{list(self.object_cog)}")


# ------------------------------------------------------------------------------ objects
@dataclass(frozen=True)
class MissionObject:
    """The object to grasp: outline (k, 2) world m, top surface height m, CoG (2,) world m,
    mass kg."""

    outline: np.ndarray
    top_z: float
    cog: np.ndarray
    mass: float


def place(points: np.ndarray, position: Sequence[float], yaw: float) -> np.ndarray:
    """Points (k, 2) of an outline frame placed at ``position`` (2,) m, rotated by ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    return np.asarray(points, dtype=float)[:, :2] @ R.T + np.asarray(position, dtype=float)[:2]


def object_from_outline(outline: np.ndarray, top_z: float, params: MissionParams,
                        local_cog: np.ndarray | None = None) -> MissionObject:
    """A :class:`MissionObject` of a world outline; CoG = ``local_cog`` placed, else the area
    centroid (PolygonError for a bad outline)."""
    poly = Polygon.from_points(outline)
    cog = poly.centroid if local_cog is None else np.asarray(local_cog, dtype=float)
    return MissionObject(poly.vertices.copy(), float(top_z), np.asarray(cog, float)[:2].copy(),
                         float(params.object_mass))


#: The halo.yaml section of the sample outlines (flat [x0, y0, ...] m, by name).
SAMPLES_SECTION = "object_samples"


def configured_object(params: MissionParams, config: Config | None) -> MissionObject | None:
    """The object of ``object_sample`` (an ``object_samples`` outline) placed at
    ``object_position`` / ``object_yaw``; None when ``object_sample`` is empty."""
    name = params.object_sample
    if not name:
        return None
    samples: dict[str, Any] = {}
    if config is not None:
        samples = dict(config.nodes.get(SAMPLES_SECTION, {}) or {}) or \
            dict(config.node_params("form_optimizer").get("samples", {}) or {})
    if name not in samples:
        raise ConfigError(f"mission.object_sample: no {SAMPLES_SECTION} outline named {name!r} "
                          f"(have: {', '.join(sorted(samples)) or 'none'})")
    try:
        local = points_from_flat(list(samples[name]))
        outline = place(local, params.object_position, params.object_yaw)
        cog = None
        if params.object_cog:
            cog = place(np.asarray(params.object_cog, float)[None], params.object_position,
                        params.object_yaw)[0]
        return object_from_outline(outline, params.ground_z + params.object_height, params,
                                   cog)
    except PolygonError as exc:
        raise ConfigError(f"mission.object_sample: {name}: {exc}") from exc


# --------------------------------------------------------------------------- setpoints
def wrap_angle(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


def min_jerk(s: float) -> float:
    """Minimum-jerk profile 10 s^3 - 15 s^4 + 6 s^5 on s in [0, 1] (clamped)."""
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


#: Peak of d/ds of the minimum-jerk profile.
MIN_JERK_PEAK = 1.875


@dataclass(frozen=True)
class Segment:
    """A minimum-jerk move of the CoG setpoint (world, m) and the base yaw (rad) starting at
    ``t0`` (s, any clock)."""

    t0: float
    p0: np.ndarray
    p1: np.ndarray
    yaw0: float
    yaw1: float  # unwrapped end (yaw0 + shortest turn)
    duration: float

    @classmethod
    def plan(cls, t0: float, p0: np.ndarray, yaw0: float, p1: np.ndarray, yaw1: float,
             params: MissionParams, min_duration: float = 0.2) -> Segment:
        """The fastest segment respecting the peak speeds of ``params``."""
        p0, p1 = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
        d = p1 - p0
        dyaw = wrap_angle(yaw1 - yaw0)
        T = MIN_JERK_PEAK * max(float(np.hypot(d[0], d[1])) / params.cruise_speed,
                                abs(float(d[2])) / params.vertical_speed,
                                abs(dyaw) / params.yaw_rate)
        return cls(t0, p0.copy(), p1.copy(), yaw0, yaw0 + dyaw, max(T, min_duration))

    @property
    def t_end(self) -> float:
        return self.t0 + self.duration

    def at(self, t: float) -> tuple[np.ndarray, float]:
        """Setpoint (position (3,), yaw) at time ``t``."""
        s = min_jerk((t - self.t0) / self.duration)
        a0, a1, a2 = self.p0.tolist()  # p0 + s (p1 - p0), per component as numpy's
        b0, b1, b2 = self.p1.tolist()
        return (np.array([a0 + s * (b0 - a0), a1 + s * (b1 - a1), a2 + s * (b2 - a2)]),
                self.yaw0 + s * (self.yaw1 - self.yaw0))

    def done(self, t: float) -> bool:
        return t >= self.t_end


def yaw_quat(yaw: float) -> np.ndarray:
    """[x, y, z, w] of a level attitude with heading ``yaw`` (rad)."""
    return np.array([0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)])


# ------------------------------------------------------------------ inputs and outputs
@dataclass(frozen=True)
class Answer:
    """The answer to request ``id``."""

    id: int
    success: bool
    message: str = ""


@dataclass
class MissionObs:
    """What the mission observes: the latest value of each input with its receipt time (s, the
    caller's clock), and the answers that arrived since the last step."""

    odom_time: float | None = None
    position: np.ndarray | None = None  # (3,) base link in world, m
    quat: np.ndarray | None = None      # (4,) base link attitude [x, y, z, w]
    velocity: np.ndarray | None = None  # (3,) base-link linear velocity, world, m/s
    joints_time: float | None = None
    q: np.ndarray | None = None         # (n,) measured joint angles, rad
    armed: bool | None = None           # flight_controller/armed
    grippers_time: float | None = None
    grippers: np.ndarray | None = None  # (g,) 0 off, 1 on, 2 holding
    outline: tuple[float, np.ndarray, float] | None = None  # form_optimizer/object: t, (k,2), z
    form: tuple[float, np.ndarray] | None = None            # form_optimizer/form: t, q
    grasp_pose: tuple[float, np.ndarray, float] | None = None  # t, (3,) world m, yaw rad
    answers: list[Answer] = field(default_factory=list)
    faults: list[str] = field(default_factory=list)  # ``faults`` reports since the last step


@dataclass(frozen=True)
class Request:
    """A request to another node: ``kind`` ARM / GRIPPERS (value bool), OPTIMIZE_REQ (None),
    PAYLOAD_REQ (value (mass kg, offset (3,) m in the CoG frame)). Answer with ``id``."""

    id: int
    kind: str
    value: Any = None


@dataclass
class MissionCommands:
    """What the mission asks for in one step."""

    phase: str                                            # the phase now running
    phases: list[str] = field(default_factory=list)       # every phase entered in this step
    setpoint: tuple[np.ndarray, float] | None = None       # target_pose: CoG (3,) world, yaw
    target_form: np.ndarray | None = None                  # target_form to publish (rad)
    object_outline: tuple[np.ndarray, float] | None = None  # form_optimizer/object: (k,2), z
    gripper_command: tuple[int, ...] | None = None          # grippers/command to publish
    requests: list[Request] = field(default_factory=list)
    log: list[str] = field(default_factory=list)


class MissionFailure(Exception):
    """The mission cannot go on; the message is the reason."""


Wait = Generator[None, None, Any]


# --------------------------------------------------------------------------------- core
class MissionCore:
    """The mission state machine (see the module docstring). Not thread-safe."""

    def __init__(self, params: MissionParams, robot: RobotParams | None = None,
                 key_forms: Sequence[tuple[str, np.ndarray]] = (),
                 obj: MissionObject | None = None) -> None:
        self.p = params
        self.model = RobotModel(robot)
        self.key_forms = [(str(n), np.asarray(q, dtype=float)) for n, q in key_forms]
        if "transformation" in params.experiments and not self.key_forms:
            raise ConfigError("mission: the transformation experiment needs key forms (the "
                              "key_forms section)")
        self.object = obj
        self.n_grippers = len(self.model.params.gripper_links)
        self.obs = MissionObs()
        self.now = 0.0
        self.t = 0.0                  # mission time: now minus the time spent paused
        self._paused_total = 0.0
        self._pause_t0: float | None = None
        self.phase = IDLE
        self.phase_t0 = 0.0
        self._deadline = math.inf     # mission time the current phase must end by
        self._guard: Callable[[], str] | None = None
        self._seq: Generator[None, None, None] | None = None
        self.running = False
        self.aborting = False
        self.completed = False
        self.abort_reason = ""
        self.result = ""
        self.optimizer_retries = 0    # busy answers of the form optimizer asked again
        self.flying = False           # armed by this mission
        self.grippers_on = False      # switched on by this mission
        self._arm_requested = False
        self.home: tuple[np.ndarray, float] | None = None
        self.ground: float | None = None
        self._segment: Segment | None = None
        self._hold: tuple[np.ndarray, float] | None = None
        self._next_id = 1
        self._answers: dict[int, Answer] = {}
        self._cmd = MissionCommands(IDLE)
        self._cog_cache: tuple[bytes, np.ndarray] | None = None
        self.cog: np.ndarray | None = None
        self.yaw = 0.0
        self.err_max = 0.0            # max |CoG - setpoint| in the current phase, m
        self._off_since: float | None = None  # now (s) the CoG left max_tracking_error
        self._off_err = 0.0           # its distance from the setpoint then, m
        self.started_at = 0.0
        self.history: list[tuple[float, str]] = []  # (now, phase) of every phase entered
        self.faults: list[str] = []    # every fault report seen while running
        self._land_after = ""          # a fault to land for once the current phase ends
        self._fault_abort = False      # the abort is for a fault: no abort hold
        self._rotor_lost = False       # a rotor loss was reported in this mission

    # ------------------------------------------------------------------- operator
    def start(self, now: float, obs: MissionObs | None = None,
              twins: Sequence[str] = ()) -> tuple[bool, str]:
        """``mission/start``: (accepted, message). Refused while a mission runs, while another
        mission node of this name is in the graph (``twins``, fully qualified: a start request
        reaches every server of the service, and both would fly the robot), while odom or
        joint_states are stale, or while the flight controller is armed."""
        if obs is not None:
            self._observe(now, obs)
        if self.running:
            return False, f"refused: a mission is running (phase {self.phase!r})"
        if twins:
            return False, (f"refused: another node named {twins[0]} is in the graph "
                           f"({len(twins) + 1} in all): one mission per robot")
        age_o, age_j = self._ages()
        if age_o > self.p.input_timeout:
            return False, f"refused: odom is stale or missing ({_age(age_o)})"
        if age_j > self.p.input_timeout:
            return False, f"refused: joint_states are stale or missing ({_age(age_j)})"
        if self.obs.armed:
            return False, "refused: the flight controller is armed (land and disarm first)"
        self.running, self.aborting, self.completed = True, False, False
        self.abort_reason, self.result = "", ""
        self.flying = self.grippers_on = self._arm_requested = False
        self._paused_total, self._pause_t0 = 0.0, None
        self.t = now
        self.started_at = now
        self.history = []
        self._segment = None
        self._hold = None
        self._off_since = None
        self.faults = []
        self._land_after = ""
        self._fault_abort = False
        self._rotor_lost = False
        self._seq = self._mission()
        return True, "started: " + ", ".join(self.p.experiments or ("take-off and landing",))

    def abort(self, now: float, reason: str = "abort requested") -> tuple[bool, str]:
        """``mission/abort``: hold, land where it is, disarm. (accepted, message)."""
        if not self.running:
            return False, "refused: no mission is running"
        if self.aborting:
            return False, f"refused: already aborting ({self.abort_reason})"
        self.now = now
        self._unpause(now)
        self.t = now - self._paused_total
        self._begin_abort(reason)
        return True, f"aborting: {reason}"

    def pause(self, now: float) -> tuple[bool, str]:
        """``mission/pause``: hold the current setpoint; mission time stops."""
        if not self.running:
            return False, "refused: no mission is running"
        if self.aborting:
            return False, "refused: aborting (an abort cannot be paused)"
        if self._pause_t0 is not None:
            return False, "refused: already paused"
        self.now = now
        self._pause_t0 = now
        self._mark(f"{PAUSED}: {self.phase}", keep_phase=True)
        return True, f"paused in {self.phase!r}"

    def resume(self, now: float) -> tuple[bool, str]:
        """``mission/resume``: go on from where the pause stopped."""
        if not self.running or self._pause_t0 is None:
            return False, "refused: not paused"
        self.now = now
        self._unpause(now)
        self._mark(self.phase, keep_phase=True)
        return True, f"resumed {self.phase!r}"

    @property
    def paused(self) -> bool:
        return self._pause_t0 is not None

    def diagnostics(self, now: float) -> list[Status]:
        """One status: the phase, why the last mission ended if it did not complete (ERROR),
        a landing due once the phase ends (WARN: a rotor loss with ``finish_phase``), and the
        fault reports seen (their number and the last)."""
        values: dict[str, Any] = {
            "phase": self.current_phase_name(), "running": self.running,
            "paused": self.paused, "completed": self.completed,
            "result": self.result or "none", "abort_reason": self.abort_reason or "none",
            "phase_time_s": (self.t - self.phase_t0) if self.running else 0.0,
            "mission_time_s": (now - self.started_at) if self.running else 0.0,
            "faults": len(self.faults), "last_fault": self.faults[-1] if self.faults else "none",
            "landing_after_phase": self._land_after or "none"}
        if self.abort_reason:
            level, msg = ERROR, f"{self.current_phase_name()}: {self.abort_reason}"
        elif self._land_after:
            level, msg = WARN, (f"{self.current_phase_name()}, then landing "
                                f"(rotor_loss_action finish_phase): {self._land_after}")
        elif self.paused:
            level, msg = WARN, self.current_phase_name()
        else:
            level, msg = OK, self.current_phase_name()
        return [Status(level, "mission", msg, values)]

    def _unpause(self, now: float) -> None:
        if self._pause_t0 is not None:
            self._paused_total += now - self._pause_t0
            self._pause_t0 = None

    # ----------------------------------------------------------------------- step
    def step(self, now: float, obs: MissionObs) -> MissionCommands:
        """One mission step at ``now`` (s) with the latest observations."""
        cmd = self._cmd  # holds what the operator calls since the last step asked for
        self._observe(now, obs)
        if self.running and obs.faults:
            self._on_faults(obs.faults)
        obs.faults = []
        if self.running and self._pause_t0 is None:
            self.t = now - self._paused_total
            self._advance()
        elif self.running and self._guard is not None and (why := self._guard()):
            self._unpause(now)  # the in-flight guard holds while paused too
            self.t = now - self._paused_total
            self._begin_abort(f"{why} (while paused)")
        sp = self.setpoint()
        if sp is not None and self.cog is not None:
            err = vnorm(self.cog - sp[0])
            self.err_max = max(self.err_max, err)
            self._off_err = err
            if err <= self.p.max_tracking_error:
                self._off_since = None
            elif self._off_since is None:
                self._off_since = now
        cmd.setpoint = sp
        cmd.phase = self.current_phase_name()
        self._cmd = MissionCommands(cmd.phase)
        return cmd

    def current_phase_name(self) -> str:
        """The name ``mission/phase`` shows now (``paused: <phase>`` while paused)."""
        return f"{PAUSED}: {self.phase}" if self._pause_t0 is not None else self.phase

    def setpoint(self) -> tuple[np.ndarray, float] | None:
        """The CoG setpoint (world m) and yaw (rad) at the mission time, or None."""
        if self._segment is not None:
            p, y = self._segment.at(self.t)
            return p, y
        if self._hold is not None:
            return self._hold[0].copy(), self._hold[1]
        return None

    def _advance(self) -> None:
        """Run the sequence until it waits again; a failure starts the abort."""
        try:
            if self._guard is not None and (why := self._guard()):
                raise MissionFailure(why)
            assert self._seq is not None
            next(self._seq)  # its own waits name what they waited for: they go first
            if self.t > self._deadline:
                raise MissionFailure(f"{self.phase}: phase timeout "
                                     f"({self._deadline - self.phase_t0:.1f} s)")
        except StopIteration:
            self._seq = None
            self.running = False
        except MissionFailure as exc:
            if self.aborting:  # the abort itself failed: hold where it is
                self._log(f"abort failed: {exc}")
                self.result = f"abort failed: {exc} (after: {self.abort_reason})"
                self._segment = None
                self._mark(f"{ABORTED}: {exc}")
                self._seq = None
                self.running = False
            else:
                self._begin_abort(str(exc))

    def _on_faults(self, reports: list[str]) -> None:
        """React to fault reports (module doc)."""
        for r in reports:
            self.faults.append(r)
            self._log(f"fault reported: {r}")
            if self.aborting:
                continue
            self._fault_abort = True
            self._rotor_lost = self._rotor_lost or fault_kind(r) in (ROTOR_LOSS, TAKEOFF_REFUSED)
            what = r.split(":", 1)[1].strip() if ":" in r else ""
            if fault_kind(r) == ROTOR_LOSS and self.p.rotor_loss_action == "finish_phase":
                if not self._land_after:
                    self._land_after = what or r  # (a report without its text: the kind)
                    self._log(f"rotor_loss_action finish_phase: finishing {self.phase!r}, "
                              f"then landing")
                continue
            self._unpause(self.now)
            self.t = self.now - self._paused_total
            self._begin_abort(what or r)

    def _begin_abort(self, reason: str) -> None:
        self._log(f"abort: {reason}")
        self.aborting = True
        self.abort_reason = reason
        self._guard = None
        self._seq = self._abort()
        if self._seq is not None:
            try:
                next(self._seq)
            except StopIteration:
                self._seq = None
                self.running = False
            except MissionFailure as exc:
                self.result = f"abort failed: {exc}"
                self._mark(f"{ABORTED}: {exc}")
                self._seq = None
                self.running = False

    # --------------------------------------------------------------- observations
    def _observe(self, now: float, obs: MissionObs) -> None:
        self.now = now
        self.obs = obs
        for a in obs.answers:
            self._answers[a.id] = a
        obs.answers = []
        if obs.position is not None and obs.quat is not None and obs.q is not None:
            R = quat_to_matrix(np.asarray(obs.quat, float) / vnorm(obs.quat))
            self.cog = np.asarray(obs.position, float) + R.dot(self._ring_cog(obs.q))  # (R @ c)
            self.yaw = yaw_of(R)

    def _ring_cog(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        key = q.tobytes()
        if self._cog_cache is None or self._cog_cache[0] != key:
            self._cog_cache = (key, self.model.cog(q))
        return self._cog_cache[1]

    def _ages(self) -> tuple[float, float]:
        return sample_age(self.now, self.obs.odom_time), sample_age(self.now, self.obs.joints_time)

    def position_error(self) -> float:
        sp = self.setpoint()
        if self.cog is None or sp is None:
            return math.inf
        return vnorm(self.cog - sp[0])

    def yaw_error(self) -> float:
        sp = self.setpoint()
        return abs(wrap_angle(self.yaw - sp[1])) if sp is not None else math.inf

    def form_error(self, q_goal: np.ndarray) -> float:
        q = self.obs.q
        return math.inf if q is None else float(_amax(np.abs(np.asarray(q) - q_goal), axis=None))

    def grippers(self) -> np.ndarray | None:
        """The latest gripper states, None when stale or missing."""
        o = self.obs
        if o.grippers is None or o.grippers_time is None or \
                self.now - o.grippers_time > self.p.gripper_state_timeout:
            return None
        return np.asarray(o.grippers)

    def holding(self) -> bool:
        g = self.grippers()
        return (g is not None and g.size == self.n_grippers
                and bool(_all(g == GRIPPER_HOLDING, axis=None)))

    def released(self) -> bool:
        g = self.grippers()
        return g is not None and bool(_all(g == GRIPPER_OFF, axis=None))

    # ------------------------------------------------------------------ building blocks
    def _log(self, text: str) -> None:
        self._cmd.log.append(f"[{self.now - self.started_at:6.1f} s] {text}")

    def _mark(self, name: str, keep_phase: bool = False) -> None:
        if not keep_phase:
            self.phase = name
        self._cmd.phases.append(name)
        self._cmd.phase = name
        self.history.append((self.now, name))

    def _enter(self, name: str, pre: Callable[[], str] | None = None,
               guard: Callable[[], str] | None = None) -> None:
        """End the current phase (log line), check the precondition, start ``name``."""
        if self.phase not in (IDLE, DONE) and not self.phase.startswith(ABORTED):
            self._log(f"{self.phase:<28} {self.t - self.phase_t0:6.1f} s   max |CoG err| "
                      f"{self.err_max * 100:5.1f} cm")
        if self._land_after and not self.aborting and name not in (LAND, DISARM, DONE):
            raise MissionFailure(f"{self._land_after} (phase {self.phase!r} finished)")
        self._mark(name)
        self.phase_t0 = self.t
        self._deadline = self.t + self.p.phase_timeout
        self.err_max = 0.0
        self._guard = None
        why = pre() if pre is not None else ""
        if why:
            raise MissionFailure(f"{name}: precondition failed: {why}")
        self._guard = guard

    def _extend(self, seconds: float) -> None:
        """The phase's timeout grows by a planned move or hold."""
        self._deadline += max(0.0, seconds)

    def _wait(self, pred: Callable[[], bool], timeout: float, what: str) -> Wait:
        end = self.t + timeout
        while not pred():
            if self.t > end:
                raise MissionFailure(f"{self.phase}: timed out after {timeout:g} s waiting for "
                                     f"{what}")
            yield

    def _hold_for(self, seconds: float) -> Wait:
        self._extend(seconds)
        end = self.t + seconds
        while self.t < end - 1e-9:
            yield

    def _request(self, kind: str, value: Any = None) -> int:
        rid = self._next_id
        self._next_id += 1
        self._cmd.requests.append(Request(rid, kind, value))
        return rid

    def _call(self, kind: str, value: Any, what: str, timeout: float | None = None) -> Wait:
        """Send a request and wait for its answer: returns (success, message)."""
        rid = self._request(kind, value)
        timeout = self.p.answer_timeout if timeout is None else timeout
        end = self.t + timeout
        while rid not in self._answers:
            if self.t > end:
                raise MissionFailure(f"{self.phase}: no answer from {what} within {timeout:g} s")
            yield
        a = self._answers.pop(rid)
        return a.success, a.message

    def _hold_at(self, pos: np.ndarray, yaw: float) -> None:
        self._segment = None
        self._hold = (np.asarray(pos, dtype=float).copy(), float(yaw))

    def _freeze(self) -> None:
        """Hold the current setpoint (or the measured CoG without one)."""
        sp = self.setpoint()
        if sp is None and self.cog is not None:
            sp = (self.cog.copy(), self.yaw)
        if sp is not None:
            self._hold_at(*sp)

    def _move(self, pos: np.ndarray, yaw: float, vertical_speed: float | None = None
              ) -> Segment:
        """Start a segment to (pos, yaw) from the setpoint, within the peak speeds (vertical:
        ``vertical_speed`` m/s if given)."""
        sp = self.setpoint()
        p0, y0 = sp if sp is not None else (self.cog, self.yaw)
        params = self.p if vertical_speed is None else replace(self.p,
                                                               vertical_speed=vertical_speed)
        seg = Segment.plan(self.t, p0, y0, np.asarray(pos, dtype=float), yaw, params)
        self._segment = seg
        self._hold = (seg.p1.copy(), seg.yaw1)
        self._extend(seg.duration)
        return seg

    def _move_to(self, pos: np.ndarray, yaw: float, what: str,
                 tol: float | None = None) -> Wait:
        """Setpoint along a minimum-jerk segment to (pos, yaw); wait for its end and for the
        CoG within ``tol`` m (default ``position_tolerance``)."""
        tol = self.p.position_tolerance if tol is None else tol
        seg = self._move(pos, yaw)
        yield from self._wait(lambda: seg.done(self.t), seg.duration + self.p.phase_timeout,
                              what)
        yield from self._wait(lambda: self.position_error() <= tol, self.p.phase_timeout,
                              f"{what} (CoG within {tol * 100:g} cm)")

    def _transform_to(self, q_goal: np.ndarray, what: str) -> Wait:
        self._cmd.target_form = np.asarray(q_goal, dtype=float).copy()
        tol = self.p.form_tolerance
        yield from self._wait(lambda: self.form_error(q_goal) <= tol, self.p.phase_timeout,
                              f"{what} (joints within {tol:g} rad)")

    def _landed(self, seg: Segment) -> bool:
        """Touchdown: the landing setpoint at its end, the CoG within landed_height of the
        take-off height and the base link slower than landed_speed (only vertically after a
        rotor loss: the robot may spin about z, yaw given up)."""
        v = self.obs.velocity
        if v is None:
            return False
        speed = abs(float(v[2])) if self._rotor_lost else vnorm(v)
        return (seg.done(self.t) and self.cog is not None and self.ground is not None
                and self.cog[2] <= self.ground + self.p.landed_height
                and speed <= self.p.landed_speed)

    def _land(self) -> Wait:
        sp = self.setpoint()
        pos, yaw = sp if sp is not None else (self.cog, self.yaw)
        assert self.ground is not None
        seg = self._move(np.array([pos[0], pos[1], self.ground - self.p.land_depth]), yaw,
                         min(self.p.vertical_speed, LAND_PEAK_SPEED))
        yield from self._wait(lambda: self._landed(seg) or self.obs.armed is False,
                              seg.duration + self.p.phase_timeout, "touchdown")
        yield from self._hold_for(0.5)

    def _disarm(self) -> Wait:
        ok, msg = yield from self._call(ARM, False, "flight_controller/arm")
        if not ok:
            raise MissionFailure(f"disarm refused: {msg}")
        yield from self._wait(lambda: self.obs.armed is False, 5.0,
                              "flight_controller/armed false")
        self.flying = False

    # ------------------------------------------------------------------ preconditions
    def _fresh_inputs(self) -> str:
        age_o, age_j = self._ages()
        if age_o > self.p.input_timeout:
            return f"odom is stale ({_age(age_o)})"
        if age_j > self.p.input_timeout:
            return f"joint_states are stale ({_age(age_j)})"
        return ""

    def _inputs_received(self) -> str:
        """Take-off: odom and joint_states have arrived (gaps are waited out next)."""
        if self.obs.odom_time is None or self.cog is None:
            return "no odom yet"
        if self.obs.joints_time is None:
            return "no joint_states yet"
        return ""

    def _flying_ok(self) -> str:
        """The in-flight guard: armed, fresh inputs, following the setpoint."""
        if self.obs.armed is not True:
            return "the flight controller disarmed during the flight (failsafe?)"
        return self._fresh_inputs() or self._tracking()

    def _tracking(self) -> str:
        """"" or why the robot is not following its setpoint (``max_tracking_error`` held for
        ``tracking_timeout``)."""
        t0 = self._off_since  # (on ``now``: a pause stops the mission time, not the robot)
        if t0 is None or self.now - t0 < self.p.tracking_timeout:
            return ""
        return (f"{self.phase}: tracking lost: the CoG is {self._off_err:.2f} m from its setpoint, "
                f"beyond max_tracking_error {self.p.max_tracking_error:g} m for "
                f"{self.now - t0:.1f} s")

    def _carrying_ok(self) -> str:
        why = self._flying_ok()
        if why:
            return why
        if not self.holding():
            return f"the object is no longer held (grippers/state {self._gripper_text()})"
        return ""

    def _gripper_text(self) -> str:
        g = self.grippers()
        return "stale or missing" if g is None else str([int(v) for v in g])

    # ----------------------------------------------------------------------- mission
    def _mission(self) -> Generator[None, None, None]:
        p = self.p
        yield  # the first step after start() runs the sequence
        self._enter(TAKEOFF, pre=self._inputs_received)
        t_ok = self.t
        end = self.t + p.phase_timeout
        while self.t - t_ok < p.steady_time:  # start-up load stalls the streams: wait for them
            age_o, age_j = self._ages()
            if max(age_o, age_j) > p.steady_gap:
                t_ok = self.t
            if self.t > end:
                raise MissionFailure(f"{TAKEOFF}: odom and joint_states not steady (gaps > "
                                     f"{p.steady_gap * 1e3:g} ms) for {p.steady_time:g} s "
                                     f"within {p.phase_timeout:g} s")
            yield
        assert self.cog is not None
        start, yaw0 = self.cog.copy(), self.yaw
        self.home, self.ground = (start, yaw0), float(start[2])
        self._hold_at(start, yaw0)
        self._arm_requested = True
        ok, msg = yield from self._call(ARM, True, "flight_controller/arm")
        if not ok:
            self._arm_requested = False
            raise MissionFailure(f"{TAKEOFF}: arming refused: {msg}")
        self.flying = True
        yield from self._wait(lambda: self.obs.armed is True, 5.0, "flight_controller/armed")
        self._guard = self._flying_ok
        hover = np.array([start[0], start[1], p.hover_height])
        yield from self._move_to(hover, yaw0, "the take-off")
        self._enter(HOVER, pre=self._flying_ok, guard=self._flying_ok)
        yield from self._hold_for(p.settle)
        for exp in p.experiments:
            if exp == "transformation":
                yield from self._transformation()
            else:
                yield from self._grasp()
        self._enter(LAND, pre=self._flying_ok, guard=self._flying_ok)
        yield from self._land()
        self._enter(DISARM)
        yield from self._disarm()
        self._enter(DONE)
        self.completed = True
        self.result = "completed"
        self.running = False

    def _transformation(self) -> Wait:
        p = self.p
        total = len(self.key_forms)
        for k, (name, q) in enumerate(self.key_forms, start=1):
            self._enter(key_form_phase(name, k, total), pre=self._flying_ok,
                        guard=self._flying_ok)
            yield from self._transform_to(q, f"key form {name}")
            yield from self._hold_for(p.key_form_hold)

    def _outline(self) -> Wait:
        """The object: the configured one, else the latest outline on form_optimizer/object."""
        if self.object is not None:
            return self.object
        yield from self._wait(lambda: self.obs.outline is not None, self.p.phase_timeout,
                              "an outline on form_optimizer/object")
        assert self.obs.outline is not None
        _, pts, z = self.obs.outline
        try:
            return object_from_outline(pts, z, self.p, None)
        except PolygonError as exc:
            raise MissionFailure(f"{OPTIMIZE}: bad outline on form_optimizer/object: "
                                 f"{exc}") from exc

    def _optimize(self, obj: MissionObject) -> Wait:
        """Ask the form optimizer for the grasp form: (True, its message). An answer saying it
        is busy (:data:`~halo_ros.planning.form_optimizer_core.RETRYABLE`) is retried after
        ``optimize_retry_delay``, at most ``optimize_retries`` times and only within
        ``optimize_timeout`` of the first request (the outline is resent each time); any other
        failure, or a busy answer beyond those bounds, fails the mission with its message."""
        p = self.p
        end = self.t + p.optimize_timeout
        for attempt in range(p.optimize_retries + 1):
            if self.object is not None:  # no acknowledgement on a topic: resend it each time
                self._cmd.object_outline = (obj.outline.copy(), obj.top_z)
            yield
            ok, msg = yield from self._call(OPTIMIZE_REQ, None, "form_optimizer/optimize",
                                            max(end - self.t, 0.1))
            if ok:
                return ok, msg
            busy = msg.startswith(RETRYABLE)
            if not busy or attempt == p.optimize_retries or \
                    self.t + p.optimize_retry_delay > end:
                why = "" if not busy else (
                    f" (busy after {attempt + 1} request{'s' if attempt else ''} in "
                    f"{p.optimize_timeout - (end - self.t):.1f} s)")
                raise MissionFailure(f"{OPTIMIZE}: form optimisation failed: {msg}{why}")
            self.optimizer_retries += 1
            self._log(f"form optimizer busy ({msg.split(':')[0]}): asking again in "
                      f"{p.optimize_retry_delay:g} s")
            t_next = self.t + p.optimize_retry_delay
            while self.t < t_next:
                yield
        raise AssertionError("unreachable")

    def _grasp(self) -> Wait:
        p = self.p
        # form optimisation
        self._enter(OPTIMIZE, pre=self._flying_ok, guard=self._flying_ok)
        obj = yield from self._outline()
        t_req = self.now
        ok, msg = yield from self._optimize(obj)
        self._log(f"form optimizer: {msg}")
        yield from self._wait(lambda: self.obs.form is not None and self.obs.form[0] >= t_req
                              and self.obs.grasp_pose is not None
                              and self.obs.grasp_pose[0] >= t_req, 5.0,
                              "form_optimizer/form and grasp_pose")
        assert self.obs.form is not None and self.obs.grasp_pose is not None
        q_grasp = np.asarray(self.obs.form[1], dtype=float)
        _, g_pos, g_yaw = self.obs.grasp_pose
        z_grasp = obj.top_z + p.grasp_height
        # into the grasp form, over the object, down
        self._enter(GRASP_FORM, pre=self._flying_ok, guard=self._flying_ok)
        yield from self._transform_to(q_grasp, "the grasp form")
        yield from self._hold_for(p.settle)

        def in_grasp_form() -> str:
            e = self.form_error(q_grasp)
            return "" if e <= p.form_tolerance else \
                f"not in the grasp form (joint error {e:.3f} rad > {p.form_tolerance:g})"

        self._enter(FLY_TO_OBJECT, pre=lambda: self._flying_ok() or in_grasp_form(),
                    guard=self._flying_ok)
        yield from self._move_to(np.array([g_pos[0], g_pos[1], p.hover_height]), g_yaw,
                                 "the flight over the object")
        yield from self._hold_for(p.settle)

        def over_object() -> str:
            assert self.cog is not None
            d = float(np.hypot(self.cog[0] - g_pos[0], self.cog[1] - g_pos[1]))
            return "" if d <= p.position_tolerance else \
                f"CoG {d * 100:.1f} cm from the grasp pose (> {p.position_tolerance * 100:g} cm)"

        self._enter(DESCEND, pre=lambda: self._flying_ok() or over_object(),
                    guard=self._flying_ok)
        target = np.array([g_pos[0], g_pos[1], z_grasp])
        yield from self._move_to(target, g_yaw, "the descent", tol=p.grasp_position_tolerance)

        # magnets on, hold confirmed
        def grippers_ready() -> str:
            g = self.grippers()
            if g is None:
                return "grippers/state is stale or missing"
            if g.size != self.n_grippers:
                return f"grippers/state has {g.size} entries, the robot {self.n_grippers}"
            return ""

        self._enter(GRASP, pre=lambda: self._flying_ok() or grippers_ready(),
                    guard=self._flying_ok)
        yield from self._wait(lambda: self.position_error() <= p.grasp_position_tolerance
                              and self.yaw_error() <= p.grasp_yaw_tolerance, p.phase_timeout,
                              "the CoG at the grasp pose")
        ok, msg = yield from self._call(GRIPPERS, True, "grippers/set")
        if not ok:
            raise MissionFailure(f"{GRASP}: magnets on refused: {msg}")
        self.grippers_on = True
        yield from self._wait(self.holding, p.grasp_timeout,
                              "every gripper holding on grippers/state")
        self._log(f"grasped: grippers/state {self._gripper_text()}")
        # payload feed-forward
        self._enter(PAYLOAD, pre=self._carrying_ok, guard=self._carrying_ok)
        if p.feed_forward:
            assert self.cog is not None and self.obs.quat is not None
            R = quat_to_matrix(np.asarray(self.obs.quat) / vnorm(self.obs.quat))
            offset = R.T @ np.array([obj.cog[0] - self.cog[0], obj.cog[1] - self.cog[1], 0.0])
            offset[2] = 0.0
            yield from self._payload(obj.mass, offset)
        # lift, hover, put down
        self._enter(LIFT, pre=self._carrying_ok, guard=self._carrying_ok)
        yield from self._move_to(np.array([g_pos[0], g_pos[1], p.hover_height]), g_yaw,
                                 "the lift")
        yield from self._hold_for(p.settle)
        self._enter(HOVER_OBJECT, pre=self._carrying_ok, guard=self._carrying_ok)
        yield from self._hold_for(p.object_hover)
        self._enter(PUT_DOWN, pre=self._carrying_ok, guard=self._carrying_ok)
        yield from self._move_to(np.array([g_pos[0], g_pos[1], z_grasp - p.putdown_depth]),
                                 g_yaw, "the put-down", tol=p.grasp_position_tolerance)
        if p.feed_forward:
            yield from self._payload(0.0, np.zeros(3))  # its weight is on the ground now

        # release
        def resting() -> str:
            assert self.cog is not None
            return "" if self.cog[2] <= z_grasp + p.grasp_position_tolerance else \
                f"CoG {self.cog[2]:.3f} m above the put-down height {z_grasp:.3f} m"

        self._enter(RELEASE, pre=lambda: self._flying_ok() or resting(), guard=self._flying_ok)
        self._cmd.gripper_command = (GRIPPER_OFF,) * self.n_grippers
        yield from self._wait(self.released, p.release_timeout,
                              "every gripper off on grippers/state")
        self.grippers_on = False
        # return
        self._enter(RETURN, pre=self._flying_ok, guard=self._flying_ok)
        assert self.home is not None
        z_ret = max(z_grasp, 0.5)
        yield from self._move_to(np.array([g_pos[0], g_pos[1], z_ret]), g_yaw, "the climb")
        yield from self._move_to(np.array([self.home[0][0], self.home[0][1], z_ret]),
                                 self.home[1], "the return")

    def _payload(self, mass: float, offset: np.ndarray) -> Wait:
        ok, msg = yield from self._call(PAYLOAD_REQ, (float(mass), np.asarray(offset, float)),
                                        "flight_controller payload parameters")
        if not ok:
            raise MissionFailure(f"{self.phase}: payload feed-forward refused: {msg}")

    # ------------------------------------------------------------------------- abort
    def _abort(self) -> Generator[None, None, None]:
        armed = self.obs.armed is True
        pending_arm = not armed and self._arm_requested and self.phase == TAKEOFF
        if not armed and not pending_arm:
            self._segment = None
            self._finish_abort()
            return
        if pending_arm:  # an arm request may still be answered: disarm to be sure
            self._enter(ABORT_DISARM)
            yield from self._disarm()
            self._finish_abort()
            return
        on_ground = self.ground is None or (self.cog is not None and
                                            self.cog[2] <= self.ground + self.p.landed_height)
        if not on_ground:
            self._enter(ABORT_HOLD)
            self._freeze()
            yield from self._hold_for(0.0 if self._fault_abort else self.p.abort_hold)
            self._enter(ABORT_LAND)
            yield from self._land()
        self._enter(ABORT_DISARM)
        yield from self._disarm()
        if self.grippers_on:  # on the ground and disarmed: the object may go now
            self._cmd.gripper_command = (GRIPPER_OFF,) * self.n_grippers
            self.grippers_on = False
            yield from self._wait(self.released, self.p.release_timeout,
                                  "every gripper off on grippers/state")
        self._finish_abort()

    def _finish_abort(self) -> None:
        self._enter(ABORTED)
        self.result = f"aborted: {self.abort_reason}"
        self.running = False


def _age(age: float) -> str:
    return "never received" if not math.isfinite(age) else f"age {age:.3g} s"
