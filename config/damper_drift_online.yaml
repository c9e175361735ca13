# Params for bags/damper_drift, online estimation: the damping c is a state (kind augmented_linear),
# theta_{k+1} = theta_k + nu_k with Var nu = 0.01 dt (random_walk preset), Cov(theta_0) = 1.0, unscented filter.
mm_estimator:
  ros__parameters:
    state:
    - p
    - v
    mode: static
    models:
    - online
    model:
      online:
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
        prior: 1.0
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
          c: random_walk
        parameter_noise:
          c: 0.01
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
