"""
The stage's I/O device in Python: ROS-free, built on the core's plant and protocol.

It speaks ``docs/device_protocol.md`` exactly: one device with one or two named channels,
each an encoder counter with an index mark and two analogue outputs driving the core's
simulated plant (the parameters of the sim backend; with two channels the first is the
lower axis and its slide carries the second:
:func:`~piezoworm_ros.core.simulation.lower_axis_plant`).

Pacing: ``realtime`` takes a tick every 1/sample_rate of wall-clock time (the device is the
clock, as deployed); ``lockstep`` takes the next tick when every armed channel's COMMAND for
the current one has arrived (re-sending the SAMPLE every 1 ms until it has), which makes
functional tests deterministic and independent of machine load. With no channel armed,
ticks follow the wall clock in both modes. The watchdog always counts wall-clock time.

With a :attr:`DeviceEmulator.ros_clock` (lockstep only) the device is the ROS clock, as a
simulator is: its time (tick / sample rate, from 0 at start, continuing through a reboot)
goes out on every tick the clock asks for, before that tick's samples.

Every event is one JSON object per line on stdout (``{"t": s, "tick": n, "event": ...}``):
started, hello, configured, armed, disarmed, fault_cleared, watchdog_trip (with
``since_last_command_ms``), fault, late_commands, foreign_frames, bad_frames, reboot,
stall, busy, silence, overrun, injected, state, error, stopped; in streaming mode also
stream_configured, underrun, link_hold, safe_state, loop_fault, resumed, homing,
stream_command, block_refused, late_blocks, duplicate_blocks, refused_blocks, starve,
clock_slip.

Streaming mode (:mod:`.streaming`): a channel configured with STREAM_CONFIG runs the core's
AxisLoop on its plant; while no channel is armed per tick the device runs its ticks a
batch at a time (``realtime``: on the wall clock, catching up to
:data:`MAX_STREAM_CATCH_UP` behind, then letting its tick clock slip; ``lockstep``: each
batch once the hosts acknowledged the previous one).
"""

from __future__ import annotations

from dataclasses import replace
import gc
import json
import math
import random
import sys
import time
from typing import Callable, Protocol

import numpy as np
from piezoworm_ros.core.axis.limits import LoopLimits
from piezoworm_ros.core.device import protocol as dp
from piezoworm_ros.core.errors import ParameterError
from piezoworm_ros.core.model.index_mark import DEFAULT_INDEX_POSITION
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.core.simulation import DEFAULT_CARRIED_MASS, lower_axis_plant
from piezoworm_ros.emulator.channel import Channel
from piezoworm_ros.emulator.link import DeviceSocket, LinkFaults
from piezoworm_ros.emulator.streaming import (BUFFER_TICKS, check_stream_config, ConfigRefused,
                                              StreamChannel)

DEFAULT_PORT = 47000
HEARTBEAT_PERIOD = 0.1
LOCKSTEP_RESEND = 1e-3
MAX_CATCH_UP = 0.01           # s of ticks run back to back before the emulator skips ahead
EVENT_SUMMARY_PERIOD = 0.5    # s between late/foreign/bad frame summaries
IDLE_WAKE = 1e-3              # s: with no channel armed the loop wakes this often
FIRMWARE_VERSION = 0x020000
#: s behind its clock a streaming emulator catches up by running batches back to back; beyond
#: it the tick clock slips by the excess. Well inside the stream's lookahead: a device's ticks
#: never run ahead of the grid the host has seen by more than this
MAX_STREAM_CATCH_UP = 0.02
#: s of ticks a streaming emulator runs at most between two checks of the link and hold
#: timeouts (its batches can be longer: a hold begins at most this late)
STREAM_CHECK_PERIOD = 2e-3
#: stream states in which a lockstep device waits for the host's acknowledgement of a batch
_FOLLOWING = (dp.STREAM_IDLE, dp.STREAM_STREAMING, dp.STREAM_HOMING)


class TickClock(Protocol):
    """Where the device's time goes when it is the ROS clock (:mod:`.clock`)."""

    #: the next tick whose time is to be published
    next_tick: int

    def publish(self, tick: int) -> None:
        """Publish the time of ``tick``."""


