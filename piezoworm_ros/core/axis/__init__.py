"""
One axis' loop and its parts.

The reference it follows, its supervision, pacing and homing, the sample stream and the loop
process.
"""
