"""Tests of the reference generators (steps, sines, the two-axis regime profile)."""

import numpy as np
from numpy.testing import assert_allclose
from piezoworm_ros.core.errors import ParameterError
from piezoworm_ros.core.planning.paper_profiles import (regime_duration, REGIME_EXTENTS,
                                                        regime_profile, sample_times, sine, step)
import pytest

pytestmark = pytest.mark.unit

FS = 10_000.0
STROKE = 3.9e-6  # one 2 V -> 8 V extender stroke (eq. 9 DC gain 0.656 um/V times 6 V)


def test_sample_times():
    t = sample_times(0.5, FS)
    assert t.size == 5000
    assert t[0] == 0.0
    assert_allclose(np.diff(t), 1.0 / FS)


@pytest.mark.parametrize('amplitude, start, delay', [
    (1e-6, 0.0, 0.0), (100e-6, 5e-6, 0.01), (-2e-6, 1e-6, 0.0123)])
def test_step_values_and_timing(amplitude, start, delay):
    ref = step(amplitude, 0.05, FS, start_position=start, delay=delay)
    assert ref.size == 500
    first = int(round(delay * FS))
    assert np.all(ref[:first] == start)
    assert_allclose(ref[first:], start + amplitude, rtol=0, atol=1e-18)


def test_sine_is_peak_amplitude_and_frequency():
    ref = sine(20e-6, 1.0, 2.0, FS, offset=3e-6)
    assert ref[0] == pytest.approx(3e-6)
    assert ref.max() == pytest.approx(23e-6, abs=1e-12)
    assert ref.min() == pytest.approx(-17e-6, abs=1e-12)
    # one period per second: value at t and t + 1 s agree
    assert_allclose(ref[:10000], ref[10000:], atol=1e-15)
    # quarter period is the peak
    assert ref[2500] == pytest.approx(23e-6, abs=1e-15)


@pytest.mark.parametrize('scale', ['nm', 'um', 'mm'])
def test_regime_is_closed_and_starts_and_ends_at_rest(scale):
    t, x, y = regime_profile(scale, FS)
    assert t.shape == x.shape == y.shape
    assert t[0] == 0.0
    assert t[-1] == pytest.approx(regime_duration(scale))
    assert x[0] == x[-1] == 0.0 and y[0] == y[-1] == 0.0
    extent = REGIME_EXTENTS[scale]
    # velocity and acceleration vanish at both ends (finite differences, relative to cruise)
    dt = 1.0 / FS
    for p in (x, y):
        v = np.gradient(p, dt)
        cruise = np.pi * extent / (0.9 * t[-1])
        assert abs(v[0]) < 1e-6 * cruise and abs(v[-1]) < 1e-6 * cruise
        assert abs(p[1] - p[0]) < 1e-9 * extent and abs(p[-1] - p[-2]) < 1e-9 * extent


@pytest.mark.parametrize('scale', ['nm', 'um', 'mm'])
def test_regime_extent_and_shape_is_a_circle(scale):
    _, x, y = regime_profile(scale, FS)
    extent = REGIME_EXTENTS[scale]
    assert np.ptp(x) == pytest.approx(extent, rel=1e-6)
    assert np.ptp(y) == pytest.approx(extent, rel=1e-6)
    radius = np.hypot(x - extent / 2, y)
    assert_allclose(radius, extent / 2, rtol=1e-9)


def test_regimes_are_a_factor_100_apart_and_the_same_shape():
    profiles = {s: regime_profile(s, FS) for s in ('nm', 'um', 'mm')}
    for small, large in (('nm', 'um'), ('um', 'mm')):
        assert REGIME_EXTENTS[large] / REGIME_EXTENTS[small] == pytest.approx(100.0)
        ts, xs, ys = profiles[small]
        tl, xl, yl = profiles[large]
        assert tl[-1] / ts[-1] == pytest.approx(10.0, rel=1e-3)
        # same shape: resample the large one at the small one's normalised times
        u = ts / ts[-1]
        assert_allclose(np.interp(u, tl / tl[-1], xl) / 100.0, xs, atol=1e-4 * np.ptp(xs))
        assert_allclose(np.interp(u, tl / tl[-1], yl) / 100.0, ys, atol=1e-4 * np.ptp(ys))


def test_nm_regime_is_well_below_one_stroke_and_um_regime_is_not():
    _, x, y = regime_profile('nm', FS)
    assert max(np.ptp(x), np.ptp(y)) < 0.1 * STROKE
    _, x, y = regime_profile('um', FS)
    assert min(np.ptp(x), np.ptp(y)) > 2 * STROKE


@pytest.mark.parametrize('scale, max_speed', [('nm', 10e-6), ('um', 100e-6), ('mm', 1e-3)])
def test_regime_speeds_are_plausible(scale, max_speed):
    t, x, y = regime_profile(scale, FS)
    speed = np.hypot(np.gradient(x, t), np.gradient(y, t))
    assert speed.max() < max_speed
    # cruise speed: pi D / (0.9 T)
    expected = np.pi * REGIME_EXTENTS[scale] / (0.9 * t[-1])
    assert np.median(speed) == pytest.approx(expected, rel=1e-3)


def test_mm_regime_within_10_mm():
    _, x, y = regime_profile('mm', FS)
    assert np.max(np.abs(x)) <= 10e-3 and np.max(np.abs(y)) <= 10e-3


def test_float_scale_and_duration_override():
    t, x, y = regime_profile(1e-6, FS, duration=0.5)
    assert t[-1] == pytest.approx(0.5)
    assert np.ptp(x) == pytest.approx(1e-6, rel=1e-6)


def test_regime_acceleration_is_continuous():
    """No jumps in acceleration (the reference is at least C2)."""
    t, x, y = regime_profile('um', FS)
    for p in (x, y):
        acc = np.diff(p, 2) * FS**2
        jerk_step = np.max(np.abs(np.diff(acc)))
        assert jerk_step < 1e-2 * np.max(np.abs(acc))


@pytest.mark.parametrize('call, name', [
    (lambda: regime_profile('km', FS), 'scale'),
    (lambda: regime_profile(-1.0, FS), 'scale'),
    (lambda: regime_profile('um', 0.0), 'sample_rate'),
    (lambda: regime_profile('um', FS, duration=-1.0), 'duration'),
    (lambda: step(1e-6, 0.0, FS), 'duration'),
    (lambda: step(1e-6, 1.0, FS, delay=-0.1), 'delay'),
    (lambda: sine(1e-6, 0.0, 1.0, FS), 'frequency'),
    (lambda: sine(float('nan'), 1.0, 1.0, FS), 'amplitude'),
])
def test_invalid_arguments_name_the_parameter(call, name):
    with pytest.raises(ParameterError, match=name):
        call()
