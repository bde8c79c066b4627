rosbag2_bagfile_information:
  compression_format: zstd
  compression_mode: file
  custom_data: null
  duration:
    nanoseconds: 20042496539
  files:
  - duration:
      nanoseconds: 20042496539
    message_count: 603
    path: station-4103.db3.zstd
    starting_time:
      nanoseconds_since_epoch: 1764999999086503461
  message_count: 603
  relative_file_paths:
  - station-4103.db3.zstd
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1764999999086503461
  storage_identifier: sqlite3
  topics_with_message_count:
  - message_count: 402
    topic_metadata:
      name: /etsi_its_conversion/cam/out
      offered_qos_profiles: []
      serialization_format: cdr
      type: etsi_its_cam_msgs/msg/CAM
      type_description_hash: 
        RIHS01_50199ad9d0ad8d0b21d56bddd1d950ace88f7b18cadf979085c81558c81c246e
  - message_count: 201
    topic_metadata:
      name: /etsi_its_conversion/cam/in
      offered_qos_profiles: []
      serialization_format: cdr
      type: etsi_its_cam_msgs/msg/CAM
      type_description_hash: 
        RIHS01_50199ad9d0ad8d0b21d56bddd1d950ace88f7b18cadf979085c81558c81c246e
  version: 9
