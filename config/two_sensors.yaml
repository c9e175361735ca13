# Params for bags/two_sensors (scenario "two_sensors").
# Truth: unicycle (no side slip), x(0) = y(0) = 0, psi(0) = 0.3, u <= 2 m/s, |r| <= 0.3 rad/s,
# three stops (one turning on the spot). Sensors: /wheel/odom 20 Hz body velocity sigma 0.05;
# /imu 50 Hz, mounted with yaw 0.5 rad, yaw sigma 0.01; /gps 1 Hz position sigma 0.5.
mm_estimator:
  ros__parameters:
    state: [x, "y", vx, vy]
    mode: floored
    min_probability: 0.01
    models: [moving, stopped]
    model:
      moving:
        kind: constant_velocity
        axes: [x, "y"]
        q: 0.2                       # covers |a| up to ~0.5 m/s^2 (speed ramps, turns)
        prior: 0.5
        initial_state: [0.0, 0.0, 0.0, 0.0]
        initial_covariance: [100.0, 100.0, 4.0, 4.0]
        initialize_from_first_measurement: true
      stopped:
        kind: constant_position
        axes: [x, "y"]
        q: 0.0001                    # truth: position exactly constant while stopped
        prior: 0.5
        initial_state: [0.0, 0.0]
        initial_covariance: [100.0, 100.0]
        initialize_from_first_measurement: true
    measurements: [wheel, gps]
    measurement:
      wheel:
        topic: /wheel/odom
        type: nav_msgs/msg/Odometry
        fields: [twist.twist.linear.x, twist.twist.linear.y]
        states: [vx, vy]
        noise: variances
        variances: [0.0025, 0.0025, 0.0025]   # body x, y, z: all three for the rotation
        gate: 0.0
        frame_id: base_link                  # an Odometry's twist is in its child_frame_id (REP 105)
        rotate_by: imu
      gps:
        topic: /gps
        type: geometry_msgs/msg/PointStamped
        fields: [point.x, point.y]
        states: [x, "y"]
        noise: variances
        variances: [0.25, 0.25]
        gate: 0.0
        frame_id: odom
    orientation_sources: [imu]
    orientation_source:
      imu:
        topic: /imu
        type: sensor_msgs/msg/Imu
        mounting_rpy: [0.0, 0.0, 0.5]
    output:
      namespace: /mm_estimator
      frame_id: odom
      child_frame_id: base_link
