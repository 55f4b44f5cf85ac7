"""
AxisLoop on the simulated backend: moves, trajectories, stop, faults and its time base.

Stepped on the loop's own sample time (:meth:`AxisLoop.step`): no thread, no wall clock.
Only the two tests at the end run the real loop thread, for the pacing itself.
"""
import math
import threading
import time

import numpy as np
from numpy.testing import assert_allclose
from piezoworm_ros.core.axis.interface import (MODE_DISABLED, MODE_FAULT, MODE_HOLDING,
                                               MODE_MOVING, MODE_TRACKING)
from piezoworm_ros.core.axis.limits import LoopLimits
from piezoworm_ros.core.axis.loop import AxisLoop, MAX_CHUNK, REST_AFTER
from piezoworm_ros.core.axis.supervisor import MotionRefused
from piezoworm_ros.core.backends.sim import SimulatedBackend
from piezoworm_ros.core.errors import BackendError, ParameterError
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.core.planning.planner import PlanningError
import pytest

pytestmark = pytest.mark.unit

RATE = 10_000.0          # Hz, the default sample rate
SAMPLE = 1.0 / RATE


def run(loop, seconds):
    """Step the loop by ``seconds`` of samples; return the last snapshot."""
    return loop.step(int(round(seconds * RATE)))


def run_until(loop, done, seconds):
    """Step 2 ms batches until ``done(snapshot)``, for at most ``seconds`` of loop time."""
    for _ in range(int(round(seconds / 2e-3))):
        if done(loop.step(20)):
            return True
    return False


def loop_now(loop):
    """Return the loop time at which a command given now applies (the next sample's)."""
    return loop.snapshot().time + SAMPLE


def make_loop(limits=None, seed=5, backend=None, ros_time_at_start=1000.0, **kwargs):
    params = AxisParameters()
    backend = backend or SimulatedBackend(params, seed=seed)
    loop = AxisLoop(backend, params, limits or LoopLimits(), name='x', **kwargs)
    loop.step(100, ros_time_at_start=ros_time_at_start)
    return loop


@pytest.fixture
def loop():
    return make_loop()


def loop_on_made_up_time(**kwargs):
    """Return a loop whose clock moves only by its own sleeps, and that clock ([s])."""
    clock = [0.0]

    def sleep(seconds):
        clock[0] += seconds

    params = AxisParameters()
    lp = AxisLoop(SimulatedBackend(params, seed=5), params, LoopLimits(), name='x',
                  clock=lambda: clock[0], sleep=sleep, **kwargs)
    return lp, clock


def run_on_made_up_time(lp, on_batch, event, what):
    """Run ``lp`` (made-up time) with ``on_batch`` after each batch until ``event``; stop it."""
    lp.on_batch = on_batch
    lp.start(ros_time_at_start=100.0)
    assert event.wait(60.0), f'the loop did not {what}'
    lp.stop(timeout=10.0)


def test_limits_validate():
    with pytest.raises(ParameterError, match='travel_min'):
        LoopLimits(travel_min=1e-3, travel_max=-1e-3)
    with pytest.raises(ParameterError, match='max_velocity'):
        LoopLimits(max_velocity=-1.0)
    with pytest.raises(ParameterError, match='finite'):
        LoopLimits(following_error_limit=math.nan)


def test_starts_holding_and_maps_its_time_to_ros_time(loop):
    snap = loop.snapshot()
    assert snap.mode == MODE_HOLDING and snap.enabled and not snap.fault
    assert loop.backend.lifecycle_state == 'active' and not loop.running
    assert loop.to_loop_time(1000.5) == pytest.approx(0.5)
    assert loop.to_loop_time(1000, 250_000_001) == 0.250000001
    assert loop.to_ros_time(0.25) == pytest.approx(1000.25)
    assert snap.index == 99 and snap.time == pytest.approx(99 * SAMPLE)
    assert loop.time_ns(snap.index) == 1000_000_000_000 + 9_900_000


def test_follows_a_move_and_settles(loop):
    ticket = loop.move_to(200e-6, tolerance=50e-9, settle_time=0.02)
    assert loop.step(20).mode == MODE_MOVING
    assert run_until(loop, lambda s: s.move_settled, 5.0), loop.snapshot()
    snap = loop.snapshot()
    assert snap.move_id == ticket.move_id
    assert abs(snap.position - 200e-6) <= 50e-9
    assert snap.mode == MODE_HOLDING
    assert abs(run(loop, 0.1).position - 200e-6) <= 50e-9


