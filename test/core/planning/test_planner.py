"""Tests of the planner: moves, stops, coordinated moves, profiles, paths."""

import math

import numpy as np
from numpy.testing import assert_allclose
from piezoworm_ros.core.errors import PiezowormError
from piezoworm_ros.core.planning.planner import (arc_points, circle_points, CoordinatedMove,
                                                 MoveLimits, MoveProfile, plan_coordinated_move,
                                                 plan_move, plan_stop, PlanningError,
                                                 time_parameterise_path, TimedProfile)
import pytest

pytestmark = pytest.mark.unit

JERK = MoveLimits(max_velocity=0.01, max_acceleration=0.5, max_jerk=50.0)
TRAPEZOID = MoveLimits(max_velocity=0.01, max_acceleration=0.5)
# max_velocity * max_jerk < max_acceleration**2: velocity limit hit before acceleration.
VEL_FIRST = MoveLimits(max_velocity=0.001, max_acceleration=2.0, max_jerk=100.0)
ALL_LIMITS = [JERK, TRAPEZOID, VEL_FIRST]
DISTANCES = [1e-9, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 5e-3, 0.05]
TOL = 1e-9  # relative tolerance on limits (rounding only)


def dense(profile, n=200001):
    t = np.linspace(profile.start_time, profile.end_time, n)
    return (t,) + tuple(profile.sample(t))


# ----------------------------------------------------------------------------- limits

def test_limits_default_jerk_is_infinite():
    assert MoveLimits(1.0, 2.0).max_jerk == math.inf


@pytest.mark.parametrize('field, kwargs', [
    ('max_velocity', {'max_velocity': 0.0, 'max_acceleration': 1.0}),
    ('max_velocity', {'max_velocity': math.inf, 'max_acceleration': 1.0}),
    ('max_acceleration', {'max_velocity': 1.0, 'max_acceleration': -1.0}),
    ('max_acceleration', {'max_velocity': 1.0, 'max_acceleration': math.nan}),
    ('max_jerk', {'max_velocity': 1.0, 'max_acceleration': 1.0, 'max_jerk': 0.0}),
    ('max_jerk', {'max_velocity': 1.0, 'max_acceleration': 1.0, 'max_jerk': math.nan}),
    ('max_velocity', {'max_velocity': 'fast', 'max_acceleration': 1.0}),
])
def test_limits_refuse_bad_fields(field, kwargs):
    with pytest.raises(PlanningError, match=field):
        MoveLimits(**kwargs)


def test_planning_error_is_a_value_error_and_core_error():
    assert issubclass(PlanningError, ValueError)
    assert issubclass(PlanningError, PiezowormError)


# ----------------------------------------------------------------------------- plan_move

@pytest.mark.parametrize('limits', ALL_LIMITS)
@pytest.mark.parametrize('distance', DISTANCES)
@pytest.mark.parametrize('direction', [1.0, -1.0])
def test_move_reaches_target_exactly_and_respects_limits(limits, distance, direction):
    start = 0.003
    target = start + direction * distance
    move = plan_move(start, target, limits, start_time=2.0)
    assert move.start_time == 2.0
    assert move.end_time == pytest.approx(2.0 + move.duration)
    t, p, v, a = dense(move)
    # Exactly at the target from end_time on, and continuous into it.
    end = move.sample(np.array([move.end_time, move.end_time + 1.0]))
    assert np.all(end[0] == target)
    assert np.all(end[1] == 0.0) and np.all(end[2] == 0.0)
    assert abs(move.sample(move.end_time - 1e-12)[0] - target) <= 1e-12 * distance + 1e-18
    assert np.all(move.sample(1.0)[0] == start)
    # Limits, by dense sampling.
    assert np.max(np.abs(v)) <= limits.max_velocity * (1 + TOL)
    assert np.max(np.abs(a)) <= limits.max_acceleration * (1 + TOL)
    if math.isfinite(limits.max_jerk):
        jerk = np.diff(a) / np.diff(t)
        assert np.max(np.abs(jerk)) <= limits.max_jerk * (1 + 1e-6)
    # Monotone towards the target: never overshoots.
    assert np.all(direction * np.diff(p) >= -1e-15 * (abs(start) + distance))


