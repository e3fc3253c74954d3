"""`ros2 launch halo_ros sim.launch.py` [sim_time:=true]

The simulated system as `demo` runs it over DDS, on the nodes' default board link
and bag folder.

Generated from halo_ros/tools/process_graph.py by `python -m halo_ros.tools.launch_files`:
edit the description and regenerate, not this file.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

CONFIG = os.path.join(get_package_share_directory("halo_ros"), "config", "halo.yaml")


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument(
            "sim_time", default_value="false",
            description="true: the simulator publishes /clock, the others run on it"),
        Node(
            package="halo_ros",
            executable="bag_recorder",
            name="bag_recorder",
            parameters=[{
                "config_file": CONFIG,
                "topics": [
                    "odom",
                    "mocap/pose",
                    "joint_states",
                    "target_pose",
                    "rotor_thrusts",
                    "wrench_cmd",
                    "flight_controller/payload_estimate",
                    "target_form",
                    "joint_targets",
                    "form_optimizer/object",
                    "form_optimizer/form",
                    "form_optimizer/grasp_pose",
                    "form_optimizer/markers",
                    "flight_controller/armed",
                    "/diagnostics",
                    "grippers/command",
                    "grippers/state",
                    "mission/phase",
                    "simulator/ground_truth",
                    "simulator/faults",
                    "faults",
                    "battery",
                    "demo/phase",
                    "/clock",
                    "simulator/grasped",
                    "simulator/object",
                ],
                "progress_interval": 0.0,
                "use_sim_time": LaunchConfiguration("sim_time"),
            }],
            remappings=[],
            output="screen",
        ),
        Node(
            package="halo_ros",
            executable="simulator",
            name="simulator",
            parameters=[{
                "config_file": CONFIG,
                "publish_clock": LaunchConfiguration("sim_time"),
            }],
            remappings=[],
            output="screen",
        ),
        Node(
            package="halo_ros",
            executable="hardware_bridge",
            name="hardware_bridge",
            parameters=[{
                "config_file": CONFIG,
                "thrust_timeout": 0.3,
                "use_sim_time": LaunchConfiguration("sim_time"),
            }],
            remappings=[],
            output="screen",
        ),
        Node(
            package="halo_ros",
            executable="flight_controller",
            name="flight_controller",
            parameters=[{
                "config_file": CONFIG,
                "odom_timeout": 1.0,
                "joint_timeout": 1.0,
                "use_sim_time": LaunchConfiguration("sim_time"),
            }],
            remappings=[],
            output="screen",
        ),
        Node(
            package="halo_ros",
            executable="transformation_planner",
            name="transformation_planner",
            parameters=[{
                "config_file": CONFIG,
                "use_sim_time": LaunchConfiguration("sim_time"),
            }],
            remappings=[],
            output="screen",
        ),
        Node(
            package="halo_ros",
            executable="form_optimizer",
            name="form_optimizer",
            parameters=[{
                "config_file": CONFIG,
                "use_joint_states": False,
                "use_sim_time": LaunchConfiguration("sim_time"),
            }],
            remappings=[],
            output="screen",
        ),
        Node(
            package="halo_ros",
            executable="mission",
            name="mission",
            parameters=[{
                "config_file": CONFIG,
                "object_sample": "demo",
                "object_position": [1.4, 0.0],
                "object_yaw": 0.0,
                "object_height": 0.05,
                "object_mass": 1.25,
                "grasp_height": 0.25,
                "ground_z": 0.0,
                "use_sim_time": LaunchConfiguration("sim_time"),
            }],
            remappings=[],
            output="screen",
        ),
    ])
