"""
The ROS nodes.

A thin layer that turns parameters into core objects, topics into calls and results into
messages.
"""
