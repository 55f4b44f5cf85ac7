"""ROS-free core of piezoworm_ros: plant, amplifiers, encoder, controller, planner, metrics.

Nothing in this package imports rclpy or ROS messages; the nodes are a thin layer on top.
"""
