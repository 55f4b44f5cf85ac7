"""
Every control sample of one axis, in a ring that one writer fills and readers drain.

ROS-free. The live loop writes each sample it runs (:meth:`SampleRing.write`); the node
drains the ring (:meth:`SampleRing.read_since`) and publishes the samples in order, with no
gaps. The ring lives in one flat buffer (a ``bytearray`` or a shared-memory block), so a
reader in another process sees the same samples without a copy through a pipe.

Numbering: sample ``i`` of the stream is taken at ``time_at_zero + i * sample_period`` on the
ROS time base. The loop numbers its samples on that grid, so a pause of its time base (the
loop fell too far behind and does not simulate the excess) shows as a jump of the index, not
as samples squeezed together. A reader that falls more than the ring's capacity behind
loses the oldest samples; both cases are reported as a *gap* (how many samples are
missing before the first one returned), never hidden.

Concurrency: one writer, any number of readers, no lock. The writer stores the samples and
each slot's stream index, then publishes the new end index; a reader copies a range, keeps
the slots that hold the indices it expects (an index jump leaves older slots behind), then
re-reads the end index and drops what the writer may have overwritten meanwhile.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: The float64 columns of a sample, in storage order (SI units; signals in V).
FLOAT_FIELDS = ('position', 'setpoint', 'extender_signal', 'clamp_signal')
#: Header words: end index (one past the newest sample), samples ever written, ROS time of
#: sample 0 (ns), all int64; the sample period (s, float64).
_HEADER_WORDS = 4
_END, _WRITTEN, _TIME0, _PERIOD = range(_HEADER_WORDS)


@dataclass(frozen=True)
class SampleBlock:
    """
    Consecutive samples read from a ring.

    Attributes
    ----------
    first_index : int
        Stream index of sample 0 of the block.
    gap : int
        Samples missing between the previous read (or ``since``) and ``first_index``.
    position, setpoint, extender_signal, clamp_signal : numpy.ndarray
        Per-sample values (m, m, V, V); owned copies.
    engaged_clamp : numpy.ndarray
        Per-sample engaged clamp (uint8, ``AxisState.CLAMP_*``).
    mode : numpy.ndarray
        Per-sample loop mode (uint8, ``AxisState.MODE_*``).
    switch_count : numpy.ndarray
        Per-sample clamp switch count since start (uint32).

    """

    first_index: int
    gap: int
    position: np.ndarray
    setpoint: np.ndarray
    extender_signal: np.ndarray
    clamp_signal: np.ndarray
    engaged_clamp: np.ndarray
    mode: np.ndarray
    switch_count: np.ndarray

    def __len__(self) -> int:
        return int(self.position.shape[0])

    @property
    def error(self) -> np.ndarray:
        """Setpoint minus position per sample (m)."""
        return self.setpoint - self.position


def ring_nbytes(capacity: int) -> int:
    """Size (bytes) of the buffer a :class:`SampleRing` of ``capacity`` samples needs."""
    return 8 * (_HEADER_WORDS + (len(FLOAT_FIELDS) + 1) * capacity) + 6 * capacity


class SampleRing:
    """
    A ring of ``capacity`` samples over ``buffer`` (see the module docstring).

    Parameters
    ----------
    capacity : int
        Samples kept (at 10 kHz, 20,000 = 2 s).
    buffer : writable buffer, optional
        At least :func:`ring_nbytes` bytes (e.g. ``SharedMemory.buf``); a new zeroed
        ``bytearray`` if omitted. A reader attaches to the writer's buffer with the same
        ``capacity``.

    """

    def __init__(self, capacity: int, buffer=None) -> None:
        capacity = int(capacity)
        if capacity < 1:
            raise ValueError(f'capacity: must be >= 1, got {capacity}')
        self.capacity = capacity
        if buffer is None:
            buffer = bytearray(ring_nbytes(capacity))
        if len(memoryview(buffer).cast('B')) < ring_nbytes(capacity):
            raise ValueError(f'buffer: {ring_nbytes(capacity)} bytes needed for '
                             f'{capacity} samples')
        self._header = np.ndarray((_HEADER_WORDS,), np.int64, buffer, 0)
        self._period = np.ndarray((1,), np.float64, buffer, 8 * _PERIOD)
        offset = 8 * _HEADER_WORDS
        self._index = np.ndarray((capacity,), np.int64, buffer, offset)
        offset += 8 * capacity
        self._columns = []
        for _ in FLOAT_FIELDS:
            self._columns.append(np.ndarray((capacity,), np.float64, buffer, offset))
            offset += 8 * capacity
        self._switches = np.ndarray((capacity,), np.uint32, buffer, offset)
        offset += 4 * capacity
        self._clamp = np.ndarray((capacity,), np.uint8, buffer, offset)
        self._mode = np.ndarray((capacity,), np.uint8, buffer, offset + capacity)
        self._small = (self._switches, self._clamp, self._mode)
        self._all_columns = self._columns + list(self._small)
        if self._header[_END] == 0:
            self._index[:] = -1   # no slot holds a sample yet

    # -- time base ---------------------------------------------------------------------
    def set_time_base(self, time_at_zero_ns: int, sample_period: float) -> None:
        """ROS time of sample 0 (ns) and the sample period (s), for readers."""
        self._header[_TIME0] = int(time_at_zero_ns)
        self._period[0] = float(sample_period)

    def time_ns(self, index: int) -> int:
        """ROS time (ns) of sample ``index`` (rounded to the ns, never accumulated)."""
        return int(self._header[_TIME0]) + round(int(index) * float(self._period[0]) * 1e9)

    @property
    def sample_period(self) -> float:
        """Sample period (s)."""
        return float(self._period[0])

    # -- writer ------------------------------------------------------------------------
    @property
    def end_index(self) -> int:
        """One past the index of the newest sample (0 before the first write)."""
        return int(self._header[_END])

    @property
    def written(self) -> int:
        """Count of the samples ever written: the end index minus the jumps of the index."""
        return int(self._header[_WRITTEN])

    def write(self, first_index: int, position: np.ndarray, setpoint: np.ndarray,
              extender_signal: np.ndarray, clamp_signal: np.ndarray,
              engaged_clamp: np.ndarray, mode: np.ndarray | int,
              switch_count: np.ndarray | int) -> None:
        """
        Append consecutive samples from stream index ``first_index`` on.

        ``first_index`` may be above :attr:`end_index` (a pause of the loop's time base):
        readers then see a gap. It must not be below it. ``mode`` and ``switch_count``
        may be one value for all the samples.
        """
        first_index = int(first_index)
        end = int(self._header[_END])
        if first_index < end:
            raise ValueError(f'first_index {first_index} is below the end index {end}')
        n = len(position)
        if n == 0:
            return
        cap = self.capacity
        values = [position, setpoint, extender_signal, clamp_signal, switch_count,
                  engaged_clamp, mode]
        if n > cap:   # only the newest capacity samples can be kept
            first_index += n - cap
            values = [v[n - cap:] if isinstance(v, np.ndarray) else v for v in values]
            n = cap
        start = first_index % cap
        head = min(n, cap - start)
        # a single value (mode, switch count) fills its slots; the wrap only when there is one
        for column, v in zip(self._all_columns, values):
            whole = not isinstance(v, np.ndarray)
            column[start:start + head] = v if whole else v[:head]
            if head < n:
                column[:n - head] = v if whole else v[head:]
        self._index[start:start + head] = np.arange(first_index, first_index + head)
        if head < n:
            self._index[:n - head] = np.arange(first_index + head, first_index + n)
        self._header[_WRITTEN] += n
        self._header[_END] = first_index + n   # published last: the samples are in place

    # -- readers -----------------------------------------------------------------------
    def read_since(self, since: int, limit: int | None = None) -> SampleBlock:
        """
        Read the samples from stream index ``since`` on (at most ``limit``), oldest first.

        Samples from ``since`` on that are missing (no longer in the ring, or skipped by an
        index jump of the writer) make the block start later; ``gap`` counts them. The
        block is contiguous: it ends before the next missing sample (the next read, from
        the block's end, reports that gap).
        """
        since = int(since)
        end = int(self._header[_END])
        cap = self.capacity
        start = max(since, end - cap)
        stop = end if limit is None else min(end, start + max(0, int(limit)))
        expected = np.arange(start, max(start, stop))
        slots = expected % cap
        cols = [column[slots] for column in self._columns]
        switches, clamp, mode = (column[slots] for column in self._small)
        cols += [clamp, mode, switches]
        valid = self._index[slots] == expected
        # the writer may have run on while we copied: what it may have overwritten is lost
        valid &= expected >= int(self._header[_END]) - cap
        if not valid.any():
            first = last = len(expected)
        else:
            first = int(np.argmax(valid))
            rest = valid[first:]
            last = first + (int(np.argmin(rest)) if not rest.all() else len(rest))
        first_index = start + first
        if first == len(expected):   # nothing readable yet
            return SampleBlock(since, 0, *(c[:0] for c in cols))
        return SampleBlock(first_index, first_index - since, *(c[first:last] for c in cols))
