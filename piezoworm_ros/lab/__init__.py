"""
Lab tools on top of the nodes.

The Python client, the command line, recording, the report, the bench and the launch-free
starter.
"""

from piezoworm_ros.core.threads import import_numpy

import_numpy()   # before anything else imports it: its threads leave the signals to main
