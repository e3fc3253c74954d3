"""`ros2 run halo_ros hardware_bridge`: not implemented yet (its issue has not landed)."""

import sys

from halo_ros.nodes.common import not_implemented


def main() -> None:
    """Entry point."""
    sys.exit(not_implemented("hardware_bridge"))
