"""Simulator core (no rclpy): the plant behind the board emulator, motion capture, the object.

:class:`SimWorld` owns a :class:`~halo_ros.sim.plant.Plant`, a :class:`MocapModel` and an optional
:class:`GraspObject` on one simulated clock (s since the start). It never reads a clock: it is
advanced only by the times passed in (:meth:`SimWorld.advance_to`, and every board call carries
its time ``t``). It implements the emulator's :class:`~halo_ros.sim.emulator.BoardModel`, so a
:class:`~halo_ros.sim.emulator.BoardEmulator` built with ``model=world`` speaks MAVLink / serial
to ``hardware_bridge`` exactly as the real boards do, while the plant flies:

- ESC commands u in [0, 1] become thrust through the bridge's calibrated curve
  (:class:`~halo_ros.hardware.bridge.ThrustCurve`, ``hardware_bridge.thrust_curve``), so a
  ``rotor_thrusts`` value T reaches the plant as T (clamped to the thrust range).
- Joint targets go through each servo's position loop, modelled as a first-order lag of
  ``servo_time_constant`` s, then to the plant's servos (rate-limited at ``servo_speed``); the
  board's feedback is the plant's joint angles. 0 = ideal rate-limited servos.
- ESC telemetry: rpm = rpm_max sqrt(T/T_max), current = current_max (T/T_max)^1.5,
  voltage = pack - R sum(current) (an assumed propulsion model). The pack (``robot.battery_cells``
  LiPo cells) has the open-circuit voltage cells x (3.0 + 1.2 x charge) V, linear in its charge
  (:data:`~halo_ros.core.battery.CELL_EMPTY` .. ``CELL_FULL``); it starts at
  ``battery_charge`` and drains by the current over ``battery_capacity`` Ah (0: it holds its
  charge). Without cells the ESCs report no voltage (NaN).
- Grippers (one per ``robot.gripper_links`` entry): :meth:`SimWorld.apply_gripper_command`
  switches the magnets, :meth:`SimWorld.gripper_state` reports 0 off / 1 on / 2 on and holding.

Time: every call first advances the plant to its time ``t`` (fixed steps), so commands take
effect at the step they arrive in and the board's feedback is the plant's state at ``t``. The
lock is taken per step, so two threads advancing share the catch-up work; all public methods are
thread-safe. A lock-step run (no threads, no DDS)::

    world = world_from_config(load_config(path))            # or SimWorld(robot, world_config(..))
    emu = BoardEmulator(MemoryLink-transport, params, model=world, clock=lambda: t)
    for each step: t += dt; emu.step(now=t); samples = world.take_mocap(t)

Motion capture (:class:`MocapModel`): the base-link pose is captured at ``rate`` Hz on the
simulated clock (at the first plant step at or after each k/rate), with Gaussian position noise
(m) and a Gaussian rotation-vector attitude noise (rad, applied in the body frame), and delivered
``latency`` s after capture, stamped with the capture time. A capture is lost with probability
``dropout`` (its own seeded generator: the surviving samples' noise does not depend on it). The
twist is expressed in ``base_link`` (nav_msgs/Odometry convention): the linear velocity is the
base-link origin's mean velocity over the last capture period (difference of the true
positions, as a tracker differentiates poses), the angular velocity the body rate; both plus
Gaussian noise.

The grasp (:class:`GraspObject`, decisions): a flat object of ``height`` m lying on the ground,
outline in ``world``. It attaches when at least one magnet is on and the grippers that are on
touch it: each inside the outline by at least ``inside_margin`` m, their mean height above the
object's top ``grasp_height`` +/- ``height_tolerance`` m (checked after every step while a magnet
is on and nothing is held). The grippers that are on at that moment hold it (state 2); a magnet
switched on later over the held object's outline joins them; the object drops when every
holding magnet is off. The cables' length is the height at the grasp: the object moves rigidly
(planar) with the ring, and its weight is carried (``Plant.attach``: mass lumped at the holding
grippers, balancing the object's CoG) only while it hangs clear of the ground, i.e. while the
grippers are more than ``lift_hysteresis`` m above the grasp height. An object released in the
air lands instantly below where it was (no fall dynamics). No collision geometry.

Plant differences (``simulator`` parameters only, defaults = none): ``plant_*`` and ``wind_*`` map
to :class:`~halo_ros.sim.perturbation.PlantPerturbation` (the plant's physics); two are world
effects implemented here: ``object_downwash`` = a down force (world -z) on the carried object of
this fraction of the thrust of every rotor whose position lies over the object's outline (tested
in the base-link plane), applied at that rotor's position (held over each step, from the thrust
state of the step before times the rotor gains), and ``mocap_dropout``.
:func:`plant_differences` lists those that differ from their defaults.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from halo_ros.core.battery import CELL_EMPTY, CELL_FULL
from halo_ros.core.config import Config, ConfigError, GraspObjectParams, RobotParams
from halo_ros.core.geometry import Polygon, PolygonError, points_from_flat
from halo_ros.core.params import build, param, reuse
from halo_ros.core.rotation import quat_from_euler, quat_multiply, quat_normalize, quat_to_matrix
from halo_ros.hardware.backends import backend_names
from halo_ros.hardware.backends.halo_board import BOARD_COMMAND_TIMEOUT
from halo_ros.hardware.bridge import BridgeParams, ThrustCurve
from halo_ros.hardware.protocols.registry import DEFAULT_PROTOCOL, PROTOCOLS, describe_protocols
from halo_ros.sim.emulator import DEFAULT_PTY, DEFAULT_URL, MotorTelemetry
from halo_ros.sim.faults import FIELDS as FAULT_FIELDS
from halo_ros.sim.faults import NO_FAULTS, FaultSchedule
from halo_ros.sim.faults import PARAMS as FAULT_PARAMS
from halo_ros.sim.faults import parse as parse_faults
from halo_ros.sim.imu import (
    BoardImu,
    ImuConfig,
    ImuModel,
    ImuReading,
    board_imu,
    specific_force_floats,
)
from halo_ros.sim.perturbation import PlantPerturbation
from halo_ros.sim.plant import Plant, PlantConfig
from halo_ros.sim.sensor import DelayedSamples

#: Ground-truth samples kept for :meth:`SimWorld.take_ground_truth` (10 s at 100 Hz).
TRUTH_BUFFER = 1000

# ------------------------------------------------------------------------ mocap


@dataclass(frozen=True)
class MocapConfig:
    """Motion-capture model: rate Hz, latency s, noise standard deviations (SI, rad)."""

    rate: float = 100.0
    latency: float = 0.01
    position_noise: float = 0.0005  # m
    attitude_noise: float = 0.002  # rad (rotation vector, body frame)
    velocity_noise: float = 0.005  # m/s (base_link axes)
    angular_velocity_noise: float = 0.005  # rad/s (base_link axes)
    dropout: float = 0.0  # probability a capture is lost
    seed: int = 1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate) and self.rate > 0.0):
            raise ConfigError(f"simulator.mocap_rate: must be > 0 Hz, got {self.rate}")
        if not (math.isfinite(self.dropout) and 0.0 <= self.dropout <= 1.0):
            raise ConfigError(f"simulator.mocap_dropout: must be in [0, 1], got {self.dropout}")
        for name in ("latency", "position_noise", "attitude_noise", "velocity_noise",
                     "angular_velocity_noise"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError(f"simulator.mocap_{name}: must be >= 0, got {v}")


@dataclass(frozen=True)
class MocapSample:
    """One measurement: capture time s (simulated clock), base-link pose in ``world``, twist in
    ``base_link`` (m/s, rad/s)."""

    t: float
    position: np.ndarray  # (3,) m
    quat: np.ndarray  # (4,) [x, y, z, w]
    linear: np.ndarray  # (3,) m/s, base_link axes
    angular: np.ndarray  # (3,) rad/s, base_link axes


def rotvec_to_quat(v: np.ndarray) -> np.ndarray:
    """Quaternion [x, y, z, w] of a rotation vector (rad)."""
    vv = np.asarray(v, dtype=float)
    a = math.sqrt(float(vv.dot(vv)))  # np.linalg.norm(v), without its dispatch
    x, y, z = vv.tolist()
    if a < 1e-12:
        d = math.sqrt(1.0 + 0.25 * a * a)
        return np.array([0.5 * x / d, 0.5 * y / d, 0.5 * z / d, 1.0 / d])
    s = math.sin(0.5 * a) / a
    return np.array([x * s, y * s, z * s, math.cos(0.5 * a)])


class MocapModel(DelayedSamples):
    """Captures at a fixed rate on the simulated clock, delivers after a latency (see module)."""

    #: Captures whose noise is drawn at once (the same normals, in the same order, as twelve
    #: per capture: one stream).
    _BLOCK = 256

    def __init__(self, config: MocapConfig | None = None) -> None:
        self.config = config or MocapConfig()
        self._rng = np.random.default_rng(self.config.seed)
        self._noise = np.zeros((0, 12))  # rows of the next captures' normals
        self._noise_i = 0
        self._drop_rng = np.random.default_rng([self.config.seed, 0xD20])  # own stream
        self._k = 0  # index of the next capture time k / rate
        #: Simulated time of the next capture, s (k / rate); read only.
        self.next_capture = 0.0
        self._queue: deque[MocapSample] = deque()
        self.captured = 0
        self.dropped = 0
        self.fault_lost = 0  # captures lost to an injected odom loss

    def wants_capture(self, t: float) -> bool:
        """True when a capture is due at time ``t`` (s)."""
        return t >= self.next_capture - 1e-9

    def capture(self, t: float, position: np.ndarray, quat: np.ndarray,
                velocity_world: np.ndarray, omega_body: np.ndarray,
                lost: bool = False, R: np.ndarray | None = None) -> MocapSample | None:
        """Record the true state at ``t`` (s) with noise; queue it for delivery. Returns the
        sample, or None when it is lost (``dropout``, or ``lost``: an injected odom loss).
        ``R``: ``quat``'s rotation matrix when the caller has it."""
        c = self.config
        if self._noise_i >= len(self._noise):
            self._noise = self._rng.standard_normal((self._BLOCK, 12))
            self._noise_i = 0
        z = self._noise[self._noise_i]  # position, attitude, velocity, rate: 3 each
        self._noise_i += 1
        if R is None:
            R = quat_to_matrix(quat)
        pos = position + c.position_noise * z[0:3]
        dq = rotvec_to_quat(c.attitude_noise * z[3:6])
        q = quat_normalize(quat_multiply(quat, dq))
        lin = R.T.dot(velocity_world) + c.velocity_noise * z[6:9]
        ang = omega_body + c.angular_velocity_noise * z[9:12]
        s: MocapSample | None = MocapSample(t, pos, q, lin, ang)
        self.captured += 1
        while self.wants_capture(t):  # skip grid points missed by a coarse step
            self._k += 1
            self.next_capture = self._k / c.rate
        if lost:
            self.fault_lost += 1
            return None
        if c.dropout > 0.0 and self._drop_rng.random() < c.dropout:
            self.dropped += 1
            return None
        self._queue.append(s)  # type: ignore[arg-type]
        return s


