"""AxisLoop: the live loop in its thread (wall clock), moves, trajectories, stop, faults."""
import math
import time

import numpy as np
from piezoworm_ros.core.axis.loop import (AxisLoop, LoopLimits, MODE_DISABLED, MODE_FAULT,
                                          MODE_HOLDING, MODE_MOVING, MODE_TRACKING, MotionRefused,
                                          ReferenceGenerator)
from piezoworm_ros.core.backends.sim import SimulatedBackend
from piezoworm_ros.core.errors import ParameterError
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.core.planning.planner import PlanningError, TimedProfile
import pytest

pytestmark = pytest.mark.unit


def wait_for(pred, timeout=5.0, period=0.005):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(period)
    return pred()


@pytest.fixture
def loop():
    params = AxisParameters()
    backend = SimulatedBackend(params, seed=5)
    lp = AxisLoop(backend, params, LoopLimits(), name='x')
    lp.start(ros_time_at_start=1000.0)
    assert wait_for(lambda: lp.snapshot().time > 0.01, 60.0)   # first run compiles
    yield lp
    lp.stop()
    assert backend.lifecycle_state == 'inactive'


def test_limits_validate():
    with pytest.raises(ParameterError, match='travel_min'):
        LoopLimits(travel_min=1e-3, travel_max=-1e-3)
    with pytest.raises(ParameterError, match='max_velocity'):
        LoopLimits(max_velocity=-1.0)
    with pytest.raises(ParameterError, match='finite'):
        LoopLimits(following_error_limit=math.nan)


def test_starts_holding_and_keeps_the_rate(loop):
    snap = loop.snapshot()
    assert snap.mode == MODE_HOLDING and snap.enabled and not snap.fault
    assert loop.to_loop_time(1000.5) == pytest.approx(0.5)
    assert loop.to_loop_time(1000, 250_000_001) == 0.250000001
    assert loop.to_ros_time(0.25) == pytest.approx(1000.25)
    time.sleep(1.2)
    st = loop.stats()
    # Paced to the wall clock: every sample due is run, or counted as skipped when the
    # machine stalled the loop for more than max_lag (a loaded 2-core machine does).
    assert (st.samples + st.skipped_samples) / st.elapsed == pytest.approx(10_000.0, rel=0.02)
    assert st.achieved_rate > 5_000.0, st
    assert st.samples >= 6_000


def test_follows_a_move_and_settles(loop):
    ticket = loop.move_to(200e-6, tolerance=50e-9, settle_time=0.02)
    assert wait_for(lambda: loop.snapshot().mode == MODE_MOVING, 1.0)
    assert wait_for(lambda: loop.snapshot().move_settled, 5.0), loop.snapshot()
    snap = loop.snapshot()
    assert snap.move_id == ticket.move_id
    assert abs(snap.position - 200e-6) <= 50e-9
    assert snap.mode == MODE_HOLDING
    time.sleep(0.1)
    assert abs(loop.snapshot().position - 200e-6) <= 50e-9


def test_bad_moves_are_refused(loop):
    with pytest.raises(ParameterError, match='finite'):
        loop.move_to(math.inf)
    with pytest.raises(ParameterError, match='outside the travel'):
        loop.move_to(0.03)
    with pytest.raises(ParameterError, match='tolerance'):
        loop.move_to(1e-6, tolerance=-1.0)
    with pytest.raises(ParameterError, match='max_velocity'):
        loop.move_to(1e-6, max_velocity=-1.0)
    assert loop.snapshot().mode == MODE_HOLDING


def test_trajectory_splices_and_holds_when_dry(loop):
    t = loop.now() + 0.05
    times = t + np.linspace(0.0, 0.2, 21)
    loop.send_trajectory(times, np.linspace(0.0, 50e-6, 21))
    assert wait_for(lambda: loop.snapshot().mode == MODE_TRACKING, 0.5)
    # newer chunk from t + 0.1 on: goes back to 0 instead of on to 50 um
    times2 = t + 0.1 + np.linspace(0.0, 0.2, 21)
    loop.send_trajectory(times2, np.linspace(25e-6, 0.0, 21))
    assert wait_for(lambda: loop.now() > t + 0.35, 2.0)
    assert wait_for(lambda: loop.snapshot().mode == MODE_HOLDING, 1.0)
    snap = loop.snapshot()
    assert snap.setpoint == 0.0                       # the last point is held
    assert abs(snap.position) < 1e-7


