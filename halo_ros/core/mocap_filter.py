"""Twist from motion-capture poses: the filter behind ``mocap_bridge`` (no rclpy, no clock).

Motion-capture drivers (vrpn_mocap, mocap4r2, NatNet bridges) publish the tracked body's pose
only (geometry_msgs/PoseStamped); the flight controller and the mission need nav_msgs/Odometry
with the twist. :class:`MocapFilter` turns a stream of stamped poses into that twist.

The filter, per sample k with stamp t_k (s, the header stamp: capture time, not arrival):

1. finite differences on the stamps, dt = t_k - t_(k-1):
   linear u_k = (p_k - p_(k-1)) / dt (world axes, m/s), the mean velocity over the interval;
   angular w_k = log(q_(k-1)^-1 q_k) / dt (body axes, rad/s, the shortest rotation: a sign flip
   of q, the same attitude, changes nothing);
2. a 2nd-order critically damped low-pass on each: two cascaded first-order stages
   y += a (u - y), a = 1 - exp(-dt / tau), ``tau`` = ``velocity_time_constant`` (linear) or
   ``angular_velocity_time_constant`` (angular). The gain a follows each sample's dt, so a
   dropped sample (a longer dt) is bridged, not mistaken for a stop.

The pose passes through unfiltered (its quaternion sign made continuous); the linear velocity is
published in ``base_link`` axes (R(q_k)^T v), as nav_msgs/Odometry specifies for its twist.

Delay (group delay at low frequency, relative to the stamp), at a steady sample period dt:
``D = dt / 2 + 2 dt e / (1 - e)``, e = exp(-dt / tau) (:func:`filter_delay`): dt / 2 from the
difference (the mean velocity of the last interval belongs to its middle) and
dt e / (1 - e) ~= tau - dt / 2 per stage. At 100 Hz with the defaults: linear 26.1 ms
(tau 15 ms), angular 35.8 ms (tau 20 ms); the corner (-3 dB) frequency is
0.644 / (2 pi tau): 6.8 Hz and 5.1 Hz. Noise at 100 Hz: a white position noise of 0.5 mm
gives 0.013 m/s rms per axis, a white attitude noise of 2 mrad 0.034 rad/s (the simulator's
defaults; test_mocap_filter measures both, and the lag).

Samples refused (counted in :attr:`MocapFilter.counts`, the reason in
:attr:`MocapFilter.last_refusal`): a stamp older than the last accepted one (``out_of_order``),
the same stamp again (``duplicate``), a non-finite value or a quaternion whose norm is off 1 by
more than :data:`QUAT_NORM_TOLERANCE` (``invalid``). A gap longer than ``max_gap`` restarts the
filter (``restarts``): that sample primes it and gives no twist; the next one gives the
difference, the low-pass starting at it (no ramp from zero). The first sample likewise.
:class:`MocapBridgeCore` takes stamps that stay behind the last accepted one for ``max_gap`` s
of its clock as a new time base (``time_base_resets``: a driver restarted, its clock stepped
back, or one pose came stamped in the future), as a restart.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from halo_ros.core.interface_spec import TOPICS
from halo_ros.core.params import ConfigError, param
from halo_ros.core.rotation import quat_multiply, quat_to_matrix
from halo_ros.core.status import OK, STALE, WARN, Status

#: A quaternion whose norm differs from 1 by more is refused (a driver's zero quaternion...).
QUAT_NORM_TOLERANCE = 0.01
#: The bridge's inputs: a pose-only stream (geometry_msgs/PoseStamped) or an Odometry whose
#: twist is recomputed from its poses.
POSE_INPUT = "pose"
ODOM_INPUT = "odom"
MOCAP_INPUTS = (POSE_INPUT, ODOM_INPUT)


@dataclass(frozen=True)
class MocapFilterParams:
    """The filter's time constants and restart gap (s)."""

    velocity_time_constant: float = param(
        0.015, lo=0.0005, hi=1.0, unit="s",
        desc="time constant of each of the two low-pass stages on the linear velocity "
             "(delay about 2 tau - dt / 2)")
    angular_velocity_time_constant: float = param(
        0.02, lo=0.0005, hi=1.0, unit="s",
        desc="time constant of each of the two low-pass stages on the angular velocity")
    max_gap: float = param(0.25, lo=0.001, hi=10.0, unit="s",
                           desc="a gap between pose stamps longer than this restarts the "
                                "velocity filter (that sample gives no twist)")