# ------------------------------------------------------------------------ object


@dataclass(frozen=True)
class GraspObjectConfig:
    """The object to grasp. Outline (k, 2) m in ``world`` at rest; CoG (2,) world m."""

    outline: np.ndarray
    mass: float = 1.25  # kg (paper Sec. V-B)
    cog: np.ndarray | None = None  # world xy; None = area centroid
    height: float = 0.05  # m, thickness (top surface at ground_z + height)
    grasp_height: float = 0.25  # m, nominal gripper height above the top when grasping
    height_tolerance: float = 0.1  # m
    inside_margin: float = 0.0  # m, every gripper at least this far inside the outline
    lift_hysteresis: float = 0.005  # m

    def __post_init__(self) -> None:
        try:
            Polygon.from_points(self.outline)
        except PolygonError as exc:
            raise ConfigError(f"simulator.object_outline: {exc}") from exc
        if not (math.isfinite(self.mass) and self.mass > 0.0):
            raise ConfigError(f"simulator.object_mass: must be > 0 kg, got {self.mass}")
        for name in ("height", "grasp_height", "height_tolerance", "inside_margin",
                     "lift_hysteresis"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError(f"simulator.{name}: must be >= 0, got {v}")


def place_outline(points: np.ndarray, position: np.ndarray, yaw: float) -> np.ndarray:
    """Outline (k, 2) given in its own frame, placed at ``position`` (2,) m rotated by ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    return np.asarray(points, dtype=float)[:, :2] @ R.T + np.asarray(position, dtype=float)[:2]


@dataclass(frozen=True)
class GraspCheck:
    """Why a grasp is (not) possible now. Distances m (inside: positive)."""

    ok: bool
    reason: str
    inside: np.ndarray  # (g,) signed distance of each gripper to the outline, m
    height_above_top: float  # m, mean gripper height above the object's top

    def describe(self) -> str:
        d = float(np.min(self.inside)) if self.inside.size else math.nan
        return (f"{self.reason} (min gripper distance inside {d:+.3f} m, gripper height above "
                f"the object {self.height_above_top:.3f} m)")


class GraspObject:
    """State of the object: resting (world outline) or grasped (body-frame outline)."""

    def __init__(self, config: GraspObjectConfig, ground_z: float = 0.0) -> None:
        self.config = config
        self.ground_z = ground_z
        self.polygon = Polygon.from_points(config.outline)  # at rest, world
        cog = self.polygon.centroid if config.cog is None else np.asarray(config.cog, float)
        self._cog_world = cog[:2].copy()
        self.grasped = False
        self.carried = False
        self._body_outline: np.ndarray | None = None  # (k, 2) base-link frame
        self.body_polygon: Polygon | None = None  # the outline in the base-link frame, grasped
        self._body_cog: np.ndarray | None = None  # (2,) base-link frame
        self._grip_z0 = 0.0  # mean gripper height at the grasp, m
        self._z_bottom = ground_z  # world height of the object's bottom, m
        self.grasps = 0
        self.releases = 0

    @property
    def top_z(self) -> float:
        """Height of the object's top surface when resting, m."""
        return self.ground_z + self.config.height

    def rest_cog(self) -> np.ndarray:
        """World xy of the CoG when resting (last put-down place), m."""
        return self._cog_world.copy()

    def check(self, grippers_world: np.ndarray) -> GraspCheck:
        """Can the grippers at ``grippers_world`` (g, 3) grasp the object now?"""
        c = self.config
        inside = self.polygon.signed_distance(grippers_world[:, :2]).d
        above = float(np.mean(grippers_world[:, 2])) - self.top_z
        if self.grasped:
            return GraspCheck(False, "already grasped", inside, above)
        if np.any(inside < c.inside_margin):
            out = int(np.sum(inside < c.inside_margin))
            return GraspCheck(False, f"{out} gripper(s) not over the object", inside, above)
        if abs(above - c.grasp_height) > c.height_tolerance:
            return GraspCheck(False, f"grippers not at the grasp height "
                              f"{c.grasp_height:.2f} +/- {c.height_tolerance:.2f} m",
                              inside, above)
        return GraspCheck(True, "grasp possible", inside, above)

    def attach(self, base_pos: np.ndarray, R: np.ndarray, grip_z: float) -> None:
        """Grasp: fix the outline and CoG in the base-link frame (planar)."""
        def to_body(p: np.ndarray) -> np.ndarray:
            d = np.zeros((len(p), 3))
            d[:, :2] = p - base_pos[:2]
            return (d @ R)[:, :2]  # R^T d per row

        self._body_outline = to_body(self.polygon.vertices)
        self.body_polygon = Polygon.from_points(self._body_outline)
        self._body_cog = to_body(self._cog_world[None])[0]
        self._grip_z0 = grip_z
        self.grasped = True
        self.carried = False
        self.grasps += 1

    def body_cog(self) -> np.ndarray:
        """Object CoG (2,) in the base-link frame while grasped."""
        assert self._body_cog is not None
        return self._body_cog.copy()

    def update_support(self, grip_z: float) -> bool | None:
        """While grasped: carried (True) / resting (False) after this gripper height, or None when
        unchanged."""
        if not self.grasped:
            return None
        lift = grip_z - self._grip_z0
        if not self.carried and lift > self.config.lift_hysteresis:
            self.carried = True
            return True
        if self.carried and lift <= 0.0:
            self.carried = False
            return False
        return None

    def world_outline(self, base_pos: np.ndarray, R: np.ndarray, grip_z: float) -> np.ndarray:
        """Current outline (k, 3) at the object's top height, world m."""
        if self.grasped:
            assert self._body_outline is not None
            pts = np.zeros((len(self._body_outline), 3))
            pts[:, :2] = self._body_outline
            xy = (pts @ R.T)[:, :2] + base_pos[:2]
            z = self.top_z + max(0.0, grip_z - self._grip_z0) if self.carried else self.top_z
        else:
            xy, z = self.polygon.vertices, self.top_z
        out = np.zeros((len(xy), 3))
        out[:, :2] = xy
        out[:, 2] = z
        return out

    def release(self, base_pos: np.ndarray, R: np.ndarray, grip_z: float) -> float:
        """Let go: the object rests where it is (dropped if in the air). Returns the drop m."""
        if not self.grasped:
            return 0.0
        assert self._body_outline is not None and self._body_cog is not None
        drop = max(0.0, grip_z - self._grip_z0) if self.carried else 0.0
        xy = self.world_outline(base_pos, R, grip_z)[:, :2]
        pts = np.zeros(3)
        pts[:2] = self._body_cog
        self._cog_world = (R @ pts)[:2] + base_pos[:2]
        self.polygon = Polygon.from_points(xy)
        self.grasped = False
        self.carried = False
        self._body_outline = None
        self.body_polygon = None
        self._body_cog = None
        self.releases += 1
        return drop


# ------------------------------------------------------------------------ world


@dataclass(frozen=True)
class PropulsionModel:
    """Assumed ESC telemetry model (display only)."""

    rpm_max: float = 9000.0  # at thrust_max
    current_max: float = 25.0  # A per rotor at thrust_max
    resistance: float = 0.01  # ohm, the pack's internal resistance


@dataclass
class WorldCounters:
    """Event counters of the simulated world."""

    motor_commands: int = 0
    joint_targets: int = 0
    gripper_commands: int = 0
    steps: int = 0
    grasps: int = 0
    releases: int = 0
    lifts: int = 0
    set_downs: int = 0
    max_catch_up_steps: int = 0
    last_grasp: str = ""


@dataclass(frozen=True)
class GraspResult:
    """Answer of :meth:`SimWorld.grasp`."""

    success: bool
    message: str


#: Gripper states as :meth:`SimWorld.gripper_state` reports them (and ``grippers/state``).
GRIPPER_OFF, GRIPPER_ON, GRIPPER_HOLDING = 0, 1, 2


@dataclass
class WorldConfig:
    """Everything :func:`world_from_config` reads from the ``simulator`` section."""

    plant: PlantConfig = field(default_factory=PlantConfig)
    mocap: MocapConfig = field(default_factory=MocapConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    obj: GraspObjectConfig | None = None
    initial_position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    initial_yaw: float = 0.0
    initial_form: np.ndarray | None = None
    servo_time_constant: float = 0.05  # s, first-order servo position loop (0 = none)
    object_downwash: float = 0.0  # fraction of the thrust of the rotors over the object
    faults: FaultSchedule = NO_FAULTS  # injected faults (halo_ros.sim.faults)
    battery_charge: float = 1.0  # the pack's charge at the start, 0..1
    battery_capacity: float = 0.0  # Ah; 0: the pack holds its charge

    def __post_init__(self) -> None:
        tc = self.servo_time_constant
        if not (math.isfinite(tc) and tc >= 0.0):
            raise ConfigError(f"simulator.servo_time_constant: must be >= 0 s, got {tc}")
        d = self.object_downwash
        if not (math.isfinite(d) and 0.0 <= d <= 1.0):
            raise ConfigError(f"simulator.object_downwash: must be in [0, 1], got {d}")


class SimWorld:
    """Plant + mocap + object + grippers on one simulated clock; a BoardModel for the emulator.
    Advanced only by explicit times (module docstring)."""

    def __init__(self, robot: RobotParams | None = None, config: WorldConfig | None = None,
                 curve: ThrustCurve | None = None,
                 propulsion: PropulsionModel | None = None) -> None:
        self.config = config or WorldConfig()
        cfg = self.config
        self.plant = Plant(robot, cfg.plant, q=cfg.initial_form,
                           base_position=cfg.initial_position,
                           base_quat=quat_from_euler(0.0, 0.0, cfg.initial_yaw))
        self.robot = self.plant.params
        self.curve = curve or ThrustCurve(thrust_min=self.robot.thrust_min,
                                          thrust_max=self.robot.thrust_max)
        self.propulsion = propulsion or PropulsionModel()
        self.mocap = MocapModel(cfg.mocap)
        self.imu = ImuModel(cfg.imu)
        #: (plant epoch, steps, CoG velocity, omega) before a step that ends in an IMU sample
        self._imu_prev: tuple[int, int, list[float], list[float]] | None = None
        #: the same at the last IMU sample's state
        self._imu_now: tuple[int, int, list[float], list[float]] | None = None
        self._imu_snapshot()
        self.object = (GraspObject(cfg.obj, cfg.plant.ground_z) if cfg.obj is not None
                       else None)
        self.counters = WorldCounters()
        self.lock = threading.RLock()
        self._esc = np.zeros(self.plant.n)
        self.battery_used = 0.0  # Ah drawn from the pack
        self._battery_t: float | None = None  # s of the last drain update
        self._pending: deque[tuple[float, Callable[[], None]]] = deque()  # time-ordered
        self._last_capture: tuple[float, np.ndarray] | None = None  # t, true base position
        self._servo_cmd = self.plant.joint_targets()  # board target, before the servo loop
        self._q_prev = self.plant.joint_angles()
        self._qdot = np.zeros(self.plant.n)  # joint rates of the last step, rad/s
        self._q_version = self.plant.joint_version  # of _q_prev
        self._qdot_zero = True
        self._servo_seen: int | None = None  # joint_version at which the targets were = cmd
        tc = self.config.servo_time_constant
        self._servo_alpha = 1.0 - math.exp(-self.plant.dt / tc) if tc > 0.0 else 1.0
        self.n_grippers = len(self.plant.model.gripper_links)
        self._magnets = np.zeros(self.n_grippers, dtype=bool)
        self._magnets_on = False  # any magnet on
        self._holding = np.zeros(self.n_grippers, dtype=bool)
        self._downwash = np.zeros(3)  # world force on the carried object, N (last step)
        self._downwash_rotors = np.zeros(self.plant.n, dtype=bool)
        self._downwash_set = False  # the plant has downwash forces set
        self._downwash_cache: tuple[np.ndarray, np.ndarray, np.ndarray, Polygon] | None = None
        #: joint_version, points, their mean x and y (base-link frame, m)
        self._grip_cache: tuple[int, np.ndarray, float, float] | None = None
        # injected faults and the ground truth
        self.faults: FaultSchedule = cfg.faults
        self._fault_next = self.faults.changes()[0] if self.faults else math.inf
        self._fault_reported = -math.inf  # fault events reported up to this time, s
        self._stuck = np.zeros(self.plant.n, dtype=bool)
        self._stuck_q = np.zeros(self.plant.n)
        self._truth: deque[MocapSample] = deque(maxlen=TRUTH_BUFFER)

    # ------------------------------------------------------------------ clock
    def clock(self) -> float:
        """The simulated time the world has reached, s (a clock for a lock-step emulator)."""
        return self.plant.time

    @property
    def time(self) -> float:
        """Simulated time the plant has reached, s."""
        return self.plant.time

    # ------------------------------------------------------------- stepping
    def advance_to(self, t: float) -> int:
        """Step the plant (and capture mocap, update the object) until the plant time is the
        step grid point nearest ``t`` (s); never backwards. Returns the number of steps."""
        p = self.plant
        end = math.floor(t / p.dt + 0.5)
        if p.steps >= end and not self._pending and not self.mocap.wants_capture(p.time):
            return 0  # reached, nothing to apply or capture (what the loop below would find)
        n = 0
        while True:  # the lock is taken per step: other threads are served during a catch-up
            with self.lock:
                if self._pending:
                    self._apply_due()
                if n == 0:
                    self._capture_if_due()
                if p.steps >= end:
                    self.counters.max_catch_up_steps = max(self.counters.max_catch_up_steps, n)
                    break
                if p.time + 0.5 * p.dt >= self._fault_next:
                    self._apply_faults()
                if self._downwash_set or self.config.object_downwash > 0.0:
                    self._apply_downwash()
                p.step()
                self._after_step()
                self.counters.steps += 1
            n += 1
        return n

    def _set_servo_command(self, q: np.ndarray) -> None:
        r = self.robot
        self._servo_cmd = np.clip(np.asarray(q, dtype=float), r.joint_min, r.joint_max)
        if self._stuck.any():  # a stuck servo holds where it was
            self._servo_cmd[self._stuck] = self._stuck_q[self._stuck]
        self._servo_seen = None
        if self._servo_alpha >= 1.0:
            self.plant.set_joint_targets(self._servo_cmd)

    def servo_commands(self) -> np.ndarray:
        """The boards' servo targets (rad), before the servos' position loop."""
        with self.lock:
            return self._servo_cmd.copy()

    def _steps_done(self) -> int:
        return self.plant.steps

    def _apply_due(self) -> None:
        """Apply the queued board commands whose time has come (lock held)."""
        now = self.plant.time + 0.5 * self.plant.dt
        while self._pending and self._pending[0][0] <= now:
            self._pending.popleft()[1]()

    def _at(self, t: float, action: Callable[[], None]) -> None:
        """Run ``action`` at plant time ``t``: now if reached, else queued (lock held)."""
        if t <= self.plant.time + 0.5 * self.plant.dt and not self._pending:
            action()
        else:
            self._pending.append((t, action))
            if len(self._pending) > 1 and self._pending[-2][0] > t:  # keep time order
                self._pending = deque(sorted(self._pending, key=lambda x: x[0]))
            self._apply_due()

    def _capture_if_due(self) -> None:
        p = self.plant
        t = p.time
        if self.mocap.wants_capture(t):
            pos, quat, vel, w, R = p.base_state()
            self._truth.append(MocapSample(t, pos, quat, R.T.dot(vel), w))
            prev = self._last_capture
            if prev is not None and t > prev[0]:
                vel = (pos - prev[1]) / (t - prev[0])  # mean over the capture period
            self._last_capture = (t, pos.copy())
            lost = bool(self.faults) and self.faults.odom_lost(t)
            self.mocap.capture(t, pos, quat, vel, w, lost=lost, R=R)

    def _servo_loop(self) -> None:
        """One step of the servos' first-order position loop toward the board's target."""
        version = self.plant.joint_version
        if version == self._servo_seen:
            return  # the targets are the command and nothing changed them since
        cmd = self._servo_cmd
        cur = self.plant.joint_targets()
        if cur.tolist() != cmd.tolist():  # not np.array_equal (cheaper)
            nxt = cur + self._servo_alpha * (cmd - cur)
            if np.abs(cmd - nxt).max() < 1e-6:
                nxt = cmd
            self.plant.set_joint_targets(nxt)
        else:
            self._servo_seen = version

    def _after_step(self) -> None:
        p = self.plant
        version = p.joint_version
        if version != self._q_version:
            q = p.joint_angles()
            self._qdot = (q - self._q_prev) / p.dt
            self._q_prev = q
            self._q_version = version
            self._qdot_zero = False
        elif not self._qdot_zero:  # the joints did not change: (q - q_prev) / dt = 0
            self._qdot = np.zeros(p.n)
            self._qdot_zero = True
        if version != self._servo_seen:
            self._servo_loop()
        t = p.time
        if self.mocap.wants_capture(t):
            self._capture_if_due()
        due = self.imu.next_capture - 1e-9  # ImuModel.wants_capture
        if t >= due:
            self._sample_imu()
            due = self.imu.next_capture - 1e-9
        if t + p.dt >= due:
            self._imu_snapshot()
        obj = self.object
        if obj is None:
            return
        if not obj.grasped:
            if self._magnets_on:
                self._try_attach()
            return
        change = obj.update_support(self._grip_z())
        if change is True:
            self._carry()
            self.counters.lifts += 1
        elif change is False:
            p.release()
            self.counters.set_downs += 1

    def _carry(self) -> None:
        """Hand the object's weight to the plant (lumped at the holding grippers)."""
        assert self.object is not None
        ring_cog = self.plant.body().ring_cog[:2]
        self.plant.attach(self.object.config.mass, self.object.body_cog() - ring_cog,
                          grippers=np.flatnonzero(self._holding))

    # ------------------------------------------------------------ downwash
    def downwash(self) -> tuple[np.ndarray, np.ndarray]:
        """The downwash of the last step: force (3,) N in ``world`` on the carried object and
        which rotors (n,) were over its outline."""
        with self.lock:
            return self._downwash.copy(), self._downwash_rotors.copy()

    def _apply_downwash(self) -> None:
        """Set the plant's external forces for the next step (lock held)."""
        frac = self.config.object_downwash
        obj = self.object
        if frac <= 0.0 or obj is None or not obj.carried or obj.body_polygon is None:
            if self._downwash_set:
                self.plant.set_external_forces(np.zeros((0, 3)), np.zeros((0, 3)))
                self._downwash_cache = None
                self._downwash = np.zeros(3)
                self._downwash_rotors = np.zeros(self.plant.n, dtype=bool)
                self._downwash_set = False
            return
        p = self.plant
        q = p.joint_angles()
        cache = self._downwash_cache
        if cache is None or cache[3] is not obj.body_polygon or not np.array_equal(cache[0], q):
            rotors = p.model.rotor_positions(q)  # (n, 3) base-link frame
            over = obj.body_polygon.contains(rotors[:, :2])
            cache = self._downwash_cache = (q, rotors[over], over, obj.body_polygon)
        points, over = cache[1], cache[2]
        forces = np.zeros((len(points), 3))
        forces[:, 2] = -frac * self._actual_thrusts()[over]
        p.set_external_forces(points, forces)
        self._downwash = forces.sum(axis=0) if len(forces) else np.zeros(3)
        self._downwash_rotors = over
        self._downwash_set = True

    def _actual_thrusts(self) -> np.ndarray:
        """Rotor thrust states (n,) N times the plant's rotor gains (what the rotors blow)."""
        return self.plant.thrusts() * self.plant.rotor_gains()

    # ------------------------------------------------------ faults, ground truth
    def _apply_faults(self) -> None:
        """Bring the plant faults in effect at the plant time (lock held): rotor gains, stuck
        servos (each holds the angle it has when it sticks)."""
        p = self.plant
        now = p.time + 0.5 * p.dt
        f = self.faults
        p.set_fault_gains(f.rotor_gains(now))
        stuck = f.stuck_joints(now)
        new = stuck & ~self._stuck
        if new.any():
            q = p.joint_angles()
            self._stuck_q[new] = q[new]
            self._stuck = stuck
            targets = p.joint_targets()
            targets[new] = q[new]
            p.set_joint_targets(targets)
            self._set_servo_command(self._servo_cmd)
        self._fault_next = f.next_change(now)

    def take_fault_events(self) -> list[tuple[float, str]]:
        """(time s, line) of each fault start / stop the world has passed since the last call
        (:meth:`FaultSchedule.events`)."""
        with self.lock:
            now = self.plant.time + 0.5 * self.plant.dt
            if not self.faults or now <= self._fault_reported:
                return []
            out = self.faults.events(self._fault_reported, now)
            self._fault_reported = now
            return out

    def take_ground_truth(self, t: float) -> list[MocapSample]:
        """Advance to ``t`` (s) and return the true base-link states captured since the last
        call, oldest first: at every mocap capture time (also while mocap is lost), no noise,
        no latency; twist in ``base_link`` (instantaneous velocity, body rate). At most
        :data:`TRUTH_BUFFER` are kept."""
        self.advance_to(t)
        with self.lock:
            out = list(self._truth)
            self._truth.clear()
            return out

    def board_imu(self, t: float) -> BoardImu:
        """The boards' IMU estimate at ``t`` (s): :func:`~halo_ros.sim.imu.board_imu` of the
        plant's attitude, body rates and CoG vertical velocity."""
        self.advance_to(t)
        with self.lock:
            p = self.plant
            return board_imu(p.attitude(), p.omega(), p.cog_vertical_velocity())

    def take_mocap(self, t: float) -> list[MocapSample]:
        """Advance to ``t`` (s) and return the mocap samples due by then, oldest first."""
        self.advance_to(t)
        with self.lock:
            return self.mocap.due(t)

    def _imu_snapshot(self) -> None:
        """Keep the CoG velocity and omega before a step that ends in an IMU sample (the
        ones :meth:`_sample_imu` just read when it ran at this state)."""
        p = self.plant
        now = self._imu_now
        if now is not None and now[0] == p.epoch and now[1] == p.steps:
            self._imu_prev = now
        else:
            self._imu_prev = (p.epoch, p.steps, p.cog_velocity().tolist(), p.omega().tolist())

    def _sample_imu(self) -> None:
        """Take the IMU samples due by the plant's time from its state (lock held; see
        :mod:`halo_ros.sim.imu`). The CoG acceleration and omega_dot are the means over the
        step just taken (the velocity and rate differences: what an accelerometer integrates
        over its sample, and cheap); after a reset or a payload change (the CoG, hence its
        velocity, is redefined) the plant's instantaneous derivatives."""
        p = self.plant
        prev = self._imu_prev
        epoch, steps = p.epoch, p.steps
        v, w, R, (cx, cy, cz) = p.imu_state()
        if prev is not None and prev[0] == epoch and prev[1] == steps - 1:
            k = 1.0 / p.dt
            self._imu_now = (epoch, steps, v, w)
            v0, w0 = prev[2], prev[3]
            a_cog = ((v[0] - v0[0]) * k, (v[1] - v0[1]) * k, (v[2] - v0[2]) * k)
            wdot = ((w[0] - w0[0]) * k, (w[1] - w0[1]) * k, (w[2] - w0[2]) * k)
        else:
            a_cog, w, wdot = (x.tolist() for x in p.base_kinematics())
        accel = specific_force_floats(R, a_cog, w, wdot, (-cx, -cy, -cz), self.robot.gravity)
        imu = self.imu
        t = p.time
        while imu.wants_capture(t):
            d = t - imu.next_capture
            imu.capture((w[0] - wdot[0] * d, w[1] - wdot[1] * d, w[2] - wdot[2] * d), accel)

    def imu_samples(self, t: float) -> list[ImuReading]:
        """Advance to ``t`` (s) and return the IMU samples due by then, oldest first (the
        board sends them; an optional :class:`~halo_ros.sim.emulator.BoardModel` method)."""
        self.advance_to(t)
        with self.lock:
            return self.imu.due(t)

    def next_imu_delivery(self) -> float:
        """Simulated time of the next IMU delivery, s (inf without an IMU)."""
        with self.lock:
            return self.imu.next_delivery()

    # ---------------------------------------------------------- BoardModel
    def apply_motor_commands(self, cmds: np.ndarray, t: float) -> None:
        """ESC commands (0 ... 1, rotor order) from time ``t``: thrust through the curve."""
        u = np.minimum(np.maximum(np.asarray(cmds, dtype=float), 0.0), 1.0)  # clip, cheaper
        c0, c1, c2 = self.curve.coeffs
        # ThrustCurve.thrust of the clipped u (on Python floats: the same values, cheaper)
        thrust = [c0 + x * (c1 + c2 * x) for x in u.tolist()] if u.ndim == 1 else \
            c0 + u * (c1 + c2 * u)

        def apply() -> None:
            self._esc = u
            self.plant.set_thrust_commands(thrust)

        self.advance_to(t)
        with self.lock:
            self.counters.motor_commands += 1
            p = self.plant
            if t <= p.time + 0.5 * p.dt and not self._pending:  # what _at does now
                apply()
            else:
                self._at(t, apply)

    def apply_joint_targets(self, q: np.ndarray, t: float) -> None:
        """Servo targets (rad) from time ``t``."""
        target = np.array(q, dtype=float)
        self.advance_to(t)
        with self.lock:
            self.counters.joint_targets += 1
            self._at(t, lambda: self._set_servo_command(target))

    def joint_angles(self, t: float) -> np.ndarray:
        """Measured joint angles at ``t`` (rad). The plant time is on a 2 ms grid and another
        thread may already have stepped it past ``t``: the angles are carried to ``t`` along the
        last step's joint rates (at most 10 steps), so the board's finite-difference velocities
        stay exact."""
        self.advance_to(t)
        with self.lock:
            p = self.plant
            shift = min(max(t - p.time, -10 * p.dt), 10 * p.dt)
            return p.joint_angles() + self._qdot * shift

    def motor_telemetry(self, t: float) -> MotorTelemetry:
        """ESC telemetry at ``t`` from the rotor thrust states (module docstring)."""
        self.advance_to(t)
        with self.lock:
            pm = self.propulsion
            frac = np.clip(self.plant.thrusts() / self.robot.thrust_max, 0.0, 1.0)
            current = pm.current_max * frac ** 1.5
            total = float(current.sum())
            voltage = np.full(self.plant.n, self.pack_voltage(t, total) - pm.resistance * total)
            return MotorTelemetry(pm.rpm_max * np.sqrt(frac), voltage, current)

    def pack_voltage(self, t: float, current: float) -> float:
        """The pack's open-circuit voltage (V) at ``t`` after draining ``current`` (A) since
        the last call (module docstring); NaN without cells."""
        cfg, cells = self.config, self.robot.battery_cells
        if self._battery_t is not None and t > self._battery_t and cfg.battery_capacity > 0.0:
            self.battery_used += current * (t - self._battery_t) / 3600.0
        self._battery_t = t if self._battery_t is None else max(self._battery_t, t)
        if cells <= 0:
            return math.nan
        charge = cfg.battery_charge
        if cfg.battery_capacity > 0.0:
            charge = max(charge - self.battery_used / cfg.battery_capacity, 0.0)
        return cells * (CELL_EMPTY + (CELL_FULL - CELL_EMPTY) * charge)

    def apply_gripper_command(self, on: np.ndarray, t: float) -> None:
        """Magnets on/off (bool per gripper, ``robot.gripper_links`` order) from time ``t``."""
        cmd = np.asarray(on).reshape(-1).astype(bool)
        if cmd.shape != (self.n_grippers,):
            raise ValueError(f"gripper command: need {self.n_grippers} values, got {cmd.size}")
        self.advance_to(t)
        with self.lock:
            self.counters.gripper_commands += 1
            self._at(t, lambda: self._set_magnets(cmd))

    def gripper_state(self, t: float) -> np.ndarray:
        """Per gripper at ``t``: 0 off, 1 on, 2 on and holding (uint8)."""
        self.advance_to(t)
        with self.lock:
            st = self._magnets.astype(np.uint8)
            st[self._holding & self._magnets] = GRIPPER_HOLDING
            return st

    # --------------------------------------------------------------- grasp
    def gripper_points_world(self) -> np.ndarray:
        """Gripper points (g, 3) in ``world`` (ring plane), m."""
        with self.lock:
            p = self.plant
            pos, quat = p.base_pose()
            return self._gripper_points_body() @ quat_to_matrix(quat).T + pos

    def _gripper_points_body(self) -> np.ndarray:
        """Gripper points (g, 3) in the base-link frame (z = 0), m; cached on the joint angles
        (they change only while the ring transforms). Do not modify the returned array."""
        return self._grip_points()[1]

    def _grip_points(self) -> tuple[int, np.ndarray, float, float]:
        """(joint_version, gripper points (g, 3) base-link frame, their mean x, mean y), m."""
        version = self.plant.joint_version
        cache = self._grip_cache
        if cache is None or cache[0] != version:
            g = self.plant.model.gripper_points(self.plant.joint_angles())
            pts = np.zeros((len(g), 3))
            pts[:, :2] = g
            mx, my = (g.mean(axis=0).tolist() if len(g) else (0.0, 0.0))
            cache = self._grip_cache = (version, pts, mx, my)
        return cache

    def _grip_z(self) -> float:
        """Mean world height of the gripper points, m (the height of their mean point: the
        mean of gripper_points_world()[:, 2] to rounding, without the matrices)."""
        _, _, mx, my = self._grip_points()
        return self.plant.world_z(mx, my)

    def _set_magnets(self, on: np.ndarray) -> None:
        """Switch the magnets (lock held): attach, join, drop as the module docstring says."""
        self._magnets = on.copy()
        self._magnets_on = bool(on.any())
        obj = self.object
        if obj is None:
            return
        if not obj.grasped:
            if on.any():
                self._try_attach()
            return
        p = self.plant
        g = p.model.gripper_points(p.joint_angles())
        assert obj.body_polygon is not None
        over = obj.body_polygon.signed_distance(g).d >= obj.config.inside_margin
        holding = on & (self._holding | over)
        if not holding.any():
            self._release()
            return
        if not np.array_equal(holding, self._holding):
            self._holding = holding
            if obj.carried:
                self._carry()  # re-split the weight over the grippers that hold now

    def _try_attach(self) -> None:
        """Attach when the grippers that are on touch the object (lock held)."""
        obj = self.object
        assert obj is not None
        grip = self.gripper_points_world()
        chk = obj.check(grip[self._magnets])
        if not chk.ok:
            self.counters.last_grasp = "magnets on, not grasped: " + chk.describe()
            return
        pos, quat = self.plant.base_pose()
        obj.attach(pos, quat_to_matrix(quat), float(np.mean(grip[:, 2])))
        self._holding = self._magnets.copy()
        self.counters.grasps += 1
        self.counters.last_grasp = (f"grasped at t={self.time:.3f} s by "
                                    f"{int(self._holding.sum())} gripper(s): " + chk.describe())

    def _release(self) -> None:
        """Every holding magnet is off: the object drops (lock held)."""
        obj = self.object
        assert obj is not None
        pos, quat = self.plant.base_pose()
        carried = obj.carried
        drop = obj.release(pos, quat_to_matrix(quat), self._grip_z())
        if carried:
            self.plant.release()
        self._holding[:] = False
        self.counters.releases += 1
        self.counters.last_grasp = (f"released at t={self.time:.3f} s, " +
                                    (f"dropped from {drop:.3f} m" if drop > 0.0
                                     else "on the ground"))

    def grasp(self, enable: bool) -> GraspResult:
        """Every magnet on (``enable``) or off now, at the world's time: the gripper rule above,
        for a driver without board gripper frames. Success = grasped (on) / released (off)."""
        with self.lock:
            self.counters.gripper_commands += 1
            if self.object is None:
                self._magnets[:] = bool(enable)
                self._magnets_on = bool(enable) and self.n_grippers > 0
                return GraspResult(False, "no object configured")
            was = self.object.grasped
            self._set_magnets(np.full(self.n_grippers, bool(enable)))
            held = self.object.grasped
            if enable:
                return GraspResult(held, "already grasped" if was else self.counters.last_grasp)
            return GraspResult(True, self.counters.last_grasp if was
                               else "released (nothing was grasped)")

    def object_outline(self) -> np.ndarray | None:
        """Current object outline (k, 3) in ``world`` (top surface), or None."""
        with self.lock:
            if self.object is None:
                return None
            pos, quat = self.plant.base_pose()
            return self.object.world_outline(pos, quat_to_matrix(quat), self._grip_z())

    # ------------------------------------------------------------- status
    def status(self) -> dict[str, Any]:
        """A snapshot for diagnostics (SI)."""
        with self.lock:
            p = self.plant
            pos, _quat = p.base_pose()
            c = self.counters
            out: dict[str, Any] = {
                "sim_time": p.time,
                "steps": c.steps,
                "max_catch_up_steps": c.max_catch_up_steps,
                "base_x": pos[0], "base_y": pos[1], "base_z": pos[2],
                "mass": p.body().mass,
                "thrust_sum": float(p.thrusts().sum()),
                "thrust_max": float(p.thrusts().max()),
                "motor_commands": c.motor_commands,
                "joint_target_msgs": c.joint_targets,
                "mocap_samples": self.mocap.captured,
                "mocap_dropped": self.mocap.dropped,
                "imu_samples": self.imu.captured,
                "mocap_fault_lost": self.mocap.fault_lost,
                "gripper_commands": c.gripper_commands,
                "magnets_on": int(self._magnets.sum()),
                "grippers_holding": int((self._holding & self._magnets).sum()),
            }
            if self.object is not None:
                o = self.object
                out.update(object_grasped=o.grasped, object_carried=o.carried,
                           grasps=c.grasps, releases=c.releases, lifts=c.lifts,
                           set_downs=c.set_downs, downwash_z=float(self._downwash[2]),
                           last_grasp=c.last_grasp)
            return out


# ------------------------------------------------------------------------ config


@dataclass(frozen=True)
class SimulatorParams:
    """Every ``simulator`` parameter (the node's schema; the world reads the plant, mocap,
    object and plant-difference ones). SI units; defaults = a plant equal to the model."""

    # board link (the emulated boards listen where hardware_bridge sends by default)
    transport: str = param(DEFAULT_PROTOCOL, choices=PROTOCOLS,
                           desc="board link protocol: " + describe_protocols()
                           + " (a serial-port protocol creates a pty at serial_port)")
    mavlink_url: str = param(DEFAULT_URL,
                             desc="board end of the MAVLink link (the bridge sends to it)")
    serial_port: str = param(DEFAULT_PTY, desc="serial: symlink made to the board pty")
    servo_bus: str = param("halo_board", choices=backend_names("servos"),
                           desc="who serves the joints' servos: halo_board (the emulated link "
                                "board) | dynamixel (an emulated Dynamixel bus on a pty at "
                                "dynamixel_pty, the config's dynamixel section)")
    dynamixel_pty: str = param("/tmp/halo_dxl", desc="servo_bus dynamixel: symlink made to the "
                                                     "bus pty")
    signing_key: str = reuse(BridgeParams, "signing_key")
    feedback_rate: float = param(100.0, lo=1.0, hi=1000.0, unit="Hz",
                                 desc="board joint feedback rate")
    telemetry_rate: float = param(10.0, lo=0.1, hi=100.0, unit="Hz",
                                  desc="ESC telemetry / board status rate")
    command_timeout: float = param(BOARD_COMMAND_TIMEOUT, lo=0.01, hi=10.0, unit="s",
                                   desc="without a motor command the boards start the "
                                   "failsafe (or stop the motors)")
    esc_arm_time: float = param(0.1, lo=0.0, hi=10.0, unit="s",
                                desc="safe commands needed before the ESCs arm")
    # the boards' failsafe on link loss (halo_ros.sim.board_failsafe)
    failsafe_descent_speed: float = param(0.4, lo=0.0, hi=2.0, unit="m/s",
                                          desc="command timeout while flying: the boards "
                                          "descend at this speed on their IMU (0 = cut the "
                                          "motors at once)")
    failsafe_ramp_time: float = param(1.0, lo=0.0, hi=10.0, unit="s",
                                      desc="the failsafe's descent speed ramps up over this")
    failsafe_max_tilt: float = param(0.6, lo=0.05, hi=1.5, unit="rad",
                                     desc="the failsafe cuts the motors past this tilt")
    failsafe_max_time: float = param(20.0, lo=0.5, hi=600.0, unit="s",
                                     desc="the failsafe cuts the motors this long after it "
                                     "took over")
    # plant
    rate_hz: float = param(500.0, lo=500.0, hi=20000.0, unit="Hz",
                           desc="plant integration rate (RK4)")
    rotor_time_constant: float = param(0.03, lo=0.0, hi=1.0, unit="s",
                                       desc="first-order rotor lag (0 = none)")
    thrust_noise_rel: float = param(0.02, lo=0.0, hi=1.0, desc="relative thrust noise std")
    thrust_noise_abs: float = param(0.05, lo=0.0, hi=10.0, unit="N",
                                    desc="additive thrust noise std")
    seed: int = param(0, lo=0, hi=2**31 - 1, desc="noise seed (mocap uses seed + 1)")
    ground: bool = param(True, desc="simulate the ground plane")
    ground_z: float = param(0.0, lo=-100.0, hi=100.0, unit="m", desc="ground height")
    initial_position: tuple = param([0.0, 0.0, 0.0], length=3, unit="m",
                                    desc="base link position at start (world)")
    initial_yaw: float = param(0.0, lo=-math.pi, hi=math.pi, unit="rad",
                               desc="base link yaw at start")
    initial_form: tuple = param([], kind="float[]", unit="rad",
                                desc="joint angles at start ([] = regular polygon)")
    servo_time_constant: float = param(0.05, lo=0.0, hi=1.0, unit="s",
                                       desc="servo position loop as a first-order lag "
                                       "(0 = ideal rate-limited servos)")
    # motion capture -> odom
    mocap_rate: float = param(100.0, lo=1.0, hi=1000.0, unit="Hz", desc="odom rate")
    mocap_latency: float = param(0.01, lo=0.0, hi=1.0, unit="s",
                                 desc="from capture to publication")
    mocap_position_noise: float = param(0.0005, lo=0.0, hi=1.0, unit="m",
                                        desc="position noise std")
    mocap_attitude_noise: float = param(0.002, lo=0.0, hi=1.0, unit="rad",
                                        desc="attitude noise std (rotation vector)")
    mocap_velocity_noise: float = param(0.005, lo=0.0, hi=10.0, unit="m/s",
                                        desc="linear velocity noise std")
    mocap_angular_velocity_noise: float = param(0.005, lo=0.0, hi=10.0, unit="rad/s",
                                                desc="angular velocity noise std")
    mocap_dropout: float = param(0.0, lo=0.0, hi=1.0,
                                 desc="probability a mocap sample is lost (seeded)")
    # the board's IMU at the base-link origin -> hardware_bridge's imu (halo_ros.sim.imu)
    imu_rate: float = param(400.0, lo=0.0, hi=2000.0, unit="Hz",
                            desc="IMU sample rate (0 = no IMU frames)")
    imu_latency: float = param(0.001, lo=0.0, hi=1.0, unit="s",
                               desc="from IMU sample to the board sending it")
    imu_gyro_noise: float = param(BridgeParams.imu_gyro_noise, lo=0.0, hi=10.0, unit="rad/s",
                                  desc="gyro white noise std per sample")
    imu_accel_noise: float = param(BridgeParams.imu_accel_noise, lo=0.0, hi=100.0,
                                   unit="m/s^2", desc="accelerometer white noise std per sample")
    imu_gyro_bias: tuple = param([0.0, 0.0, 0.0], length=3, lo=-10.0, hi=10.0, unit="rad/s",
                                 desc="constant gyro bias (body FLU)")
    imu_accel_bias: tuple = param([0.0, 0.0, 0.0], length=3, lo=-100.0, hi=100.0,
                                  unit="m/s^2", desc="constant accelerometer bias (body FLU)")
    mocap_output: str = param("odom", choices=("odom", "pose"),
                              desc="odom: nav_msgs/Odometry on odom (pose and twist); pose: "
                                   "geometry_msgs/PoseStamped on mocap/pose only, as a real "
                                   "mocap driver (mocap_bridge makes odom of it)")
    # how the plant differs from the robot block (never read by the controller)
    plant_mass_scale: float = param(1.0, lo=0.1, hi=10.0, desc="every link mass x this")
    plant_extra_masses: tuple = param([], kind="float[]",
                                      desc="flat triples [link (1-based), offset along the "
                                      "link m, kg] of point masses on the links")
    plant_inertia_scale: float = param(1.0, lo=0.1, hi=10.0, desc="ring inertia x this")
    plant_rotor_gains: tuple = param([], kind="float[]", lo=0.0, hi=2.0,
                                     desc="actual thrust = commanded x gain, one per rotor "
                                     "([] = all 1)")
    plant_rotor_time_constant: tuple = param([], kind="float[]", lo=0.0, hi=1.0, unit="s",
                                             desc="rotor lag, one value or one per rotor "
                                             "([] = rotor_time_constant)")
    plant_tilt_error: float = param(0.0, lo=-0.5, hi=0.5, unit="rad",
                                    desc="added to every rotor tilt")
    wind_force: tuple = param([0.0, 0.0, 0.0], length=3, lo=-100.0, hi=100.0, unit="N",
                              desc="steady wind force at the CoG (world)")
    wind_gust_amplitude: float = param(0.0, lo=0.0, hi=100.0, unit="N",
                                       desc="sine gust along the wind (x without wind)")
    wind_gust_frequency: float = param(0.0, lo=0.0, hi=100.0, unit="Hz",
                                       desc="sine gust frequency; corner frequency of the "
                                       "random gust (1 Hz if 0)")
    wind_gust_noise: float = param(0.0, lo=0.0, hi=100.0, unit="N",
                                   desc="rms of a seeded random gust along the wind "
                                   "(first-order Gauss-Markov, Dryden-like)")
    object_downwash: float = param(0.0, lo=0.0, hi=1.0,
                                   desc="down force on the carried object: this fraction of "
                                   "the thrust of every rotor over its outline")
    battery_charge: float = param(1.0, lo=0.0, hi=1.0,
                                  desc="the flight pack's charge at the start (its voltage "
                                       "robot.battery_cells x (3.0 + 1.2 x charge) V)")
    battery_capacity: float = param(0.0, lo=0.0, hi=1000.0, unit="Ah",
                                    desc="the pack drains by the rotors' current over this "
                                         "(0 = it holds its charge)")
    # injected faults (halo_ros.sim.faults; t in s of simulated time since the start)
    fault_rotor_loss: tuple = param([], kind="float[]",
                                    desc="flat triples [t s, rotor (1-based), remaining gain "
                                    "0..1, ...]: from t the rotor gives that fraction of its "
                                    "commanded thrust")
    fault_servo_stuck: tuple = param([], kind="float[]",
                                     desc="flat pairs [t s, joint (1-based), ...]: from t the "
                                     "servo holds where it is")
    fault_odom_loss: tuple = param([], kind="float[]",
                                   desc="flat pairs [t s, duration s, ...]: no mocap samples "
                                   "(duration 0 = for good)")
    fault_feedback_loss: tuple = param([], kind="float[]",
                                       desc="flat pairs [t s, duration s, ...]: the boards send "
                                       "no joint feedback, the motors still obey (0 = for good)")
    fault_link_loss: tuple = param([], kind="float[]",
                                   desc="flat pairs [t s, duration s, ...]: the board link is "
                                   "silent both ways (0 = for good)")
    # the object
    object_sample: str = reuse(GraspObjectParams, "sample")
    object_outline: tuple = param([], kind="float[]", unit="m",
                                  desc="flat [x0, y0, ...] outline, overrides object_sample")
    object_position: tuple = reuse(GraspObjectParams, "position")
    object_yaw: float = reuse(GraspObjectParams, "yaw")
    object_mass: float = reuse(GraspObjectParams, "mass")
    object_cog: tuple = reuse(GraspObjectParams, "cog")
    object_height: float = reuse(GraspObjectParams, "height")
    grasp_height: float = reuse(GraspObjectParams, "grasp_height")
    grasp_height_tolerance: float = param(0.1, lo=0.0, hi=10.0, unit="m",
                                          desc="allowed deviation from grasp_height")
    grasp_inside_margin: float = param(0.0, lo=-1.0, hi=1.0, unit="m",
                                       desc="every holding gripper this far inside the outline")
    lift_hysteresis: float = param(0.005, lo=0.0, hi=1.0, unit="m",
                                   desc="rise above the grasp height before the object hangs")
    # time and outputs (the node)
    publish_clock: bool = param(False, desc="be the time source: step the world in fixed "
                                "steps of 1/clock_rate and publish /clock")
    clock_rate: float = param(200.0, lo=10.0, hi=10000.0, unit="Hz",
                              desc="/clock steps per simulated second with publish_clock (at "
                              "least the fastest node's rate)")
    real_time_factor: float = param(1.0, lo=0.0, hi=100.0, runtime=True,
                                    desc="with publish_clock: simulated s per wall s "
                                    "(0 = as fast as possible)")
    sync_lead: float = param(0.008, lo=0.0, hi=1.0, unit="s",
                             desc="with publish_clock: the clock waits while the flight "
                             "controller's wrench_cmd or the bridge's motor commands trail it "
                             "by more (joint_states: one feedback period more); at least one "
                             "controller period plus one clock step, below two periods "
                             "(0 = never wait)")
    sync_timeout: float = param(3.0, lo=0.01, hi=60.0, unit="s",
                                desc="with publish_clock: wall time a silent followed node (hung "
                                "or dead; a disarm lets wrench_cmd go at once) may hold the "
                                "clock before it is let go until its next message")
    object_rate: float = param(5.0, lo=0.0, hi=100.0, unit="Hz",
                               desc="simulator/object rate (0 = never)")
    world_frame: str = param("world", desc="odom header frame")
    base_frame: str = param("base_link", desc="odom child frame")
    diagnostics_rate: float = param(1.0, lo=0.1, hi=50.0, unit="Hz", desc="diagnostics rate")
    max_lag: float = param(0.05, lo=0.001, hi=10.0, unit="s",
                           desc="physics behind its clock (or schedule) before a warning; "
                           "with publish_clock a larger debt is dropped (slower than real time)")

    def __post_init__(self) -> None:
        if len(self.plant_extra_masses) % 3:
            raise ConfigError("simulator.plant_extra_masses: needs flat triples [link, offset "
                              f"m, kg], got {len(self.plant_extra_masses)} numbers")
        for kind in FAULT_FIELDS:  # tuple sizes, times, gains (index ranges: world_config)
            parse_faults(kind, getattr(self, FAULT_PARAMS[kind]))
        if self.object_cog and len(self.object_cog) != 2:
            raise ConfigError(f"simulator.object_cog: need [] or [x, y], got "
                              f"{list(self.object_cog)}")


#: The plant/disturbance parameters (what :func:`plant_differences` looks at), in order.
PLANT_DIFFERENCE_PARAMS = ("plant_mass_scale", "plant_extra_masses", "plant_inertia_scale",
                           "plant_rotor_gains", "plant_rotor_time_constant", "plant_tilt_error",
                           "wind_force", "wind_gust_amplitude", "wind_gust_frequency",
                           "wind_gust_noise", "object_downwash", "mocap_dropout",
                           "battery_charge", "battery_capacity")


def simulator_params(values: Mapping[str, Any] | SimulatorParams | None = None
                     ) -> SimulatorParams:
    """Validated ``simulator`` parameters from a mapping (halo.yaml section, ROS values)."""
    if isinstance(values, SimulatorParams):
        return values
    return build(SimulatorParams, values or {}, "simulator")


def plant_differences(values: Mapping[str, Any] | SimulatorParams | None
                      ) -> list[tuple[str, object]]:
    """(name, value) of each plant/disturbance parameter that differs from its default (lists
    as lists), in :data:`PLANT_DIFFERENCE_PARAMS` order: what plant a run flew."""
    p = simulator_params(values)
    default = SimulatorParams()
    out: list[tuple[str, object]] = []
    for name in PLANT_DIFFERENCE_PARAMS:
        v = getattr(p, name)
        if v != getattr(default, name):
            out.append((name, list(v) if isinstance(v, tuple) else v))
    return out


def plant_perturbation(p: SimulatorParams, n_links: int) -> PlantPerturbation:
    """The plant-level differences (``plant_*``, ``wind_*``) as a PlantPerturbation."""
    gains = tuple(p.plant_rotor_gains)
    if gains and len(gains) != n_links:
        raise ConfigError(f"simulator.plant_rotor_gains: need [] or {n_links} values, got "
                          f"{len(gains)}")
    taus = tuple(p.plant_rotor_time_constant)
    if taus and len(taus) not in (1, n_links):
        raise ConfigError(f"simulator.plant_rotor_time_constant: need [], 1 or {n_links} "
                          f"values, got {len(taus)}")
    flat = p.plant_extra_masses
    extra = []
    for i in range(0, len(flat), 3):
        link, offset, kg = flat[i:i + 3]
        if link != int(link) or not 1 <= link <= n_links:
            raise ConfigError(f"simulator.plant_extra_masses: link {link:g} is not in "
                              f"1..{n_links}")
        extra.append((int(link), float(offset), float(kg)))
    return PlantPerturbation(mass_scale=p.plant_mass_scale, extra_masses=tuple(extra),
                             inertia_scale=p.plant_inertia_scale, rotor_gains=gains,
                             rotor_time_constant=taus, tilt_error=p.plant_tilt_error,
                             wind_force=(float(p.wind_force[0]), float(p.wind_force[1]),
                                         float(p.wind_force[2])),
                             wind_gust_amplitude=p.wind_gust_amplitude,
                             wind_gust_frequency=p.wind_gust_frequency,
                             wind_gust_noise=p.wind_gust_noise)


def object_outline_from(p: SimulatorParams, config: Config | None) -> np.ndarray | None:
    """The object's outline in its own frame: ``object_outline`` (flat [x0, y0, ...]) or the
    ``object_samples`` entry named ``object_sample``; None when both are empty."""
    flat = list(p.object_outline)
    name = p.object_sample
    if not flat and name:
        samples = config.nodes.get("object_samples", {}) if config else {}
        if name not in samples:
            raise ConfigError(f"simulator.object_sample: no object_samples entry named {name!r} "
                              f"(have: {', '.join(sorted(samples)) or 'none'})")
        flat = list(samples[name])
    if not flat:
        return None
    try:
        return points_from_flat(flat)
    except PolygonError as exc:
        raise ConfigError(f"simulator.object_outline: {exc}") from exc


def world_config(values: Mapping[str, Any] | SimulatorParams | None = None,
                 config: Config | None = None) -> WorldConfig:
    """A :class:`WorldConfig` from ``simulator`` parameters (a mapping is validated by
    :class:`SimulatorParams`: unknown keys refused, missing keys = defaults)."""
    p = simulator_params(values)
    robot = config.robot if config is not None else RobotParams()
    pert = plant_perturbation(p, robot.n_links)
    try:
        plant = PlantConfig(rate_hz=p.rate_hz, rotor_time_constant=p.rotor_time_constant,
                            thrust_noise_rel=p.thrust_noise_rel,
                            thrust_noise_abs=p.thrust_noise_abs, seed=p.seed,
                            ground=p.ground, ground_z=p.ground_z, perturbation=pert)
    except ValueError as exc:
        raise ConfigError(f"simulator: {exc}") from exc
    mocap = MocapConfig(rate=p.mocap_rate, latency=p.mocap_latency,
                        position_noise=p.mocap_position_noise,
                        attitude_noise=p.mocap_attitude_noise,
                        velocity_noise=p.mocap_velocity_noise,
                        angular_velocity_noise=p.mocap_angular_velocity_noise,
                        dropout=p.mocap_dropout, seed=p.seed + 1)
    imu = ImuConfig(rate=p.imu_rate, latency=p.imu_latency, gyro_noise=p.imu_gyro_noise,
                    accel_noise=p.imu_accel_noise, gyro_bias=tuple(p.imu_gyro_bias),
                    accel_bias=tuple(p.imu_accel_bias), seed=p.seed, gravity=robot.gravity)
    local = object_outline_from(p, config)
    obj = None
    if local is not None:
        pos = np.asarray(p.object_position, dtype=float)
        cog = None
        if p.object_cog:
            cog = place_outline(np.asarray(p.object_cog, dtype=float)[None], pos,
                                p.object_yaw)[0]
        obj = GraspObjectConfig(outline=place_outline(local, pos, p.object_yaw),
                                mass=p.object_mass, cog=cog, height=p.object_height,
                                grasp_height=p.grasp_height,
                                height_tolerance=p.grasp_height_tolerance,
                                inside_margin=p.grasp_inside_margin,
                                lift_hysteresis=p.lift_hysteresis)
    n = robot.n_links
    form = np.asarray(p.initial_form, dtype=float)
    if form.size and form.size != n:
        raise ConfigError(f"simulator.initial_form: need [] or {n} values, got {form.size}")
    return WorldConfig(plant=plant, mocap=mocap, imu=imu, obj=obj,
                       initial_position=np.asarray(p.initial_position, dtype=float),
                       initial_yaw=p.initial_yaw, initial_form=form if form.size else None,
                       servo_time_constant=p.servo_time_constant,
                       object_downwash=p.object_downwash,
                       faults=FaultSchedule.from_values(p, n),
                       battery_charge=p.battery_charge, battery_capacity=p.battery_capacity)


def world_from_config(config: Config, values: Mapping[str, Any] | None = None) -> SimWorld:
    """A :class:`SimWorld` from a loaded halo.yaml (robot, ``simulator`` section overlaid by
    ``values``, and the bridge's thrust curve)."""
    merged = {**config.node_params("simulator"), **(values or {})}
    return SimWorld(config.robot, world_config(merged, config), ThrustCurve.from_config(config))
