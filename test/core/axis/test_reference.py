"""The reference an axis follows: moves, setpoints, streamed trajectories and their splicing."""
from hypothesis import given, settings
from hypothesis import strategies as st
import numpy as np
from piezoworm_ros.core.axis.interface import MODE_HOLDING, MODE_MOVING, MODE_TRACKING
from piezoworm_ros.core.axis.limits import LoopLimits
from piezoworm_ros.core.axis.reference import (HOLD, ReferenceGenerator,
                                               streamed_trajectory, TRAJECTORY)
from piezoworm_ros.core.planning.planner import check_not_ended, PlanningError, TimedProfile
import pytest

pytestmark = pytest.mark.unit

SAMPLE = 1e-4


def ramp_chunk(start, end, at_start, speed=10e-6, spacing=1e-3):
    """Return a streamed chunk at ``speed`` (m/s), points every ``spacing`` s, as the stage's."""
    times = np.arange(start, end + spacing / 2, spacing)
    return TimedProfile(times, (at_start + speed * (times - start)).reshape(-1, 1))


def test_chains_a_stop_before_a_new_move():
    limits = LoopLimits()
    gen = ReferenceGenerator(0.0, limits, SAMPLE)
    gen.move(0.0, 5e-3, limits.move_limits())
    assert gen.mode == MODE_MOVING
    gen.sample(np.arange(0, 5000) * SAMPLE)           # moving at 0.5 s
    p, v, _ = gen.state_at(0.5)
    assert v > 0
    gen.move(0.5, 0.0, limits.move_limits())        # reverse: stop first, then back
    t = 0.5 + np.arange(0, 40000) * SAMPLE
    ref = np.array(gen.sample(t))
    vel = np.diff(ref) / SAMPLE
    assert np.max(np.abs(vel)) <= limits.max_velocity * 1.001
    assert ref[-1] == 0.0
    assert gen.kind == HOLD and gen.mode == MODE_HOLDING    # held where the move ended


@pytest.mark.parametrize('other_plan, refused', [(False, False), (True, True)])
def test_a_late_chunk_into_a_playing_trajectory_joins_only_if_it_agrees_now(
        other_plan, refused):
    """
    A chunk whose first point is past, spliced into the trajectory in progress, must agree.

    A late chunk of the same plan changes nothing now; one of another plan would step the
    reference at once by what the two differ on (here 5 um: the supervisor switches the
    clamps hard, and the axis can fault), so it is refused as a join from a hold is.
    """
    gen = ReferenceGenerator(0.0, LoopLimits(), SAMPLE)
    gen.add_trajectory(0.0, ramp_chunk(0.0, 1.0, 0.0), 1e-6)
    gen.sample(np.arange(0, 5000) * SAMPLE)                    # now 0.5 s: at 5 um
    offset = 5e-6 if other_plan else 0.0
    late = ramp_chunk(0.4, 2.0, 4e-6 + offset)               # its first point 0.1 s ago
    if refused:
        with pytest.raises(PlanningError, match=r'5e-06 m away .*arrived 0\.1 s after'):
            gen.add_trajectory(0.5, late, 1e-6)
    else:
        gen.add_trajectory(0.5, late, 1e-6)
    # either way no step of the reference now, and the plan that plays is the right one
    np.testing.assert_allclose(gen.sample(np.array([0.5, 0.9])), [5e-6, 9e-6], atol=1e-12)
    assert gen.trajectory.end_time == pytest.approx(1.0 if refused else 2.0)


def test_a_future_trajectory_waits_and_takes_over_at_its_first_point_within_a_batch():
    gen = ReferenceGenerator(2e-6, LoopLimits(), SAMPLE)
    chunk = ramp_chunk(0.0105, 0.1, 2e-6)
    gen.add_trajectory(0.0, chunk, 1e-6)
    assert gen.pending is not None and gen.kind == HOLD and gen.mode == MODE_TRACKING
    out = gen.sample(np.arange(100, 120) * SAMPLE)           # 10 ms to 11.9 ms
    assert out[:5] == [2e-6] * 5                              # the hold, up to 10.4 ms
    assert out[5] == pytest.approx(2e-6, abs=1e-15) and np.all(np.diff(out[5:]) > 0.0)
    np.testing.assert_allclose(out[-5:], 2e-6 + 10e-6 * (np.arange(115, 120) * SAMPLE - 0.0105),
                               atol=1e-15)                    # on the chunk's ramp by then
    assert gen.kind == TRAJECTORY and gen.pending is None
    gen.sample(np.array([0.2]))                               # after its last point: dry
    assert gen.kind == HOLD and gen.hold_position == chunk.positions[-1, 0]


