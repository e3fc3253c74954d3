"""`ros2 launch halo_ros robot.launch.py` [mocap_bridge:=true] [form_optimizer:=true]

The robot's onboard processes;
mocap_bridge (for a pose-only mocap driver: docs/mocap.md) with mocap_bridge:=true;
form_optimizer (a ground process) with form_optimizer:=true.

Generated from halo_ros/tools/process_graph.py by `python -m halo_ros.tools.launch_files`:
edit the description and regenerate, not this file.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

CONFIG = os.path.join(get_package_share_directory("halo_ros"), "config", "halo.yaml")


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument(
            "mocap_bridge", default_value="false",
            description="true: start mocap_bridge too (for a pose-only mocap driver: docs/mocap.md)"),
        DeclareLaunchArgument(
            "form_optimizer", default_value="false",
            description="true: start form_optimizer too (a ground process)"),
        Node(
            package="halo_ros",
            executable="bag_recorder",
            name="bag_recorder",
            parameters=[{
                "config_file": CONFIG,
            }],
            remappings=[],
            output="screen",
        ),
        Node(
            package="halo_ros",
            executable="mocap_bridge",
            name="mocap_bridge",
            parameters=[{
                "config_file": CONFIG,
            }],
            remappings=[],
            condition=IfCondition(LaunchConfiguration("mocap_bridge")),
            output="screen",
        ),
        Node(
            package="halo_ros",
            executable="hardware_bridge",
            name="hardware_bridge",
            parameters=[{
                "config_file": CONFIG,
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
            }],
            remappings=[],
            condition=IfCondition(LaunchConfiguration("form_optimizer")),
            output="screen",
        ),
        Node(
            package="halo_ros",
            executable="mission",
            name="mission",
            parameters=[{
                "config_file": CONFIG,
            }],
            remappings=[],
            output="screen",
        ),
    ])
