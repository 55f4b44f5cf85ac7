"""
The ROS layer shared by the nodes and the lab tools.

Context, stamps, parameter schema and action helpers.
"""

from piezoworm_ros.core.threads import import_numpy

import_numpy()   # before anything else imports it: its threads leave the signals to main
