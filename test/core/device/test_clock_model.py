"""ClockModel on synthetic arrivals: jitter, late packets, drift, a stall's burst, a reboot."""
import numpy as np
from piezoworm_ros.core.device.clock_model import ClockModel
from piezoworm_ros.core.errors import ParameterError
import pytest

pytestmark = pytest.mark.unit

RATE = 10_000.0
BATCH = 10                  # ticks per batch
FLOOR = 100e-6              # s, the least delay of the link


def true_time(tick, start=500.0, drift=50e-6):
    """Host time of a device tick: the device's crystal runs ``drift`` fast or slow."""
    return start + tick / RATE * (1.0 + drift)


def feed(model, ticks, rng, start=500.0, drift=50e-6, late_fraction=0.01):
    """Feed batch arrivals: floor delay, exponential jitter, a few very late ones."""
    why = []
    for tick in ticks:
        delay = FLOOR + rng.exponential(150e-6)
        if rng.random() < late_fraction:
            delay += rng.uniform(5e-3, 30e-3)
        why.append(model.observe(tick, true_time(tick, start, drift) + delay))
    return [w for w in why if w]


def grid(first, seconds):
    return range(first + BATCH - 1, first + int(seconds * RATE), BATCH)


def test_jitter_late_packets_and_drift_are_absorbed():
    model = ClockModel(RATE)
    rng = np.random.default_rng(1)
    assert feed(model, grid(0, 10.0), rng) == []
    assert model.restarts == 0
    assert model.drift == pytest.approx(50e-6, abs=5e-6)
    for tick in (50_000, 99_999, 120_000):    # inside, at the end, and a little ahead
        err = model.host_time(tick) - (true_time(tick) + FLOOR)
        assert abs(err) < 30e-6, (tick, err)
        assert model.tick_at(model.host_time(tick)) == pytest.approx(tick, abs=1e-6)
    assert model.uncertainty < 50e-6
    assert model.seconds_per_tick == pytest.approx((1 + 50e-6) / RATE, rel=5e-6)


def test_before_the_first_window_the_earliest_arrival_is_the_offset():
    model = ClockModel(RATE)
    with pytest.raises(ParameterError, match='no batch'):
        model.host_time(0)
    assert not model.ready
    model.observe(9, 10.0 + 3e-3)     # a late first one
    model.observe(19, 10.001 + 1e-4)  # then an early one: the model takes it
    assert model.ready
    assert model.host_time(19) == pytest.approx(10.001 + 1e-4, abs=1e-9)
    assert model.uncertainty == float('inf')


def test_a_host_stall_burst_does_not_move_the_model():
    """Two seconds of batches that arrive at once after a stall: all late, ignored."""
    model = ClockModel(RATE)
    rng = np.random.default_rng(2)
    feed(model, grid(0, 5.0), rng)
    resume = true_time(70_000) + 1e-3
    for k, tick in enumerate(grid(50_000, 2.0)):
        assert model.observe(tick, resume + k * 1e-6) == ''
    assert feed(model, grid(70_000, 3.0), rng) == []
    assert model.restarts == 0
    assert abs(model.host_time(99_999) - (true_time(99_999) + FLOOR)) < 30e-6


def test_a_reboot_restarts_the_model_on_the_new_grid():
    model = ClockModel(RATE)
    rng = np.random.default_rng(3)
    feed(model, grid(0, 3.0), rng)
    # the device restarts counting from 0, 1.2 s of host time later
    why = feed(model, grid(0, 2.0), rng, start=true_time(30_000) + 1.2, late_fraction=0.0)
    assert why[0] == 'rebooted' and model.restarts == 1 and model.last_restart == 'rebooted'
    err = model.host_time(19_999) - (true_time(19_999, true_time(30_000) + 1.2) + FLOOR)
    assert abs(err) < 50e-6


@pytest.mark.parametrize('step', [-20e-3, 20e-3])
def test_a_step_of_the_grid_restarts_the_model(step):
    """Arrivals far earlier restart it at once; far later ones after step_windows windows."""
    model = ClockModel(RATE, step_windows=5)
    rng = np.random.default_rng(4)
    feed(model, grid(0, 3.0), rng, late_fraction=0.0)
    why = feed(model, grid(30_000, 3.0), rng, start=500.0 + step, late_fraction=0.0)
    assert why == ['stepped'] and model.restarts == 1
    err = model.host_time(59_999) - (true_time(59_999, 500.0 + step) + FLOOR)
    assert abs(err) < 50e-6


def test_bad_settings_are_refused():
    with pytest.raises(ParameterError, match='sample_rate'):
        ClockModel(float('nan'))
    with pytest.raises(ParameterError, match='window'):
        ClockModel(RATE, window=0.0)
    with pytest.raises(ParameterError, match='step_windows'):
        ClockModel(RATE, step_windows=0)


@pytest.mark.parametrize('drift', [-2e-3, 0.0, 3e-3])
def test_no_tick_is_stamped_later_than_its_batch_arrived(drift):
    # a device that falls behind, then catches up at once (an emulator that slipped, a
    # device whose batches queued): a sawtooth of lateness, each tooth's drop an early arrival
    rng = np.random.default_rng(7)
    model = ClockModel(RATE)
    for k in range(1, 20_001):
        tick = k * BATCH
        lateness = (k % 400) * 10e-6 + rng.exponential(50e-6)   # up to 4 ms, then back
        host = 100.0 + tick / RATE * (1.0 + drift) + lateness
        model.observe(tick, host)
        assert model.host_time(tick) <= host + 1e-12, (k, model.host_time(tick) - host)


def test_a_wandering_least_delay_and_a_late_stretch_barely_tilt_the_drift():
    """A busy host: the least delay wanders 200 us over 20 s, and 3 s arrive 0.3-1.5 ms late."""
    model = ClockModel(RATE)
    rng = np.random.default_rng(8)
    for tick in grid(0, 40.0):
        t = tick / RATE
        delay = FLOOR + 100e-6 * (1 + np.sin(2 * np.pi * t / 20.0)) + rng.exponential(150e-6)
        if 25.0 <= t < 28.0:
            delay += rng.uniform(0.3e-3, 1.5e-3)
        model.observe(tick, true_time(tick) + delay)
    assert model.restarts == 0
    assert model.drift == pytest.approx(50e-6, abs=4e-6)


def test_no_drift_is_fitted_before_the_windows_span_min_drift_span():
    model = ClockModel(RATE, min_drift_span=5.0)
    rng = np.random.default_rng(9)
    feed(model, grid(0, 4.0), rng, drift=200e-6)
    assert model.drift == 0.0
    feed(model, grid(40_000, 6.0), rng, drift=200e-6)
    assert model.drift == pytest.approx(200e-6, abs=10e-6)
    with pytest.raises(ParameterError, match='min_drift_span'):
        ClockModel(RATE, min_drift_span=-1.0)
