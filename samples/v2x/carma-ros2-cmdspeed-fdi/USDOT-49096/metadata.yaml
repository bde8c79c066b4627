rosbag2_bagfile_information:
  compression_format: zstd
  compression_mode: file
  custom_data: null
  duration:
    nanoseconds: 20072725746
  files:
  - duration:
      nanoseconds: 20072725746
    message_count: 1911
    path: USDOT-49096.mcap.zstd
    starting_time:
      nanoseconds_since_epoch: 1764999999930000000
  message_count: 1911
  relative_file_paths:
  - USDOT-49096.mcap.zstd
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1764999999930000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 201
    topic_metadata:
      name: /message/bsm_outbound
      offered_qos_profiles: []
      serialization_format: cdr
      type: carma_v2x_msgs/msg/BSM
      type_description_hash: 
        RIHS01_9cc7d0972aee7f490a624b5927135259b3f0b13ea938772b3a545447800c6c1c
  - message_count: 302
    topic_metadata:
      name: /message/outgoing_mobility_operation
      offered_qos_profiles: []
      serialization_format: cdr
      type: carma_v2x_msgs/msg/MobilityOperation
      type_description_hash: 
        RIHS01_011290c9659bbc1e10f93350498e40cc9720aed37d51ea61775119aa311d408b
  - message_count: 402
    topic_metadata:
      name: /message/incoming_bsm
      offered_qos_profiles: []
      serialization_format: cdr
      type: carma_v2x_msgs/msg/BSM
      type_description_hash: 
        RIHS01_9cc7d0972aee7f490a624b5927135259b3f0b13ea938772b3a545447800c6c1c
  - message_count: 402
    topic_metadata:
      name: /message/incoming_mobility_operation
      offered_qos_profiles: []
      serialization_format: cdr
      type: carma_v2x_msgs/msg/MobilityOperation
      type_description_hash: 
        RIHS01_011290c9659bbc1e10f93350498e40cc9720aed37d51ea61775119aa311d408b
  - message_count: 201
    topic_metadata:
      name: /guidance/route_state
      offered_qos_profiles: []
      serialization_format: cdr
      type: carma_planning_msgs/msg/RouteState
      type_description_hash: 
        RIHS01_02d89ad9128c5cd85ce42759514eb922122fbb28438a32aaa1e8a411d69b1cb7
  - message_count: 201
    topic_metadata:
      name: /hardware_interface/vehicle/twist
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/TwistStamped
      type_description_hash: 
        RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64
  - message_count: 201
    topic_metadata:
      name: /hardware_interface/velocity_accel_cov
      offered_qos_profiles: []
      serialization_format: cdr
      type: automotive_platform_msgs/msg/VelocityAccelCov
      type_description_hash: 
        RIHS01_5fe86a96ab021755abd2959a5322406af13337063f1a97b87061b3d981508019
  - message_count: 1
    topic_metadata:
      name: /message/incoming_geofence_control
      offered_qos_profiles: []
      serialization_format: cdr
      type: carma_v2x_msgs/msg/TrafficControlMessage
      type_description_hash: 
        RIHS01_d68ba12763a6ee8bca7285c0726d86b4defabb9b62d29a41481119c26ccc9efe
  version: 9
