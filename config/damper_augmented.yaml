# Params for bags/damper: the three brands beside a model whose damping is estimated online
# (augmented_linear, constant preset: A = 1, Sigma = 0, Pi = 1.0, start c = 1.0), floored at 0.01.
mm_estimator:
  ros__parameters:
    state:
    - p
    - v
    mode: floored
    models:
    - brand_a
    - brand_b
    - brand_c
    - estimated
    model:
      brand_a:
        kind: linear
        states:
        - p
        - v
        time: continuous
        parameter_names:
        - k
        - m
        - c
        parameter_values:
        - 4.0
        - 1.0
        - 0.4
        A:
        - '0'
        - '1'
        - -k/m
        - -c/m
        Q_c:
        - '0'
        - '0'
        - '0'
        - '1.0'
        prior: 0.25
        initial_state:
        - 0.0
        - 0.0
        initial_covariance:
        - 1.0
        - 1.0
        initialize_from_first_measurement: true
      brand_b:
        kind: linear
        states:
        - p
        - v
        time: continuous
        parameter_names:
        - k
        - m
        - c
        parameter_values:
        - 4.0
        - 1.0
        - 1.2
        A:
        - '0'
        - '1'
        - -k/m
        - -c/m
        Q_c:
        - '0'
        - '0'
        - '0'
        - '1.0'
        prior: 0.25
        initial_state:
        - 0.0
        - 0.0
        initial_covariance:
        - 1.0
        - 1.0
        initialize_from_first_measurement: true
      brand_c:
        kind: linear
        states:
        - p
        - v
        time: continuous
        parameter_names:
        - k
        - m
        - c
        parameter_values:
        - 4.0
        - 1.0
        - 3.0
        A:
        - '0'
        - '1'
        - -k/m
        - -c/m
        Q_c:
        - '0'
        - '0'
        - '0'
        - '1.0'
        prior: 0.25
        initial_state:
        - 0.0
        - 0.0
        initial_covariance:
        - 1.0
        - 1.0
        initialize_from_first_measurement: true
      estimated:
        kind: augmented_linear
        states:
        - p
        - v
        time: continuous
        parameter_names:
        - k
        - m
        - c
        parameter_values:
        - 4.0
        - 1.0
        - 1.0
        A:
        - '0'
        - '1'
        - -k/m
        - -c/m
        Q_c:
        - '0'
        - '0'
        - '0'
        - '1.0'
        prior: 0.25
        initial_state:
        - 0.0
        - 0.0
        initial_covariance:
        - 1.0
        - 1.0
        initialize_from_first_measurement: true
        estimate:
        - c
        filter: ukf
        parameter_model:
          c: constant
        parameter_variance:
          c: 1.0
    measurements:
    - position
    measurement:
      position:
        topic: /damper/position
        type: geometry_msgs/msg/PointStamped
        fields:
        - point.x
        states:
        - p
        noise: variances
        variances:
        - 0.0025
        gate: 0.0
        frame_id: odom
    output:
      namespace: /mm_estimator
      frame_id: odom
      child_frame_id: base_link
    min_probability: 0.01