@pytest.mark.parametrize('limits', ALL_LIMITS)
@pytest.mark.parametrize('distance', DISTANCES)
def test_move_is_symmetric_in_time(limits, distance):
    move = plan_move(0.0, distance, limits)
    # Offset grid: avoids sampling exactly at the acceleration steps of a trapezoid.
    t = (np.arange(1000) + 0.3137) / 1000 * move.duration
    p, v, a = move.sample(t)
    p_rev, v_rev, a_rev = move.sample(move.duration - t)
    assert_allclose(p + p_rev, distance, rtol=1e-9, atol=1e-18)
    assert_allclose(v, v_rev, rtol=1e-7, atol=1e-12 * limits.max_velocity)
    assert_allclose(a, -a_rev, rtol=1e-7, atol=1e-9 * limits.max_acceleration)


@pytest.mark.parametrize('limits', ALL_LIMITS)
@pytest.mark.parametrize('distance', DISTANCES)
def test_position_is_integral_of_velocity_and_velocity_of_acceleration(limits, distance):
    move = plan_move(-0.01, -0.01 + distance, limits)
    t, p, v, a = dense(move, int(min(2e6, max(2e5, move.duration / 2e-5))))
    dt = np.diff(t)
    p_int = -0.01 + np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) / 2 * dt)])
    v_int = np.concatenate([[0.0], np.cumsum((a[1:] + a[:-1]) / 2 * dt)])
    assert_allclose(p_int, p, rtol=0, atol=1e-6 * distance)
    assert_allclose(v_int, v, rtol=0, atol=1e-3 * np.max(np.abs(v)))


def test_long_jerk_limited_move_has_seven_segment_shape_and_known_duration():
    vmax, amax, jmax = JERK.max_velocity, JERK.max_acceleration, JERK.max_jerk
    distance = 0.05
    move = plan_move(0.0, distance, JERK)
    # Acceleration phase: amax/jmax + vmax/amax; cruise: distance/vmax - that.
    assert move.duration == pytest.approx(distance / vmax + vmax / amax + amax / jmax)
    t, p, v, a = dense(move)
    assert np.max(v) == pytest.approx(vmax, rel=1e-9)
    assert np.max(a) == pytest.approx(amax, rel=1e-9)
    assert np.min(a) == pytest.approx(-amax, rel=1e-9)


@pytest.mark.parametrize('distance, expected_duration', [
    # Triangle: 2 sqrt(d / a).
    (1e-5, 2 * math.sqrt(1e-5 / 0.5)),
    # Trapezoid: d / v + v / a.
    (0.05, 0.05 / 0.01 + 0.01 / 0.5),
])
def test_infinite_jerk_gives_trapezoid_or_triangle(distance, expected_duration):
    move = plan_move(0.0, distance, TRAPEZOID)
    assert move.duration == pytest.approx(expected_duration, rel=1e-12)
    t, p, v, a = dense(move)
    # Acceleration only takes the values +amax, 0, -amax.
    levels = np.unique(np.round(a / TRAPEZOID.max_acceleration, 12))
    assert set(levels) <= {-1.0, 0.0, 1.0}
    assert np.max(v) == pytest.approx(min(0.01, math.sqrt(distance * 0.5)), rel=1e-6)


def test_short_move_without_reaching_acceleration_has_cubic_root_duration():
    distance = 1e-7
    move = plan_move(0.0, distance, JERK)
    # Four jerk segments of tj = (d / (2 j))**(1/3).
    assert move.duration == pytest.approx(4 * (distance / (2 * JERK.max_jerk)) ** (1 / 3))
    _, _, _, a = dense(move)
    assert np.max(a) < JERK.max_acceleration


def test_zero_move_has_zero_duration():
    move = plan_move(0.002, 0.002, JERK, start_time=1.0)
    assert move.duration == 0.0
    assert move.end_time == 1.0
    p, v, a = move.sample(np.array([0.0, 1.0, 2.0]))
    assert_allclose(p, 0.002)
    assert np.all(v == 0) and np.all(a == 0)


def test_sample_is_vectorised_and_keeps_shape():
    move = plan_move(0.0, 1e-3, JERK)
    t = np.linspace(-1.0, 2.0, 12).reshape(3, 4)
    p, v, a = move.sample(t)
    assert p.shape == v.shape == a.shape == (3, 4)
    assert_allclose(p.ravel(), [move.sample(x)[0] for x in t.ravel()])
    assert np.ndim(move.sample(0.1)[0]) == 0


