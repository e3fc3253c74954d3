"""Robot model and flight control: the pure core.

Modules:

- ``config``: the robot description (halo.yaml) and config loading, ``ConfigError``.
- ``params``: ``param()`` schema fields, the one source of every parameter's default and range.
- ``rotation``: quaternion and rotation helpers.
- ``geometry``: 2-D polygon geometry (signed distance, simplification, CoG).
- ``model``: the ring's kinematics, mass properties and allocation matrix Q.
- ``allocation``: the paper's pseudo-inverse and the bounded allocation.
- ``flight``: the flight controller algorithm (``FlightController``: PID, observer, payload).
- ``flight_core``: the clocked flight core (``FlightCore``: arming, failsafes, input rules).
- ``faults``: rotor-loss detector, IMU inertial estimator and accelerometer touchdown.
- ``interface_spec``: the public interface as data (topics, services, QoS kinds, roles).
- ``joints``: joint names and the rule for reading named joint angles.
- ``mocap_filter``: twist from mocap poses (finite differences + 2nd-order low-pass), the
  ``mocap_bridge`` core.
- ``battery``: the flight pack monitor (``BatteryMonitor``: filtered voltage, low and critical).
- ``clock``: ages of timestamped samples (the freshness rule).
- ``status``: health reports independent of ROS.
- ``signals``: ``StopFlag``, a process's stop on SIGINT/SIGTERM (no lock in the handler).

May import: numpy, osqp, yaml and ``halo_ros.core`` only. Never rclpy, never a clock: time is an
argument of every function that needs it.
"""
