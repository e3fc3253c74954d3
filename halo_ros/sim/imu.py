"""IMU model of the simulated board (no rclpy): gyro and accelerometer of ``base_link``.

The IMU is mounted at the origin of ``base_link`` (link 1's frame) with its axes (x forward, y
left, z up: FLU). From the plant's rigid-body state (:meth:`~halo_ros.sim.plant.Plant.
base_kinematics`) its true readings are

- gyro = omega, the body rate (rad/s, body axes);
- accel = the specific force R^T (a_base - g_vec) (m/s^2, body axes), g_vec = (0, 0, -g) in
  ``world``: +g on z at rest level, 0 in free fall; the base-link origin's acceleration is
  a_base = a_cog + R (omega_dot x r + omega x (omega x r)), r = the base-link origin relative to
  the CoG (body axes, = -cog), since the plant integrates the CoG. The world takes a_cog and
  omega_dot as their means over the plant step that ends at the sample (velocity and rate
  differences, :meth:`~halo_ros.sim.world.SimWorld.imu_samples`). The servos' internal motion
  (the CoG moving in the body while the ring transforms, <= servo_speed) is neglected, as the
  plant's quasi-static form change neglects it.

:class:`ImuModel` samples at ``rate`` Hz on the simulated clock: sample k is taken at exactly
k / rate, from the first plant step at or after it (the gyro carried back to k / rate along
omega_dot, first order; the accel held), and delivered ``latency`` s later stamped with k /
rate. Each reading is the true one plus a constant bias and Gaussian white noise (std per
sample) from its own generator (seeded with ``[seed, 0x1B0]``: the plant's, the mocap's and
the wind's streams do not change whether the IMU is on or its samples are read). Six normals
are drawn per sample whatever the noise settings, so one noise setting does not shift the other.

:class:`BoardImu` is what the board firmware makes of the same IMU for itself (its failsafe
descent flies on it, :mod:`halo_ros.sim.board_failsafe`): attitude, body rates and the
integrated vertical acceleration. The simulated board's estimate is exact (:func:`board_imu`:
the plant's attitude, body rate and CoG vertical velocity at the reading's time), no noise.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from halo_ros.core.config import ConfigError, RobotParams
from halo_ros.sim.sensor import DelayedSamples

#: The second word of the IMU noise generator's seed (its own stream, see the module).
IMU_STREAM = 0x1B0


@dataclass(frozen=True)
class BoardImu:
    """The board's own IMU estimate: attitude quaternion [x, y, z, w] (``world`` from the base
    link, gravity-levelled), body rates (3,) rad/s, and the vertical velocity integrated from
    the accelerometer (m/s, any constant offset: only changes are used)."""

    quat: np.ndarray
    omega: np.ndarray
    vz: float


def board_imu(quat: np.ndarray, omega: np.ndarray, cog_velocity_z: float) -> BoardImu:
    """The simulated board's estimate (exact, see the module) from the plant's attitude
    [x, y, z, w], body rate (3,) rad/s and CoG vertical velocity (m/s)."""
    return BoardImu(quat, omega, float(cog_velocity_z))


@dataclass(frozen=True)
class ImuConfig:
    """IMU model: rate Hz (0 = no IMU), latency s, white noise std per sample (rad/s, m/s^2),
    constant biases (3,) (rad/s, m/s^2, body FLU), seed, gravity m/s^2."""

    rate: float = 400.0
    latency: float = 0.001
    gyro_noise: float = 0.003
    accel_noise: float = 0.05
    gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    seed: int = 0
    gravity: float = RobotParams.gravity

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate) and self.rate >= 0.0):
            raise ConfigError(f"simulator.imu_rate: must be >= 0 Hz, got {self.rate}")
        for name in ("latency", "gyro_noise", "accel_noise"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError(f"simulator.imu_{name}: must be >= 0, got {v}")
        for name in ("gyro_bias", "accel_bias"):
            v = tuple(getattr(self, name))
            if len(v) != 3 or not all(math.isfinite(x) for x in v):
                raise ConfigError(f"simulator.imu_{name}: need 3 finite values, got {list(v)}")


@dataclass(frozen=True)
class ImuReading:
    """One IMU sample: time s (simulated clock), gyro rad/s, accel m/s^2 (body FLU, x y z)."""

    t: float
    gyro: tuple[float, float, float]
    accel: tuple[float, float, float]


Vec = Sequence[float]


def specific_force(R: Sequence[Vec] | np.ndarray, a_cog: Vec, omega: Vec, omega_dot: Vec,
                   r: Vec, gravity: float) -> tuple[float, float, float]:
    """Specific force (m/s^2, body axes) at the body point ``r`` (m, from the CoG, body axes)
    of a rigid body with CoG acceleration ``a_cog`` (m/s^2, world), rate ``omega`` (rad/s) and
    ``omega_dot`` (rad/s^2, body), attitude ``R`` (body to world, 3 x 3):
    R^T (a_cog + (0, 0, g)) + omega_dot x r + omega x (omega x r)."""
    rows = [float(v) for row in R for v in row]
    return specific_force_floats(
        rows, [float(v) for v in a_cog], [float(v) for v in omega],
        [float(v) for v in omega_dot], [float(v) for v in r], gravity)


def specific_force_floats(R: Sequence[float], a_cog: Vec, omega: Vec, omega_dot: Vec, r: Vec,
                          gravity: float) -> tuple[float, float, float]:
    """:func:`specific_force` of Python floats, ``R`` row-major (9,): numpy's overhead would be
    most of the cost of these 3-vectors."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R
    ax, ay, az = a_cog
    az += gravity
    wx, wy, wz = omega
    dx, dy, dz = omega_dot
    rx, ry, rz = r
    cx, cy, cz = wy * rz - wz * ry, wz * rx - wx * rz, wx * ry - wy * rx  # omega x r
    return (r00 * ax + r10 * ay + r20 * az + dy * rz - dz * ry + wy * cz - wz * cy,
            r01 * ax + r11 * ay + r21 * az + dz * rx - dx * rz + wz * cx - wx * cz,
            r02 * ax + r12 * ay + r22 * az + dx * ry - dy * rx + wx * cy - wy * cx)


