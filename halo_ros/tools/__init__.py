"""Tools without ROS: bags, flight analysis, the form CLI, the mission checks.

What lives here: rosbag2 (Jazzy format) reading and writing through ``rosbags``, the flight
analysis behind ``halo_analyze`` and the demo's summary, ``halo_form``.

May import: every folder except ``halo_ros.nodes`` and ``halo_ros.benchmarks``. Never rclpy.
"""
