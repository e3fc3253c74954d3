# HALO: one file for the robot description and every node's parameters.
# Units SI, angles in radians. `/**` is shared by all nodes; each node reads its own section.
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

# ---------------------------------------------------------------- per-node sections
flight_controller:
  ros__parameters: {}

transformation_planner:
  ros__parameters: {}

form_optimizer:
  ros__parameters: {}

hardware_bridge:
  ros__parameters: {}

simulator:
  ros__parameters: {}

bag_recorder:
  ros__parameters: {}

bag_player:
  ros__parameters: {}

demo:
  ros__parameters: {}
