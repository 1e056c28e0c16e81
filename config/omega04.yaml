# Omega_4 of Table 1 (Durand-Petiteville & Cadenat): Np = 40, Nc = 20.
# Terminal constraint met from the start; inputs stay within their bounds.
# The paper gives no geometry; this scene is ours (see docs/table1.md).
# The same file configures every node (/** wildcard) and the headless runner:
#   vpc_run config/omega04.yaml
/**:
  ros__parameters:
    sampling_time: 0.5          # s
    robot:
      initial_pose: [4.3, -1.0, 3.14, -2.18]   # [x_r, y_r, theta_r, theta_p] world (m, rad)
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
      camera_pose: [3.5, -1.0, 0.588]   # [x_c, y_c, theta_c]: S* is the landmark seen from here
    vpc:
      prediction_horizon: 40
      control_horizon: 20
      prediction_model: global     # global | local | closed_form
      # the cost's weights over the horizon (ours, not the paper's: docs/design.md): the task is
      # finished as soon as IBVS finishes it; 0.0 is the paper's cost (6), 35 steps to 1 px
      cost_time_constant: 1.0      # s, tau
      terminal_constraint:
        enabled: true
        threshold: 10.0            # px, delta_tc
      occultation_constraint:
        enabled: false
        margin: 0.0              # px, S_min/S_max = image bounds shrunk by this
      obstacle_constraint:
        enabled: false
      safety_distance: 0.1         # m, d_s
    run:
      max_steps: 400
      convergence_threshold: 1.0   # px
