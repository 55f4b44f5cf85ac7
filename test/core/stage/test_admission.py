"""
Goal admission: a stage request's numbers checked and made into a job, every refusal's text.

Requests arrive unpacked (the node's part), so each check is tested on plain numbers.
"""
import math

import numpy as np
from piezoworm_ros.core.planning.planner import MoveLimits, PlanningError
from piezoworm_ros.core.stage.admission import (check_move_duration, check_move_goal,
                                                check_profile_start, limit_problem,
                                                MAX_JOB_DURATION,
                                                MIN_GOAL_VELOCITY, move_job, profile_along_path,
                                                profile_from_points, profile_job)
from piezoworm_ros.core.stage.job import JobSettings, MOVE, PROFILE
import pytest

pytestmark = pytest.mark.unit

AXES = ['x', 'y']
LIM = [MoveLimits(1e-3, 1e-2, 1.0)] * 2
TRAVEL = [(-0.025, 0.025)] * 2
SETTINGS = JobSettings()


# ------------------------------------------------------------------ moves

def test_a_good_move_goal_passes():
    check_move_goal(AXES, [1e-3, -1e-3], 0.0, 0.0, TRAVEL)
    check_move_goal(AXES, [0.025, -0.025], MIN_GOAL_VELOCITY, 1e-6, TRAVEL)


@pytest.mark.parametrize('target, v, tol, reason', [
    ([0.0, 0.0], math.nan, 0.0, 'max_velocity must be 0 (default) or finite and >= 1e-09 m/s, '
                                'got nan m/s'),
    ([0.0, 0.0], math.inf, 0.0, 'got inf m/s'),
    ([0.0, 0.0], 1e-10, 0.0, 'got 1e-10 m/s'),
    ([0.0, 0.0], -1e-3, 0.0, 'got -0.001 m/s'),
    ([0.0, 0.0], 0.0, -1e-9, 'tolerance must be finite and >= 0 (0 = default), got -1e-09 m'),
    ([0.0, 0.0], 0.0, math.inf, 'got inf m'),
    ([math.nan, 0.0], 0.0, 0.0, 'target x must be finite, got nan'),
    ([0.0, 0.03], 0.0, 0.0, 'target y = 0.03 m is outside travel [-0.025, 0.025] m'),
])
def test_a_bad_move_goal_is_refused_with_the_reason(target, v, tol, reason):
    with pytest.raises(PlanningError) as info:
        check_move_goal(AXES, target, v, tol, TRAVEL)
    assert reason in str(info.value)


def test_the_velocity_is_checked_before_the_target():
    with pytest.raises(PlanningError, match='max_velocity'):
        check_move_goal(AXES, [math.nan, 1.0], -1.0, 0.0, TRAVEL)


def test_a_move_needs_two_axes():
    with pytest.raises(PlanningError, match='MoveStage needs 2 axes, the stage has 3'):
        check_move_goal(['x', 'y', 'z'], [0.0, 0.0, 0.0], 0.0, 0.0, TRAVEL * 2)


def test_a_move_job_plans_to_its_target_with_its_tolerance():
    job = move_job([1e-4, -2e-4], 0.0, 5e-7, AXES, LIM, TRAVEL, 1e-3, SETTINGS)
    assert (job.kind, job.source, job.names, job.tolerance) == (MOVE, 'move_to', AXES, 5e-7)
    plan = job.planner([0.0, 0.0], 10.0)
    assert plan.start_time == 10.0
    assert plan.sample(plan.end_time).tolist() == pytest.approx([1e-4, -2e-4], abs=1e-12)
    assert move_job([0.0, 0.0], 0.0, 0.0, AXES, LIM, TRAVEL, 1e-3,
                    SETTINGS).tolerance == SETTINGS.tolerance


def test_a_move_longer_than_the_longest_job_is_refused_when_planned():
    slow = [MoveLimits(1e-6, 1e-2, 1.0)] * 2    # 0.02 m at 1 um/s: hours
    job = move_job([0.02, 0.0], 1e-6, 0.0, AXES, slow, TRAVEL, 1e-3, SETTINGS)
    with pytest.raises(PlanningError, match=r'the move would last 2\d{4}(\.\d+)? s, more than '
                                            r'3600 s \(max_velocity 1e-06 m/s\)'):
        job.planner([0.0, 0.0], 0.0)


