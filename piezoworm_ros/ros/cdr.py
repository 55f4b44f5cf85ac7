"""
Serialized messages read from their CDR bytes: the counts first, then the fields a node uses.

A subscription taken raw hands its callback the message as it came on the wire. Decoding a
``nav_msgs/Path`` of many poses into Python objects takes seconds, so a node checks the count
here first (a few fields, whatever the size) and decodes only a message it will take. And it
decodes it here, in Python: rclpy's decoder is one C call that holds the interpreter lock for
the whole message (a large one would stall every other thread of the node), where this reader
lets the others run between its steps.
Plain CDR (XCDR1, what rmw_fastrtps sends): a 4-byte encapsulation header whose second byte
is odd for little endian, then each field aligned to its size from the end of the header.
"""

from __future__ import annotations

import struct
from types import SimpleNamespace

__all__ = ['path_points', 'path_pose_count', 'read_joint_trajectory', 'trajectory_counts']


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

    def int32(self) -> int:
        """Read the next 32-bit signed field."""
        self._at = (self._at + 3) & ~3
        (value,) = struct.unpack_from(self._order + 'i', self._data, self._at)
        self._at += 4
        return value

    def float64s(self, n: int) -> tuple[float, ...]:
        """Read ``n`` consecutive 64-bit floats."""
        if n == 0:
            return ()
        self._at = (self._at + 7) & ~7
        values = struct.unpack_from(f'{self._order}{n}d', self._data, self._at)
        self._at += 8 * n
        return values

    def float64_sequence(self) -> tuple[float, ...]:
        """Read a sequence of 64-bit floats."""
        n = self.uint32()
        if self._at + 8 * n > len(self._data) + 8:
            raise ValueError('the CDR message ends inside a sequence')
        return self.float64s(n)

    def string(self) -> str:
        """Read the next string."""
        length = self.uint32()   # with its terminating NUL
        if length == 0 or self._at + length > len(self._data):
            raise ValueError('the CDR message ends inside a string')
        text = bytes(self._data[self._at:self._at + length - 1]).decode('utf-8')
        self._at += length
        return text

    def stamp(self) -> SimpleNamespace:
        """Read a ``builtin_interfaces/Time`` or ``Duration`` (sec, nanosec)."""
        return SimpleNamespace(sec=self.int32(), nanosec=self.uint32())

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


def path_points(data: bytes) -> list[tuple[float, float]]:
    """Return the (x, y) of every pose of a serialized ``nav_msgs/Path``; ValueError if bad."""
    reader = _Reader(data)
    try:
        reader.skip_header()
        points = []
        for _ in range(reader.uint32()):
            reader.skip_header()
            x, y, _z, _qx, _qy, _qz, _qw = reader.float64s(7)
            points.append((x, y))
        return points
    except (struct.error, UnicodeDecodeError):
        raise ValueError('the CDR message is truncated or malformed') from None


def read_joint_trajectory(data: bytes) -> SimpleNamespace:
    """
    Return a serialized ``trajectory_msgs/JointTrajectory`` as plain Python values.

    The same attribute names as the message (``header.stamp.sec``, ``joint_names``,
    ``points[k].positions``, ``velocities``, ``accelerations``, ``effort``,
    ``time_from_start.sec`` / ``nanosec``), so the checks of a received message are the
    checks of a goal's. ValueError if truncated or malformed.
    """
    reader = _Reader(data)
    try:
        stamp = reader.stamp()
        frame_id = reader.string()
        names = [reader.string() for _ in range(reader.uint32())]
        points = []
        for _ in range(reader.uint32()):
            positions = reader.float64_sequence()
            velocities = reader.float64_sequence()
            accelerations = reader.float64_sequence()
            effort = reader.float64_sequence()
            points.append(SimpleNamespace(positions=positions, velocities=velocities,
                                          accelerations=accelerations, effort=effort,
                                          time_from_start=reader.stamp()))
        return SimpleNamespace(header=SimpleNamespace(stamp=stamp, frame_id=frame_id),
                               joint_names=names, points=points)
    except (struct.error, UnicodeDecodeError):
        raise ValueError('the CDR message is truncated or malformed') from None
