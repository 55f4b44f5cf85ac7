"""The encoder's index mark: latching on a crossing, once per arming."""
from piezoworm_ros.core.model.index_mark import IndexMark
import pytest

pytestmark = pytest.mark.unit


@pytest.mark.parametrize('previous, now, latched', [
    (0.9e-3, 1.1e-3, True), (1.1e-3, 0.9e-3, True), (1e-3, 1.0001e-3, True),
    (0.5e-3, 0.9e-3, False), (1e-3, 1e-3, False),
])
def test_index_mark_latches_on_a_crossing(previous, now, latched):
    mark = IndexMark(1e-3, 10e-9)
    assert mark.update(previous, now) is latched
    assert mark.latched is latched
    assert mark.count == 100_000


def test_index_mark_latches_once_until_rearmed():
    mark = IndexMark(1e-3)
    assert mark.update(0.0, 2e-3)
    assert not mark.update(2e-3, 0.0)
    mark.rearm()
    assert mark.update(2e-3, 0.0)
