"""Simulator glue (no rclpy): the plant behind the board emulator, motion capture, the grasp.

:class:`SimWorld` owns a :class:`~halo_ros.sim.plant.Plant`, a :class:`MocapModel` and an optional
:class:`GraspObject` on one simulated clock (s since the start). It implements the emulator's
:class:`~halo_ros.sim.emulator.BoardModel`, so a :class:`~halo_ros.sim.emulator.BoardEmulator` built
with ``model=world`` and ``clock=world.clock`` speaks MAVLink / serial to ``hardware_bridge``
exactly as the real boards do, while the plant flies:

- ESC commands u ∈ [0, 1] become thrust through the bridge's calibrated curve
  (:class:`~halo_ros.hardware.bridge.ThrustCurve`, ``hardware_bridge.thrust_curve``), so a
  ``rotor_thrusts`` value T reaches the plant as T (clamped to the thrust range).
- Joint targets go through each servo's position loop, modelled as a first-order lag of
  ``servo_time_constant`` s (the emulator's default servo model is the same kind), then to the
  plant's servos (rate-limited at ``servo_speed``); the board's feedback is the plant's joint
  angles. The lag smooths the stop-and-go of targets that arrive irregularly (a loaded machine),
  as a real servo's loop does; 0 = ideal rate-limited servos.
- ESC telemetry: rpm = rpm_max·sqrt(T/T_max), current = current_max·(T/T_max)^1.5,
  voltage = battery − R·Σcurrent (an assumed propulsion model, display only).

Time: every call first advances the plant to its time ``t`` (fixed steps, :meth:`advance_to`;
the simulator's physics thread also advances it in real time), so commands take effect at the
step they arrive in and the board's feedback is the plant's state at ``t``. The lock is taken per
step, so two threads advancing share the catch-up work. All public methods are thread-safe.

Motion capture (:class:`MocapModel`): the base-link pose is captured at ``rate`` Hz on the
simulated clock (at the first plant step at or after each k/rate), with Gaussian position noise
(m) and a Gaussian rotation-vector attitude noise (rad, applied in the body frame), and delivered
``latency`` s after capture, stamped with the capture time. The twist is expressed in
``base_link`` (nav_msgs/Odometry convention: twist in the child frame): the linear velocity is
the base-link origin's mean velocity over the last capture period (difference of the true
positions, as a mocap system differentiates its poses; the servos move the base link relative to
the CoG in per-step increments, so the instantaneous velocity is not what a tracker sees), the
angular velocity the body rate; both plus Gaussian noise (a filter's output, not a
differentiated noisy pose).

The grasp (:class:`GraspObject`, decisions): a flat object of ``height`` m lying on the ground,
outline in ``world``. :meth:`SimWorld.grasp` attaches it only when every gripper point (ring
plane) is inside the outline by at least ``inside_margin`` m and the mean gripper height above
the object's top is ``grasp_height`` ± ``height_tolerance`` m. The cables' length is that height
at the moment of the grasp: the object then moves rigidly (planar) with the ring, and its weight
is carried (``Plant.attach``: mass lumped at the grippers, balancing the object's CoG) only while
it hangs clear of the ground, i.e. while the grippers are more than ``lift_hysteresis`` m above
the grasp height (it rests again when they come back below it). Release drops it; an object
released in the air lands instantly below where it was (no fall dynamics). The object has no
collision geometry (the plant's ground contact is the ring's joints only).
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from halo_ros.core.config import Config, ConfigError, RobotParams
from halo_ros.core.geometry import Polygon, PolygonError, points_from_flat
from halo_ros.core.rotation import quat_from_euler, quat_multiply, quat_normalize, quat_to_matrix
from halo_ros.hardware.bridge import ThrustCurve
from halo_ros.sim.emulator import MotorTelemetry
from halo_ros.sim.plant import Plant, PlantConfig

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
    seed: int = 1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate) and self.rate > 0.0):
            raise ConfigError(f"simulator.mocap_rate: must be > 0 Hz, got {self.rate}")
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
    a = float(np.linalg.norm(v))
    if a < 1e-12:
        return np.array([0.5 * v[0], 0.5 * v[1], 0.5 * v[2], 1.0]) / math.sqrt(1.0 + 0.25 * a * a)
    s = math.sin(0.5 * a) / a
    return np.array([v[0] * s, v[1] * s, v[2] * s, math.cos(0.5 * a)])


class MocapModel:
    """Captures at a fixed rate on the simulated clock, delivers after a latency (see module)."""

    def __init__(self, config: MocapConfig | None = None) -> None:
        self.config = config or MocapConfig()
        self._rng = np.random.default_rng(self.config.seed)
        self._k = 0  # index of the next capture time k / rate
        self._queue: deque[MocapSample] = deque()
        self.captured = 0

    @property
    def next_capture(self) -> float:
        """Simulated time of the next capture, s."""
        return self._k / self.config.rate

    def wants_capture(self, t: float) -> bool:
        """True when a capture is due at time ``t`` (s)."""
        return t >= self.next_capture - 1e-9

    def capture(self, t: float, position: np.ndarray, quat: np.ndarray,
                velocity_world: np.ndarray, omega_body: np.ndarray) -> MocapSample:
        """Record the true state at ``t`` (s) with noise; queue it for delivery."""
        c = self.config
        rng = self._rng
        R = quat_to_matrix(quat)
        pos = position + c.position_noise * rng.standard_normal(3)
        dq = rotvec_to_quat(c.attitude_noise * rng.standard_normal(3))
        q = quat_normalize(quat_multiply(quat, dq))
        lin = R.T @ velocity_world + c.velocity_noise * rng.standard_normal(3)
        ang = omega_body + c.angular_velocity_noise * rng.standard_normal(3)
        s = MocapSample(t, pos, q, lin, ang)
        self._queue.append(s)
        self.captured += 1
        while self.wants_capture(t):  # skip grid points missed by a coarse step
            self._k += 1
        return s

    def due(self, t: float) -> list[MocapSample]:
        """Samples whose delivery time (capture + latency) is at or before ``t``, oldest first."""
        out = []
        lat = self.config.latency
        while self._queue and self._queue[0].t + lat <= t + 1e-9:
            out.append(self._queue.popleft())
        return out

    def next_delivery(self) -> float:
        """Simulated time of the next delivery (queued sample or next capture), s."""
        if self._queue:
            return self._queue[0].t + self.config.latency
        return self.next_capture + self.config.latency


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
        self._body_cog = None
        self.releases += 1
        return drop


# ------------------------------------------------------------------------ world


@dataclass(frozen=True)
class PropulsionModel:
    """Assumed ESC telemetry model (display only)."""

    rpm_max: float = 9000.0  # at thrust_max
    current_max: float = 25.0  # A per rotor at thrust_max
    battery_voltage: float = 25.2  # V
    resistance: float = 0.01  # ohm


@dataclass
class WorldCounters:
    """Event counters of the simulated world."""

    motor_commands: int = 0
    joint_targets: int = 0
    steps: int = 0
    grasp_requests: int = 0
    grasps: int = 0
    grasp_refusals: int = 0
    releases: int = 0
    lifts: int = 0
    set_downs: int = 0
    max_catch_up_steps: int = 0
    last_grasp: str = ""


@dataclass(frozen=True)
class GraspResult:
    """Answer to a grasp / release request."""

    success: bool
    message: str


@dataclass
class WorldConfig:
    """Everything :func:`world_from_config` reads from the ``simulator`` section."""

    plant: PlantConfig = field(default_factory=PlantConfig)
    mocap: MocapConfig = field(default_factory=MocapConfig)
    obj: GraspObjectConfig | None = None
    initial_position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    initial_yaw: float = 0.0
    initial_form: np.ndarray | None = None
    servo_time_constant: float = 0.05  # s, first-order servo position loop (0 = none)

    def __post_init__(self) -> None:
        tc = self.servo_time_constant
        if not (math.isfinite(tc) and tc >= 0.0):
            raise ConfigError(f"simulator.servo_time_constant: must be >= 0 s, got {tc}")


class SimWorld:
    """Plant + mocap + object on one simulated clock; a BoardModel for the emulator."""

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
        self.object = (GraspObject(cfg.obj, cfg.plant.ground_z) if cfg.obj is not None
                       else None)
        self.counters = WorldCounters()
        self.lock = threading.RLock()
        self._wall0: float | None = None
        self._wall: Callable[[], float] | None = None
        self._esc = np.zeros(self.plant.n)
        self._pending: deque[tuple[float, Callable[[], None]]] = deque()  # time-ordered
        self._last_capture: tuple[float, np.ndarray] | None = None  # t, true base position
        self._servo_cmd = self.plant.joint_targets()  # board target, before the servo loop
        self._q_prev = self.plant.joint_angles()
        self._qdot = np.zeros(self.plant.n)  # joint rates of the last step, rad/s
        tc = self.config.servo_time_constant
        self._servo_alpha = 1.0 - math.exp(-self.plant.dt / tc) if tc > 0.0 else 1.0

    # ------------------------------------------------------------------ clock
    def bind_clock(self, wall: Callable[[], float]) -> None:
        """Run in real time: simulated time = ``wall()`` − its value now (s)."""
        self._wall = wall
        self._wall0 = wall()

    def clock(self) -> float:
        """Simulated time now, s: the bound wall clock's, else the plant's."""
        if self._wall is None or self._wall0 is None:
            return self.plant.time
        return self._wall() - self._wall0

    @property
    def time(self) -> float:
        """Simulated time the plant has reached, s."""
        return self.plant.time

    # ------------------------------------------------------------- stepping
    def advance_to(self, t: float) -> int:
        """Step the plant (and capture mocap, update the object's support) until the plant time
        is the step grid point nearest ``t`` (s). Returns the number of steps."""
        p = self.plant
        end = math.floor(t / p.dt + 0.5)
        n = 0
        while True:  # the lock is taken per step: other threads are served during a catch-up
            with self.lock:
                self._apply_due()
                if n == 0:
                    self._capture_if_due()
                if self._steps_done() >= end:
                    break
                p.step()
                self._after_step()
                self.counters.steps += 1
            n += 1
        with self.lock:
            self.counters.max_catch_up_steps = max(self.counters.max_catch_up_steps, n)
        return n

    def _set_servo_command(self, q: np.ndarray) -> None:
        r = self.robot
        self._servo_cmd = np.clip(np.asarray(q, dtype=float), r.joint_min, r.joint_max)
        if self._servo_alpha >= 1.0:
            self.plant.set_joint_targets(self._servo_cmd)

    def servo_commands(self) -> np.ndarray:
        """The boards' servo targets (rad), before the servos' position loop."""
        with self.lock:
            return self._servo_cmd.copy()

    def _steps_done(self) -> int:
        return round(self.plant.time / self.plant.dt)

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
        if self.mocap.wants_capture(p.time):
            pos, quat = p.base_pose()
            vel, w = p.base_twist()
            prev = self._last_capture
            if prev is not None and p.time > prev[0]:
                vel = (pos - prev[1]) / (p.time - prev[0])  # mean over the capture period
            self._last_capture = (p.time, pos.copy())
            self.mocap.capture(p.time, pos, quat, vel, w)

    def _servo_loop(self) -> None:
        """One step of the servos' first-order position loop toward the board's target."""
        cmd = self._servo_cmd
        cur = self.plant.joint_targets()
        if not np.array_equal(cur, cmd):
            nxt = cur + self._servo_alpha * (cmd - cur)
            if np.max(np.abs(cmd - nxt)) < 1e-6:
                nxt = cmd
            self.plant.set_joint_targets(nxt)

    def _after_step(self) -> None:
        p = self.plant
        q = p.joint_angles()
        self._qdot = (q - self._q_prev) / p.dt
        self._q_prev = q
        self._servo_loop()
        self._capture_if_due()
        obj = self.object
        if obj is not None and obj.grasped:
            change = obj.update_support(self._grip_z())
            if change is True:
                self._carry()
                self.counters.lifts += 1
            elif change is False:
                p.release()
                self.counters.set_downs += 1

    def _carry(self) -> None:
        """Hand the object's weight to the plant (lumped at the grippers)."""
        assert self.object is not None
        ring_cog = self.plant.body().ring_cog[:2]
        self.plant.attach(self.object.config.mass, self.object.body_cog() - ring_cog)

    def take_mocap(self, t: float | None = None) -> list[MocapSample]:
        """Advance to ``t`` (default: the clock) and return the mocap samples due by then."""
        t = self.clock() if t is None else t
        self.advance_to(t)
        with self.lock:
            return self.mocap.due(t)

    # ---------------------------------------------------------- BoardModel
    def apply_motor_commands(self, cmds: np.ndarray, t: float) -> None:
        """ESC commands (0 … 1, rotor order) from time ``t``: thrust through the curve."""
        u = np.clip(np.asarray(cmds, dtype=float), 0.0, 1.0)
        thrust = self.curve.thrust(u)

        def apply() -> None:
            self._esc = u
            self.plant.set_thrust_commands(thrust)

        self.advance_to(t)
        with self.lock:
            self.counters.motor_commands += 1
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
            voltage = np.full(self.plant.n, pm.battery_voltage - pm.resistance * current.sum())
            return MotorTelemetry(pm.rpm_max * np.sqrt(frac), voltage, current)

    # --------------------------------------------------------------- grasp
    def gripper_points_world(self) -> np.ndarray:
        """Gripper points (g, 3) in ``world`` (ring plane), m."""
        with self.lock:
            p = self.plant
            pos, quat = p.base_pose()
            g = p.model.gripper_points(p.joint_angles())
            pts = np.zeros((len(g), 3))
            pts[:, :2] = g
            return pts @ quat_to_matrix(quat).T + pos

    def _grip_z(self) -> float:
        return float(np.mean(self.gripper_points_world()[:, 2]))

    def grasp(self, enable: bool) -> GraspResult:
        """Attach (``enable``) or release the object, in the plant's current state."""
        with self.lock:
            self.counters.grasp_requests += 1
            obj = self.object
            if obj is None:
                return self._grasp_answer(False, "no object configured")
            pos, quat = self.plant.base_pose()
            R = quat_to_matrix(quat)
            grip = self.gripper_points_world()
            grip_z = float(np.mean(grip[:, 2]))
            if enable:
                chk = obj.check(grip)
                if not chk.ok:
                    self.counters.grasp_refusals += 1
                    return self._grasp_answer(False, "not grasped: " + chk.describe())
                obj.attach(pos, R, grip_z)
                self.counters.grasps += 1
                return self._grasp_answer(True, "grasped: " + chk.describe())
            if not obj.grasped:
                return self._grasp_answer(True, "released (nothing was grasped)")
            carried = obj.carried
            drop = obj.release(pos, R, grip_z)
            if carried:
                self.plant.release()
            self.counters.releases += 1
            msg = f"released, dropped from {drop:.3f} m" if drop > 0.0 else "released on the ground"
            return self._grasp_answer(True, msg)

    def _grasp_answer(self, ok: bool, msg: str) -> GraspResult:
        self.counters.last_grasp = msg
        return GraspResult(ok, msg)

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
            }
            if self.object is not None:
                o = self.object
                out.update(object_grasped=o.grasped, object_carried=o.carried,
                           grasps=c.grasps, grasp_refusals=c.grasp_refusals,
                           releases=c.releases, lifts=c.lifts, set_downs=c.set_downs,
                           last_grasp=c.last_grasp)
            return out


