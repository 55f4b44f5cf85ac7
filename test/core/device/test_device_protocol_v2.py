"""Protocol version 2 (streaming): messages round-trip, malformed input raises ProtocolError."""
import dataclasses
import math
import struct

from hypothesis import given, HealthCheck, settings
from hypothesis import strategies as st
from piezoworm_ros.core.axis.limits import LoopLimits
from piezoworm_ros.core.device import protocol as dp
from piezoworm_ros.core.model.params import RegulatorParameters, SupervisorParameters
import pytest

pytestmark = pytest.mark.unit
# deadline=None: the examples are fast, but this machine is shared; a timing limit per
# example would test the load, not the codec

F64 = st.floats(allow_nan=False, allow_infinity=False)
F32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
U8 = st.integers(0, 0xFF)
U16 = st.integers(0, 0xFFFF)
U32 = st.integers(0, 0xFFFFFFFF)
U64 = st.integers(0, 2**64 - 1)
TEXT = st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7e), max_size=48).map(
    str.rstrip)


def _tuple(element, n):
    return st.lists(element, min_size=n, max_size=n).map(tuple)


def _finite(value: float) -> float:
    return value if math.isfinite(value) else 0.0


def _packed(code: str, n: int, convert=_finite):
    """
    Draw ``n`` values of struct code ``code`` as one draw of raw bytes.

    A batch's 50-value arrays cost one draw, not 50: drawn one by one, they were most of these
    tests' time. Any bit pattern is a value (``convert`` turns NaN and infinities into 0.0 by
    default, as the finite-float strategies did).
    """
    layout = struct.Struct(f'<{n}{code}')
    return st.binary(min_size=layout.size, max_size=layout.size).map(
        lambda raw: tuple(convert(v) for v in layout.unpack(raw)))


def _stream_config():
    fields = {}
    for f in dataclasses.fields(dp.StreamConfig):
        if f.name in ('require_homing', 'supervisor_start_on_nu'):
            fields[f.name] = st.sampled_from([0, 1])
        elif f.name == 'limit_max_jerk':
            fields[f.name] = F64 | st.just(math.inf)
        elif f.type == 'float':
            fields[f.name] = F64
        elif f.name == 'batch_ticks' or f.name.endswith('operators'):
            fields[f.name] = U16 if f.name == 'batch_ticks' else U8
        else:
            fields[f.name] = U32
    return st.builds(dp.StreamConfig, **fields)


MESSAGE_STRATEGIES = {
    dp.StreamConfig: _stream_config(),
    dp.StreamConfigAck: st.builds(
        dp.StreamConfigAck, result=st.sampled_from(sorted(dp.RESULT_NAMES)),
        stream_state=st.sampled_from(sorted(dp.STREAM_STATE_NAMES)),
        field=st.integers(0, len(dataclasses.fields(dp.StreamConfig))), batch_ticks=U16,
        block_ticks=U16, buffer_ticks=U32, text=TEXT),
    dp.SetpointBlock: st.builds(
        dp.SetpointBlock, block_seq=U32, flags=st.integers(0, dp.BLOCK_FLAGS),
        count=st.integers(1, dp.BLOCK_TICKS), first_tick=U64,
        positions=_packed('d', dp.BLOCK_TICKS)),
    dp.SampleBatch: st.builds(
        dp.SampleBatch, batch_seq=U32, count=st.integers(1, dp.BATCH_TICKS),
        stream_state=st.sampled_from(sorted(dp.STREAM_STATE_NAMES)),
        fault_code=st.sampled_from(sorted(dp.FAULT_NAMES)),
        loop_flags=st.integers(0, dp.LOOP_FLAGS),
        homing_phase=st.sampled_from(sorted(dp.HOMING_PHASE_NAMES)), status=U16,
        homing_id=U16, first_tick=U64, buffer_end_tick=U64, last_block_seq=U32,
        late_blocks=U32, duplicate_blocks=U32, refused_blocks=U32, foreign_frames=U32,
        crc_errors=U32, underruns=U32, switch_count=U32, lateness_us=U32, clock_slip_us=U32,
        homing_index_position=F64 | st.just(math.nan),
        position=_packed('d', dp.BATCH_TICKS), setpoint=_packed('d', dp.BATCH_TICKS),
        extender_signal=_packed('f', dp.BATCH_TICKS),
        clamp_signal=_packed('f', dp.BATCH_TICKS),
        engaged_clamp=_packed('B', dp.BATCH_TICKS, lambda v: v % 3),
        mode=_packed('B', dp.BATCH_TICKS, lambda v: v % 5)),
    dp.StreamCommand: st.builds(
        dp.StreamCommand, request_id=U32, command=st.sampled_from(sorted(dp.COMMAND_NAMES)),
        direction=st.sampled_from([-1, 0, 1]), args=_tuple(F64, 4)),
    dp.StreamResult: st.builds(
        dp.StreamResult, request_id=U32, command=st.sampled_from(sorted(dp.COMMAND_NAMES)),
        result=st.sampled_from(sorted(dp.RESULT_NAMES)), tick=U64, value=U32, text=TEXT),
}
FRAMES = st.builds(dp.Frame, message=st.one_of(*MESSAGE_STRATEGIES.values()), channel=U8,
                   session=U32, seq=U32, ack=U32, tick=U64)


