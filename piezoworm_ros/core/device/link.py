"""
The host end of the device link: handshake, configuration, arming and the per-tick exchange.

ROS-free and thread-free: one :class:`DeviceLink` owns one UDP socket and one session on one
channel of the device (``docs/device_protocol.md``). The device is the clock:
:meth:`DeviceLink.read_sample` blocks until the SAMPLE of the next tick arrives, and
:meth:`DeviceLink.send_command` answers it. Everything that goes wrong becomes a
:class:`DeviceLinkError` whose message says what to do about it; nothing here ever arms the
device by itself (:meth:`DeviceLink.reconnect` leaves the channel disarmed).

Counters (:class:`LinkCounters`) and round-trip statistics (:class:`RoundTripStats`) are kept
for diagnostics. The round trip is the time from sending a COMMAND to receiving the first
frame that acknowledges it (the next SAMPLE): with the device as the clock it includes the
wait for the next tick, so it is at most a sample period plus the two network hops.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import ipaddress
import math
import random
import socket
import time
from typing import Callable

import numpy as np
from piezoworm_ros.core.device import protocol as dp
from piezoworm_ros.core.device.streaming import DeviceBatch, StreamSettings
from piezoworm_ros.core.errors import BackendError

REQUEST_RETRY = 0.05     # s between retransmissions of HELLO and requests
HEARTBEAT_PERIOD = 0.1
_NOTHING = object()      # a datagram that was handled but is not a new SAMPLE


class DeviceLinkError(BackendError):
    """The link or the device failed; the message names the cause and the remedy."""


@dataclass(frozen=True)
class DeviceInfo:
    """What HELLO_ACK said about the device and the channel."""

    host: str
    port: int
    channel_name: str
    channel_index: int
    channel_count: int
    index_support: bool
    device_id: int
    firmware_version: int
    boot_id: int
    sample_rate: float
    counts_per_metre: float
    protocol_version: int
    layout_hash: int

    @property
    def firmware(self) -> str:
        """Firmware version as ``major.minor.patch``."""
        v = self.firmware_version
        return f'{v >> 16}.{(v >> 8) & 0xFF}.{v & 0xFF}'


@dataclass
class LinkCounters:
    """What the link saw since the session opened."""

    hellos_sent: int = 0         # 1 + the HELLOs retransmitted before HELLO_ACK came
    samples: int = 0
    commands: int = 0
    sequence_gaps: int = 0       # frames from the device lost (gaps in its seq)
    missed_ticks: int = 0        # ticks without a SAMPLE (gaps in the device tick)
    duplicates: int = 0          # frames with an old seq (duplicated or reordered)
    crc_errors: int = 0
    malformed: int = 0
    foreign: int = 0             # frames of another session or channel
    resent_commands: int = 0     # answers to a re-sent SAMPLE (lockstep)
    stale_samples: int = 0       # SAMPLEs skipped because a newer one was waiting
    late_commands: int = 0       # as reported by the device

    def as_dict(self) -> dict[str, int]:
        """Return the counters by name (for diagnostics)."""
        return dict(vars(self))


class RoundTripStats:
    """Round-trip times of the last ``size`` commands (s): median, p99, max."""

    def __init__(self, size: int = 1 << 16) -> None:
        self._values = np.zeros(size)
        self._n = 0

    def add(self, value: float) -> None:
        """Keep one round trip (s), dropping the oldest beyond ``size``."""
        self._values[self._n % len(self._values)] = value
        self._n += 1

    @property
    def count(self) -> int:
        """Round trips added since the last :meth:`reset`."""
        return self._n

    def summary(self) -> dict[str, float]:
        """``{'median': s, 'p99': s, 'max': s}`` over the kept values (nan if none)."""
        v = self._values[:min(self._n, len(self._values))]
        if not len(v):
            return {'median': math.nan, 'p99': math.nan, 'max': math.nan}
        return {'median': float(np.median(v)), 'p99': float(np.percentile(v, 99)),
                'max': float(v.max())}

    def reset(self) -> None:
        """Forget every kept round trip."""
        self._n = 0


@dataclass(frozen=True)
class LatchedSample:
    """One SAMPLE: the device tick and what was latched at it."""

    tick: int
    encoder_count: int
    index_count: int
    status: int
    extender_signal: float
    clamp_signal: float

    @property
    def index_latched(self) -> bool:
        """Whether ``index_count`` holds a latched index position."""
        return bool(self.status & dp.STATUS_INDEX_LATCHED)


@dataclass(frozen=True)
class ChannelConfig:
    """The CONFIG the host sends (see the protocol's CONFIG message)."""

    watchdog_timeout: float = 2e-3
    extender_min: float = 0.0
    extender_max: float = 10.0
    clamp_min: float = 0.0
    clamp_max: float = 10.0
    ramp_extender: bool = False
    ramp_rate: float = 1.0
    extender_safe: float = 5.0

    def message(self) -> dp.Config:
        """Return the CONFIG payload of these settings."""
        return dp.Config(int(round(self.watchdog_timeout * 1e6)), self.extender_min,
                         self.extender_max, self.clamp_min, self.clamp_max,
                         dp.SAFE_EXTENDER_RAMP if self.ramp_extender else dp.SAFE_EXTENDER_HOLD,
                         self.ramp_rate, self.extender_safe)


def fault_reason(code: int, status: int, text: str = '') -> str:
    """
    Return a user-facing reason for a device fault code.

    Parameters
    ----------
    code : int
        A ``FAULT_*`` code of the protocol.
    status : int
        The device's status bits with it.
    text : str
        The device's own short reason (FAULT), added where it says more.

    Returns
    -------
    str
        What happened and what to do, then the status in words.

    """
    what = {
        dp.FAULT_WATCHDOG: 'device watchdog tripped: no command reached the device in time '
                           '(host overloaded or link interrupted); the clamp holds the slide',
        dp.FAULT_AMPLIFIER: 'amplifier fault reported by the device: check the amplifiers '
                            'and their cabling, then reset the fault',
        dp.FAULT_LIMIT: 'limit switch reached: move away from the limit after the reset',
        dp.FAULT_POWER_UP: 'device rebooted: the axis must be homed again',
        dp.FAULT_INTERNAL: 'device internal error: power-cycle the device',
        dp.FAULT_DISARMED: 'channel disarmed on the device',
        dp.FAULT_HOLD_TIMEOUT: 'device in its safe state: no frame from the host for its '
                               'link_timeout plus hold_timeout (clamp 0 V, the clamp holds the '
                               'slide); reset the fault',
        dp.FAULT_LOOP: "the device's axis loop faulted",
    }.get(code, f'device fault code {code}')
    detail = f' ({text})' if text and text not in what else ''
    return f'{what}{detail}; device status: {dp.status_text(status)}'


class DeviceLink:
    """
    One session on one channel of the device.

    Parameters
    ----------
    host, port : str, int
        The device's address.
    channel : str
        The channel's name on the device.
    connect_timeout : float
        s to wait for HELLO_ACK and for each request's REPLY (retransmitted every 50 ms).
    sample_timeout : float
        s without a valid SAMPLE (while armed) after which the link counts as lost.
    clock : callable
        Monotonic time source (s).

    """

    def __init__(self, host: str, port: int, channel: str, connect_timeout: float = 2.0,
                 sample_timeout: float = 0.02,
                 clock: Callable[[], float] = time.monotonic) -> None:
        dp._name_bytes(channel)
        self.host = str(host)
        self.port = int(port)
        self.channel = channel
        self.connect_timeout = float(connect_timeout)
        self.sample_timeout = float(sample_timeout)
        self.clock = clock
        self.counters = LinkCounters()
        self.round_trips = RoundTripStats()
        self.info: DeviceInfo | None = None
        self.previous_boot_id: int | None = None
        self._sock: socket.socket | None = None
        self._random = random.Random()
        self._reset_session()

    def _reset_session(self) -> None:
        self.token = 0
        self.index = 0
        self.seq = 0
        self.last_seq_in = 0
        self.last_tick = -1
        self.armed = False
        self._last_command: bytes | None = None
        self._answered_tick = -1
        self._last_command_seq = -1
        self._last_command_time = 0.0
        self._last_heartbeat = 0.0

    # -- connection ------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        """Whether a session is open (socket and session token)."""
        return self._sock is not None and self.token != 0

    @property
    def rebooted(self) -> bool:
        """Whether the device's boot id changed between the last two handshakes."""
        return (self.previous_boot_id is not None and self.info is not None
                and self.info.boot_id != self.previous_boot_id)

    def open(self) -> DeviceInfo:  # noqa: A003 (an open/close pair, as on a socket)
        """Open the socket and handshake; the channel stays disarmed."""
        self.close()
        try:
            loopback = ipaddress.ip_address(socket.gethostbyname(self.host)).is_loopback
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            if loopback:
                sock.bind(('127.0.0.1', 0))
            sock.connect((self.host, self.port))
        except OSError as exc:
            raise DeviceLinkError(f'cannot open a UDP socket to the device at '
                                  f'{self.host}:{self.port}: {exc}') from None
        self._sock = sock
        self._reset_session()
        self.counters = LinkCounters()
        try:
            info = self._handshake()
        except DeviceLinkError:
            self.close()
            raise
        if self.info is not None:
            self.previous_boot_id = self.info.boot_id
        self.info = info
        return info

    def close(self) -> None:
        """Close the socket and forget the session (nothing is sent to the device)."""
        if self._sock is not None:
            self._sock.close()
        self._sock = None
        self.token = 0
        self.armed = False

    def reconnect(self) -> DeviceInfo:
        """
        Open a new socket and send a new HELLO (a new session); the channel stays disarmed.

        :attr:`rebooted` tells if the device restarted in between.
        """
        return self.open()

    def _handshake(self) -> DeviceInfo:
        nonce = self._random.randrange(1, 1 << 32)
        hello = dp.Hello(dp.PROTOCOL_VERSION, 0, dp.LAYOUT_HASH, nonce, self.channel)
        deadline = self.clock() + self.connect_timeout
        next_send = 0.0
        while True:
            now = self.clock()
            if now >= deadline:
                raise DeviceLinkError(
                    f'no answer from the device at {self.host}:{self.port} within '
                    f'{self.connect_timeout:g} s: check that it is powered, the cable, and '
                    f'device.host / device.port')
            if now >= next_send:
                self._send(hello, channel=0)
                self.counters.hellos_sent += 1
                next_send = now + REQUEST_RETRY
            frame = self._receive_frame(min(next_send, deadline) - now)
            if frame is None or not isinstance(frame.message, dp.HelloAck) \
                    or frame.message.nonce != nonce:
                continue
            ack = frame.message
            if ack.result == dp.RESULT_VERSION_MISMATCH or \
                    ack.protocol_version != dp.PROTOCOL_VERSION or \
                    ack.layout_hash != dp.LAYOUT_HASH:
                raise DeviceLinkError(
                    f'protocol mismatch: the device at {self.host}:{self.port} speaks '
                    f'protocol version {ack.protocol_version} (layout hash '
                    f'{ack.layout_hash:#010x}), this host speaks version {dp.PROTOCOL_VERSION} '
                    f'(layout hash {dp.LAYOUT_HASH:#010x}); update the device firmware or '
                    f'the piezoworm_ros package so that both match')
            if ack.result == dp.RESULT_UNKNOWN_CHANNEL:
                raise DeviceLinkError(
                    f'the device at {self.host}:{self.port} has no channel named '
                    f'{self.channel!r} ({ack.channel_count} channel(s)); set device.channel')
            if ack.result == dp.RESULT_CHANNEL_BUSY:
                raise DeviceLinkError(
                    f'channel {self.channel!r} of the device at {self.host}:{self.port} is '
                    f'armed by another host; stop that host (or wait for its watchdog)')
            if ack.result != dp.RESULT_OK or ack.session_token == 0:
                raise DeviceLinkError(f'the device refused the session: '
                                      f'{dp.RESULT_NAMES.get(ack.result, ack.result)}')
            self.token = ack.session_token
            self.index = frame.channel
            self.last_seq_in = frame.seq
            return DeviceInfo(self.host, self.port, ack.channel_name, frame.channel,
                              ack.channel_count, bool(ack.index_support), ack.device_id,
                              ack.firmware_version, ack.boot_id, ack.sample_rate,
                              ack.counts_per_metre, ack.protocol_version, ack.layout_hash)

    # -- requests --------------------------------------------------------------------
    def configure(self, config: ChannelConfig) -> None:
        """
        Send CONFIG (watchdog, limits, safe state); DeviceLinkError if refused.

        Parameters
        ----------
        config : ChannelConfig
            The channel's settings.

        """
        self._request(config.message())

    def clear_fault(self) -> int:
        """Clear the latched fault; returns the status bits after it."""
        return self._request(dp.ClearFault())

    def arm(self) -> None:
        """Arm the channel: SAMPLEs start with the next tick."""
        self._request(dp.Arm())
        self.armed = True
        self.last_tick = -1
        self._last_command = None
        self._answered_tick = -1

    def disarm(self, timeout: float | None = None) -> None:
        """
        Put the channel in its safe state now (clamp 0 V).

        Parameters
        ----------
        timeout : float, optional
            How long to wait for the REPLY (s); default ``connect_timeout``.

        """
        self.armed = False
        self._request(dp.Disarm(), timeout)

    def _request(self, message: dp.Message, timeout: float | None = None) -> int:
        if not self.connected:
            raise DeviceLinkError(f'{dp.REQUEST_NAMES[message.TYPE]}: not connected to the '
                                  'device')
        name = dp.REQUEST_NAMES[message.TYPE]
        timeout = self.connect_timeout if timeout is None else timeout
        deadline = self.clock() + timeout
        next_send = 0.0
        while True:
            now = self.clock()
            if now >= deadline:
                raise DeviceLinkError(f'{name}: no reply from the device at {self.host}:'
                                      f'{self.port} within {timeout:g} s')
            if now >= next_send:
                self._send(message)
                next_send = now + REQUEST_RETRY
            frame = self._receive_frame(min(next_send, deadline) - now)
            if frame is None:
                continue
            m = frame.message
            if isinstance(m, dp.Reply) and m.request_type == message.TYPE:
                if m.result != dp.RESULT_OK:
                    raise DeviceLinkError(f'{name} refused by the device: '
                                          f'{dp.RESULT_NAMES.get(m.result, m.result)} '
                                          f'(status: {dp.status_text(m.status)})')
                return m.status

    # -- the per-tick exchange -------------------------------------------------------
    def read_sample(self) -> LatchedSample:
        """
        Block until the SAMPLE of a tick not answered yet arrives and return it.

        If several SAMPLEs are waiting (the host fell behind), the newest is returned and
        the older ones count as ``stale_samples``: answering an old tick would only give
        a late command.

        Raises
        ------
        DeviceLinkError
            No valid SAMPLE within ``sample_timeout``, a FAULT from the device, or a
            SAMPLE/HEARTBEAT saying the channel is no longer armed.

        """
        sock = self._sock
        if sock is None or not self.armed:
            raise DeviceLinkError('read: the channel is not armed')
        deadline = self.clock() + self.sample_timeout
        sample = None
        while sample is None or sample is _NOTHING:
            remaining = deadline - self.clock()
            if remaining <= 0.0:
                self.armed = False
                raise DeviceLinkError(
                    f'no SAMPLE from the device for {self.sample_timeout * 1e3:g} ms: link '
                    f'lost, device stalled or powered off (the device watchdog puts the '
                    f'clamp at 0 V); reset the fault to reconnect')
            sock.settimeout(remaining)
            sample = self._receive_sample(sock)
        sock.settimeout(0.0)
        while True:
            newer = self._receive_sample(sock)
            if newer is None:
                break
            if newer is not _NOTHING and newer.tick > sample.tick:
                self.counters.stale_samples += 1
                sample = newer
        if 0 <= self.last_tick < sample.tick:
            self.counters.missed_ticks += sample.tick - self.last_tick - 1
        self.last_tick = sample.tick
        self.counters.samples += 1
        return sample

    def _receive_sample(self, sock: socket.socket):
        """
        Receive one datagram: a SAMPLE of a new tick, ``_NOTHING`` or None.

        ``_NOTHING`` when something else arrived (and was handled), None when nothing
        arrived in time.
        """
        try:
            data = sock.recv(2048)
        except (socket.timeout, BlockingIOError):
            return None
        except ConnectionRefusedError:
            # ICMP port unreachable: nothing listens at the device's port any more
            self.armed = False
            raise DeviceLinkError(
                f'the device at {self.host}:{self.port} is not listening (stopped or '
                f'restarted); reset the fault to reconnect') from None
        if dp.frame_type(data) != dp.SAMPLE:
            self._handle_other(data)
            return _NOTHING
        c = self.counters
        fields = self._decoded(dp.decode_sample, data)
        if fields is None:
            return _NOTHING
        (channel, session, seq, ack, tick, count, index, status, fault, ext, clamp,
         late) = fields
        if session != self.token or channel != self.index:
            c.foreign += 1
            return _NOTHING
        gap = dp.seq_gap(self.last_seq_in, seq)
        if gap < 0:
            c.duplicates += 1
            return _NOTHING
        c.sequence_gaps += gap
        self.last_seq_in = seq
        if ack == self._last_command_seq:
            self.round_trips.add(self.clock() - self._last_command_time)
            self._last_command_seq = -1
        c.late_commands = late
        if fault != dp.FAULT_NONE or not status & dp.STATUS_ARMED:
            self.armed = False
            raise DeviceLinkError(fault_reason(fault, status))
        if tick < self.last_tick:
            return _NOTHING
        if tick == self.last_tick:
            # the device re-sent the SAMPLE (lockstep: our COMMAND was lost, or not sent)
            if self._answered_tick != tick:
                return LatchedSample(tick, count, index, status, ext, clamp)
            sock.send(self._last_command)
            c.resent_commands += 1
            return _NOTHING
        return LatchedSample(tick, count, index, status, ext, clamp)

    def send_command(self, extender_signal: float, clamp_signal: float) -> None:
        """
        Answer the last SAMPLE with the signals for its tick.

        Parameters
        ----------
        extender_signal, clamp_signal : float
            Amplifier inputs (V).

        """
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        data = dp.encode_command(self.index, self.token, self.seq, self.last_seq_in,
                                 self.last_tick, self.last_tick, extender_signal, clamp_signal)
        self._last_command = data
        self._answered_tick = self.last_tick
        self._last_command_seq = self.seq
        self._last_command_time = self.clock()
        self.counters.commands += 1
        try:
            self._sock.send(data)
        except (ConnectionRefusedError, AttributeError):
            pass      # reported by the next read_sample

    def poll(self) -> None:
        """While not streaming: send a HEARTBEAT now and then and handle what arrived."""
        if not self.connected:
            return
        now = self.clock()
        if now - self._last_heartbeat >= HEARTBEAT_PERIOD:
            self._last_heartbeat = now
            self._send(dp.Heartbeat())
        while self._receive_frame(0.0) is not None:
            pass

    # -- frames ----------------------------------------------------------------------
    def _send(self, message: dp.Message, channel: int | None = None) -> None:
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        data = dp.encode(dp.Frame(message, self.index if channel is None else channel,
                                  self.token, self.seq, self.last_seq_in,
                                  max(self.last_tick, 0)))
        try:
            self._sock.send(data)
        except ConnectionRefusedError:
            pass      # nothing listens yet; the retries or the timeout tell

    def _receive_frame(self, timeout: float) -> dp.Frame | None:
        """One valid frame of this session (or a HELLO_ACK), or None after ``timeout``."""
        sock = self._sock
        sock.settimeout(max(timeout, 0.0) if timeout > 0 else 0.0)
        try:
            data = sock.recv(2048)
        except (socket.timeout, BlockingIOError, ConnectionRefusedError):
            return None
        return self._handle_other(data)

    def _decoded(self, decoder, data: bytes):
        """``decoder(data)``, or None with the bad frame counted (CRC failures apart)."""
        return dp.decode_or_none(decoder, data, self._count_bad_frame)

    def _count_bad_frame(self, crc_failure: bool) -> None:
        if crc_failure:
            self.counters.crc_errors += 1
        else:
            self.counters.malformed += 1

    def _handle_other(self, data: bytes) -> dp.Frame | None:
        """Decode and count a frame that is not a SAMPLE; raise on a FAULT while armed."""
        c = self.counters
        batch = dp.frame_type(data) == dp.SAMPLE_BATCH   # a streaming host's many frames
        frame = self._decoded(dp.decode_sample_batch if batch else dp.decode, data)
        if frame is None:
            return None
        if not batch and isinstance(frame.message, dp.HelloAck):
            return frame
        if frame.session != self.token or frame.channel != self.index:
            c.foreign += 1
            return None
        if dp.seq_gap(self.last_seq_in, frame.seq) < 0:
            c.duplicates += 1
            return None
        self.last_seq_in = frame.seq
        if batch:
            return frame
        m = frame.message
        if isinstance(m, dp.Fault) and self.armed:
            self.armed = False
            raise DeviceLinkError(fault_reason(m.code, m.status, m.text))
        if isinstance(m, dp.Heartbeat):
            c.late_commands = m.late_commands
            if self.armed and not m.status & dp.STATUS_ARMED:
                self.armed = False
                raise DeviceLinkError(fault_reason(m.fault_code, m.status))
        return frame


# ====================================================================== streaming mode
#: The host's names of the device's stream states.
_STREAM_STATES = {dp.STREAM_IDLE: 'idle', dp.STREAM_STREAMING: 'streaming',
                  dp.STREAM_UNDERRUN: 'underrun', dp.STREAM_LINK_HOLD: 'link_hold',
                  dp.STREAM_SAFE: 'safe', dp.STREAM_HOMING: 'homing'}
_HOMING_PHASES = {dp.HOMING_NONE: '', dp.HOMING_SEARCHING: 'searching',
                  dp.HOMING_STOPPING: 'stopping', dp.HOMING_HOMED: 'homed',
                  dp.HOMING_FAILED: 'failed'}
#: s the device may take to answer STREAM_CONFIG (it builds its loop: compiled on first use)
STREAM_CONFIG_TIMEOUT = 30.0
#: s between retransmissions of STREAM_CONFIG (each one configures the loop again)
STREAM_CONFIG_RETRY = 0.2
_COMMANDS = {'stop': dp.CMD_STOP, 'enable': dp.CMD_ENABLE, 'disable': dp.CMD_DISABLE,
             'home': dp.CMD_HOME, 'resume': dp.CMD_RESUME}


class DeviceStream:
    """
    The streaming session of one channel: the device runs the loop, the host streams.

    The :class:`~piezoworm_ros.core.device.streaming.StreamTransport` of
    :class:`~piezoworm_ros.core.device.streaming.StreamingLoop` over a :class:`DeviceLink`
    (its socket, session and requests; docs/device_protocol.md, section 9). One thread uses
    it: the batches that arrive while a request waits for its answer are kept for the next
    :meth:`receive`, so a command loses none.

    Parameters
    ----------
    link : DeviceLink
        The channel's link (not open yet).
    check : callable
        ``check(info)`` after every handshake: raises DeviceLinkError if the device does not
        fit the axis (its sample rate, its encoder).

    """

    def __init__(self, link: DeviceLink, check: Callable[[DeviceInfo], None]) -> None:
        self.link = link
        self._check = check
        self._settings = None
        self._pending: list = []
        self._fault_text = ''          # the last FAULT frame's reason
        self._request_id = 0
        self._armed_at_seq: int | None = None   # batches before the ARM's answer are old
        self._sent_since_batch = False
        self._ack_requested = False    # the newest batch asks to be answered (lockstep)
        self._last_sent = 0.0
        self.state = 'safe'            # the newest batch's stream state
        self.notice = ''

    # -- session -----------------------------------------------------------------------
    def open(self) -> DeviceInfo:  # noqa: A003 (as DeviceLink.open)
        """Handshake (the channel stays disarmed); DeviceLinkError if it does not fit."""
        info = self.link.open()
        try:
            self._check(info)
        except DeviceLinkError:
            self.link.close()
            raise
        if self.link.rebooted:
            self.notice = 'device rebooted: the axis must be homed again'
        return info

    def close(self) -> None:
        """Close the session (nothing is sent; a disarmed channel stays safe)."""
        self.link.close()

    def start_stream(self, settings: StreamSettings) -> None:
        """STREAM_CONFIG, clear the power-up (or latched) fault, ARM: the device holds."""
        if not self.link.connected:
            self.open()
        self._configure(settings)
        self._arm()

    def configure_stream(self, settings: StreamSettings) -> None:
        """Send new loop settings (controller, limits) while streaming."""
        self._configure(settings)

    def stop_stream(self) -> None:
        """DISARM: the device goes to its safe state (clamp 0 V)."""
        if self.link.connected:
            self.link.disarm(timeout=0.2)

    def recover(self) -> str:
        """
        Bring the channel back to holding under closed loop; '' or a notice.

        After an underrun or a link hold: RESUME. After the safe state or a fault: CLEAR_FAULT
        and ARM. A lost session (no batch, the device gone or rebooted): a new session with
        STREAM_CONFIG first.
        """
        self.notice = ''
        state = self._fresh_state(0.1)
        if state is None:
            self.open()
            self._configure(self._settings)
            self._arm()
        elif state in ('underrun', 'link_hold'):
            self.command('resume')
        elif state == 'safe':
            self._arm()
        return self.notice

    def probe_boot_id(self, timeout: float = 0.05) -> int | None:
        """
        Ask the device who it is (a HELLO); return its boot id, or None without an answer.

        A probe (``HELLO_PROBE``): the device answers with its boot id and opens or changes
        no session, armed or not. Batches read meanwhile are kept.
        """
        link = self.link
        if link._sock is None:
            return None
        nonce = link._random.randrange(1, 1 << 32)
        link._send(dp.Hello(dp.PROTOCOL_VERSION, dp.HELLO_PROBE, dp.LAYOUT_HASH, nonce,
                            link.channel), channel=0)
        deadline = link.clock() + timeout
        while True:
            frame = link._receive_frame(max(0.0, deadline - link.clock()))
            if isinstance(frame, dp.BatchFrame):
                self._pending.append(frame)
            elif frame is not None and isinstance(frame.message, dp.HelloAck):
                if frame.message.nonce == nonce:
                    return int(frame.message.boot_id)
            if link.clock() >= deadline:
                return None

    def probe_rebooted(self, timeout: float = 0.05) -> bool | None:
        """Tell whether the device rebooted since the session opened (None: no answer)."""
        boot_id = self.probe_boot_id(timeout)
        if boot_id is None or self.link.info is None:
            return None
        return boot_id != self.link.info.boot_id

    def _fresh_state(self, timeout: float) -> str | None:
        """Return the stream state of the newest batch within ``timeout`` (kept for receive)."""
        if not self.link.connected:
            return None
        newest = None
        frame = self._frame(timeout)
        while frame is not None:
            self._pending.append(frame)
            newest = frame
            frame = self._frame(0.0)
        return None if newest is None else _STREAM_STATES[newest.fields[2]]

    def _configure(self, settings: StreamSettings) -> None:
        params, limits = settings.axis_parameters, settings.limits
        message = dp.stream_config(
            params.regulator, params.supervisor, limits, sample_rate=params.sample_rate,
            batch_ticks=settings.batch_ticks, require_homing=settings.require_homing,
            link_timeout_us=int(round(settings.link_timeout * 1e6)),
            hold_timeout_us=int(round(settings.hold_timeout * 1e6)))
        ack = self._exchange(message, lambda m: isinstance(m, dp.StreamConfigAck),
                             'STREAM_CONFIG', max(self.link.connect_timeout,
                                                  STREAM_CONFIG_TIMEOUT), STREAM_CONFIG_RETRY)
        if ack.result != dp.RESULT_OK:
            names = [f.name for f in dataclasses.fields(dp.StreamConfig)]
            where = f' ({names[ack.field - 1]})' if 0 < ack.field <= len(names) else ''
            raise DeviceLinkError(
                f'the device cannot run this loop{where}: '
                f'{dp.RESULT_NAMES.get(ack.result, ack.result)}'
                f'{": " + ack.text if ack.text else ""}')
        self._settings = settings

    def _arm(self) -> None:
        link = self.link
        link.clear_fault()
        link.arm()
        # the batches say what the stream does: a FAULT frame is read for its reason, not
        # raised as in the per-tick exchange
        link.armed = False
        self._armed_at_seq = link.last_seq_in
        self._pending = []
        self._fault_text = ''

    # -- the stream --------------------------------------------------------------------
    def send_block(self, block) -> None:
        """Send one :class:`~piezoworm_ros.core.device.streaming.SetpointBlock`."""
        flags = ((dp.BLOCK_REPLACE if block.replace else 0)
                 | (dp.BLOCK_END if block.end else 0))
        self._send(dp.setpoint_block(block.seq, block.first_tick, block.positions, flags))

    def command(self, name: str, *args) -> int:
        """Run a STREAM_COMMAND (stop, enable, disable, home, resume); returns its value."""
        code = _COMMANDS[name]
        direction, values = 0, (0.0,) * 4
        if name == 'home':
            direction, settings = int(args[0]), args[1]
            values = (settings.velocity, settings.acceleration, settings.max_travel,
                      settings.home_offset)
        self._request_id = (self._request_id + 1) & 0xFFFFFFFF
        rid = self._request_id
        result = self._exchange(dp.StreamCommand(rid, code, direction, values),
                                lambda m: isinstance(m, dp.StreamResult)
                                and m.request_id == rid, dp.COMMAND_NAMES[code])
        if result.result != dp.RESULT_OK:
            raise DeviceLinkError(f'{dp.COMMAND_NAMES[code]} refused by the device: '
                                  f'{dp.RESULT_NAMES.get(result.result, result.result)}'
                                  f'{": " + result.text if result.text else ""}')
        return int(result.value)

    def keepalive(self) -> None:
        """
        Send a HEARTBEAT if the device needs one.

        A batch that asks for an acknowledgement (a lockstep device) gets one if nothing else
        answered it; otherwise a HEARTBEAT goes when nothing went to the device for a fifth
        of its ``link_timeout`` (section 9.7).
        """
        if not self.link.connected:
            return
        if self._ack_requested:
            due = not self._sent_since_batch
        else:
            period = (self._settings or StreamSettings).link_timeout / 5
            due = self.link.clock() - self._last_sent >= period
        if due:
            self._send(dp.Heartbeat())

    def receive(self, timeout: float) -> list[DeviceBatch]:
        """Return the batches that arrived, waiting up to ``timeout`` s for the first."""
        out = []
        frames, self._pending = self._pending, []
        if not frames and self.link.connected:
            frame = self._frame(timeout)
            if frame is not None:
                frames.append(frame)
        while self.link.connected:
            frame = self._frame(0.0)
            if frame is None:
                break
            frames.append(frame)
        for frame in frames:
            if self._armed_at_seq is not None and dp.seq_gap(self._armed_at_seq,
                                                             frame.seq) < 0:
                continue      # sent before the ARM took effect
            (batch_seq, _, stream_state, fault_code, loop_flags, homing_phase, status,
             homing_id, first_tick, buffer_end_tick, last_block_seq, late_blocks,
             duplicate_blocks, refused_blocks, foreign_frames, _, underruns, switch_count,
             lateness_us, clock_slip_us, index_position) = frame.fields
            state = _STREAM_STATES[stream_state]
            self.state = state
            fault = ''
            if fault_code != dp.FAULT_NONE:
                fault = fault_reason(fault_code, status, self._fault_text)
            out.append(DeviceBatch(
                batch_seq, first_tick, *frame.arrays, state=state, fault=fault,
                buffer_end_tick=buffer_end_tick, last_block_seq=last_block_seq,
                homed=bool(loop_flags & dp.LOOP_HOMED),
                homing_phase=_HOMING_PHASES[homing_phase],
                index_position=index_position, homing_id=homing_id,
                switch_count=switch_count, late_blocks=late_blocks,
                duplicate_blocks=duplicate_blocks, refused_blocks=refused_blocks,
                foreign_blocks=foreign_frames, underruns=underruns,
                lateness=lateness_us * 1e-6, clock_slip=clock_slip_us * 1e-6))
        if out:
            self._sent_since_batch = False
            self._ack_requested = bool(frames[-1].flags & dp.FLAG_ACK_REQUEST)
            self.link.last_tick = out[-1].last_tick
        return out

    def diagnostics(self) -> dict[str, str]:
        """Return the link's figures for ``/diagnostics``."""
        link = self.link
        out = {f'link {k.replace("_", " ")}': str(v)
               for k, v in link.counters.as_dict().items()}
        if link.info is not None:
            i = link.info
            out.update({'device': f'{i.host}:{i.port} id {i.device_id} firmware {i.firmware}',
                        'device boot id': f'{i.boot_id:#010x}'})
        out['device stream state'] = self.state
        if self.notice:
            out['notice'] = self.notice
        return out

    # -- frames ------------------------------------------------------------------------
    def _send(self, message) -> None:
        self.link._send(message)
        self._sent_since_batch = True
        self._last_sent = self.link.clock()

    def _frame(self, timeout: float):
        """One SAMPLE_BATCH frame of the session, or None; FAULT frames keep their reason."""
        link = self.link
        deadline = link.clock() + timeout
        while True:
            frame = link._receive_frame(max(0.0, deadline - link.clock()))
            if frame is None:
                return None
            if isinstance(frame, dp.BatchFrame):
                link.counters.samples += 1
                return frame
            if isinstance(frame.message, dp.Fault):
                self._fault_text = frame.message.text
            if link.clock() >= deadline:
                return None

    def _exchange(self, message, matches, name: str, timeout: float | None = None,
                  retry: float = REQUEST_RETRY):
        """Send ``message`` until an answer that ``matches`` arrives; keep the batches."""
        link = self.link
        if not link.connected:
            raise DeviceLinkError(f'{name}: not connected to the device')
        timeout = link.connect_timeout if timeout is None else timeout
        deadline = link.clock() + timeout
        next_send = 0.0
        while True:
            now = link.clock()
            if now >= deadline:
                raise DeviceLinkError(f'{name}: no answer from the device at {link.host}:'
                                      f'{link.port} within {timeout:g} s')
            if now >= next_send:
                self._send(message)
                next_send = now + retry
            frame = link._receive_frame(min(next_send, deadline) - now)
            if frame is None:
                continue
            if isinstance(frame, dp.BatchFrame):
                self._pending.append(frame)
            elif isinstance(frame.message, dp.Fault):
                self._fault_text = frame.message.text
            elif matches(frame.message):
                return frame.message