# ------------------------------------------------------------------------ config

#: ``simulator`` parameters read by :func:`world_config` and their defaults.
WORLD_DEFAULTS: dict[str, Any] = {
    "rate_hz": 500.0,
    "rotor_time_constant": 0.03,
    "thrust_noise_rel": 0.02,
    "thrust_noise_abs": 0.05,
    "seed": 0,
    "ground": True,
    "ground_z": 0.0,
    "initial_position": [0.0, 0.0, 0.0],
    "initial_yaw": 0.0,
    "initial_form": [],
    "servo_time_constant": 0.05,
    "mocap_rate": 100.0,
    "mocap_latency": 0.01,
    "mocap_position_noise": 0.0005,
    "mocap_attitude_noise": 0.002,
    "mocap_velocity_noise": 0.005,
    "mocap_angular_velocity_noise": 0.005,
    "object_sample": "demo",
    "object_outline": [],
    "object_position": [1.4, 0.0],
    "object_yaw": 0.0,
    "object_mass": 1.25,
    "object_cog": [],
    "object_height": 0.05,
    "grasp_height": 0.25,
    "grasp_height_tolerance": 0.1,
    "grasp_inside_margin": 0.0,
    "lift_hysteresis": 0.005,
}


def _floats(values: Any, n: int | None, name: str) -> np.ndarray:
    try:
        a = np.asarray(values, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"simulator.{name}: must be a list of numbers, got {values!r}") from exc
    if (n is not None and a.size != n) or not np.all(np.isfinite(a)):
        raise ConfigError(f"simulator.{name}: need {n} finite numbers, got {values!r}")
    return a


