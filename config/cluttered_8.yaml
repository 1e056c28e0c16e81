# A cluttered scene: 8 circles between start and goal, passage 1.22 x the
# straight line. Scene 0 of cluttered_study.py --seed 0, exported with
#   .venv/bin/python benchmarks/cluttered_study.py --seed 0 --export 8:0 config/cluttered_8.yaml
# (the omega07 scene and settings with these obstacles; vpc.escape enabled).
/**:
  ros__parameters:
    sampling_time: 0.5
    robot:
      initial_pose: [0.0, -1.5, 0.0, 0.3]
      delta_rp: 0.1
      camera_offset: [0.05, 0.0]
      camera_height: 0.5
      radius: 0.25
      linear_velocity_bounds: [0.0, 0.4]
      angular_velocity_bounds: [-0.1, 0.1]
      pan_velocity_bounds: [-0.1, 0.1]
    camera:
      focal_length: 400.0
      image_size: [640, 480]
    landmark:
      points: [5.0, -0.2, 0.3, 5.0, 0.2, 0.3, 5.0, 0.2, 0.7, 5.0, -0.2, 0.7]
    goal:
      camera_pose: [4.0, 0.0, 0.0]
    obstacles:
      circles: [2.3152, -0.5043, 0.2008, 0.9001, -0.2155, 0.1558, 0.2819, -0.7122, 0.122, 0.7969, -2.2568,
        0.1392, 2.6304, 0.292, 0.084, 3.5349, -1.1239, 0.0974, 2.0867, -0.1941, 0.1739, 2.8673, -1.079,
        0.1706]
      sensor_range: 0.0
    vpc:
      prediction_horizon: 60
      control_horizon: 60
      prediction_model: global
      terminal_constraint: {enabled: true, threshold: 10.0}
      occultation_constraint: {enabled: false, margin: 0.0}
      obstacle_constraint: {enabled: true}
      safety_distance: 0.1
      escape: {enabled: true}
    run: {max_steps: 400, convergence_threshold: 1.0}
