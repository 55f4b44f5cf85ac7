"""
A value shared between processes through one buffer, replaced whole, read without a lock.

ROS-free. :class:`SharedBox` keeps the latest of a small picklable value (the loop's
snapshot and statistics) in a region of a shared buffer, under a sequence lock: the writer
makes the sequence number odd, writes, makes it even again; a reader retries while the
number is odd or changed under its copy. The writer never waits for a reader, so a stalled
reader (the node) never stalls the loop.
"""

from __future__ import annotations

import pickle
import time
from typing import Any

import numpy as np

_HEADER = 16   # int64 sequence number, int64 payload length


class SharedBox:
    """
    The latest value written, in ``buffer[offset:offset + size]``.

    Parameters
    ----------
    buffer : writable buffer
        Shared by the writer and the readers (e.g. an ``mmap`` of a ``memfd``).
    offset, size : int
        The region (bytes) the box uses; ``size`` bounds the pickled value.

    """

    def __init__(self, buffer, offset: int, size: int) -> None:
        if size <= _HEADER:
            raise ValueError(f'size: must be > {_HEADER} bytes, got {size}')
        self._words = np.ndarray((2,), np.int64, buffer, offset)
        self._data = np.ndarray((size - _HEADER,), np.uint8, buffer, offset + _HEADER)
        self.size = size
        # (sequence number, value) of the last read: a value not replaced since is not
        # unpickled again (one tuple, so that reader threads never see a torn pair)
        self._last_read: tuple[int, Any] = (0, None)

    def write(self, value: Any) -> None:
        """Replace the value (one writer at a time)."""
        payload = pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)
        if len(payload) > self._data.shape[0]:
            raise ValueError(f'value needs {len(payload)} bytes, the box holds '
                             f'{self._data.shape[0]}')
        seq = int(self._words[0])
        self._words[0] = seq + 1            # odd: being written
        self._data[:len(payload)] = np.frombuffer(payload, np.uint8)
        self._words[1] = len(payload)
        self._words[0] = seq + 2            # even: complete

    def read(self, timeout: float = 0.1) -> Any:
        """
        Return the latest complete value (None before the first write).

        Retries while a write is in progress; TimeoutError after ``timeout`` s (a writer
        that died in the middle of a write). The value is the same object until replaced.
        """
        deadline = None
        while True:
            seq = int(self._words[0])
            if seq == 0:
                return None
            last = self._last_read
            if seq == last[0]:
                return last[1]
            if not seq & 1:
                n = int(self._words[1])
                payload = self._data[:n].tobytes()
                if int(self._words[0]) == seq:
                    value = pickle.loads(payload)
                    self._last_read = (seq, value)
                    return value
            if deadline is None:
                deadline = time.monotonic() + timeout
            elif time.monotonic() > deadline:
                raise TimeoutError('shared value: the writer did not finish a write')
            time.sleep(0)
