"""ament_python setup for halo_ros.

colcon (``setup.py install``/``develop``) puts the console scripts in ``lib/halo_ros`` through
setup.cfg. pip ignores setup.cfg's ``install_scripts`` and puts them in ``bin/``; for a wheel build
we therefore also ship, as data files, one tiny forwarder per executable in ``lib/halo_ros`` so that
``ros2 run halo_ros <exe>`` works when the venv is the install prefix.
"""

import os
import sys
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "halo_ros"
EXECUTABLES = {
    "flight_controller": "halo_ros.nodes.flight_controller:main",
    "transformation_planner": "halo_ros.nodes.transformation_planner:main",
    "form_optimizer": "halo_ros.nodes.form_optimizer:main",
    "hardware_bridge": "halo_ros.nodes.hardware_bridge:main",
    "simulator": "halo_ros.nodes.simulator:main",
    "bag_recorder": "halo_ros.nodes.bag_recorder:main",
    "bag_player": "halo_ros.nodes.bag_player:main",
    "demo": "halo_ros.nodes.demo:main",
}
TOOLS = {
    "halo_bench": "halo_ros.benchmarks.cli:main",
    "halo_form": "halo_ros.tools.form_cli:main",
    "halo_analyze": "halo_ros.tools.analysis:main",
}

FORWARDER = """#!/bin/sh
# ros2 run entry point of a pip/venv install: runs the console script of the same name.
exec "$(dirname "$0")/../../bin/$(basename "$0")" "$@"
"""


def _wheel_forwarders():
    """Write the lib/halo_ros forwarders for a wheel build (pip); none for colcon."""
    if not any(cmd in sys.argv for cmd in ("bdist_wheel", "editable_wheel")):
        return []
    out_dir = os.path.join("build", "ros2run_forwarders")
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for name in EXECUTABLES:
        path = os.path.join(out_dir, name)
        with open(path, "w", encoding="utf-8") as f:
            f.write(FORWARDER)
        os.chmod(path, 0o755)
        paths.append(path)
    return [(os.path.join("lib", PACKAGE), paths)]


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    package_data={PACKAGE: ["hardware/mavlink/*.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", glob("config/*.yaml")),
        *_wheel_forwarders(),
    ],
    install_requires=["setuptools", "numpy", "osqp>=1.0", "pymavlink", "rosbags", "pyyaml",
                      "matplotlib"],
    extras_require={
        "ros": ["ros-jazzy-rclpy[fastrtps]", "ros-jazzy-common-interfaces"],
        "test": ["pytest", "pytest-timeout", "hypothesis", "ruff", "wheel", "scipy"],
    },
    zip_safe=True,
    maintainer="halo_ros developers",
    maintainer_email="halo-dev@example.com",
    description="HALO transformable aerial robot: control, transformation, grasp form, bridge",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [f"{k} = {v}" for k, v in {**EXECUTABLES, **TOOLS}.items()],
    },
)
