"""
The streaming mode of one emulated channel: the core's AxisLoop run on the device's ticks.

The device closes the loop (docs/device_protocol.md, section 9): a :class:`StreamChannel`
holds an :class:`~piezoworm_ros.core.axis.loop.AxisLoop` whose backend is the channel's own
plant I/O (:class:`ChannelBackend`: its plant, encoder, index mark and limit switches, with the
simulated backend's compiled closed-loop kernel), and steps it with ``AxisLoop.step`` on the
device's tick grid. Setpoint blocks become the loop's streamed trajectory, the batches are
read back from the loop's sample stream, and the contract when setpoints stop (underrun,
link hold, safe state) is kept here. The :class:`~piezoworm_ros.emulator.device.DeviceEmulator`
owns the timing and the sockets; this module never reads a clock, it is told the time.
"""

from __future__ import annotations

from dataclasses import fields, replace
import math
from typing import Callable

import numpy as np
from piezoworm_ros.core.axis.homing import FAILED, HOMED, HomingSettings, SEARCHING, STOPPING
from piezoworm_ros.core.axis.limits import LoopLimits
from piezoworm_ros.core.axis.loop import AxisLoop
from piezoworm_ros.core.axis.supervisor import MotionRefused
from piezoworm_ros.core.backends.base import HookResult, Reading
from piezoworm_ros.core.backends.sample_batch import run_samples_per_sample, SampleRun
from piezoworm_ros.core.backends.sim import SimulatedBackend
from piezoworm_ros.core.device import protocol as dp
from piezoworm_ros.core.errors import PiezowormError
from piezoworm_ros.core.model.params import (AxisParameters, RegulatorParameters,
                                             SupervisorParameters)

#: Ticks of setpoints left at which a stream without END counts as run dry: the stop ramp
#: starts there, from the setpoints' own position and velocity (the reference estimates the
#: velocity over 1 ms on either side).
UNDERRUN_MARGIN_TICKS = 10
#: How far ahead of its current tick the device queues setpoints (ticks).
BUFFER_TICKS = 10_000
#: The longest run of the loop in one go (s): the emulator's chunks are never longer, and one
#: ``AxisLoop.step`` then runs a chunk as one batch
STEP_PERIOD = 0.01
LINK_TIMEOUT_RANGE_US = (1_000, 10_000_000)
HOLD_TIMEOUT_RANGE_US = (0, 60_000_000)
_HOMING_PHASES = {SEARCHING: dp.HOMING_SEARCHING, STOPPING: dp.HOMING_STOPPING,
                  HOMED: dp.HOMING_HOMED, FAILED: dp.HOMING_FAILED}
_HELD = (dp.STREAM_UNDERRUN, dp.STREAM_LINK_HOLD)
_CONFIG_FIELDS = [f.name for f in fields(dp.StreamConfig)]


class ConfigRefused(Exception):
    """A STREAM_CONFIG the device cannot run: the result code, the field index, why."""

    def __init__(self, result: int, field: str, text: str) -> None:
        super().__init__(text)
        self.result = result
        self.field = _CONFIG_FIELDS.index(field) + 1 if field in _CONFIG_FIELDS else 0
        self.text = text


