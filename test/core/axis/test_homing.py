"""Homing: the search procedure and the loop's homing runs, on made-up time and the plant."""
import math

import numpy as np
from numpy.testing import assert_allclose
from piezoworm_ros.core.axis.homing import (AxisHoming, FAILED, HOMED, HomingSearch,
                                            HomingSettings, SEARCHING, STOPPING)
from piezoworm_ros.core.backends.sim import SimulatedBackend
from piezoworm_ros.core.control.controller import CompositeController, controller_step
from piezoworm_ros.core.errors import BackendError, ParameterError
from piezoworm_ros.core.model.index_mark import IndexMark
from piezoworm_ros.core.model.params import AxisParameters
import pytest

pytestmark = pytest.mark.unit


def _run_ideal_axis(search, mark, dt=1e-4, t_end=60.0):
    """Run an axis whose slide is exactly at the reference of the previous sample."""
    previous = current = search.start_position
    t = search._profile.start_time
    positions = []
    while not search.done and t < t_end:
        mark.update(previous, current)
        previous, current = current, search.update(t, mark.latched, mark.position)
        positions.append(current)
        t += dt
    return np.array(positions), t


@pytest.mark.parametrize('direction, start', [(1, 0.0), (-1, 2e-3)])
@pytest.mark.parametrize('offset', [0.0, 2.5e-4])
def test_search_finds_the_mark_and_sets_zero_with_the_offset(direction, start, offset):
    settings = HomingSettings(velocity=1e-3, acceleration=1e-2, home_offset=offset)
    search = HomingSearch(start, 5.0, direction, settings)
    mark = IndexMark(1e-3)
    positions, _ = _run_ideal_axis(search, mark)
    assert search.phase == HOMED and search.result.success
    assert_allclose(search.result.index_position, 1e-3)
    assert_allclose(search.result.zero, 1e-3 + offset)
    # the slide overshoots the mark by about v^2 / (2 a) and no more, and never reverses
    overshoot = (positions[-1] - 1e-3) * direction
    assert 0.0 < overshoot <= (1e-3) ** 2 / (2 * 1e-2) + 1e-3 * 1e-4 * 2
    assert np.all(np.diff(positions) * direction >= -1e-15)
    assert 'homed: index mark at 1.000000 mm' in search.result.message


def test_search_without_a_mark_fails_after_max_travel_and_says_what_to_check():
    settings = HomingSettings(velocity=1e-3, acceleration=1e-2, max_travel=2e-3)
    search = HomingSearch(0.0, 0.0, -1, settings)
    positions, _ = _run_ideal_axis(search, IndexMark(1e-3))
    assert search.phase == FAILED and not search.result.success
    assert math.isnan(search.result.zero)
    assert_allclose(positions[-1], -2e-3, atol=1e-9)
    assert 'no index mark within 2 mm in the - direction' in search.result.message
    assert 'other direction' in search.result.message


def test_phases_and_abort():
    search = HomingSearch(0.0, 0.0, 1, HomingSettings(velocity=1e-3))
    assert search.phase == SEARCHING and not search.done
    search.update(0.5, True, 4e-4)
    assert search.phase == STOPPING
    search.abort(0.51, 'stopped by the user')
    assert search.phase == FAILED and search.result.message == 'stopped by the user'


@pytest.mark.parametrize('kwargs', [{'velocity': 0.0}, {'acceleration': -1.0},
                                    {'max_travel': math.nan}, {'home_offset': math.inf}])
def test_bad_settings_are_refused(kwargs):
    with pytest.raises(ParameterError):
        HomingSettings(**kwargs)


def test_bad_direction_is_refused():
    with pytest.raises(ParameterError, match='direction'):
        HomingSearch(0.0, 0.0, 0)