def test_bad_moves_are_refused(loop):
    with pytest.raises(ParameterError, match='finite'):
        loop.move_to(math.inf)
    with pytest.raises(ParameterError, match='outside the travel'):
        loop.move_to(0.03)
    with pytest.raises(ParameterError, match='tolerance'):
        loop.move_to(1e-6, tolerance=-1.0)
    with pytest.raises(ParameterError, match='max_velocity'):
        loop.move_to(1e-6, max_velocity=-1.0)
    with pytest.raises(ParameterError, match='exceeds the axis limit'):
        loop.move_to(1e-6, max_velocity=2e-3)
    assert loop.step(20).mode == MODE_HOLDING


def test_trajectory_splices_and_holds_when_dry(loop):
    t = loop_now(loop) + 0.05
    times = t + np.linspace(0.0, 0.2, 21)
    loop.send_trajectory(times, np.linspace(0.0, 50e-6, 21))
    assert loop.step(20).mode == MODE_TRACKING        # waiting for its first point
    # newer chunk from t + 0.1 on: goes back to 0 instead of on to 50 um
    times2 = t + 0.1 + np.linspace(0.0, 0.2, 21)
    loop.send_trajectory(times2, np.linspace(25e-6, 0.0, 21))
    peak = max(loop.step(20).setpoint for _ in range(int(0.35 / 2e-3)))
    assert peak == pytest.approx(25e-6, abs=30e-9)     # never on to the old chunk's 50 um
    assert run_until(loop, lambda s: s.mode == MODE_HOLDING, 1.0)
    snap = loop.snapshot()
    assert snap.setpoint == 0.0                       # the last point is held
    assert abs(snap.position) < 1e-7


def test_trajectory_refusals(loop):
    with pytest.raises(PlanningError):
        loop.send_trajectory([1.0, 0.5], [0.0, 0.0])      # not increasing
    with pytest.raises(PlanningError):
        loop.send_trajectory([], [])                      # empty
    with pytest.raises(PlanningError, match='away from the reference'):
        t = loop_now(loop) + 0.01
        loop.send_trajectory([t, t + 1.0], [1e-3, 1e-3])  # jump
    with pytest.raises(PlanningError, match='before now'):
        loop.send_trajectory([0.0, 0.001], [0.0, 0.0])
    assert loop.step(20).mode == MODE_HOLDING


def test_a_trajectory_that_arrives_late_joins_only_within_join_tolerance(loop):
    run(loop, 0.2)
    here = loop.snapshot().setpoint
    t = loop_now(loop)
    # started 0.1 s ago at the hold, half-way (20 um) by now: too far on to join
    with pytest.raises(PlanningError, match=r'arrived 0\.\d+ s after its first point'):
        loop.send_trajectory([t - 0.1, t + 0.1], [here, here + 40e-6])
    assert loop.step(20).mode == MODE_HOLDING
    # 0.02 s late on a slow one: nanometres on, joined
    t = loop_now(loop)
    loop.send_trajectory([t - 0.02, t + 2.0], [here, here + 10e-6])
    assert loop.step(20).mode == MODE_TRACKING


def test_setpoint_is_rate_limited(loop):
    loop.set_setpoint(100e-6)
    snap = run(loop, 0.02)
    assert snap.mode == MODE_TRACKING
    assert 0.0 < snap.setpoint < 100e-6          # not there at once
    assert run_until(loop, lambda s: s.mode == MODE_HOLDING, 2.0)
    assert loop.snapshot().setpoint == 100e-6


def test_stop_is_controlled(loop):
    loop.move_to(5e-3)
    moving = run(loop, 0.5)
    assert moving.mode == MODE_MOVING and moving.velocity > 1e-4
    first = loop.stop_motion()
    assert loop.step(1).index == first            # the first sample run under the stop
    assert run_until(loop, lambda s: s.mode == MODE_HOLDING, 1.0)
    stopped = loop.snapshot()
    assert stopped.setpoint < 1e-3 and stopped.move_id == 0
    assert abs(run(loop, 0.1).position - stopped.setpoint) < 1e-6


