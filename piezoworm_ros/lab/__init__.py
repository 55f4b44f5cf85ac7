"""
Lab tools on top of the nodes.

The Python client, the command line, recording, the report, the bench and the launch-free
starter.
"""
