rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    flapwing.recorder: /flapwing/recorder
  duration:
    nanoseconds: 10150338481
  files:
  - duration:
      nanoseconds: 10150338481
    message_count: 17720
    path: bag_0.mcap
    starting_time:
      nanoseconds_since_epoch: 1797120234522030641
  message_count: 17720
  relative_file_paths:
  - bag_0.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1797120234522030641
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 35
    topic_metadata:
      name: /diagnostics
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: diagnostic_msgs/msg/DiagnosticArray
      type_description_hash: 
        RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e
  - message_count: 3
    topic_metadata:
      name: /flapwing/estimator/report
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: flapwing_msgs/msg/ValidationReport
      type_description_hash: 
        RIHS01_9d06d326435d3472ab8da2d1c9f234b87782c2c51736271204b639049b281d23
  - message_count: 28
    topic_metadata:
      name: /flapwing/rig/cycle
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: flapwing_msgs/msg/CycleMetrics
      type_description_hash: 
        RIHS01_5b09377af715e5dacee8e153b0191fcfe3ce5b3fe8b9717bdabea0ef15c81f40
  - message_count: 3878
    topic_metadata:
      name: /flapwing/rig/flap_state
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: flapwing_msgs/msg/FlapState
      type_description_hash: 
        RIHS01_ada26d2e2a15d51ebb2bd9071a8e1f73b664ab55b1db8d6d42452e5583dd1819
  - message_count: 3870
    topic_metadata:
      name: /flapwing/rig/power
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: flapwing_msgs/msg/Power
      type_description_hash: 
        RIHS01_0c4cd48cf7315a8c3988768cc922ac52af07a3e4f042cc88b6423753f99f78db
  - message_count: 3859
    topic_metadata:
      name: /flapwing/rig/wrench
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: geometry_msgs/msg/WrenchStamped
      type_description_hash: 
        RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77
  - message_count: 112
    topic_metadata:
      name: /flapwing/rig/motor_command
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: flapwing_msgs/msg/MotorCommand
      type_description_hash: 
        RIHS01_8711ea537bb79523bd5887b381aeb3c22b8b5bee1bf942465fd15425233525ff
  - message_count: 30
    topic_metadata:
      name: /flapwing/sim/cycle
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: flapwing_msgs/msg/CycleMetrics
      type_description_hash: 
        RIHS01_5b09377af715e5dacee8e153b0191fcfe3ce5b3fe8b9717bdabea0ef15c81f40
  - message_count: 1969
    topic_metadata:
      name: /flapwing/sim/power
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: flapwing_msgs/msg/Power
      type_description_hash: 
        RIHS01_0c4cd48cf7315a8c3988768cc922ac52af07a3e4f042cc88b6423753f99f78db
  - message_count: 1968
    topic_metadata:
      name: /flapwing/sim/twist
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: flapwing_msgs/msg/WingTwist
      type_description_hash: 
        RIHS01_d2444409e2fef7422491033a6cd019a5377a5b05dd716144fa991d81e90fe6e4
  - message_count: 1968
    topic_metadata:
      name: /flapwing/sim/wrench
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: geometry_msgs/msg/WrenchStamped
      type_description_hash: 
        RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77
  version: 9
