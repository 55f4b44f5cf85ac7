"""
What the axis promises the layers above it: its modes, its loop's snapshot, its stream's limits.

ROS-free. The modes equal ``piezoworm_interfaces/msg/AxisState.msg``'s ``MODE_*`` (a unit
test reads the message file and checks that they agree); the engaged-clamp states
``CLAMP_*`` live with the plant model, in :mod:`piezoworm_ros.core.simulation`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # for the annotation only: the nodes import this without the loop's kernels
    from piezoworm_ros.core.axis.homing import HomingStatus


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


@dataclass(frozen=True)
class Snapshot:
    """State of the loop after its last batch (SI units; volts for signals)."""

    time: float = 0.0
    position: float = 0.0
    setpoint: float = 0.0
    error: float = 0.0
    velocity: float = 0.0
    extender_signal: float = 0.0
    clamp_signal: float = 0.0
    engaged_clamp: int = 0
    switch_count: int = 0
    mode: int = MODE_HOLDING
    fault: str = ''
    enabled: bool = True
    move_id: int = 0
    move_settled: bool = False
    backend_status: str = 'ok'
    running: bool = False
    index: int = 0                   # stream index of this sample (see AxisLoop.samples)
    homed: bool = False              # the zero is referenced, or homing is not required
    homing: HomingStatus | None = None   # the last homing run (None: none since start)
