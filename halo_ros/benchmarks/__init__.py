"""Benchmarks (``halo_bench``): each row module defines ``run(quick: bool) -> list[Row]``.

Speed and memory are measured here, on demand, never asserted in the test suite.

Modules: ``cli`` (``halo_bench``, the Markdown table), ``common`` (timing helpers, ``Row``),
and one per row group: ``model``, ``allocation``, ``planner``, ``form``, ``plant``, ``sim``,
``bridge``, ``bags``, ``flight_loop``, ``faults`` (the flight core's fault bookkeeping per
control cycle), ``robustness``, ``dynamixel`` (the servo bus
over a pty), ``onboard`` (the robot computer's CPU budget: the onboard processes over DDS
beside the rclpy floor), ``live_view`` (the visualizer's frame and its node's CPU).

May import: everything in ``halo_ros``, rclpy included (some rows time nodes over DDS).
"""