@pytest.mark.parametrize('args, match', [
    ((math.nan, 0.0), 'start'),
    ((0.0, math.inf), 'target'),
    ((0.0, 1e-3, math.nan), 'start_time'),
])
def test_move_refuses_non_finite_inputs(args, match):
    start, target, *rest = args
    with pytest.raises(PlanningError, match=match):
        plan_move(start, target, JERK, *rest)


def test_move_refuses_wrong_limits_type():
    with pytest.raises(PlanningError, match='MoveLimits'):
        plan_move(0.0, 1.0, (1.0, 1.0))


def test_profile_refuses_inconsistent_end_position():
    with pytest.raises(PlanningError, match='end_position'):
        MoveProfile(0.0, 0.0, 0.0, [(1.0, 1.0, 0.0)], end_position=3.0)


# ----------------------------------------------------------------------------- plan_stop

@pytest.mark.parametrize('velocity', [0.01, -0.004, 1e-7, 0.03])
@pytest.mark.parametrize('acceleration', [0.0, 0.3, -0.5])
def test_stop_brings_axis_to_rest_within_limits(velocity, acceleration):
    lim = JERK
    stop = plan_stop(0.001, velocity, acceleration, lim, start_time=5.0)
    assert stop.start_time == 5.0
    assert stop.duration == pytest.approx(abs(velocity) / lim.max_acceleration)
    t, p, v, a = dense(stop, 20001)
    assert v[0] == velocity
    assert np.max(np.abs(a)) <= lim.max_acceleration * (1 + TOL)
    # Speed only decreases, and the axis ends at rest where the kinematics say.
    assert np.all(np.diff(np.abs(v)) <= 1e-15)
    expected = 0.001 + math.copysign(velocity ** 2 / (2 * lim.max_acceleration), velocity)
    assert stop.end_position == pytest.approx(expected, rel=1e-12)
    p_end, v_end, a_end = stop.sample(stop.end_time + 0.1)
    assert p_end == stop.end_position and v_end == 0.0 and a_end == 0.0


def test_stop_at_rest_is_immediate():
    stop = plan_stop(0.002, 0.0, 0.0, JERK, start_time=1.0)
    assert stop.duration == 0.0
    assert stop.end_position == 0.002


@pytest.mark.parametrize('args, match', [
    ((math.nan, 0.0, 0.0), 'position'),
    ((0.0, math.inf, 0.0), 'velocity'),
    ((0.0, 0.0, math.nan), 'acceleration'),
])
def test_stop_refuses_non_finite_state(args, match):
    with pytest.raises(PlanningError, match=match):
        plan_stop(*args, JERK, 0.0)


# ----------------------------------------------------------------------------- coordinated

@pytest.mark.parametrize('start, target, limits', [
    ([0.0, 0.0], [0.01, 0.001], [JERK, JERK]),
    ([0.0, 0.0], [1e-6, -0.02], [JERK, TRAPEZOID]),
    ([0.005, -0.002], [-0.005, -0.002], [JERK, VEL_FIRST]),   # one axis does not move
    ([0.0, 0.0, 0.0], [0.003, 0.003, 1e-8], [VEL_FIRST, JERK, TRAPEZOID]),
    ([0.0, 0.0], [0.004, 0.004],
     [MoveLimits(0.02, 0.1, 10.0), MoveLimits(0.002, 1.0, 1e3)]),
])
def test_coordinated_move_arrives_together_within_each_axis_limits(start, target, limits):
    move = plan_coordinated_move(start, target, limits, start_time=3.0)
    assert isinstance(move, CoordinatedMove)
    fastest = max(plan_move(s, g, lim).duration for s, g, lim in zip(start, target, limits))
    assert move.duration == pytest.approx(fastest, rel=1e-12)
    for axis, s, g in zip(move.axes, start, target):
        assert axis.start_time == 3.0
        if s != g:
            assert axis.end_time == pytest.approx(move.end_time, rel=1e-12)
    t = np.linspace(move.start_time - 0.1, move.end_time + 0.1, 100001)
    p, v, a = move.sample(t)
    assert p.shape == v.shape == a.shape == (len(start), t.size)
    assert_allclose(p[:, 0], start)
    assert_allclose(move.sample(move.end_time)[0], target, rtol=0, atol=1e-15)
    assert_allclose(move.end_positions, target)
    for i, lim in enumerate(limits):
        assert np.max(np.abs(v[i])) <= lim.max_velocity * (1 + TOL)
        assert np.max(np.abs(a[i])) <= lim.max_acceleration * (1 + TOL)
        if math.isfinite(lim.max_jerk):
            jerk = np.diff(a[i]) / np.diff(t)
            assert np.max(np.abs(jerk)) <= lim.max_jerk * (1 + 1e-6)