def _reframe(body: bytes) -> bytes:
    return body + dp.CRC.pack(dp.crc16(body))


def _decode_or_protocol_error(data: bytes) -> None:
    try:
        dp.decode(data)
    except dp.ProtocolError:
        pass


def test_every_streaming_message_is_covered_by_the_strategy():
    assert {cls.TYPE for cls in MESSAGE_STRATEGIES} == set(dp.STREAMING_TYPES)
    assert dp.PROTOCOL_VERSION == 2


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(FRAMES)
def test_every_streaming_frame_round_trips(frame):
    data = dp.encode(frame)
    assert len(data) == dp.HEADER_SIZE + frame.message.LAYOUT.size + dp.CRC_SIZE
    assert len(data) <= dp.MAX_FRAME_SIZE
    assert dp.decode(data) == frame


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(FRAMES, st.lists(st.tuples(st.integers(0, 500), U8), min_size=1, max_size=8),
       st.booleans(), st.integers(0, 450))
def test_mutated_streaming_frames_raise_only_protocol_error(frame, edits, fix_crc, cut):
    """Bit and byte flips anywhere and truncations: ProtocolError only (CRC fixed or not)."""
    data = bytearray(dp.encode(frame))
    for position, value in edits:
        data[position % len(data)] ^= value or 1
    if fix_crc:
        data = bytearray(_reframe(bytes(data[:-2])))
    _decode_or_protocol_error(bytes(data))
    _decode_or_protocol_error(bytes(data[:max(0, len(data) - cut)]))


@settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(dp.STREAMING_TYPES), st.binary(max_size=dp.MAX_FRAME_SIZE),
       st.integers(0, 3))
def test_random_payloads_with_a_valid_envelope_raise_only_protocol_error(type_id, payload,
                                                                         version):
    """Any payload bytes under a valid header and CRC: a message, or ProtocolError."""
    body = dp.HEADER.pack(dp.MAGIC, version, type_id, 0, 0, len(payload), 1, 1, 0, 0) + payload
    _decode_or_protocol_error(_reframe(body))


@pytest.mark.parametrize('cls', [dp.StreamConfig, dp.SetpointBlock, dp.SampleBatch,
                                 dp.StreamCommand, dp.StreamResult, dp.StreamConfigAck])
@pytest.mark.parametrize('delta', [-1, 1, 8])
def test_a_wrong_payload_length_is_refused(cls, delta):
    body = bytearray(dp.encode(dp.Frame(cls()))[:-2])
    if delta < 0:
        body = body[:delta]
    else:
        body += bytes(delta)
    struct.pack_into('<H', body, 6, len(body) - dp.HEADER_SIZE)
    with pytest.raises(dp.ProtocolError, match='payload is'):
        dp.decode(_reframe(bytes(body)))


def test_streaming_frames_of_another_version_are_refused():
    body = bytearray(dp.encode(dp.Frame(dp.SampleBatch()))[:-2])
    body[2] = 1
    with pytest.raises(dp.ProtocolError, match='protocol version 1'):
        dp.decode(_reframe(bytes(body)))


def _float_offsets(cls, names):
    """Byte offsets (in the frame) and formats of the named fields' first element."""
    fmt = cls.LAYOUT.format.lstrip('<')
    codes = struct.Struct('<' + fmt)
    # expand the format into one code per value
    expanded = []
    count = ''
    for c in fmt:
        if c.isdigit():
            count += c
            continue
        if c == 'x':
            expanded.extend(['x'] * int(count or 1))
        else:
            expanded.extend([c] * (1 if c == 's' else int(count or 1)))
            if c == 's':
                expanded[-1] = f'{count}s'
        count = ''
    assert codes.size == cls.LAYOUT.size
    offsets, at, value_index, names_flat = {}, 0, 0, []
    for f in dataclasses.fields(cls):
        names_flat.extend([f.name] * cls.ARRAYS.get(f.name, 1))
    for code in expanded:
        if code == 'x':
            at += 1
            continue
        name = names_flat[value_index]
        if name in names and name not in offsets:
            offsets[name] = (dp.HEADER_SIZE + at, code)
        at += struct.calcsize('<' + code)
        value_index += 1
    return offsets


