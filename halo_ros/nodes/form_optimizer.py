"""`ros2 run halo_ros form_optimizer`: not implemented yet (its issue has not landed)."""

import sys

from halo_ros.nodes.common import not_implemented


def main() -> None:
    """Entry point."""
    sys.exit(not_implemented("form_optimizer"))
