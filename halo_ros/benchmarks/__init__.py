"""Benchmarks (``halo_bench``): each module defines ``run(quick: bool) -> list[Row]``.

Speed and memory are measured here, on demand, never asserted in the test suite.

May import: everything in ``halo_ros``, rclpy included (some rows time nodes over DDS).
"""
