"""Launch-free node test harness (see README "Writing node tests").

- Each pytest process gets its own ROS_DOMAIN_ID and localhost-only discovery, set here before
  rclpy is imported anywhere, so parallel or concurrent test runs never see each other.
- ``ros_context``: a fresh rclpy Context per test, shut down afterwards.
- ``ros``: a :class:`RosHarness` that creates nodes in that context, spins an executor with a
  bound (``spin_until``), and destroys everything at teardown, checking no node is left behind.
- Every test has a timeout (pytest-timeout, see setup.cfg/pytest.ini), so the suite never hangs.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.pop("ROS_LOCALHOST_ONLY", None)
os.environ.setdefault("MPLBACKEND", "Agg")

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import RosHarness, ros_available


@pytest.fixture
def ros_context():
    """A fresh, initialised rclpy Context, shut down after the test."""
    if not ros_available():
        pytest.skip("rclpy not importable")
    import rclpy

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    yield ctx
    ctx.try_shutdown()


@pytest.fixture
def ros(ros_context):
    """A :class:`RosHarness` on the test's own context; everything is destroyed afterwards."""
    h = RosHarness(ros_context)
    yield h
    h.close()


@pytest.fixture
def config_path() -> Path:
    """The source tree's config/halo.yaml."""
    return Path(__file__).resolve().parent.parent / "config" / "halo.yaml"
