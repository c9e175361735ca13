# Params for bags/damper (mm_estimator/simulate.py scenario "damper").
# Truth: m = 1, k = 4, c = 1.2 (brand_b), q = 1.0, x(0) = [1, 0], dt = 0.05 s, sigma_p = 0.05.
# The three damper brands differ only in c; all use the true q.
mm_estimator:
  ros__parameters:
    state: [p, v]
    mode: static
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
