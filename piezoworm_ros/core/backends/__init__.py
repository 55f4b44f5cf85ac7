"""
Backends below the axis loop.

The base interface, the simulated plant and the I/O device.
"""
