rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data: null
  duration:
    nanoseconds: 8500000002
  files:
  - duration:
      nanoseconds: 8500000002
    message_count: 54
    path: demo.mcap
    starting_time:
      nanoseconds_since_epoch: 1700000000000000000
  message_count: 54
  relative_file_paths:
  - demo.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1700000000000000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 18
    topic_metadata:
      name: /geocond/image_batch
      offered_qos_profiles: []
      serialization_format: cdr
      type: msg_defs/msg/ImageBatch
      type_description_hash: 
        RIHS01_97220a177ae3049a26b8f67b42b631fcf1204de16925b91d19617da82b7ceb8e
  - message_count: 18
    topic_metadata:
      name: /geocond/backbone_output
      offered_qos_profiles: []
      serialization_format: cdr
      type: msg_defs/msg/BackboneOutput
      type_description_hash: 
        RIHS01_7cae7a8dd6cf87ae148f25faf26e7554cf8660a7ac6b5b12faef4ac4bf732218
  - message_count: 18
    topic_metadata:
      name: /geocond/ground_truth
      offered_qos_profiles: []
      serialization_format: cdr
      type: msg_defs/msg/FramePoses
      type_description_hash: 
        RIHS01_52a3377f2d7050fe72e7640c3e08ec2898996e86e0c3bfca3ebf76c62ba65be3
  version: 9
