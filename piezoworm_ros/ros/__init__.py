"""
The ROS layer shared by the nodes and the lab tools.

Context, stamps, parameter schema and action helpers.
"""