def check_stream_config(message: dp.StreamConfig, sample_rate: float,
                        channel_params: AxisParameters) -> tuple[AxisParameters, LoopLimits]:
    """
    Check a STREAM_CONFIG as the device does; return the loop's parameters and limits.

    Parameters
    ----------
    message : StreamConfig
        The decoded message.
    sample_rate : float
        The device's tick rate (Hz).
    channel_params : AxisParameters
        The channel's own model (plant, amplifiers, encoder), which the loop keeps.

    Returns
    -------
    tuple
        ``(AxisParameters, LoopLimits)`` for the AxisLoop.

    Raises
    ------
    ConfigRefused
        With the result code and the offending field.

    """
    if message.sample_rate != sample_rate:
        raise ConfigRefused(dp.RESULT_UNSUPPORTED, 'sample_rate',
                            f'sample_rate {message.sample_rate:g} Hz: the device runs at '
                            f'{sample_rate:g} Hz')
    if not 1 <= message.batch_ticks <= dp.BATCH_TICKS:
        raise ConfigRefused(dp.RESULT_BAD_CONFIG, 'batch_ticks',
                            f'batch_ticks must be 1-{dp.BATCH_TICKS}')
    for name, (low, high) in (('link_timeout_us', LINK_TIMEOUT_RANGE_US),
                              ('hold_timeout_us', HOLD_TIMEOUT_RANGE_US)):
        if not low <= getattr(message, name) <= high:
            raise ConfigRefused(dp.RESULT_BAD_CONFIG, name, f'{name} must be {low}-{high}')
    built = []
    for prefix, cls in (('regulator', RegulatorParameters),
                        ('supervisor', SupervisorParameters), ('limit', LoopLimits)):
        values = message.group(prefix)
        try:
            built.append(cls(**values))
        except (PiezowormError, ValueError, TypeError) as exc:
            text = str(exc)
            # the classes name the field first ('supervisor.upper_limit: ...', 'max_velocity:')
            field = next((f'{prefix}_{n}' for n in sorted(values, key=len, reverse=True)
                          if n in text.split(':')[0]), '')
            raise ConfigRefused(dp.RESULT_BAD_CONFIG, field, text) from None
    regulator, supervisor, limits = built
    params = replace(channel_params, regulator=regulator, supervisor=supervisor)
    return params, limits


class ChannelBackend(SimulatedBackend):
    """
    The channel's plant I/O as an axis backend: the loop drives the emulator's own plant.

    The encoder counts from where the channel powered up (the count offset), the index mark
    and the limit switches are the channel's; ``stuck`` (fault injection) freezes the reading,
    which the compiled kernel cannot do, so the loop then runs sample by sample.
    """

    def __init__(self, channel) -> None:
        self.channel = channel
        super().__init__(seed=0, limit_switches=channel.limit_switches)

    def _on_configure(self, params: AxisParameters, sample_rate: float | None) -> HookResult:
        ch = self.channel
        self.plant = ch.plant
        self.mark = ch.mark
        self._resolution = params.encoder.resolution
        self._noise_std = params.encoder.noise_std
        self._rng = ch.rng
        self._refill_noise()
        self.zero = ch.count_offset * self._resolution
        self._last_clamp_signal = ch.clamp_out
        return HookResult.success()

    def _read(self, t: float) -> Reading:
        stuck = self.channel.stuck_count
        if stuck is not None:
            return Reading(stuck * self._resolution, 0, self.plant.clamp_voltage)
        return super()._read(t)

    def run_samples(self, t0: float, sample_time: float, references: np.ndarray,
                    controller_state: np.ndarray, controller_params: np.ndarray,
                    error_limit: float, record: np.ndarray | None = None) -> SampleRun:
        """Run the compiled kernel, or sample by sample while the encoder is stuck."""
        if self.channel.stuck_count is not None:
            return run_samples_per_sample(self, t0, sample_time, references, controller_state,
                                          controller_params, error_limit, record)
        return super().run_samples(t0, sample_time, references, controller_state,
                                   controller_params, error_limit, record)


