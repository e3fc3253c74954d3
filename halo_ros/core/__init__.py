"""Robot model and flight control: the pure core.

What lives here: the robot description and config loading (``config``), rotations, 2-D polygon
geometry, the kinematic/mass/allocation model of the ring (``model``), the paper's pseudo-inverse
and the bounded allocation (``allocation``), and the flight controller's inner PID (``control``).

May import: numpy, osqp, yaml and ``halo_ros.core`` only. Never rclpy, never a clock: time is an
argument of every function that needs it.
"""
