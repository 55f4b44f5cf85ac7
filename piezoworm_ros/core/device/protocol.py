"""
The wire protocol between the host and the stage's I/O device (ROS-free codec).

``docs/device_protocol.md`` is the specification for firmware authors; this module is its
executable form and the single source of the layouts. One frame per UDP datagram,
little-endian, fixed layouts::

    header (28 bytes) | payload (fixed per message type) | CRC-16/CCITT-FALSE (2 bytes)

Version 2 has two modes per channel: *per-tick* (CONFIG, then a SAMPLE and a COMMAND every
tick: the host closes the loop) and *streaming* (STREAM_CONFIG, then SETPOINT_BLOCKs ahead of
time from the host and a SAMPLE_BATCH every ``batch_ticks`` from the device: the device
closes the loop).

Every malformed input (wrong length, magic, version, type, CRC, a non-finite number, an
out-of-range enumeration, a channel name that is not ASCII) raises :class:`ProtocolError`
and nothing else, so a receiver needs one ``except`` to count and drop a bad datagram.

:func:`encode` / :func:`decode` handle every message as a :class:`Frame`; the per-tick hot
path uses :func:`encode_command` and :func:`decode_sample`, which produce and accept the
same bytes without building objects.
"""

from __future__ import annotations

import binascii
import dataclasses
from dataclasses import dataclass
import functools
import math
import struct
from typing import ClassVar, NamedTuple
import zlib

import numpy as np

from piezoworm_ros.core.errors import PiezowormError

#: First two bytes of every frame: ASCII ``PW`` (0x50, 0x57), read as a little-endian u16.
MAGIC = 0x5750
PROTOCOL_VERSION = 2

# -- header: magic u16, version u8, type u8, channel u8, flags u8, payload length u16,
#    session u32, seq u32, ack u32, tick u64
HEADER = struct.Struct('<HBBBBHIIIQ')
CRC = struct.Struct('<H')
HEADER_SIZE = HEADER.size   # 28
CRC_SIZE = CRC.size         # 2
#: The largest UDP payload of a 1500-byte Ethernet frame: no frame is ever fragmented
MAX_FRAME_SIZE = 1472
#: Setpoints a SETPOINT_BLOCK carries at most (consecutive ticks): 15 ms at 10 kHz, so that a
#: device takes 67 blocks a second per axis (the emulator pays about 0.4 ms of Python for
#: each), and the frame still fits MAX_FRAME_SIZE
BLOCK_TICKS = 150
#: Speed a SETPOINT_BLOCK's setpoints may have above ``limit_max_velocity`` (fraction): they
#: interpolate the host's planned points tick by tick, and between those points a monotone
#: cubic runs up to a few per mille faster than the points themselves (0.07 % measured on a
#: ramp up to the limit)
TICK_SPEED_SPARE = 0.02
#: Ticks a SAMPLE_BATCH carries at most (STREAM_CONFIG.batch_ticks is 1 to this): 5 ms at
#: 10 kHz, so that a host handles 200 frames a second per axis (each costs it about 0.4 ms
#: of Python), and the frame still fits MAX_FRAME_SIZE
BATCH_TICKS = 50

# -- message types
HELLO = 0x01
HELLO_ACK = 0x02
CONFIG = 0x03
ARM = 0x04
DISARM = 0x05
CLEAR_FAULT = 0x06
REPLY = 0x07
SAMPLE = 0x10
COMMAND = 0x11
HEARTBEAT = 0x12
FAULT = 0x13
STREAM_CONFIG = 0x20
STREAM_CONFIG_ACK = 0x21
SETPOINT_BLOCK = 0x22
SAMPLE_BATCH = 0x23
STREAM_COMMAND = 0x24
STREAM_RESULT = 0x25

# -- status bits (SAMPLE, HEARTBEAT, REPLY, FAULT)
STATUS_ARMED = 1 << 0
STATUS_CONFIGURED = 1 << 1
STATUS_FAULT_LATCHED = 1 << 2
STATUS_WATCHDOG_TRIPPED = 1 << 3
STATUS_AMPLIFIER_FAULT = 1 << 4
STATUS_LIMIT_POSITIVE = 1 << 5
STATUS_LIMIT_NEGATIVE = 1 << 6
STATUS_INDEX_LATCHED = 1 << 7
STATUS_BITS = {
    STATUS_ARMED: 'armed', STATUS_CONFIGURED: 'configured',
    STATUS_FAULT_LATCHED: 'fault latched', STATUS_WATCHDOG_TRIPPED: 'watchdog tripped',
    STATUS_AMPLIFIER_FAULT: 'amplifier fault', STATUS_LIMIT_POSITIVE: 'positive limit',
    STATUS_LIMIT_NEGATIVE: 'negative limit', STATUS_INDEX_LATCHED: 'index latched',
}

# -- fault codes (SAMPLE.fault_code, HEARTBEAT.fault_code, FAULT.code)
FAULT_NONE = 0
FAULT_WATCHDOG = 1
FAULT_AMPLIFIER = 2
FAULT_LIMIT = 3
FAULT_POWER_UP = 4
FAULT_INTERNAL = 5
FAULT_DISARMED = 6
FAULT_HOLD_TIMEOUT = 7
FAULT_LOOP = 8
FAULT_NAMES = {
    FAULT_NONE: 'none', FAULT_WATCHDOG: 'watchdog: no valid COMMAND within the timeout',
    FAULT_AMPLIFIER: 'amplifier fault', FAULT_LIMIT: 'limit switch',
    FAULT_POWER_UP: 'power-up (device started or rebooted)', FAULT_INTERNAL: 'internal error',
    FAULT_DISARMED: 'disarmed by the host',
    FAULT_HOLD_TIMEOUT: 'host silent for the hold timeout: safe state',
    FAULT_LOOP: "the device's axis loop faulted",
}

# -- HELLO_ACK.result and REPLY.result
RESULT_OK = 0
RESULT_UNKNOWN_CHANNEL = 1
RESULT_CHANNEL_BUSY = 2
RESULT_VERSION_MISMATCH = 3
RESULT_NOT_CONFIGURED = 4
RESULT_FAULT_LATCHED = 5
RESULT_BAD_CONFIG = 6
RESULT_CAUSE_PRESENT = 7
RESULT_REFUSED = 8
RESULT_UNSUPPORTED = 9
RESULT_WRONG_MODE = 10
RESULT_NAMES = {
    RESULT_OK: 'ok', RESULT_UNKNOWN_CHANNEL: 'unknown channel',
    RESULT_CHANNEL_BUSY: 'channel armed by another host',
    RESULT_VERSION_MISMATCH: 'protocol version or layout mismatch',
    RESULT_NOT_CONFIGURED: 'channel not configured (send CONFIG first)',
    RESULT_FAULT_LATCHED: 'fault latched (send CLEAR_FAULT first)',
    RESULT_BAD_CONFIG: 'configuration out of range',
    RESULT_CAUSE_PRESENT: "the fault's cause is still present",
    RESULT_REFUSED: 'refused by the axis loop',
    RESULT_UNSUPPORTED: 'the device cannot run these settings',
    RESULT_WRONG_MODE: 'the channel is not in that mode',
}
REQUEST_NAMES = {CONFIG: 'CONFIG', ARM: 'ARM', DISARM: 'DISARM', CLEAR_FAULT: 'CLEAR_FAULT'}

