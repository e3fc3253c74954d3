"""Tools without ROS: bags, flight analysis, the lock-step run, command-line tools.

Modules:

- ``bags``: rosbag2 (Jazzy format) writing, inspection and reading through ``rosbags``.
- ``mcap``: the crash-safe MCAP writer and the damage-counting reader.
- ``bag_logic``: the recorder's and the player's cores (no ROS, no clock).
- ``analysis``: the flight analysis behind ``halo_analyze`` and the demo's summary.
- ``plots``: the analysis's further figures (top view, form metrics, payload, thrust
  fractions, compare) and the phase-label band.
- ``demo_checks``: the demo's pass/fail figures (``DemoParams``, ``evaluate``).
- ``faults``: per injected fault, what the robot did (ground-truth figures for the summary).
- ``lockstep``: the whole mission flown in simulated time through the shipped cores.
- ``campaign``: ``halo_campaign``, Monte Carlo campaigns of lock-step missions (local pool, Dask).
- ``campaign_report``: a campaign's report (success rates, quantiles, worst runs, sensitivity).
- ``robustness``: the robustness table (plant differences flown closed-loop).
- ``form_cli``: ``halo_form``.
- ``halo_hw``: ``halo_hw``, hardware bring-up (Dynamixel scan/ids/baud/offsets/moves, ESC
  spin, thrust-curve fit).
- ``process_graph``: the system's process graph (executables, parameters, per-mode overrides).
- ``launch_files``: ``launch/*.launch.py`` generated from the process graph.
- ``docgen``: the generated docs (``python -m halo_ros.tools.docgen [--check]``).
- ``bench_results``: the benchmark results file (JSON) and the page generated from it.
- ``live_view``: the visualizer's markers and transforms from the latest inputs (``LiveTap``
  feeds them from a closed loop).
- ``web_view``: the live web page's state, token gate and HTTP server (assets in ``web/``).
- ``cdr``: the ROS 2 wire format (CDR) written and read without ROS (the visualizer's inputs
  and outputs).

May import: every folder except ``halo_ros.nodes`` and ``halo_ros.benchmarks``. Never rclpy.
"""
