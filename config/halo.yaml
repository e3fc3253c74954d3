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
  ros__parameters:
    # Topics recorded when none are given on the command line; relative names resolve in the
    # node namespace. Default: everything halo_ros publishes/subscribes, the demo's phase marks
    # (std_msgs/String) and /clock.
    topics: [odom, joint_states, target_pose, rotor_thrusts, wrench_cmd, target_form,
             joint_targets, form_optimizer/object, form_optimizer/form,
             form_optimizer/grasp_pose, form_optimizer/markers, flight_controller/armed,
             diagnostics, demo/phase, /clock]
    storage: mcap                 # mcap | sqlite3
    discovery_interval: 0.25      # s between graph polls for topics that appear later
    qos_depth: 1000               # keep-last depth of each recording subscription
    progress_interval: 5.0        # s between progress lines on stdout (0 = none)
    diagnostics_period: 1.0       # s between diagnostics messages (0 = none)

bag_player:
  ros__parameters:
    rate: 1.0                     # playback speed factor (--rate overrides)
    start_delay: 0.5              # s between creating the publishers and the first message
    clock_rate: 100.0             # Hz of /clock with --clock
    qos_depth: 100                # keep-last depth of each replay publisher
    ack_timeout: 2.0              # s to wait at the end for reliable subscribers' acks

demo:
  ros__parameters: {}
