# A scene that needs the tilt joint: the landmark is high on a wall (its centre 1.7 m above the
# camera) and S* is its view 2 m from the wall with the camera turned up by 0.5 rad.  A camera
# whose optical axis stays horizontal cannot see it so (docs/pan_tilt.md: with the tilt fixed
# the run does not converge); with the tilt joint the VPC turns the camera up on the way.
# Otherwise the Omega_7 scene with its first obstacle (Np = Nc = 60, terminal constraint).
#   vpc_run config/pan_tilt.yaml
/**:
  ros__parameters:
    sampling_time: 0.5          # s
    robot:
      initial_pose: [0.0, -1.5, 0.0, 0.3]   # [x_r, y_r, theta_r, theta_p] world (m, rad)
      tilt_angle: 0.0                       # rad, theta_t at the start (negative: up)
      delta_rp: 0.1                # m, pan axis ahead of O_r
      camera_offset: [0.05, 0.0]   # m, [c_x, c_y] in the pan frame
      camera_height: 0.5           # m
      radius: 0.25                 # m, r_r
      linear_velocity_bounds: [0.0, 0.4]     # m/s (paper, section 5)
      angular_velocity_bounds: [-0.1, 0.1]   # rad/s
      pan_velocity_bounds: [-0.1, 0.1]       # rad/s
      tilt_velocity_bounds: [-0.1, 0.1]      # rad/s; [0.0, 0.0]: a fixed tilt
    camera:
      focal_length: 400.0          # px
      image_size: [640, 480]       # px
    landmark:
      # four corners of a 0.6 m x 0.4 m rectangle on the wall x = 5, 2.0 to 2.4 m high
      points: [5.0, -0.3, 2.0, 5.0, 0.3, 2.0, 5.0, 0.3, 2.4, 5.0, -0.3, 2.4]
    goal:
      camera_pose: [3.0, 0.0, 0.0, -0.5]   # [x_c, y_c, theta_c, theta_t]: S* seen from here
    obstacles:
      circles: [1.7, -0.8, 0.3]   # [x, y, r, ...] world (m)
      sensor_range: 0.0         # m, <= 0: every obstacle known
    vpc:
      prediction_horizon: 60
      control_horizon: 60
      prediction_model: global     # global | local (closed_form needs a horizontal camera)
      terminal_constraint:
        enabled: true
        threshold: 10.0            # px, delta_tc
      occultation_constraint:
        enabled: false
        margin: 0.0              # px
      obstacle_constraint:
        enabled: true
      safety_distance: 0.1         # m, d_s
    run:
      max_steps: 400
      convergence_threshold: 1.0   # px
