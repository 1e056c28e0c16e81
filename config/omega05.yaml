# Omega_5 of Table 1 (Durand-Petiteville & Cadenat): Np = 40, Nc = 40.
# No occultation constraint: features cross the tightened image boundary.
# The paper gives no geometry; this scene is ours (see docs/table1.md).
# The same file configures every node (/** wildcard) and the headless runner:
#   vpc_run config/omega05.yaml
/**:
  ros__parameters:
    sampling_time: 0.5          # s
    robot:
      initial_pose: [1.6, -2.3, -0.27, 0.8]   # [x_r, y_r, theta_r, theta_p] world (m, rad)
      delta_rp: 0.1                # m, pan axis ahead of O_r
      camera_offset: [0.05, 0.0]   # m, [c_x, c_y] in the pan frame
      camera_height: 0.5           # m
      radius: 0.25                 # m, r_r
      linear_velocity_bounds: [0.0, 0.4]     # m/s (paper, section 5)
      angular_velocity_bounds: [-0.1, 0.1]   # rad/s
      pan_velocity_bounds: [-0.1, 0.1]       # rad/s
    camera:
      focal_length: 400.0          # px
      image_size: [640, 480]       # px
    landmark:
      # four corners of a 0.4 m square, 5 m ahead of the world origin (x, y, z in m)
      points: [5.0, -0.2, 0.3, 5.0, 0.2, 0.3, 5.0, 0.2, 0.7, 5.0, -0.2, 0.7]
    goal:
      camera_pose: [4.46, 0.0, 0.0]   # [x_c, y_c, theta_c]: S* is the landmark seen from here (0.54 m)
    obstacles:
      circles: [3.5, -0.95, 0.2]   # [x, y, r, ...] world (m)
      sensor_range: 0.0         # m, <= 0: every obstacle known
    vpc:
      prediction_horizon: 40
      control_horizon: 40
      prediction_model: global     # global | local | closed_form
      terminal_constraint:
        enabled: true
        threshold: 10.0            # px, delta_tc
      occultation_constraint:
        enabled: false
        margin: 79.0              # px, S_min/S_max = image bounds shrunk by this (S* 13 px inside)
      obstacle_constraint:
        enabled: true
      safety_distance: 0.1         # m, d_s
    run:
      max_steps: 400
      convergence_threshold: 1.0   # px
