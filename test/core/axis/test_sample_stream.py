"""SampleRing: every sample written is read once, in order; what is lost is counted."""
from hypothesis import given, settings
from hypothesis import strategies as st
import numpy as np
from piezoworm_ros.core.axis.sample_stream import ring_nbytes, SampleRing
import pytest

pytestmark = pytest.mark.unit


def _write(ring, first, n):
    x = np.arange(first, first + n, dtype=float)
    ring.write(first, x, -x, 2 * x, 3 * x, (x % 3).astype(np.uint8), 2,
               (x % 7).astype(np.uint32))


def _check_values(block):
    x = np.arange(block.first_index, block.first_index + len(block), dtype=float)
    np.testing.assert_array_equal(block.position, x)
    np.testing.assert_array_equal(block.setpoint, -x)
    np.testing.assert_array_equal(block.error, -2 * x)
    np.testing.assert_array_equal(block.extender_signal, 2 * x)
    np.testing.assert_array_equal(block.clamp_signal, 3 * x)
    np.testing.assert_array_equal(block.engaged_clamp, x % 3)
    np.testing.assert_array_equal(block.switch_count, x % 7)
    assert set(block.mode.tolist()) <= {2}


@settings(max_examples=100, deadline=None)
@given(capacity=st.integers(1, 40),
       steps=st.lists(st.tuples(st.integers(0, 60), st.integers(0, 30), st.booleans(),
                                st.integers(1, 50)), min_size=1, max_size=30))
def test_reader_sees_every_sample_once_or_counts_it_missing(capacity, steps):
    ring = SampleRing(capacity)
    end, since, seen, gaps = 0, 0, [], 0
    for n, jump, read, limit in steps:
        end += jump
        _write(ring, end, n)
        end += n
        if read:
            block = ring.read_since(since, limit=limit)
            assert len(block) <= limit
            _check_values(block)
            if len(block):
                assert block.first_index == since + block.gap
                seen.extend(range(block.first_index, block.first_index + len(block)))
                gaps += block.gap
                since = block.first_index + len(block)
    while True:   # drain
        block = ring.read_since(since)
        if not len(block):
            break
        _check_values(block)
        seen.extend(range(block.first_index, block.first_index + len(block)))
        gaps += block.gap
        since = block.first_index + len(block)
    assert seen == sorted(set(seen))
    assert len(seen) + gaps == since          # every index accounted for
    if seen:
        assert seen[-1] == ring.end_index - 1   # the newest sample is never lost


def test_index_jump_is_a_gap_and_old_slots_are_not_returned():
    ring = SampleRing(10)
    _write(ring, 0, 4)
    _write(ring, 6, 2)          # samples 4 and 5 never ran (the time base paused)
    block = ring.read_since(0)
    assert (block.first_index, len(block), block.gap) == (0, 4, 0)
    block = ring.read_since(4)
    assert (block.first_index, len(block), block.gap) == (6, 2, 2)
    _check_values(block)
    assert ring.written == 6 and ring.end_index == 8


def test_a_reader_in_another_buffer_view_sees_the_writer():
    buf = bytearray(ring_nbytes(16))
    writer, reader = SampleRing(16, buf), SampleRing(16, buf)
    writer.set_time_base(1_700_000_000_123_456_789, 1e-4)
    _write(writer, 0, 5)
    block = reader.read_since(0)
    _check_values(block)
    assert len(block) == 5
    assert reader.time_ns(3) == 1_700_000_000_123_456_789 + 300_000
    assert reader.sample_period == 1e-4


def test_writing_below_the_end_is_refused_and_a_small_buffer_too():
    ring = SampleRing(4)
    _write(ring, 0, 3)
    with pytest.raises(ValueError, match='below the end index'):
        _write(ring, 2, 1)
    with pytest.raises(ValueError, match='bytes needed'):
        SampleRing(4, bytearray(10))