# -- CONFIG.safe_extender
SAFE_EXTENDER_HOLD = 0
SAFE_EXTENDER_RAMP = 1

CHANNEL_NAME_SIZE = 16


class ProtocolError(PiezowormError, ValueError):
    """A datagram that is not a valid frame of this protocol (any reason)."""


class CrcError(ProtocolError):
    """A frame whose CRC does not match its contents (receivers count these apart)."""


def crc16(data: bytes | bytearray | memoryview) -> int:
    """
    CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor).

    Parameters
    ----------
    data : bytes-like
        The bytes covered (header and payload).

    Returns
    -------
    int
        The CRC (16 bits).

    """
    return binascii.crc_hqx(data, 0xFFFF)


# ----------------------------------------------------------------------------- messages

@dataclass(frozen=True)
class Message:
    """Base of the payloads; each subclass has a ``TYPE`` and a fixed ``LAYOUT``."""

    TYPE: ClassVar[int] = -1
    LAYOUT: ClassVar[struct.Struct] = struct.Struct('<')
    #: Fields that are fixed-length arrays (tuples on this side): name -> length.
    ARRAYS: ClassVar[dict[str, int]] = {}
    #: Bytes of the ``text`` field, if the message has one.
    TEXT_SIZE: ClassVar[int] = 32

    def _values(self) -> tuple:
        return tuple(getattr(self, f.name) for f in dataclasses.fields(self))

    def _check(self) -> None:
        """Raise ProtocolError for a field value the layout cannot carry."""


def _finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ProtocolError(f'{name} must be finite, got {value!r}')


def _name_bytes(name: str) -> bytes:
    try:
        raw = name.encode('ascii')
    except (UnicodeEncodeError, AttributeError):
        raise ProtocolError(f'channel name must be ASCII, got {name!r}') from None
    if not 0 < len(raw) <= CHANNEL_NAME_SIZE or b'\0' in raw:
        raise ProtocolError(f'channel name must have 1-{CHANNEL_NAME_SIZE} characters, '
                            f'got {name!r}')
    return raw


def _name_str(raw: bytes) -> str:
    text = raw.rstrip(b'\0')
    if not text or b'\0' in text or any(c < 0x20 or c > 0x7e for c in text):
        raise ProtocolError(f'channel name is not printable ASCII: {raw!r}')
    return text.decode('ascii')


def _one_of(name: str, value: int, allowed) -> None:
    if value not in allowed:
        raise ProtocolError(f'{name}: unknown value {value}')


#: HELLO.flags bit 0: a probe (the answer's boot id), no session opened or changed
HELLO_PROBE = 0x01
#: Header ``flags`` bit 0 of a SAMPLE_BATCH: the device runs its next batch only once the
#: host acknowledged this one (a lockstep emulator), so the host answers it at once
FLAG_ACK_REQUEST = 0x01


@dataclass(frozen=True)
class Hello(Message):
    """
    Host -> device: open a session on the channel named ``channel_name``.

    ``protocol_version`` and ``layout_hash`` are the host's; ``nonce`` is echoed in
    HELLO_ACK so the host can match the answer to its request. ``flags`` bit 0
    (``HELLO_PROBE``): only ask who the device is; no session is opened or changed.
    """

    TYPE: ClassVar[int] = HELLO
    LAYOUT: ClassVar[struct.Struct] = struct.Struct('<HHII16s')
    protocol_version: int = PROTOCOL_VERSION
    flags: int = 0
    layout_hash: int = 0
    nonce: int = 0
    channel_name: str = ''


@dataclass(frozen=True)
class HelloAck(Message):
    """
    Device -> host: the answer to HELLO, the device's identity and a session token.

    On any ``result`` but ``RESULT_OK`` the token is 0 and the session is not open; the
    device's own ``protocol_version`` and ``layout_hash`` are always filled in.
    """

    TYPE: ClassVar[int] = HELLO_ACK
    LAYOUT: ClassVar[struct.Struct] = struct.Struct('<HBBBxxxIIIIIIdd16s')
    protocol_version: int = PROTOCOL_VERSION
    result: int = RESULT_OK
    channel_count: int = 1
    index_support: int = 1
    layout_hash: int = 0
    session_token: int = 0
    nonce: int = 0
    device_id: int = 0
    firmware_version: int = 0
    boot_id: int = 0
    sample_rate: float = 10_000.0
    counts_per_metre: float = 1e8
    channel_name: str = ''

    def _check(self) -> None:
        _one_of('HELLO_ACK.result', self.result, RESULT_NAMES)
        _one_of('HELLO_ACK.index_support', self.index_support, (0, 1))
        _finite('HELLO_ACK.sample_rate', self.sample_rate)
        _finite('HELLO_ACK.counts_per_metre', self.counts_per_metre)
        if self.sample_rate <= 0 or self.counts_per_metre <= 0:
            raise ProtocolError('HELLO_ACK: sample_rate and counts_per_metre must be > 0')


@dataclass(frozen=True)
class Config(Message):
    """
    Host -> device: the channel's watchdog, output limits and safe-state behaviour.

    Signals are the amplifiers' input volts (0-10 V); ``ramp_rate`` (V/s) is how fast the
    extender signal goes to ``extender_safe`` in the safe state with SAFE_EXTENDER_RAMP.
    """

    TYPE: ClassVar[int] = CONFIG
    LAYOUT: ClassVar[struct.Struct] = struct.Struct('<IffffBxxxff')
    watchdog_timeout_us: int = 2000
    extender_min: float = 0.0
    extender_max: float = 10.0
    clamp_min: float = 0.0
    clamp_max: float = 10.0
    safe_extender: int = SAFE_EXTENDER_HOLD
    ramp_rate: float = 1.0
    extender_safe: float = 5.0

    def _check(self) -> None:
        for name in ('extender_min', 'extender_max', 'clamp_min', 'clamp_max', 'ramp_rate',
                     'extender_safe'):
            _finite(f'CONFIG.{name}', getattr(self, name))
        _one_of('CONFIG.safe_extender', self.safe_extender,
                (SAFE_EXTENDER_HOLD, SAFE_EXTENDER_RAMP))


@dataclass(frozen=True)
class Arm(Message):
    """Host -> device: start applying COMMANDs on the channel (answered by REPLY)."""

    TYPE: ClassVar[int] = ARM


