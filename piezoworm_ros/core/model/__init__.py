"""
The plant model.

Parameters, plant, hysteresis, lab effects, the encoder's index mark and the reference
integrator.
"""
