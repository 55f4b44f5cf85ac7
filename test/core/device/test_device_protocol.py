"""Device protocol codec: every message round-trips; malformed bytes raise ProtocolError only."""
import dataclasses
import math
import struct

from hypothesis import given, HealthCheck, settings
from hypothesis import strategies as st
from piezoworm_ros.core.device import protocol as dp
import pytest

pytestmark = pytest.mark.unit
# deadline=None: the examples are fast, but this machine is shared; a timing limit per
# example would test the load, not the codec

F32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
U8 = st.integers(0, 0xFF)
U16 = st.integers(0, 0xFFFF)
U32 = st.integers(0, 0xFFFFFFFF)
U64 = st.integers(0, 2**64 - 1)
I64 = st.integers(-2**63, 2**63 - 1)
NAME = st.text(st.characters(min_codepoint=0x21, max_codepoint=0x7e), min_size=1,
               max_size=dp.CHANNEL_NAME_SIZE)
FAULT_CODE = st.sampled_from(sorted(dp.FAULT_NAMES))
RESULT = st.sampled_from(sorted(dp.RESULT_NAMES))
POSITIVE = st.floats(1e-3, 1e12)


def _builds(cls, **fields):
    return cls, st.builds(cls, **fields)


MESSAGE_STRATEGIES = dict((
    _builds(dp.Hello, protocol_version=U16, flags=U16, layout_hash=U32, nonce=U32,
            channel_name=NAME),
    _builds(dp.HelloAck, protocol_version=U16, result=RESULT, channel_count=U8,
            index_support=st.sampled_from([0, 1]),
            layout_hash=U32, session_token=U32, nonce=U32, device_id=U32,
            firmware_version=U32, boot_id=U32, sample_rate=POSITIVE,
            counts_per_metre=POSITIVE, channel_name=NAME),
    _builds(dp.Config, watchdog_timeout_us=U32, extender_min=F32, extender_max=F32,
            clamp_min=F32, clamp_max=F32,
            safe_extender=st.sampled_from([dp.SAFE_EXTENDER_HOLD, dp.SAFE_EXTENDER_RAMP]),
            ramp_rate=F32, extender_safe=F32),
    _builds(dp.Arm), _builds(dp.Disarm), _builds(dp.ClearFault),
    _builds(dp.Reply, request_type=st.sampled_from([dp.CONFIG, dp.ARM, dp.DISARM,
                                                    dp.CLEAR_FAULT]),
            result=RESULT, status=U16),
    _builds(dp.Sample, encoder_count=I64, index_count=I64, status=U16, fault_code=FAULT_CODE,
            extender_signal=F32, clamp_signal=F32, late_commands=U32),
    _builds(dp.Command, for_tick=U64, extender_signal=F32, clamp_signal=F32),
    _builds(dp.Heartbeat, status=U16, fault_code=FAULT_CODE, late_commands=U32,
            foreign_frames=U32, crc_errors=U32),
    _builds(dp.Fault, code=FAULT_CODE, status=U16, value_us=U32,
            text=st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7e), max_size=32)
            .map(str.rstrip)),
))
MESSAGES = st.one_of(*MESSAGE_STRATEGIES.values())
FRAMES = st.builds(dp.Frame, message=MESSAGES, channel=U8, session=U32, seq=U32, ack=U32,
                   tick=U64)


def test_every_message_type_is_covered_by_the_strategy():
    # the streaming messages have their own strategies (test_device_protocol_v2.py)
    per_tick = {cls for t, cls in dp.MESSAGE_TYPES.items() if t not in dp.STREAMING_TYPES}
    assert set(MESSAGE_STRATEGIES) == per_tick


@settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(FRAMES)
def test_every_frame_round_trips(frame):
    data = dp.encode(frame)
    assert len(data) == dp.HEADER_SIZE + frame.message.LAYOUT.size + dp.CRC_SIZE
    assert len(data) <= dp.MAX_FRAME_SIZE
    assert dp.decode(data) == frame


@settings(deadline=None)
@given(st.builds(dp.Frame, message=st.builds(dp.Sample, encoder_count=I64, index_count=I64,
                                             status=U16, fault_code=FAULT_CODE,
                                             extender_signal=F32, clamp_signal=F32,
                                             late_commands=U32),
                 channel=U8, session=U32, seq=U32, ack=U32, tick=U64))
