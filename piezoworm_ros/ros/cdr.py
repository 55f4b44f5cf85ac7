"""
Serialized messages read from and written as their CDR bytes, for the topics that carry many.

Read: the counts first, then the fields a node uses.

A subscription taken raw hands its callback the message as it came on the wire. Decoding a
``nav_msgs/Path`` of many poses into Python objects takes seconds, so a node checks the count
here first (a few fields, whatever the size) and decodes only a message it will take. And it
decodes it here, in Python: rclpy's decoder is one C call that holds the interpreter lock for
the whole message (a large one would stall every other thread of the node), where this reader
lets the others run between its steps.
Written: a node that publishes hundreds of messages a second hands rclpy the bytes, which it
sends as they are; building a message object and converting it costs several times more.
Plain CDR (XCDR1, what rmw_fastrtps sends): a 4-byte encapsulation header whose second byte
is odd for little endian, then each field aligned to its size from the end of the header
(padding bytes are never read; an empty sequence has no alignment of its elements).
"""

from __future__ import annotations

import struct
from types import SimpleNamespace

import numpy as np

__all__ = ['axis_samples_bytes', 'axis_state_bytes', 'joint_state_bytes',
           'joint_trajectory_bytes', 'path_points', 'path_pose_count', 'read_axis_samples',
           'read_axis_state', 'read_joint_trajectory', 'read_one_joint_points',
           'stage_state_bytes', 'trajectory_counts']

#: the encapsulation header of a little-endian plain-CDR message
_LITTLE_ENDIAN = b'\x00\x01\x00\x00'
_PAD = bytes(8)
_NS = 1_000_000_000


class _Reader:
    """Reads the leading fields of one CDR message."""

    def __init__(self, data: bytes) -> None:
        if len(data) < 4:
            raise ValueError(f'a CDR message has a 4-byte header, got {len(data)} bytes')
        self._data = memoryview(data)[4:]
        self._order = '<' if data[1] & 1 else '>'
        self._at = 0

    def _scalar(self, code: str, size: int) -> int:
        """Read the next field of struct ``code``, ``size`` bytes, aligned to its size."""
        self._at = (self._at + size - 1) & ~(size - 1)
        (value,) = struct.unpack_from(self._order + code, self._data, self._at)
        self._at += size
        return value

    def uint32(self) -> int:
        """Read the next 32-bit unsigned field (also a sequence's or a string's length)."""
        return self._scalar('I', 4)

    def int32(self) -> int:
        """Read the next 32-bit signed field."""
        return self._scalar('i', 4)

    def uint8(self) -> int:
        """Read the next 8-bit unsigned field (also a bool)."""
        if self._at >= len(self._data):
            raise ValueError('the CDR message ends inside a field')
        value = self._data[self._at]
        self._at += 1
        return value

    def uint64(self) -> int:
        """Read the next 64-bit unsigned field."""
        return self._scalar('Q', 8)

    def float64_array(self) -> np.ndarray:
        """Read a sequence of 64-bit floats as a read-only numpy view of the message."""
        n = self.uint32()
        if n == 0:
            return np.empty(0)
        self._at = (self._at + 7) & ~7
        if self._at + 8 * n > len(self._data):
            raise ValueError('the CDR message ends inside a sequence')
        values = np.frombuffer(self._data, dtype=self._order + 'f8', count=n, offset=self._at)
        self._at += 8 * n
        return values

    def uint8_array(self) -> np.ndarray:
        """Read a sequence of 8-bit unsigned integers as a read-only numpy view."""
        n = self.uint32()
        if self._at + n > len(self._data):
            raise ValueError('the CDR message ends inside a sequence')
        values = np.frombuffer(self._data, dtype=np.uint8, count=n, offset=self._at)
        self._at += n
        return values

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


# ---------------------------------------------------------------------------- written
class _Writer:
    """Writes one little-endian plain-CDR message."""

    __slots__ = ('buf',)

    def __init__(self) -> None:
        self.buf = bytearray(_LITTLE_ENDIAN)

    def _align(self, size: int) -> None:
        pad = -(len(self.buf) - 4) % size
        if pad:
            self.buf += _PAD[:pad]

    def pack(self, size: int, fmt: str, *values) -> None:
        """Append ``values`` packed by ``fmt`` (little endian), aligned to ``size`` bytes."""
        self._align(size)
        self.buf += struct.pack(fmt, *values)

    def stamp(self, nanoseconds: int) -> None:
        """Append a ``builtin_interfaces/Time`` of an integer count of nanoseconds."""
        self.pack(4, '<iI', *divmod(int(nanoseconds), _NS))

    def string(self, text: str) -> None:
        data = text.encode('utf-8')
        self.pack(4, '<I', len(data) + 1)   # with its terminating NUL
        self.buf += data
        self.buf += b'\x00'

    def header(self, stamp_ns: int, frame_id: str) -> None:
        """Append a ``std_msgs/Header``."""
        self.stamp(stamp_ns)
        self.string(frame_id)

    def float64_sequence(self, values) -> None:
        data = np.ascontiguousarray(values, dtype='<f8')
        self.pack(4, '<I', data.size)
        if data.size:
            self._align(8)
            self.buf += data.tobytes()

    def uint8_sequence(self, values) -> None:
        data = np.ascontiguousarray(values, dtype=np.uint8)
        self.pack(4, '<I', data.size)
        self.buf += data.tobytes()

    def message(self) -> bytes:
        """Return the message written."""
        return bytes(self.buf)