def test_homing_closed_loop_on_the_simulated_plant():
    """
    The composite controller follows the search reference on the plant.

    The mark, crossed by the true slide, stops it; the zero is the mark's position.
    """
    params = AxisParameters()
    backend = SimulatedBackend(params, seed=3, initial_position=0.95e-3)
    backend.activate()
    controller = CompositeController(params.regulator, params.supervisor, params.sample_time)
    mark = IndexMark(1e-3, params.encoder.resolution)
    start = backend.read(0.0).position
    search = HomingSearch(start, 0.0, 1, HomingSettings(velocity=1e-3, acceleration=2e-2))
    dt = params.sample_time
    previous = backend.true_position
    t = 0.0
    errors = []
    while not search.done and t < 1.0:
        mark.update(previous, backend.true_position)
        previous = backend.true_position
        ref = search.update(t, mark.latched, mark.count * mark.resolution)
        reading = backend.read(t).position
        errors.append(ref - reading)
        ext, clamp = controller_step(controller.state, controller.params, ref, reading)
        backend.write(t, ext, clamp)
        t += dt
    assert search.result is not None and search.result.success, search.result
    assert_allclose(search.result.zero, 1e-3, atol=1e-12)
    assert max(abs(e) for e in errors) < 2e-6
    assert backend.true_position - 1e-3 < 1e-3 ** 2 / (2 * 2e-2) + 2e-6


def test_a_limit_switch_in_the_search_direction_stops_and_fails_the_search():
    settings = HomingSettings(velocity=1e-3, acceleration=1e-2, max_travel=5e-3)
    search = HomingSearch(0.0, 0.0, 1, settings)
    t, position = 0.0, 0.0
    while not search.done and t < 10.0:
        position = search.update(t, False, math.nan, limit_reached=position >= 0.5e-3)
        t += 1e-4
    assert search.phase == FAILED and not search.result.success
    assert math.isnan(search.result.zero)
    assert 'the + limit switch was reached before the index mark' in search.result.message
    # stopped at the acceleration limit past the switch: v^2 / 2a = 50 um, not max_travel
    assert 0.5e-3 < position <= 0.5e-3 + (1e-3) ** 2 / (2 * 1e-2) + 1e-6


class LatchedBackend:
    """A backend whose index has latched at 1 mm; its zero can be refused."""

    limit_switches = (False, False)
    index_latched = True
    index_position = 1e-3

    def __init__(self, refuse=''):
        self.refuse = refuse
        self.zero = None

    def set_zero(self, zero):
        if self.refuse:
            raise BackendError(self.refuse)
        self.zero = zero


@pytest.mark.parametrize('refuse', ['', 'device busy'])
def test_axis_homing_sets_the_zero_or_says_why_not(refuse):
    homing = AxisHoming()
    search, ticket = homing.begin(0.9e-3, 0.0, 1, HomingSettings(velocity=1e-3))
    assert homing.searching and ticket.homing_id == 1 and homing.status.phase == SEARCHING
    backend = LatchedBackend(refuse)
    zeros, t = [], 0.0
    while homing.searching and t < 1.0:
        zeros.append(homing.step(t, backend))
        t += 1e-3
    assert not homing.searching and homing.status.done and len(zeros) > 1
    if refuse:
        assert zeros == [None] * len(zeros) and not homing.homed_here
        assert homing.status.phase == FAILED
        assert homing.status.message == 'cannot set the zero: device busy'
    else:
        assert [z for z in zeros if z is not None] == [1e-3] and backend.zero == 1e-3
        assert homing.homed_here and homing.status.success
    assert_allclose(homing.status.index_position, 1e-3)


def test_axis_homing_end_fails_the_run_with_the_reason_once():
    homing = AxisHoming()
    homing.end(0.0, 'nothing to end')
    assert homing.status is None
    homing.begin(0.0, 0.0, -1, HomingSettings())
    homing.end(0.1, 'stopped')
    assert homing.status.phase == FAILED and homing.status.message == 'stopped'
    assert not homing.searching and not homing.homed_here
    _, ticket = homing.begin(0.0, 0.2, 1, HomingSettings())
    assert ticket.homing_id == 2 and ticket.start_time == 0.2
