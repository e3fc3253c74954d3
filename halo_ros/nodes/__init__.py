"""The ROS layer: one thin rclpy node per executable.

A node declares its parameters, converts messages to arrays and back, and calls its core on a
timer with the node clock (``self.get_clock()``), so ``use_sim_time`` drives every node.

May import: everything in ``halo_ros`` except ``halo_ros.benchmarks``; rclpy and the standard
message packages.
"""