class ImuModel(DelayedSamples):
    """Samples at a fixed rate on the simulated clock, delivers after a latency (see module)."""

    #: Noise rows drawn at once (the same sequence as six at a time: one stream).
    _BLOCK = 256

    def __init__(self, config: ImuConfig | None = None) -> None:
        self.config = config or ImuConfig()
        c = self.config
        self._rng = np.random.default_rng([c.seed, IMU_STREAM])
        self._noise: list[list[float]] = []
        self._gyro_bias = tuple(float(v) for v in c.gyro_bias)
        self._accel_bias = tuple(float(v) for v in c.accel_bias)
        self._k = 0  # index of the next sample time k / rate
        #: Simulated time of the next sample, s (k / rate; inf without an IMU); read only.
        self.next_capture = 0.0 if self.enabled else math.inf
        self._queue: deque[ImuReading] = deque()
        self.captured = 0

    @property
    def enabled(self) -> bool:
        """False with ``rate`` 0 (no IMU)."""
        return self.config.rate > 0.0

    def wants_capture(self, t: float) -> bool:
        """True when a sample is due at time ``t`` (s)."""
        return t >= self.next_capture - 1e-9

    def capture(self, gyro: Vec, accel: Vec) -> ImuReading:
        """Record the true readings (rad/s, m/s^2, body FLU) of the sample due now (time
        :attr:`next_capture`) with bias and noise; queue it for delivery."""
        c = self.config
        if not self._noise:
            self._noise = self._rng.standard_normal((self._BLOCK, 6)).tolist()[::-1]
        z = self._noise.pop()
        sg, sa = c.gyro_noise, c.accel_noise
        bg, ba = self._gyro_bias, self._accel_bias
        s = ImuReading(self.next_capture,
                       (float(gyro[0]) + bg[0] + sg * z[0], float(gyro[1]) + bg[1] + sg * z[1],
                        float(gyro[2]) + bg[2] + sg * z[2]),
                       (float(accel[0]) + ba[0] + sa * z[3], float(accel[1]) + ba[1] + sa * z[4],
                        float(accel[2]) + ba[2] + sa * z[5]))
        self._k += 1
        self.next_capture = self._k / c.rate if c.rate > 0.0 else math.inf
        self.captured += 1
        self._queue.append(s)
        return s