@dataclass(frozen=True)
class MocapBridgeParams(MocapFilterParams):
    """Parameters of ``mocap_bridge`` (section ``mocap_bridge`` of halo.yaml): which mocap
    stream it reads, the frames, and the filter's (:class:`MocapFilterParams`)."""

    mocap_input: str = param(POSE_INPUT, choices=MOCAP_INPUTS,
                             desc="input type: pose (geometry_msgs/PoseStamped, vrpn_mocap / "
                                  "mocap4r2) or odom (nav_msgs/Odometry whose twist is not "
                                  "trusted: only its pose is read)")
    mocap_topic: str = param(TOPICS["mocap/pose"].name,
                             desc="input topic (vrpn_mocap: /vrpn_mocap/<tracker>/pose)")
    mocap_frame: str = param("world",
                             desc="the input's header frame; other frames are refused; odom's "
                                  "header frame")
    base_frame: str = param("base_link", desc="odom child frame (the tracked rigid body)")
    diagnostics_rate: float = param(1.0, lo=0.0, hi=100.0, unit="Hz",
                                    desc="diagnostics messages per second (0 = none)")

    def __post_init__(self) -> None:
        if not self.mocap_topic.strip():
            raise ConfigError("mocap_bridge.mocap_topic: must not be empty")


def filter_delay(dt: float, tau: float) -> float:
    """Low-frequency group delay (s) of the velocity estimate at a steady period ``dt`` (s)
    and stage time constant ``tau`` (s): difference dt / 2 plus two first-order stages."""
    e = math.exp(-dt / tau)
    return 0.5 * dt + 2.0 * dt * e / (1.0 - e)


@dataclass(frozen=True)
class MocapEstimate:
    """One filtered sample: stamp s; pose of ``base_link`` in the mocap frame; twist."""

    stamp: float
    position: np.ndarray        # (3,) m, world
    quat: np.ndarray            # (4,) [x, y, z, w], sign continuous with the last sample
    velocity_world: np.ndarray  # (3,) m/s, world axes
    linear: np.ndarray          # (3,) m/s, base_link axes (nav_msgs twist)
    angular: np.ndarray         # (3,) rad/s, base_link axes