def test_fast_sample_codec_agrees_with_the_generic_one(frame):
    m = frame.message
    assert dp.decode_sample(dp.encode(frame)) == (
        frame.channel, frame.session, frame.seq, frame.ack, frame.tick, m.encoder_count,
        m.index_count, m.status, m.fault_code, m.extender_signal, m.clamp_signal,
        m.late_commands)
    assert dp.encode_sample(frame.channel, frame.session, frame.seq, frame.ack, frame.tick,
                            *dataclasses.astuple(m)) == dp.encode(frame)


@settings(deadline=None)
@given(U8, U32, U32, U32, U64, U64, F32, F32)
def test_fast_command_codec_gives_the_generic_bytes(channel, session, seq, ack, tick,
                                                    for_tick, ext, clamp):
    frame = dp.Frame(dp.Command(for_tick, ext, clamp), channel, session, seq, ack, tick)
    data = dp.encode_command(channel, session, seq, ack, tick, for_tick, ext, clamp)
    assert data == dp.encode(frame)
    assert dp.decode_command(data) == (channel, session, seq, ack, tick, for_tick, ext, clamp)


def test_wire_layout_is_little_endian_and_fixed():
    data = dp.encode(dp.Frame(dp.Command(for_tick=0x0102030405060708, extender_signal=1.5,
                                         clamp_signal=10.0),
                              channel=1, session=0xAABBCCDD, seq=7, ack=6, tick=0x10))
    assert data[:2] == b'PW'
    assert data[2] == dp.PROTOCOL_VERSION and data[3] == dp.COMMAND and data[4] == 1
    assert struct.unpack_from('<H', data, 6)[0] == 16
    assert data[8:12] == bytes.fromhex('DDCCBBAA')
    assert data[28:36] == bytes.fromhex('0807060504030201')
    assert struct.unpack_from('<ff', data, 36) == (1.5, 10.0)
    assert len(data) == 28 + 16 + 2


def test_crc_is_crc16_ccitt_false():
    # the standard check value of CRC-16/CCITT-FALSE
    assert dp.crc16(b'123456789') == 0x29B1


def test_layout_hash_follows_the_layouts():
    assert dp.LAYOUT_HASH == __import__('zlib').crc32(dp.layout_description().encode())
    assert 'Sample:<qqHBxffI' in dp.layout_description()


@pytest.mark.parametrize('mutate, reason', [
    (lambda b: b[:10], 'too short'),
    (lambda b: b'XX' + b[2:], 'bad magic'),
    (lambda b: b[:-3] + bytes([b[-3] ^ 1]) + b[-2:], 'CRC mismatch'),
    (lambda b: b[:-1] + bytes([b[-1] ^ 0x80]), 'CRC mismatch'),
    (lambda b: b + b'\0', 'payload length'),
])
def test_malformed_frames_name_the_reason(mutate, reason):
    data = dp.encode(dp.Frame(dp.Sample(encoder_count=5), session=1, seq=2, tick=3))
    with pytest.raises(dp.ProtocolError, match=reason):
        dp.decode(mutate(data))
    with pytest.raises(dp.ProtocolError, match=reason):
        dp.decode_sample(mutate(data))
    with pytest.raises(dp.ProtocolError):
        dp.decode_command(mutate(data))


def test_crc_failures_are_told_apart():
    data = bytearray(dp.encode(dp.Frame(dp.Arm())))
    data[-1] ^= 1
    with pytest.raises(dp.CrcError):
        dp.decode(bytes(data))
    with pytest.raises(dp.ProtocolError) as info:
        dp.decode(b'XX' + bytes(data[2:]))
    assert not isinstance(info.value, dp.CrcError)


def _reframe(body: bytes) -> bytes:
    return body + dp.CRC.pack(dp.crc16(body))


def test_other_version_is_refused_except_for_the_handshake():
    sample = bytearray(dp.encode(dp.Frame(dp.Sample())))[:-2]
    sample[2] = 1
    with pytest.raises(dp.ProtocolError, match='protocol version 1 .*speaks 2'):
        dp.decode(_reframe(bytes(sample)))
    ack = bytearray(dp.encode(dp.Frame(dp.HelloAck(protocol_version=1, channel_name='x'))))[:-2]
    ack[2] = 1
    frame = dp.decode(_reframe(bytes(ack)))
    assert frame.version == 1 and frame.message.protocol_version == 1


