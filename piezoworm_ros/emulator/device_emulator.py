"""
``piezoworm_device_emulator``: the stage's I/O device in Python, over UDP on 127.0.0.1.

It speaks ``docs/device_protocol.md`` exactly: one device with one or two named channels,
each an encoder counter with an index mark and two analogue outputs driving the core's
simulated plant (the parameters of the sim backend; with two channels the first is the
lower axis and its slide carries the second:
:func:`~piezoworm_ros.core.model.simulation.lower_axis_plant`).

Pacing: ``--pace realtime`` takes a tick every 1/sample_rate of wall-clock time (the device
is the clock, as deployed); ``--pace lockstep`` takes the next tick when every armed
channel's COMMAND for the current one has arrived (re-sending the SAMPLE every 1 ms until
it has), which makes functional tests deterministic and independent of machine load. With
no channel armed, ticks follow the wall clock in both modes. The watchdog always counts
wall-clock time.

``--clock`` (lockstep only) makes the device the ROS clock, as a simulator is: it publishes
its time (tick / sample rate, from 0 at start, continuing through a reboot) on ``/clock``
every ``--clock-period`` of device time, so nodes on ``use_sim_time`` run on the device's
ticks however fast the host keeps up (the axis nodes then stamp their samples with the
ticks). This is the one part that imports rclpy.

Fault injection, from the command line (``--drop`` ... and ``--at T:COMMAND``) and at run
time (one command per line on stdin): ``drop RATE``, ``corrupt RATE``, ``duplicate RATE``,
``reorder RATE`` (each frame, either direction), ``delay MS`` (device -> host),
``stall MS``, ``silence MS`` (send nothing; 0 ends it), ``reboot``, ``amp_fault CH``,
``amp_ok CH``, ``stuck CH``, ``unstuck CH``, ``report``, ``quit``.

Every event is one JSON object per line on stdout (``{"t": s, "tick": n, "event": ...}``):
started, hello, configured, armed, disarmed, fault_cleared, watchdog_trip (with
``since_last_command_ms``), fault, late_commands, foreign_frames, bad_frames, reboot,
stall, silence, overrun, injected, state, error, stopped.
"""

from __future__ import annotations

import argparse
import collections
from dataclasses import dataclass, fields, replace
import json
import math
import os
import queue
import random
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import Callable

import numpy as np
from piezoworm_ros.core.axis.homing import DEFAULT_INDEX_POSITION, IndexMark
from piezoworm_ros.core.device import protocol as dp
from piezoworm_ros.core.errors import ParameterError, PiezowormError
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.core.model.plant import PiezowormPlant
from piezoworm_ros.core.model.simulation import DEFAULT_CARRIED_MASS, lower_axis_plant

DEFAULT_PORT = 47000
BIND_ADDRESS = '127.0.0.1'
HEARTBEAT_PERIOD = 0.1
LOCKSTEP_RESEND = 1e-3
MAX_CATCH_UP = 0.01           # s of ticks run back to back before the emulator skips ahead
EVENT_SUMMARY_PERIOD = 0.5    # s between late/foreign/bad frame summaries
REST_VELOCITY = 1e-12         # m/s: below it a disarmed plant is at rest (not stepped)
IDLE_WAKE = 1e-3              # s: with no channel armed the loop wakes this often
FIRMWARE_VERSION = 0x010000
_NOISE_BLOCK = 4096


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


