"""Simulation: the plant, the simulated world around it, and the board emulator.

What lives here: the rigid-ring plant (RK4, rotors, servos, ground contact), the world (mocap
model, grasp object, the plant behind the boards) and the board emulator that speaks the bridge's
wire protocols, so the hardware bridge cannot tell it from real boards.

May import: ``halo_ros.core``, ``halo_ros.planning``, ``halo_ros.hardware`` and ``halo_ros.sim``.
Never rclpy. Simulated time is an argument; only a runner outside this folder maps it to a clock.
"""
