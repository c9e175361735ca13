# Params for bags/damper_drift (scenario "damper_drift").
# Truth: as damper, but c(t) = 1.4 - 0.6 cos(pi t / 120 s) rises from 0.8 to 2.0
# (true c on /ground_truth/damping). No model is exactly true; floored mode lets the
# probabilities follow the drift (0.8 lies between brand_a and brand_b, 2.0 between b and c).
mm_estimator:
  ros__parameters:
    state: [p, v]
    mode: floored
    min_probability: 0.01
    models: [brand_a, brand_b, brand_c]
    model:
      brand_a:
        kind: linear
        states: [p, v]
        time: continuous
        parameter_names: [k, m, c]
        parameter_values: [4.0, 1.0, 0.4]
        A: ["0", "1", "-k/m", "-c/m"]
        Q_c: ["0", "0", "0", "1.0"]
        prior: 0.3333333333333333
        initial_state: [0.0, 0.0]
        initial_covariance: [1.0, 1.0]
        initialize_from_first_measurement: true
      brand_b:
        kind: linear
        states: [p, v]
        time: continuous
        parameter_names: [k, m, c]
        parameter_values: [4.0, 1.0, 1.2]
        A: ["0", "1", "-k/m", "-c/m"]
        Q_c: ["0", "0", "0", "1.0"]
        prior: 0.3333333333333333
        initial_state: [0.0, 0.0]
        initial_covariance: [1.0, 1.0]
        initialize_from_first_measurement: true
      brand_c:
        kind: linear
        states: [p, v]
        time: continuous
        parameter_names: [k, m, c]
        parameter_values: [4.0, 1.0, 3.0]
        A: ["0", "1", "-k/m", "-c/m"]
        Q_c: ["0", "0", "0", "1.0"]
        prior: 0.3333333333333333
        initial_state: [0.0, 0.0]
        initial_covariance: [1.0, 1.0]
        initialize_from_first_measurement: true
    measurements: [position]
    measurement:
      position:
        topic: /damper/position
        type: geometry_msgs/msg/PointStamped
        fields: [point.x]
        states: [p]
        noise: variances
        variances: [0.0025]          # true sigma 0.05 m
        gate: 0.0
        frame_id: odom
    output:
      namespace: /mm_estimator
      frame_id: odom
      child_frame_id: base_link
