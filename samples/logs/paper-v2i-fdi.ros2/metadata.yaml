rosbag2_bagfile_information:
  compression_format: zstd
  compression_mode: file
  custom_data: null
  duration:
    nanoseconds: 35000000000
  files:
  - duration:
      nanoseconds: 35000000000
    message_count: 12286
    path: paper-v2i-fdi.ros2.db3.zstd
    starting_time:
      nanoseconds_since_epoch: 0
  message_count: 12286
  relative_file_paths:
  - paper-v2i-fdi.ros2.db3.zstd
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 0
  storage_identifier: sqlite3
  topics_with_message_count:
  - message_count: 4212
    topic_metadata:
      name: /platoon/state
      offered_qos_profiles: []
      serialization_format: cdr
      type: forensic_msgs/msg/VehicleState
      type_description_hash: 
        RIHS01_ed66785f323cabda51309f806a6c4fc5b305b9732a1535600560457c307d1124
  - message_count: 3861
    topic_metadata:
      name: /platoon/v2v_rx
      offered_qos_profiles: []
      serialization_format: cdr
      type: forensic_msgs/msg/V2VMessage
      type_description_hash: 
        RIHS01_871048588107181ce4995473c4b3a88563602dad7ffa73e4c0f898d4e25d64e5
  - message_count: 3861
    topic_metadata:
      name: /platoon/v2i_rx
      offered_qos_profiles: []
      serialization_format: cdr
      type: forensic_msgs/msg/ModeCommand
      type_description_hash: 
        RIHS01_a8e3780439af49e9d471459b8a578f8bd0397d1e15227f201e2c052c0c70322c
  - message_count: 351
    topic_metadata:
      name: /infrastructure/mode
      offered_qos_profiles: []
      serialization_format: cdr
      type: forensic_msgs/msg/ModeCommand
      type_description_hash: 
        RIHS01_a8e3780439af49e9d471459b8a578f8bd0397d1e15227f201e2c052c0c70322c
  - message_count: 1
    topic_metadata:
      name: /platoon/meta
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 0
          sec: 0
        depth: 1
        durability: transient_local
        history: keep_last
        lifespan:
          nsec: 0
          sec: 0
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 0
          sec: 0
        reliability: reliable
      serialization_format: cdr
      type: forensic_msgs/msg/PlatoonMeta
      type_description_hash: 
        RIHS01_1f262265b80f23d80bc9c2210f3265e5b556f4636938b3bc05a694ba05c28e8f
  version: 9
