"""
Commands handed to an axis loop's thread, run at the start of its next batch.

ROS-free. The caller waits for its command's result (or exception); the loop thread runs
every command queued since its last batch, so the reference changes only between batches.
"""

from __future__ import annotations

import threading
from typing import Any, Callable

from piezoworm_ros.core.errors import BackendError


class CommandQueue:
    """Commands ``fn(t_batch)`` for the loop thread of the axis loop ``name``."""

    def __init__(self, name: str, on_submit: Callable[[], None] | None = None) -> None:
        self.name = name
        self._on_submit = on_submit     # e.g. wakes the loop thread
        self._lock = threading.Lock()
        self._commands: list[tuple[Callable[[float], Any], threading.Event, list]] = []

    @property
    def pending(self) -> bool:
        """Whether commands wait (read without the lock: a late one waits a batch)."""
        return bool(self._commands)

    def submit(self, fn: Callable[[float], Any], timeout: float = 2.0) -> Any:
        """Queue ``fn``, wait until the loop thread ran it; return its result or raise."""
        done = threading.Event()
        box: list = []
        with self._lock:
            self._commands.append((fn, done, box))
        if self._on_submit is not None:
            self._on_submit()
        if not done.wait(timeout):
            raise BackendError(f'axis loop {self.name} did not answer within {timeout:g} s')
        if box and isinstance(box[0], BaseException):
            raise box[0]
        return box[0] if box else None

    def run(self, t: float) -> None:
        """Run the waiting commands at loop time ``t`` (loop thread)."""
        with self._lock:
            commands, self._commands = self._commands, []
        for fn, done, box in commands:
            try:
                box.append(fn(t))
            except BaseException as exc:   # handed to the caller
                box.append(exc)
            done.set()

    def close(self, error: BaseException) -> None:
        """Answer every waiting caller with ``error`` (the loop thread ends)."""
        with self._lock:
            commands, self._commands = self._commands, []
        for _, done, box in commands:
            box.append(error)
            done.set()