@dataclass(frozen=True)
class Disarm(Message):
    """Host -> device: go to the safe state now (answered by REPLY)."""

    TYPE: ClassVar[int] = DISARM


@dataclass(frozen=True)
class ClearFault(Message):
    """Host -> device: clear the latched fault; the channel stays disarmed."""

    TYPE: ClassVar[int] = CLEAR_FAULT


@dataclass(frozen=True)
class Reply(Message):
    """Device -> host: the outcome of CONFIG, ARM, DISARM or CLEAR_FAULT."""

    TYPE: ClassVar[int] = REPLY
    LAYOUT: ClassVar[struct.Struct] = struct.Struct('<BBH')
    request_type: int = 0
    result: int = RESULT_OK
    status: int = 0

    def _check(self) -> None:
        _one_of('REPLY.request_type', self.request_type, (CONFIG, ARM, DISARM, CLEAR_FAULT))
        _one_of('REPLY.result', self.result, RESULT_NAMES)


@dataclass(frozen=True)
class Sample(Message):
    """
    Device -> host, every tick of an armed or configured channel.

    ``encoder_count`` was latched at the tick in the header; ``index_count`` is the count
    latched at the last index pulse (valid while STATUS_INDEX_LATCHED is set); the signals
    are the ones the device applies now; ``late_commands`` counts COMMANDs that arrived
    for a tick already past (ignored) since the session opened.
    """

    TYPE: ClassVar[int] = SAMPLE
    LAYOUT: ClassVar[struct.Struct] = struct.Struct('<qqHBxffI')
    encoder_count: int = 0
    index_count: int = 0
    status: int = 0
    fault_code: int = FAULT_NONE
    extender_signal: float = 0.0
    clamp_signal: float = 0.0
    late_commands: int = 0

    def _check(self) -> None:
        _one_of('SAMPLE.fault_code', self.fault_code, FAULT_NAMES)
        _finite('SAMPLE.extender_signal', self.extender_signal)
        _finite('SAMPLE.clamp_signal', self.clamp_signal)


@dataclass(frozen=True)
class Command(Message):
    """Host -> device: the signals (V, 0-10) for the interval from tick ``for_tick``."""

    TYPE: ClassVar[int] = COMMAND
    LAYOUT: ClassVar[struct.Struct] = struct.Struct('<Qff')
    for_tick: int = 0
    extender_signal: float = 0.0
    clamp_signal: float = 0.0

    def _check(self) -> None:
        _finite('COMMAND.extender_signal', self.extender_signal)
        _finite('COMMAND.clamp_signal', self.clamp_signal)


@dataclass(frozen=True)
class Heartbeat(Message):
    """
    Either way while a channel does not stream: liveness, status and the device's counters.

    The device sends it every 100 ms on a session that is not armed; the host sends it
    every 100 ms while it does not send COMMANDs (the counters are then 0).
    """

    TYPE: ClassVar[int] = HEARTBEAT
    LAYOUT: ClassVar[struct.Struct] = struct.Struct('<HBxIII')
    status: int = 0
    fault_code: int = FAULT_NONE
    late_commands: int = 0
    foreign_frames: int = 0
    crc_errors: int = 0

    def _check(self) -> None:
        _one_of('HEARTBEAT.fault_code', self.fault_code, FAULT_NAMES)


@dataclass(frozen=True)
class Fault(Message):
    """
    Device -> host: a fault was latched.

    ``code`` says which, ``value_us`` is a code-specific time (watchdog: microseconds
    since the last valid COMMAND), ``text`` a short reason.
    """

    TYPE: ClassVar[int] = FAULT
    LAYOUT: ClassVar[struct.Struct] = struct.Struct('<BxHI32s')
    code: int = FAULT_NONE
    status: int = 0
    value_us: int = 0
    text: str = ''

    def _check(self) -> None:
        _one_of('FAULT.code', self.code, FAULT_NAMES)


# ----------------------------------------------------------------------------- streaming

#: SETPOINT_BLOCK.flags: splice from ``first_tick`` on (drop what was queued from there).
BLOCK_REPLACE = 1 << 0
#: SETPOINT_BLOCK.flags: the stream ends with this block (no underrun after it: hold).
BLOCK_END = 1 << 1
BLOCK_FLAGS = BLOCK_REPLACE | BLOCK_END

# -- SAMPLE_BATCH.stream_state
STREAM_IDLE = 0
STREAM_STREAMING = 1
STREAM_UNDERRUN = 2
STREAM_LINK_HOLD = 3
STREAM_SAFE = 4
STREAM_HOMING = 5
STREAM_STATE_NAMES = {
    STREAM_IDLE: 'idle', STREAM_STREAMING: 'streaming', STREAM_UNDERRUN: 'underrun',
    STREAM_LINK_HOLD: 'link hold', STREAM_SAFE: 'safe', STREAM_HOMING: 'homing',
}

# -- SAMPLE_BATCH.homing_phase (the last homing run on the device)
HOMING_NONE = 0
HOMING_SEARCHING = 1
HOMING_STOPPING = 2
HOMING_HOMED = 3
HOMING_FAILED = 4
HOMING_PHASE_NAMES = {
    HOMING_NONE: 'none', HOMING_SEARCHING: 'searching', HOMING_STOPPING: 'stopping',
    HOMING_HOMED: 'homed', HOMING_FAILED: 'failed',
}

# -- SAMPLE_BATCH.loop_flags
LOOP_ENABLED = 1 << 0
LOOP_HOMED = 1 << 1
LOOP_FLAGS = LOOP_ENABLED | LOOP_HOMED

# -- STREAM_COMMAND.command
CMD_STOP = 1
CMD_ENABLE = 2
CMD_DISABLE = 3
CMD_HOME = 4
CMD_RESUME = 5
COMMAND_NAMES = {CMD_STOP: 'STOP', CMD_ENABLE: 'ENABLE', CMD_DISABLE: 'DISABLE',
                 CMD_HOME: 'HOME', CMD_RESUME: 'RESUME'}

#: STREAM_CONFIG's controller fields: ``regulator_<name>`` for each RegulatorParameters
#: field, ``supervisor_<name>`` for each SupervisorParameters field and ``limit_<name>``
#: for each LoopLimits field (a unit test keeps these lists equal to the dataclasses).
REGULATOR_FIELDS = ('gain', 'numerator_1', 'numerator_2', 'denominator_1', 'denominator_2',
                    'feedforward_gain', 'feedforward_max_speed', 'inverse_hysteresis_width',
                    'inverse_hysteresis_operators')
SUPERVISOR_FIELDS = ('signal_min', 'signal_max', 'lower_limit', 'upper_limit',
                     'widened_lower', 'widened_upper', 'restore_margin',
                     'initial_extender_signal', 'start_on_nu', 'switch_hold_time',
                     'glitch_learning_gain', 'glitch_window')