def axis_state_bytes(stamp_ns: int, axis: str, position: float, setpoint: float,
                     error: float, velocity: float, extender_signal: float,
                     clamp_signal: float, engaged_clamp: int, switch_count: int, mode: int,
                     fault: str, homed: bool, stop_stamp: tuple[int, int]) -> bytes:
    """
    Return a ``piezoworm_interfaces/AxisState`` as CDR bytes (``header.frame_id`` = ``axis``).

    ``stamp_ns`` is the header stamp in nanoseconds, ``stop_stamp`` (sec, nanosec).
    """
    w = _Writer()
    w.header(stamp_ns, axis)
    w.string(axis)
    w.pack(8, '<6dB', position, setpoint, error, velocity, extender_signal, clamp_signal,
           engaged_clamp)
    w.pack(4, '<IB', switch_count, mode)
    w.string(fault)
    w.pack(1, '<?', homed)
    w.pack(4, '<iI', *stop_stamp)
    return w.message()


def stage_state_bytes(stamp_ns: int, frame_id: str, values, mode: int, fault: str) -> bytes:
    """
    Return a ``piezoworm_interfaces/StageState`` as CDR bytes.

    ``values`` are its nine float64 fields in the message's order: x, y, setpoint_x,
    setpoint_y, error_x, error_y, tracking_error, rms_error, progress.
    """
    w = _Writer()
    w.header(stamp_ns, frame_id)
    w.pack(8, '<9dB', *values, mode)
    w.string(fault)
    return w.message()


def joint_state_bytes(stamp_ns: int, name: str, position: float, velocity: float) -> bytes:
    """Return a one-joint ``sensor_msgs/JointState`` (no effort, no frame) as CDR bytes."""
    w = _Writer()
    w.header(stamp_ns, '')
    w.pack(4, '<I', 1)
    w.string(name)
    w.pack(4, '<I', 1)
    w.pack(8, '<d', position)
    w.pack(4, '<I', 1)
    w.pack(8, '<d', velocity)
    w.pack(4, '<I', 0)
    return w.message()


def axis_samples_bytes(stamp_ns: int, axis: str, first_sample_ns: int, sample_period: float,
                       first_index: int, gap: int, mode: int, homed: bool, switch_count: int,
                       position, setpoint, error, extender_signal, clamp_signal,
                       engaged_clamp) -> bytes:
    """Return a ``piezoworm_interfaces/AxisSamples`` as CDR bytes (``frame_id`` = ``axis``)."""
    w = _Writer()
    w.header(stamp_ns, axis)
    w.string(axis)
    w.stamp(first_sample_ns)
    w.pack(8, '<dQIB?', sample_period, first_index, gap, mode, homed)
    w.pack(4, '<I', switch_count)
    for values in (position, setpoint, error, extender_signal, clamp_signal):
        w.float64_sequence(values)
    w.uint8_sequence(engaged_clamp)
    return w.message()


#: a one-position trajectory point whose count starts 4 bytes past an 8-byte boundary (its
#: position then needs no padding, and the next point starts the same way): positions (1),
#: position, velocities, accelerations, effort (none), time_from_start
_POINT = np.dtype([('count', '<u4'), ('position', '<f8'), ('empty', '<u4', (3,)),
                   ('sec', '<i4'), ('nanosec', '<u4')])


def joint_trajectory_bytes(stamp_ns: int, frame_id: str, joint: str, positions,
                           offsets_ns) -> bytes:
    """
    Return a one-joint ``trajectory_msgs/JointTrajectory`` as CDR bytes.

    Point k has the one position ``positions[k]`` (no velocities, accelerations or efforts)
    at ``time_from_start`` ``offsets_ns[k]`` nanoseconds.
    """
    positions = np.asarray(positions, dtype=float)
    sec, nanosec = np.divmod(np.asarray(offsets_ns, dtype=np.int64), _NS)
    w = _Writer()
    w.header(stamp_ns, frame_id)
    w.pack(4, '<I', 1)
    w.string(joint)
    w.pack(4, '<I', len(positions))
    start = 0
    if len(positions) and (len(w.buf) - 4) % 8 == 0:   # the first point's position is padded
        w.pack(4, '<I', 1)
        w.pack(8, '<dIIIiI', positions[0], 0, 0, 0, sec[0], nanosec[0])
        start = 1
    points = np.zeros(len(positions) - start, dtype=_POINT)
    points['count'] = 1
    points['position'] = positions[start:]
    points['sec'], points['nanosec'] = sec[start:], nanosec[start:]
    w.buf += points.tobytes()
    return w.message()


