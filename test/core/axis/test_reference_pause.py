"""
A pause of the loop's time base brings the streamed trajectory's end forward by the pause.

The sender streams up to a ROS time; after a pause the loop's times of the points still
queued fall that much later in ROS time, so the axis would run past what was streamed (the
stage's lookahead) by every pause since the last chunk, if the stream's end stayed put.
"""
import numpy as np
from piezoworm_ros.core.axis.limits import LoopLimits
from piezoworm_ros.core.axis.reference import HOLD, ReferenceGenerator, TRAJECTORY
from piezoworm_ros.core.planning.planner import TimedProfile
import pytest

pytestmark = pytest.mark.unit

SAMPLE = 1e-4
SPEED = 10e-6


def ramp(start, end):
    times = np.arange(start, end + 5e-4, 1e-3)
    return TimedProfile(times, (SPEED * times).reshape(-1, 1))


def test_after_a_pause_the_stream_ends_that_much_earlier_on_the_loop_time():
    gen = ReferenceGenerator(0.0, LoopLimits(), SAMPLE)
    gen.add_trajectory(0.0, ramp(0.0, 0.5), 1e-6)
    gen.sample(np.arange(0, 1000) * SAMPLE)           # 0.1 s
    gen.pause(0.3)                                    # the loop stood still 0.3 s
    out = np.array(gen.sample(np.arange(1000, 6000) * SAMPLE))
    assert gen.kind == HOLD
    held = out[np.arange(1000, 6000) * SAMPLE >= 0.2 - 1e-12]
    assert held[0] == pytest.approx(SPEED * 0.2, abs=1e-12)
    assert np.all(held == held[0])                    # nothing past 0.5 s of ROS time


def test_a_chunk_after_the_pause_streams_on_to_its_own_end():
    gen = ReferenceGenerator(0.0, LoopLimits(), SAMPLE)
    gen.add_trajectory(0.0, ramp(0.0, 0.5), 1e-6)
    gen.sample(np.arange(0, 1000) * SAMPLE)
    gen.pause(0.3)
    gen.add_trajectory(0.1, ramp(0.1, 0.8), 1e-6)     # mapped after the pause: its own end
    out = gen.sample(np.arange(1000, 7900) * SAMPLE)
    assert gen.kind == TRAJECTORY and out[-1] == pytest.approx(SPEED * 0.7899, abs=1e-12)


def test_without_a_pause_the_stream_plays_to_its_last_point():
    gen = ReferenceGenerator(0.0, LoopLimits(), SAMPLE)
    gen.add_trajectory(0.0, ramp(0.0, 0.5), 1e-6)
    out = gen.sample(np.arange(0, 6000) * SAMPLE)
    assert gen.kind == HOLD and out[-1] == pytest.approx(SPEED * 0.5, abs=1e-12)


def test_a_pause_longer_than_the_stream_left_holds_where_the_reference_is_never_back():
    gen = ReferenceGenerator(0.0, LoopLimits(), SAMPLE)
    gen.add_trajectory(0.0, ramp(0.0, 0.5), 1e-6)
    played = gen.sample(np.arange(0, 3000) * SAMPLE)  # 0.3 s along (a catch-up, say)
    gen.pause(0.4)                                    # the stream now ends at 0.1 s
    out = np.array(gen.sample(np.arange(3000, 4000) * SAMPLE))
    assert gen.kind == HOLD
    assert np.all(out == played[-1])                  # not back to the position at 0.1 s
