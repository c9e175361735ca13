# Params for bags/jackal/test2.bag: robot_localization's own test recording (Clearpath Jackal, 61 s,
# BSD-3-Clause, see bags/jackal/LICENSE-robot_localization). Heading and yaw rate are states of two
# unicycle EKF members (a calm and an agile one), with a gyro bias and a vertical channel (the
# recording drives over slopes: robot_localization's EKF ends 0.74 m up).
#   wheel odometry: body twist rotated by the IMU's orientation -> world velocity (vx, vy derived from
#                   the unicycle's v and yaw, vz a state), and its yaw rate -> wz;
#   IMU: orientation yaw -> yaw, gyro z -> wz + gyro_bias_z.
# robot_localization's EKF test expects the final position (1.0206, 3.4292, 0.7419), tolerance 0.1383 m.
mm_estimator:
  ros__parameters:
    state: [x, "y", z, yaw, vx, vy, vz, wz]
    mode: imm
    min_probability: 0.0
    mean_sojourn_times: [10.0, 2.0]        # seconds calm, seconds agile
    models: [calm, agile]
    model:
      calm:
        kind: unicycle
        q: [0.5, 0.5]                      # forward (m^2/s^3) and yaw (rad^2/s^3) acceleration PSDs
        gyro_bias: true
        q_bias: 1.0e-6
        vertical: true
        q_z: 0.5
        prior: 0.5
        initial_state: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        initial_covariance: [1.0e-6, 1.0e-6, 10.0, 1.0, 1.0, 1.0e-4, 1.0e-6, 1.0]
        initialize_from_first_measurement: true
      agile:
        kind: unicycle
        q: [20.0, 20.0]
        gyro_bias: true
        q_bias: 1.0e-6
        vertical: true
        q_z: 20.0
        prior: 0.5
        initial_state: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        initial_covariance: [1.0e-6, 1.0e-6, 10.0, 1.0, 1.0, 1.0e-4, 1.0e-6, 1.0]
        initialize_from_first_measurement: true
    measurements: [wheel_velocity, wheel_yaw_rate, imu_yaw, gyro]
    measurement:
      wheel_velocity:
        topic: /jackal_velocity_controller/odom
        type: nav_msgs/msg/Odometry
        fields: [twist.twist.linear.x, twist.twist.linear.y, twist.twist.linear.z]
        states: [vx, vy, vz]               # vx, vy: the unicycle's v cos(yaw), v sin(yaw)
        noise: message
        rotate_by: imu
      wheel_yaw_rate:
        topic: /jackal_velocity_controller/odom
        type: nav_msgs/msg/Odometry
        fields: [twist.twist.angular.z]
        states: [wz]
        noise: message
      imu_yaw:
        topic: /imu/data
        type: sensor_msgs/msg/Imu
        fields: [orientation.yaw]
        states: [yaw]
        noise: message
        frame_id: base_link
      gyro:
        topic: /imu/data
        type: sensor_msgs/msg/Imu
        fields: [angular_velocity.z]
        states: ["wz + gyro_bias_z"]
        noise: message
        frame_id: base_link
    orientation_sources: [imu]
    orientation_source:
      imu:
        topic: /imu/data
        type: sensor_msgs/msg/Imu
    output:
      namespace: /mm_estimator
      frame_id: odom
      child_frame_id: base_link