def test_a_move_too_long_from_where_the_axes_hold_is_refused_as_its_plan_would_be():
    slow = [MoveLimits(1e-8, 1e-2, 1.0)] * 2    # 1 mm at 10 nm/s: 100000 s
    with pytest.raises(PlanningError) as up_front:
        check_move_duration([0.0, 0.0], [1e-3, 0.0], slow, 1e-8, [0.0, 0.0])
    with pytest.raises(PlanningError) as planned:
        move_job([1e-3, 0.0], 1e-8, 0.0, AXES, slow, TRAVEL, 1e-3, SETTINGS).planner(
            [0.0, 0.0], 0.0)
    assert str(up_front.value) == str(planned.value) == (
        'the move would last 100000 s, more than 3600 s (max_velocity 1e-08 m/s)')


def test_a_move_that_fits_from_a_start_within_reach_is_never_refused():
    slow = [MoveLimits(1e-7, 1e-2, 1.0)] * 2    # 1 mm: 10000 s from 0, 1000 s from 0.9 mm
    check_move_duration([0.0, 0.0], [1e-3, 0.0], slow, 1e-7, [0.9e-3, 0.0])
    check_move_duration([2e-3, 0.0], [1e-3, 0.0], slow, 1e-7, [0.9e-3, 0.0])
    check_move_duration([0.0, 0.0], [1e-3, 0.0], slow, 1e-7, [math.inf, math.inf])
    check_move_duration([0.0, 0.0], [1e-3, 0.0], slow, 1e-7, [2e-3, 0.0])   # beyond: there
    with pytest.raises(PlanningError, match=r'the move would last at least 5000 s, more than '
                                            r'3600 s \(max_velocity 1e-07 m/s\)'):
        check_move_duration([0.0, 0.0], [1e-3, 0.0], slow, 1e-7, [0.5e-3, 0.0])
    with pytest.raises(PlanningError, match=r'at least 5000 s, more than 3600 s \(the '
                                            r"stage's max_velocity\)"):
        check_move_duration([0.0, 2e-3], [0.0, 1e-3], slow, 0.0, [math.inf, 0.5e-3])


# ------------------------------------------------------------------ profiles

def test_profile_points_in_any_joint_order_become_the_axes_columns():
    prof = profile_from_points(['y', 'x'], AXES, [0.0, 1.0], [(1e-6, 2e-6), (3e-6, 4e-6)],
                               [(), ()], LIM, TRAVEL)
    assert prof.positions.tolist() == [[2e-6, 1e-6], [4e-6, 3e-6]]
    assert prof.times.tolist() == [0.0, 1.0]


def slope(prof, t, h=1e-5):
    """Return the profile's velocity at ``t`` (central difference), m/s per axis."""
    return ((prof.sample(t + h) - prof.sample(t - h)) / (2 * h)).tolist()


def test_profile_velocities_are_taken_when_every_point_has_one_per_joint():
    positions = [(0.0, 0.0), (1e-6, 2e-6), (2e-6, 4e-6)]      # (y, x): a straight line
    with_v = profile_from_points(['y', 'x'], AXES, [0.0, 1.0, 2.0], positions,
                                 [(0.0, 0.0), (0.0, 0.0), (0.0, 0.0)], LIM, TRAVEL)
    without = profile_from_points(['y', 'x'], AXES, [0.0, 1.0, 2.0], positions,
                                  [(), (), ()], LIM, TRAVEL)
    assert slope(with_v, 1.0) == pytest.approx([0.0, 0.0], abs=1e-10)
    assert slope(without, 1.0) == pytest.approx([2e-6, 1e-6], abs=1e-10)


@pytest.mark.parametrize('names, times, positions, reason', [
    (['x'], [0.0, 1.0], [(0.0,), (0.0,)],
     "joint_names ['x'] must name the axes ['x', 'y'] once each (any order)"),
    (['x', 'x'], [0.0, 1.0], [(0.0, 0.0)] * 2, "joint_names ['x', 'x'] must name"),
    (['x', 'z'], [0.0, 1.0], [(0.0, 0.0)] * 2, "joint_names ['x', 'z'] must name"),
    (['x', 'y'], [0.0], [(0.0, 0.0)], 'a profile needs at least 2 points, got 1'),
    (['x', 'y'], [0.0, 1.0, 2.0], [(0.0, 0.0), (0.0,), ()],
     'point 1 has 1 positions for 2 joints'),
    (['x', 'y'], [0.0, MAX_JOB_DURATION + 1.0], [(0.0, 0.0)] * 2,
     'the profile lasts 3601 s, more than 3600 s'),
])
def test_a_bad_profile_is_refused_with_the_reason(names, times, positions, reason):
    with pytest.raises(PlanningError) as info:
        profile_from_points(names, AXES, times, positions, [()] * len(times), LIM, TRAVEL)
    assert reason in str(info.value)