def _quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of unit quaternion ``q`` [x, y, z, w], shortest rotation."""
    if q[3] < 0.0:
        q = -q
    v = q[:3]
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        return 2.0 * v
    return (2.0 * math.atan2(s, float(q[3])) / s) * v


class _LowPass2:
    """Two cascaded first-order stages with time constant ``tau`` (s), variable step."""

    def __init__(self, tau: float) -> None:
        self.tau = tau
        self.y1: np.ndarray | None = None
        self.y2: np.ndarray | None = None

    def reset(self) -> None:
        self.y1 = self.y2 = None

    def __call__(self, u: np.ndarray, dt: float) -> np.ndarray:
        if self.y1 is None or self.y2 is None:
            self.y1, self.y2 = u.copy(), u.copy()
            return self.y2.copy()
        a = 1.0 - math.exp(-dt / self.tau)
        self.y1 = self.y1 + a * (u - self.y1)
        self.y2 = self.y2 + a * (self.y1 - self.y2)
        return self.y2.copy()


class MocapFilter:
    """Stamped poses in, pose + twist out (module docstring): :meth:`update` per sample."""

    def __init__(self, params: MocapFilterParams | None = None) -> None:
        self.params = params or MocapFilterParams()
        self._lin = _LowPass2(self.params.velocity_time_constant)
        self._ang = _LowPass2(self.params.angular_velocity_time_constant)
        self._last: tuple[float, np.ndarray, np.ndarray] | None = None  # stamp, p, q
        self.counts = {"accepted": 0, "estimates": 0, "out_of_order": 0, "duplicate": 0,
                       "invalid": 0, "restarts": 0, "sign_flips": 0}
        self.last_refusal = ""
        self.last_stamp: float | None = None

    def reset(self) -> None:
        """Forget the history: the next sample primes the filter."""
        self._last = None
        self._lin.reset()
        self._ang.reset()

    def _refuse(self, what: str, why: str) -> None:
        self.counts[what] += 1
        self.last_refusal = f"{what}: {why}"

    def update(self, stamp: float, position: Sequence[float], quat: Sequence[float]
               ) -> MocapEstimate | None:
        """Take one pose (stamp s, position m, quaternion [x, y, z, w] in the mocap frame);
        the estimate, or None (refused, or priming: see the module docstring)."""
        p = np.asarray(position, dtype=float).reshape(3)
        q = np.asarray(quat, dtype=float).reshape(4)
        n = float(np.linalg.norm(q))
        if not (math.isfinite(stamp) and np.all(np.isfinite(p)) and np.all(np.isfinite(q))
                and abs(n - 1.0) <= QUAT_NORM_TOLERANCE):
            self._refuse("invalid", f"stamp {stamp}, position {p.tolist()}, |q| {n:.4g}")
            return None
        q = q / n
        last = self._last
        if last is not None:
            dt = stamp - last[0]
            if dt < 0.0:
                self._refuse("out_of_order", f"stamp {stamp:.6f} s before the last "
                                             f"{last[0]:.6f} s")
                return None
            if dt == 0.0:
                self._refuse("duplicate", f"stamp {stamp:.6f} s again")
                return None
        self.counts["accepted"] += 1
        self.last_stamp = stamp
        if last is None or stamp - last[0] > self.params.max_gap:
            if last is not None:
                self.counts["restarts"] += 1
            self.reset()
            self._last = (stamp, p, q)
            return None
        t0, p0, q0 = last
        dt = stamp - t0
        if float(np.dot(q, q0)) < 0.0:
            q = -q
            self.counts["sign_flips"] += 1
        q0_inv = np.array([-q0[0], -q0[1], -q0[2], q0[3]])
        u_lin = (p - p0) / dt
        u_ang = _quat_log(quat_multiply(q0_inv, q)) / dt
        v_world = self._lin(u_lin, dt)
        w_body = self._ang(u_ang, dt)
        self._last = (stamp, p, q)
        self.counts["estimates"] += 1
        R = quat_to_matrix(q)
        return MocapEstimate(stamp, p, q, v_world, R.T @ v_world, w_body)


#: No accepted pose for longer than this (s) makes the bridge's diagnostics WARN.
STALE_AFTER = 0.5


class MocapBridgeCore:
    """What ``mocap_bridge`` does, without ROS: the frame rule, unstamped samples, the filter,
    health. ``now`` (s) is the node clock, read by the caller."""

    def __init__(self, params: MocapBridgeParams | None = None) -> None:
        self.params = params or MocapBridgeParams()
        self.filter = MocapFilter(self.params)
        self.wrong_frame = 0
        self.unstamped = 0
        self.last_frame_refusal = ""
        self.time_base_resets = 0  # stamps behind the last accepted one for max_gap: taken
        self._received_at: float | None = None
        self._report: tuple[float, int, int] | None = None  # time, estimates, refusals

    def refused(self) -> int:
        """Samples refused so far (any reason)."""
        c = self.filter.counts
        return self.wrong_frame + c["out_of_order"] + c["duplicate"] + c["invalid"]

    def pose(self, now: float, stamp: float | None, frame: str, position: Sequence[float],
             quat: Sequence[float]) -> MocapEstimate | None:
        """One input sample: header ``stamp`` s (None or 0: unstamped, the arrival time ``now``
        stands for it), header ``frame``, pose. The estimate to publish as ``odom``, or None."""
        if frame != self.params.mocap_frame:
            self.wrong_frame += 1
            self.last_frame_refusal = (f"frame {frame!r}, expected mocap_frame "
                                       f"{self.params.mocap_frame!r}")
            return None
        if not stamp:
            self.unstamped += 1
            stamp = now
        f = self.filter
        behind = f.counts["out_of_order"]
        est = f.update(float(stamp), position, quat)
        if f.counts["out_of_order"] > behind and self._received_at is not None and \
                now - self._received_at > self.params.max_gap:
            # every pose behind the last accepted stamp for max_gap: a new time base
            self.time_base_resets += 1
            why = f"{f.last_refusal} for {now - self._received_at:.2f} s: new time base"
            f.reset()
            est = f.update(float(stamp), position, quat)
            f.last_refusal = why
        if est is not None or f.last_stamp == stamp:
            self._received_at = now
        return est

    def diagnostics(self, now: float) -> list[Status]:
        """One status, ``input``: level, rates and counters since the last call."""
        c = self.filter.counts
        p = self.params
        est, ref = c["estimates"], self.refused()
        if self._report is None:
            rate, new_refusals = math.nan, ref
        else:
            t0, e0, r0 = self._report
            rate = (est - e0) / (now - t0) if now > t0 else math.nan
            new_refusals = ref - r0
        self._report = (now, est, ref)
        age = math.inf if self._received_at is None else now - self._received_at
        values = {"topic": p.mocap_topic, "input": p.mocap_input, "frame": p.mocap_frame,
                  "rate_hz": rate, "age_s": age, "estimates": est, "refused": ref,
                  "wrong_frame": self.wrong_frame, "unstamped": self.unstamped,
                  "time_base_resets": self.time_base_resets,
                  **{k: v for k, v in c.items() if k != "estimates"},
                  "velocity_time_constant_s": p.velocity_time_constant,
                  "angular_velocity_time_constant_s": p.angular_velocity_time_constant}
        if math.isfinite(rate) and rate > 0.0:
            values["delay_linear_s"] = filter_delay(1.0 / rate, p.velocity_time_constant)
            values["delay_angular_s"] = filter_delay(1.0 / rate,
                                                     p.angular_velocity_time_constant)
        last = self.filter.last_refusal or self.last_frame_refusal
        if last:
            values["last_refusal"] = last
        if self._received_at is None:
            return [Status(STALE, "input", f"no pose on {p.mocap_topic} yet", values)]
        if age > STALE_AFTER:
            return [Status(WARN, "input", f"no pose for {age:.2f} s", values)]
        if new_refusals:
            return [Status(WARN, "input", f"{new_refusals} samples refused ({last})", values)]
        return [Status(OK, "input", f"{rate:.0f} Hz" if math.isfinite(rate) else "receiving",
                       values)]
