# "Real sensors" set-up of omega07 (Omega_7 of Table 1, two obstacles): the landmark is a
# fiducial marker (AprilTag 36h11 id 0 spanning the four landmark points), its corners are
# detected in the camera image (ArUco) and their depths come from the marker's pose (PnP): no
# depth image; the obstacles are circles fitted to a laser scan (LaserScan on `scan`, frame
# base_scan), tracked in the odom frame.  The same file configures every node:
#   vpc_demo config/real_sensors.yaml        (make real-sensors)
# Everything else is config/omega07.yaml's; see README, "Real sensors".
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
      focal_length: 400.0          # px (checked against camera_info by the controller)
      image_size: [640, 480]       # px
    landmark:
      # four corners of a 0.4 m square, 5 m ahead of the world origin (x, y, z in m), in the
      # marker detector's corner order: points[j] is corner j of the marker
      points: [5.0, -0.2, 0.3, 5.0, 0.2, 0.3, 5.0, 0.2, 0.7, 5.0, -0.2, 0.7]
      marker:
        dictionary: DICT_APRILTAG_36h11
        id: 0
        size: 0.4                  # m, side of the black square (agrees with the points)
    goal:
      camera_pose: [4.0, 0.0, 0.0]   # [x_c, y_c, theta_c]: S* is the landmark seen from here
    obstacles:
      circles: [1.7, -0.8, 0.3, 2.4, -0.8, 0.3]   # [x, y, r, ...] world (m), only the simulator's
      sensor_range: 0.0         # m, <= 0: unlimited (the scan reaches simulator.scan.range_max)
    simulator:
      landmark_style: marker       # discs | marker
      publish_depth: false         # no depth camera
      scan:
        range_max: 8.0             # m (sensor_range unlimited)
        range_min: 0.05            # m
        angle_increment: 0.008726646259971648   # rad (0.5 deg)
        field_of_view: 6.283185307179586        # rad (all round)
        range_noise: 0.0           # m
    feature_extractor:
      detector: aruco              # blobs | aruco
      depth_source: marker_pose    # depth_image | marker_pose
    obstacle_sensor:
      source: scan                 # ground_truth | scan
      range_noise: 0.01            # m, told to the circle fit (at least 0.01)
      radius_prior: 0.3            # m
      track_gate: 0.3              # m
    vpc:
      prediction_horizon: 60
      control_horizon: 60
      prediction_model: global     # global | local | closed_form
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