@pytest.mark.parametrize('message', [
    dp.Command(extender_signal=math.nan), dp.Command(clamp_signal=math.inf),
    dp.Config(ramp_rate=math.nan), dp.Config(safe_extender=7), dp.Reply(request_type=dp.SAMPLE),
    dp.Sample(fault_code=200), dp.Hello(channel_name=''), dp.Hello(channel_name='x' * 17),
    dp.Hello(channel_name='\u00e9'), dp.HelloAck(sample_rate=0.0, channel_name='x'),
])
def test_unencodable_messages_are_refused(message):
    with pytest.raises(dp.ProtocolError):
        dp.encode(dp.Frame(message))


def test_a_valid_crc_does_not_make_bad_contents_valid():
    body = bytearray(dp.encode(dp.Frame(dp.Command(extender_signal=1.0))))[:-2]
    struct.pack_into('<f', body, 36, math.nan)
    with pytest.raises(dp.ProtocolError, match='finite'):
        dp.decode(_reframe(bytes(body)))
    body[3] = 0x7F
    with pytest.raises(dp.ProtocolError, match='unknown message type'):
        dp.decode(_reframe(bytes(body)))


def test_helpers():
    assert dp.seq_gap(5, 6) == 0 and dp.seq_gap(5, 9) == 3 and dp.seq_gap(5, 5) == -1
    assert dp.seq_gap(0xFFFFFFFF, 0) == 0 and dp.seq_gap(7, 3) == -4
    assert dp.status_text(dp.STATUS_ARMED | dp.STATUS_WATCHDOG_TRIPPED) == \
        'armed, watchdog tripped'
    assert dp.status_text(0) == 'none'


def _decode_or_protocol_error(data: bytes) -> None:
    for fn in (dp.decode, dp.decode_sample, dp.decode_command):
        try:
            fn(data)
        except dp.ProtocolError:
            pass


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=200))
def test_random_bytes_raise_only_protocol_error(data):
    _decode_or_protocol_error(data)


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(FRAMES, st.lists(st.tuples(st.integers(0, 200), U8), min_size=1, max_size=6),
       st.booleans(), st.integers(0, 60))
def test_mutated_frames_raise_only_protocol_error(frame, edits, fix_crc, cut):
    """
    Byte flips anywhere and truncations raise ProtocolError only.

    The flips are made optionally with a recomputed CRC, to reach the payload checks.
    """
    data = bytearray(dp.encode(frame))
    for position, value in edits:
        data[position % len(data)] = value
    if fix_crc:
        data = bytearray(_reframe(bytes(data[:-2])))
    _decode_or_protocol_error(bytes(data))
    _decode_or_protocol_error(bytes(data[:max(0, len(data) - cut)]))


def test_non_bytes_input_is_a_protocol_error():
    with pytest.raises(dp.ProtocolError):
        dp.decode('not bytes')  # type: ignore[arg-type]


def test_message_fields_are_documented_in_the_spec():
    """docs/device_protocol.md names every message and field the codec defines."""
    from pathlib import Path
    doc = (Path(__file__).resolve().parents[3] / 'docs' / 'device_protocol.md').read_text()
    for cls in dp.MESSAGE_TYPES.values():
        assert cls.LAYOUT.format in doc, cls.__name__
        for f in dataclasses.fields(cls):
            assert f'`{f.name}`' in doc, f'{cls.__name__}.{f.name}'
    assert f'{dp.LAYOUT_HASH:#010x}' in doc


def test_decode_or_none_reports_the_kind_of_failure():
    seen = []
    good = dp.encode(dp.Frame(dp.Arm()))
    assert dp.decode_or_none(dp.decode, good, seen.append) == dp.decode(good)
    assert dp.decode_or_none(dp.decode, good[:-1] + bytes([good[-1] ^ 1]), seen.append) is None
    assert dp.decode_or_none(dp.decode_sample, good, seen.append) is None
    assert seen == [True, False]