class DeviceEmulator:
    """
    The device: its channels, the tick loop and the protocol's sessions.

    Its frames come and go through a :class:`DeviceSocket`.

    Parameters
    ----------
    channel_names : list of str
        One or two channel names (the first is the lower axis when there are two).
    port : int
        UDP port on 127.0.0.1 (0: any free port; the ``started`` event names it).
    pace : str
        ``'realtime'`` or ``'lockstep'``.
    params : AxisParameters, optional
        Axis parameters of every channel (defaults: the sim backend's).

    """

    def __init__(self, channel_names: list[str], port: int = DEFAULT_PORT,
                 pace: str = 'realtime', params: AxisParameters | None = None,
                 carried_mass: float = DEFAULT_CARRIED_MASS, seed: int = 0,
                 index_position: float = DEFAULT_INDEX_POSITION,
                 initial_position: float = 0.0,
                 limit_switches: tuple[float, float] = (-math.inf, math.inf),
                 faults: LinkFaults | None = None,
                 protocol_version: int = dp.PROTOCOL_VERSION,
                 layout_hash: int = dp.LAYOUT_HASH, device_id: int = 1,
                 emit: Callable[[dict], None] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not 1 <= len(channel_names) <= 2 or len(set(channel_names)) != len(channel_names):
            raise ParameterError(f'channels: one or two distinct names, got {channel_names!r}')
        for name in channel_names:
            dp._name_bytes(name)
        if pace not in ('realtime', 'lockstep'):
            raise ParameterError(f'pace must be realtime or lockstep, got {pace!r}')
        params = params if params is not None else AxisParameters()
        self.pace = pace
        self.sample_rate = params.sample_rate
        self.protocol_version = protocol_version
        self.layout_hash = layout_hash
        self.device_id = device_id
        self.clock = clock
        self._emit_line = emit if emit is not None else _print_json
        seeds = np.random.SeedSequence(seed).spawn(len(channel_names))
        self.channels = []
        for i, name in enumerate(channel_names):
            p = params
            if len(channel_names) == 2 and i == 0:
                p = replace(params, plant=lower_axis_plant(params, carried_mass))
            self.channels.append(Channel(i, name, p, int(seeds[i].generate_state(1)[0]),
                                         index_position, initial_position, limit_switches))
        self.by_name = {ch.name: ch for ch in self.channels}
        # the first channel loop built in a process costs tens of ms (kernels, caches): paid
        # here, on a scratch channel, not when a host configures one while another streams
        scratch = Channel(0, 'warm-up', params, 0, index_position, initial_position)
        warm = StreamChannel(scratch, dp.StreamConfig(), params, LoopLimits(), 0,
                             lambda *args, **values: None)
        warm.run(dp.BATCH_TICKS)
        self.random = random.Random(seed)
        self.link = DeviceSocket(port, faults if faults is not None else LinkFaults(),
                                 self.random, clock)
        self.port = self.link.port
        self.crc_errors = 0
        self.bad_frames = 0
        self.clock_slip = 0.0         # s the streaming tick clock slipped behind real time
        self._reported_slip = 0.0
        self.max_lateness = 0.0       # s, the latest a batch ran behind its clock
        self.starved_blocks = 0       # blocks ignored under the ``starve`` fault injection
        self._reported_bad = 0
        self._stop = False
        #: publishes the device time on /clock (``--clock``), or None
        self.ros_clock: TickClock | None = None
        now = clock()
        self.t_start = now
        self.tick = 0
        #: How the device loop is scheduled (the program sets it: SCHED_FIFO when allowed)
        self.scheduling = 'SCHED_OTHER'
        self._boot(now)

    # -- lifecycle -------------------------------------------------------------------
    def _boot(self, now: float) -> None:
        self.boot_id = random.SystemRandom().randrange(1, 1 << 32)
        if self.ros_clock is not None:
            # the device is the ROS clock: its time goes on through a reboot
            self.t0 = now - self.tick / self.sample_rate
        else:
            self.t0 = now
            self.tick = 0
        self.tick_time = now
        self.clock_slip = self._reported_slip = 0.0    # since power-up
        self.next_heartbeat = now
        self.next_summary = now + EVENT_SUMMARY_PERIOD
        self.last_sample_sent = now
        for ch in self.channels:
            ch.power_up()

    def stop(self) -> None:
        """Make :meth:`run` return (from a signal handler or another thread)."""
        self._stop = True

    def emit(self, event: str, **values) -> None:
        """One JSON event line."""
        record = {'t': round(self.clock() - self.t_start, 6), 'tick': self.tick,
                  'event': event}
        record.update(values)
        self._emit_line(record)

    def reboot(self, now: float) -> None:
        """Power-cycle: a new boot id, every channel powered up again (sessions lost)."""
        self._boot(now)
        self.emit('reboot', boot_id=self.boot_id)

    def run(self, poll: Callable[[float], None] | None = None) -> None:
        """
        Run the device loop until :meth:`stop`.

        ``poll(now)`` runs at the top of every pass, between ticks: the hook of the run-time
        commands (:class:`~piezoworm_ros.emulator.commands.CommandInterpreter`).
        """
        self.emit('started', port=self.port, pace=self.pace, sample_rate=self.sample_rate,
                  channels=[ch.name for ch in self.channels], boot_id=self.boot_id,
                  protocol_version=self.protocol_version,
                  layout_hash=f'{self.layout_hash:#010x}',
                  index_position=self.channels[0].mark.position,
                  scheduling=self.scheduling)
        while not self._stop:
            now = self.clock()
            if poll is not None:
                poll(now)
            if self._streaming():
                # what came while the emulator itself was held up is not the host's silence
                self._receive(0.0)
            self._check_watchdogs(now)
            self.link.flush_delayed(now)
            if self._streaming():
                if self._stream_due(now):
                    self._advance_stream(now)
                    self._receive(0.0)
                    continue
                if self.pace == 'lockstep' and now - self.last_sample_sent >= LOCKSTEP_RESEND:
                    self._resend_batches(now)
                self._receive(max(0.0, min(self._stream_wait(now), 0.002)))
                continue
            if self._tick_due(now):
                self._advance_tick(now)
                self._receive(0.0)      # even when behind: never starve the host's frames
                continue
            if self.pace == 'lockstep' and now - self.last_sample_sent >= LOCKSTEP_RESEND:
                self._resend_samples(now)
            if not any(ch.ticking for ch in self.channels):
                # nothing streams: run the ticks in small bursts (frames still wake it)
                wait = max(self._next_tick_time() - now, IDLE_WAKE)
            elif self.pace == 'realtime':
                wait = self._next_tick_time() - now
            else:
                wait = LOCKSTEP_RESEND
            self._receive(max(0.0, min(wait, 0.002)))
        self.emit('stopped')
        self.link.close()

    # -- ticks -----------------------------------------------------------------------
    def _next_tick_time(self) -> float:
        return self.t0 + (self.tick + 1) / self.sample_rate

    def _wall_paced(self) -> bool:
        """Ticks follow the wall clock: realtime, or lockstep with no channel armed."""
        return self.pace == 'realtime' or not any(ch.ticking for ch in self.channels)

    def _tick_due(self, now: float) -> bool:
        if self._wall_paced():
            return now >= self._next_tick_time()
        return all(ch.commanded_tick == self.tick for ch in self.channels if ch.ticking)

    def _advance_tick(self, now: float) -> None:
        behind = now - self._next_tick_time()
        skipped = 0
        if behind > MAX_CATCH_UP and self._wall_paced():
            # The emulator itself fell behind (machine load, a stall): run the missed
            # ticks' physics with the outputs held, without their SAMPLEs.
            skipped = int(behind * self.sample_rate)
            for _ in range(min(skipped, 1000)):
                for ch in self.channels:
                    if ch.stream is None:
                        ch.step(self.sample_rate)
            for ch in self.channels:
                if ch.stream is not None:
                    ch.stream.run(skipped)   # the loop's ticks stay the device's ticks
            self.tick += skipped
            if self.pace == 'realtime':
                self.emit('overrun', skipped_ticks=skipped, behind_ms=round(behind * 1e3, 3))
        self._step_channels(1)
        self.tick += 1
        self.tick_time = now
        if self.pace == 'lockstep':
            self.t0 = now - self.tick / self.sample_rate
        clock = self.ros_clock
        if clock is not None and self.tick >= clock.next_tick:
            clock.publish(self.tick)     # before the tick's samples: never behind them
        for ch in self.channels:
            if ch.ticking:
                self._send_sample(ch)
        self._after_stream_ticks(0.0)
        self.last_sample_sent = now
        if now >= self.next_heartbeat:
            self.next_heartbeat = now + HEARTBEAT_PERIOD
            for ch in self.channels:
                if ch.token and not ch.armed and ch.stream is None:
                    self._send(ch, dp.Heartbeat(ch.status(), ch.fault, ch.late, ch.foreign,
                                                self.crc_errors))
        if now >= self.next_summary:
            self.next_summary = now + EVENT_SUMMARY_PERIOD
            self._summaries()

    def _send_sample(self, ch: Channel) -> None:
        ch.seq_out = (ch.seq_out + 1) & 0xFFFFFFFF
        ch.last_latched = ch.latch()
        data = dp.encode_sample(ch.index, ch.token, ch.seq_out, ch.last_seq_in, self.tick,
                                ch.last_latched, ch.index_count, ch.status(), ch.fault,
                                ch.extender_out, ch.clamp_out, ch.late)
        self.link.transmit(data, ch.address)

    def _resend_samples(self, now: float) -> None:
        for ch in self.channels:
            if ch.ticking and ch.commanded_tick != self.tick:
                ch.seq_out = (ch.seq_out + 1) & 0xFFFFFFFF
                # the same latched count: the tick has not changed
                data = dp.encode_sample(ch.index, ch.token, ch.seq_out, ch.last_seq_in,
                                        self.tick, ch.last_latched, ch.index_count,
                                        ch.status(), ch.fault, ch.extender_out, ch.clamp_out,
                                        ch.late)
                self.link.transmit(data, ch.address)
        self.last_sample_sent = now

    def _summaries(self) -> None:
        for ch in self.channels:
            st = ch.stream
            if st is not None:
                for name, seen in st.reported.items():
                    total = getattr(st, name)
                    if total != seen:
                        self.emit(name, channel=ch.name, new=total - seen, total=total)
                        st.reported[name] = total
            if ch.late != ch.reported_late:
                self.emit('late_commands', channel=ch.name, new=ch.late - ch.reported_late,
                          total=ch.late)
                ch.reported_late = ch.late
            if ch.foreign != ch.reported_foreign:
                self.emit('foreign_frames', channel=ch.name,
                          new=ch.foreign - ch.reported_foreign, total=ch.foreign)
                ch.reported_foreign = ch.foreign
        if self.clock_slip != self._reported_slip:   # one event per period, not per batch
            self.emit('clock_slip', slip_ms=round((self.clock_slip - self._reported_slip) * 1e3,
                                                  3), total_ms=round(self.clock_slip * 1e3, 3))
            self._reported_slip = self.clock_slip
        bad = self.crc_errors + self.bad_frames
        if bad != self._reported_bad:
            self.emit('bad_frames', crc_errors=self.crc_errors, malformed=self.bad_frames)
            self._reported_bad = bad

    # -- watchdog and faults ---------------------------------------------------------
    def timer_now(self) -> float:
        """
        Return the time the streaming timeouts count (s).

        In realtime the device's own time, its ticks (a device's timers run on its clock,
        and a late emulator is not the host's fault); in lockstep the wall clock, since the
        ticks wait for the host.
        """
        return self.tick / self.sample_rate if self.pace == 'realtime' else self.clock()

    def _check_watchdogs(self, now: float) -> None:
        timer = self.timer_now()
        for ch in self.channels:
            st = ch.stream
            if st is not None and ch.armed and st.check_link(timer) == 'safe':
                silent = timer - st.last_heard
                self.latch_fault(ch, dp.FAULT_HOLD_TIMEOUT, value_us=int(silent * 1e6),
                                 text='host silent: hold timeout',
                                 silent_ms=round(silent * 1e3, 3),
                                 hold_timeout_ms=st.config.hold_timeout_us / 1e3)
        for ch in self.channels:
            if ch.ticking and now - ch.last_command > ch.config.watchdog_timeout_us * 1e-6:
                since = now - ch.last_command
                self.latch_fault(ch, dp.FAULT_WATCHDOG, value_us=int(since * 1e6),
                                 text='no COMMAND within the watchdog timeout',
                                 since_last_command_ms=round(since * 1e3, 3),
                                 timeout_ms=ch.config.watchdog_timeout_us / 1e3)

    def latch_fault(self, ch: Channel, code: int, value_us: int = 0, text: str = '',
                    **event) -> None:
        """Safe state (clamp 0 V, extender held or ramped), fault latched, disarmed."""
        was_armed = ch.armed
        ch.armed = False
        ch.clamp_out = 0.0
        if ch.stream is not None:
            # the loop's own safe state: frozen extender, clamp 0 V
            ch.stream.safe_state(text or dp.FAULT_NAMES[code])
            event['stream_state'] = dp.STREAM_STATE_NAMES[ch.stream.state]
        ch.ramp = ch.stream is None and ch.config is not None and \
            ch.config.safe_extender == dp.SAFE_EXTENDER_RAMP
        if code == dp.FAULT_WATCHDOG:
            ch.watchdog_tripped = True
        if ch.fault == dp.FAULT_NONE or code != dp.FAULT_DISARMED:
            ch.fault = code
        name = {dp.FAULT_WATCHDOG: 'watchdog_trip', dp.FAULT_DISARMED: 'disarmed',
                dp.FAULT_HOLD_TIMEOUT: 'safe_state', dp.FAULT_LOOP: 'loop_fault'}.get(
            code, 'fault')
        self.emit(name, channel=ch.name, code=code, reason=dp.FAULT_NAMES[code],
                  was_armed=was_armed, position_m=ch.plant.slide_position, **event)
        if ch.token and code != dp.FAULT_DISARMED:
            self._send(ch, dp.Fault(code, ch.status(), value_us, text[:32]))

    # -- receiving -------------------------------------------------------------------
    def _receive(self, timeout: float) -> bool:
        """Wait up to ``timeout`` for datagrams and handle all that are there."""
        return self.link.receive(timeout, self._handle)

    def _handle(self, data: bytes, address: tuple) -> None:
        now = self.clock()
        if dp.frame_type(data) == dp.COMMAND:
            command = self._decoded(dp.decode_command, data)
            if command is None:
                return
            index, session, seq, _, _, for_tick, ext, clamp = command
            ch = self._session_channel(index, session, seq, address)
            if ch is None or not ch.ticking:
                return
            if for_tick < self.tick:
                ch.late += 1          # never applied late
                return
            if for_tick > self.tick or ch.commanded_tick == self.tick:
                return
            cfg = ch.config
            ch.extender_out = min(max(ext, cfg.extender_min), cfg.extender_max)
            ch.clamp_out = min(max(clamp, cfg.clamp_min), cfg.clamp_max)
            ch.commanded_tick = self.tick
            ch.last_command = now
            return
        frame = self._decoded(dp.decode, data)
        if frame is None:
            return
        message = frame.message
        if isinstance(message, dp.Hello):
            self._hello(frame, address)
            return
        ch = self._session_channel(frame.channel, frame.session, frame.seq, address)
        if ch is None:
            return
        st = ch.stream
        if st is not None and st.in_session:
            st.heard(self.timer_now(), frame.ack)
        if isinstance(message, dp.SetpointBlock):
            self._block(ch, message, self.timer_now())
        elif isinstance(message, dp.StreamCommand):
            self._stream_command(ch, message)
        elif isinstance(message, dp.StreamConfig):
            self._stream_config(ch, message, now)
        elif isinstance(message, dp.Config):
            self._reply(ch, dp.CONFIG, self._configure(ch, message))
        elif isinstance(message, dp.Arm):
            self._reply(ch, dp.ARM, self._arm(ch, now))
        elif isinstance(message, dp.Disarm):
            if ch.armed:
                self.latch_fault(ch, dp.FAULT_DISARMED)
            self._reply(ch, dp.DISARM, dp.RESULT_OK)
        elif isinstance(message, dp.ClearFault):
            self._reply(ch, dp.CLEAR_FAULT, self._clear_fault(ch))

    def _decoded(self, decoder, data: bytes):
        """``decoder(data)``, or None with the bad frame counted (CRC failures apart)."""
        return dp.decode_or_none(decoder, data, self._count_bad_frame)

    def _count_bad_frame(self, crc_failure: bool) -> None:
        if crc_failure:
            self.crc_errors += 1
        else:
            self.bad_frames += 1

    def _session_channel(self, index: int, session: int, seq: int,
                         address: tuple) -> Channel | None:
        """Return the channel if the frame belongs to its session (counted as foreign if not)."""
        if index >= len(self.channels):
            self.bad_frames += 1
            return None
        ch = self.channels[index]
        if not ch.token or session != ch.token or address != ch.address:
            ch.foreign += 1
            return None
        if dp.seq_gap(ch.last_seq_in, seq) < 0:
            return None                      # duplicate or older than one already seen
        ch.last_seq_in = seq
        return ch

    def _hello(self, frame: dp.Frame, address: tuple) -> None:
        hello = frame.message
        ch = self.by_name.get(hello.channel_name)
        result = dp.RESULT_OK
        if hello.protocol_version != self.protocol_version or \
                hello.layout_hash != self.layout_hash:
            result = dp.RESULT_VERSION_MISMATCH
        elif ch is None:
            result = dp.RESULT_UNKNOWN_CHANNEL
        elif ch.armed:
            result = dp.RESULT_CHANNEL_BUSY
        token = 0
        repeated = ch is not None and ch.token != 0 and hello.nonce == ch.hello_nonce \
            and address == ch.address
        probe = bool(hello.flags & dp.HELLO_PROBE)
        if probe:
            # who the device is (its boot id), nothing else: no session opened or changed
            if result == dp.RESULT_CHANNEL_BUSY:
                result = dp.RESULT_OK
        elif repeated:
            # A retransmission of the HELLO that opened this session (the host resends every
            # 50 ms until it reads an answer): the same session again, so that whichever
            # HELLO_ACK the host reads first holds the token the channel keeps.
            result, token = dp.RESULT_OK, ch.token
            if dp.seq_gap(ch.last_seq_in, frame.seq) >= 0:
                ch.last_seq_in = frame.seq
        elif result == dp.RESULT_OK:
            token = self.random.randrange(1, 1 << 32)
            ch.token, ch.address, ch.hello_nonce = token, address, hello.nonce
            ch.seq_out, ch.last_seq_in = 0, frame.seq
            ch.config = None
            ch.late = ch.foreign = ch.reported_late = ch.reported_foreign = 0
            if ch.stream is not None:
                ch.stream.new_session()
        self.emit('hello', channel=hello.channel_name, result=dp.RESULT_NAMES[result],
                  host=f'{address[0]}:{address[1]}', host_version=hello.protocol_version,
                  host_layout_hash=f'{hello.layout_hash:#010x}', repeated=repeated,
                  probe=probe)
        ack = dp.HelloAck(self.protocol_version, result, len(self.channels), 1,
                          self.layout_hash, token, hello.nonce, self.device_id,
                          FIRMWARE_VERSION, self.boot_id, self.sample_rate,
                          1.0 / (ch or self.channels[0]).resolution, hello.channel_name)
        seq = (ch.seq_out + 1) & 0xFFFFFFFF if ch is not None and token else 1
        if ch is not None and token:
            ch.seq_out = seq
        data = dp.encode(dp.Frame(ack, ch.index if ch is not None else 0, token, seq,
                                  frame.seq, self.tick, self.protocol_version))
        self.link.transmit(data, address)

    def _configure(self, ch: Channel, cfg: dp.Config) -> int:
        if ch.armed:
            return dp.RESULT_CHANNEL_BUSY
        ok = (100 <= cfg.watchdog_timeout_us <= 1_000_000
              and 0.0 <= cfg.extender_min <= cfg.extender_max <= 10.0
              and 0.0 <= cfg.clamp_min <= cfg.clamp_max <= 10.0
              and 0.0 < cfg.ramp_rate <= 100.0 and 0.0 <= cfg.extender_safe <= 10.0)
        if not ok:
            self.emit('error', channel=ch.name, reason=f'CONFIG refused: {cfg}')
            return dp.RESULT_BAD_CONFIG
        ch.config = cfg
        ch.stream = None            # per-tick mode from now on
        self.emit('configured', channel=ch.name, watchdog_timeout_ms=cfg.watchdog_timeout_us / 1e3,
                  safe_extender='ramp' if cfg.safe_extender else 'hold')
        return dp.RESULT_OK

    def _arm(self, ch: Channel, now: float) -> int:
        if ch.armed:
            return dp.RESULT_OK
        if ch.stream is not None and ch.stream.in_session:
            if ch.fault != dp.FAULT_NONE or ch.amplifier_fault:
                return dp.RESULT_FAULT_LATCHED
            why = ch.stream.arm(self.timer_now())
            if why:
                self.emit('error', channel=ch.name, reason=f'ARM refused by the loop: {why}')
                return dp.RESULT_REFUSED
            ch.armed = True
            self.emit('armed', channel=ch.name, mode='streaming',
                      position_m=ch.plant.slide_position)
            return dp.RESULT_OK
        if ch.config is None:
            return dp.RESULT_NOT_CONFIGURED
        if ch.fault != dp.FAULT_NONE or ch.amplifier_fault:
            return dp.RESULT_FAULT_LATCHED
        ch.armed = True
        ch.ramp = False
        ch.last_command = now
        ch.commanded_tick = -1
        ch.mark.rearm()
        self.emit('armed', channel=ch.name, position_m=ch.plant.slide_position)
        return dp.RESULT_OK

    def _clear_fault(self, ch: Channel) -> int:
        if ch.amplifier_fault:
            return dp.RESULT_CAUSE_PRESENT
        if ch.fault != dp.FAULT_NONE or ch.watchdog_tripped:
            self.emit('fault_cleared', channel=ch.name, code=ch.fault)
        ch.fault = dp.FAULT_NONE
        ch.watchdog_tripped = False
        return dp.RESULT_OK

    def _reply(self, ch: Channel, request: int, result: int) -> None:
        self._send(ch, dp.Reply(request, result, ch.status()))

    # -- streaming -------------------------------------------------------------------
    def _streaming(self) -> bool:
        """Tell whether the ticks run in batches: a channel streams, none is armed per tick."""
        return any(ch.stream is not None for ch in self.channels) and \
            not any(ch.ticking for ch in self.channels)

    def _stream_chunk(self) -> int:
        """
        Return the ticks to run in one go.

        To the end of the batch of every streaming channel, and ``STREAM_CHECK_PERIOD`` at
        most: the link and hold timeouts are checked between.
        """
        most = max(1, int(round(STREAM_CHECK_PERIOD * self.sample_rate)))
        return max(1, min([most] + [ch.stream.ticks_to_batch_end() for ch in self.channels
                                    if ch.stream is not None]))

    def _awaiting_host(self) -> list[Channel]:
        """Return the armed streaming channels whose host paces a lockstep device."""
        return [ch for ch in self.channels if ch.armed and ch.stream is not None
                and ch.stream.state in _FOLLOWING]

    def _stream_due(self, now: float) -> bool:
        if self.pace == 'lockstep':
            waiting = self._awaiting_host()
            if waiting:
                return all(ch.stream.acked for ch in waiting)
        return now >= self.t0 + (self.tick + self._stream_chunk()) / self.sample_rate

    def _stream_wait(self, now: float) -> float:
        if self.pace == 'lockstep' and self._awaiting_host():
            return LOCKSTEP_RESEND
        return self.t0 + (self.tick + self._stream_chunk()) / self.sample_rate - now

    def advance_batch(self) -> None:
        """
        Check the timeouts and run the next chunk of ticks now (see :meth:`run`).

        For tests that drive a streaming device on its own ticks (with a ``clock`` that
        follows them): no sockets are waited on.
        """
        now = self.clock()
        self._check_watchdogs(now)
        self._advance_stream(now)

    def _advance_stream(self, now: float) -> None:
        chunk = self._stream_chunk()
        behind = now - (self.t0 + (self.tick + chunk) / self.sample_rate)
        if self.pace == 'realtime' and behind > MAX_STREAM_CATCH_UP:
            slip = behind - MAX_STREAM_CATCH_UP
            self.t0 += slip
            self.clock_slip += slip
            behind -= slip
        self._step_channels(chunk)
        self.tick += chunk
        self.tick_time = now
        if self.pace == 'lockstep':
            self.t0 = now - self.tick / self.sample_rate
        lateness = max(0.0, behind) if self.pace == 'realtime' else 0.0
        self.max_lateness = max(self.max_lateness, lateness)
        self._after_stream_ticks(lateness)
        self.last_sample_sent = now
        if now >= self.next_summary:
            self.next_summary = now + EVENT_SUMMARY_PERIOD
            self._summaries()

    def _step_channels(self, n: int) -> None:
        """Run ``n`` ticks: a streaming channel's loop, or the held outputs (per tick)."""
        for ch in self.channels:
            if ch.stream is not None:
                ch.stream.run(n)
            else:
                for _ in range(n):
                    ch.step(self.sample_rate)

    def _after_stream_ticks(self, lateness: float) -> None:
        """Latch the loops' faults; send the batches that are complete."""
        for ch in self.channels:
            st = ch.stream
            if st is None:
                continue
            if ch.armed and st.fault:
                self.latch_fault(ch, dp.FAULT_LOOP, text=st.fault[:32], loop_reason=st.fault)
            st.lateness_us = int(lateness * 1e6)
            while st.batch_ready:
                self._send_batch(ch)

    def _send_batch(self, ch: Channel) -> None:
        st = ch.stream
        batch = st.batch(ch.fault, ch.status(), self.crc_errors, ch.foreign,
                         min(int(self.clock_slip * 1e6), 0xFFFFFFFF))
        if not st.in_session:
            return
        st.last_batch = batch
        ch.seq_out = (ch.seq_out + 1) & 0xFFFFFFFF
        st.last_batch_frame_seq = ch.seq_out
        st.acked = False
        self.link.transmit(dp.encode(dp.Frame(batch, ch.index, ch.token, ch.seq_out,
                                              ch.last_seq_in, self.tick,
                                              flags=self._batch_flags)), ch.address)

    @property
    def _batch_flags(self) -> int:
        """Return the header flags of a batch: a lockstep device waits for the answer, so asks."""
        return dp.FLAG_ACK_REQUEST if self.pace == 'lockstep' else 0

    def _resend_batches(self, now: float) -> None:
        """Lockstep: the last batch again (same batch_seq) to a host that did not answer it."""
        for ch in self._awaiting_host():
            st = ch.stream
            if not st.acked and st.last_batch is not None:
                self._send(ch, st.last_batch, self._batch_flags)
        self.last_sample_sent = now

    def _stream_config(self, ch: Channel, message: dp.StreamConfig, now: float) -> None:
        result, field, text = dp.RESULT_OK, 0, ''
        try:
            if ch.ticking:
                raise ConfigRefused(dp.RESULT_CHANNEL_BUSY, '', 'armed in per-tick mode')
            params, limits = check_stream_config(message, self.sample_rate, ch.params)
            if ch.stream is None:
                ch.stream = StreamChannel(ch, message, params, limits, self.tick, self.emit)
                # the loop just built (numba, numpy) out of the collector's reach: a full
                # collection while streaming would stop the ticks for tens of ms
                gc.collect()
                gc.freeze()
            else:
                ch.stream.reconfigure(message, params, limits, ch.armed)
            ch.stream.in_session = True
            self.emit('stream_configured', channel=ch.name, batch_ticks=message.batch_ticks,
                      link_timeout_ms=message.link_timeout_us / 1e3,
                      hold_timeout_ms=message.hold_timeout_us / 1e3,
                      require_homing=bool(message.require_homing), armed=ch.armed)
        except ConfigRefused as exc:
            result, field, text = exc.result, exc.field, exc.text
            self.emit('error', channel=ch.name, reason=f'STREAM_CONFIG refused: {text}')
        st = ch.stream
        self._send(ch, dp.StreamConfigAck(
            result, st.state if st is not None else dp.STREAM_SAFE, field,
            st.config.batch_ticks if st is not None else message.batch_ticks,
            dp.BLOCK_TICKS, BUFFER_TICKS, text[:48]))

    def _block(self, ch: Channel, message: dp.SetpointBlock, now: float) -> None:
        st = ch.stream
        if st is None or not st.in_session:
            self.bad_frames += 1            # not in streaming mode: nothing to apply it to
            return
        if not ch.armed:
            st.refused_blocks += 1
            return
        if st.block(message, now) == 'starved':
            self.starved_blocks += 1

    def _stream_command(self, ch: Channel, message: dp.StreamCommand) -> None:
        st = ch.stream
        if st is None or not st.in_session or not ch.armed:
            answer = dp.StreamResult(message.request_id, message.command,
                                     dp.RESULT_WRONG_MODE, self.tick, 0,
                                     'not armed in streaming mode')
        else:
            answer = st.command(message)
            self.emit('stream_command', channel=ch.name,
                      command=dp.COMMAND_NAMES[message.command],
                      result=dp.RESULT_NAMES[answer.result], reason=answer.text)
        self._send(ch, answer)

    # -- sending ---------------------------------------------------------------------
    def _send(self, ch: Channel, message: dp.Message, flags: int = 0) -> None:
        ch.seq_out = (ch.seq_out + 1) & 0xFFFFFFFF
        data = dp.encode(dp.Frame(message, ch.index, ch.token, ch.seq_out, ch.last_seq_in,
                                  self.tick, flags=flags))
        self.link.transmit(data, ch.address)


def _print_json(record: dict) -> None:
    sys.stdout.write(json.dumps(record) + '\n')
    sys.stdout.flush()
