"""Planning and optimisation: the transformation planner and the grasp-form optimizer.

What lives here: the QP framework (``qp``: each task returns objective terms, each limit its
inequality rows, one solver stacks and solves them with OSQP), the 20 Hz closed-ring
transformation planner (Eq. 10-21) and the form optimizer for a flat outline (Eq. 22-29).

May import: ``halo_ros.core`` and ``halo_ros.planning``. Never rclpy, never a clock (a compute
budget takes an injected monotonic clock).
"""
