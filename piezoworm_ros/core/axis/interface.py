"""
What the axis promises the layers above it: its modes and the limits of its trajectory stream.

ROS-free. The modes equal ``piezoworm_interfaces/msg/AxisState.msg``'s ``MODE_*`` (a unit
test reads the message file and checks that they agree); the engaged-clamp states
``CLAMP_*`` live with the plant model, in :mod:`piezoworm_ros.core.simulation`.
"""

MODE_DISABLED = 0
MODE_HOLDING = 1
MODE_TRACKING = 2
MODE_MOVING = 3
MODE_FAULT = 4

MODE_NAMES = {MODE_DISABLED: 'disabled', MODE_HOLDING: 'holding', MODE_TRACKING: 'tracking',
              MODE_MOVING: 'moving', MODE_FAULT: 'fault'}

#: Chunks the queue of an axis' stream holds at either end (the depth of the reliable
#: ``/<axis>/trajectory`` topic): 1 s of 20 Hz chunks. Kept short so that a stalled axis
#: node does not delay the other axis' chunks (docs/reliability.md); a chunk lost from a
#: full queue is a hole, counted by the axis node (``trajectory_gaps``).
CHUNK_QUEUE_DEPTH = 20
#: s at rest (no command, nothing moving; for the stage: no job) before the axis and stage
#: nodes slow their outputs to their ``idle_rate_hz``
IDLE_AFTER = 0.5
#: the modes in which an axis rests (nothing moves it)
RESTING_MODES = (MODE_HOLDING, MODE_DISABLED, MODE_FAULT)
