"""The device's end of the UDP link, with the injected link faults (both directions)."""

from __future__ import annotations

import collections
from dataclasses import dataclass, fields
import random
import select
import socket
import time
from typing import Callable

from piezoworm_ros.core.errors import ParameterError

BIND_ADDRESS = '127.0.0.1'
#: Datagrams taken in one pass of the device loop at most (the rest wait for the next pass)
MAX_FRAMES_PER_PASS = 32


@dataclass
class LinkFaults:
    """Per-frame fault rates (0-1) and the added device -> host delay (s)."""

    drop: float = 0.0
    corrupt: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    delay: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = float(getattr(self, f.name))
            high = 1.0 if f.name != 'delay' else 10.0
            if not 0.0 <= value <= high:
                raise ParameterError(f'{f.name} must be in [0, {high:g}], got {value!r}')
            setattr(self, f.name, value)


class DeviceSocket:
    """
    The device's UDP socket on 127.0.0.1, passing every frame through :attr:`faults`.

    Parameters
    ----------
    port : int
        UDP port (0: any free port; :attr:`port` names the one bound).
    faults : LinkFaults
        The fault rates; may be replaced at run time.
    rng : random.Random
        Draws of the faults; the device's own generator, so that a seed fixes the faults
        and the session tokens together.
    clock : callable
        Monotonic time, s (the delays and the silence run on it).

    """

    def __init__(self, port: int, faults: LinkFaults, rng: random.Random,
                 clock: Callable[[], float]) -> None:
        self.faults = faults
        self._rng = rng
        self._clock = clock
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind((BIND_ADDRESS, port))
        self.sock.setblocking(False)
        self.port: int = self.sock.getsockname()[1]
        self._delayed: collections.deque = collections.deque()
        self._held: tuple | None = None
        self._silent_until = 0.0
        self._deaf_until = 0.0
        self._busy_until = 0.0

    def busy(self, now: float, duration: float) -> None:
        """Read no frame for ``duration`` s from ``now``: they queue in the socket (0 ends it)."""
        self._busy_until = now + duration

    def silence(self, now: float, duration: float) -> None:
        """Send nothing for ``duration`` s from ``now`` (0 ends a silence)."""
        self._silent_until = now + duration

    def cut(self, now: float, duration: float) -> None:
        """Lose every frame both ways for ``duration`` s from ``now`` (a pulled cable)."""
        self._silent_until = self._deaf_until = now + duration

    def receive(self, timeout: float, handle: Callable[[bytes, tuple], None]) -> bool:
        """
        Wait up to ``timeout`` s for datagrams and pass each that survives the faults on.

        ``handle(data, address)`` runs for one datagram before the next is read, so that its
        replies draw their faults in the order the frames came. At most
        :data:`MAX_FRAMES_PER_PASS` are taken in one call: a flood of frames delays the
        device's ticks by one pass, never stops them. Returns whether any came.
        """
        if self._busy_until and self._clock() < self._busy_until:
            if timeout > 0.0:
                time.sleep(timeout)
            return False
        if timeout > 0.0:
            ready, _, _ = select.select([self.sock], [], [], timeout)
            if not ready:
                return False
        got = False
        for _ in range(MAX_FRAMES_PER_PASS):
            try:
                data, address = self.sock.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                return got
            got = True
            f = self.faults
            if self._deaf_until and self._clock() < self._deaf_until:
                continue
            if f.drop and self._rng.random() < f.drop:
                continue
            if f.corrupt and self._rng.random() < f.corrupt:
                data = _corrupted(data, self._rng)
            handle(data, address)
        return got

    def transmit(self, data: bytes, address: tuple | None) -> None:
        """Send through the injected link faults (device -> host); no address: nowhere."""
        if address is None:
            return
        f = self.faults
        now = self._clock()
        if now < self._silent_until:
            return
        if f.drop and self._rng.random() < f.drop:
            return
        if f.corrupt and self._rng.random() < f.corrupt:
            data = _corrupted(data, self._rng)
        copies = 2 if f.duplicate and self._rng.random() < f.duplicate else 1
        if f.reorder and self._held is None and self._rng.random() < f.reorder:
            self._held = (data, address)        # sent after the next frame
            return
        for _ in range(copies):
            if f.delay:
                self._delayed.append((now + f.delay, data, address))
            else:
                self._sendto(data, address)
        if self._held is not None:
            held, self._held = self._held, None
            self._sendto(*held)

    def flush_delayed(self, now: float) -> None:
        """Send the delayed frames that are due at ``now``."""
        while self._delayed and self._delayed[0][0] <= now:
            _, data, address = self._delayed.popleft()
            self._sendto(data, address)

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()

    def _sendto(self, data: bytes, address: tuple) -> None:
        try:
            self.sock.sendto(data, address)
        except OSError:
            pass    # the host's port is gone (it was killed): the watchdog handles it


def _corrupted(data: bytes, rng: random.Random) -> bytes:
    """Return ``data`` with one random bit flipped."""
    buf = bytearray(data)
    i = rng.randrange(len(buf))
    buf[i] ^= 1 << rng.randrange(8)
    return bytes(buf)
