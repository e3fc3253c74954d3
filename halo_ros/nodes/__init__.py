"""The ROS layer: one thin rclpy node per executable.

A node declares its parameters, converts messages to arrays and back, and calls its core on a
timer with the node clock (``self.get_clock()``), so ``use_sim_time`` drives every node.

Modules: one per executable, named as the executable (the table of them is ``EXECUTABLES`` in
setup.py; ``halo_hw`` is the bring-up tool's ROS arming check), and what they share:

- ``interfaces``: the one table of every topic and service (name, type, QoS, converters).
- ``common``: start-up, schema parameters, diagnostics, stamps.
- ``bag_common``: QoS, message classes and the run skeleton of the two bag nodes.
- ``sender``: subscriptions that hand each message over with its publisher's GID.
- ``worker_service``: a service server whose callback runs on a thread of its own.

May import: everything in ``halo_ros`` except ``halo_ros.benchmarks``; rclpy and the standard
message packages.
"""
