# Omega_9 of Table 1 (Durand-Petiteville & Cadenat): Np = 10, Nc = 10.
# 1 m sensor range, short horizon: obstacles found late and avoided.
# The paper gives no geometry; this scene is ours (see docs/table1.md).
# The same file configures every node (/** wildcard) and the headless runner:
#   vpc_run config/omega09.yaml
/**:
  ros__parameters:
    sampling_time: 0.5          # s
    robot:
      initial_pose: [0.0, -1.5, 0.0, 0.3]   # [x_r, y_r, theta_r, theta_p] world (m, rad)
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
      camera_pose: [4.0, 0.0, 0.0]   # [x_c, y_c, theta_c]: S* is the landmark seen from here
    obstacles:
      circles: [1.7, -0.8, 0.3, 2.4, -0.8, 0.3]   # [x, y, r, ...] world (m)
      sensor_range: 1.0         # m, <= 0: every obstacle known
    vpc:
      prediction_horizon: 10
      control_horizon: 10
      prediction_model: global     # global | local | closed_form
      terminal_constraint:
        enabled: true
        threshold: 10.0            # px, delta_tc
      occultation_constraint:
        enabled: false
        margin: 0.0              # px, S_min/S_max = image bounds shrunk by this
      obstacle_constraint:
        enabled: true
      safety_distance: 0.1         # m, d_s
    run:
      max_steps: 400
      convergence_threshold: 1.0   # px