def test_fault_freezes_with_clamp_at_zero_and_reset(loop):
    loop.backend.set_load_force(15.0)   # more than the clamps can hold
    assert run_until(loop, lambda s: s.mode == MODE_FAULT, 1.0)
    snap = loop.snapshot()
    assert snap.clamp_signal == 0.0
    assert 'following error' in snap.fault or 'stall' in snap.fault
    frozen = snap.extender_signal
    assert run(loop, 0.05).extender_signal == frozen
    with pytest.raises(MotionRefused, match='fault'):
        loop.move_to(0.0)
    with pytest.raises(MotionRefused, match='fault'):
        loop.set_setpoint(0.0)
    loop.backend.set_load_force(0.0)
    assert run_until(loop, lambda s: abs(s.velocity) < 1e-6, 3.0)
    msg = loop.reset_fault()
    assert 'fault reset' in msg
    snap = run(loop, 0.1)
    assert snap.mode == MODE_HOLDING and not snap.fault
    assert abs(snap.error) < 1e-6
    assert loop.reset_fault() == 'no fault to reset'


def test_backend_error_faults_and_needs_recovery(loop):
    loop.backend.inject_error('link lost')
    assert loop.step(20).mode == MODE_FAULT
    assert 'link lost' in loop.snapshot().fault
    loop.backend.clear_error()
    loop.reset_fault()
    assert loop.step(20).mode == MODE_HOLDING


def test_an_outside_fault_freezes_the_axis_with_its_reason(loop):
    loop.trigger_fault('watchdog')
    snap = loop.step(20)
    assert snap.mode == MODE_FAULT and snap.fault == 'watchdog' and snap.clamp_signal == 0.0


def test_disable_freezes_and_enable_holds(loop):
    loop.set_enabled(False)
    assert loop.step(20).mode == MODE_DISABLED
    assert loop.snapshot().clamp_signal == 0.0
    with pytest.raises(MotionRefused, match='disabled'):
        loop.move_to(1e-6)
    loop.set_enabled(True)
    assert loop.step(20).mode == MODE_HOLDING


def test_stall_is_detected_when_the_following_error_limit_is_out_of_reach():
    limits = LoopLimits(following_error_limit=1.0, stall_time=0.02)   # never reached
    lp = make_loop(limits, seed=2)
    lp.backend.set_load_force(12.0)     # the clamps hold about 9.6 N: the slide slides
    assert run_until(lp, lambda s: s.mode == MODE_FAULT, 2.0), lp.snapshot()
    snap = lp.snapshot()
    assert snap.fault.startswith('stall'), snap.fault
    assert snap.clamp_signal == 0.0


def test_new_limits_and_controller_parameters_apply_without_a_jump(loop):
    loop.set_limits(LoopLimits(max_velocity=5e-4))
    with pytest.raises(ParameterError, match='exceeds the axis limit'):
        loop.move_to(1e-6, max_velocity=8e-4)
    before = loop.step(20)
    loop.set_controller_parameters(AxisParameters())
    after = loop.step(20)
    assert abs(after.extender_signal - before.extender_signal) < 0.05
    ticket = loop.move_to(100e-6)
    assert ticket.end_time - ticket.start_time >= 100e-6 / 5e-4   # at the new speed


def test_ros_clock_is_read_when_the_loop_clock_starts():
    """A clock passed as the ROS time at start is read after activation, not before."""
    params = AxisParameters()
    backend = SimulatedBackend(params, seed=5)
    lp = AxisLoop(backend, params, LoopLimits(), name='x')
    reads = []

    def ros_clock():
        reads.append(backend.lifecycle_state)
        return 500.0

    lp.step(20, ros_time_at_start=ros_clock)
    assert reads == ['active']
    assert lp.to_ros_time(0.0) == pytest.approx(500.0)
    assert lp.ros_time_at_start == pytest.approx(500.0)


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
    backend = TickingBackend(AxisParameters())
    lp = make_loop(backend=backend, ros_time_at_start=lambda: backend.device_time)
    assert lp.ros_time_at_start == 42.0
    assert lp.samples.time_ns(0) == 42_000_000_000
    assert not lp.snapshot().fault


def test_a_device_clock_without_a_time_faults_the_axis_with_the_reason():
    backend = TickingBackend(AxisParameters(), first_tick=None)
    lp = make_loop(backend=backend, ros_time_at_start=lambda: backend.device_time)
    assert lp.snapshot().mode == MODE_FAULT
    assert 'device clock gave none' in lp.snapshot().fault