LIMIT_FIELDS = ('travel_min', 'travel_max', 'max_velocity', 'max_acceleration', 'max_jerk',
                'following_error_limit', 'stall_time', 'stall_min_error', 'join_tolerance')
_INTEGER_CONFIG_FIELDS = ('regulator_inverse_hysteresis_operators', 'supervisor_start_on_nu')


def _flags(name: str, value: int, allowed: int) -> None:
    if value & ~allowed:
        raise ProtocolError(f'{name}: unknown bits {value & ~allowed:#x}')


def _all_finite(name: str, values) -> None:
    try:   # one C call for the common case; NaN or inf make the sum so
        if math.isfinite(math.fsum(values)):
            return
    except (OverflowError, ValueError):   # finite values that overflow, or inf - inf
        pass
    for v in values:
        if not math.isfinite(v):
            raise ProtocolError(f'{name} must be finite, got {v!r}')


@dataclass(frozen=True)
class StreamConfig(Message):
    """
    Host -> device: put the channel in streaming mode with these loop settings.

    Answered by STREAM_CONFIG_ACK. The device runs the axis loop with the controller, the
    supervisor and the limits given here (SI units; signals in V) at ``sample_rate`` (must
    equal the device's), reports every ``batch_ticks`` ticks, holds after ``link_timeout_us``
    without a valid frame from the host and goes to the safe state after
    ``hold_timeout_us`` of such a hold. Sent again while armed it changes the controller and
    the limits without a jump (the timing fields must then be unchanged).
    """

    TYPE: ClassVar[int] = STREAM_CONFIG
    LAYOUT: ClassVar[struct.Struct] = struct.Struct('<dHBxII8dB8dB3d9d')
    sample_rate: float = 10_000.0
    batch_ticks: int = BATCH_TICKS
    require_homing: int = 0
    link_timeout_us: int = 50_000
    hold_timeout_us: int = 1_000_000
    regulator_gain: float = 3.132e6
    regulator_numerator_1: float = -1.5192
    regulator_numerator_2: float = 0.5772
    regulator_denominator_1: float = -0.8357
    regulator_denominator_2: float = -0.1643
    regulator_feedforward_gain: float = 0.0
    regulator_feedforward_max_speed: float = 5e-3
    regulator_inverse_hysteresis_width: float = 0.0
    regulator_inverse_hysteresis_operators: int = 8
    supervisor_signal_min: float = 0.0
    supervisor_signal_max: float = 10.0
    supervisor_lower_limit: float = 2.0
    supervisor_upper_limit: float = 8.0
    supervisor_widened_lower: float = 0.0
    supervisor_widened_upper: float = 10.0
    supervisor_restore_margin: float = 1.0
    supervisor_initial_extender_signal: float = 5.0
    supervisor_start_on_nu: int = 1
    supervisor_switch_hold_time: float = 0.0
    supervisor_glitch_learning_gain: float = 0.0
    supervisor_glitch_window: float = 10e-3
    limit_travel_min: float = -25e-3
    limit_travel_max: float = 25e-3
    limit_max_velocity: float = 1e-3
    limit_max_acceleration: float = 0.05
    limit_max_jerk: float = 5.0
    limit_following_error_limit: float = 20e-6
    limit_stall_time: float = 0.1
    limit_stall_min_error: float = 1e-6
    limit_join_tolerance: float = 1e-6

    def _check(self) -> None:
        _one_of('STREAM_CONFIG.require_homing', self.require_homing, (0, 1))
        _one_of('STREAM_CONFIG.supervisor_start_on_nu', self.supervisor_start_on_nu, (0, 1))
        for f in dataclasses.fields(self):
            if f.name in _INTEGER_CONFIG_FIELDS or f.type != 'float':
                continue
            value = getattr(self, f.name)
            if f.name == 'limit_max_jerk' and value == math.inf:
                continue            # no jerk limit
            _finite(f'STREAM_CONFIG.{f.name}', value)

    def group(self, prefix: str) -> dict:
        """
        Return the fields ``<prefix>_<name>`` as ``{name: value}``.

        Parameters
        ----------
        prefix : str
            ``'regulator'``, ``'supervisor'`` or ``'limit'``.

        Returns
        -------
        dict
            Keyword arguments of RegulatorParameters, SupervisorParameters or LoopLimits.

        """
        names = {'regulator': REGULATOR_FIELDS, 'supervisor': SUPERVISOR_FIELDS,
                 'limit': LIMIT_FIELDS}[prefix]
        out = {name: getattr(self, f'{prefix}_{name}') for name in names}
        if prefix == 'supervisor':
            out['start_on_nu'] = bool(out['start_on_nu'])
        return out


def stream_config(regulator, supervisor, limits, **timing) -> StreamConfig:
    """
    Build a STREAM_CONFIG from the loop's settings objects.

    Parameters
    ----------
    regulator, supervisor, limits : dataclass
        RegulatorParameters, SupervisorParameters and LoopLimits (read by field name).
    **timing
        ``sample_rate``, ``batch_ticks``, ``require_homing``, ``link_timeout_us``,
        ``hold_timeout_us`` (defaults: :class:`StreamConfig`'s).

    Returns
    -------
    StreamConfig
        The message (checked when encoded).

    """
    values = dict(timing)
    if 'require_homing' in values:
        values['require_homing'] = int(bool(values['require_homing']))
    for prefix, obj, names in (('regulator', regulator, REGULATOR_FIELDS),
                               ('supervisor', supervisor, SUPERVISOR_FIELDS),
                               ('limit', limits, LIMIT_FIELDS)):
        for name in names:
            value = getattr(obj, name)
            values[f'{prefix}_{name}'] = int(value) if isinstance(value, bool) else value
    return StreamConfig(**values)


@dataclass(frozen=True)
class StreamConfigAck(Message):
    """
    Device -> host: the outcome of STREAM_CONFIG.

    On a refusal ``field`` is the 1-based index of the offending StreamConfig field (0: none
    in particular) and ``text`` says why; ``buffer_ticks`` is how many ticks of setpoints
    ahead of the current tick the device can queue.
    """

    TYPE: ClassVar[int] = STREAM_CONFIG_ACK
    LAYOUT: ClassVar[struct.Struct] = struct.Struct('<BBHHHI48s')
    TEXT_SIZE: ClassVar[int] = 48
    result: int = RESULT_OK
    stream_state: int = STREAM_SAFE
    field: int = 0
    batch_ticks: int = BATCH_TICKS
    block_ticks: int = BLOCK_TICKS
    buffer_ticks: int = 10_000
    text: str = ''

    def _check(self) -> None:
        _one_of('STREAM_CONFIG_ACK.result', self.result, RESULT_NAMES)
        _one_of('STREAM_CONFIG_ACK.stream_state', self.stream_state, STREAM_STATE_NAMES)
        if self.field > len(dataclasses.fields(StreamConfig)):
            raise ProtocolError(f'STREAM_CONFIG_ACK.field: no field {self.field}')


