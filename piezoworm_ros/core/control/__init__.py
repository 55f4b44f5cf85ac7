"""
The composite controller.

Its linearisation, iterative learning and the paper's metrics.
"""