def test_a_restart_continues_the_stream_with_the_time_stopped_as_a_gap(loop):
    loop.stop()
    assert loop.backend.lifecycle_state == 'inactive'
    end = loop.samples.end_index
    loop.step(20, ros_time_at_start=1001.0)     # 1 s after the first start
    block = loop.samples.read_since(end)
    assert block.first_index == 10_000 and block.gap == 10_000 - end
    assert loop.time_ns(block.first_index) == 1001_000_000_000


# ---------------------------------------------------------------- the real loop thread
# These two run the loop in its thread, for the pacing itself: the first on the wall clock,
# the second on a made-up clock that only the loop thread advances (its sleeps and a stall).


def test_real_thread_keeps_the_rate_on_the_wall_clock():
    params = AxisParameters()
    backend = SimulatedBackend(params, seed=5)
    lp = AxisLoop(backend, params, LoopLimits(), name='x')
    lp.start(ros_time_at_start=1000.0)
    try:
        time.sleep(1.2)
        st = lp.stats()
        assert lp.snapshot().running and lp.snapshot().mode == MODE_HOLDING
    finally:
        lp.stop()
    assert backend.lifecycle_state == 'inactive'
    # Paced to the wall clock: every sample due is run, or counted as skipped when the
    # machine stalled the loop for more than max_lag (a loaded 2-core machine does).
    assert (st.samples + st.skipped_samples) / st.elapsed == pytest.approx(RATE, rel=0.02)
    assert st.achieved_rate > 5_000.0, st
    assert st.samples >= 6_000


@pytest.mark.parametrize('stall, skipped', [(0.5, 0.0), (3.0, 2.0)])
def test_real_thread_catches_up_to_max_lag_pauses_beyond_and_the_stream_shows_the_gap(
        stall, skipped):
    """
    A backlog up to max_lag (1 s) is run faster than real time; beyond, time pauses.

    The made-up clock moves by the loop's own sleeps and by one stall in its 20th batch;
    the loop thread ends itself once it caught up, so every figure is of one moment.
    """
    lp, clock = loop_on_made_up_time(max_lag=1.0)
    batches = [0]
    caught_up = threading.Event()
    seen = {}

    def on_batch():
        if not lp.running or caught_up.is_set():
            return              # start and stop, in the test's thread
        batches[0] += 1
        if batches[0] == 20:
            seen['before'] = lp.samples.end_index
            clock[0] += stall
        elif batches[0] > 20 and lp.stats().samples / RATE > lp.now() - 0.05:
            lp.write_fail_safe()   # ends the thread after this batch
            caught_up.set()
    run_on_made_up_time(lp, on_batch, caught_up, 'catch up')
    st = lp.stats()
    assert st.skipped_samples / RATE == pytest.approx(skipped, abs=0.01)
    assert st.late_batches == 1 and st.worst_lateness == pytest.approx(stall, abs=0.01)
    # the ROS mapping moves by the pause: the loop's time stays on ROS time otherwise
    assert lp.to_ros_time(0.0) == pytest.approx(100.0 + skipped, abs=0.01)
    snap = lp.snapshot()
    assert snap.mode == MODE_HOLDING and not snap.fault
    # the loop ran samples 0..samples-1; the stream numbers them with the skip added
    ring = lp.samples
    assert ring.end_index == snap.index + 1
    assert ring.written == snap.index + 1 - st.skipped_samples
    assert lp.time_ns(snap.index) == pytest.approx(lp.to_ros_time(snap.time) * 1e9, abs=1e3)
    since, count, gaps = seen['before'], 0, 0
    while True:
        block = ring.read_since(since)
        if not len(block):
            break
        count += len(block)
        gaps += block.gap
        since = block.first_index + len(block)
    assert since == ring.end_index
    assert gaps == st.skipped_samples          # the pause is a gap, of its exact size
    assert count == min(ring.end_index - seen['before'] - gaps, ring.capacity)
    last = ring.read_since(snap.index)
    assert last.position[0] == snap.position and last.setpoint[0] == snap.setpoint


