"""
The ROS nodes.

A thin layer that turns parameters into core objects, topics into calls and results into
messages.
"""

from piezoworm_ros.core.threads import import_numpy

import_numpy()   # before anything else imports it: its threads leave the signals to main