class StreamChannel:
    """
    A channel in streaming mode: its loop, setpoint queue, stream state and counters.

    Parameters
    ----------
    channel : Channel
        The emulated channel (plant, encoder, outputs).
    config : StreamConfig
        The accepted configuration.
    params, limits : AxisParameters, LoopLimits
        From :func:`check_stream_config`.
    tick : int
        The device's next tick: the loop's sample 0 runs at it.
    emit : callable
        ``emit(event, **values)``: the device's JSON events.

    """

    def __init__(self, channel, config: dp.StreamConfig, params: AxisParameters,
                 limits: LoopLimits, tick: int, emit: Callable[..., None]) -> None:
        self.channel = channel
        self.config = config
        self._emit = emit
        self.sample_time = params.sample_time
        self.backend = ChannelBackend(channel)
        self.loop = AxisLoop(self.backend, params, limits,
                             batch_period=STEP_PERIOD,
                             sample_memory=0.05, require_homing=bool(config.require_homing),
                             name=channel.name)
        self.loop.warm_up()
        self.loop.step(0)                 # activate; holds where the slide is
        self.tick0 = tick                 # device tick of the loop's sample 0
        self.loop.trigger_fault('not armed')
        self.state = dp.STREAM_SAFE
        self.buffer_end_tick = tick - 1
        self.ended = True                 # the queue ends with END (no underrun at its end)
        self.last_block_seq = 0
        self.any_block = False
        self.late_blocks = self.duplicate_blocks = self.refused_blocks = 0
        self.underruns = 0
        self.batch_seq = 0
        self.batch_first = tick           # first tick of the batch being filled
        self.last_batch_frame_seq = 0     # header seq of the last batch sent
        self.acked = True                 # the host acknowledged the last batch
        self.last_heard = math.nan        # device time of the host's last valid frame
        self.starve_until = -math.inf     # fault injection: blocks ignored until then
        self.lateness_us = 0
        self.results: dict[int, dp.StreamResult] = {}
        self.reported = {'late_blocks': 0, 'duplicate_blocks': 0, 'refused_blocks': 0}
        self.last_batch: dp.SampleBatch | None = None
        #: a STREAM_CONFIG came in the current session: batches go to its host
        self.in_session = True

    def new_session(self) -> None:
        """Start a new session (a HELLO): counters from 0, batches after its STREAM_CONFIG."""
        self.in_session = False
        self.any_block = False
        self.last_block_seq = 0
        self.late_blocks = self.duplicate_blocks = self.refused_blocks = 0
        self.underruns = 0
        self.batch_seq = 0
        self.last_batch = None
        self.results = {}
        self.reported = dict.fromkeys(self.reported, 0)
        self.last_heard = math.nan

    # -- time -----------------------------------------------------------------------
    @property
    def next_tick(self) -> int:
        """Return the next tick the loop runs."""
        return self.tick0 + self.loop._k

    def _loop_time(self, tick: int) -> float:
        return (tick - self.tick0) * self.sample_time

    def ticks_to_batch_end(self) -> int:
        """
        Ticks left to run in this go: to the end of the batch being filled.

        One batch per go: a batch's header (stream state, homing phase, flags) is the state
        right after its last tick, so a homing run's new zero never shows in the header of a
        batch whose samples are in the old frame.
        """
        return self.batch_first + self.config.batch_ticks - self.next_tick

    @property
    def batch_ready(self) -> bool:
        """Say whether a whole batch has been run and not yet sent."""
        return self.next_tick - self.batch_first >= self.config.batch_ticks

    # -- configuration and arming -----------------------------------------------------
    def reconfigure(self, config: dp.StreamConfig, params: AxisParameters,
                    limits: LoopLimits, armed: bool) -> None:
        """Take over new loop settings (without a jump); timing only while disarmed."""
        if armed:
            for name in ('batch_ticks', 'link_timeout_us', 'hold_timeout_us'):
                if getattr(config, name) != getattr(self.config, name):
                    raise ConfigRefused(dp.RESULT_CHANNEL_BUSY, name,
                                        f'{name} cannot change while armed')
        self.loop.set_controller_parameters(params)
        self.loop.set_limits(limits)
        self.loop.require_homing = bool(config.require_homing)
        self.config = config

    def arm(self, now: float) -> str:
        """Leave the safe state: hold where the slide is, empty queue; '' or why not."""
        try:
            self.loop.reset_fault()
            self.loop.set_enabled(True)
        except (MotionRefused, PiezowormError) as exc:
            return str(exc)
        self.state = dp.STREAM_IDLE
        self._empty_queue()
        self.last_heard = now
        self.acked = True
        return ''

    def safe_state(self, reason: str) -> None:
        """Clamp 0 V, extender held, loop frozen (the loop's fault); the queue emptied."""
        self.loop.trigger_fault(reason)     # a fault already there stays the reason
        self.state = dp.STREAM_SAFE
        self._empty_queue()

    def _empty_queue(self) -> None:
        self.buffer_end_tick = self.next_tick - 1
        self.ended = True

    def heard(self, now: float, ack: int) -> None:
        """Note a valid frame from the session's host (``ack``: its header's ack)."""
        self.last_heard = now
        if dp.seq_gap(self.last_batch_frame_seq, ack) >= -1:
            self.acked = True

    # -- the contract when setpoints stop ---------------------------------------------
    def _stop_and_hold(self, state: int, event: str, **values) -> None:
        first = self.loop.stop_motion()
        self.state = state
        self._empty_queue()
        self._emit(event, channel=self.channel.name, stop_tick=self.tick0 + first,
                   position_m=self.loop.snapshot().position,
                   slide_position_m=self.channel.plant.slide_position, **values)

    def check_link(self, now: float) -> str:
        """
        Apply the link and hold timeouts at ``now`` (device time, s).

        Returns ``'safe'`` when the hold timeout expired (the device latches the fault and
        disarms), else ''.
        """
        if self.state == dp.STREAM_SAFE or math.isnan(self.last_heard):
            return ''
        silence = now - self.last_heard
        link = self.config.link_timeout_us * 1e-6
        if silence >= link + self.config.hold_timeout_us * 1e-6:
            return 'safe'
        if silence >= link and self.state != dp.STREAM_LINK_HOLD:
            self._stop_and_hold(dp.STREAM_LINK_HOLD, 'link_hold',
                                silent_ms=round(silence * 1e3, 3),
                                link_timeout_ms=self.config.link_timeout_us / 1e3,
                                was=dp.STREAM_STATE_NAMES[self.state])
        return ''

    # -- setpoint blocks --------------------------------------------------------------
    def block(self, block: dp.SetpointBlock, now: float) -> str:
        """
        Take a SETPOINT_BLOCK by the rules of the spec; return what happened.

        One of ``'applied'``, ``'duplicate'``, ``'late'``, ``'refused'``, ``'starved'``.
        """
        if now < self.starve_until:
            return 'starved'
        if self.any_block and dp.seq_gap(self.last_block_seq, block.block_seq) < 0:
            self.duplicate_blocks += 1
            return 'duplicate'
        next_tick = self.next_tick
        first = block.first_tick
        if first < next_tick:
            self.late_blocks += 1
            return 'late'
        last = first + block.count - 1
        replace_ = bool(block.flags & dp.BLOCK_REPLACE)
        queued = self.state == dp.STREAM_STREAMING and self.buffer_end_tick >= next_tick
        ok = (self.state in (dp.STREAM_IDLE, dp.STREAM_STREAMING)
              and last - next_tick <= BUFFER_TICKS
              and (not queued or (first <= self.buffer_end_tick + 1 if replace_
                                  else first == self.buffer_end_tick + 1)))
        if ok:
            times = (np.arange(block.count) + (first - self.tick0)) * self.sample_time
            try:
                self.loop.send_trajectory(times, block.positions[:block.count],
                                          speed_spare=dp.TICK_SPEED_SPARE)
            except (PiezowormError, ValueError) as exc:
                ok = False
                self._emit('block_refused', channel=self.channel.name,
                           block_seq=block.block_seq, reason=str(exc))
        if not ok:
            self.refused_blocks += 1
            return 'refused'
        self.buffer_end_tick = last
        self.ended = bool(block.flags & dp.BLOCK_END)
        self.last_block_seq = block.block_seq
        self.any_block = True
        self.state = dp.STREAM_STREAMING
        return 'applied'

    # -- commands ---------------------------------------------------------------------
    def command(self, message: dp.StreamCommand) -> dp.StreamResult:
        """Run a STREAM_COMMAND (a repeated request id gets the same result again)."""
        done = self.results.get(message.request_id)
        if done is not None and done.command == message.command:
            return done
        result, text, value = dp.RESULT_OK, '', 0
        tick = self.next_tick
        cmd = message.command
        try:
            if self.state == dp.STREAM_SAFE and cmd != dp.CMD_DISABLE:
                result, text = dp.RESULT_FAULT_LATCHED, 'safe state: re-arm first'
            elif cmd == dp.CMD_STOP:
                tick = self.tick0 + self.loop.stop_motion()
                self.state = dp.STREAM_IDLE
                self._empty_queue()
            elif cmd in (dp.CMD_ENABLE, dp.CMD_DISABLE):
                self.loop.set_enabled(cmd == dp.CMD_ENABLE)
                if cmd == dp.CMD_DISABLE and self.state != dp.STREAM_SAFE:
                    self.state = dp.STREAM_IDLE
                    self._empty_queue()
            elif cmd == dp.CMD_HOME:
                if self.state != dp.STREAM_IDLE or self.buffer_end_tick >= tick:
                    raise MotionRefused('setpoints are queued: stop first')
                velocity, acceleration, travel, offset = message.args
                ticket = self.loop.home(message.direction, HomingSettings(
                    velocity, acceleration, travel, offset))
                value = ticket.homing_id
                self.state = dp.STREAM_HOMING
            elif cmd == dp.CMD_RESUME:
                if self.state not in _HELD:
                    raise MotionRefused(f'nothing to resume from '
                                        f'({dp.STREAM_STATE_NAMES[self.state]})')
                self.state = dp.STREAM_IDLE
                self._empty_queue()
                self._emit('resumed', channel=self.channel.name)
        except (MotionRefused, PiezowormError, ValueError) as exc:
            result, text = dp.RESULT_REFUSED, str(exc)
        answer = dp.StreamResult(message.request_id, cmd, result, tick, value, text[:48])
        self.results = {message.request_id: answer}
        return answer

    # -- running ----------------------------------------------------------------------
    def run(self, n: int) -> None:
        """Run ``n`` ticks of the loop, starting the stop ramp where the stream runs dry."""
        loop = self.loop
        while n > 0:
            m = n
            if self.state == dp.STREAM_STREAMING and not self.ended:
                ahead = self.buffer_end_tick - UNDERRUN_MARGIN_TICKS - self.next_tick + 1
                if ahead <= 0:
                    self.underruns += 1
                    self._stop_and_hold(dp.STREAM_UNDERRUN, 'underrun',
                                        buffer_end_tick=self.buffer_end_tick,
                                        underruns=self.underruns)
                else:
                    m = min(m, ahead)
            loop.step(m)
            n -= m
            if self.state == dp.STREAM_STREAMING and self.ended and \
                    self.next_tick > self.buffer_end_tick:
                self.state = dp.STREAM_IDLE
        snap = loop.snapshot()
        if self.state == dp.STREAM_HOMING and (snap.homing is None or snap.homing.done):
            self.state = dp.STREAM_IDLE
            self._empty_queue()
            if snap.homing is not None:
                self._emit('homing', channel=self.channel.name, phase=snap.homing.phase,
                           message=snap.homing.message, position_m=snap.position)
        self.channel.extender_out = snap.extender_signal
        self.channel.clamp_out = snap.clamp_signal

    @property
    def fault(self) -> str:
        """Return the loop's fault reason, empty if none."""
        return self.loop.snapshot().fault

    def batch(self, fault_code: int, status: int, crc_errors: int, foreign: int,
              slip_us: int) -> dp.SampleBatch:
        """Return the next SAMPLE_BATCH of the ticks run and start the one after it."""
        first = self.batch_first
        count = min(self.next_tick - first, self.config.batch_ticks)
        block = self.loop.samples.read_since(first - self.tick0, count)
        pad = dp.BATCH_TICKS - count
        snap = self.loop.snapshot()
        homing = snap.homing
        flags = (dp.LOOP_ENABLED if snap.enabled else 0) | (dp.LOOP_HOMED if snap.homed else 0)
        self.batch_seq = (self.batch_seq + 1) & 0xFFFFFFFF
        self.batch_first = first + count
        zeros = (0.0,) * pad

        def column(values, cast=float):
            return tuple(values.astype(cast).tolist()) + (zeros if cast is float else (0,) * pad)
        return dp.SampleBatch(
            batch_seq=self.batch_seq, count=count, stream_state=self.state,
            fault_code=fault_code, loop_flags=flags,
            homing_phase=_HOMING_PHASES.get(homing.phase, 0) if homing else dp.HOMING_NONE,
            status=status, homing_id=(homing.homing_id & 0xFFFF) if homing else 0,
            first_tick=first, buffer_end_tick=max(self.buffer_end_tick, 0),
            last_block_seq=self.last_block_seq, late_blocks=self.late_blocks,
            duplicate_blocks=self.duplicate_blocks, refused_blocks=self.refused_blocks,
            foreign_frames=foreign, crc_errors=crc_errors, underruns=self.underruns,
            switch_count=snap.switch_count & 0xFFFFFFFF,
            lateness_us=min(self.lateness_us, 0xFFFFFFFF), clock_slip_us=slip_us,
            homing_index_position=homing.index_position if homing else math.nan,
            position=column(block.position), setpoint=column(block.setpoint),
            extender_signal=column(block.extender_signal),
            clamp_signal=column(block.clamp_signal),
            engaged_clamp=column(block.engaged_clamp, int), mode=column(block.mode, int))
