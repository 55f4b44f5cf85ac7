"""
The host's handle on a device that closes the axis loop: setpoints ahead, batches back.

ROS-free. With ``device.control: device`` the device runs the core's
:class:`~piezoworm_ros.core.axis.loop.AxisLoop` on its own tick grid and the host streams the
reference ahead of it. :class:`StreamingLoop` has the methods and properties the axis node
uses on :class:`~piezoworm_ros.core.axis.loop_process.RemoteLoop`, so the node barely changes:

* the reference is the core's :class:`~piezoworm_ros.core.axis.reference.ReferenceGenerator`,
  sampled on the device's tick grid (loop time = tick / sample rate); the sender keeps
  ``lookahead`` of setpoints queued on the device in blocks of consecutive ticks, numbered,
  resent until the device acknowledges them, and a command (move, stop, trajectory,
  setpoint) replaces the stream from a tick the device has not reached yet (REPLACE);
* snapshots, statistics and the sample ring are filled from the device's batches; a lost
  batch is a gap of the ring, counted; stamps come from the
  :class:`~piezoworm_ros.core.device.clock_model.ClockModel`;
* what the device reports about the stream (an underrun, a link hold, its safe state, a
  fault of its loop) latches a fault here, with the reason; nothing streams again until
  :meth:`StreamingLoop.reset_fault`. Homing runs on the device; the host follows it in the
  batches and holds where it ends.

All I/O with the device goes through a
:class:`~piezoworm_ros.core.device.streaming.StreamTransport` (the device link, or a fake in
tests) and runs in one thread, :meth:`StreamingLoop.service`; commands from other threads are
handed to it (:class:`~piezoworm_ros.core.axis.commands.CommandQueue`).
"""

from __future__ import annotations

from collections import deque
import copy
from dataclasses import dataclass, field, replace
import math
import threading
import time
from typing import Any, Callable

import numpy as np
from piezoworm_ros.core.axis.commands import CommandQueue
from piezoworm_ros.core.axis.homing import (check_home_request, FAILED, HOMED,
                                            HOMING_WHILE_MOVING, HomingSettings, HomingStatus,
                                            HomingTicket, not_homed_reason, SEARCHING)
from piezoworm_ros.core.axis.interface import MODE_DISABLED, MODE_FAULT, MODE_HOLDING, Snapshot
from piezoworm_ros.core.axis.limits import LoopLimits
from piezoworm_ros.core.axis.pacer import LATE_AFTER, LoopStats, set_fifo
from piezoworm_ros.core.axis.reference import (ReferenceGenerator, streamed_trajectory,
                                               warm_up as warm_up_reference)
from piezoworm_ros.core.axis.sample_stream import SampleRing
from piezoworm_ros.core.axis.supervisor import MotionRefused, MoveTicket, Supervisor
from piezoworm_ros.core.device.clock_model import ClockModel
from piezoworm_ros.core.device.protocol import BATCH_TICKS, BLOCK_TICKS
from piezoworm_ros.core.device.streaming import (DeviceBatch, follows, HOMING, IDLE,
                                                 LINK_HOLD, merged, REBOOTED, SetpointBlock,
                                                 STREAM_FAULTS, STREAMING, StreamSettings,
                                                 StreamTransport, UNDERRUN)
from piezoworm_ros.core.errors import BackendError, ParameterError, PiezowormError
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.core.planning.planner import check_not_ended
from piezoworm_ros.core.threads import start_thread


#: The fault when the batches stop (``ms``: the batch timeout)
LINK_LOST = ('no sample batch from the device for {ms:g} ms: link lost, device stalled or '
             'powered off (the device holds, then goes to its safe state); reset the fault '
             'to reconnect')
#: s between the HELLOs that ask a silent device whether it rebooted
PROBE_PERIOD = 0.5
#: s after a stall of the stream's thread (and hold_timeout) in which a link hold or an
#: underrun reported by the device is put down to it
STALL_NAMED_FOR = 1.0
#: The device's batches taken together: two (10 ms at its 50 ticks) halve what the host pays
#: per take (ring, snapshot, stream checks, top-up, a state published)
BATCHES_PER_TAKE = 2
#: s without a missed splice after which the splice margin halves (towards its base)
MARGIN_DECAY = 10.0
#: s of arrivals whose earliest bounds the device's tick for splices, in windows of
#: OFFSET_WINDOW s (a crystal's drift over the span stays well inside the splice margin)
OFFSET_SPAN = 10.0
OFFSET_WINDOW = 0.5
#: Rate (s per s) at which the ROS-time mapping returns to the clock model once the axis has
#: held, and no ROS time was mapped, for ``HOLD_SETTLE`` s. While it moves the mapping stays
#: as it was (offset and rate): the chunks of a stream are mapped alike, so that a step or
#: a refit of the model (an emulator's clock slip, a new drift) opens no jump at a join,
#: where a plan at the speed limit has nothing to spare. Fast (a 30 ms slip is taken back
#: within one of the 0.2-0.4 s holds between two of the stage's jobs), yet below 1 s/s, so
#: that stamps never go back. The settling is well past the publishing of a profile's last
#: samples (a batch after their tick) and the arrival of a command mapped in the node's
#: thread (a batch or two)
HOLD_SLEW = 0.25
HOLD_SETTLE = 0.1


@dataclass
class StreamCounters:
    """What the host saw of the stream since it started."""

    batches: int = 0
    lost_batches: int = 0        # gaps in the batches' seq (their ticks are ring gaps)
    lost_ticks: int = 0
    blocks: int = 0
    resent_blocks: int = 0
    replaced_from: int = 0       # splices (REPLACE blocks) sent
    missed_blocks: int = 0       # blocks the device passed unapplied (late): streamed again
    buffer_min: float = math.inf  # least buffer level seen while streaming, s
    host_stalls: int = 0         # times the stream's thread did not run for a batch period
    worst_host_stall: float = 0.0   # the longest of them, s
    device: dict = field(default_factory=dict)   # the device's counters, as reported

    def as_dict(self) -> dict[str, str]:
        """Return the counters as diagnostics strings."""
        out = {k: str(v) for k, v in vars(self).items()
               if k not in ('device', 'buffer_min', 'worst_host_stall')}
        out['buffer_min_ms'] = (f'{self.buffer_min * 1e3:.1f}' if math.isfinite(self.buffer_min)
                                else 'n/a')
        out['worst_host_stall_ms'] = f'{self.worst_host_stall * 1e3:.1f}'
        out.update({f'device_{k}': str(v) for k, v in self.device.items()})
        return out


