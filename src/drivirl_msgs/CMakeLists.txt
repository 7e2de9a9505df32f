cmake_minimum_required(VERSION 3.8)
project(drivirl_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TrafficSnapshot.msg"
  "msg/TrafficForecast.msg"
  "msg/Trajectory.msg"
  "msg/CandidateSet.msg"
  "msg/RewardWeights.msg"
  "msg/RoadDescription.msg"
  "msg/WorldStart.msg"
  "msg/ClosedLoopReference.msg"
  "msg/OnlineCurvePoint.msg"
  DEPENDENCIES std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
