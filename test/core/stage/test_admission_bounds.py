"""
The hostile-user survey's numbers, refused on every entry with a reason a user can act on.

One velocity check (the planner's ``check_rate``) for the stage's and the axis' goals, the
loop's commands and the homing settings; bounds on poses and points checked before anything
else; a start stamp too far ahead; malformed optional fields of trajectory points.
"""
import math

from piezoworm_ros.core.axis.homing import HomingSettings
from piezoworm_ros.core.axis.limits import LoopLimits
from piezoworm_ros.core.errors import ParameterError
from piezoworm_ros.core.planning.planner import (check_rate, MIN_ACCELERATION, MIN_VELOCITY,
                                                 MoveLimits, plan_move, PlanningError)
from piezoworm_ros.core.stage.admission import (check_move_goal, check_profile_start,
                                                MAX_PATH_POSES, MAX_PROFILE_POINTS,
                                                profile_along_path, profile_from_points)
import pytest

pytestmark = pytest.mark.unit

AXES = ['x', 'y']
LIM = [MoveLimits(1e-3, 1e-2, 1.0)] * 2
TRAVEL = [(-0.025, 0.025)] * 2
TINY = [1e-300, 1e-200, 5e-324, 1e-10]


# ------------------------------------------------------------------ one velocity check

@pytest.mark.parametrize('v', TINY + [math.nan, math.inf, -1e-3, True, 'fast'])
def test_check_rate_refuses_what_cannot_be_planned(v):
    with pytest.raises(PlanningError, match=rf'max_velocity must be finite and >= '
                                            rf'{MIN_VELOCITY:g} m/s, got '):
        check_rate('max_velocity', v)


def test_check_rate_takes_the_bounds_zero_as_the_default_and_names_the_maximum():
    assert check_rate('v', MIN_VELOCITY) == MIN_VELOCITY
    assert check_rate('v', 0.0, default='the axis limit') == 0.0
    with pytest.raises(PlanningError, match='v must be 0 \\(the axis limit\\) or finite'):
        check_rate('v', 1e-300, default='the axis limit')
    with pytest.raises(PlanningError, match='v: 0.002 m/s exceeds the axis limit 0.001 m/s'):
        check_rate('v', 2e-3, maximum=1e-3)
    with pytest.raises(PlanningError, match=r'a must be finite and >= 1e-09 m/s\^2'):
        check_rate('a', 1e-300, minimum=MIN_ACCELERATION, unit='m/s^2')


@pytest.mark.parametrize('v', TINY)
def test_every_entry_refuses_a_tiny_velocity_with_the_bound(v):
    with pytest.raises(PlanningError, match='max_velocity must be 0 \\(default\\) or finite '
                                            'and >= 1e-09 m/s'):
        check_move_goal(AXES, [0.0, 0.0], v, 0.0, TRAVEL)
    with pytest.raises(ParameterError, match='max_velocity must be finite and >= 1e-09 m/s'):
        LoopLimits().check_move(1e-4, v, 5e-8, 0.02)
    with pytest.raises(ParameterError, match='homing velocity must be finite and >= 1e-09'):
        HomingSettings(velocity=v)
    with pytest.raises(ParameterError, match='homing acceleration must be finite and >= 1e-09'):
        HomingSettings(acceleration=v)


@pytest.mark.parametrize('v', [1e-300, 1e-200, 5e-324])
@pytest.mark.parametrize('jerk', [5.0, math.inf])
def test_the_planner_itself_says_why_instead_of_overflowing(v, jerk):
    with pytest.raises(PlanningError, match='cannot be planned: ask for a velocity >= 1e-09'):
        plan_move(0.0, 1e-4, MoveLimits(v, 0.05, jerk))


def test_the_slowest_velocity_taken_plans_a_finite_move():
    move = plan_move(0.0, 0.05, MoveLimits(MIN_VELOCITY, 0.05, 5.0))
    assert move.duration == pytest.approx(0.05 / MIN_VELOCITY, rel=1e-6)


# ------------------------------------------------------------------ sizes, checked first

