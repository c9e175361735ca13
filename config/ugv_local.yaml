# The local instance of a nav2 pair (launch/dual.launch.py; README "Using it on a robot"): wheel odometry and
# the IMU of the ugv scenario (bags/ugv, config/ugv.yaml without GNSS), world frame odom.  It publishes
# TF odom -> base_link and /odometry/local at 50 Hz (predicted to each tick from the latest estimate).
# Its pose drifts (nothing measures x, y) but is continuous, as REP 105 asks of odom.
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
    measurements: [wheel_speed, wheel_yaw_rate, imu_yaw, gyro]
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
    output:
      namespace: /mm_estimator/local
      odometry_topic: /odometry/local      # nav2's controller and costmaps read odom -> base_link and this
      frame_id: odom                       # world frame = odom frame: publishes TF odom -> base_link
      child_frame_id: base_link
      odom_frame: odom
      publish_tf: true
      publish_on: rate                     # a steady output whatever the sensors' rates
      rate: 50.0