def test_at_rest_the_batches_take_the_idle_period_and_a_move_brings_the_short_ones_back():
    """On made-up time: 2 ms batches, 10 ms once resting for REST_AFTER, 2 ms while moving."""
    lp, clock = loop_on_made_up_time(idle_batch_period=0.01)
    batches = []                    # (loop time, samples run so far, mode)
    done = threading.Event()
    moved = {}

    def on_batch():
        if not lp.running or done.is_set():
            return
        snap = lp.snapshot()
        batches.append((clock[0], lp.stats().samples, snap.mode))
        if clock[0] > REST_AFTER + 0.3 and 'ticket' not in moved:
            # from another thread, as the node does: the loop runs it at its next batch
            threading.Thread(target=lambda: moved.setdefault(
                'ticket', lp.move_to(1e-4))).start()
        if clock[0] > REST_AFTER + 1.3:
            done.set()
    run_on_made_up_time(lp, on_batch, done, 'run its made-up time')
    gaps = np.diff([t for t, _, _ in batches])
    times = np.array([t for t, _, _ in batches[1:]])
    modes = np.array([m for _, _, m in batches[1:]])
    at_rest = (times > REST_AFTER + 0.02) & (times < REST_AFTER + 0.3)
    assert at_rest.sum() >= 20
    assert_allclose(gaps[at_rest], 0.01, atol=1e-9)
    moving = modes == MODE_MOVING
    assert moving.sum() > 10
    assert_allclose(gaps[moving][1:], 0.002, atol=1e-9)
    # every sample ran, at rest as in motion
    assert batches[-1][1] == int(round(batches[-1][0] * RATE)) + 1


def test_an_idle_batch_period_beyond_a_given_max_chunk_is_refused():
    params = AxisParameters()
    with pytest.raises(BackendError, match='idle_batch_period'):
        AxisLoop(SimulatedBackend(params, seed=5), params, LoopLimits(), name='x',
                 idle_batch_period=0.05, max_chunk=0.01)


def test_a_rest_batch_longer_than_the_default_chunk_runs_whole():
    """On made-up time: 50 ms batches at rest (beyond MAX_CHUNK), each one wake-up."""
    assert MAX_CHUNK < 0.05
    lp, clock = loop_on_made_up_time(idle_batch_period=0.05)
    batches = []
    done = threading.Event()

    def on_batch():
        if not done.is_set():
            batches.append((clock[0], lp.stats().samples))
            if clock[0] > REST_AFTER + 1.0:
                done.set()
    run_on_made_up_time(lp, on_batch, done, 'run its made-up time')
    times = np.array([t for t, _ in batches])
    runs = np.diff([k for _, k in batches])
    at_rest = times[1:] > REST_AFTER + 0.1
    assert at_rest.sum() >= 10
    assert_allclose(np.diff(times)[at_rest], 0.05, atol=1e-9)
    assert np.all(runs[at_rest] == int(round(0.05 * RATE)))   # 500 samples, one batch
    assert batches[-1][1] == int(round(batches[-1][0] * RATE)) + 1


def test_the_idle_batch_period_is_replaced_live_and_checked_as_at_start():
    """On made-up time: 10 ms batches at rest, 2 ms (the batch period) once replaced."""
    lp, clock = loop_on_made_up_time(idle_batch_period=0.01)
    with pytest.raises(BackendError, match='idle_batch_period'):
        lp.set_idle_batch_period(0.05)    # beyond max_chunk
    with pytest.raises(BackendError, match='idle_batch_period'):
        lp.set_idle_batch_period(0.001)   # below the batch period
    times = []
    done = threading.Event()

    def on_batch():
        # not lp.running: the thread runs batches of made-up time before start() has
        # stored it, and those are the ones at rest that this test needs
        if not done.is_set():
            times.append(clock[0])
            if clock[0] > REST_AFTER + 0.2 and len(times) and 'replaced' not in moved:
                moved['replaced'] = clock[0]
                lp.set_idle_batch_period(0.002)
            if clock[0] > REST_AFTER + 0.4:
                done.set()
    moved = {}
    run_on_made_up_time(lp, on_batch, done, 'run its made-up time')
    t = np.array(times)
    gaps = np.diff(t)
    before = (t[1:] > REST_AFTER + 0.02) & (t[1:] < moved['replaced'])
    after = t[1:] > moved['replaced'] + 0.011
    assert before.sum() > 10 and after.sum() > 10
    assert_allclose(gaps[before], 0.01, atol=1e-9)
    assert_allclose(gaps[after], 0.002, atol=1e-9)
