"""
How many elements a serialized message holds, read from its CDR bytes without decoding it.

A subscription taken raw hands its callback the message as it came on the wire; decoding a
``nav_msgs/Path`` of many poses into Python objects takes seconds, so a node checks the count
here first (a few fields, whatever the size) and decodes only a message it will take.
Plain CDR (XCDR1, what rmw_fastrtps sends): a 4-byte encapsulation header whose second byte
is odd for little endian, then each field aligned to its size from the end of the header.
"""

from __future__ import annotations

import struct

__all__ = ['path_pose_count', 'trajectory_counts']


class _Reader:
    """Reads the leading fields of one CDR message."""

    def __init__(self, data: bytes) -> None:
        if len(data) < 4:
            raise ValueError(f'a CDR message has a 4-byte header, got {len(data)} bytes')
        self._data = memoryview(data)[4:]
        self._order = '<' if data[1] & 1 else '>'
        self._at = 0

    def uint32(self) -> int:
        """Read the next 32-bit unsigned field (also a sequence's or a string's length)."""
        self._at = (self._at + 3) & ~3
        (value,) = struct.unpack_from(self._order + 'I', self._data, self._at)
        self._at += 4
        return value

    def skip_string(self) -> None:
        """Skip the next string."""
        length = self.uint32()   # with its terminating NUL
        if self._at + length > len(self._data):
            raise ValueError('the CDR message ends inside a string')
        self._at += length

    def skip_header(self) -> None:
        """Skip a ``std_msgs/Header``."""
        self.uint32()             # stamp.sec
        self.uint32()             # stamp.nanosec
        self.skip_string()        # frame_id


def path_pose_count(data: bytes) -> int:
    """Return the number of poses of a serialized ``nav_msgs/Path``; ValueError if truncated."""
    reader = _Reader(data)
    try:
        reader.skip_header()
        return reader.uint32()
    except struct.error:
        raise ValueError('the CDR message is truncated') from None


def trajectory_counts(data: bytes, max_joints: int) -> tuple[int, int]:
    """
    Return (joint names, points) of a serialized ``trajectory_msgs/JointTrajectory``.

    The names are skipped one by one, so a message of more than ``max_joints`` names
    returns its name count and 0 points without reading further. ValueError if truncated.
    """
    reader = _Reader(data)
    try:
        reader.skip_header()
        joints = reader.uint32()
        if joints > max_joints:
            return joints, 0
        for _ in range(joints):
            reader.skip_string()
        return joints, reader.uint32()
    except struct.error:
        raise ValueError('the CDR message is truncated') from None
