"""The emulator as a child process, for tests, benchmarks and the demo: start, command, watch."""

from __future__ import annotations

import collections
import json
import subprocess
import sys
import threading
import time
from typing import Any, Callable

from piezoworm_ros.core.threads import start_thread


def wait_until(predicate: Callable[[], Any], timeout: float, poll: float = 0.002) -> Any:
    """
    Poll ``predicate`` until it returns a true value or ``timeout`` s passed.

    Returns that value, or the (false) value of a last look after the timeout. For scripts
    and tests that watch an emulator and the host side together.
    """
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll)
    return predicate()


class EmulatorProcess:
    """
    ``piezoworm_device_emulator`` as a child process, for tests, benchmarks and the demo.

    Starts it with ``args`` (``--port 0`` unless a port is given), waits for the
    ``started`` event and collects every event line in :attr:`events` from a thread.

    Parameters
    ----------
    args : list of str
        Command-line options of the emulator.
    executable : str, optional
        The program to run; default: :mod:`.cli` under the current interpreter.
    start_timeout : float
        s to wait for the ``started`` event.

    """

    def __init__(self, args: list[str] | None = None, executable: str | None = None,
                 start_timeout: float = 60.0) -> None:
        args = list(args or [])
        if '--port' not in args:
            args += ['--port', '0']
        cmd = [executable] if executable else [sys.executable, '-u', '-m',
                                               'piezoworm_ros.emulator.cli']
        self.events: list[dict] = []
        self._cond = threading.Condition()
        self.proc = subprocess.Popen(cmd + args, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, bufsize=1)
        self._reader = start_thread(self._read)
        # stderr drained as well: a full pipe would block the emulator on its next write
        self._stderr_tail: collections.deque[str] = collections.deque(maxlen=40)
        self._stderr_reader = start_thread(self._read_stderr)
        started = self.wait_for('started', timeout=start_timeout)
        if started is None:
            self.kill()
            self._stderr_reader.join(1.0)
            raise RuntimeError(f'emulator did not start: {self.stderr_tail()}')
        self.port: int = started['port']

    def _read_stderr(self) -> None:
        for line in self.proc.stderr:
            self._stderr_tail.append(line)

    def stderr_tail(self) -> str:
        """Return the emulator's last lines on stderr."""
        return ''.join(self._stderr_tail)[-2000:]

    def describe(self) -> str:
        """Describe the emulator for error messages: running or exit status, events, stderr."""
        status = self.proc.poll()
        with self._cond:
            last = self.events[-5:]
        return (f'emulator {"running" if status is None else f"exited with {status}"}; '
                f'last events {last}; stderr {self.stderr_tail()!r}')

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                record = json.loads(line)
            except ValueError:
                continue
            with self._cond:
                self.events.append(record)
                self._cond.notify_all()

    def command(self, line: str) -> None:
        """Send one run-time command, such as ``'stall 50'`` or ``'report'``."""
        self.proc.stdin.write(line.rstrip('\n') + '\n')
        self.proc.stdin.flush()

    def wait_for(self, event: str, timeout: float = 5.0, after: int = 0,
                 **match) -> dict | None:
        """Wait for the first event ``event`` (with the ``match`` values) at index >= ``after``."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for record in self.events[after:]:
                    if record.get('event') == event and all(
                            record.get(k) == v for k, v in match.items()):
                        return record
                remaining = deadline - time.monotonic()
                if remaining <= 0 or (self.proc.poll() is not None and
                                      not self._reader.is_alive()):
                    return None
                self._cond.wait(remaining)

    def report(self, channel: str, timeout: float = 5.0) -> dict | None:
        """Return the channel's ``state`` event after a ``report`` command."""
        mark = len(self.events)
        self.command('report')
        return self.wait_for('state', timeout, after=mark, channel=channel)

    def stop(self, timeout: float = 5.0) -> int:
        """``quit``, then wait; SIGKILL if it does not exit. Returns the exit status."""
        if self.proc.poll() is None:
            try:
                self.command('quit')
                return self.proc.wait(timeout)
            except Exception:
                self.proc.kill()
        return self.proc.wait(timeout)

    def kill(self) -> None:
        """SIGKILL (a power cut, as the host sees it)."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(5.0)

    def __enter__(self) -> 'EmulatorProcess':
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
