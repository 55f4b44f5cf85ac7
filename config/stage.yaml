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
  # stage_node (issue 5); these are the node's defaults. Units SI (m, m/s, s, Hz).
  ros__parameters:
    axes: ["x", "y"]        # axis node names (read-only); StageState.x is the first
    path_speed: 1.0e-4      # m/s along a ~/path
    chunk_period: 0.05      # s between streamed trajectory chunks
    lookahead: 0.5          # s of future points the axes hold (>= 2 chunk_period)
    point_period: 0.001     # s between streamed points
    start_delay: 0.1        # s from planning a job to its first motion
    state_rate_hz: 50.0     # ~/state rate
    axis_timeout: 0.5       # s without /<axis>/state: the axis is lost (fault)
    tolerance: 1.0e-7       # m, default ~/move_to tolerance
    settle_time: 0.05       # s within tolerance before ~/move_to succeeds
    settle_timeout: 2.0     # s after the planned arrival before ~/move_to aborts
    approach_dwell: 0.2     # s held at a profile's first point after an approach move
    pair_tolerance: 0.005   # s, largest offset of paired x/y state samples (eq. 11)
    x:
      max_velocity: 1.0e-3      # m/s
      max_acceleration: 1.0e-2  # m/s^2
      max_jerk: 1.0             # m/s^3, 0 = acceleration-limited
      travel_min: -0.025        # m
      travel_max: 0.025         # m
    y:
      max_velocity: 1.0e-3
      max_acceleration: 1.0e-2
      max_jerk: 1.0
      travel_min: -0.025
      travel_max: 0.025