class Huge:
    """A sequence of ``n`` items that fails the test if an item is read."""

    def __init__(self, n):
        self.n = n

    def __len__(self):
        return self.n

    def __getitem__(self, k):
        raise AssertionError('an item was read before the size was checked')

    def __iter__(self):
        raise AssertionError('an item was read before the size was checked')


def test_a_path_too_long_is_refused_by_its_size_alone():
    with pytest.raises(PlanningError, match=f'the path has {MAX_PATH_POSES + 1} poses, more '
                                            f'than {MAX_PATH_POSES}'):
        profile_along_path(Huge(MAX_PATH_POSES + 1), AXES, 1e-4, LIM, TRAVEL, 1e-3)


def test_a_profile_too_long_is_refused_by_its_size_alone():
    n = MAX_PROFILE_POINTS + 1
    with pytest.raises(PlanningError, match=f'the profile has {n} points, more than '
                                            f'{MAX_PROFILE_POINTS}'):
        profile_from_points(AXES, AXES, Huge(n), Huge(n), Huge(n), LIM, TRAVEL)


def test_a_path_of_the_bound_is_taken():
    points = [(1e-9 * (k % 2), 1e-9 * k) for k in range(MAX_PATH_POSES)]
    prof = profile_along_path(points, AXES, 1e-4, LIM, TRAVEL, 1e-3)
    assert prof.duration > 0.0


# ------------------------------------------------------------------ start stamps

def test_a_start_stamp_further_ahead_than_max_start_delay_is_refused():
    check_profile_start(1060.0, 1.0, 1000.0, max_start_delay=60.0)     # at the bound
    with pytest.raises(PlanningError, match='starts 86400 s ahead, more than max_start_delay '
                                            '60 s'):
        check_profile_start(1000.0 + 86400.0, 1.0, 1000.0, max_start_delay=60.0)
    with pytest.raises(PlanningError, match='more than max_start_delay'):
        check_profile_start(2.0 ** 31 - 1, 1.0, 1.8e9 - 2.0 ** 31, max_start_delay=60.0)


# ------------------------------------------------------------------ optional fields

POSITIONS = [(0.0, 0.0), (1e-6, 1e-6), (2e-6, 2e-6)]
TIMES = [0.0, 1.0, 2.0]


@pytest.mark.parametrize('field, rows, reason', [
    ('velocities', [(0.0,), (0.0,), (0.0,)], 'point 0 has 1 velocities for 2 joints'),
    ('velocities', [(0.0,) * 3] * 3, 'point 0 has 3 velocities for 2 joints'),
    ('velocities', [(0.0, 0.0), (), (0.0, 0.0)],
     'point 1 lacks velocities: give them on every point or on none'),
    ('velocities', [(), (0.0, 0.0), ()], 'point 1 has velocities: give them on every point'),
    ('velocities', [(0.0, 0.0), (math.nan, 0.0), (0.0, 0.0)],
     r'point 1: velocities\[0\] must be finite, got nan'),
    ('accelerations', [(0.0, 0.0), (0.0, math.nan), (0.0, 0.0)],
     r'point 1: accelerations\[1\] must be finite, got nan'),
    ('accelerations', [(0.0,), (), ()], 'point 0 has 1 accelerations for 2 joints'),
    ('efforts', [(math.inf, 0.0), (0.0, 0.0), (0.0, 0.0)],
     r'point 0: effort\[0\] must be finite, got inf'),
])
def test_malformed_optional_fields_are_refused_with_the_field_named(field, rows, reason):
    kwargs = {'velocities': [()] * 3}
    kwargs[field] = rows
    velocities = kwargs.pop('velocities')
    with pytest.raises(PlanningError, match=reason):
        profile_from_points(AXES, AXES, TIMES, POSITIONS, velocities, LIM, TRAVEL, **kwargs)


def test_well_formed_optional_fields_are_taken():
    full = [(0.0, 0.0)] * 3
    prof = profile_from_points(AXES, AXES, TIMES, POSITIONS, full, LIM, TRAVEL,
                               accelerations=full, efforts=[(), (), ()])
    assert prof.duration == 2.0