def test_coordinated_slower_axis_is_time_stretched_copy_of_its_fastest_move():
    move = plan_coordinated_move([0.0, 0.0], [0.01, 0.002], [JERK, JERK])
    short = plan_move(0.0, 0.002, JERK)
    k = move.duration / short.duration
    assert k > 1.0
    tau = np.linspace(0.0, short.duration, 101)
    assert_allclose(move.axes[1].sample(k * tau)[0], short.sample(tau)[0],
                    rtol=1e-9, atol=1e-15)


def test_coordinated_scalar_sample_has_one_value_per_axis():
    move = plan_coordinated_move([0.0, 0.0], [1e-3, 2e-3], [JERK, JERK])
    p, v, a = move.sample(0.01)
    assert p.shape == (2,)


@pytest.mark.parametrize('start, target, limits, match', [
    ([0.0, 0.0], [1.0], [JERK, JERK], 'start has 2 axes but target has 1'),
    ([0.0, 0.0], [1.0, 1.0], [JERK], 'limits has 1 entries for 2 axes'),
    ([0.0, math.nan], [1.0, 1.0], [JERK, JERK], r'start\[1\] must be finite'),
    ([], [], [], 'non-empty'),
    ([0.0], [0.0], ['x'], r'limits\[0\] must be a MoveLimits'),
])
def test_coordinated_move_refuses_bad_input(start, target, limits, match):
    with pytest.raises(PlanningError, match=match):
        plan_coordinated_move(start, target, limits)


# ----------------------------------------------------------------------------- TimedProfile

def test_timed_profile_passes_through_points_and_holds_ends():
    times = np.array([0.5, 0.7, 1.0, 1.6, 2.0])
    pos = np.array([[0.0, 1.0], [1.0, 0.5], [3.0, 0.5], [2.0, -1.0], [2.5, 0.0]]) * 1e-3
    prof = TimedProfile(times, pos)
    assert prof.duration == pytest.approx(1.5)
    assert prof.start_time == 0.5 and prof.end_time == 2.0 and prof.n_axes == 2
    assert_allclose(prof.sample(times), pos.T, rtol=0, atol=1e-18)
    out = prof.sample(np.array([0.0, 0.4, 2.0, 5.0]))
    assert out.shape == (2, 4)
    assert_allclose(out[:, :2], np.repeat(pos[:1].T, 2, axis=1), rtol=0, atol=0)
    assert_allclose(out[:, 2:], np.repeat(pos[-1:].T, 2, axis=1), rtol=0, atol=0)
    assert prof.sample(1.0).shape == (2,)


def test_timed_profile_interpolation_does_not_overshoot_monotone_data():
    times = np.array([0.0, 0.1, 0.2, 0.25, 0.6, 0.61, 1.0])
    x = np.array([0.0, 0.0, 1.0, 1.1, 1.1, 5.0, 5.2])
    prof = TimedProfile(times, x[:, None])
    t = np.linspace(-0.1, 1.1, 100001)
    y = prof.sample(t)[0]
    assert np.all(np.diff(y) >= -1e-12)
    assert y.min() >= 0.0 and y.max() <= 5.2
    # Flat segments stay flat.
    flat = (t >= 0.25) & (t <= 0.6)
    assert_allclose(y[flat], 1.1, rtol=0, atol=1e-15)


def test_timed_profile_stays_within_each_segment_for_non_monotone_data():
    rng = np.random.default_rng(1)
    times = np.cumsum(rng.uniform(0.01, 0.1, 40))
    x = rng.normal(size=40)
    prof = TimedProfile(times, x[:, None])
    for k in range(39):
        t = np.linspace(times[k], times[k + 1], 201)
        y = prof.sample(t)[0]
        lo, hi = sorted((x[k], x[k + 1]))
        assert y.min() >= lo - 1e-12 and y.max() <= hi + 1e-12


