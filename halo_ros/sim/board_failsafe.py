"""The boards' failsafe on link loss: a controlled descent on the board's own IMU, not a cut.

The logic is the link board firmware's own: ``firmware/pico/halo_failsafe.py`` (pure Python,
MicroPython and CPython), loaded from the source checkout or the installed
``share/halo_ros/firmware/pico/`` (:func:`firmware_module`). Its docstring has the rules
(hover estimate, vertical PI loop, level hold through the allocation's pseudo-inverse, the cut
on touchdown, tilt or time). This module wraps it for :class:`~halo_ros.sim.emulator.
BoardEmulator`: numpy in and out, times on the emulator's clock, the robot as
:class:`RobotParams`, the ESC curve as the bridge's :class:`ThrustCurve`.

The emulated board's IMU is the plant's state (:class:`~halo_ros.sim.imu.BoardImu`, the
model's ``board_imu``); the firmware estimates the same quantities from its gyro and
accelerometer (``firmware/pico/halo_imu.py``).
"""

from __future__ import annotations

import importlib.util
import sys
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import numpy as np

from halo_ros.core.config import RobotParams, installed_share_paths
from halo_ros.hardware.bridge import ThrustCurve
from halo_ros.sim.imu import BoardImu

#: The firmware file with the failsafe logic, relative to the firmware folder.
FIRMWARE_MODULE = "halo_failsafe.py"


def firmware_dir() -> Path:
    """The Pico firmware folder: the source checkout's ``firmware/pico`` (an editable install),
    else the installed ``share/halo_ros/firmware/pico`` (ament index, ``sys.prefix``,
    ``AMENT_PREFIX_PATH``). FileNotFoundError when none has :data:`FIRMWARE_MODULE`."""
    candidates = [Path(__file__).resolve().parents[2] / "firmware" / "pico",
                  *installed_share_paths("firmware", "pico")]
    for c in candidates:
        if (c / FIRMWARE_MODULE).is_file():
            return c
    raise FileNotFoundError(f"{FIRMWARE_MODULE} not found in " +
                            ", ".join(str(c) for c in candidates))


def firmware_module() -> ModuleType:
    """The firmware's ``halo_failsafe`` module (loaded once, as ``halo_ros.sim._halo_failsafe``)."""
    name = "halo_ros.sim._halo_failsafe"
    mod = sys.modules.get(name)
    if mod is None:
        spec = importlib.util.spec_from_file_location(name, firmware_dir() / FIRMWARE_MODULE)
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        sys.modules[name] = mod
    return mod


fw = firmware_module()
HOVER_FILTER: float = fw.HOVER_FILTER
LEAK_TIME: float = fw.LEAK_TIME
AIRBORNE_FRACTION: float = fw.AIRBORNE_FRACTION
TOUCHDOWN_TIME: float = fw.TOUCHDOWN_TIME


def ring_of(robot: RobotParams):
    """The firmware's ``Ring`` of ``robot``."""
    return fw.Ring({k: getattr(robot, k) for k in fw.RING_FIELDS})


class VerticalEstimator:
    """The board's vertical velocity, m/s: the firmware's estimator fed with the integrated
    accelerometer ``vz`` of :class:`~halo_ros.sim.imu.BoardImu` (any offset: only its changes
    count) on the emulator's clock; :meth:`hold` stops the leak (during the descent)."""

    def __init__(self) -> None:
        self._est = fw.VerticalEstimator()
        self._last: tuple[float, float] | None = None  # t s, raw vz m/s

    @property
    def v(self) -> float:
        return self._est.v

    @property
    def leak(self) -> bool:
        return self._est.leak

    def update(self, t: float, vz_raw: float) -> float:
        last = self._last
        if last is not None and t > last[0]:
            self._est.update(t - last[0], float(vz_raw) - last[1])
        if last is None or t > last[0]:
            self._last = (t, float(vz_raw))
        return self._est.v

    def hold(self, on: bool = True) -> None:
        """Stop (``on``) or restart the leak."""
        self._est.hold(on)


_D = fw.DEFAULTS


@dataclass(frozen=True)
class FailsafeParams:
    """Board failsafe settings (``simulator.failsafe_*``; defaults: the firmware's). SI units."""

    descent_speed: float = _D["failsafe_descent_speed"]  # m/s; 0 = cut at the watchdog
    ramp_time: float = _D["failsafe_ramp_time"]  # s
    max_tilt: float = _D["failsafe_max_tilt"]  # rad
    max_time: float = _D["failsafe_max_time"]  # s
    attitude_frequency: float = fw.ATTITUDE_FREQUENCY  # rad/s

    @property
    def enabled(self) -> bool:
        return self.descent_speed > 0.0

    def settings(self):
        """The firmware's ``Settings``."""
        return fw.Settings(self.descent_speed, self.ramp_time, self.max_tilt, self.max_time,
                           self.attitude_frequency)


@dataclass(frozen=True)
class FailsafeSetup:
    """What the board firmware knows for its failsafe: the settings, the robot (mass, inertia,
    allocation, thrust range) and the ESC thrust curve."""

    params: FailsafeParams
    robot: RobotParams
    curve: ThrustCurve


class DescentFailsafe:
    """One failsafe descent (the firmware's ``Descent``), started at ``t0`` (s, emulator clock)
    with the hover thrusts ``hover`` (n,) N at the form ``q`` (rad), the IMU reading ``imu``
    and the board's vertical velocity estimate ``v0`` (m/s)."""

    def __init__(self, params: FailsafeParams, robot: RobotParams, curve: ThrustCurve,
                 t0: float, hover: np.ndarray, q: np.ndarray, imu: BoardImu,
                 v0: float = 0.0) -> None:
        self.p = params
        self.robot = robot
        self.curve = curve
        self.t0 = float(t0)
        self.hover = np.asarray(hover, dtype=float).copy()
        self._d = fw.Descent(params.settings(), ring_of(robot), self.hover.tolist(),
                             np.asarray(q, dtype=float).tolist())
        self._vz0 = float(imu.vz) - float(v0)  # v = imu.vz - _vz0

    @property
    def reason(self) -> str:
        """Why it cut ("" while descending)."""
        return self._d.reason

    @property
    def max_tilt_seen(self) -> float:
        return self._d.max_tilt_seen

    def thrusts(self, now: float, imu: BoardImu) -> np.ndarray | None:
        """Rotor thrusts (n,) N at ``now``, or None: cut (:attr:`reason` says why)."""
        t = self._d.thrusts(now - self.t0, [float(v) for v in imu.quat],
                            [float(v) for v in imu.omega], float(imu.vz) - self._vz0)
        return None if t is None else np.array(t)

    def commands(self, now: float, imu: BoardImu) -> np.ndarray | None:
        """ESC commands (n,) in [0, 1] at ``now`` (the thrusts through the curve), or None."""
        t = self.thrusts(now, imu)
        return None if t is None else self.curve.command(t)


def airborne(hover: np.ndarray, robot: RobotParams) -> bool:
    """The hover thrusts carry the robot (at least :data:`AIRBORNE_FRACTION` of its weight)."""
    return bool(fw.airborne([float(v) for v in hover], ring_of(robot)))
