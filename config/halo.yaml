# HALO: the robot description, the experiment's data and the node values that differ from their
# schema defaults (layout and how to add a parameter: docs/configuration.md; every parameter with
# its default, range and unit: docs/parameters.md). Units SI, angles in radians. `/**` is shared
# by all nodes; each node reads its own section.
/**:
  ros__parameters:
    robot:
      n_links: 8
      link_length: 0.6            # m
      joint_min: -1.5707963267948966
      joint_max: 1.5707963267948966
      rotor_tilt: 0.3490658503988659   # 20 deg from vertical
      tilt_axis: lateral          # lateral (link y) | longitudinal (link x)
      tilt_signs: [1, -1, 1, -1, 1, -1, 1, -1]
      spin_dirs: [1, -1, 1, -1, 1, -1, 1, -1]   # +1 CCW seen from above, -1 CW
      thrust_min: 0.0             # N
      thrust_max: 16.5            # N
      guard_radius: 0.19          # m, collision circle at the rotor
      link_mass: 0.85             # kg, at the link midpoint
      kappa: 0.016                # m, rotor drag-torque / thrust ratio
      servo_speed: 1.0            # rad/s
      gravity: 9.80665            # m/s^2
      # Grippers (cable contact points): gripper k hangs under link gripper_links[k] (1-based) at
      # gripper_offsets[k] m from the link's start. Default: one under every joint.
      gripper_links: [1, 2, 3, 4, 5, 6, 7, 8]
      gripper_offsets: [0.6, 0.6, 0.6, 0.6, 0.6, 0.6, 0.6, 0.6]
      battery_cells: 6            # LiPo cells in series (the flight pack)

# ------------------------------------------------- data sections (not node parameters)
# Read by the Python code (halo_ros.planning.planner.key_forms, halo_ros.planning.form_optimizer_core
# .object_samples, halo_ros.core.config.GraspObject); no node declares them.
key_forms:
  ros__parameters:
    # Key forms of the transformation experiment (paper Fig. 11: the first equals the last).
    # Closed to < 1e-15 m / rad; all inside the range by >= 0.34 rad, circles >= 0.65 m apart,
    # w >= 1.15.
    sequence: [octagon, oval, bean, octagon]
    octagon: [0.7853981633974483, 0.7853981633974483, 0.7853981633974483, 0.7853981633974483,
            0.7853981633974483, 0.7853981633974483, 0.7853981633974483, 0.7853981633974483]
    oval: [1.2, 0.3707963267948966, 0.3707963267948966, 1.2,
           1.2, 0.3707963267948966, 0.3707963267948966, 1.2]
    bean: [0.7366993449438801, 1.080940606273179, 1.2241880006151231, -0.3639393187292964,
           1.2268343550992045, 1.081687097249336, 0.7328342756089642, 0.5639409461191953]

object_samples:
  ros__parameters:
    # Sample outlines, flat [x0, y0, x1, y1, ...] in m. The six test shapes, sized so a form
    # exists, and "demo": a stand-in for the paper's 1.25 kg object of Fig. 10(a) (the figure's
    # dimensions are not in the text; this pentagon-like plate is our own choice).
    rectangle: [0.0, 0.0, 2.2, 0.0, 2.2, 1.0, 0.0, 1.0]
    square: [0.0, 0.0, 1.45, 0.0, 1.45, 1.45, 0.0, 1.45]
    triangle: [0.0, 0.0, 2.6, 0.0, 1.3, 2.2517]
    l_shape: [0.0, 0.0, 2.2, 0.0, 2.2, 1.0, 1.0, 1.0, 1.0, 2.2, 0.0, 2.2]
    c_shape: [0.0, 0.0, 2.4, 0.0, 2.4, 0.8, 1.7, 0.8, 1.7, 1.4, 2.4, 1.4, 2.4, 2.2, 0.0, 2.2]
    irregular: [0.0, 0.0, 1.5, -0.2, 1.9, 0.6, 1.4, 1.4, 0.4, 1.5, -0.3, 0.8]
    demo: [0.0, 0.0, 1.8, 0.0, 2.0, 0.5, 1.8, 1.2, 0.9, 1.5, 0.0, 1.2]

# The object of the grasp experiment is described once, by halo_ros.core.config.GraspObjectParams
# (defaults: the paper's 1.25 kg object as the "demo" outline at [1.4, 0.0] m; docs/parameters.md).
# The simulator simulates it, the mission flies to it, the form optimizer reports its mass and aims
# at its CoG. Another object: a `grasp_object:` section with the values that differ, e.g.
#   grasp_object:
#     ros__parameters:
#       sample: square            # the object of this experiment
#       mass: 0.8                 # kg, weighed

# ---------------------------------------------------------------- per-node sections
# Only values that differ from the node's schema default, each with its reason. Every other
# parameter runs on its default (docs/parameters.md). A section looks like:
#   flight_controller:
#     ros__parameters:
#       failsafe: cut             # why this deployment cuts instead of landing
