cmake_minimum_required(VERSION 3.8)
project(piezoworm_interfaces)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(trajectory_msgs REQUIRED)
find_package(action_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/AxisState.msg"
  "msg/AxisSamples.msg"
  "msg/StageState.msg"
  "action/MoveAxis.action"
  "action/MoveStage.action"
  "action/FollowProfile.action"
  "action/Home.action"
  DEPENDENCIES builtin_interfaces std_msgs trajectory_msgs action_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