class StreamingLoop:
    """
    The node's handle on the device's loop (see the module docstring).

    Parameters
    ----------
    transport : StreamTransport
        The link to the device.
    params : AxisParameters
        Sample rate (the device's tick rate), controller and supervisor (sent to it).
    limits : LoopLimits
        Travel, motion and following-error limits (the host plans with them, the device
        supervises with them).
    name : str
        Axis name (messages).
    lookahead : float
        Setpoints kept queued on the device ahead of its tick (s).
    block_ticks : int
        Ticks per setpoint block.
    batch_ticks : int
        Ticks per sample batch of the device.
    batches_per_take : int
        Consecutive batches taken together (ring, snapshot, the device's stream state, a
        state published): the host's cost is mostly per take, not per tick. A batch waits
        at most ``1.5 batch_ticks`` ticks for the next.
    splice_margin : float
        How far ahead of the device's tick (as the clock model puts it) a command takes
        effect at least: a block whose first tick the device has passed is never applied (s).
        A splice the device missed doubles the margin (up to half the lookahead); it halves
        again after ``MARGIN_DECAY`` s without a miss.
    resend_after : float
        The oldest block not acknowledged this long after it was sent is sent again (s);
        every block after the last one applied goes again, sooner, when the device refused
        a block (a hole in its queue: a block was lost).
    batch_timeout : float
        No batch for this long faults the axis (link lost, s).
    link_timeout, hold_timeout : float
        The device's own: host silent -> hold; held that long -> safe state (s).
    require_homing : bool
        Refuse absolute motion until the axis is homed.
    sample_memory : float
        How much of the sample stream :attr:`samples` keeps (s).
    realtime_priority : int
        SCHED_FIFO priority of the stream's thread (1-99; 0: normal scheduling): the thread
        that keeps the device's link alive is the one the host must never make wait.
    clock : callable
        Monotonic host clock (s); the clock model maps ticks onto it.
    ros_minus_clock_ns : int
        ROS time minus ``clock``, ns (stamps are ROS time).

    """

    def __init__(self, transport: StreamTransport, params: AxisParameters,
                 limits: LoopLimits, name: str = 'axis', lookahead: float = 0.05,
                 block_ticks: int = BLOCK_TICKS, batch_ticks: int = BATCH_TICKS,
                 batches_per_take: int = BATCHES_PER_TAKE, splice_margin: float = 10e-3,
                 resend_after: float = 0.02,
                 batch_timeout: float = 0.1,
                 link_timeout: float = 0.05, hold_timeout: float = 1.0,
                 require_homing: bool = False, sample_memory: float = 2.0,
                 realtime_priority: int = 0, clock: Callable[[], float] = time.monotonic,
                 ros_minus_clock_ns: int = 0) -> None:
        self.transport = transport
        self.params = params
        self.limits = limits
        self.name = name
        self.ts = params.sample_time
        rate = params.sample_rate
        self.lookahead_ticks = int(round(lookahead * rate))
        self.block_ticks = int(block_ticks)
        if self.block_ticks < 1 or self.lookahead_ticks < self.block_ticks:
            raise ParameterError(f'stream_lookahead {lookahead:g} s is shorter than a '
                                 f'setpoint block ({self.block_ticks} ticks)')
        self.batch_ticks = int(batch_ticks)
        self.batches_per_take = max(1, int(batches_per_take))
        self._hold_limit = 1.5 * self.batch_ticks * self.ts
        self._held: list[tuple[DeviceBatch, float]] = []   # (batch, arrival) not taken yet
        self.base_margin_ticks = max(1, int(math.ceil(splice_margin * rate)))
        self.margin_ticks = self.base_margin_ticks
        self._margin_since = math.nan      # host time of the last change of the margin
        self.resend_after = float(resend_after)
        self.batch_timeout = float(batch_timeout)
        self.link_timeout = float(link_timeout)
        self.hold_timeout = float(hold_timeout)
        self.require_homing = bool(require_homing)
        self.realtime_priority = int(realtime_priority)
        self.scheduling = 'not started'
        self.clock = clock
        self.ros_minus_clock_ns = int(ros_minus_clock_ns)
        self.samples = SampleRing(max(1, int(round(sample_memory * rate))))
        self.model = ClockModel(rate)
        self._slip = 0.0               # the device's clock slip in its newest batch, s
        # the ROS-time mapping: (device tick, its host time, host s per tick); None: the model
        self._anchor: tuple[int, float, float] | None = None
        self._held_since = math.nan    # host time since which the axis holds (nan: it moves)
        self._mapped_at = -math.inf    # host time of the last ROS time mapped (to_loop_time)
        #: (host time, earliest host time - tick period) per OFFSET_WINDOW, OFFSET_SPAN long
        self._offsets: deque = deque(maxlen=int(OFFSET_SPAN / OFFSET_WINDOW))
        self.counters = StreamCounters()
        #: Motion commands are taken (the node is active); otherwise refused with the reason.
        self.accepting = True
        self.lifecycle_state = 'unconfigured'
        self._sup = Supervisor()
        self._commands = CommandQueue(name)
        self._ref = ReferenceGenerator(0.0, limits, self.ts)
        self._thread: threading.Thread | None = None
        self._stop_event = threading.Event()
        self._batch_taken = threading.Event()
        self._streaming = False       # the host sends blocks (not homing, faulted, ...)
        self._next_tick = 0           # first tick not sent yet
        self._replace = False         # the next block replaces the stream
        self._seq = 0
        self._marks: list[tuple[int, ReferenceGenerator]] = []   # state at block starts
        self._modes: list[tuple[int, int]] = []       # (tick, reference mode from it on)
        self._unacked: list[list] = []                # [block, last sent]
        self._refused = 0              # the device's count of refused blocks, as last seen
        self._rejected = 0             # its late + refused blocks at the last re-send
        self._tick = -1                # the newest tick a batch reported
        self._tick_base = 0            # device tick of stream index index_offset
        self._index_offset = 0
        self._batch_seq: int | None = None
        self._last_batch_at = math.nan
        self._heard_at = math.nan      # _last_batch_at less the time this thread was away
        self._listened_at = math.inf   # when the last service() had received
        # (when, how long) of the newest stall of this thread over link_timeout or the
        # lookahead: the cause of a link hold or an underrun the device reports after it
        self._long_stall = (-math.inf, 0.0)
        self._started_at = math.nan
        self._last: DeviceBatch | None = None
        self._switches = 0
        self._velocity = 0.0
        self._last_mean: float | None = None
        self._homing_id = 0
        self._homing: HomingStatus | None = None
        self._device_homing_id = -1    # the device's id of the run in progress
        self._info: dict = {}
        self._snapshot = Snapshot(mode=MODE_DISABLED, enabled=False, fault='',
                                  running=False)
        self._stats = LoopStats(nominal_rate=rate)
        self._window = (math.nan, 0, 0)          # host time, ticks, late batches then
        self._late = 0
        self._worst = 0.0
        self._worst_window = 0.0
        self._resync_pending = False   # stream again from the next fresh batch
        self._next_probe = math.inf    # host time of the next reboot probe (link lost)
        self._last_splice = 0          # the tick the last command took effect at
        self._regrid = False           # the next batch starts a new tick grid

    # ------------------------------------------------------------------ lifecycle
    def start(self, timeout: float = 1.0, thread: bool = True) -> None:
        """
        Configure and arm the device's loop, wait for its first batch, start streaming.

        ``thread`` False leaves :meth:`service` to the caller (tests on made-up time).
        """
        self.transport.start_stream(self._settings())
        self._started_at = self.clock()
        deadline = self._started_at + timeout
        while self._last is None:
            if self.clock() >= deadline:
                raise BackendError(f'axis {self.name}: no sample batch from the device '
                                   f'within {timeout:g} s of arming it')
            self._receive(min(0.01, timeout))
        if not self._sup.fault:
            self._resync(self._last)
        if thread:
            self._stop_event.clear()
            self._thread = start_thread(self._run, name=f'stream_{self.name}')
        self.lifecycle_state = 'active'   # after the thread: active means it runs

    def stop(self, timeout: float = 1.0) -> None:
        """Stop streaming and disarm the device (its safe state: clamp 0 V)."""
        self._stop_event.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self._thread = None
        self._held = []
        self._homing_end('streaming stopped')
        if self.lifecycle_state == 'active':
            try:
                self.transport.stop_stream()
            except PiezowormError:
                pass      # the device's link_timeout and hold_timeout get there anyway
        self.lifecycle_state = 'inactive'
        self._streaming = False
        self._snapshot = replace(self._snapshot, running=False)

    def configure(self) -> None:
        """Open the session (handshake); the channel stays disarmed."""
        # compiled now, not at the first streamed chunk: that stall would starve the device
        warm_up_reference()
        self.transport.open()
        self.lifecycle_state = 'inactive'

    def close(self) -> None:
        """Stop and end the session."""
        self.stop()
        self.transport.close()
        self.lifecycle_state = 'unconfigured'

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def alive(self) -> bool:
        """Whether the stream's thread runs (the node's check that its loop is there)."""
        return self.running

    def _settings(self) -> StreamSettings:
        return StreamSettings(self.params, self.limits, self.batch_ticks, self.link_timeout,
                              self.hold_timeout, self.require_homing)

    def _run(self) -> None:
        self.scheduling = (set_fifo(self.realtime_priority, 0) if self.realtime_priority > 0
                           else 'not asked (realtime_priority 0); SCHED_OTHER')
        try:
            while not self._stop_event.is_set():
                try:
                    self.service()
                except Exception as exc:   # a bug here must not leave the stream unwatched
                    self._fault(f'internal error in the stream: {exc!r}')
                    self._stop_event.wait(self.ts * self.batch_ticks)
        finally:
            self._commands.close(BackendError(f'axis {self.name}: the stream stopped'))

    # ------------------------------------------------------------------ one iteration
    def service(self, timeout: float | None = None) -> None:
        """
        Receive the batches, run the waiting commands, top the device's buffer up.

        The stream's thread calls it in a loop; ``timeout`` (default a batch period) is
        how long it waits for a batch.
        """
        if timeout is None:
            timeout = self.ts * self.batch_ticks
        if self._held:   # the next batch, or what is held goes alone
            timeout = min(timeout, max(0.0, self._held[0][1] + self._hold_limit - self.clock()))
        taken = self._receive(timeout)
        now = self.clock()
        # only the time this thread listened counts as the device's silence: when it did
        # not run (a starved host, a paused VM) the device may have been stopped with it,
        # and this thread can look before the device has caught up and sent
        away = now - self._listened_at - timeout - self.ts * self.batch_ticks
        if away > 0.0:
            c = self.counters
            c.host_stalls += 1
            c.worst_host_stall = max(c.worst_host_stall, away)
            if not taken:
                self._heard_at = min(now, self._heard_at + away)
            if away > min(self.link_timeout, self.lookahead_ticks * self.ts):
                self._long_stall = (now, away)
        self._listened_at = now
        silent = now - self._heard_at > self.batch_timeout
        if silent and not self._sup.fault:
            self._fault(LINK_LOST.format(ms=self.batch_timeout * 1e3))
            self._next_probe = now
        if silent and self._sup.fault.startswith(LINK_LOST[:20]) and now >= self._next_probe:
            # a device that answers again says whether it rebooted: the fault names it
            self._next_probe = now + PROBE_PERIOD
            if self.transport.probe_rebooted():
                self._sup.fault = REBOOTED
                self._snapshot = replace(self._snapshot, fault=REBOOTED)
        ran = bool(self._commands.pending)
        if ran:
            self._commands.run(self._splice_tick(now) * self.ts)
        # the buffer is topped up as the batches are taken: a take is what moves the newest
        # tick on (and a command what changes the stream)
        if self._streaming and (taken or ran):
            self._top_up(now)
        self.transport.keepalive()

    def _receive(self, timeout: float) -> bool:
        """Receive the batches, take them ``batches_per_take`` at a time; whether any was."""
        taken = False
        for batch in self.transport.receive(timeout):
            now = self.clock()
            if not self._admit(batch):
                continue
            if self._held and not follows(batch, self._held[-1][0]):
                taken = self._take_held()   # a gap or a new grid: what is held goes alone
            self._held.append((batch, now))
            if len(self._held) >= self.batches_per_take:
                taken = self._take_held()
        if self._held and self.clock() - self._held[0][1] >= self._hold_limit:
            taken = self._take_held()
        return taken

    def _admit(self, b: DeviceBatch) -> bool:
        """Count a batch as it arrives; False for an empty, duplicate or older one (dropped)."""
        if len(b.position) == 0:
            return False
        c = self.counters
        if self._batch_seq is not None:
            gap = (b.seq - self._batch_seq) & 0xFFFFFFFF
            if gap == 0 or gap >= 1 << 31:   # a duplicate, or older than the newest
                return False
            c.lost_batches += gap - 1
        self._batch_seq = b.seq
        c.batches += 1
        return True

    def _take_held(self) -> bool:
        """Take the batches held as one, at the arrival of the last; True."""
        batches, arrival = [b for b, _ in self._held], self._held[-1][1]
        self._held = []
        self._take(merged(batches), arrival)
        return True

    # ------------------------------------------------------------------ batches in
    def _take(self, b: DeviceBatch, now: float) -> None:
        """Take consecutive ticks of the device: clock model, ring, snapshot, its stream."""
        n = len(b.position)
        c = self.counters
        # the model fits arrivals on the device's own grid: a device that reports its tick
        # clock slipped (an emulator that fell behind) moves its ticks later by that at once,
        # and a batch it sent late (catching up) is put back on its grid, so that seconds of
        # an emulator running behind read as neither drift nor a step
        why = self.model.observe(b.last_tick, now - b.clock_slip - b.lateness)
        self._slip = b.clock_slip
        self._follow_model(now, why, b.last_tick)
        if why == 'rebooted' or (self._tick >= 0 and b.first_tick < self._tick - n):
            # the ticks went back: the device restarted, its zero is gone
            self._index_offset = self.samples.end_index + 1
            self._tick_base = b.first_tick
            self._offsets.clear()
            self._fault(REBOOTED)
        elif self._tick >= 0 and b.first_tick > self._tick + 1:
            c.lost_ticks += b.first_tick - self._tick - 1
        self._tick = max(self._tick, b.last_tick) if why != 'rebooted' else b.last_tick
        if self._last is None or self._regrid:
            if self._regrid:
                self._index_offset = self.samples.end_index + 1
            self._tick_base = b.first_tick
            self._regrid = False
        self._last_batch_at = self._heard_at = now
        self._note_offset(now, b)
        self._stamp_batch(now, n)
        modes = self._modes_of(b)
        self._record(b, modes)
        self._last = b
        self._acknowledge(b)
        self._follow_device(b, now)
        self._publish(b, int(modes[-1]))
        self._batch_taken.set()

    #: the node publishes on the batch signal (the device paces the batches)
    signals_batches = True

    @property
    def take_period(self) -> float:
        """Return how often the batches are taken while they come, s."""
        return self.ts * self.batch_ticks * self.batches_per_take

    def wait_for_batch(self, timeout: float) -> bool:
        """
        Wait up to ``timeout`` s for a batch taken since the last call; whether one was.

        The node's output thread publishes ``~/state`` as each batch comes.
        """
        taken = self._batch_taken.wait(timeout)
        self._batch_taken.clear()
        return taken

    def _host_time(self, tick: float) -> float:
        """Host time of device ``tick`` by the clock model, after the device's clock slip."""
        return self.model.host_time(tick) + self._slip

    def _tick_at(self, host_time: float) -> float:
        """Device tick at ``host_time`` by the clock model, after the device's clock slip."""
        return self.model.tick_at(host_time - self._slip)

    def _follow_model(self, now: float, why: str, tick: int) -> None:
        """
        Keep the ROS-time mapping continuous: stamps never jump, chunks join.

        While the axis moves the mapping stays as it is; once it has held with nothing
        pending, and no ROS time was mapped, for ``HOLD_SETTLE``, it is anchored again at the
        newest ``tick`` with the model's rate and returns to the model's time at
        ``HOLD_SLEW``. A model that restarted on a reboot starts a new grid (the fault says
        so): the mapping is the model's at once.
        """
        model_time = self._host_time(tick)
        rate = self.model.seconds_per_tick
        if why == 'rebooted' or self._anchor is None:
            self._anchor = (tick, model_time, rate)
            return
        if self._ref.mode != MODE_HOLDING or self._mode_at(tick) != MODE_HOLDING:
            self._held_since = math.nan
        elif math.isnan(self._held_since):
            self._held_since = now
        # nor within HOLD_SETTLE of a ROS time mapped for a command: the node maps a chunk's
        # times in its own thread, and the command reaches this one a batch or so later
        if now - self._held_since >= HOLD_SETTLE and now - self._mapped_at >= HOLD_SETTLE:
            dt = now - self._last_batch_at if math.isfinite(self._last_batch_at) else 0.0
            mapped = self._ros_host_time(tick)
            room = HOLD_SLEW * max(0.0, dt)
            self._anchor = (tick, mapped + min(max(model_time - mapped, -room), room), rate)

    def _ros_host_time(self, tick: float) -> float:
        """Host time of device ``tick`` on the ROS-time mapping (stamps, commands)."""
        if self._anchor is None:
            return self._host_time(tick)
        k, host, rate = self._anchor
        return host + (tick - k) * rate

    def _ros_tick_at(self, host_time: float) -> float:
        """Device tick at ``host_time`` on the ROS-time mapping (stamps, commands)."""
        if self._anchor is None:
            return self._tick_at(host_time)
        k, host, rate = self._anchor
        return k + (host_time - host) / rate

    def _note_offset(self, now: float, b: DeviceBatch) -> None:
        """
        Keep each window's earliest arrival offset from the device's grid.

        The grid is where the device's ticks fall when it is on time: the batch's arrival less
        its lateness and the device's clock slip (an emulator's; 0 on hardware) less its ticks.
        """
        offset = now - b.lateness - b.clock_slip - (b.last_tick + 1) * self.ts
        windows = self._offsets
        if windows and now - windows[-1][0] < OFFSET_WINDOW:
            if offset < windows[-1][1]:
                windows[-1] = (windows[-1][0], offset)
        else:
            windows.append((now, offset))

    def _stamp_batch(self, now: float, n: int) -> None:
        """Stats of the arrivals: rate, and how late against the clock model."""
        late = now - self._host_time(self._tick)
        if late > self._worst:
            self._worst = late
        self._worst_window = max(self._worst_window, late)
        if late > LATE_AFTER:
            self._late += 1
        w_t, w_k, w_late = self._window
        st = self._stats
        samples = st.samples + n
        rate, win_late, win_worst = st.achieved_rate, st.window_late_batches, \
            st.window_worst_lateness
        if math.isnan(w_t):
            self._window = (now, samples, self._late)
        elif now - w_t >= 1.0:
            rate = (samples - w_k) / (now - w_t)
            win_late, win_worst = self._late - w_late, self._worst_window
            self._window = (now, samples, self._late)
            self._worst_window = 0.0
        self._stats = LoopStats(self.params.sample_rate, rate, samples, self.counters.batches,
                                self._late, self._worst, self.counters.lost_ticks,
                                now - self._started_at, win_late, win_worst)

    def _record(self, b: DeviceBatch, modes: np.ndarray) -> None:
        """Write the batch (and its ticks' ``modes``) to the sample ring, on the model's grid."""
        ring = self.samples
        index = b.first_tick - self._tick_base + self._index_offset
        if index < ring.end_index:   # overlaps what is there (a re-sent batch): the rest
            skip = ring.end_index - index
            if skip >= len(b.position):
                return
            b = replace(b, first_tick=b.first_tick + skip, position=b.position[skip:],
                        setpoint=b.setpoint[skip:], extender_signal=b.extender_signal[skip:],
                        clamp_signal=b.clamp_signal[skip:],
                        engaged_clamp=b.engaged_clamp[skip:], mode=b.mode[skip:])
            modes = modes[skip:]
            index = ring.end_index
        engaged = np.asarray(b.engaged_clamp, dtype=np.uint8)
        if b.switch_count >= 0:    # the device's own count, for the whole batch
            switches = self._switches = int(b.switch_count)
        else:
            changes = np.concatenate(([0], (np.diff(engaged.astype(np.int16)) != 0)))
            switches = self._switches + np.cumsum(changes)
            self._switches = int(switches[-1])
        # stamped on the clock model at this batch, at the nominal period: the drift a model
        # estimates from arrivals is uncertain by ppm, and a window of N samples would
        # count N(1 + error) of them; within a batch, or the few a reader takes at once,
        # the drift moves a stamp by nanoseconds
        ring.set_time_base(self.ros_minus_clock_ns + round(self._ros_host_time(b.first_tick)
                                                           * 1e9)
                           - round(index * self.ts * 1e9), self.ts)
        ring.write(index, b.position, b.setpoint, b.extender_signal, b.clamp_signal, engaged,
                   modes, switches)

    def _modes_of(self, b: DeviceBatch) -> np.ndarray:
        """Each tick's mode: the host's reference where it streams, else the device's."""
        device = np.asarray(b.mode, dtype=np.uint8)
        if not self._streaming or not self._modes:
            return device
        marks = self._modes
        if marks[0][0] <= b.first_tick and (len(marks) == 1 or marks[1][0] > b.last_tick):
            # one mark covers the batch (most batches)
            host = np.full(len(device), marks[0][1], dtype=np.uint8)
            return np.where((device == MODE_FAULT) | (device == MODE_DISABLED), device, host)
        ticks = b.first_tick + np.arange(len(device))
        starts = np.array([t for t, _ in self._modes])
        modes = np.array([m for _, m in self._modes], dtype=np.uint8)
        pos = np.searchsorted(starts, ticks, side='right') - 1
        host = np.where(pos >= 0, modes[np.maximum(pos, 0)], device)
        # the device's own fault or disabled state shows as it is
        return np.where((device == MODE_FAULT) | (device == MODE_DISABLED), device, host)

    def _acknowledge(self, b: DeviceBatch) -> None:
        """Forget the blocks the device applied; keep the newest mode marks."""
        self._unacked = [u for u in self._unacked if u[0].seq > b.last_block_seq]
        tick = b.last_tick
        keep = [m for m in self._modes if m[0] > tick]
        older = [m for m in self._modes if m[0] <= tick]
        self._modes = older[-1:] + keep
        c = self.counters
        c.device = {'late_blocks': b.late_blocks, 'duplicate_blocks': b.duplicate_blocks,
                    'foreign_blocks': b.foreign_blocks, 'underruns': b.underruns,
                    'lateness_ms': round(b.lateness * 1e3, 3)}
        if self._streaming and b.state == STREAMING:
            level = (b.buffer_end_tick - tick) * self.ts
            c.buffer_min = min(c.buffer_min, level)

    def _follow_device(self, b: DeviceBatch, now: float) -> None:
        """Latch what the device says about the stream (taken at ``now``); follow its homing."""
        reason = b.fault or STREAM_FAULTS.get(b.state, '')
        at, stall = self._long_stall
        if b.state in (LINK_HOLD, UNDERRUN) and \
                now - at < self.hold_timeout + STALL_NAMED_FOR:
            reason += (f" (this host's stream thread did not run for {stall * 1e3:.0f} ms: "
                       f'the host was starved or stopped)')
        if not reason and int(b.mode[-1]) == MODE_FAULT:
            reason = 'device: its loop is in fault (no reason given)'
        if reason and not self._sup.fault and not self._resync_pending:
            self._fault(reason)
        if self._resync_pending and not reason and b.state in (IDLE, STREAMING):
            self._resync_pending = False
            if not self._sup.fault and self._sup.enabled:
                self._resync(b)
        status = self._homing
        if status is not None and not status.done and b.homing_id == self._device_homing_id:
            phase = b.homing_phase
            if b.state != HOMING and phase in (HOMED, FAILED):
                ok = phase == HOMED and b.homed
                where = (f'index mark at {b.index_position * 1e3:.6f} mm'
                         if math.isfinite(b.index_position) else 'index mark found')
                self._homing = replace(status, phase=HOMED if ok else FAILED,
                                       index_position=b.index_position,
                                       message=(f'homed on the device: {where}' if ok else
                                                b.fault or 'homing failed on the device'))
                if not self._sup.fault and self._sup.enabled:
                    self._resync(b)
            elif phase in (SEARCHING, 'stopping'):
                self._homing = replace(status, phase=phase, index_position=b.index_position)

    def _publish(self, b: DeviceBatch, mode: int) -> None:
        sup = self._sup
        pos, sp = float(b.position[-1]), float(b.setpoint[-1])
        mean = float(np.mean(b.position))
        n = len(b.position)
        if self._last_mean is not None:
            raw = (mean - self._last_mean) / (n * self.ts)
            self._velocity += 0.2 * (raw - self._velocity)
        self._last_mean = mean
        t = b.last_tick * self.ts
        if sup.move is not None:
            sup._settle(t, mean)   # the host's move: settled on the device's readings
        self._snapshot = Snapshot(
            time=t, position=pos, setpoint=sp, error=sp - pos, velocity=self._velocity,
            extender_signal=float(b.extender_signal[-1]),
            clamp_signal=float(b.clamp_signal[-1]), engaged_clamp=int(b.engaged_clamp[-1]),
            switch_count=self._switches, mode=sup.mode(mode), fault=sup.fault,
            enabled=sup.enabled, move_id=sup.move_id, move_settled=sup.move_settled,
            backend_status=b.state, running=True,
            index=self.samples.end_index - 1, homed=self._homed(b), homing=self._homing)

    def _homed(self, b: DeviceBatch | None = None) -> bool:
        b = b or self._last
        return bool(b is not None and b.homed)

    # ------------------------------------------------------------------ blocks out
    def _estimated_tick(self, now: float) -> float:
        """
        Return the device's tick now by the clock model.

        Never before the newest tick seen, nor more than ``lookahead`` after it: a device
        that stalls does not run ahead of what it reports by more than its queue.
        """
        seen = float(self._tick)
        if not self.model.ready:
            return seen
        # the earliest grid of the last seconds, not only the model's: a device that ran
        # late and caught up is back on it, ahead of a model that followed it late
        earliest = min(m for _, m in self._offsets) if self._offsets else math.inf
        upper = (now - earliest - self._slip) / self.ts if math.isfinite(earliest) else seen
        return min(max(seen, self._tick_at(now), upper), seen + self.lookahead_ticks)

    def _splice_tick(self, now: float) -> int:
        """
        Return the first tick a command given now can take effect at.

        At most the first tick not sent yet: a replacement must join what the device holds.
        """
        tick = int(math.ceil(self._estimated_tick(now))) + self.margin_ticks
        return min(tick, self._next_tick) if self._streaming else tick

    def _top_up(self, now: float) -> None:
        """Resend what is overdue, then send blocks until ``lookahead`` is queued."""
        refused = self._last.refused_blocks if self._last is not None else 0
        # a refusal is a hole in the device's queue: the blocks after the last one applied
        # go again, once each per batch period at most
        lost = refused != self._refused
        self._refused = refused
        soon = self.ts * self.batch_ticks
        # without a refusal only the oldest goes again: acknowledgements that are merely late
        # (a busy host) must not flood the device with copies of what it already holds
        for entry in (self._unacked if lost else self._unacked[:1]):
            block, sent = entry
            due = now - sent >= (soon if lost else self.resend_after)
            if due and block.first_tick > self._tick:
                self.transport.send_block(block)
                entry[1] = now
                self.counters.resent_blocks += 1
        self._adapt_margin(now, missed=False)
        horizon = self._splice_tick(now)
        b = self._last
        rejected = b.late_blocks + b.refused_blocks if b is not None else 0
        if self._unacked and self._unacked[0][0].first_tick <= self._tick and \
                rejected != self._rejected:
            # the device ran past a block it never applied (it came late): the blocks after
            # it cannot join its queue, so the stream goes again, replacing from the margin
            # or from the end of what the device holds (a join it refuses runs it dry: held,
            # and the fault says so)
            self._rejected = rejected
            self._unacked.clear()
            self.counters.missed_blocks += 1
            self._adapt_margin(now, missed=True)
            horizon = self._splice_tick(now)
            self._rewind(max(self._last_splice, min(horizon, self._last.buffer_end_tick + 1)))
        elif self._next_tick < horizon:
            # a device that fell behind (the buffer ran out under it) restarts from the margin
            self._rewind(horizon)
        target = int(self._estimated_tick(now)) + self.lookahead_ticks
        while self._next_tick < target:
            self._send_next(now)

    def _adapt_margin(self, now: float, missed: bool) -> None:
        """Double the splice margin on a missed splice; halve it after a quiet while."""
        if missed:
            self.margin_ticks = min(2 * self.margin_ticks,
                                    max(self.base_margin_ticks, self.lookahead_ticks // 2))
            self._margin_since = now
        elif self.margin_ticks > self.base_margin_ticks and \
                now - self._margin_since >= MARGIN_DECAY:
            self.margin_ticks = max(self.base_margin_ticks, self.margin_ticks // 2)
            self._margin_since = now

    def _send_next(self, now: float) -> None:
        first = self._next_tick
        mark = copy.copy(self._ref)
        self._marks.append((first, mark))
        if len(self._marks) > 4 * (self.lookahead_ticks // self.block_ticks + 2):
            del self._marks[0]
        mode = self._ref.mode
        positions = np.asarray(self._ref.sample((first + np.arange(self.block_ticks)) * self.ts))
        if self._ref.mode == mode:
            # one mode throughout (most blocks): sampled at once, marked as batch by batch
            if not self._modes or self._modes[-1][1] != mode:
                self._modes.append((first + min(self.batch_ticks, self.block_ticks), mode))
        else:
            # the mode changes within the block: again batch by batch, each batch's marked
            self._ref = copy.copy(mark)
            k = 0
            while k < self.block_ticks:
                n = min(self.batch_ticks, self.block_ticks - k)
                times = (first + k + np.arange(n)) * self.ts
                positions[k:k + n] = self._ref.sample(times)
                mode = self._ref.mode
                if not self._modes or self._modes[-1][1] != mode:
                    self._modes.append((first + k + n, mode))
                k += n
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        block = SetpointBlock(self._seq, first, positions, replace=self._replace)
        if self._replace:
            self.counters.replaced_from += 1
        self._replace = False
        self._next_tick = first + self.block_ticks
        self.transport.send_block(block)
        self._unacked.append([block, now])
        self.counters.blocks += 1

    def _rewind(self, tick: int) -> None:
        """
        Make ``tick`` the next tick to send, with the reference as it was there.

        The reference is restored from the start of the block that holds ``tick`` and
        sampled up to it; what was sent from ``tick`` on is replaced (REPLACE) and no
        longer resent.
        """
        if tick < self._next_tick:
            marks = [m for m in self._marks if m[0] <= tick]
            if marks:
                start, ref = marks[-1]
                self._ref = copy.copy(ref)
                if tick > start:
                    self._ref.sample((start + np.arange(tick - start)) * self.ts)
            self._marks = [m for m in self._marks if m[0] < tick]
            self._modes = [m for m in self._modes if m[0] <= tick]
            if self._modes and self._modes[-1][0] == tick:
                self._modes.pop()
            self._modes.append((tick, self._ref.mode))
            kept = []
            for entry in self._unacked:
                block = entry[0]
                if block.first_tick < tick:
                    kept.append([block.truncated(tick), entry[1]])
            self._unacked = [e for e in kept if len(e[0].positions)]
        elif tick - self._next_tick <= 10 * self.lookahead_ticks:
            # the device ran past what was sent: the reference goes on as if it had been
            self._ref.sample((self._next_tick + np.arange(tick - self._next_tick)) * self.ts)
        self._next_tick = tick
        self._replace = True

    def _resync(self, b: DeviceBatch) -> None:
        """Hold where the device's reference is and stream again from the margin on."""
        self._ref = ReferenceGenerator(float(b.setpoint[-1]), self.limits, self.ts)
        self._marks.clear()
        self._last_splice = 0
        self._unacked.clear()
        self._modes = [(b.last_tick + 1, MODE_HOLDING)]
        self._next_tick = self._splice_tick(self.clock())
        # an idle device takes an appended block at any future tick; one that streams, a
        # replacement
        self._replace = b.state == STREAMING
        # a device that must be homed takes no setpoints before it is
        self._streaming = self._homed(b) or not self.require_homing

    # ------------------------------------------------------------------ commands
    def _call(self, fn: Callable[[float], Any], timeout: float = 2.0) -> Any:
        """Run ``fn(t_splice)`` in the stream's thread (now, without one)."""
        if not self.running:
            return fn(self._splice_tick(self.clock()) * self.ts)
        return self._commands.submit(fn, timeout)

    def _motion(self, fn: Callable[[float], Any]) -> Any:
        if not self.accepting:
            raise MotionRefused('axis node is inactive (lifecycle); activate it')
        return self._call(fn)

    def _check_motion(self, absolute: bool = True) -> None:
        self._sup.check_motion()
        if self._homing is not None and not self._homing.done:
            raise MotionRefused('axis is homing on the device: stop it (~/stop) first')
        if absolute and self.require_homing and not self._homed():
            raise MotionRefused(not_homed_reason(self.name))
        if absolute and not self._streaming:
            raise MotionRefused('the device is not streaming (reset the fault)')

    def _splice(self, t: float, first: float | None = None) -> float:
        """
        Rewind the sender to where a command given at loop time ``t`` takes effect; return it.

        A command that replaces everything from ``t`` on (a stop, a move, a setpoint) takes
        effect there. A trajectory (``first``: its first point's time) leaves what was sent
        before it as it is, so that a chunk well ahead of the stream is appended, not sent
        again from the margin; it is spliced early enough that a splice the device missed
        is found (the device passed it) and made again from a doubled margin before the
        first point. It never goes before the last command's tick: the sender restores the
        reference from the state at a block's start, and a state from before an earlier
        command would lose that command.
        """
        tick = int(round(t / self.ts))
        if first is not None:
            lead = 2 * (self.margin_ticks + self.batch_ticks)
            tick = max(tick, self._last_splice,
                       min(int(math.floor(first / self.ts)) - lead, self._next_tick))
        self._last_splice = tick
        if first is None or tick != self._next_tick:
            self._rewind(tick)
        return tick * self.ts

    def move_to(self, target: float, max_velocity: float | None = None,
                tolerance: float = 50e-9, settle_time: float = 0.02) -> MoveTicket:
        """Start a jerk-limited move (planned here, streamed); see AxisLoop.move_to."""
        target, max_velocity, tolerance, settle_time = self.limits.check_move(
            target, max_velocity, tolerance, settle_time)

        def apply(t: float) -> MoveTicket:
            self._check_motion()
            self._splice(t)
            prof = self._ref.move(t, target, self.limits.move_limits(max_velocity))
            move_id = self._sup.begin_move(target, tolerance, settle_time, prof.end_time)
            return MoveTicket(move_id, t, prof.end_time)
        return self._motion(apply)

    def set_setpoint(self, position: float) -> None:
        """Go to ``position`` now, rate- and acceleration-limited."""
        position = self.limits.check_position('setpoint', position)

        def apply(t: float) -> None:
            self._check_motion()
            self._splice(t)
            self._sup.move = None
            self._ref.setpoint(t, position, self.limits.max_velocity)
        self._motion(apply)

    def send_trajectory(self, times: Any, positions: Any) -> None:
        """Stream a trajectory: ``times`` on the loop time base (s), ``positions`` (m)."""
        lim = self.limits
        profile = streamed_trajectory(times, positions, lim, self.name)

        def apply(t: float) -> None:
            self._check_motion()
            check_not_ended(profile.end_time, t)
            t = self._splice(t, profile.start_time)
            self._sup.move = None
            self._ref.add_trajectory(t, profile, lim.join_tolerance)
        self._motion(apply)

    def stop_motion(self) -> int:
        """Stop under control, then hold; returns the stream index from which it shows."""
        def apply(t: float) -> int:
            self._sup.move = None
            if self._homing is not None and not self._homing.done:
                self.transport.command('stop')
                self._homing_end('stopped')
            elif self._sup.supervising and self._streaming:
                self._splice(t)
                self._ref.stop(t, self.limits.move_limits())
            return int(round(t / self.ts)) - self._tick_base + self._index_offset
        return self._motion(apply)

    def home(self, direction: int = 1, settings: HomingSettings | None = None) -> HomingTicket:
        """Start a homing run on the device; follow it in ``snapshot().homing``."""
        settings = check_home_request(direction, settings, self.limits.max_velocity)

        def apply(t: float) -> HomingTicket:
            self._check_motion(absolute=False)
            p, v, _ = self._ref.state_at(t)
            if abs(v) > 1e-12 or self._ref.pending is not None or \
                    self._ref.mode != MODE_HOLDING or \
                    self._mode_at(int(round(t / self.ts))) != MODE_HOLDING:
                raise MotionRefused(HOMING_WHILE_MOVING)
            try:   # from rest with nothing queued: a stop first empties the queue
                self.transport.command('stop')
                device_id = self.transport.command('home', int(direction), settings)
            except PiezowormError as exc:
                raise MotionRefused(f'cannot home: {exc}') from None
            self._streaming = False
            self._unacked.clear()
            self._sup.move = None
            self._homing_id += 1
            self._homing = HomingStatus(self._homing_id, SEARCHING)
            self._device_homing_id = int(device_id)
            return HomingTicket(self._homing_id, t)
        return self._motion(apply)

    def _mode_at(self, tick: int) -> int:
        """Return the reference's mode at ``tick`` as it was streamed."""
        modes = [m for t, m in self._modes if t <= tick]
        return modes[-1] if modes else self._ref.mode

    def _homing_end(self, reason: str) -> None:
        status = self._homing
        if status is not None and not status.done:
            self._homing = replace(status, phase=FAILED, message=reason)

    def set_enabled(self, enabled: bool) -> None:
        """Enable (hold where the axis is) or disable (the device freezes, clamp 0 V)."""
        def apply(t: float) -> None:
            sup = self._sup
            if bool(enabled) == sup.enabled:
                return
            self.transport.command('enable' if enabled else 'disable')
            sup.enabled = bool(enabled)
            sup.move = None
            self._homing_end('axis disabled')
            if enabled and not sup.fault and self._last is not None:
                self._resync(self._last)
            elif not enabled:
                self._streaming = False
        self._motion(apply)

    def reset_fault(self) -> str:
        """Clear the fault on the device and here, and hold where the axis is."""
        def apply(t: float) -> str:
            sup = self._sup
            if not sup.fault:
                return 'no fault to reset'
            try:
                notice = self.transport.recover()
            except PiezowormError as exc:
                raise MotionRefused(f'backend still in error: {exc}') from None
            old = sup.fault
            sup.clear_fault()
            self._last_batch_at = self._heard_at = self.clock()
            if notice:   # a new session on a rebooted device: its ticks start afresh
                self._new_grid()
            self._resync_pending = True   # from the device's first batch after it
            held = self._last.setpoint[-1] if self._last is not None else math.nan
            extra = f' ({notice})' if notice else ''
            return f'fault reset (was: {old}); holding at {held:.9g} m{extra}'
        return self._motion(apply)

    def _new_grid(self) -> None:
        """Take the next batch's ticks as a new grid: a new clock model, a gap in the ring."""
        self.model = ClockModel(self.params.sample_rate)
        self._anchor = None
        self._offsets.clear()
        self._tick = -1
        self._batch_seq = None
        self._regrid = True

    def trigger_fault(self, reason: str) -> None:
        """Put the axis in fault from outside: the device stops and holds, nothing streams."""
        self._call(lambda t: self._fault(str(reason), tell_device=True))

    def _fault(self, reason: str, tell_device: bool = False) -> None:
        """
        Latch ``reason``; stop streaming (the device runs dry: it ramps to a stop and holds).

        ``tell_device``: stop it at once with a command (a fault the device does not know).
        """
        if not self._sup.enter_fault(reason):
            return
        self._homing_end(f'fault: {reason}')
        if tell_device and self._streaming and self._last is not None:
            try:
                self.transport.command('stop')
            except PiezowormError:
                pass      # the device runs dry and holds by itself
        self._streaming = False
        self._unacked.clear()
        if self._last is not None:
            self._snapshot = replace(self._snapshot, fault=reason, mode=MODE_FAULT,
                                     move_id=0, move_settled=False, homing=self._homing)

    def set_idle_batch_period(self, period: float) -> None:
        """Accept and ignore: the device's batches keep their period at rest."""

    def set_limits(self, limits: LoopLimits) -> None:
        """Replace the limits here and on the device."""
        def apply(t: float) -> None:
            old = self.limits
            self.limits = limits
            try:
                self.transport.configure_stream(self._settings())
            except PiezowormError:
                self.limits = old
                raise
            self._ref.limits = limits
        self._call(apply)

    def set_controller_parameters(self, params: AxisParameters) -> None:
        """Send new controller and supervisor coefficients to the device."""
        def apply(t: float) -> None:
            old = self.params
            self.params = params
            try:
                self.transport.configure_stream(self._settings())
            except PiezowormError:
                self.params = old
                raise
        self._call(apply)

    # ------------------------------------------------------------------ reading
    def snapshot(self) -> Snapshot:
        """State after the last batch (thread-safe, never blocks)."""
        snap = self._snapshot
        if self.lifecycle_state == 'active' and self._thread is not None and not self.running:
            return replace(snap, running=False, mode=MODE_FAULT,
                           fault=snap.fault or 'the stream to the device stopped')
        return snap

    def stats(self) -> LoopStats:
        """Return the arrival statistics of the batches."""
        return self._stats

    @property
    def ros_time_at_start(self) -> float:
        """ROS time (s) of loop time 0 (device tick 0), as the clock model puts it."""
        return self.ros_minus_clock_ns * 1e-9 + self._ros_host_time(0)

    def time_ns(self, index: int) -> int:
        """ROS time (ns) of stream sample ``index``."""
        return self.samples.time_ns(index)

    def to_loop_time(self, ros_seconds: float, nanoseconds: int = 0) -> float:
        """Map a ROS time (s plus ns) to loop time (device tick / sample rate)."""
        if isinstance(ros_seconds, int) and isinstance(nanoseconds, int):
            host = (ros_seconds * 10**9 + nanoseconds - self.ros_minus_clock_ns) * 1e-9
        else:
            host = ros_seconds + nanoseconds * 1e-9 - self.ros_minus_clock_ns * 1e-9
        self._mapped_at = self.clock()
        return self._ros_tick_at(host) * self.ts

    @property
    def info(self) -> dict:
        """Return what the stream says about itself (diagnostics)."""
        b = self._last
        level = (b.buffer_end_tick - b.last_tick) * self.ts if b is not None else math.nan
        return {'control': 'device (setpoints streamed)', 'buffer_ms': f'{level * 1e3:.1f}',
                'clock_drift_ppm': f'{self.model.drift * 1e6:.2f}',
                'clock_uncertainty_us': f'{self.model.uncertainty * 1e6:.1f}',
                'clock_restarts': str(self.model.restarts),
                'splice_margin_ms': f'{self.margin_ticks * self.ts * 1e3:.1f}',
                'scheduling': self.scheduling,
                **self.counters.as_dict()}


class StreamHandle:
    """
    What the axis node holds in place of its loop process when the device runs the loop.

    The node drives the lifecycle through :meth:`request` and :meth:`close` as it does a
    :class:`~piezoworm_ros.core.axis.loop_process.LoopProcess`, and reads the backend's
    state and diagnostics as from a
    :class:`~piezoworm_ros.core.axis.loop_process.RemoteBackend`; there is no process.
    """

    #: The loop process' id in the node's diagnostics: none, the device closes the loop.
    pid = 'none (the device closes the loop)'

    def __init__(self, loop: StreamingLoop) -> None:
        self.loop = loop
        self.proc = self          # ``proc.poll()``: no exit status, nothing ended
        self.closed = False
        self._final: str | None = None

    def poll(self) -> None:
        """Return no exit status: there is no process."""
        return None

    @property
    def alive(self) -> bool:
        """Whether the stream is there: configured, and its thread running while active."""
        loop = self.loop
        return not self.closed and (loop.lifecycle_state != 'active' or loop.running)

    @property
    def lifecycle_state(self) -> str:
        """Return the device channel's lifecycle state (as a backend's)."""
        return self._final or self.loop.lifecycle_state

    def request(self, kind: str, *args: Any, timeout: float = 5.0) -> Any:
        """
        Run a lifecycle request of the node: ``activate`` (ROS minus monotonic, s), ``deactivate``.

        ``activate`` with None (the node on ``use_sim_time``) is refused: the streaming
        device publishes no clock.
        """
        loop = self.loop
        if kind == 'activate':
            offset = args[0] if args else 0.0
            if offset is None:
                raise BackendError('use_sim_time: a device that closes the loop (device.control '
                                   'device) runs in real time and publishes no /clock; use '
                                   'device.control host with the lockstep emulator')
            loop.ros_minus_clock_ns = int(round(offset * 1e9))
            loop.accepting = True
            return loop.start(timeout=timeout)
        if kind == 'deactivate':
            return loop.stop()
        raise BackendError(f'stream: unknown request {kind!r}')

    def close(self, kind: str = 'exit', timeout: float = 2.0) -> str:
        """Stop the stream (the device disarms: clamp 0 V) and end the session."""
        if not self.closed:
            self.closed = True
            self.loop.close()
        return self.loop.lifecycle_state

    # -- the backend's view -------------------------------------------------------------
    def diagnostics(self) -> dict[str, str]:
        """Return the link's and the stream's figures for ``/diagnostics``."""
        out = dict(self.loop.transport.diagnostics())
        out.update({f'stream {k.replace("_", " ")}': v for k, v in self.loop.info.items()})
        return out

    def ended(self, state: str) -> None:
        """Record the channel's state after the node ended the stream."""
        self._final = state

    def apply_setting(self, key: str, value: Any) -> None:
        """Refuse: the device's settings are read at startup only."""
        raise ParameterError(f'device.{key} is read at startup only')

    def call(self, method: str, *args: Any) -> Any:
        """Refuse: there is no backend object on the host."""
        raise BackendError(f'{method}: the device closes the loop; no backend on the host')