def test_a_profile_job_plans_its_profile_scheduled_at_its_stamp():
    prof = profile_from_points(AXES, AXES, [0.0, 1.0], [(0.0, 0.0), (1e-6, 1e-6)], [(), ()],
                               LIM, TRAVEL)
    job = profile_job(prof, 'profile topic', 0.0, AXES, LIM, 0.1, 1e-3, SETTINGS)
    assert (job.kind, job.source, job.names) == (PROFILE, 'profile topic', AXES)
    asap = job.planner([0.0, 0.0], 5.0)
    scheduled = profile_job(prof, 'profile topic', 20.0, AXES, LIM, 0.1, 1e-3,
                            SETTINGS).planner([0.0, 0.0], 5.0)
    assert scheduled.end_time == pytest.approx(21.0)
    assert asap.end_time < scheduled.end_time
    assert asap.sample(asap.end_time).tolist() == pytest.approx([1e-6, 1e-6], abs=1e-12)


def test_a_profile_wholly_in_the_past_is_refused():
    check_profile_start(0.0, 1.0, 1e9)          # unstamped: as soon as possible
    check_profile_start(100.0, 1.0, 100.5)      # still running
    with pytest.raises(PlanningError, match='the profile stamped 100.000000 s ended 1.500 s '
                                            'ago'):
        check_profile_start(100.0, 1.0, 102.5)


# ------------------------------------------------------------------ paths

def test_a_path_goes_through_its_points_no_faster_than_its_speed():
    prof = profile_along_path([(0.0, 0.0), (1e-5, 0.0), (1e-5, 1e-5)], AXES, 1e-4, LIM,
                              TRAVEL, 1e-3)
    assert prof.positions[-1].tolist() == [1e-5, 1e-5]
    assert prof.duration >= 2e-5 / 1e-4


@pytest.mark.parametrize('axes, points, speed, reason', [
    (['x', 'y', 'z'], [(0.0, 0.0)] * 2, 1e-4, 'a path needs exactly 2 axes, the stage has 3'),
    (AXES, [(0.0, 0.0)], 1e-4, 'a path needs at least 2 poses, got 1'),
    (AXES, [(0.0, 0.0), (0.0, 1.0)], 1e-4,
     'pose 1: y = 1.0 m is not within travel [-0.025, 0.025] m'),
    (AXES, [(math.inf, 0.0), (0.0, 0.0)], 1e-4, 'pose 0: x = inf m is not within travel'),
    (AXES, [(0.0, 0.0), (0.02, 0.0)], 1e-6,
     'the path (0.02 m at 1e-06 m/s) would last 20000 s, more than 3600 s'),
    (AXES, [(1e-5, 0.0), (1e-5, 0.0)], 1e-4, 'a path needs at least 2 distinct poses'),
])
def test_a_bad_path_is_refused_with_the_reason(axes, points, speed, reason):
    with pytest.raises(PlanningError) as info:
        profile_along_path(points, axes, speed, LIM, TRAVEL * 2, 1e-3)
    assert reason in str(info.value)


# ------------------------------------------------------------------ the axes' own limits

def test_the_first_stage_limit_above_the_axis_own_is_named():
    stage = {'max_velocity': 2e-3, 'max_acceleration': 1e-2, 'travel_min': -0.03,
             'travel_max': 0.025}
    axis = {'max_velocity': 1e-3, 'max_acceleration': 1e-2, 'travel_min': -0.025,
            'travel_max': 0.025}
    assert limit_problem('x', axis, stage.__getitem__) == (
        "x.max_velocity = 0.002 exceeds the axis node's max_velocity = 0.001: lower it "
        "(or raise the axis')")
    stage['max_velocity'] = 1e-3
    assert limit_problem('x', axis, stage.__getitem__) == (
        "x.travel_min = -0.03 exceeds the axis node's travel_min = -0.025: lower it "
        "(or raise the axis')")
    stage['travel_min'] = -0.02
    assert limit_problem('x', axis, stage.__getitem__) == ''


def test_limits_not_known_or_not_reported_are_not_checked():
    asked = []
    assert limit_problem('x', None, lambda name: asked.append(name)) == ''
    assert limit_problem('x', {'travel_max': np.float64(0.01)},
                         lambda name: asked.append(name) or 0.01) == ''
    assert asked == ['travel_max']