def test_trajectory_refusals(loop):
    with pytest.raises(PlanningError):
        loop.send_trajectory([1.0, 0.5], [0.0, 0.0])      # not increasing
    with pytest.raises(PlanningError):
        loop.send_trajectory([], [])                      # empty
    with pytest.raises(PlanningError, match='away from the reference'):
        t = loop.now() + 0.01
        loop.send_trajectory([t, t + 1.0], [1e-3, 1e-3])  # jump
    with pytest.raises(PlanningError, match='before now'):
        loop.send_trajectory([0.0, 0.001], [0.0, 0.0])


def test_a_trajectory_that_arrives_late_joins_only_within_join_tolerance(loop):
    time.sleep(0.2)
    here = loop.snapshot().setpoint
    t = loop.now()
    # started 0.1 s ago at the hold, half-way (20 um) by now: too far on to join
    with pytest.raises(PlanningError, match=r'arrived 0\.\d+ s after its first point'):
        loop.send_trajectory([t - 0.1, t + 0.1], [here, here + 40e-6])
    assert loop.snapshot().mode == MODE_HOLDING
    # 0.02 s late on a slow one: nanometres on, joined
    t = loop.now()
    loop.send_trajectory([t - 0.02, t + 2.0], [here, here + 10e-6])
    assert wait_for(lambda: loop.snapshot().mode == MODE_TRACKING, 1.0)


def ramp_chunk(start, end, at_start, speed=10e-6, spacing=1e-3):
    """Return a streamed chunk at ``speed`` (m/s), points every ``spacing`` s, as the stage's."""
    times = np.arange(start, end + spacing / 2, spacing)
    return TimedProfile(times, (at_start + speed * (times - start)).reshape(-1, 1))


@pytest.mark.parametrize('other_plan, refused', [(False, False), (True, True)])
def test_a_late_chunk_into_a_playing_trajectory_joins_only_if_it_agrees_now(
        other_plan, refused):
    """
    A chunk whose first point is past, spliced into the trajectory in progress, must agree.

    A late chunk of the same plan changes nothing now; one of another plan would step the
    reference at once by what the two differ on (here 5 um: the supervisor switches the
    clamps hard, and the axis can fault), so it is refused as a join from a hold is.
    """
    gen = ReferenceGenerator(0.0, LoopLimits(), 1e-4)
    gen.add_trajectory(0.0, ramp_chunk(0.0, 1.0, 0.0), 1e-6)
    gen.sample(np.arange(0, 5000) * 1e-4)                    # now 0.5 s: at 5 um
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


def test_setpoint_is_rate_limited(loop):
    loop.set_setpoint(100e-6)
    time.sleep(0.02)
    snap = loop.snapshot()
    assert snap.mode == MODE_TRACKING
    assert 0.0 < snap.setpoint < 100e-6          # not there at once
    assert wait_for(lambda: loop.snapshot().mode == MODE_HOLDING, 2.0)
    assert loop.snapshot().setpoint == 100e-6


def test_stop_is_controlled(loop):
    loop.move_to(5e-3)
    time.sleep(0.5)
    moving = loop.snapshot()
    assert moving.mode == MODE_MOVING and moving.velocity > 1e-4
    loop.stop_motion()
    assert wait_for(lambda: loop.snapshot().mode == MODE_HOLDING, 1.0)
    stopped = loop.snapshot()
    assert stopped.setpoint < 1e-3 and stopped.move_id == 0
    time.sleep(0.1)
    assert abs(loop.snapshot().position - stopped.setpoint) < 1e-6


def test_fault_freezes_with_clamp_at_zero_and_reset(loop):
    loop.backend.set_load_force(15.0)   # more than the clamps can hold
    assert wait_for(lambda: loop.snapshot().mode == MODE_FAULT, 1.0)
    snap = loop.snapshot()
    assert snap.clamp_signal == 0.0
    assert 'following error' in snap.fault or 'stall' in snap.fault
    frozen = snap.extender_signal
    time.sleep(0.05)
    assert loop.snapshot().extender_signal == frozen
    with pytest.raises(MotionRefused, match='fault'):
        loop.move_to(0.0)
    with pytest.raises(MotionRefused, match='fault'):
        loop.set_setpoint(0.0)
    loop.backend.set_load_force(0.0)
    assert wait_for(lambda: abs(loop.snapshot().velocity) < 1e-6, 3.0)
    msg = loop.reset_fault()
    assert 'fault reset' in msg
    time.sleep(0.1)
    snap = loop.snapshot()
    assert snap.mode == MODE_HOLDING and not snap.fault
    assert abs(snap.error) < 1e-6