@dataclass(frozen=True)
class SetpointBlock(Message):
    """
    Host -> device: position setpoints (m) for ``count`` consecutive ticks from ``first_tick``.

    ``block_seq`` numbers the blocks of the session (+1 each); a block whose ``block_seq``
    was applied already is a duplicate and is ignored, one whose ``first_tick`` is not after
    the last tick run is late and never applied. ``positions`` beyond ``count`` are 0.
    """

    TYPE: ClassVar[int] = SETPOINT_BLOCK
    LAYOUT: ClassVar[struct.Struct] = struct.Struct(f'<IBxHQ{BLOCK_TICKS}d')
    ARRAYS: ClassVar[dict[str, int]] = {'positions': BLOCK_TICKS}
    block_seq: int = 0
    flags: int = 0
    count: int = 1
    first_tick: int = 0
    positions: tuple = (0.0,) * BLOCK_TICKS

    def _check(self) -> None:
        _flags('SETPOINT_BLOCK.flags', self.flags, BLOCK_FLAGS)
        if not 1 <= self.count <= BLOCK_TICKS:
            raise ProtocolError(f'SETPOINT_BLOCK.count must be 1-{BLOCK_TICKS}, '
                                f'got {self.count}')
        _all_finite('SETPOINT_BLOCK.positions', self.positions)


def setpoint_block(block_seq: int, first_tick: int, positions, flags: int = 0) -> SetpointBlock:
    """
    Build a SETPOINT_BLOCK from 1 to :data:`BLOCK_TICKS` positions (m).

    Parameters
    ----------
    block_seq : int
        The block's sequence number.
    first_tick : int
        Device tick of ``positions[0]``.
    positions : sequence of float
        Setpoints of consecutive ticks.
    flags : int
        ``BLOCK_REPLACE`` and/or ``BLOCK_END``.

    Returns
    -------
    SetpointBlock
        The message (checked when encoded).

    """
    # an array's tolist() gives Python floats at once (the host's blocks are arrays)
    values = tuple(positions.tolist() if hasattr(positions, 'tolist') else
                   (float(p) for p in positions))
    if not 1 <= len(values) <= BLOCK_TICKS:
        raise ProtocolError(f'a block has 1-{BLOCK_TICKS} positions, got {len(values)}')
    return SetpointBlock(block_seq, flags, len(values), first_tick,
                         values + (0.0,) * (BLOCK_TICKS - len(values)))


#: largest code of a SAMPLE_BATCH's per-tick engaged clamp and mode
BATCH_CODE_MAX = 4


def _check_batch_fields(count: int, stream_state: int, fault_code: int, loop_flags: int,
                        homing_phase: int, homing_index_position: float) -> None:
    """Check a SAMPLE_BATCH's fields other than its arrays (:func:`decode_sample_batch` too)."""
    if not 1 <= count <= BATCH_TICKS:
        raise ProtocolError(f'SAMPLE_BATCH.count must be 1-{BATCH_TICKS}, got {count}')
    _one_of('SAMPLE_BATCH.stream_state', stream_state, STREAM_STATE_NAMES)
    _one_of('SAMPLE_BATCH.fault_code', fault_code, FAULT_NAMES)
    _one_of('SAMPLE_BATCH.homing_phase', homing_phase, HOMING_PHASE_NAMES)
    _flags('SAMPLE_BATCH.loop_flags', loop_flags, LOOP_FLAGS)
    if math.isinf(homing_index_position):   # nan: the mark has not latched
        raise ProtocolError('SAMPLE_BATCH.homing_index_position must not be infinite')


@dataclass(frozen=True)
class SampleBatch(Message):
    """
    Device -> host, every ``batch_ticks`` of a streaming channel: its ticks and its state.

    Per tick ``i < count`` (tick ``first_tick + i``): the position read and the setpoint
    (m; the error is their difference), the extender and clamp signals (V), the engaged
    clamp (``CLAMP_*``) and the loop mode (``MODE_*``); entries beyond ``count`` are 0.
    ``batch_seq`` is +1 per batch (a gap is lost batches). The rest is the state after the
    last tick: the stream, the fault, the setpoint buffer's end (the last tick with a
    setpoint; the buffer level is ``buffer_end_tick - (first_tick + count - 1)``), the last
    block applied, the counters since the session opened, how late the device's ticks ran
    behind its clock (``lateness_us``; 0 on hardware) and the homing state.
    """

    TYPE: ClassVar[int] = SAMPLE_BATCH
    LAYOUT: ClassVar[struct.Struct] = struct.Struct(
        f'<IHBBBBHHQQ10Id{BATCH_TICKS}d{BATCH_TICKS}d{BATCH_TICKS}f{BATCH_TICKS}f'
        f'{BATCH_TICKS}B{BATCH_TICKS}B')
    ARRAYS: ClassVar[dict[str, int]] = {
        'position': BATCH_TICKS, 'setpoint': BATCH_TICKS, 'extender_signal': BATCH_TICKS,
        'clamp_signal': BATCH_TICKS,
        'engaged_clamp': BATCH_TICKS, 'mode': BATCH_TICKS}
    batch_seq: int = 0
    count: int = 1
    stream_state: int = STREAM_IDLE
    fault_code: int = FAULT_NONE
    loop_flags: int = 0
    homing_phase: int = HOMING_NONE
    status: int = 0
    homing_id: int = 0
    first_tick: int = 0
    buffer_end_tick: int = 0
    last_block_seq: int = 0
    late_blocks: int = 0
    duplicate_blocks: int = 0
    refused_blocks: int = 0
    foreign_frames: int = 0
    crc_errors: int = 0
    underruns: int = 0
    switch_count: int = 0
    lateness_us: int = 0
    clock_slip_us: int = 0
    homing_index_position: float = math.nan
    position: tuple = (0.0,) * BATCH_TICKS
    setpoint: tuple = (0.0,) * BATCH_TICKS
    extender_signal: tuple = (0.0,) * BATCH_TICKS
    clamp_signal: tuple = (0.0,) * BATCH_TICKS
    engaged_clamp: tuple = (0,) * BATCH_TICKS
    mode: tuple = (0,) * BATCH_TICKS

    def _check(self) -> None:
        _check_batch_fields(self.count, self.stream_state, self.fault_code, self.loop_flags,
                            self.homing_phase, self.homing_index_position)
        for name in ('position', 'setpoint', 'extender_signal', 'clamp_signal'):
            _all_finite(f'SAMPLE_BATCH.{name}', getattr(self, name))
        for name in ('engaged_clamp', 'mode'):
            values = getattr(self, name)
            # min and max in C: every batch is checked
            if min(values) < 0 or max(values) > BATCH_CODE_MAX:
                bad = next(v for v in values if not 0 <= v <= BATCH_CODE_MAX)
                raise ProtocolError(f'SAMPLE_BATCH.{name}: unknown value {bad}')

    @property
    def last_tick(self) -> int:
        """Return the batch's last tick."""
        return self.first_tick + self.count - 1

    def __eq__(self, other) -> bool:
        """Field by field, NaN equal to NaN (a batch equals its decoded copy)."""
        if not isinstance(other, SampleBatch):
            return NotImplemented
        mine, theirs = self._values(), other._values()
        return all(a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b))
                   for a, b in zip(mine, theirs))

    __hash__ = None


