"""
When the stage node publishes ~/state (StateSchedule), asked at made-up times.

The node asks on every axis state it takes in (two axes at 200 Hz: every 2.5 ms when all is
well) and on its timer; here the asking times are given, as on a loaded machine: jittered,
after a pause, or sparse.
"""
from hypothesis import given, settings, strategies as st
import numpy as np
from piezoworm_ros.core.stage.job import IDLE_AFTER, StateSchedule
import pytest

pytestmark = pytest.mark.unit

RATE = 50.0        # Hz, the stage's state_rate_hz
IDLE_RATE = 10.0   # Hz, its idle_rate_hz


def published(times, busy=True, idle_rate_hz=0.0, changed_at=(), start=0.0):
    """Ask at every time of ``times``; return the times at which a state went out."""
    schedule = StateSchedule(now=start)
    out = []
    for t in times:
        if schedule.due(t, RATE, idle_rate_hz, busy=busy, changed=t in changed_at):
            out.append(t)
    return np.array(out)


def test_asked_on_every_axis_state_it_keeps_the_rate_on_the_grid():
    asks = np.arange(0.0, 10.0, 0.0025) + 0.0007
    out = published(asks)
    assert len(out) == pytest.approx(10.0 * RATE, abs=1)
    gaps = np.diff(out)
    np.testing.assert_allclose(gaps, 1.0 / RATE, atol=0.0025 + 1e-9)
    # the grid holds: no drift of the publication times against the period
    np.testing.assert_allclose(out - out[0], np.arange(len(out)) / RATE, atol=0.0025 + 1e-9)


@pytest.mark.parametrize('mean_gap', [0.0025, 0.005])
def test_asked_at_jittered_times_the_mean_rate_holds(mean_gap):
    rng = np.random.default_rng(7)
    asks = np.cumsum(rng.exponential(mean_gap, 20000))
    asks = asks[asks < 10.0]
    out = published(asks)
    # every period has a state, at most one ask late, and never two in one ask
    assert len(out) == pytest.approx(10.0 * RATE, rel=0.02)
    assert np.all(np.diff(out) > 0)


def test_after_a_pause_one_state_goes_out_not_a_burst():
    asks = np.concatenate([np.arange(0.0, 1.0, 0.0025), 1.3 + np.arange(0.0, 1.0, 0.0025)])
    out = published(asks)
    after = out[out >= 1.3]
    assert after[0] == pytest.approx(1.3)
    # from the pause on, one per period again
    assert np.all(np.diff(after) >= 1.0 / RATE - 0.0025 - 1e-9)
    assert len(after) == pytest.approx(1.0 * RATE, abs=1)


def test_sparse_asks_publish_at_each_one_past_its_period():
    asks = np.arange(0.0, 2.0, 0.07)   # slower than the rate: the timer's ticks, say
    out = published(asks)
    np.testing.assert_array_equal(out, asks)


def test_at_rest_the_idle_rate_and_a_job_brings_the_full_rate_at_once():
    asks = np.arange(0.0, 4.0, 0.0025)
    schedule = StateSchedule(now=0.0)
    out, busy_from = [], 2.0
    for t in asks:
        if schedule.due(t, RATE, IDLE_RATE, busy=t >= busy_from):
            out.append(t)
    out = np.array(out)
    full_start = out[out < IDLE_AFTER]
    resting = out[(out > IDLE_AFTER + 0.2) & (out < busy_from)]
    busy = out[out >= busy_from]
    assert len(full_start) == pytest.approx(IDLE_AFTER * RATE, abs=1)
    np.testing.assert_allclose(np.diff(resting), 1.0 / IDLE_RATE, atol=0.0025 + 1e-9)
    assert busy[0] - busy_from <= 0.0025 + 1e-9
    assert len(busy) == pytest.approx(2.0 * RATE, abs=1)


@pytest.mark.parametrize('idle_rate_hz, at_rest', [(IDLE_RATE, IDLE_RATE), (0.0, RATE)])
def test_the_rate_of_the_moment_is_the_idle_rate_only_once_at_rest(idle_rate_hz, at_rest):
    schedule = StateSchedule(now=0.0)
    assert schedule.rate(0.1, RATE, idle_rate_hz) == RATE              # just started
    assert schedule.rate(IDLE_AFTER + 0.01, RATE, idle_rate_hz) == at_rest
    assert schedule.rate(2.0, RATE, idle_rate_hz, busy=True) == RATE   # a job
    assert schedule.rate(2.0 + IDLE_AFTER - 0.01, RATE, idle_rate_hz) == RATE
    assert schedule.rate(2.0 + IDLE_AFTER + 0.01, RATE, idle_rate_hz) == at_rest


def test_a_change_goes_out_at_once_even_at_rest():
    asks = np.arange(0.0, 3.0, 0.0025)
    change = asks[900]   # 2.25 s: at rest, between two idle states
    out = published(asks, busy=False, idle_rate_hz=IDLE_RATE, changed_at={change},
                    start=-10.0)
    assert change in out
    before = out[out < change]
    assert change - before[-1] < 1.0 / IDLE_RATE


def test_without_an_idle_rate_the_full_rate_at_rest():
    asks = np.arange(0.0, 3.0, 0.0025)
    out = published(asks, busy=False, idle_rate_hz=0.0, start=-10.0)
    assert len(out) == pytest.approx(3.0 * RATE, abs=1)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(min_value=0.0, max_value=0.2, allow_nan=False), min_size=1,
                max_size=300))
def test_never_more_than_one_per_period_on_average(gaps):
    asks = np.cumsum(gaps)
    out = published(asks)
    span = asks[-1] - asks[0]
    # at most one per ask, at most one per period plus the first
    assert len(out) <= min(len(asks), int(span * RATE + 1e-9) + 1)
    # and a state whenever a full period passed since the previous one
    last = -np.inf
    for t in asks:
        if t - last >= 2.0 / RATE:
            assert t in out
        if t in out:
            last = t