def test_timed_profile_is_c1_and_starts_and_ends_at_rest():
    times = np.linspace(0.0, 1.0, 11)
    x = np.sin(2 * np.pi * times) * 1e-3
    prof = TimedProfile(times, x[:, None])
    eps = 1e-6

    def slope(t0, side):
        # Second-order one-sided difference (exact for the quadratic part of the cubic).
        p0, p1, p2 = (prof.sample(t0 + side * m * eps)[0] for m in (0, 1, 2))
        return side * (-3 * p0 + 4 * p1 - p2) / (2 * eps)

    for tk in times[1:-1]:
        assert slope(tk, -1) == pytest.approx(slope(tk, 1), rel=1e-6, abs=1e-12)
    assert abs(slope(0.0, 1)) < 1e-9
    assert abs(slope(1.0, -1)) < 1e-9
    # Not trivially zero: interior slopes are of the order of the data's.
    assert abs(slope(0.5, 1)) > 1e-3


def test_single_point_profile_has_zero_duration():
    prof = TimedProfile([0.3], [[1e-3, 2e-3]])
    assert prof.duration == 0.0
    assert_allclose(prof.sample(np.array([0.0, 0.3, 9.0])), [[1e-3] * 3, [2e-3] * 3])


LIM2 = [MoveLimits(0.01, 0.1), MoveLimits(0.01, 0.1)]


@pytest.mark.parametrize('times, positions, kwargs, match', [
    ([], np.zeros((0, 2)), {}, 'at least one point'),
    ([[0.0, 1.0]], [[0.0, 0.0]], {}, 'times must be 1-D'),
    ([0.0, 1.0], [0.0, 1.0], {}, r'positions must have shape \(N, n_axes\)'),
    ([0.0, 1.0], [[0.0, 0.0]], {}, r'positions must have shape'),
    ([0.0, math.nan], [[0.0, 0.0], [0.0, 0.0]], {}, r'times\[1\] must be finite'),
    ([0.0, 1.0], [[0.0, 0.0], [math.inf, 0.0]], {}, 'point 1 on axis 0 must be finite'),
    ([0.0, 1.0], [[0.0, 0.0], [0.0, math.nan]], {'axis_names': ['x', 'y']},
     "point 1 on axis 'y' must be finite"),
    ([-0.1, 1.0], [[0.0, 0.0], [0.0, 0.0]], {}, r'times\[0\] = -0.1 s must be >= 0'),
    ([0.0, 1.0, 1.0], np.zeros((3, 2)), {},
     r'strictly increasing: times\[2\] = 1.0 s is not after times\[1\] = 1.0 s'),
    ([0.0, 1.0, 0.5], np.zeros((3, 2)), {}, r'strictly increasing: times\[2\]'),
    ([0.0, 1.0], [[0.0, 0.0], [0.0, 0.03]], {'travel': [(-0.025, 0.025)] * 2},
     r'point 1 \(t = 1 s\) on axis 1 is at 0.03 m, outside travel \[-0.025, 0.025\] m'),
    ([0.0, 1.0], [[0.0, 0.0], [0.0, 0.0]], {'travel': [(-0.025, 0.025)]},
     'travel has 1 entries for 2 axes'),
    ([0.0, 1.0], [[0.0, 0.0], [0.0, 0.0]], {'travel': [(0.0, 0.0), (0.0, 1.0)]},
     'low < high'),
    # 0.02 m in 1 s on axis 0: 0.02 m/s > 0.01 m/s by 0.01 m/s (100 %).
    ([0.0, 1.0, 2.0], [[0.0, 0.0], [0.02, 0.0], [0.03, 0.0]], {'limits': LIM2},
     r'segment 0 \(t = 0 s to 1 s\) on axis 0 needs velocity 0.02 m/s, exceeding '
     r'max_velocity 0.01 m/s by 0.01 m/s \(100 %\)'),
    # Velocity 0 then 0.01 m/s on axis 1 over a mean of 0.05 s: 0.2 m/s^2 > 0.1.
    ([0.0, 0.05, 0.1], [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0005]], {'limits': LIM2},
     r'point 1 \(t = 0.05 s, between segments 0 and 1\) on axis 1 needs acceleration '
     r'0.2 m/s\^2, exceeding max_acceleration 0.1 m/s\^2 by 0.1 m/s\^2'),
    ([0.0, 1.0], np.zeros((2, 2)), {'limits': LIM2[:1]}, 'limits has 1 entries for 2 axes'),
    ([0.0, 1.0], np.zeros((2, 2)), {'axis_names': ['x']}, 'axis_names has 1 entries'),
])
def test_timed_profile_refuses_bad_input_naming_the_problem(times, positions, kwargs, match):
    with pytest.raises(PlanningError, match=match):
        TimedProfile(np.asarray(times, dtype=float), np.asarray(positions, dtype=float),
                     **kwargs)