class Channel:
    """One channel: plant, encoder (with index mark), outputs, session and latched fault."""

    def __init__(self, index: int, name: str, params: AxisParameters, seed: int,
                 index_position: float, initial_position: float,
                 limit_switches: tuple[float, float] = (-math.inf, math.inf)) -> None:
        self.index = index
        self.limit_switches = limit_switches   # (low, high) on the scale, m
        self.name = name
        self.params = params
        self.resolution = params.encoder.resolution
        self.noise_std = params.encoder.noise_std
        self.rng = np.random.default_rng(seed)
        self.noise = np.zeros(_NOISE_BLOCK)
        self.noise_index = _NOISE_BLOCK
        self.safe_extender = params.supervisor.initial_extender_signal
        self.plant = PiezowormPlant(params.plant, params.amplifier, params.sample_time,
                                    extender_signal=self.safe_extender, clamp_signal=0.0)
        # compile (or load) the plant kernel now, not on the first tick
        self.plant.step(self.safe_extender, 0.0)
        self.plant.reset(self.safe_extender, 0.0, slide_position=initial_position)
        self.mark = IndexMark(index_position, self.resolution)
        self.amplifier_fault = False
        self.stuck_count: int | None = None
        self.power_up()

    def power_up(self) -> None:
        """State after power-up: no session, safe outputs, FAULT_POWER_UP latched, counter 0."""
        self.token = 0
        self.address: tuple | None = None
        self.hello_nonce = 0      # the nonce of the HELLO that opened the session
        self.seq_out = 0
        self.last_seq_in = 0
        self.config: dp.Config | None = None
        self.armed = False
        self.fault = dp.FAULT_POWER_UP
        self.watchdog_tripped = False
        self.extender_out = self.safe_extender
        self.clamp_out = 0.0
        self.ramp = False
        self.commanded_tick = -1
        self.last_command = 0.0
        self.late = 0
        self.foreign = 0
        self.reported_late = 0
        self.reported_foreign = 0
        self.stuck_count = None
        self.count_offset = self.raw_count(0.0)
        self.mark.rearm()
        self.index_count = 0
        self.last_latched = 0

    def raw_count(self, noise: float) -> int:
        return int(math.floor((self.plant.slide_position + noise) / self.resolution + 0.5))

    def latch(self) -> int:
        """Latch the encoder count now (noise drawn per latch, as the sim backend)."""
        if self.stuck_count is not None:
            return self.stuck_count
        if self.noise_index >= _NOISE_BLOCK:
            self.noise = self.rng.standard_normal(_NOISE_BLOCK) * self.noise_std
            self.noise_index = 0
        noise = self.noise[self.noise_index]
        self.noise_index += 1
        return self.raw_count(noise) - self.count_offset

    def status(self) -> int:
        s = 0
        if self.armed:
            s |= dp.STATUS_ARMED
        if self.config is not None:
            s |= dp.STATUS_CONFIGURED
        if self.fault != dp.FAULT_NONE:
            s |= dp.STATUS_FAULT_LATCHED
        if self.watchdog_tripped:
            s |= dp.STATUS_WATCHDOG_TRIPPED
        if self.amplifier_fault:
            s |= dp.STATUS_AMPLIFIER_FAULT
        if self.mark.latched:
            s |= dp.STATUS_INDEX_LATCHED
        x = self.plant.slide_position
        if x <= self.limit_switches[0]:
            s |= dp.STATUS_LIMIT_NEGATIVE
        if x >= self.limit_switches[1]:
            s |= dp.STATUS_LIMIT_POSITIVE
        return s

    def at_rest(self) -> bool:
        """Plant still and the amplifiers at their targets: a tick would change nothing."""
        q = self.plant.state
        amp = self.params.amplifier
        return (abs(q[1]) < REST_VELOCITY and abs(q[3]) < REST_VELOCITY
                and abs(q[5]) < REST_VELOCITY
                and abs(q[6] - min(max(self.extender_out * amp.gain, 0.0),
                                   amp.max_output_voltage)) < 1e-9
                and abs(q[7] - min(max(self.clamp_out * amp.gain, 0.0),
                                   amp.max_output_voltage)) < 1e-9)

    def step(self, sample_rate: float) -> None:
        """
        Advance the plant over one tick with the outputs held (the ramp of the safe state).

        A channel that is not armed and at rest is not stepped (nothing would change), which
        keeps an idle emulator cheap.
        """
        if not self.armed and not self.ramp and self.at_rest():
            return
        if self.ramp and self.config is not None:
            target = self.config.extender_safe
            delta = self.config.ramp_rate / sample_rate
            if abs(target - self.extender_out) <= delta:
                self.extender_out, self.ramp = target, False
            else:
                self.extender_out += math.copysign(delta, target - self.extender_out)
        before = self.plant.slide_position
        self.plant.step(self.extender_out, self.clamp_out)
        if self.mark.update(before, self.plant.slide_position):
            self.index_count = self.mark.count - self.count_offset