@dataclass(frozen=True)
class StreamCommand(Message):
    """
    Host -> device: a command to the device's axis loop (answered by STREAM_RESULT).

    ``request_id`` is echoed in the result (a repeated id is answered again, not run again).
    HOME uses ``direction`` (+1/-1) and ``args`` = (velocity m/s, acceleration m/s^2,
    max_travel m, home_offset m); the other commands ignore them (0).
    """

    TYPE: ClassVar[int] = STREAM_COMMAND
    LAYOUT: ClassVar[struct.Struct] = struct.Struct('<IBbxx4d')
    ARRAYS: ClassVar[dict[str, int]] = {'args': 4}
    request_id: int = 0
    command: int = CMD_STOP
    direction: int = 0
    args: tuple = (0.0,) * 4

    def _check(self) -> None:
        _one_of('STREAM_COMMAND.command', self.command, COMMAND_NAMES)
        _one_of('STREAM_COMMAND.direction', self.direction, (-1, 0, 1))
        _all_finite('STREAM_COMMAND.args', self.args)


@dataclass(frozen=True)
class StreamResult(Message):
    """
    Device -> host: the outcome of a STREAM_COMMAND.

    ``tick`` is the device tick from which the command acts (STOP: the first tick under the
    stop); ``value`` a command-specific number (HOME: the homing run's id); ``text`` the
    loop's reason for a refusal.
    """

    TYPE: ClassVar[int] = STREAM_RESULT
    LAYOUT: ClassVar[struct.Struct] = struct.Struct('<IBBxxQI48s')
    TEXT_SIZE: ClassVar[int] = 48
    request_id: int = 0
    command: int = CMD_STOP
    result: int = RESULT_OK
    tick: int = 0
    value: int = 0
    text: str = ''

    def _check(self) -> None:
        _one_of('STREAM_RESULT.command', self.command, COMMAND_NAMES)
        _one_of('STREAM_RESULT.result', self.result, RESULT_NAMES)


MESSAGE_TYPES: dict[int, type[Message]] = {
    cls.TYPE: cls for cls in (Hello, HelloAck, Config, Arm, Disarm, ClearFault, Reply, Sample,
                              Command, Heartbeat, Fault, StreamConfig, StreamConfigAck,
                              SetpointBlock, SampleBatch, StreamCommand, StreamResult)}
#: The messages of the streaming mode (version 2).
STREAMING_TYPES = (STREAM_CONFIG, STREAM_CONFIG_ACK, SETPOINT_BLOCK, SAMPLE_BATCH,
                   STREAM_COMMAND, STREAM_RESULT)
#: HELLO and HELLO_ACK keep their layout in every protocol version, so that two ends of
#: different versions can still tell each other which version they speak.
VERSION_FREE_TYPES = (HELLO, HELLO_ACK)


def layout_description() -> str:
    """Return the canonical text of every layout; :data:`LAYOUT_HASH` is its CRC-32 (zlib)."""
    parts = [f'header:{HEADER.format}:magic,version,type,channel,flags,length,session,seq,'
             f'ack,tick', f'crc:{CRC.format}:crc16-ccitt-false']
    for type_id, cls in sorted(MESSAGE_TYPES.items()):
        names = ','.join(f.name for f in dataclasses.fields(cls))
        parts.append(f'{type_id:#04x}:{cls.__name__}:{cls.LAYOUT.format}:{names}')
    return ';'.join(parts)


LAYOUT_HASH = zlib.crc32(layout_description().encode('ascii'))


# ----------------------------------------------------------------------------- frames

@dataclass(frozen=True)
class Frame:
    """
    One datagram: header fields and the payload message.

    Attributes
    ----------
    message : Message
        The payload; its class gives the type.
    channel : int
        Channel index on the device (0 in HELLO: the name in the payload selects it).
    session : int
        Session token from HELLO_ACK (0 in HELLO and in a refusing HELLO_ACK).
    seq : int
        The sender's sequence number, +1 per frame sent on this session (mod 2**32).
    ack : int
        The last ``seq`` received from the peer (0: none yet).
    tick : int
        Device tick: the device's current tick; in host frames the tick of the latest
        SAMPLE the host received.
    version : int
        Protocol version of the sender.
    flags : int
        Reserved, 0.

    """

    message: Message
    channel: int = 0
    session: int = 0
    seq: int = 0
    ack: int = 0
    tick: int = 0
    version: int = PROTOCOL_VERSION
    flags: int = 0


def _encode_payload(message: Message) -> bytes:
    message._check()
    values = []
    arrays = message.ARRAYS
    for f in dataclasses.fields(message):
        value = getattr(message, f.name)
        if f.name in arrays:
            if not isinstance(value, (tuple, list)) or len(value) != arrays[f.name]:
                raise ProtocolError(f'{type(message).__name__}.{f.name} has '
                                    f'{arrays[f.name]} elements, got {len(value)}')
            values.extend(value)
            continue
        values.append(_name_bytes(value) if f.name == 'channel_name'
                      else value.encode('ascii', 'replace')[:message.TEXT_SIZE]
                      if f.name == 'text' else value)
    try:
        return message.LAYOUT.pack(*values)
    except (struct.error, OverflowError) as exc:
        raise ProtocolError(f'{type(message).__name__}: {exc}') from None


def encode(frame: Frame) -> bytes:
    """
    Encode ``frame`` as a datagram.

    Parameters
    ----------
    frame : Frame
        Header fields and message.

    Returns
    -------
    bytes
        The datagram, CRC included.

    Raises
    ------
    ProtocolError
        If a field does not fit its layout.

    """
    if not isinstance(frame.message, Message) or frame.message.TYPE not in MESSAGE_TYPES:
        raise ProtocolError(f'not a protocol message: {frame.message!r}')
    payload = _encode_payload(frame.message)
    try:
        head = HEADER.pack(MAGIC, frame.version, frame.message.TYPE, frame.channel, frame.flags,
                           len(payload), frame.session, frame.seq, frame.ack, frame.tick)
    except struct.error as exc:
        raise ProtocolError(f'header: {exc}') from None
    body = head + payload
    return body + CRC.pack(crc16(body))