def test_timed_profile_accepts_feasible_profile_with_limits_and_travel():
    t = np.linspace(0.0, 2.0, 2001)
    r, w = 1e-3, 2 * np.pi / 2.0   # 1 mm circle in 2 s: 3.1 mm/s, 9.9 mm/s^2
    pos = np.column_stack([r * np.cos(w * t), r * np.sin(w * t)])
    prof = TimedProfile(t, pos, limits=[MoveLimits(0.004, 0.011)] * 2,
                        travel=[(-0.025, 0.025)] * 2)
    assert prof.limits is not None and prof.travel == ((-0.025, 0.025), (-0.025, 0.025))
    with pytest.raises(PlanningError, match='acceleration'):
        TimedProfile(t, pos, limits=[MoveLimits(0.004, 0.009)] * 2)
    with pytest.raises(PlanningError, match='velocity'):
        TimedProfile(t, pos, limits=[MoveLimits(0.003, 0.011)] * 2)


def test_timed_profile_arrays_are_read_only():
    prof = TimedProfile([0.0, 1.0], [[0.0], [1e-3]])
    with pytest.raises(ValueError):
        prof.positions[0, 0] = 1.0


def test_spliced_replaces_from_first_point_of_newer_profile():
    old = TimedProfile([0.0, 0.1, 0.2, 0.3], [[0.0], [1e-4], [2e-4], [3e-4]],
                       limits=[MoveLimits(0.01, 1.0)])
    new = TimedProfile([0.2, 0.3, 0.4], [[2e-4], [2.5e-4], [2.5e-4]])
    both = old.spliced(new)
    assert_allclose(both.times, [0.0, 0.1, 0.2, 0.3, 0.4])
    assert_allclose(both.positions[:, 0], [0.0, 1e-4, 2e-4, 2.5e-4, 2.5e-4])
    assert both.limits == old.limits
    jump = TimedProfile([0.2, 0.3], [[0.01], [0.01]])
    with pytest.raises(PlanningError, match='segment 1'):
        old.spliced(jump)
    with pytest.raises(PlanningError, match='axes'):
        old.spliced(TimedProfile([0.2], [[0.0, 0.0]]))


