"""
The stage's job engine, stepped on given time.

Chunk streaming, the state schedule, sample tracking and goal admission.
"""
