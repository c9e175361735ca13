# Params for bags/complexity (scenario "complexity").
# Truth: x(0) = [0, 0, 8, 6, 0, 0]; repeating 15 s cv, 10 s ca a = (1.5, -1.0), 15 s cv,
# 10 s ca a = (-1.0, 1.5), 15 s cv, 10 s ca a = (-0.5, -0.5); 90 s ends with cv.
# cv: acceleration PSD 0.01 m^2/s^3; ca: jerk PSD 0.001 m^2/s^5; /fix 10 Hz, sigma 0.5 m.
mm_estimator:
  ros__parameters:
    state: [x, "y", vx, vy, ax, ay]
    mode: imm
    min_probability: 0.001
    transition_matrix: [0.98, 0.02, 0.02, 0.98]   # row i = from model i
    models: [cv, ca]
    model:
      cv:
        kind: constant_velocity
        axes: [x, "y"]
        q: 0.1
        prior: 0.5
        initial_state: [0.0, 0.0, 0.0, 0.0]
        initial_covariance: [100.0, 100.0, 400.0, 400.0]
        initialize_from_first_measurement: true
      ca:
        kind: constant_acceleration
        axes: [x, "y"]
        q: 0.1
        prior: 0.5
        initial_state: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        initial_covariance: [100.0, 100.0, 400.0, 400.0, 4.0, 4.0]
        initialize_from_first_measurement: true
    measurements: [fix]
    measurement:
      fix:
        topic: /fix
        type: geometry_msgs/msg/PoseWithCovarianceStamped
        fields: [pose.pose.position.x, pose.pose.position.y]
        states: [x, "y"]
        noise: message
        gate: 0.0
        frame_id: odom
    output:
      namespace: /mm_estimator
      frame_id: odom
      child_frame_id: base_link