REFUSED_FLOATS = [
    (dp.StreamConfig, 'regulator_gain'), (dp.StreamConfig, 'sample_rate'),
    (dp.StreamConfig, 'limit_travel_max'), (dp.StreamConfig, 'supervisor_glitch_window'),
    (dp.SetpointBlock, 'positions'), (dp.SampleBatch, 'position'),
    (dp.SampleBatch, 'setpoint'), (dp.SampleBatch, 'clamp_signal'), (dp.StreamCommand, 'args'),
]


@pytest.mark.parametrize('cls, name', REFUSED_FLOATS)
@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
def test_non_finite_numbers_are_refused_where_the_spec_says(cls, name, bad):
    offset, code = _float_offsets(cls, {name})[name]
    body = bytearray(dp.encode(dp.Frame(cls()))[:-2])
    struct.pack_into('<' + code, body, offset, bad)
    with pytest.raises(dp.ProtocolError, match='finite'):
        dp.decode(_reframe(bytes(body)))


def test_the_only_non_finite_values_allowed():
    no_jerk_limit = dp.StreamConfig(limit_max_jerk=math.inf)
    assert dp.decode(dp.encode(dp.Frame(no_jerk_limit))).message == no_jerk_limit
    unlatched = dp.SampleBatch(homing_index_position=math.nan)
    assert dp.decode(dp.encode(dp.Frame(unlatched))).message == unlatched
    with pytest.raises(dp.ProtocolError):
        dp.encode(dp.Frame(dp.SampleBatch(homing_index_position=math.inf)))
    with pytest.raises(dp.ProtocolError):
        dp.encode(dp.Frame(dp.StreamConfig(limit_max_jerk=math.nan)))


@pytest.mark.parametrize('message', [
    dp.SetpointBlock(count=0), dp.SetpointBlock(count=dp.BLOCK_TICKS + 1),
    dp.SetpointBlock(flags=0x80), dp.SetpointBlock(positions=(0.0,) * 3),
    dp.SampleBatch(count=0), dp.SampleBatch(stream_state=9), dp.SampleBatch(fault_code=99),
    dp.SampleBatch(mode=(7,) * dp.BATCH_TICKS), dp.SampleBatch(loop_flags=0x80),
    dp.SampleBatch(clamp_signal=(1e39,) * dp.BATCH_TICKS),
    dp.StreamConfig(require_homing=2), dp.StreamConfig(batch_ticks=-1),
    dp.StreamCommand(command=0), dp.StreamCommand(direction=2),
    dp.StreamResult(result=200), dp.StreamConfigAck(field=999),
])
def test_unencodable_streaming_messages_are_refused(message):
    with pytest.raises(dp.ProtocolError):
        dp.encode(dp.Frame(message))


def test_stream_config_carries_the_loop_settings_by_name():
    """The field lists are the dataclasses' fields, and the settings survive the wire."""
    assert dp.REGULATOR_FIELDS == tuple(f.name for f in dataclasses.fields(RegulatorParameters))
    assert dp.SUPERVISOR_FIELDS == tuple(f.name for f in
                                         dataclasses.fields(SupervisorParameters))
    assert dp.LIMIT_FIELDS == tuple(f.name for f in dataclasses.fields(LoopLimits))
    regulator = RegulatorParameters(gain=2.5e6, feedforward_gain=1.5e6,
                                    inverse_hysteresis_width=0.1,
                                    inverse_hysteresis_operators=12)
    supervisor = SupervisorParameters(start_on_nu=False, switch_hold_time=2e-3)
    limits = LoopLimits(max_velocity=2e-3, max_jerk=math.inf, following_error_limit=5e-6)
    config = dp.stream_config(regulator, supervisor, limits, batch_ticks=5,
                              require_homing=True, link_timeout_us=20_000)
    back = dp.decode(dp.encode(dp.Frame(config))).message
    assert RegulatorParameters(**back.group('regulator')) == regulator
    assert SupervisorParameters(**back.group('supervisor')) == supervisor
    assert LoopLimits(**back.group('limit')) == limits
    assert (back.batch_ticks, back.require_homing, back.link_timeout_us) == (5, 1, 20_000)


