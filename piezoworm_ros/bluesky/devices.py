"""
ophyd-async devices of the stage: one per axis, the XY stage, the profile flyer.

:class:`StageAxis` is motor-like (``Movable``, ``Stoppable``, ``Locatable``, readable):
``set(x)`` moves that axis with ``/stage/move_to`` (the other axis held), its status
completes on arrival and fails with the stage's reason; its signals come from the axis'
``~/state`` (readback, setpoint, error, engaged clamp, mode; each reading stamped with the
state's own time), ``velocity`` (m/s, 0: the stage's limit) is a configuration signal.
:class:`Stage` holds both axes (``stage.x``, ``stage.y``) and moves them together
(``stage.set((x, y))``). :class:`ProfileFlyer` flies a timed XY profile with
``/stage/follow_profile`` and hands every 10 kHz control sample of both axes to the
RunEngine as event pages, with the stage's eq. 11 figures in a stream of their own.

Every device of one stage shares one :class:`~piezoworm_ros.bluesky.link.StageLink`; the
devices connect (``init_devices``, ``device.connect()``) on the RunEngine's loop.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Sequence
import math
from typing import Any

from bluesky.protocols import (EventPageCollectable, Flyable, Locatable, Location,
                               Preparable, Reading, Stageable, Stoppable, Subscribable)
from event_model import DataKey, PartialEventPage
import numpy as np
from ophyd_async.core import (AsyncStatus, CalculatableTimeout, CALCULATE_TIMEOUT, Callback,
                              Device, DeviceConnector, observe_value, SignalR, soft_signal_rw,
                              SoftSignalBackend, StandardReadable, WatchableAsyncStatus,
                              WatcherUpdate)
from ophyd_async.core import StandardReadableFormat as Format
from piezoworm_interfaces.msg import AxisState
from piezoworm_ros.bluesky.link import StageLink, StageMoveStopped, STOP_TIMEOUT
from piezoworm_ros.bluesky.samples import SampleGrid, samples_on_grid
from piezoworm_ros.lab.client import (mode_name, Result, StageClient, StageClientError,
                                      trajectory_from_arrays)
from piezoworm_ros.ros.stamps import now_ns, now_s, seconds
from std_msgs.msg import Header
from trajectory_msgs.msg import JointTrajectory

__all__ = ['ProfileFlyer', 'Stage', 'StageAxis']

#: s between the kickoff and the profile's time 0 (its goal's stamp) when the profile has no
#: stamp of its own: the stage aborts a profile it cannot start by its stamp, and on a loaded
#: machine its stop, hold and planning took more than the 0.5 s once thought enough
START_LEAD = 1.0
#: s after the profile's result the flyer waits for the axes' last samples to arrive
SAMPLES_WAIT = 2.0
#: consecutive samples per event (row) of the collected samples: 10 ms at 10 kHz (an event
#: per sample would cost the RunEngine's document validation seconds per second of profile)
ROW_SAMPLES = 100
#: events per event page of the collected samples
PAGE_ROWS = 1000


class _StampedBackend(SoftSignalBackend):
    """A soft signal backend whose readings carry the time the stage measured them at."""

    def __init__(self, datatype: type, initial: Any, units: str | None = None,
                 source: str = '') -> None:
        super().__init__(datatype, initial, units)
        self._source = source

    def source(self, name: str, read: bool) -> str:
        """Name the ROS topic the values come from (the data key's ``source``)."""
        return self._source or super().source(name, read)

    def set_stamped(self, value: Any, timestamp: float) -> None:
        """Set the value with its own ``timestamp`` (s since the epoch, ROS time)."""
        self.reading = Reading(value=self.converter.write_value(value), timestamp=timestamp,
                               alarm_severity=0)
        if self.callback:
            self.callback(self.reading)


def _state_signal(datatype: type, initial: Any, source: str,
                  units: str | None = None) -> tuple[SignalR, _StampedBackend]:
    backend = _StampedBackend(datatype, initial, units, source)
    return SignalR(backend=backend), backend


class _LinkConnector(DeviceConnector):
    """Connects a device by attaching its :class:`StageLink` to the running loop first."""

    def __init__(self, link: StageLink) -> None:
        self._link = link

    async def connect_real(self, device: Device, timeout: float,
                           force_reconnect: bool) -> None:
        await self._link.attach(timeout)
        await super().connect_real(device, timeout, force_reconnect)


def _as_link(link: StageLink | StageClient | None) -> StageLink:
    if isinstance(link, StageLink):
        return link
    return StageLink(link)


def _stamp_seconds(stamp: Any) -> float:
    return stamp.sec + 1e-9 * stamp.nanosec


class StageAxis(StandardReadable, Locatable[float], Stoppable,
                Subscribable[float]):
    """
    One axis of the stage as a motor (see the module docstring).

    Parameters
    ----------
    link : StageLink
        The stage's link (shared by its devices).
    axis : str
        The axis' name (its node: ``/<axis>/state``).
    name : str
        The device's name (its readback's data key).

    """

    def __init__(self, link: StageLink, axis: str, name: str = '') -> None:
        self._link = link
        self.axis = axis
        source = f'ros:/{axis}/state'
        with self.add_children_as_readables(Format.HINTED_SIGNAL):
            self.readback, self._readback = _state_signal(float, 0.0, f'{source}.position',
                                                          'm')
        with self.add_children_as_readables(Format.UNCACHED_SIGNAL):
            self.setpoint, self._setpoint = _state_signal(float, 0.0, f'{source}.setpoint',
                                                          'm')
            self.error, self._error = _state_signal(float, 0.0, f'{source}.error', 'm')
            self.engaged_clamp, self._engaged_clamp = _state_signal(
                int, 0, f'{source}.engaged_clamp')
            self.mode, self._mode = _state_signal(str, '', f'{source}.mode')
        with self.add_children_as_readables(Format.CONFIG_SIGNAL):
            self.velocity = soft_signal_rw(float, 0.0, units='m/s')
        super().__init__(name=name, connector=_LinkConnector(link))
        link.add_listener(self._on_state)

    def set_name(self, name: str, *, child_name_separator: str | None = None) -> None:
        """Name the device; its readback takes the device's own name (as a motor's does)."""
        super().set_name(name, child_name_separator=child_name_separator)
        self.readback.set_name(name)

    def _on_state(self, axis: str, state: Any) -> None:
        if axis != self.axis:
            return
        stamp = _stamp_seconds(state.header.stamp)
        self._readback.set_stamped(state.position, stamp)
        self._setpoint.set_stamped(state.setpoint, stamp)
        self._error.set_stamped(state.error, stamp)
        self._engaged_clamp.set_stamped(state.engaged_clamp, stamp)
        self._mode.set_stamped(mode_name(AxisState, state.mode), stamp)

    @WatchableAsyncStatus.wrap
    async def set(self, value: float,  # noqa: A003 (the Movable protocol's name)
                  timeout: CalculatableTimeout = CALCULATE_TIMEOUT,
                  ) -> AsyncIterator[WatcherUpdate]:
        """
        Move the axis to ``value`` m (the other axis held); done on arrival.

        Fails with the stage's reason (a target outside travel, not finite, ...). The
        client's timeout bounds the wait for the stage's answer; ``timeout`` is accepted
        for the protocol and not used.
        """
        target = float(value)
        velocity, initial = await asyncio.gather(self.velocity.get_value(),
                                                 self.readback.get_value())
        async with AsyncStatus(self._link.move({self.axis: target}, velocity)) as moving:
            async for current in observe_value(self.readback, done_status=moving):
                yield WatcherUpdate(current=current, initial=initial, target=target,
                                    name=self.name, unit='m')
        await moving   # its exception, if the move failed after the last update

    async def stop(self, success: bool = True) -> None:
        """Stop the stage's move of this link (``/stage/stop``) if there is one."""
        await self._link.stop(success)

    async def locate(self) -> Location[float]:
        """Return the setpoint and the readback (m) of the newest state."""
        setpoint, readback = await asyncio.gather(self.setpoint.get_value(),
                                                  self.readback.get_value())
        return Location(setpoint=setpoint, readback=readback)

    def subscribe_reading(self, function: Callback[dict[str, Reading[float]]]) -> None:
        """Subscribe to the readback's readings."""
        self.readback.subscribe_reading(function)

    subscribe = subscribe_reading

    def clear_sub(self, function: Callback[dict[str, Reading[float]]]) -> None:
        """Remove a subscription."""
        self.readback.clear_sub(function)


class Stage(StandardReadable, Locatable[tuple[float, float]], Stoppable):
    """
    The XY stage: its axes ``x`` and ``y`` (:class:`StageAxis`) and their coordinated move.

    Parameters
    ----------
    link : StageLink or StageClient, optional
        The link to share, or a client to make one of; by default a new client (closed by
        :meth:`close`).
    name : str
        The device's name.

    """

    def __init__(self, link: StageLink | StageClient | None = None, name: str = '') -> None:
        self.link = _as_link(link)
        first, second = self.link.axes
        with self.add_children_as_readables():
            self.x = StageAxis(self.link, first)
            self.y = StageAxis(self.link, second)
        super().__init__(name=name, connector=_LinkConnector(self.link))

    @AsyncStatus.wrap
    async def set(self, value: Sequence[float]) -> None:  # noqa: A003 (Movable's name)
        """Move both axes to ``value`` = (x, y) m, starting and arriving together."""
        try:
            x, y = (float(v) for v in value)
        except (TypeError, ValueError):
            raise StageClientError(f'a stage position is (x, y) in m, got {value!r}') from None
        velocities = [v for v in await asyncio.gather(self.x.velocity.get_value(),
                                                      self.y.velocity.get_value()) if v > 0]
        await self.link.move({self.x.axis: x, self.y.axis: y},
                             min(velocities) if velocities else 0.0)

    async def stop(self, success: bool = True) -> None:
        """Stop the stage's move of this link (``/stage/stop``) if there is one."""
        await self.link.stop(success)

    async def locate(self) -> Location[tuple[float, float]]:
        """Return the setpoints and the readbacks (x, y) m."""
        x, y = await asyncio.gather(self.x.locate(), self.y.locate())
        return Location(setpoint=(x['setpoint'], y['setpoint']),
                        readback=(x['readback'], y['readback']))

    def close(self) -> None:
        """Close the link (and its client if the link made it)."""
        self.link.close()


class ProfileFlyer(Device, Preparable, Flyable, EventPageCollectable, Stageable, Stoppable):
    """
    Fly a timed XY profile and collect every control sample of both axes.

    ``prepare(profile)`` takes the forms :meth:`StageClient.follow` accepts (a
    ``JointTrajectory``, arrays ``(t, x, y)``, an (N, 3) array; s from the start, m absolute)
    and moves to its first point; ``kickoff()`` sends it as a ``/stage/follow_profile`` goal
    stamped :data:`START_LEAD` s ahead (a trajectory stamped already keeps its stamp), done
    once the stage accepted it; ``complete()`` is done with the stage's result.
    ``collect_pages()`` then gives two streams: ``<name>-samples``, the profile's window
    (time 0 to the end, on the axes' 10 kHz grid) in events of :data:`ROW_SAMPLES`
    consecutive samples (sample ``i`` of an event at its timestamp + ``i`` sample periods)
    with each axis' position, setpoint, error and engaged clamp (NaN where an axis sent
    none, and past the window's end) and eq. 11 (``tracking_error``);
    ``<name>-result``, one row: the stage's ``rms_error``, ``max_error``, ``duration``,
    ``samples``, the window's ``start_time`` and ``sample_period`` and the samples collected
    per axis. A refused or failed profile fails the status with the stage's reason.

    Parameters
    ----------
    link : StageLink or Stage
        The stage's link (or its :class:`Stage`, for its link).
    name : str
        The device's name (the streams' and data keys' prefix).
    start_lead : float
        s between the kickoff and the profile's time 0.

    """

    def __init__(self, link: StageLink | Stage, name: str = '',
                 start_lead: float = START_LEAD) -> None:
        self._link = link.link if isinstance(link, Stage) else link
        self.start_lead = float(start_lead)
        self._profile: JointTrajectory | None = None
        self._job = None
        self._window: tuple[float, float] | None = None   # (start, duration) s
        self._grid: SampleGrid | None = None
        self._stopped: bool | None = None   # stop(success) ended the running profile
        self.result: Result | None = None
        super().__init__(name=name, connector=_LinkConnector(self._link))

    # ------------------------------------------------------------------ the profile

    def _trajectory(self, profile: Any) -> JointTrajectory:
        axes = self._link.axes
        if isinstance(profile, JointTrajectory):
            return profile
        if isinstance(profile, np.ndarray) and profile.ndim == 2 and profile.shape[1] == 3:
            return trajectory_from_arrays(profile[:, 0], profile[:, 1], profile[:, 2], axes)
        try:
            t, x, y = profile
        except (TypeError, ValueError):
            raise StageClientError('a profile is a JointTrajectory, a tuple of arrays '
                                   '(t, x, y) or an (N, 3) array') from None
        return trajectory_from_arrays(t, x, y, axes)

    @AsyncStatus.wrap
    async def prepare(self, value: Any) -> None:
        """Take the profile ``value`` and move to its first point."""
        self._profile, self._job, self._grid, self.result = None, None, None, None
        msg = self._trajectory(value)
        if len(msg.points) < 2:
            raise StageClientError(f'a profile needs at least 2 points, got {len(msg.points)}')
        first = dict(zip(msg.joint_names, msg.points[0].positions))
        if set(first) != set(self._link.axes):
            raise StageClientError(f"the profile's joints {list(msg.joint_names)} are not "
                                   f'the axes {list(self._link.axes)}')
        await self._link.move(first)
        self._profile = msg

    @AsyncStatus.wrap
    async def kickoff(self) -> None:
        """Send the prepared profile; done once the stage has accepted it."""
        if self._profile is None:
            raise StageClientError(f'{self.name}: prepare() a profile before kickoff()')
        msg = self._profile
        if msg.header.stamp.sec == 0 and msg.header.stamp.nanosec == 0:
            now = now_ns(self._link.client.node)
            # a whole millisecond: on the axes' sample grid, whatever its phase within it
            start = (now + int(self.start_lead * 1e9)) // 1_000_000 * 1_000_000
            msg = JointTrajectory(header=Header(frame_id=msg.header.frame_id),
                                  joint_names=list(msg.joint_names), points=msg.points)
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(start, 1_000_000_000)
        start = _stamp_seconds(msg.header.stamp) + seconds(msg.points[0].time_from_start)
        duration = seconds(msg.points[-1].time_from_start) - seconds(
            msg.points[0].time_from_start)
        self._window = (start, duration)
        self._stopped = None
        self._link.start_recording()
        try:
            job = await self._link.call(self._link.client.follow_async, msg)
            await self._link.call(job.wait_accepted)
        except BaseException:
            self._link.stop_recording()
            raise
        self._job = job

    @AsyncStatus.wrap
    async def complete(self) -> None:
        """
        Wait for the profile's end; fails with the stage's reason if it failed.

        A profile canceled by :meth:`stop` (``success`` True, as the RunEngine's cleanup
        asks) completes without error and without data; with ``success`` False it fails.
        """
        if self._job is None or self._window is None:
            raise StageClientError(f'{self.name}: kickoff() before complete()')
        job, (start, duration) = self._job, self._window
        try:
            self.result = await self._link.call(job.result)
            loop = asyncio.get_running_loop()
            deadline = loop.time() + SAMPLES_WAIT
            while (self._link.recorded_until() < start + duration
                   and loop.time() < deadline):
                await asyncio.sleep(0.01)
        except StageClientError:
            if self._stopped is None:
                raise
            if not self._stopped:
                raise StageMoveStopped(f'{self.name}: profile stopped') from None
            return
        finally:
            raw = self._link.stop_recording()
            self._job = None
        self._grid = await self._link.call(samples_on_grid, raw, self._link.axes, start,
                                           duration)

    async def stop(self, success: bool = True) -> None:
        """Cancel the running profile (the stage stops both axes and holds)."""
        job = self._job
        if job is not None and not job.done():
            self._stopped = bool(success)
            await self._link.call(job.cancel, STOP_TIMEOUT)

    @AsyncStatus.wrap
    async def stage(self) -> None:
        """Nothing to set up: a profile is prepared by :meth:`prepare`."""

    @AsyncStatus.wrap
    async def unstage(self) -> None:
        """
        Cancel a profile still running: the RunEngine unstages when a plan ends, aborted too.

        The RunEngine stops what a plan moved (``set``), not its flyers: a plan that stages
        the flyer (:func:`~piezoworm_ros.bluesky.plans.fly_profile` does) has its profile
        ended by ``RE.abort()`` and ``RE.stop()`` as a move is.
        """
        await self.stop()
        self._link.stop_recording()   # a kickoff that no complete() followed
        self._job = None

    # ------------------------------------------------------------------ the documents

    def _prefix(self) -> str:
        return self.name or 'profile'

    def _streams(self) -> tuple[str, str]:
        return f'{self._prefix()}-samples', f'{self._prefix()}-result'

    def _sample_keys(self) -> dict[str, DataKey]:
        p = self._prefix()
        shape = [ROW_SAMPLES]
        keys: dict[str, DataKey] = {}
        for a in self._link.axes:
            source = f'ros:/{a}/samples'
            for field_name in ('position', 'setpoint', 'error'):
                keys[f'{p}-{a}-{field_name}'] = DataKey(source=source, dtype='array',
                                                        shape=shape, units='m',
                                                        dtype_numpy='<f8')
            keys[f'{p}-{a}-engaged_clamp'] = DataKey(source=source, dtype='array',
                                                     shape=shape, dtype_numpy='<f8')
        keys[f'{p}-tracking_error'] = DataKey(source='eq. 11 of the samples', dtype='array',
                                              shape=shape, units='m', dtype_numpy='<f8')
        return keys

    def _result_keys(self) -> dict[str, DataKey]:
        p = self._prefix()
        source = 'ros:/stage/follow_profile result'
        keys = {f'{p}-{k}': DataKey(source=source, dtype='number', shape=[], units=u)
                for k, u in (('rms_error', 'm'), ('max_error', 'm'), ('duration', 's'),
                             ('samples', ''), ('start_time', 's'), ('sample_period', 's'))}
        for a in self._link.axes:
            keys[f'{p}-collected_{a}'] = DataKey(source=f'ros:/{a}/samples', dtype='integer',
                                                 shape=[])
        return keys

    async def describe_collect(self) -> dict[str, dict[str, DataKey]]:
        """Describe the two streams (see the class docstring)."""
        samples, result = self._streams()
        return {samples: self._sample_keys(), result: self._result_keys()}

    async def collect_pages(self) -> AsyncIterator[PartialEventPage]:
        """Yield the samples' event pages, then the result's (once, after complete())."""
        grid, result, self._grid = self._grid, self.result, None
        if grid is None or result is None:
            return
        p = self._prefix()
        axes = self._link.axes
        n = grid.present.shape[1]
        padded = -(-n // ROW_SAMPLES) * ROW_SAMPLES

        def rows_of(values: np.ndarray) -> np.ndarray:
            out = np.full((values.shape[0], padded), np.nan)
            out[:, :n] = values
            return out.reshape(values.shape[0], -1, ROW_SAMPLES)
        blocks = {f: rows_of(v) for f, v in grid.values.items()}
        tracking = np.hypot(blocks['error'][0], blocks['error'][1])
        rows = np.flatnonzero(np.isfinite(blocks['position']).any(axis=(0, 2)))
        times = grid.start + rows * ROW_SAMPLES * grid.period
        for lo in range(0, rows.size, PAGE_ROWS):
            r = rows[lo:lo + PAGE_ROWS]
            data: dict[str, list] = {}
            for i, a in enumerate(axes):
                for field_name in ('position', 'setpoint', 'error', 'engaged_clamp'):
                    data[f'{p}-{a}-{field_name}'] = blocks[field_name][i, r].tolist()
            data[f'{p}-tracking_error'] = tracking[r].tolist()
            stamps = times[lo:lo + PAGE_ROWS].tolist()
            yield PartialEventPage(data=data, timestamps={key: stamps for key in data})
        figures = {'rms_error': result.figures.get('rms_error', math.nan),
                   'max_error': result.figures.get('max_error', math.nan),
                   'duration': result.figures.get('duration', math.nan),
                   'samples': result.figures.get('samples', 0),
                   'start_time': grid.start, 'sample_period': grid.period}
        data = {f'{p}-{k}': [v] for k, v in figures.items()}
        for i, a in enumerate(axes):
            data[f'{p}-collected_{a}'] = [int(grid.present[i].sum())]
        now = now_s(self._link.client.node)
        yield PartialEventPage(data=data, timestamps={key: [now] for key in data})
