"""The value the loop process shares with its node: replaced whole, read without a lock."""
import mmap

from hypothesis import given
from hypothesis import strategies as st
import numpy as np
from piezoworm_ros.core.axis.shared_box import SharedBox
import pytest

pytestmark = pytest.mark.unit


def boxes(size=4096, offset=64):
    """Return a writer's and a reader's box on one shared buffer (as the two processes have)."""
    buffer = mmap.mmap(-1, offset + size)
    return SharedBox(buffer, offset, size), SharedBox(buffer, offset, size), buffer


def test_nothing_before_the_first_write_then_the_latest_value():
    writer, reader, _ = boxes()
    assert reader.read() is None
    writer.write({'index': 1})
    assert reader.read() == {'index': 1}
    writer.write({'index': 2})
    assert reader.read() == {'index': 2}


def test_a_value_not_replaced_is_the_same_object_and_a_replaced_one_is_new():
    writer, reader, _ = boxes()
    writer.write([1.0, 2.0])
    first = reader.read()
    assert reader.read() is first
    writer.write([1.0, 2.0])   # equal, but written again: read anew
    again = reader.read()
    assert again == first and again is not first


def test_a_write_left_half_done_times_out_rather_than_returning_a_torn_value():
    writer, reader, buffer = boxes()
    writer.write('complete')
    words = np.ndarray((2,), np.int64, buffer, 64)
    words[0] += 1   # odd: a writer died in the middle of a write
    with pytest.raises(TimeoutError, match='did not finish'):
        reader.read(timeout=0.01)


def test_a_value_too_large_is_refused_and_the_old_one_stays():
    writer, reader, _ = boxes(size=256)
    writer.write('small')
    with pytest.raises(ValueError, match='bytes'):
        writer.write('x' * 1000)
    assert reader.read() == 'small'


@given(st.lists(st.one_of(st.integers(), st.floats(allow_nan=False), st.text(max_size=20)),
                max_size=30))
def test_any_picklable_value_comes_back_equal(value):
    writer, reader, _ = boxes()
    writer.write(value)
    assert reader.read() == value
