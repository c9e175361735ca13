# Params for bags/ugv_multipath (scenario "ugv_multipath", `mm-estimator simulate ugv_multipath --seed 1`): the ugv
# robot (gyro bias, wheel slip 8-12 s, GNSS outage 14-20 s) with a standalone GNSS receiver (sigma 1 m, reported
# as such) and three multipath episodes (from 27 s, 40 s, 53 s: offsets of 5-15 m building over 1-2 s, held 5-10 s,
# the reported covariance unchanged).  The bank holds the motion hypotheses of config/ugv.yaml (forward
# acceleration PSD 2.0 here: the slip's error is worked off faster) and, beside the calm one, two
# measurement-fault hypotheses on the GNSS: a model is a motion kind with its per-sensor noise scales.
#   no_slip:               the wheels and the GNSS as they report
#   no_slip_gnss_degraded: GNSS noise x25 (sigma 5 m)
#   no_slip_gnss_failed:   GNSS noise x1e4 (sigma 100 m: the fixes carry no information)
#   slip:                  the wheels slip (state wheel_slip), GNSS as reported
# /diagnostics gives, for the gnss measurement, the probability of each scale ("gnss x25: 0.98, x1: 0.01, ...").
# The floor is small: a model at the floor of an IMM is mixed mostly from the others, so a nominal-GNSS
# model cannot follow a held multipath offset while the fault models are the probable ones.
mm_estimator:
  ros__parameters:
    state: [x, "y", yaw, v, wz, gyro_bias_z, wheel_slip, vx, vy]
    mode: imm
    min_probability: 0.001
    mean_sojourn_times: [10.0, 5.0, 5.0, 3.0]   # seconds in each model before leaving it
    models: [no_slip, no_slip_gnss_degraded, no_slip_gnss_failed, slip]
    model:
      no_slip:
        kind: unicycle
        q: [2.0, 0.05]                     # forward (m^2/s^3) and yaw (rad^2/s^3) acceleration PSDs
        gyro_bias: true
        q_bias: 1.0e-6
        prior: 0.6
        initial_state: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        initial_covariance: [1.0, 1.0, 0.1, 0.1, 0.1, 0.01]
      no_slip_gnss_degraded:
        kind: unicycle
        q: [2.0, 0.05]                     # forward (m^2/s^3) and yaw (rad^2/s^3) acceleration PSDs
        gyro_bias: true
        q_bias: 1.0e-6
        prior: 0.1
        initial_state: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        initial_covariance: [1.0, 1.0, 0.1, 0.1, 0.1, 0.01]
        measurement_noise_scale:
          gnss: 25.0
      no_slip_gnss_failed:
        kind: unicycle
        q: [2.0, 0.05]                     # forward (m^2/s^3) and yaw (rad^2/s^3) acceleration PSDs
        gyro_bias: true
        q_bias: 1.0e-6
        prior: 0.1
        initial_state: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        initial_covariance: [1.0, 1.0, 0.1, 0.1, 0.1, 0.01]
        measurement_noise_scale:
          gnss: 1.0e4
      slip:
        kind: unicycle
        q: [2.0, 0.05]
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
      namespace: /mm_estimator
      frame_id: odom
      child_frame_id: base_link
