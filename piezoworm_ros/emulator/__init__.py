"""
An emulator of the stage's I/O device, built on the core's kernels.

- :mod:`.device`: the device (tick loop, protocol sessions), ROS-free
- :mod:`.channel`: one channel (plant, encoder and index mark, outputs)
- :mod:`.link`: its end of the UDP link, with the injected link faults
- :mod:`.commands`: the run-time commands (fault injection, reports)
- :mod:`.clock`: the ``/clock`` publisher, the one module that imports rclpy
- :mod:`.cli`: ``piezoworm_device_emulator``
- :mod:`.process`: the emulator as a child process, for tests, tools and the demo
"""
