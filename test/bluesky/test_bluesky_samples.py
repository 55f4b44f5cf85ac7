"""
piezoworm_ros.bluesky.samples: the axes' raw ~/samples on the profile window's grid.

Messages are made as the axis node writes them (piezoworm_ros.ros.cdr.axis_samples_bytes):
placed by the first message's time, then by loop sample number, a gap left missing, the
samples outside the window left out.
"""
import numpy as np
from numpy.testing import assert_allclose, assert_array_equal
from piezoworm_ros.bluesky.samples import samples_on_grid
from piezoworm_ros.ros.cdr import axis_samples_bytes
import pytest

pytestmark = [pytest.mark.unit, pytest.mark.timeout(60)]

PERIOD = 1e-4
T0_NS = 1_700_000_000_000_000_000  # a ROS time, ns, on the 10 kHz grid


def message(axis, first_index, values, phase_ns=0):
    """Return samples ``first_index``... of ``axis``: position = setpoint = values."""
    values = np.asarray(values, dtype=float)
    first_ns = T0_NS + first_index * 100_000 + phase_ns
    return axis_samples_bytes(first_ns + (values.size - 1) * 100_000, axis, first_ns, PERIOD,
                              first_index, 0, 1, True, 0, values, values, -values,
                              np.zeros_like(values), np.zeros_like(values),
                              np.ones(values.size, dtype=np.uint8))


def test_the_samples_fill_the_window_and_nothing_outside_it():
    start = T0_NS * 1e-9 + 0.01   # sample 100
    x = [message('x', k, np.arange(k, k + 100)) for k in range(0, 400, 100)]
    y = [message('y', k, -np.arange(k, k + 100)) for k in range(0, 400, 100)]
    grid = samples_on_grid({'x': x, 'y': y}, ('x', 'y'), start, 0.02)
    assert grid.period == PERIOD and grid.start == start
    assert grid.present.shape == (2, 200) and grid.present.all()
    assert_array_equal(grid.values['position'][0], np.arange(100, 300))
    assert_array_equal(grid.values['setpoint'][1], -np.arange(100, 300))
    assert_array_equal(grid.values['error'][0], -np.arange(100, 300))
    assert_array_equal(grid.values['engaged_clamp'][1], np.ones(200))


def test_a_gap_stays_missing_and_the_other_axis_is_kept():
    start = T0_NS * 1e-9
    x = [message('x', 0, np.arange(100)), message('x', 200, np.arange(200, 300))]  # 100 lost
    y = [message('y', k, np.arange(k, k + 100)) for k in (0, 100, 200)]
    grid = samples_on_grid({'x': x, 'y': y}, ('x', 'y'), start, 0.03)
    assert grid.present[0].sum() == 200 and grid.present[1].sum() == 300
    assert not grid.present[0, 100:200].any()
    assert np.isnan(grid.values['position'][0, 100:200]).all()
    assert_array_equal(grid.values['position'][0, 200:], np.arange(200, 300))


@pytest.mark.parametrize('phase_ns', [0, 49_000, 51_000])
def test_messages_follow_each_other_by_sample_number_whatever_the_grid_phase(phase_ns):
    # the axes' grid half a period off the window's: rounding each message's time on its own
    # could put one a sample late and leave a hole; the sample numbers do not
    start = T0_NS * 1e-9
    x = [message('x', k, np.arange(k, k + 100), phase_ns) for k in range(0, 500, 100)]
    grid = samples_on_grid({'x': x, 'y': []}, ('x', 'y'), start, 0.05)
    shift = int(round(phase_ns / 100_000))
    assert grid.present[0].sum() == 500 - shift and not grid.present[1].any()
    assert_allclose(grid.values['position'][0, shift:], np.arange(0, 500 - shift))
