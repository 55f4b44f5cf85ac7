"""
One axis' control loop and its parts (see docs/axis_loop.md).

:mod:`.loop` combines the reference it follows, the supervisor that judges it, the pacer
that times it, its time base, homing, its command queue and the sample stream;
:mod:`.loop_process` runs it in a process of its own; :mod:`.interface` holds what the axis
promises the layers above.
"""