def test_spliced_chunks_with_rounded_join_times_interpolate_as_one_profile():
    """
    Chunks with a join time that differs by float rounding splice into one profile.

    The join points' times differ by rounding (stamps near 1.8e9 s); the spliced
    profile is the one the points describe: no stop at the joins.
    """
    t_abs0 = 1_797_277_328.0                 # a ROS time, s, as the axis node sees one
    grid = np.arange(0, 401) * 1e-3          # 1 ms points of a 0.5 mm/s ramp
    pos = 5e-4 * grid
    whole = TimedProfile(grid, pos[:, None])
    spliced = None
    for first in range(0, 400, 50):          # chunks of 51 points, sharing their ends
        k = np.arange(first, min(first + 51, 401))
        stamp = t_abs0 + grid[first] + 3.3e-7 * (first // 50 % 3)   # rounded differently
        times = (stamp - t_abs0) + (grid[k] - grid[first])
        chunk = TimedProfile(times, pos[k, None])
        spliced = chunk if spliced is None else spliced.spliced(chunk)
    assert spliced.times.size == grid.size
    t = np.linspace(0.001, 0.399, 2000)
    assert_allclose(spliced.sample(t)[0][0], whole.sample(t)[0][0], atol=1e-9)


# ----------------------------------------------------------------------------- paths

PATH_LIMITS = [MoveLimits(0.01, 0.2, 20.0), MoveLimits(0.005, 0.1)]


def check_path(prof, vertices, speed, limits, corners=None):
    t = prof.times
    pos = prof.positions
    # Every corner (by default every vertex) is a sample of the profile.
    for vertex in vertices if corners is None else corners:
        assert np.min(np.linalg.norm(pos - vertex, axis=1)) == 0.0
    assert_allclose(pos[0], vertices[0])
    assert_allclose(pos[-1], vertices[-1])
    assert np.max(np.diff(t)) <= 1e-3 * (1 + 1e-9)
    vel = np.diff(pos, axis=0) / np.diff(t)[:, None]
    assert np.max(np.linalg.norm(vel, axis=1)) <= speed * (1 + TOL)
    acc = np.diff(vel, axis=0) / ((t[2:] - t[:-2]) / 2)[:, None]
    for i, lim in enumerate(limits):
        assert np.max(np.abs(vel[:, i])) <= lim.max_velocity * (1 + TOL)
        assert np.max(np.abs(acc[:, i])) <= lim.max_acceleration * (1 + TOL)
    # The interpolated path stays on the polyline: densely sampled, every point is close
    # to some segment.
    ts = np.linspace(0.0, prof.end_time, 20001)
    xy = prof.sample(ts).T
    a, b = vertices[:-1], vertices[1:]
    d = []
    for q in xy:
        ab = b - a
        s = np.clip(np.sum((q - a) * ab, axis=1) / np.sum(ab * ab, axis=1), 0.0, 1.0)
        d.append(np.min(np.linalg.norm(a + s[:, None] * ab - q, axis=1)))
    assert max(d) < 1e-9


@pytest.mark.parametrize('speed', [0.002, 0.008, 0.1])
def test_square_path_respects_speed_and_limits_and_visits_corners(speed):
    square = np.array([[0.0, 0.0], [2e-3, 0.0], [2e-3, 2e-3], [0.0, 2e-3], [0.0, 0.0]])
    prof = time_parameterise_path(square, speed, PATH_LIMITS)
    assert isinstance(prof, TimedProfile)
    assert prof.start_time == 0.0
    check_path(prof, square, speed, PATH_LIMITS)
    # Stops at each corner.
    for corner in square[1:-1]:
        k = np.flatnonzero(np.all(prof.positions == corner, axis=1))[0]
        v_in = np.linalg.norm(prof.positions[k] - prof.positions[k - 1])
        assert v_in / (prof.times[k] - prof.times[k - 1]) < 0.05 * speed


def test_diagonal_path_is_limited_by_the_slower_axis():
    line = np.array([[0.0, 0.0], [0.02, 0.02]])
    prof = time_parameterise_path(line, 1.0, PATH_LIMITS)
    check_path(prof, line, 1.0, PATH_LIMITS)
    vel = np.diff(prof.positions, axis=0) / np.diff(prof.times)[:, None]
    assert np.max(np.abs(vel[:, 1])) == pytest.approx(0.005, rel=1e-3)


def test_path_drops_duplicates_and_passes_collinear_vertices_without_stopping():
    pts = np.array([[0.0, 0.0], [0.0, 0.0], [1e-3, 0.0], [2e-3, 0.0], [2e-3, 0.0],
                    [4e-3, 0.0]])
    prof = time_parameterise_path(pts, 0.004, PATH_LIMITS)
    single = time_parameterise_path(pts[[0, -1]], 0.004, PATH_LIMITS)
    assert prof.duration == pytest.approx(single.duration)
    check_path(prof, pts[[0, 2, 3, 5]], 0.004, PATH_LIMITS, corners=pts[[0, 5]])


def test_reversing_path_stops_at_the_turn():
    pts = np.array([[0.0, 0.0], [1e-3, 1e-3], [0.0, 0.0]])
    prof = time_parameterise_path(pts, 0.004, PATH_LIMITS)
    check_path(prof, pts, 0.004, PATH_LIMITS)
    one_way = time_parameterise_path(pts[:2], 0.004, PATH_LIMITS)
    assert prof.duration == pytest.approx(2 * one_way.duration)


def test_circle_path_visits_every_vertex():
    pts = circle_points([1e-3, -1e-3], 1e-3, 12)
    prof = time_parameterise_path(pts, 0.005, PATH_LIMITS)
    check_path(prof, pts, 0.005, PATH_LIMITS)


def test_single_point_and_all_duplicate_paths_have_zero_duration():
    prof = time_parameterise_path([[1e-3, 2e-3]] * 3, 0.01, PATH_LIMITS)
    assert prof.duration == 0.0
    assert_allclose(prof.positions, [[1e-3, 2e-3]])


@pytest.mark.parametrize('points, speed, kwargs, match', [
    ([[0.0, 0.0], [math.nan, 0.0]], 0.01, {}, r'points\[1, 0\] must be finite'),
    ([[0.0, 0.0], [1e-3, 0.0]], 0.0, {}, 'speed must be > 0'),
    ([[0.0, 0.0], [1e-3, 0.0]], -1.0, {}, 'speed must be > 0'),
    ([[0.0, 0.0], [1e-3, 0.0]], math.inf, {}, 'speed must be finite'),
    ([[0.0, 0.0], [1e-3, 0.0]], 0.01, {'sample_period': 0.0}, 'sample_period must be > 0'),
    ([0.0, 1e-3], 0.01, {}, r'points must have shape'),
    ([[0.0, 0.0, 0.0]], 0.01, {}, 'limits has 2 entries for 3 axes'),
])
def test_path_refuses_bad_input(points, speed, kwargs, match):
    with pytest.raises(PlanningError, match=match):
        time_parameterise_path(points, speed, PATH_LIMITS, **kwargs)


# ----------------------------------------------------------------------------- generators

def test_arc_and_circle_points():
    arc = arc_points([1.0, 2.0], 0.5, 0.0, math.pi / 2, 3)
    assert_allclose(arc, [[1.5, 2.0], [1.0 + 0.5 / math.sqrt(2), 2.0 + 0.5 / math.sqrt(2)],
                          [1.0, 2.5]], atol=1e-15)
    circle = circle_points([0.0, 0.0], 2e-3, 8)
    assert circle.shape == (9, 2)
    assert np.all(circle[0] == circle[-1])
    assert_allclose(np.linalg.norm(circle, axis=1), 2e-3)


@pytest.mark.parametrize('args, match', [
    (([0.0, 0.0], 0.0, 0.0, 1.0, 3), 'radius must be > 0'),
    (([0.0, 0.0], 1.0, 0.0, 1.0, 1), 'n must be an integer >= 2'),
    (([0.0], 1.0, 0.0, 1.0, 3), 'center must have 2 coordinates'),
    (([0.0, 0.0], 1.0, math.nan, 1.0, 3), 'start_angle must be finite'),
])
def test_arc_points_refuse_bad_input(args, match):
    with pytest.raises(PlanningError, match=match):
        arc_points(*args)


def test_circle_points_refuse_too_few_segments():
    with pytest.raises(PlanningError, match='n must be an integer >= 3'):
        circle_points([0.0, 0.0], 1.0, 2)


def test_spliced_with_keep_after_drops_the_past_and_interpolates_the_rest_the_same():
    t = np.arange(0, 201) * 1e-3
    pos = (2e-5 * np.sin(2 * np.pi * t))[:, None]
    old = TimedProfile(t[:150], pos[:150])
    newer = TimedProfile(t[120:], pos[120:])
    whole = old.spliced(newer)
    short = old.spliced(newer, keep_after=0.1)
    assert short.times[0] < 0.1 and short.times.size < 105
    tt = np.linspace(0.1, 0.2, 777)
    assert_allclose(short.sample(tt)[0], whole.sample(tt)[0], rtol=0, atol=1e-18)
    assert old.spliced(newer, keep_after=-1.0).times.size == whole.times.size


def test_timed_profile_with_velocities_is_the_cubic_hermite_through_them():
    lim = [MoveLimits(1e-3, 1e-2, 1.0)]
    times, pos, vel = [0.0, 1.0, 2.0], [[0.0], [5e-4], [0.0]], [[0.0], [2e-4], [0.0]]
    prof = TimedProfile(times, pos, lim, velocities=vel)
    np.testing.assert_allclose(prof.sample(np.array(times))[0], [0.0, 5e-4, 0.0], atol=1e-18)
    h = 1e-6
    slope = (prof.sample(1.0 + h)[0] - prof.sample(1.0 - h)[0]) / (2 * h)
    np.testing.assert_allclose(slope, 2e-4, rtol=1e-4)
    # segment 0 of the Hermite cubic at its middle: (p0 + p1) / 2 + h (v0 - v1) / 8
    np.testing.assert_allclose(prof.sample(0.5)[0], 2.5e-4 + (0.0 - 2e-4) / 8, rtol=1e-12)


@pytest.mark.parametrize('vel, reason', [
    ([[0.0], [math.nan]], 'velocity of point 1 on axis 0 must be finite'),
    ([[0.0], [2e-3]], 'exceeds max_velocity'),
    ([[0.0]], 'velocities must have the shape'),
])
def test_timed_profile_refuses_bad_velocities(vel, reason):
    with pytest.raises(PlanningError, match=reason):
        TimedProfile([0.0, 1.0], [[0.0], [1e-4]], [MoveLimits(1e-3, 1e-2, 1.0)],
                     velocities=vel)
