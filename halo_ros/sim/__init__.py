"""Simulation: the plant, the simulated world around it, and the board emulator.

Modules:

- ``plant``: the rigid-ring plant (RK4, rotors, servos, ground contact).
- ``perturbation``: how the simulated plant differs from the controller's robot block.
- ``world``: the simulator core (plant behind the boards, mocap model, grasp object).
- ``imu``: the IMU model of the boards (gyro and accelerometer of ``base_link``, noise, bias).
- ``sensor``: a sampled sensor's delivery after its latency (the mocap's and the IMU's).
- ``emulator``: the servo/ESC board emulator speaking the bridge's wire protocols.
- ``faults``: injected faults (rotor loss, stuck servo, odom / feedback / board-link loss) as a
  schedule queried with the simulated time.
- ``board_failsafe``: the boards' controlled descent on their IMU when the link goes quiet.
- ``dynamixel_bus``: a Dynamixel Protocol 2.0 bus of emulated servos (pty server, in-process
  SDK port).
- ``clock_gate``: a simulation that is the time source waits for the nodes it drives.
- ``pacer``: real-time pacing of a simulation that is the time source, and its step loop.
- ``health``: the simulator's run counters and diagnostic levels.
- ``runner``: the closed loop: the shipped cores around the simulated world in simulated time.

May import: ``halo_ros.core``, ``halo_ros.planning``, ``halo_ros.hardware`` and ``halo_ros.sim``.
Never rclpy. Simulated time is an argument; only a runner outside this folder maps it to a clock.
"""
