"""
The one connection between the stage's Bluesky devices and the stage: a :class:`StageLink`.

The link wraps a :class:`~piezoworm_ros.lab.client.StageClient` (blocking calls, callbacks on
the client's own executor thread) for devices that live on the RunEngine's asyncio loop:

- every blocking client call runs in a thread of its own and ends as an asyncio future on
  the loop (``loop.call_soon_threadsafe``), so a ROS wait never blocks the event loop;
- the axes' ``~/state`` arrive raw on the client's node; the newest of each axis is handed
  to the loop at most once per loop turn (coalesced: at 100 Hz per axis the loop sees the
  latest, not a backlog) and passed to the devices' listeners as read by
  :func:`piezoworm_ros.ros.cdr.read_axis_state`;
- the axes' ``~/samples`` (every 10 kHz control sample) are kept, raw, while a recording is
  on (:meth:`StageLink.start_recording`), for the profile flyer;
- the moves of both axes go through one queue (:meth:`StageLink.move`): the sets issued in
  one plan step (``bps.mv(x, a, y, b)``, the first point of a grid scan) become one
  ``/stage/move_to`` goal, an axis not named is held at its setpoint, and a move waits for
  the one before it instead of preempting it.

Close the link (:meth:`StageLink.close`) before the loop ends: it detaches from the loop,
then closes the client if the link made it.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
import math
import threading
from types import SimpleNamespace
from typing import Any, Callable, Mapping

from piezoworm_interfaces.msg import AxisSamples, AxisState
from piezoworm_ros.core.threads import start_thread
from piezoworm_ros.lab.client import Job, Result, StageClient, StageClientError
from piezoworm_ros.ros.cdr import read_axis_samples, read_axis_state
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

__all__ = ['StageLink', 'StageMoveStopped']

#: s a move request waits for the other sets of the same plan step before it is sent: the
#: RunEngine hands a step's ``set`` messages over within microseconds of each other
COALESCE = 0.002
#: s allowed for the stage's ``~/stop`` to answer
STOP_TIMEOUT = 10.0


class StageMoveStopped(RuntimeError):
    """A move was ended by ``stop(success=False)`` (or a newer set of the same axis)."""


@dataclass
class _Request:
    targets: dict[str, float]
    velocity: float
    future: asyncio.Future
    what: str = field(default='')


def _settle(future: asyncio.Future, value: Any = None,
            error: BaseException | None = None) -> None:
    """Give ``future`` its value or error unless it has one already (or was cancelled)."""
    if future.done():
        return
    if error is not None:
        future.set_exception(error)
    else:
        future.set_result(value)


class StageLink:
    """
    The devices' shared connection to the stage (see the module docstring).

    Parameters
    ----------
    client : StageClient, optional
        The client to use (left open by :meth:`close`); by default the link makes one (with
        ``timeout`` and ``client_kwargs``) and closes it in :meth:`close`.
    timeout : float
        s, the client's timeout when the link makes it; also the bound of :meth:`attach`.
    **client_kwargs
        More arguments of :class:`StageClient` (``stage``, ``axes``, ``node_name``).

    """

    def __init__(self, client: StageClient | None = None, timeout: float = 30.0,
                 **client_kwargs: Any) -> None:
        self._owns_client = client is None
        self.client = (StageClient(timeout=timeout, **client_kwargs) if client is None
                       else client)
        self.axes: tuple[str, ...] = tuple(self.client.axes)
        if len(self.axes) != 2:
            raise StageClientError(f'the stage devices need two axes, got {self.axes}')
        self.timeout = float(timeout)
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._latest: dict[str, bytes] = {}
        self._flush_pending = False
        self._listeners: list[Callable[[str, SimpleNamespace], None]] = []
        self._subscribed = False
        self._attaching: asyncio.Task | None = None
        self._recording: dict[str, list[bytes]] | None = None
        self._closed = False
        # move queue: touched on the loop only
        self._queue: list[_Request] = []
        self._moving: list[_Request] = []
        self._job: Job | None = None
        self._worker: asyncio.Task | None = None
        self._stops = 0   # stop() calls so far: a goal sent across one is canceled
        #: ``/stage/move_to`` goals sent so far, and the result of the last that succeeded
        self.goals_sent = 0
        self.last_result: Result | None = None

    # ------------------------------------------------------------------ life cycle

    async def attach(self, timeout: float | None = None) -> None:
        """
        Bind the link to the running loop, subscribe to the axes and wait for the stage.

        Idempotent on one loop. Raises :class:`StageClientError` if the stage is not ready
        (holding, its actions up) or the axes send no state within ``timeout`` s.
        """
        if self._closed:
            raise StageClientError('the stage link is closed')
        loop = asyncio.get_running_loop()
        with self._lock:
            if self._loop is not None and self._loop is not loop:
                raise StageClientError('the stage link is attached to another event loop')
            self._loop = loop
        # the devices of one stage connect in parallel: one attachment serves them all
        if self._attaching is None or (self._attaching.done()
                                       and self._attaching.exception() is not None):
            self._attaching = loop.create_task(self._attach(loop, timeout))
        await asyncio.shield(self._attaching)

    async def _attach(self, loop: asyncio.AbstractEventLoop, timeout: float | None) -> None:
        timeout = self.timeout if timeout is None else float(timeout)
        if not self._subscribed:
            self._subscribe()
        await self.call(self.client.wait_ready, timeout)
        deadline = loop.time() + timeout
        while any(a not in self._latest for a in self.axes):
            if loop.time() > deadline:
                missing = [f'/{a}/state' for a in self.axes if a not in self._latest]
                raise StageClientError(f'no {", ".join(missing)} within {timeout:g} s')
            await asyncio.sleep(0.01)
        self._flush()

    def _subscribe(self) -> None:
        node = self.client.node
        # states: only the newest matters; samples: every one, as the axes publish them
        latest = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT,
                            history=HistoryPolicy.KEEP_LAST)
        every = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE,
                           history=HistoryPolicy.KEEP_LAST)
        for a in self.axes:
            node.create_subscription(AxisState, f'/{a}/state',
                                     lambda data, a=a: self._on_state(a, data), latest,
                                     raw=True)
            node.create_subscription(AxisSamples, f'/{a}/samples',
                                     lambda data, a=a: self._on_samples(a, data), every,
                                     raw=True)
        self._subscribed = True

    def close(self) -> None:
        """
        Detach from the loop, fail the moves still waiting, close the client if it is ours.

        Idempotent. The stage is not stopped: a move already sent ends as the stage decides.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            loop, self._loop = self._loop, None
        if loop is not None and not loop.is_closed():
            error = StageClientError('the stage link was closed')

            def fail_all() -> None:
                for request in self._queue + self._moving:
                    _settle(request.future, error=error)
                self._queue, self._moving = [], []
            try:
                loop.call_soon_threadsafe(fail_all)
            except RuntimeError:   # the loop closed meanwhile
                pass
        if self._owns_client:
            self.client.close()

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has run."""
        return self._closed

    # ------------------------------------------------------------------ the thread bridge

    def call(self, fn: Callable[..., Any], *args: Any) -> asyncio.Future:
        """
        Run the blocking ``fn(*args)`` in a thread; a future of its value on the running loop.

        The future fails with the call's exception. Awaiting it never blocks the loop;
        cancelling it leaves the call to finish in its thread.
        """
        loop = asyncio.get_running_loop()
        future = loop.create_future()

        def run() -> None:
            value, error = None, None
            try:
                value = fn(*args)
            except BaseException as exc:   # handed to the loop, raised there
                error = exc
            try:
                loop.call_soon_threadsafe(_settle, future, value, error)
            except RuntimeError:   # the loop is closed: nobody waits any more
                pass
        start_thread(run, name='piezoworm_bluesky_call')
        return future

    # ------------------------------------------------------------------ axis states

    def add_listener(self, listener: Callable[[str, SimpleNamespace], None]) -> None:
        """Call ``listener(axis, state)`` on the loop with each new state of an axis."""
        self._listeners.append(listener)

    def _on_state(self, axis: str, data: bytes) -> None:
        # the client's executor thread: keep the newest, wake the loop once
        with self._lock:
            self._latest[axis] = bytes(data)
            loop = self._loop
            wake = loop is not None and not self._flush_pending
            if wake:
                self._flush_pending = True
        if wake:
            try:
                loop.call_soon_threadsafe(self._flush)
            except RuntimeError:   # the loop is closed
                pass

    def _flush(self) -> None:
        with self._lock:
            self._flush_pending = False
            latest = dict(self._latest)
        for axis, data in latest.items():
            try:
                state = read_axis_state(data)
            except ValueError:   # a malformed message: the next one will do
                continue
            for listener in self._listeners:
                listener(axis, state)

    def state(self, axis: str) -> SimpleNamespace:
        """Return the newest ``~/state`` of ``axis`` (read_axis_state's namespace)."""
        with self._lock:
            data = self._latest.get(axis)
        if data is None:
            raise StageClientError(f'no /{axis}/state received yet')
        return read_axis_state(data)

    # ------------------------------------------------------------------ samples

    def _on_samples(self, axis: str, data: bytes) -> None:
        with self._lock:
            if self._recording is not None:
                self._recording[axis].append(bytes(data))

    def start_recording(self) -> None:
        """Keep every ``~/samples`` message of the axes from now on (until the stop)."""
        with self._lock:
            self._recording = {a: [] for a in self.axes}

    def stop_recording(self) -> dict[str, list[bytes]]:
        """End the recording; the raw messages kept, per axis, in arrival order."""
        with self._lock:
            recorded, self._recording = self._recording, None
        return recorded or {a: [] for a in self.axes}

    def recorded_until(self) -> float:
        """
        Return the ROS time (s) up to which every axis' samples have been recorded.

        The newest sample's time (the message's header stamp) of the axis that lags; -inf
        before every axis has sent one.
        """
        with self._lock:
            newest = [msgs[-1] if msgs else None
                      for msgs in (self._recording or {}).values()]
        if not newest or any(m is None for m in newest):
            return -math.inf
        stamps = [read_axis_samples(m, arrays=False).header.stamp for m in newest]
        return min(s.sec + 1e-9 * s.nanosec for s in stamps)

    # ------------------------------------------------------------------ moves

    def setpoint(self, axis: str) -> float:
        """Return the setpoint of ``axis`` in its newest state (m)."""
        return float(self.state(axis).setpoint)

    async def move(self, targets: Mapping[str, float], velocity: float = 0.0) -> Result:
        """
        Move the named axes to ``targets`` (axis name -> m) with one ``/stage/move_to``.

        Requests made within :data:`COALESCE` of each other go out as one goal; an axis
        named by none is held at its setpoint. ``velocity`` m/s (0: the stage's limits; the
        lowest non-zero one of a goal's requests counts). Returns the stage's result; raises
        :class:`StageClientError` with the stage's reason if the move was refused or
        failed, :class:`StageMoveStopped` if :meth:`stop` (not successful) ended it.
        """
        if self._closed or self._loop is None:
            raise StageClientError('the stage link is not attached (connect the device)')
        unknown = set(targets) - set(self.axes)
        if unknown:
            raise StageClientError(f'no axis {sorted(unknown)} (axes: {self.axes})')
        loop = asyncio.get_running_loop()
        request = _Request({a: float(v) for a, v in targets.items()}, float(velocity),
                           loop.create_future(),
                           ', '.join(f'{a}={v:g}' for a, v in targets.items()))
        self._queue.append(request)
        if self._worker is None or self._worker.done():
            self._worker = loop.create_task(self._run_moves())
        return await request.future

    async def _run_moves(self) -> None:
        while self._queue:
            await asyncio.sleep(COALESCE)
            batch, self._queue = self._queue, []
            targets: dict[str, float] = {}
            owner: dict[str, _Request] = {}
            for request in batch:
                for a, v in request.targets.items():
                    older = owner.get(a)
                    if older is not None and older is not request:
                        _settle(older.future, error=StageMoveStopped(
                            f'move of {a} to {older.targets[a]:g} m superseded by a newer '
                            f'one to {v:g} m'))
                    owner[a] = request
                    targets[a] = v
            live = [r for r in batch if not r.future.done()]
            if not live:
                continue
            velocities = [r.velocity for r in live if r.velocity > 0.0]
            try:
                goal = [targets[a] if a in targets else self.setpoint(a) for a in self.axes]
            except StageClientError as exc:
                for request in live:
                    _settle(request.future, error=exc)
                continue
            self._moving = live
            stops = self._stops
            try:
                self.goals_sent += 1
                job = await self.call(self.client.move_to_async, goal[0], goal[1],
                                      min(velocities) if velocities else 0.0)
                self._job = job
                if self._stops != stops:
                    # stopped while the goal was on its way: the stop may have come first
                    await self.call(job.cancel, STOP_TIMEOUT)
                    continue
                result = await self.call(job.result)
            except Exception as exc:   # the stage's reason, or no answer
                for request in live:
                    _settle(request.future, error=exc)
            else:
                self.last_result = result
                for request in live:
                    _settle(request.future, result)
            finally:
                self._job = None
                self._moving = []

    async def stop(self, success: bool = True) -> bool:
        """
        Stop the link's moves: the queued ones are dropped, the running one by ``/stage/stop``.

        Their requests end at once: successfully with ``success``, else with
        :class:`StageMoveStopped`. Returns whether there was a move to stop (without one,
        the stage is left alone: the RunEngine stops every device it moved at the end of
        every plan, and that must not end another client's job).
        """
        self._stops += 1
        requests = self._queue + self._moving
        self._queue = []
        active = bool(self._moving) or self._job is not None
        self._moving = []
        for request in requests:
            if success:
                _settle(request.future, None)
            else:
                _settle(request.future, error=StageMoveStopped(
                    f'move ({request.what}) stopped'))
        if active:
            await self.call(self.client.stop, STOP_TIMEOUT)
        return bool(requests) or active
