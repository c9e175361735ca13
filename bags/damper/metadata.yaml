rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    mm_estimator.duration: '60.0'
    mm_estimator.scenario: damper
    mm_estimator.seed: '1'
  duration:
    nanoseconds: 59950000000
  files:
  - duration:
      nanoseconds: 59950000000
    message_count: 3600
    path: damper.mcap
    starting_time:
      nanoseconds_since_epoch: 1700000000000000000
  message_count: 3600
  relative_file_paths:
  - damper.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1700000000000000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 1200
    topic_metadata:
      name: /damper/position
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/PointStamped
      type_description_hash: 
        RIHS01_4c0296af86e01e562e9e0405d138a01537247580076c58ea38d7923ac1045897
  - message_count: 1200
    topic_metadata:
      name: /ground_truth
      offered_qos_profiles: []
      serialization_format: cdr
      type: nav_msgs/msg/Odometry
      type_description_hash: 
        RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0
  - message_count: 1200
    topic_metadata:
      name: /ground_truth/model
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/String
      type_description_hash: 
        RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
  version: 9
