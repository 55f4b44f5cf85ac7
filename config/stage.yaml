# Parameters for the piezoworm_ros nodes, one section per node name:
#   ros2 run piezoworm_ros axis_node --ros-args -r __node:=x --params-file config/stage.yaml
#   ros2 run piezoworm_ros axis_node --ros-args -r __node:=y --params-file config/stage.yaml
#   ros2 run piezoworm_ros stage_node --ros-args -r __node:=stage --params-file config/stage.yaml
# Placeholder: the axis_node and stage_node issues fill in their parameters here later.
x:
  ros__parameters: {}
y:
  ros__parameters: {}
stage:
  ros__parameters: {}
