"""
Motion planning.

Moves, timed profiles, paths, the paper's profiles, profile files and the stage's plan.
"""
