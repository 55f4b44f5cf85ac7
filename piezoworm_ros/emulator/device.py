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
stall, silence, overrun, injected, state, error, stopped.
"""

from __future__ import annotations

from dataclasses import replace
import json
import math
import random
import sys
import time
from typing import Callable, Protocol

import numpy as np
from piezoworm_ros.core.device import protocol as dp
from piezoworm_ros.core.errors import ParameterError
from piezoworm_ros.core.model.index_mark import DEFAULT_INDEX_POSITION
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.core.simulation import DEFAULT_CARRIED_MASS, lower_axis_plant
from piezoworm_ros.emulator.channel import Channel
from piezoworm_ros.emulator.link import DeviceSocket, LinkFaults

DEFAULT_PORT = 47000
HEARTBEAT_PERIOD = 0.1
LOCKSTEP_RESEND = 1e-3
MAX_CATCH_UP = 0.01           # s of ticks run back to back before the emulator skips ahead
EVENT_SUMMARY_PERIOD = 0.5    # s between late/foreign/bad frame summaries
IDLE_WAKE = 1e-3              # s: with no channel armed the loop wakes this often
FIRMWARE_VERSION = 0x010000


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
        self.random = random.Random(seed)
        self.link = DeviceSocket(port, faults if faults is not None else LinkFaults(),
                                 self.random, clock)
        self.port = self.link.port
        self.crc_errors = 0
        self.bad_frames = 0
        self._reported_bad = 0
        self._stop = False
        #: publishes the device time on /clock (``--clock``), or None
        self.ros_clock: TickClock | None = None
        now = clock()
        self.t_start = now
        self.tick = 0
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
                  index_position=self.channels[0].mark.position)
        while not self._stop:
            now = self.clock()
            if poll is not None:
                poll(now)
            self._check_watchdogs(now)
            self.link.flush_delayed(now)
            if self._tick_due(now):
                self._advance_tick(now)
                self._receive(0.0)      # even when behind: never starve the host's frames
                continue
            if self.pace == 'lockstep' and now - self.last_sample_sent >= LOCKSTEP_RESEND:
                self._resend_samples(now)
            if not any(ch.armed for ch in self.channels):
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
        return self.pace == 'realtime' or not any(ch.armed for ch in self.channels)

    def _tick_due(self, now: float) -> bool:
        if self._wall_paced():
            return now >= self._next_tick_time()
        return all(ch.commanded_tick == self.tick for ch in self.channels if ch.armed)

    def _advance_tick(self, now: float) -> None:
        behind = now - self._next_tick_time()
        skipped = 0
        if behind > MAX_CATCH_UP and self._wall_paced():
            # The emulator itself fell behind (machine load, a stall): run the missed
            # ticks' physics with the outputs held, without their SAMPLEs.
            skipped = int(behind * self.sample_rate)
            for _ in range(min(skipped, 1000)):
                for ch in self.channels:
                    ch.step(self.sample_rate)
            self.tick += skipped
            if self.pace == 'realtime':
                self.emit('overrun', skipped_ticks=skipped, behind_ms=round(behind * 1e3, 3))
        for ch in self.channels:
            ch.step(self.sample_rate)
        self.tick += 1
        self.tick_time = now
        if self.pace == 'lockstep':
            self.t0 = now - self.tick / self.sample_rate
        clock = self.ros_clock
        if clock is not None and self.tick >= clock.next_tick:
            clock.publish(self.tick)     # before the tick's samples: never behind them
        for ch in self.channels:
            if ch.armed:
                self._send_sample(ch)
        self.last_sample_sent = now
        if now >= self.next_heartbeat:
            self.next_heartbeat = now + HEARTBEAT_PERIOD
            for ch in self.channels:
                if ch.token and not ch.armed:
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
            if ch.armed and ch.commanded_tick != self.tick:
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
            if ch.late != ch.reported_late:
                self.emit('late_commands', channel=ch.name, new=ch.late - ch.reported_late,
                          total=ch.late)
                ch.reported_late = ch.late
            if ch.foreign != ch.reported_foreign:
                self.emit('foreign_frames', channel=ch.name,
                          new=ch.foreign - ch.reported_foreign, total=ch.foreign)
                ch.reported_foreign = ch.foreign
        bad = self.crc_errors + self.bad_frames
        if bad != self._reported_bad:
            self.emit('bad_frames', crc_errors=self.crc_errors, malformed=self.bad_frames)
            self._reported_bad = bad

    # -- watchdog and faults ---------------------------------------------------------
    def _check_watchdogs(self, now: float) -> None:
        for ch in self.channels:
            if ch.armed and now - ch.last_command > ch.config.watchdog_timeout_us * 1e-6:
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
        ch.ramp = ch.config is not None and ch.config.safe_extender == dp.SAFE_EXTENDER_RAMP
        if code == dp.FAULT_WATCHDOG:
            ch.watchdog_tripped = True
        if ch.fault == dp.FAULT_NONE or code != dp.FAULT_DISARMED:
            ch.fault = code
        name = {dp.FAULT_WATCHDOG: 'watchdog_trip', dp.FAULT_DISARMED: 'disarmed'}.get(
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
            if ch is None or not ch.armed:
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
        if isinstance(message, dp.Config):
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
        if repeated:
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
        self.emit('hello', channel=hello.channel_name, result=dp.RESULT_NAMES[result],
                  host=f'{address[0]}:{address[1]}', host_version=hello.protocol_version,
                  host_layout_hash=f'{hello.layout_hash:#010x}', repeated=repeated)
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
        self.emit('configured', channel=ch.name, watchdog_timeout_ms=cfg.watchdog_timeout_us / 1e3,
                  safe_extender='ramp' if cfg.safe_extender else 'hold')
        return dp.RESULT_OK

    def _arm(self, ch: Channel, now: float) -> int:
        if ch.armed:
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

    # -- sending ---------------------------------------------------------------------
    def _send(self, ch: Channel, message: dp.Message) -> None:
        ch.seq_out = (ch.seq_out + 1) & 0xFFFFFFFF
        data = dp.encode(dp.Frame(message, ch.index, ch.token, ch.seq_out, ch.last_seq_in,
                                  self.tick))
        self.link.transmit(data, ch.address)


def _print_json(record: dict) -> None:
    sys.stdout.write(json.dumps(record) + '\n')
    sys.stdout.flush()