def test_setpoint_block_helper_pads_and_checks():
    block = dp.setpoint_block(7, 1000, [1e-6, 2e-6], dp.BLOCK_REPLACE)
    assert block.count == 2 and len(block.positions) == dp.BLOCK_TICKS
    assert block.positions[:3] == (1e-6, 2e-6, 0.0)
    assert dp.decode(dp.encode(dp.Frame(block))).message == block
    for bad in ([], [0.0] * (dp.BLOCK_TICKS + 1)):
        with pytest.raises(dp.ProtocolError):
            dp.setpoint_block(1, 0, bad)


def test_streaming_frames_fit_one_datagram():
    for cls in MESSAGE_STRATEGIES:
        assert dp.HEADER_SIZE + cls.LAYOUT.size + dp.CRC_SIZE <= dp.MAX_FRAME_SIZE


def _both_decoders(data: bytes):
    """Decode ``data`` with decode and decode_sample_batch: (fields, arrays) or 'refused' each."""
    try:
        m = dp.decode(data).message
        general = ([getattr(m, f.name) for f in dataclasses.fields(m)
                    if f.name not in m.ARRAYS],
                   [list(getattr(m, name)[:m.count]) for name in m.ARRAYS])
    except dp.ProtocolError:
        general = 'refused'
    try:
        frame = dp.decode_sample_batch(data)
        fast = (list(frame.fields), [a.tolist() for a in frame.arrays])
    except dp.ProtocolError:
        fast = 'refused'
    return general, fast


def _same(a, b) -> bool:
    """Equal, NaN equal to NaN (the homing index position before its mark latched)."""
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(map(_same, a, b))
    return a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b))


BATCH_FRAMES = st.builds(dp.Frame, message=MESSAGE_STRATEGIES[dp.SampleBatch], channel=U8,
                         session=U32, seq=U32, ack=U32, tick=U64)
# bit patterns that are NaN, infinite or out of range where a batch's arrays are
SPECIAL = st.sampled_from([b'\x00\x00\x00\x00\x00\x00\xf0\x7f', b'\x00\x00\xc0\x7f',
                           b'\x00\x00\x80\xff', b'\x05', b'\xff'])


@settings(max_examples=800, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(BATCH_FRAMES, st.lists(st.tuples(st.integers(0, 1500), U8 | SPECIAL), max_size=6),
       st.booleans())
def test_the_batch_fast_path_takes_and_refuses_what_decode_does(frame, edits, fix_crc):
    data = bytearray(dp.encode(frame))
    for position, value in edits:
        at = position % len(data)
        if isinstance(value, bytes):
            data[at:at + len(value)] = value
            data = data[:len(dp.encode(frame))]
        else:
            data[at] ^= value or 1
    if fix_crc:
        data = bytearray(_reframe(bytes(data[:-2])))
    general, fast = _both_decoders(bytes(data))
    assert (general == 'refused') == (fast == 'refused'), (general, fast)
    assert general == 'refused' or _same(list(general), list(fast))


# the batch's fields before its arrays, each byte checked on its own (a stream state, a fault
# code, a flag): edits at random over the whole frame rarely land on a given one
BATCH_FIELDS = range(dp.HEADER_SIZE, dp.HEADER_SIZE + struct.calcsize('<IHBBBBHHQQ10Id'))


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(BATCH_FRAMES, st.sampled_from(BATCH_FIELDS), U8)
def test_the_batch_fast_path_checks_each_field_as_decode_does(frame, at, value):
    data = bytearray(dp.encode(frame))
    data[at] = value
    general, fast = _both_decoders(_reframe(bytes(data[:-2])))
    assert (general == 'refused') == (fast == 'refused'), (at, value, general, fast)
    assert general == 'refused' or _same(list(general), list(fast))


def test_the_batch_fast_path_refuses_other_frames_and_names_a_bad_array_value():
    with pytest.raises(dp.ProtocolError, match='not a SAMPLE_BATCH'):
        dp.decode_sample_batch(dp.encode(dp.Frame(dp.Heartbeat())))
    # the last clamp signal (float32, beyond count) infinite
    body = bytearray(dp.encode(dp.Frame(dp.SampleBatch(count=3)))[:-2])
    struct.pack_into('<f', body, dp.HEADER_SIZE + dp.SampleBatch.LAYOUT.size - 104, math.inf)
    with pytest.raises(dp.ProtocolError, match='clamp_signal must be finite'):
        dp.decode_sample_batch(_reframe(bytes(body)))
    with pytest.raises(dp.ProtocolError, match='clamp_signal must be finite'):
        dp.decode(_reframe(bytes(body)))
