"""Tests of the benchmark metrics on scripted signals with known answers."""

import math

import numpy as np
from numpy.testing import assert_allclose
from piezoworm_ros.core.control.metrics import (peak_errors_at_and_between_switches, pooled_rms,
                                                rms, step_metrics, StepMetrics, tracking_error)
from piezoworm_ros.core.errors import ParameterError
import pytest

pytestmark = pytest.mark.unit

FS = 10_000.0


def _time(n):
    return np.arange(n) / FS


@pytest.mark.parametrize('sign', [1.0, -1.0])
def test_step_with_known_overshoot_and_settling(sign):
    """Ramp to 1.05 um by 2 ms, hold, then 1.0 um from 7 ms: overshoot 50 nm, settles at 7 ms."""
    t = _time(1000)
    target = sign * 1e-6
    pos = np.where(t < 2e-3, t / 2e-3 * 1.05e-6, 1.05e-6)
    pos = np.where(t >= 7e-3, 1.0e-6 + 3e-9, pos) * sign
    m = step_metrics(t, pos, target)
    assert isinstance(m, StepMetrics)
    assert m.overshoot_m == pytest.approx(50e-9, abs=1e-15)
    assert m.settle_time_s == pytest.approx(7e-3, abs=1e-12)
    assert m.steady_error_m == pytest.approx(3e-9, abs=1e-15)


@pytest.mark.parametrize('sign', [1.0, -1.0])
def test_step_without_overshoot(sign):
    """First-order approach from below: no overshoot, settling when error < 10 nm."""
    t = _time(2000)
    tau = 2e-3
    pos = sign * 1e-6 * (1.0 - np.exp(-t / tau))
    m = step_metrics(t, pos, sign * 1e-6)
    assert m.overshoot_m == 0.0
    expected = tau * math.log(1e-6 / 10e-9)  # error = 1 um exp(-t/tau) reaches 10 nm
    assert m.settle_time_s == pytest.approx(expected, abs=1.0 / FS)
    tail = 1e-6 * np.exp(-t[-200:] / tau)
    assert m.steady_error_m == pytest.approx(np.mean(tail), rel=1e-9)


def test_undershoot_on_the_far_side_is_not_overshoot():
    """A dip below the start (opposite to motion) is not overshoot."""
    t = _time(100)
    pos = np.full(t.size, 1e-6)
    pos[:5] = -0.2e-6
    m = step_metrics(t, pos, 1e-6, start_position=0.0)
    assert m.overshoot_m == 0.0


def test_step_time_and_band():
    t = _time(1000)
    pos = np.where(t < 0.05, 0.0, 1e-6)
    pos[600] = 1e-6 + 30e-9  # one excursion beyond a 10 nm band, within a 50 nm band
    m10 = step_metrics(t, pos, 1e-6, step_time=0.05, start_position=0.0)
    assert m10.settle_time_s == pytest.approx(t[601] - 0.05)
    assert m10.overshoot_m == pytest.approx(30e-9)
    m50 = step_metrics(t, pos, 1e-6, band=50e-9, step_time=0.05, start_position=0.0)
    assert m50.settle_time_s == 0.0


def test_never_settles_gives_inf():
    t = _time(100)
    pos = np.linspace(0, 0.5e-6, t.size)
    assert math.isinf(step_metrics(t, pos, 1e-6).settle_time_s)


def test_rms_and_tracking_error():
    assert rms([3.0, -3.0, 3.0, -3.0]) == pytest.approx(3.0)
    t = _time(10000)
    assert rms(2.0 * np.sin(2 * np.pi * 10 * t)) == pytest.approx(2.0 / math.sqrt(2), rel=1e-9)
    e = tracking_error([3e-9, 0.0, -6e-9], [4e-9, -2e-9, 8e-9])
    assert_allclose(e, [5e-9, 2e-9, 10e-9])
    # the RMS of eq. 11 is sqrt(rms_x^2 + rms_y^2)
    rng = np.random.default_rng(1)
    ex, ey = rng.normal(size=1000), rng.normal(size=1000)
    assert rms(tracking_error(ex, ey)) == pytest.approx(math.hypot(rms(ex), rms(ey)))


@pytest.mark.parametrize('window, at, between', [
    (0.01, 500e-9, 200e-9),   # spikes lie inside the 10 ms windows
    (0.002, 300e-9, 500e-9),  # spike at +5 ms falls outside a 2 ms window
    (0.0, 0.0, 500e-9),       # empty window: nothing is "at" a switch
])
def test_peaks_at_and_between_switches(window, at, between):
    t = _time(5000)
    err = np.full(t.size, 100e-9)
    err[1000] = -200e-9         # between switches
    counts = np.zeros(t.size, dtype=int)
    counts[2000:] = 1           # switch at 0.2 s
    counts[4000:] = 2           # switch at 0.4 s
    err[2001] = 300e-9          # 0.1 ms after the first switch
    err[4050] = -500e-9         # 5 ms after the second switch
    peak_at, peak_between = peak_errors_at_and_between_switches(t, err, counts, window)
    assert peak_at == pytest.approx(at)
    assert peak_between == pytest.approx(between)


def test_peaks_without_switches():
    t = _time(100)
    err = np.linspace(-1e-7, 2e-7, 100)
    assert peak_errors_at_and_between_switches(t, err, np.zeros(100)) == (0.0, pytest.approx(2e-7))


def test_sample_just_past_window_is_between():
    t = _time(300)
    counts = np.zeros(300)
    counts[100:] = 1
    err = np.zeros(300)
    err[200] = 1e-7  # exactly 10 ms after the switch: outside [t_s, t_s + 10 ms)
    err[199] = 5e-8
    assert peak_errors_at_and_between_switches(t, err, counts, 0.01) == (
        pytest.approx(5e-8), pytest.approx(1e-7))


@pytest.mark.parametrize('call, name', [
    (lambda: step_metrics([0, 1], [0, 1], 1.0, band=0.0), 'band'),
    (lambda: step_metrics([0, 1], [0], 1.0), 'lengths'),
    (lambda: step_metrics([0, 1], [0, 1], 1.0, step_time=5.0), 'step_time'),
    (lambda: rms([]), 'x'),
    (lambda: tracking_error([1.0], [1.0, 2.0]), 'lengths'),
    (lambda: peak_errors_at_and_between_switches([0, 1], [0, 1], [0, 1], -1.0), 'window'),
])
def test_invalid_arguments(call, name):
    with pytest.raises(ParameterError, match=name):
        call()


def test_pooled_rms_is_the_rms_of_all_samples_together():
    a, b = np.array([1.0, -2.0, 3.0]), np.array([0.5, 4.0])
    pooled = pooled_rms([rms(a), rms(b)], [a.size, b.size])
    np.testing.assert_allclose(pooled, rms(np.concatenate([a, b])), rtol=1e-15)
    with pytest.raises(ParameterError, match='samples > 0'):
        pooled_rms([1.0], [0])
