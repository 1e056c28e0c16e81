# A cluttered scene: 12 circles between start and goal, passage 1.29 x the
# straight line. Scene 2 of cluttered_study.py --seed 0, exported with
#   .venv/bin/python benchmarks/cluttered_study.py --seed 0 --export 12:2 config/cluttered_12.yaml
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
      circles: [2.9734, 0.0346, 0.1608, 1.5056, -1.5931, 0.13, 3.3066, -0.9178, 0.1668, 0.8007, -1.2781,
        0.1775, 0.9276, -1.1373, 0.1623, 1.2536, -0.6891, 0.2081, 0.974, -0.9942, 0.1195, 1.289, -1.8243,
        0.1154, 0.5897, -0.7835, 0.1645, 2.2613, -0.7527, 0.0844, 2.8646, -1.384, 0.1836, 2.1338, 0.2389,
        0.1324]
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
