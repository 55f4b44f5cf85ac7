"""
The one way to turn seconds into ROS stamps and back, to the nanosecond.

``t * 1e9`` near 1.8e9 s has a spacing of 256 ns as a float, so the whole seconds are split
off first; the fraction is rounded to the nearest nanosecond (never truncated, which would
make ``stamp -> seconds -> stamp`` lose a nanosecond).
"""

from __future__ import annotations

import math
import time

from builtin_interfaces.msg import Duration, Time
from rclpy.clock import ClockType

__all__ = ['split_ns', 'to_time', 'time_from_ns', 'to_duration', 'seconds', 'checked_seconds',
           'now_ns', 'now_s']


def split_ns(t: float) -> tuple[int, int]:
    """(whole seconds, nanoseconds in [0, 1e9)) of ``t`` seconds, rounded to 1 ns."""
    sec = math.floor(t)
    ns = int(round((t - sec) * 1e9))
    return (sec + 1, ns - 1_000_000_000) if ns >= 1_000_000_000 else (sec, ns)


def to_time(t: float) -> Time:
    """``builtin_interfaces/Time`` of ``t`` seconds."""
    sec, ns = split_ns(t)
    return Time(sec=sec, nanosec=ns)


def time_from_ns(nanoseconds: int) -> Time:
    """``builtin_interfaces/Time`` of an integer count of nanoseconds (exact)."""
    sec, ns = divmod(int(nanoseconds), 1_000_000_000)
    return Time(sec=sec, nanosec=ns)


def to_duration(t: float) -> Duration:
    """``builtin_interfaces/Duration`` of ``t`` seconds."""
    sec, ns = split_ns(t)
    return Duration(sec=sec, nanosec=ns)


def seconds(stamp) -> float:
    """Seconds of a ``Time`` or ``Duration`` message."""
    return stamp.sec + stamp.nanosec * 1e-9


def checked_seconds(stamp, name: str, error: type[Exception] = ValueError) -> float:
    """
    Seconds of a received ``Time`` or ``Duration``, refused unless ``nanosec`` < 1e9.

    A sender's ``nanosec`` of a second or more is a malformed stamp (every ROS client
    normalises it), not a later time: it is refused with ``error`` naming ``name``.
    """
    if not 0 <= stamp.nanosec < 1_000_000_000:
        raise error(f'{name}.nanosec must be in [0, 1e9), got {stamp.nanosec}')
    return seconds(stamp)


def now_ns(node) -> int:
    """Return the node's ROS clock now, ns."""
    clock = node.get_clock()
    if clock.clock_type == ClockType.ROS_TIME and not clock.ros_time_is_active:
        # a ROS clock without /clock reads the system clock: the same value, without the
        # Time object (the stage asks a couple of thousand times a second)
        return time.time_ns()
    return clock.now().nanoseconds


def now_s(node) -> float:
    """Return the node's ROS clock now, s."""
    return now_ns(node) * 1e-9