class DeviceEmulator:
    """
    The device: channels, the UDP socket, the tick loop and the fault injection.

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
        self.faults = faults if faults is not None else LinkFaults()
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
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind((BIND_ADDRESS, port))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.control: queue.SimpleQueue[str] = queue.SimpleQueue()
        self.scheduled: list[tuple[float, str]] = []
        self.crc_errors = 0
        self.bad_frames = 0
        self._reported_bad = 0
        self._delayed: collections.deque = collections.deque()
        self._held: tuple | None = None
        self._stop = False
        self._silent_until = 0.0
        #: publishes the device time on /clock (``--clock``), or None
        self.ros_clock: RosClockPublisher | None = None
        self._boot(clock())

    # -- lifecycle -------------------------------------------------------------------
    def _boot(self, now: float) -> None:
        self.boot_id = random.SystemRandom().randrange(1, 1 << 32)
        self.t_start = getattr(self, 't_start', now)
        if getattr(self, 'ros_clock', None) is not None:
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

    def run(self) -> None:
        """Run the device loop, until :meth:`stop` or a ``quit`` command."""
        self.emit('started', port=self.port, pace=self.pace, sample_rate=self.sample_rate,
                  channels=[ch.name for ch in self.channels], boot_id=self.boot_id,
                  protocol_version=self.protocol_version,
                  layout_hash=f'{self.layout_hash:#010x}',
                  index_position=self.channels[0].mark.position)
        while not self._stop:
            now = self.clock()
            self._poll_control(now)
            self._check_watchdogs(now)
            if self._delayed:
                self._flush_delayed(now)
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
        self.sock.close()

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
        self._transmit(data, ch.address)

    def _resend_samples(self, now: float) -> None:
        for ch in self.channels:
            if ch.armed and ch.commanded_tick != self.tick:
                ch.seq_out = (ch.seq_out + 1) & 0xFFFFFFFF
                # the same latched count: the tick has not changed
                data = dp.encode_sample(ch.index, ch.token, ch.seq_out, ch.last_seq_in,
                                        self.tick, ch.last_latched, ch.index_count,
                                        ch.status(), ch.fault, ch.extender_out, ch.clamp_out,
                                        ch.late)
                self._transmit(data, ch.address)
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
                self._latch_fault(ch, dp.FAULT_WATCHDOG, value_us=int(since * 1e6),
                                  text='no COMMAND within the watchdog timeout',
                                  since_last_command_ms=round(since * 1e3, 3),
                                  timeout_ms=ch.config.watchdog_timeout_us / 1e3)

    def _latch_fault(self, ch: Channel, code: int, value_us: int = 0, text: str = '',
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
        if timeout > 0.0:
            ready, _, _ = select.select([self.sock], [], [], timeout)
            if not ready:
                return False
        got = False
        while True:
            try:
                data, address = self.sock.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                return got
            got = True
            f = self.faults
            if f.drop and self.random.random() < f.drop:
                continue
            if f.corrupt and self.random.random() < f.corrupt:
                data = _corrupted(data, self.random)
            self._handle(data, address, self.clock())

    def _handle(self, data: bytes, address: tuple, now: float) -> None:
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
                self._latch_fault(ch, dp.FAULT_DISARMED)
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
        self._transmit(data, address)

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
        self._transmit(data, ch.address)

    def _transmit(self, data: bytes, address: tuple | None) -> None:
        """Send through the injected link faults (device -> host)."""
        if address is None:
            return
        f = self.faults
        now = self.clock()
        if now < self._silent_until:
            return
        if f.drop and self.random.random() < f.drop:
            return
        if f.corrupt and self.random.random() < f.corrupt:
            data = _corrupted(data, self.random)
        copies = 2 if f.duplicate and self.random.random() < f.duplicate else 1
        if f.reorder and self._held is None and self.random.random() < f.reorder:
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

    def _sendto(self, data: bytes, address: tuple) -> None:
        try:
            self.sock.sendto(data, address)
        except OSError:
            pass    # the host's port is gone (it was killed): the watchdog handles it

    def _flush_delayed(self, now: float) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            _, data, address = self._delayed.popleft()
            self._sendto(data, address)

    # -- control ---------------------------------------------------------------------
    def schedule(self, at: float, command: str) -> None:
        """Run ``command`` ``at`` seconds after start."""
        self.scheduled.append((at, command))
        self.scheduled.sort()

    def _poll_control(self, now: float) -> None:
        while self.scheduled and self.scheduled[0][0] <= now - self.t_start:
            self.command(self.scheduled.pop(0)[1])
        while True:
            try:
                line = self.control.get_nowait()
            except queue.Empty:
                return
            self.command(line)

    def command(self, line: str) -> None:
        """Apply one run-time command: see the module docstring."""
        words = line.split()
        if not words:
            return
        name, args = words[0], words[1:]
        try:
            self._command(name, args)
        except (ValueError, KeyError, IndexError, PiezowormError) as exc:
            self.emit('error', command=line.strip(), reason=str(exc))

    def _command(self, name: str, args: list[str]) -> None:
        now = self.clock()
        if name in ('drop', 'corrupt', 'duplicate', 'reorder', 'delay'):
            value = float(args[0]) * (1e-3 if name == 'delay' else 1.0)
            self.faults = LinkFaults(**{**vars(self.faults), name: value})
            self.emit('injected', **vars(self.faults))
        elif name == 'stall':
            ms = float(args[0])
            self.emit('stall', ms=ms)
            time.sleep(ms * 1e-3)       # everything stops, the socket buffer fills
        elif name == 'silence':
            ms = float(args[0])
            self._silent_until = now + ms * 1e-3
            self.emit('silence', ms=ms)
        elif name == 'reboot':
            self._boot(now)
            self.emit('reboot', boot_id=self.boot_id)
        elif name in ('amp_fault', 'amp_ok', 'stuck', 'unstuck'):
            ch = self.by_name[args[0]]
            if name == 'amp_fault':
                ch.amplifier_fault = True
                self._latch_fault(ch, dp.FAULT_AMPLIFIER, text='amplifier fault input')
            elif name == 'amp_ok':
                ch.amplifier_fault = False
            elif name == 'stuck':
                ch.stuck_count = ch.latch()
            else:
                ch.stuck_count = None
            self.emit('injected', channel=ch.name, what=name)
        elif name == 'report':
            for ch in self.channels:
                self.emit('state', channel=ch.name, position_m=ch.plant.slide_position,
                          velocity=ch.plant.slide_velocity, extender_signal=ch.extender_out,
                          clamp_signal=ch.clamp_out, clamp_voltage=ch.plant.clamp_voltage,
                          armed=ch.armed, fault=ch.fault, late_commands=ch.late,
                          foreign_frames=ch.foreign, crc_errors=self.crc_errors)
        elif name == 'quit':
            self.stop()
        else:
            raise ValueError(f'unknown command {name!r}')


def _corrupted(data: bytes, rng: random.Random) -> bytes:
    """Return ``data`` with one random bit flipped."""
    buf = bytearray(data)
    i = rng.randrange(len(buf))
    buf[i] ^= 1 << rng.randrange(8)
    return bytes(buf)


def _print_json(record: dict) -> None:
    sys.stdout.write(json.dumps(record) + '\n')
    sys.stdout.flush()


def _read_stdin(control: queue.SimpleQueue) -> None:
    for line in sys.stdin:
        control.put(line)


def _parse_pair(text: str) -> tuple[float, float]:
    low, sep, high = text.partition(',')
    pair = (float(low), float(high)) if sep else (math.nan, math.nan)
    if not (pair[0] < pair[1]):
        raise argparse.ArgumentTypeError(f'want LOW,HIGH with LOW < HIGH (m), got {text!r}')
    return pair


def _parse_at(text: str) -> tuple[float, str]:
    at, sep, command = text.partition(':')
    if not sep or not command.strip():
        raise argparse.ArgumentTypeError(f'--at wants T:COMMAND, got {text!r}')
    return float(at), command.strip()


class RosClockPublisher:
    """
    Publish the device time on ``/clock`` (``rosgraph_msgs/Clock``), as a simulator does.

    Parameters
    ----------
    period : float
        Device time between two messages, s.
    sample_rate : float
        The device's tick rate, Hz.

    """

    def __init__(self, period: float, sample_rate: float) -> None:
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'   # never off this machine
        import rclpy
        from rosgraph_msgs.msg import Clock
        self._message = Clock()
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('piezoworm_device_clock', context=self.context)
        self.publisher = self.node.create_publisher(Clock, '/clock', 10)
        self.period_ticks = max(1, int(round(period * sample_rate)))
        self.sample_rate = sample_rate
        self.next_tick = 0

    def publish(self, tick: int) -> None:
        """Publish the time of ``tick`` (exact in integers at an integral rate)."""
        rate = self.sample_rate
        ns = (tick * 10**9 // int(rate) if float(rate).is_integer()
              else round(tick * (1e9 / rate)))
        self._message.clock.sec, self._message.clock.nanosec = divmod(ns, 10**9)
        self.publisher.publish(self._message)
        self.next_tick = (tick // self.period_ticks + 1) * self.period_ticks

    def close(self) -> None:
        """Destroy the node and shut its context down."""
        self.node.destroy_node()
        self.context.try_shutdown()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='piezoworm_device_emulator',
        description='The piezoworm stage I/O device (docs/device_protocol.md) over UDP on '
                    '127.0.0.1, driving the simulated plant; events as JSON lines on stdout, '
                    'run-time commands on stdin.')
    parser.add_argument('--port', type=int, default=DEFAULT_PORT,
                        help=f'UDP port on 127.0.0.1 (default {DEFAULT_PORT}; 0: any free port)')
    parser.add_argument('--channels', default='x,y',
                        help='comma-separated channel names, one or two (default x,y; the '
                             'first is the lower axis carrying the second)')
    parser.add_argument('--pace', choices=('realtime', 'lockstep'), default='realtime')
    parser.add_argument('--clock', action='store_true',
                        help='publish the device time on /clock (ROS, lockstep only): nodes '
                             'on use_sim_time then run on the device ticks')
    parser.add_argument('--clock-period', type=float, default=1e-3,
                        help='device time between /clock messages, s (default 1e-3)')
    parser.add_argument('--index-position', type=float, default=DEFAULT_INDEX_POSITION,
                        help='index mark position on the scale, m (default 1e-3)')
    parser.add_argument('--initial-position', type=float, default=0.0,
                        help='slide position at start, m (the encoder counts from 0 there)')
    parser.add_argument('--limit-switches', type=_parse_pair, default=(-math.inf, math.inf),
                        metavar='LOW,HIGH',
                        help='end-of-travel switches on the scale, m: the status bits are set '
                             'at or beyond them (default: none)')
    parser.add_argument('--carried-mass', type=float, default=DEFAULT_CARRIED_MASS,
                        help='mass of the upper axis on the lower slide, kg')
    parser.add_argument('--seed', type=int, default=0, help='encoder noise and fault seed')
    parser.add_argument('--param', action='append', default=[], metavar='NAME=VALUE',
                        help='an AxisParameters flat name for every channel, e.g. '
                             'encoder.noise_std=1e-9 (repeatable)')
    for name, what in (('drop', 'drop'), ('corrupt', 'flip one bit of'),
                       ('duplicate', 'send twice'), ('reorder', 'swap with the next')):
        parser.add_argument(f'--{name}', type=float, default=0.0, metavar='RATE',
                            help=f'probability to {what} each frame (0-1)')
    parser.add_argument('--delay-ms', type=float, default=0.0,
                        help='added delay of device -> host frames, ms')
    parser.add_argument('--at', type=_parse_at, action='append', default=[],
                        metavar='T:COMMAND',
                        help='run a run-time command T s after start, e.g. "2.5:stall 50" '
                             '(repeatable)')
    parser.add_argument('--protocol-version', type=int, default=dp.PROTOCOL_VERSION,
                        help='protocol version to claim (tests of the version check)')
    parser.add_argument('--layout-hash', type=lambda s: int(s, 0), default=dp.LAYOUT_HASH,
                        help='layout hash to claim (tests of the layout check)')
    parser.add_argument('--device-id', type=int, default=1)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        flat = {}
        for item in args.param:
            key, sep, value = item.partition('=')
            if not sep:
                raise ParameterError(f'--param wants NAME=VALUE, got {item!r}')
            flat[key] = value.lower() == 'true' if value.lower() in ('true', 'false') \
                else float(value)
        params = AxisParameters.from_flat(flat)
        emulator = DeviceEmulator(
            [c.strip() for c in args.channels.split(',') if c.strip()], port=args.port,
            pace=args.pace, params=params, carried_mass=args.carried_mass, seed=args.seed,
            index_position=args.index_position, initial_position=args.initial_position,
            limit_switches=args.limit_switches,
            faults=LinkFaults(args.drop, args.corrupt, args.duplicate, args.reorder,
                              args.delay_ms * 1e-3),
            protocol_version=args.protocol_version, layout_hash=args.layout_hash,
            device_id=args.device_id)
        if args.clock:
            if args.pace != 'lockstep':
                raise ParameterError('--clock needs --pace lockstep (in realtime the wall '
                                     'clock is the ROS clock)')
            if not (math.isfinite(args.clock_period) and 0.0 < args.clock_period <= 1.0):
                raise ParameterError(f'--clock-period must be in (0, 1] s, got '
                                     f'{args.clock_period!r}')
            emulator.ros_clock = RosClockPublisher(args.clock_period, params.sample_rate)
    except (PiezowormError, ValueError, OSError) as exc:
        print(f'piezoworm_device_emulator: {exc}', file=sys.stderr)
        return 2
    for at, command in args.at:
        emulator.schedule(at, command)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: emulator.stop())
    threading.Thread(target=_read_stdin, args=(emulator.control,), daemon=True).start()
    try:
        emulator.run()
    finally:
        if emulator.ros_clock is not None:
            emulator.ros_clock.close()
    return 0


def wait_until(predicate: Callable[[], bool], timeout: float, poll: float = 0.002) -> bool:
    """
    Poll ``predicate`` until it is true or ``timeout`` s passed; its last value.

    For scripts and tests that watch an emulator and the host side together.
    """
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll)
    return bool(predicate())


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
        The program to run; default: this module under the current interpreter.
    start_timeout : float
        s to wait for the ``started`` event.

    """

    def __init__(self, args: list[str] | None = None, executable: str | None = None,
                 start_timeout: float = 60.0) -> None:
        args = list(args or [])
        if '--port' not in args:
            args += ['--port', '0']
        cmd = [executable] if executable else [sys.executable, '-u', '-m',
                                               'piezoworm_ros.emulator.device_emulator']
        self.events: list[dict] = []
        self._cond = threading.Condition()
        self.proc = subprocess.Popen(cmd + args, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, bufsize=1)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        # stderr drained as well: a full pipe would block the emulator on its next write
        self._stderr_tail: collections.deque[str] = collections.deque(maxlen=40)
        self._stderr_reader = threading.Thread(target=self._read_stderr, daemon=True)
        self._stderr_reader.start()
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


if __name__ == '__main__':
    sys.exit(main())