def test_backend_error_faults_and_needs_recovery(loop):
    loop.backend.inject_error('link lost')
    assert wait_for(lambda: loop.snapshot().mode == MODE_FAULT, 1.0)
    assert 'link lost' in loop.snapshot().fault
    loop.backend.clear_error()
    loop.reset_fault()
    assert wait_for(lambda: loop.snapshot().mode == MODE_HOLDING, 1.0)


def test_disable_freezes_and_enable_holds(loop):
    loop.set_enabled(False)
    assert wait_for(lambda: loop.snapshot().mode == MODE_DISABLED, 1.0)
    assert loop.snapshot().clamp_signal == 0.0
    with pytest.raises(MotionRefused, match='disabled'):
        loop.move_to(1e-6)
    loop.set_enabled(True)
    assert wait_for(lambda: loop.snapshot().mode == MODE_HOLDING, 1.0)


def test_reference_generator_chains_a_stop_before_a_new_move():
    limits = LoopLimits()
    gen = ReferenceGenerator(0.0, limits, 1e-4)
    gen.move(0.0, 5e-3, limits.move_limits())
    gen.sample(np.arange(0, 5000) * 1e-4)           # moving at 0.5 s
    p, v, _ = gen.state_at(0.5)
    assert v > 0
    gen.move(0.5, 0.0, limits.move_limits())        # reverse: stop first, then back
    t = 0.5 + np.arange(0, 40000) * 1e-4
    ref = np.array(gen.sample(t))
    vel = np.diff(ref) / 1e-4
    assert np.max(np.abs(vel)) <= limits.max_velocity * 1.001
    assert ref[-1] == 0.0
    assert isinstance(TimedProfile([0.0], [[0.0]]), TimedProfile)


def test_stall_is_detected_when_the_following_error_limit_is_out_of_reach():
    params = AxisParameters()
    backend = SimulatedBackend(params, seed=2)
    limits = LoopLimits(following_error_limit=1.0, stall_time=0.02)   # never reached
    lp = AxisLoop(backend, params, limits, name='s')
    lp.start()
    try:
        assert wait_for(lambda: lp.snapshot().time > 0.01, 60.0)
        backend.set_load_force(12.0)        # the clamps hold about 9.6 N: the slide slides
        assert wait_for(lambda: lp.snapshot().mode == MODE_FAULT, 2.0), lp.snapshot()
        snap = lp.snapshot()
        assert snap.fault.startswith('stall'), snap.fault
        assert snap.clamp_signal == 0.0
    finally:
        lp.stop()


def test_ros_clock_is_read_when_the_loop_clock_starts():
    """A clock passed to start() is read after warm-up and activation, not before."""
    params = AxisParameters()
    backend = SimulatedBackend(params, seed=5)
    lp = AxisLoop(backend, params, LoopLimits(), name='x')
    reads = []

    def ros_clock():
        reads.append(backend.lifecycle_state)
        return 500.0

    lp.start(ros_time_at_start=ros_clock)
    try:
        assert reads == ['active']
        assert lp.to_ros_time(0.0) == pytest.approx(500.0)
        assert lp.ros_time_at_start == pytest.approx(500.0)
    finally:
        lp.stop()


class TickingBackend(SimulatedBackend):
    """The simulation as a clocked device whose ticks start at 42 s (10 kHz)."""

    clocked = True

    def __init__(self, params, first_tick=420_000):
        super().__init__(params, seed=5)
        self.tick = None if first_tick is None else first_tick - 1

    def _read(self, t):
        if self.tick is not None:
            self.tick += 1
        return super()._read(t)

    @property
    def device_time(self):
        return None if self.tick is None else self.tick / 10_000.0


def test_a_device_clock_maps_loop_time_zero_to_the_first_samples_tick():
    """On the device's clock (use_sim_time on an emulator's /clock) the first tick is time 0."""
    params = AxisParameters()
    backend = TickingBackend(params)
    lp = AxisLoop(backend, params, LoopLimits(), name='x')
    lp.start(ros_time_at_start=lambda: backend.device_time)
    try:
        assert lp.ros_time_at_start == 42.0
        assert lp.samples.time_ns(0) == 42_000_000_000
        assert not lp.snapshot().fault
    finally:
        lp.stop()


