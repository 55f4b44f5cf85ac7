"""
The plant model.

Parameters, plant, hysteresis, lab effects, the reference integrator and the closed-loop
simulation.
"""
