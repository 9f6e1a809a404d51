cmake_minimum_required(VERSION 3.8)
project(apf_msgs)
find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/BusHeader.msg"
  "msg/ControlStatus.msg"
  "msg/Heartbeat.msg"
  "msg/JointCommand.msg"
  "msg/LatencySnapshot.msg"
  "msg/PolicyAction.msg"
  DEPENDENCIES std_msgs)
ament_export_dependencies(rosidl_default_runtime)
ament_package()