def test_a_setpoint_is_approached_within_the_limits_and_then_held():
    limits = LoopLimits()
    gen = ReferenceGenerator(0.0, limits, SAMPLE)
    gen.setpoint(0.0, 50e-6, limits.max_velocity)
    ref = np.array(gen.sample(np.arange(0, 3000) * SAMPLE))
    vel = np.diff(np.concatenate([[0.0], ref])) / SAMPLE
    assert np.max(np.abs(vel)) <= limits.max_velocity * (1 + 1e-9)
    # 20 ms up to speed (10 um), 30 ms at it, 20 ms down: not there before 70 ms
    arrival = int(np.argmax(ref == 50e-6)) * SAMPLE
    assert 0.069 <= arrival <= 0.08
    assert ref[-1] == 50e-6 and gen.kind == HOLD


def test_streamed_trajectories_are_checked_against_the_limits():
    limits = LoopLimits()
    profile = streamed_trajectory([0.0, 1.0], [0.0, 1e-3], limits, 'x')   # at the limit
    assert profile.end_time == 1.0
    with pytest.raises(PlanningError, match='max_velocity'):
        streamed_trajectory([0.0, 0.5], [0.0, 1e-3], limits, 'x')
    with pytest.raises(PlanningError):
        streamed_trajectory([0.0, 1.0], [0.0, 0.03], limits, 'x')          # beyond travel
    check_not_ended(1.0, 1.0)
    with pytest.raises(PlanningError, match='before now'):
        check_not_ended(1.0, 1.0001)


@pytest.mark.parametrize('plan', ['move', 'pending trajectory', 'hold'])
def test_sampling_no_time_changes_nothing(plan):
    # a splice at the first tick not yet sampled asks for no samples
    limits = LoopLimits()
    gen = ReferenceGenerator(1e-6, limits, SAMPLE)
    if plan == 'move':
        gen.move(0.0, 5e-3, limits.move_limits())
    elif plan == 'pending trajectory':
        gen.add_trajectory(0.0, ramp_chunk(0.01, 0.05, 1e-6), limits.join_tolerance)
    before = (gen.kind, gen.mode, gen.last)
    assert gen.sample(np.arange(0) * SAMPLE) == []
    assert (gen.kind, gen.mode, gen.last) == before


@settings(max_examples=60, deadline=None)
@given(points=st.integers(1, 40), seed=st.integers(0, 2**32 - 1),
       end_fraction=st.floats(0.0, 1.2))
def test_a_streamed_trajectory_samples_to_the_bit_as_its_profile(points, seed, end_fraction):
    """The loop's compiled sampling of a trajectory is TimedProfile.sample, to the bit."""
    rng = np.random.default_rng(seed)
    times = 0.25 + np.cumsum(rng.uniform(1e-4, 2e-3, points))
    positions = np.cumsum(rng.normal(0.0, 1e-7, points)) + 1e-3
    gen = ReferenceGenerator(float(positions[0]), LoopLimits(), SAMPLE)
    traj = TimedProfile(times, positions.reshape(-1, 1))
    gen.add_trajectory(float(times[0]), traj, 1e-6)
    end = float(times[0] + end_fraction * (times[-1] - times[0]))
    gen.stream_end = end
    t = np.arange(times[0] - 5e-4, times[-1] + 1e-3, SAMPLE)
    t = t[t >= times[0]]
    got = np.array(gen.sample(t))
    want = traj.sample(np.minimum(t, min(end, times[-1])))[0]
    np.testing.assert_array_equal(got, want)
