# Params for bags/maneuver (scenario "maneuver"), mode floored.
# Truth: speed ~10 m/s, x(0) = [0, 0, 10, 0]; repeating 15 s cv, 8 s ct_left (+0.3 rad/s),
# 15 s cv, 8 s ct_right (-0.3 rad/s); white acceleration PSD q = 0.02 m^2/s^3 in every leg;
# /fix at 10 Hz with sigma 0.25 m (covariance in the message). The models use q = 0.1, above the truth's
# 0.02: a margin that keeps the filters of the models not in force close to the track.
mm_estimator:
  ros__parameters:
    state: [x, "y", vx, vy]
    mode: floored
    min_probability: 0.01
    models: [cv, ct_left, ct_right]
    model:
      cv:
        kind: constant_velocity
        axes: [x, "y"]
        q: 0.1
        prior: 0.5
        initial_state: [0.0, 0.0, 0.0, 0.0]
        initial_covariance: [100.0, 100.0, 400.0, 400.0]
        initialize_from_first_measurement: true
      ct_left:
        kind: coordinated_turn
        turn_rate: 0.3
        q: 0.1
        prior: 0.25
        initial_state: [0.0, 0.0, 0.0, 0.0]
        initial_covariance: [100.0, 100.0, 400.0, 400.0]
        initialize_from_first_measurement: true
      ct_right:
        kind: coordinated_turn
        turn_rate: -0.3
        q: 0.1
        prior: 0.25
        initial_state: [0.0, 0.0, 0.0, 0.0]
        initial_covariance: [100.0, 100.0, 400.0, 400.0]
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
