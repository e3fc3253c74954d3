"""Benchmarks (``halo_bench``): each row module defines ``run(quick: bool) -> list[Row]``.

Speed and memory are measured here, on demand, never asserted in the test suite.

Modules: ``cli`` (``halo_bench``, the Markdown table), ``common`` (timing helpers, ``Row``),
and one per row group: ``model``, ``allocation``, ``planner``, ``form``, ``plant``, ``sim``,
``bridge``, ``bags``, ``flight_loop``, ``faults`` (the flight core's fault bookkeeping per
control cycle), ``lockstep`` (``demo --lockstep`` end to end, wall and CPU),
``campaign`` (lock-step campaign runs: CPU per run, throughput of 1 and 2 workers),
``robustness``, ``dynamixel`` (the servo bus
over a pty), ``onboard`` (the robot computer's CPU budget: the onboard processes over DDS
beside the rclpy floor), ``traffic_floor`` (that floor: a running graph's traffic read and
replayed by bare rclpy nodes), ``live_view`` (the visualizer's frame and its node's CPU).

May import: everything in ``halo_ros``, rclpy included (some rows time nodes over DDS).
"""
