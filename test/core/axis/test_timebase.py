"""The time base of an axis loop: loop time, ROS time and stream index, and their pauses."""
from piezoworm_ros.core.axis.sample_stream import SampleRing
from piezoworm_ros.core.axis.timebase import ros_to_loop_time, TimeBase
import pytest

pytestmark = pytest.mark.unit

TS = 1e-4


def make_time_base(at=50.0, ros=1000.0, ring=None):
    clock = [at]
    base = TimeBase(lambda: clock[0], TS)
    ring = ring or SampleRing(100)
    base.start(ros, ring)
    return base, clock, ring


def test_loop_time_starts_at_zero_on_the_clock_and_maps_to_ros_time():
    base, clock, ring = make_time_base()
    clock[0] += 0.25
    assert base.now() == pytest.approx(0.25)
    assert base.to_ros_time(0.25) == pytest.approx(1000.25)
    assert base.to_loop_time(1000, 250_000_001) == 0.250000001
    assert base.stream_index(7) == 7 and ring.time_ns(7) == 1000_000_700_000


def test_a_pause_shifts_loop_time_ros_time_and_the_stream_index_together():
    base, clock, _ = make_time_base()
    clock[0] += 3.0
    assert base.pause(20_000) == pytest.approx(2.0)
    assert base.now() == pytest.approx(1.0)
    assert base.to_ros_time(0.0) == pytest.approx(1002.0)
    assert base.stream_index(10) == 20_010
    assert base.wall0 == 50.0                # the wall clock's start does not move


def test_a_restart_continues_the_grid_of_the_stream():
    ring = SampleRing(100)
    base, clock, _ = make_time_base(ring=ring)
    ring.write(0, *([[0.0] * 5] * 4), [0] * 5, 1, [0] * 5)
    base.start(1000.01, ring)                # 10 ms later: 100 samples on
    assert base.stream_index(0) == 100
    base.start(1000.0, ring)                 # never before what was written
    assert base.stream_index(0) == ring.end_index == 5


def test_stamps_map_to_loop_time_without_rounding_to_a_large_float():
    a = ros_to_loop_time(1_797_277_328.123456, 1_797_277_330, 999_999_000)
    b = ros_to_loop_time(1_797_277_328.123456, 1_797_277_331, 0)
    assert b - a == pytest.approx(1e-6, abs=1e-13)
