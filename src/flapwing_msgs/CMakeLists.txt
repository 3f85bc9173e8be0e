cmake_minimum_required(VERSION 3.16)
project(flapwing_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/WingTwist.msg"
  "msg/Power.msg"
  "msg/FlapState.msg"
  "msg/CycleMetrics.msg"
  "msg/MotorCommand.msg"
  "msg/ValidationReport.msg"
  "msg/StiffnessSetpoint.msg"
  DEPENDENCIES std_msgs builtin_interfaces
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