def _check_envelope(data: bytes) -> tuple:
    """Length, magic, CRC and payload length; returns the unpacked header."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(f'a frame is bytes, got {type(data).__name__}')
    n = len(data)
    if n < HEADER_SIZE + CRC_SIZE:
        raise ProtocolError(f'frame too short: {n} bytes (header and CRC are '
                            f'{HEADER_SIZE + CRC_SIZE})')
    head = HEADER.unpack_from(data, 0)
    if head[0] != MAGIC:
        raise ProtocolError(f'bad magic {head[0]:#06x} (expected {MAGIC:#06x})')
    if head[5] != n - HEADER_SIZE - CRC_SIZE:
        raise ProtocolError(f'payload length {head[5]} does not match the datagram '
                            f'({n} bytes)')
    (crc,) = CRC.unpack_from(data, n - CRC_SIZE)
    if crc != crc16(memoryview(data)[:n - CRC_SIZE]):
        raise CrcError('CRC mismatch')
    return head


@functools.lru_cache(maxsize=None)
def _field_plan(cls: type) -> tuple[tuple[str, int, int], ...]:
    """(name, first value in the unpacked layout, array length or 0) of each field."""
    plan, start = [], 0
    for f in dataclasses.fields(cls):
        n = cls.ARRAYS.get(f.name, 0)
        plan.append((f.name, start, n))
        start += n or 1
    return tuple(plan)


def decode(data: bytes) -> Frame:
    """
    Decode the frame in ``data``.

    Parameters
    ----------
    data : bytes
        One datagram.

    Returns
    -------
    Frame
        The header fields and the message.

    Raises
    ------
    ProtocolError
        For anything that is not a valid frame.

    """
    head = _check_envelope(data)
    _, version, type_id, channel, flags, length, session, seq, ack, tick = head
    cls = MESSAGE_TYPES.get(type_id)
    if cls is None:
        raise ProtocolError(f'unknown message type {type_id:#04x}')
    if version != PROTOCOL_VERSION and type_id not in VERSION_FREE_TYPES:
        raise ProtocolError(f'protocol version {version} (this end speaks '
                            f'{PROTOCOL_VERSION})')
    if length != cls.LAYOUT.size:
        raise ProtocolError(f'{cls.__name__} payload is {cls.LAYOUT.size} bytes, got {length}')
    flat = cls.LAYOUT.unpack_from(data, HEADER_SIZE)
    values = []
    for name, start, n in _field_plan(cls):
        if n:
            values.append(flat[start:start + n])
            continue
        value = flat[start]
        if name == 'channel_name':
            value = _name_str(value)
        elif name == 'text':
            value = value.rstrip(b'\0').decode('ascii', 'replace')
        values.append(value)
    message = cls(*values)
    message._check()
    return Frame(message, channel, session, seq, ack, tick, version, flags)


# ----------------------------------------------------------------------------- hot path

_SAMPLE_LAYOUT = Sample.LAYOUT
_COMMAND_LAYOUT = Command.LAYOUT
_SAMPLE_FRAME_SIZE = HEADER_SIZE + _SAMPLE_LAYOUT.size + CRC_SIZE
_COMMAND_BODY = struct.Struct('<HBBBBHIIIQQff')
_SAMPLE_BODY = struct.Struct('<HBBBBHIIIQqqHBxffI')
_COMMAND_FRAME_SIZE = _COMMAND_BODY.size + CRC_SIZE


def _fast_header(data: bytes, type_id: int, frame_size: int, name: str = '') -> tuple:
    """Read the header of a frame that must be of ``type_id`` and ``frame_size`` bytes."""
    head = _check_envelope(data)
    name = name or MESSAGE_TYPES[type_id].__name__.upper()
    if head[2] != type_id:
        raise ProtocolError(f'not a {name}: type {head[2]:#04x}')
    if head[1] != PROTOCOL_VERSION:
        raise ProtocolError(f'protocol version {head[1]} (this end speaks {PROTOCOL_VERSION})')
    if len(data) != frame_size:
        raise ProtocolError(f'{name} frame is {frame_size} bytes, got {len(data)}')
    return head


def encode_command(channel: int, session: int, seq: int, ack: int, tick: int, for_tick: int,
                   extender_signal: float, clamp_signal: float) -> bytes:
    """
    Encode a COMMAND datagram (same bytes as :func:`encode` of a :class:`Command` frame).

    The signals must be finite (the caller, the controller, guarantees it).

    Parameters
    ----------
    channel, session, seq, ack, tick : int
        The header fields (:class:`Frame`).
    for_tick : int
        The tick the signals are for.
    extender_signal, clamp_signal : float
        The signals (V).

    Returns
    -------
    bytes
        The datagram.

    """
    body = _COMMAND_BODY.pack(MAGIC, PROTOCOL_VERSION, COMMAND, channel, 0, _COMMAND_LAYOUT.size,
                              session, seq, ack, tick, for_tick, extender_signal, clamp_signal)
    return body + CRC.pack(crc16(body))


def decode_sample(data: bytes) -> tuple[int, int, int, int, int, int, int, int, int, float,
                                        float, int]:
    """
    Decode a SAMPLE datagram as a tuple, without building objects.

    Use :func:`decode` for any frame that is not a SAMPLE.

    Parameters
    ----------
    data : bytes
        One datagram.

    Returns
    -------
    tuple
        ``(channel, session, seq, ack, tick, encoder_count, index_count, status,
        fault_code, extender_signal, clamp_signal, late_commands)``.

    Raises
    ------
    ProtocolError
        If ``data`` is not a valid SAMPLE frame (including a valid frame of another type).

    """
    head = _fast_header(data, SAMPLE, _SAMPLE_FRAME_SIZE)
    count, index, status, fault, ext, clamp, late = _SAMPLE_LAYOUT.unpack_from(data,
                                                                               HEADER_SIZE)
    if fault not in FAULT_NAMES:
        raise ProtocolError(f'SAMPLE.fault_code: unknown value {fault}')
    if not (math.isfinite(ext) and math.isfinite(clamp)):
        raise ProtocolError('SAMPLE signals must be finite')
    return (head[3], head[6], head[7], head[8], head[9], count, index, status, fault, ext,
            clamp, late)


def encode_sample(channel: int, session: int, seq: int, ack: int, tick: int,
                  encoder_count: int, index_count: int, status: int, fault_code: int,
                  extender_signal: float, clamp_signal: float, late_commands: int) -> bytes:
    """
    Encode a SAMPLE datagram (same bytes as :func:`encode` of a :class:`Sample` frame).

    Parameters
    ----------
    channel, session, seq, ack, tick : int
        The header fields (:class:`Frame`).
    encoder_count, index_count, status, fault_code, late_commands : int
        The payload's integer fields (:class:`Sample`).
    extender_signal, clamp_signal : float
        The signals the device applies (V).

    Returns
    -------
    bytes
        The datagram.

    """
    body = _SAMPLE_BODY.pack(MAGIC, PROTOCOL_VERSION, SAMPLE, channel, 0, _SAMPLE_LAYOUT.size,
                             session, seq, ack, tick, encoder_count, index_count, status,
                             fault_code, extender_signal, clamp_signal, late_commands)
    return body + CRC.pack(crc16(body))


def decode_command(data: bytes) -> tuple[int, int, int, int, int, int, float, float]:
    """
    Decode a COMMAND datagram as a tuple, without building objects.

    Parameters
    ----------
    data : bytes
        One datagram.

    Returns
    -------
    tuple
        ``(channel, session, seq, ack, tick, for_tick, extender_signal, clamp_signal)``.

    Raises
    ------
    ProtocolError
        If ``data`` is not a valid COMMAND frame.

    """
    head = _fast_header(data, COMMAND, _COMMAND_FRAME_SIZE)
    for_tick, ext, clamp = _COMMAND_LAYOUT.unpack_from(data, HEADER_SIZE)
    if not (math.isfinite(ext) and math.isfinite(clamp)):
        raise ProtocolError('COMMAND signals must be finite')
    return head[3], head[6], head[7], head[8], head[9], for_tick, ext, clamp


_BATCH_HEAD = struct.Struct('<IHBBBBHHQQ10Id')   # SampleBatch.LAYOUT up to its arrays
_BATCH_FRAME_SIZE = HEADER_SIZE + SampleBatch.LAYOUT.size + CRC_SIZE
# the per-tick arrays come in pairs of one type: position and setpoint (float64), the two
# signals (float32), the engaged clamp and the mode (uint8)
_BATCH_F8_AT = HEADER_SIZE + _BATCH_HEAD.size
_BATCH_F4_AT = _BATCH_F8_AT + 2 * 8 * BATCH_TICKS
_BATCH_U1_AT = _BATCH_F4_AT + 2 * 4 * BATCH_TICKS
_BATCH_PAIRS = (('position', 'setpoint'), ('extender_signal', 'clamp_signal'),
                ('engaged_clamp', 'mode'))


class BatchFrame(NamedTuple):
    """
    A SAMPLE_BATCH frame as :func:`decode_sample_batch` reads it.

    ``fields`` are the :class:`SampleBatch` fields before its arrays, in their order
    (``batch_seq`` to ``homing_index_position``); ``arrays`` its six per-tick arrays in their
    order, ``count`` entries each (float64 for the positions and the signals, uint8 for the
    codes; read-only).
    """

    channel: int
    session: int
    seq: int
    ack: int
    tick: int
    flags: int
    fields: tuple
    arrays: tuple
    data: bytes

    @property
    def message(self) -> SampleBatch:
        """Return the batch as :func:`decode` reads it (built on demand, at its cost)."""
        return decode(self.data).message


def decode_sample_batch(data: bytes) -> BatchFrame:
    """
    Decode a SAMPLE_BATCH datagram as tuples and arrays, without building objects.

    Accepts and refuses exactly what :func:`decode` does for a SAMPLE_BATCH frame, at a
    fraction of its cost (a host takes one every 5 ms per axis); use :func:`decode` for any
    frame that is not a SAMPLE_BATCH.

    Parameters
    ----------
    data : bytes
        One datagram.

    Returns
    -------
    BatchFrame
        Its header, fields and arrays.

    Raises
    ------
    ProtocolError
        If ``data`` is not a valid SAMPLE_BATCH frame (including a valid frame of another
        type).

    """
    head = _fast_header(data, SAMPLE_BATCH, _BATCH_FRAME_SIZE, 'SAMPLE_BATCH')
    fields = _BATCH_HEAD.unpack_from(data, HEADER_SIZE)
    count = fields[1]
    _check_batch_fields(count, fields[2], fields[3], fields[4], fields[5], fields[-1])
    n = BATCH_TICKS
    f8 = np.frombuffer(data, '<f8', 2 * n, _BATCH_F8_AT)
    f4 = np.frombuffer(data, '<f4', 2 * n, _BATCH_F4_AT)
    if not (np.isfinite(f8).all() and np.isfinite(f4).all()):
        for names, values in zip(_BATCH_PAIRS, (f8, f4)):
            bad = np.flatnonzero(~np.isfinite(values))
            if len(bad):
                raise ProtocolError(f'SAMPLE_BATCH.{names[bad[0] // n]} must be finite, '
                                    f'got {values[bad[0]]!r}')
    codes = data[_BATCH_U1_AT:_BATCH_U1_AT + 2 * n]
    if max(codes) > BATCH_CODE_MAX:   # bytes: one C loop
        bad = next(k for k, v in enumerate(codes) if v > BATCH_CODE_MAX)
        raise ProtocolError(f'SAMPLE_BATCH.{_BATCH_PAIRS[2][bad // n]}: unknown value '
                            f'{codes[bad]}')
    u1 = np.frombuffer(codes, np.uint8)
    arrays = (f8[:count], f8[n:n + count], f4[:count].astype(np.float64),
              f4[n:n + count].astype(np.float64), u1[:count], u1[n:n + count])
    return BatchFrame(head[3], head[6], head[7], head[8], head[9], head[4], fields, arrays,
                      data)


def decode_or_none(decoder, data: bytes, on_error):
    """
    Decode, or report a bad frame and return None.

    For receivers that count bad frames (CRC failures apart) and drop them.

    Parameters
    ----------
    decoder : callable
        :func:`decode`, :func:`decode_sample` or :func:`decode_command`.
    data : bytes
        One datagram.
    on_error : callable
        Called with ``is_crc_failure`` (bool) on a ProtocolError.

    Returns
    -------
    object or None
        ``decoder(data)``, or None for a bad frame.

    """
    try:
        return decoder(data)
    except ProtocolError as exc:
        on_error(isinstance(exc, CrcError))
        return None


def frame_type(data: bytes) -> int:
    """
    Return the type byte of a datagram, without validating it.

    Parameters
    ----------
    data : bytes
        One datagram.

    Returns
    -------
    int
        The type byte; -1 if the datagram is too short to have one.

    """
    return data[3] if len(data) >= 4 else -1


def status_text(status: int) -> str:
    """
    Spell the status bits as words.

    Parameters
    ----------
    status : int
        ``STATUS_*`` bits.

    Returns
    -------
    str
        For example ``'armed, configured'``; ``'none'`` if no bit is set.

    """
    words = [name for bit, name in STATUS_BITS.items() if status & bit]
    return ', '.join(words) if words else 'none'


def seq_gap(previous: int, current: int) -> int:
    """
    Frames missing between two sequence numbers (mod 2**32).

    Parameters
    ----------
    previous, current : int
        The last sequence number received and the new one.

    Returns
    -------
    int
        Frames missing between them; < 0 for an old or duplicate frame.

    """
    d = (current - previous) & 0xFFFFFFFF
    if d >= 0x80000000:
        return d - 0x100000000
    return d - 1