def test_a_device_clock_without_a_time_faults_the_axis_with_the_reason():
    params = AxisParameters()
    backend = TickingBackend(params, first_tick=None)
    lp = AxisLoop(backend, params, LoopLimits(), name='x')
    lp.start(ros_time_at_start=lambda: backend.device_time)
    try:
        assert wait_for(lambda: lp.snapshot().mode == MODE_FAULT, 5.0)
        assert 'device clock gave none' in lp.snapshot().fault
    finally:
        lp.stop()


def _stallable_loop():
    """
    Start a loop on the wall clock plus ``offset[0]``: raising the offset stalls it.

    The loop has max_lag 1 s and ROS time 100 s at start; raising the offset stalls the
    loop by as much.
    """
    offset = [0.0]

    def clock():
        return time.monotonic() + offset[0]

    params = AxisParameters()
    lp = AxisLoop(SimulatedBackend(params, seed=5), params, LoopLimits(), clock=clock,
                  max_lag=1.0, name='x')
    lp.start(ros_time_at_start=100.0)
    return lp, offset


@pytest.mark.parametrize('stall, skipped', [(0.5, 0.0), (3.0, 2.0)])
def test_a_stalled_loop_catches_up_to_max_lag_and_pauses_beyond(stall, skipped):
    """A backlog up to max_lag (1 s) is run faster than real time; beyond, time pauses."""
    lp, offset = _stallable_loop()
    try:
        assert wait_for(lambda: lp.snapshot().time > 0.01, 60.0)
        offset[0] += stall
        assert wait_for(lambda: lp.stats().samples / 10_000.0 > lp.now() - 0.05, 5.0)
        lp.stop()   # the figures below must come from one moment of the loop
        st = lp.stats()
        assert st.skipped_samples / 10_000.0 == pytest.approx(skipped, abs=0.01)
        # the ROS mapping moves by the pause: the loop's time stays on ROS time otherwise
        assert lp.to_ros_time(0.0) == pytest.approx(100.0 + skipped, abs=0.01)
        assert lp.snapshot().mode == MODE_HOLDING and not lp.snapshot().fault
    finally:
        lp.stop()


def test_stamps_map_to_loop_time_without_rounding_to_a_large_float():
    """Stamps near 1.8e9 s, passed as (sec, nanosec), keep their spacing exactly."""
    params = AxisParameters()
    lp = AxisLoop(SimulatedBackend(params), params, LoopLimits(), name='x')
    lp.start(ros_time_at_start=1_797_277_328.123456)
    try:
        a = lp.to_loop_time(1_797_277_330, 999_999_000)
        b = lp.to_loop_time(1_797_277_331, 0)
        assert b - a == pytest.approx(1e-6, abs=1e-13)
        # the same through one float of the whole stamp is off by a good part of 0.24 us
        naive = (1_797_277_331.0 - lp.ros_time_at_start) - (1_797_277_330.999999
                                                            - lp.ros_time_at_start)
        assert abs(naive - 1e-6) > 1e-8
    finally:
        lp.stop()


def test_the_sample_stream_holds_every_sample_and_marks_a_pause_as_a_gap():
    """Every sample run is in ``samples``, numbered on the ROS time grid; a pause jumps."""
    lp, offset = _stallable_loop()
    try:
        assert wait_for(lambda: lp.snapshot().time > 0.01, 60.0)
        before = lp.samples.end_index
        offset[0] += 3.0                     # a 3 s stall: 2 s of it are not simulated
        assert wait_for(lambda: lp.stats().samples / 10_000.0 > lp.now() - 0.05, 5.0)
        lp.stop()   # the figures below must come from one moment of the loop
        st = lp.stats()
        snap = lp.snapshot()
        ring = lp.samples
        # the loop ran samples 0..samples-1; the stream numbers them with the skip added
        assert ring.end_index == snap.index + 1
        assert ring.written == snap.index + 1 - st.skipped_samples
        assert lp.time_ns(snap.index) == pytest.approx(lp.to_ros_time(snap.time) * 1e9,
                                                       abs=1e3)
        since, seen, gaps = before, 0, 0
        while True:
            block = ring.read_since(since)
            if not len(block):
                break
            seen += len(block)
            gaps += block.gap
            since = block.first_index + len(block)
        assert since == ring.end_index
        assert gaps == st.skipped_samples > 0   # the pause is a gap, of its exact size
        assert seen == min(ring.end_index - before - gaps, ring.capacity)
        assert block.position.size == 0
        last = ring.read_since(snap.index)
        assert last.position[0] == snap.position and last.setpoint[0] == snap.setpoint
    finally:
        lp.stop()
