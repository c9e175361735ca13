# The global instance of a nav2 pair (launch/dual.launch.py; README "Using it on a robot"): config/ugv.yaml
# (wheel odometry, IMU and GNSS), world frame map.  It publishes TF map -> odom =
# T(map, base_link) T(odom, base_link)^-1, with odom -> base_link from the local instance on /tf, and
# /odometry/global on each processed measurement.  The GNSS fixes make map -> odom jump; odom stays smooth.
/**:
  ros__parameters:
    state: [x, "y", yaw, v, wz, gyro_bias_z, wheel_slip, vx, vy]
    mode: imm
    min_probability: 0.05                # keeps the slip model alive at 100 Hz mixing
    mean_sojourn_times: [5.0, 3.0]         # seconds no_slip, seconds slip
    models: [no_slip, slip]
    model:
      no_slip:
        kind: unicycle
        q: [0.5, 0.05]                     # forward (m^2/s^3) and yaw (rad^2/s^3) acceleration PSDs
        gyro_bias: true
        q_bias: 1.0e-6
        prior: 0.8
        initial_state: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        initial_covariance: [1.0, 1.0, 0.1, 0.1, 0.1, 0.01]
      slip:
        kind: unicycle
        q: [0.5, 0.05]
        gyro_bias: true
        q_bias: 1.0e-6
        wheel_slip: true                   # the state wheel_slip: wheel speed minus true speed
        q_slip: 5.0
        prior: 0.2
        initial_state: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        initial_covariance: [1.0, 1.0, 0.1, 0.1, 0.1, 0.01, 0.01]
    measurements: [wheel_speed, wheel_yaw_rate, imu_yaw, gyro, gnss]
    measurement:
      wheel_speed:
        topic: /wheel/odom
        type: nav_msgs/msg/Odometry
        fields: [twist.twist.linear.x]
        states: ["v + wheel_slip"]         # no_slip has no wheel_slip: v
        noise: message
        frame_id: base_link                # an Odometry's twist is in its child_frame_id (REP 105)
      wheel_yaw_rate:
        topic: /wheel/odom
        type: nav_msgs/msg/Odometry
        fields: [twist.twist.angular.z]
        states: [wz]
        noise: message
        frame_id: base_link
      imu_yaw:
        topic: /imu
        type: sensor_msgs/msg/Imu
        fields: [orientation.yaw]
        states: [yaw]
        noise: message
        frame_id: base_link
      gyro:
        topic: /imu
        type: sensor_msgs/msg/Imu
        fields: [angular_velocity.z]
        states: ["wz + gyro_bias_z"]
        noise: message
        frame_id: base_link
      gnss:
        topic: /gnss
        type: sensor_msgs/msg/NavSatFix
        fields: [position.x, position.y]
        states: [x, "y"]
        noise: message
        frame_id: gnss
        datum: [55.6572, 12.2696, 40.0]    # [] would take the first good fix
        lever_arm: [0.3, 0.1, 0.5]         # the antenna in base_link
        yaw_offset: 0.0                    # the IMU's yaw is 0 facing east
    output:
      namespace: /mm_estimator/global
      odometry_topic: /odometry/global
      frame_id: map                        # world frame map: publishes TF map -> odom
      child_frame_id: base_link
      odom_frame: odom                     # odom -> base_link comes from the local instance on /tf
      publish_tf: true
      transform_max_age: 0.5
      publish_on: measurement
