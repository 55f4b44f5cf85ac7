"""
The time base of one axis loop: loop time against the monotonic clock and ROS time.

ROS-free. Loop time 0 is the first sample; ROS time and the sample stream's index follow
it, and all three shift together when the loop pauses its time base (see docs/axis_loop.md).
"""

from __future__ import annotations

import math
from typing import Callable

from piezoworm_ros.core.axis.sample_stream import SampleRing


def ros_to_loop_time(ros_time_at_start: float, ros_seconds: float,
                     nanoseconds: int = 0) -> float:
    """
    Convert a ROS time, ``ros_seconds`` (s) plus ``nanoseconds``, to a loop's time base.

    Pass a stamp as its two fields (``sec``, ``nanosec``): the difference is then taken
    before any sum near 1.8e9 s is rounded to a float (0.24 us steps), so streamed points
    keep their spacing exactly.
    """
    whole = math.floor(ros_time_at_start)
    return (ros_seconds - whole) + (nanoseconds * 1e-9 - (ros_time_at_start - whole))


class TimeBase:
    """
    Loop time (s) on a monotonic ``clock``, its ROS time, and the stream index of a sample.

    Parameters
    ----------
    clock : callable
        Monotonic clock (s).
    sample_time : float
        The loop's sample period (s).

    """

    def __init__(self, clock: Callable[[], float], sample_time: float) -> None:
        self.clock = clock
        self.sample_time = sample_time
        self.t0 = 0.0            # clock reading at loop time 0 (shifts by each pause)
        self.wall0 = 0.0         # clock reading at the start (does not shift)
        self.ros_t0 = 0.0        # ROS time at loop time 0 (shifts by each pause)
        self.index_offset = 0    # stream index minus loop sample count (pauses, restarts)

    def start(self, ros_time_at_start: float, ring: SampleRing) -> None:
        """
        Loop time 0 is now, at ``ros_time_at_start``; number ``ring``'s samples from it.

        A restart continues the ring's grid: the time the loop stood still is a gap.
        """
        self.ros_t0 = ros_time_at_start
        self.t0 = self.clock()
        if ring.end_index == 0:
            ring.set_time_base(round(self.ros_t0 * 1e9), self.sample_time)
            self.index_offset = 0
        else:
            since = (round(self.ros_t0 * 1e9) - ring.time_ns(0)) * 1e-9 / self.sample_time
            self.index_offset = max(ring.end_index, math.ceil(since))
        self.wall0 = self.t0

    def pause(self, samples: int) -> float:
        """
        Pause the time base for ``samples`` samples that are not run; returns that time (s).

        Loop time, and with it the ROS mapping, shifts by the gap; the stream index jumps.
        """
        gap = samples * self.sample_time
        self.t0 += gap
        self.ros_t0 += gap
        self.index_offset += samples
        return gap

    def now(self) -> float:
        """Return the current loop time (s)."""
        return self.clock() - self.t0

    def to_loop_time(self, ros_seconds: float, nanoseconds: int = 0) -> float:
        """Map a ROS time (see :func:`ros_to_loop_time`) to loop time."""
        return ros_to_loop_time(self.ros_t0, ros_seconds, nanoseconds)

    def to_ros_time(self, loop_seconds: float) -> float:
        """Map a loop time (s) to ROS time."""
        return loop_seconds + self.ros_t0

    def stream_index(self, k: int) -> int:
        """Stream index of the loop's sample ``k``: ``k`` plus the samples skipped so far."""
        return k + self.index_offset