def object_outline_from(values: dict[str, Any], config: Config | None) -> np.ndarray | None:
    """The object's outline in its own frame: ``object_outline`` (flat [x0, y0, ...]) or the
    ``object_samples`` entry named ``object_sample``; None when both are empty."""
    flat = list(values.get("object_outline") or [])
    name = str(values.get("object_sample", ""))
    if not flat and name:
        samples = config.nodes.get("object_samples", {}) if config else {}
        if name not in samples:
            raise ConfigError(f"simulator.object_sample: no form_optimizer sample named {name!r} "
                              f"(have: {', '.join(sorted(samples)) or 'none'})")
        flat = list(samples[name])
    if not flat:
        return None
    try:
        return points_from_flat(flat)
    except PolygonError as exc:
        raise ConfigError(f"simulator.object_outline: {exc}") from exc


def world_config(values: dict[str, Any], config: Config | None = None) -> WorldConfig:
    """Build a :class:`WorldConfig` from ``simulator`` parameters (missing keys: defaults)."""
    v = {**WORLD_DEFAULTS, **values}
    try:
        plant = PlantConfig(rate_hz=float(v["rate_hz"]),
                            rotor_time_constant=float(v["rotor_time_constant"]),
                            thrust_noise_rel=float(v["thrust_noise_rel"]),
                            thrust_noise_abs=float(v["thrust_noise_abs"]), seed=int(v["seed"]),
                            ground=bool(v["ground"]), ground_z=float(v["ground_z"]))
    except ValueError as exc:
        raise ConfigError(f"simulator: {exc}") from exc
    mocap = MocapConfig(rate=float(v["mocap_rate"]), latency=float(v["mocap_latency"]),
                        position_noise=float(v["mocap_position_noise"]),
                        attitude_noise=float(v["mocap_attitude_noise"]),
                        velocity_noise=float(v["mocap_velocity_noise"]),
                        angular_velocity_noise=float(v["mocap_angular_velocity_noise"]),
                        seed=int(v["seed"]) + 1)
    local = object_outline_from(v, config)
    obj = None
    if local is not None:
        pos = _floats(v["object_position"], 2, "object_position")
        yaw = float(v["object_yaw"])
        cog_local = list(v["object_cog"] or [])
        cog = None
        if cog_local:
            cog = place_outline(_floats(cog_local, 2, "object_cog")[None], pos, yaw)[0]
        obj = GraspObjectConfig(outline=place_outline(local, pos, yaw),
                                mass=float(v["object_mass"]), cog=cog,
                                height=float(v["object_height"]),
                                grasp_height=float(v["grasp_height"]),
                                height_tolerance=float(v["grasp_height_tolerance"]),
                                inside_margin=float(v["grasp_inside_margin"]),
                                lift_hysteresis=float(v["lift_hysteresis"]))
    form = list(v["initial_form"] or [])
    n = config.robot.n_links if config is not None else RobotParams().n_links
    return WorldConfig(plant=plant, mocap=mocap, obj=obj,
                       initial_position=_floats(v["initial_position"], 3, "initial_position"),
                       initial_yaw=float(v["initial_yaw"]),
                       initial_form=_floats(form, n, "initial_form") if form else None,
                       servo_time_constant=float(v["servo_time_constant"]))


def world_from_config(config: Config, values: dict[str, Any] | None = None) -> SimWorld:
    """A :class:`SimWorld` from a loaded halo.yaml (robot, ``simulator`` section overlaid by
    ``values``, and the bridge's thrust curve)."""
    merged = {**config.node_params("simulator"), **(values or {})}
    return SimWorld(config.robot, world_config(merged, config), ThrustCurve.from_config(config))
