"""Stage plans (approach, dwell, profile on absolute time), chunks, eq. 11 accumulator."""
import math

import numpy as np
from piezoworm_ros.core.control.metrics import rms, tracking_error
from piezoworm_ros.core.planning.planner import MoveLimits, PlanningError, TimedProfile
from piezoworm_ros.core.planning.stage_plan import (plan_stage_move, plan_stage_profile,
                                                    TrackingAccumulator)
import pytest

pytestmark = pytest.mark.unit

LIM = [MoveLimits(1e-3, 1e-2, 1.0), MoveLimits(1e-3, 1e-2, 1.0)]


def test_move_starts_and_arrives_together_at_the_target():
    plan = plan_stage_move([0.0, 0.0], [1e-4, -2e-4], LIM, start_time=100.0)
    assert plan.track_start is None
    assert plan.start_time == 100.0
    np.testing.assert_allclose(plan.sample(plan.start_time - 1.0), [0.0, 0.0])
    np.testing.assert_allclose(plan.sample(plan.end_time), [1e-4, -2e-4], atol=1e-15)
    assert plan.progress(plan.end_time) == 1.0


def test_move_refuses_targets_outside_travel_or_not_finite():
    with pytest.raises(PlanningError, match='target of y 0.03 m is outside travel'):
        plan_stage_move([0, 0], [0, 0.03], LIM, 0.0, travel=[(-0.025, 0.025)] * 2,
                        axis_names=['x', 'y'])
    with pytest.raises(PlanningError, match='finite'):
        plan_stage_move([0, 0], [math.nan, 0], LIM, 0.0)


def test_profile_after_an_approach_and_dwell_and_grid_aligned_chunks():
    prof = TimedProfile([0.0, 0.5, 1.0], [[1e-5, 0.0], [2e-5, 1e-5], [1e-5, 0.0]], LIM)
    plan = plan_stage_profile([0.0, 0.0], prof, LIM, start_time=10.0, dwell=0.2,
                              point_period=1e-3)
    assert plan.track_start == pytest.approx(plan.approach.end_time + 0.2)
    assert plan.track_end == pytest.approx(plan.track_start + 1.0)
    np.testing.assert_allclose(plan.sample(plan.track_start), [1e-5, 0.0], atol=1e-15)
    np.testing.assert_allclose(plan.sample(plan.track_start + 0.5), [2e-5, 1e-5], atol=1e-15)
    # chunks join on shared grid points and cover the plan to its end
    k = plan.first_index()
    times, pos, k_last = plan.chunk(k, plan.start_time + 0.3)
    assert times[0] <= plan.start_time and pos.shape == (2, times.size)
    t2, _, k2 = plan.chunk(k_last, plan.end_time + 5.0)
    assert t2[0] == pytest.approx(times[-1])
    assert k2 == plan.last_index() and t2[-1] >= plan.end_time - 1e-12
    both = np.concatenate([times, t2])
    assert np.any(np.isclose(both, plan.track_start, atol=1e-9, rtol=0))  # on the grid


def test_profile_from_its_first_point_has_no_approach():
    prof = TimedProfile([0.0, 1.0], [[0.0, 0.0], [1e-6, 1e-6]], LIM)
    plan = plan_stage_profile([0.0, 0.0], prof, LIM, start_time=5.0, dwell=0.3)
    assert plan.track_start == 5.0


def _stream(t, e, phase):
    return [(ti + phase, ei) for ti, ei in zip(t, e)]


def test_accumulator_matches_eq11_and_is_independent_of_arrival_order():
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 1.0, 0.005)
    ex, ey = rng.normal(0, 1e-8, t.size), rng.normal(0, 2e-8, t.size)
    acc = TrackingAccumulator(2, 0.1, 0.9, tolerance=0.004, keep=True)
    xs, ys = _stream(t, ex, 0.0), _stream(t, ey, 0.001)
    for (tx, vx), (ty, vy) in zip(xs, ys):  # y arrives late, interleaved
        acc.add(0, tx, vx)
        acc.add(1, ty, vy)
    acc.finish()
    inside = (t >= 0.1) & (t <= 0.9)
    expected = tracking_error(ex[inside], ey[inside])
    assert acc.count == inside.sum()
    assert acc.rms == pytest.approx(rms(expected))
    assert acc.max_error == pytest.approx(expected.max())
    assert acc.unpaired == 0


def test_accumulator_drops_samples_without_a_partner_in_tolerance():
    acc = TrackingAccumulator(2, 0.0, 1.0, tolerance=0.002)
    for k in range(10):
        acc.add(0, 0.1 * k, 1e-9)
    acc.add(1, 0.0, 1e-9)
    acc.add(1, 0.9, 1e-9)
    acc.finish()
    assert acc.count == 2 and acc.unpaired == 8
    assert acc.rms == pytest.approx(math.sqrt(2) * 1e-9)


@pytest.mark.parametrize('start', [[0.0, 0.0], [5e-6, -5e-6]])
def test_profile_scheduled_at_a_time_starts_there_after_its_approach(start):
    prof = TimedProfile([0.0, 1.0], [[0.0, 0.0], [1e-6, 1e-6]], LIM)
    plan = plan_stage_profile(start, prof, LIM, start_time=100.0, dwell=0.2,
                              profile_origin=102.0)
    assert plan.track_start == 102.0 and plan.track_end == 103.0
    assert plan.approach.end_time <= 102.0
    np.testing.assert_allclose(plan.sample(102.0), [0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(plan.sample(plan.start_time - 1e-3), start, atol=1e-15)
    # the grid has a point exactly at the scheduled start
    times, _, _ = plan.chunk(plan.grid_index(102.0), 102.01)
    assert times[0] == 102.0


def test_profile_scheduled_too_soon_for_its_approach_is_refused():
    prof = TimedProfile([0.0, 1.0], [[1e-3, 0.0], [1e-3, 1e-6]], LIM)
    with pytest.raises(PlanningError, match='cannot be reached before'):
        plan_stage_profile([0.0, 0.0], prof, LIM, start_time=100.0, profile_origin=100.5)
