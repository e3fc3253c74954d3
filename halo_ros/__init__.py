"""halo_ros: control, transformation and shape-adaptive grasping for the HALO aerial robot.

The core modules (config, model, allocation, control, qp, planner, form_opt, protocols, plant)
never import rclpy; the ROS nodes live in :mod:`halo_ros.nodes`.
"""

__version__ = "0.1.0"