def read_one_joint_points(data: bytes) -> SimpleNamespace | None:
    """
    Read a serialized ``trajectory_msgs/JointTrajectory`` whose points each hold one position.

    Returns ``header`` (``stamp.sec`` / ``nanosec``, ``frame_id``), ``joint_names``, and as
    arrays each point's ``positions`` (its one position, m) and ``time_from_start`` (ns), or
    None when a point holds anything else (more or no positions, velocities, ...): then
    :func:`read_joint_trajectory` reads it point by point. ValueError if truncated.
    """
    reader = _Reader(data)
    try:
        stamp = reader.stamp()
        frame_id = reader.string()
        names = [reader.string() for _ in range(reader.uint32())]
        n = reader.uint32()
    except (struct.error, UnicodeDecodeError):
        raise ValueError('the CDR message is truncated or malformed') from None
    at = reader._at
    if n and at % 8 == 0:   # the first point's position padded: not the compact form
        return None
    points = reader._data[at:]
    if len(points) < n * _POINT.itemsize:   # other points, or a truncated message
        return None
    # each point's counts say whether it is one of these (1 position and no more, in turn)
    view = np.frombuffer(points, dtype=_POINT, count=n)
    if n and (np.any(view['count'] != 1) or np.any(view['empty'] != 0)):
        return None
    return SimpleNamespace(
        header=SimpleNamespace(stamp=stamp, frame_id=frame_id), joint_names=names,
        positions=view['position'].astype(float),
        time_from_start=view['sec'].astype(np.int64) * _NS + view['nanosec'])


# ----------------------------------------------------------------------- read, axes
def read_axis_state(data: bytes) -> SimpleNamespace:
    """
    Return a serialized ``piezoworm_interfaces/AxisState`` as plain Python values.

    The message's attribute names, with ``header.stamp`` and ``stop_stamp`` as (sec,
    nanosec) namespaces. ValueError if truncated or malformed.
    """
    reader = _Reader(data)
    try:
        stamp = reader.stamp()
        frame_id = reader.string()
        axis = reader.string()
        position, setpoint, error, velocity, extender, clamp = reader.float64s(6)
        engaged = reader.uint8()
        switch_count = reader.uint32()
        mode = reader.uint8()
        fault = reader.string()
        homed = bool(reader.uint8())
        stop_stamp = reader.stamp()
    except (struct.error, UnicodeDecodeError):
        raise ValueError('the CDR message is truncated or malformed') from None
    return SimpleNamespace(header=SimpleNamespace(stamp=stamp, frame_id=frame_id), axis=axis,
                           position=position, setpoint=setpoint, error=error,
                           velocity=velocity, extender_signal=extender, clamp_signal=clamp,
                           engaged_clamp=engaged, switch_count=switch_count, mode=mode,
                           fault=fault, homed=homed, stop_stamp=stop_stamp)


def read_axis_samples(data: bytes, arrays: bool = True) -> SimpleNamespace:
    """
    Return a serialized ``piezoworm_interfaces/AxisSamples`` as plain Python values.

    The arrays (read-only numpy views of ``data``) only with ``arrays``; without, the
    fields before them. ValueError if truncated or malformed.
    """
    reader = _Reader(data)
    try:
        stamp = reader.stamp()
        frame_id = reader.string()
        axis = reader.string()
        first = reader.stamp()
        (period,) = reader.float64s(1)
        first_index = reader.uint64()
        gap = reader.uint32()
        mode = reader.uint8()
        homed = bool(reader.uint8())
        switch_count = reader.uint32()
        out = SimpleNamespace(header=SimpleNamespace(stamp=stamp, frame_id=frame_id),
                              axis=axis, first_sample_time=first, sample_period=period,
                              first_index=first_index, gap=gap, mode=mode, homed=homed,
                              switch_count=switch_count)
        if arrays:
            for name in ('position', 'setpoint', 'error', 'extender_signal', 'clamp_signal'):
                setattr(out, name, reader.float64_array())
            out.engaged_clamp = reader.uint8_array()
    except (struct.error, UnicodeDecodeError):
        raise ValueError('the CDR message is truncated or malformed') from None
    return out
