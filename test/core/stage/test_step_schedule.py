"""
When the stage node steps its job (StepSchedule), on made-up state arrivals and timer ticks.

Two axes send states every ``state_period`` at phases of their own, each delivered after a
latency with jitter (seeded); the node's timer ticks every STEP_PERIOD. The figures are the
ages (step time - stamp) of the newest states each step judged the axes on.
"""
import numpy as np
from piezoworm_ros.core.stage.job import FRESH_SHARE, STEP_PERIOD, StepSchedule
import pytest

pytestmark = pytest.mark.unit

LATENCY = 0.002    # s, mean delivery of a state
JITTER = 0.001     # s, uniform spread of the delivery around it
DURATION = 2.0     # s
TICK_PHASE = 0.00037   # s, the timer's phase against the axes' states


def arrivals(phases, state_period=0.005, silent_after=None, seed=1):
    """Return the (arrival, axis, stamp) of every state, in order of arrival."""
    rng = np.random.default_rng(seed)
    events = []
    for axis, phase in enumerate(phases):
        stamps = np.arange(phase, DURATION, state_period)
        if silent_after is not None and axis == 1:
            stamps = stamps[stamps < silent_after]
        delays = LATENCY + rng.uniform(-JITTER / 2, JITTER / 2, stamps.size)
        events += [(s + d, axis, s) for s, d in zip(stamps, delays)]
    return sorted(events)


def run(events, n_axes=2, schedule=None, tick_phase=TICK_PHASE, tick_period=STEP_PERIOD):
    """
    Step as the node does; return (step times, per-step view ages, steps not on a fresh moment).

    A step is not on a fresh moment when the timer made it, or a state while the other
    axes' newest states were older than the schedule's window.

    ``schedule`` None: the plain fixed timer (a step at every tick), for comparison.
    ``tick_period``: how often the timer really ticks (an events executor behind a backlog
    ticks a 10 ms timer far less often).
    """
    received = [-np.inf] * n_axes
    stamp = [-np.inf] * n_axes
    ticks = np.arange(tick_phase, DURATION, tick_period)
    merged = sorted([(t, 'state', e) for t, *e in events] + [(t, 'tick', None) for t in ticks],
                    key=lambda item: item[0])
    steps, ages, not_fresh = [], [], []
    for now, kind, event in merged:
        if kind == 'state':
            axis, stamped = event
            received[axis], stamp[axis] = now, stamped
            due = schedule is not None and schedule.on_state(now, received)
        else:
            due = schedule is None or schedule.on_timer(now)
        if due and all(np.isfinite(stamp)):
            if schedule is not None:
                schedule.stepped(now)
            steps.append(now)
            ages.append([now - s for s in stamp])
            window = schedule.window if schedule is not None else 0.0
            not_fresh.append(kind == 'tick' or any(now - r > window for r in received))
    return np.array(steps), np.array(ages), np.array(not_fresh)


@pytest.mark.parametrize('state_period', [0.01, 0.005])
@pytest.mark.parametrize('phase_b', [0.0, 0.1, 0.25, 0.39, 0.49, 0.71, 0.98])
def test_steps_judge_the_axes_on_states_about_as_old_as_their_delivery(phase_b, state_period):
    events = arrivals([0.0, phase_b * state_period], state_period)
    steps, ages, not_fresh = run(events, schedule=StepSchedule())
    # a fixed timer's phase against the states is arbitrary (and drifts): over all of them
    timer_median = np.mean([np.median(run(events, tick_phase=p)[1])
                            for p in np.linspace(0.0, STEP_PERIOD, 20, endpoint=False)])
    intervals = np.diff(steps)
    # about every STEP_PERIOD: never a storm of steps, never a long wait
    assert intervals.min() >= 0.8 * STEP_PERIOD - 1e-12
    assert intervals.max() <= 1.5 * STEP_PERIOD + STEP_PERIOD
    assert steps.size >= 0.8 * DURATION / STEP_PERIOD
    # out of phase or not, two 100 Hz (or faster) axes give a fresh moment in (nearly) every
    # period
    assert not_fresh.mean() <= 0.05, not_fresh.mean()
    # a step on a state: each newest state arrived within the window (FRESH_SHARE of the
    # state period, as measured on the arrivals), after its delivery
    worst = FRESH_SHARE * state_period * 1.05 + LATENCY + JITTER / 2
    assert ages[~not_fresh].max() <= worst + 1e-12, ages[~not_fresh].max()
    # and younger than on a fixed timer, whose states are up to a state period older
    assert np.median(ages) < timer_median - 0.5e-3, (np.median(ages), timer_median)


@pytest.mark.parametrize('tick_period', [STEP_PERIOD, 0.3, 10.0])
def test_an_axis_gone_silent_still_gets_the_job_stepped_every_period_or_two(tick_period):
    events = arrivals([0.0, 0.002], silent_after=0.5)
    steps, _, not_fresh = run(events, schedule=StepSchedule(), tick_period=tick_period)
    after = steps > 0.5 + LATENCY + JITTER
    # the job keeps being stepped (it must see the silence and time the axis out), on the
    # other axis' states even when the timer is held up
    assert np.diff(steps[after]).max() <= 1.5 * STEP_PERIOD + 0.005 + JITTER
    assert steps[-1] >= DURATION - 2.5 * STEP_PERIOD


def test_no_state_at_all_still_gets_the_job_stepped_by_the_timer():
    events = arrivals([0.0, 0.002], state_period=0.005)
    events = [e for e in events if e[0] < 0.5]       # both axes (or the transport) silent
    steps, _, not_fresh = run(events, schedule=StepSchedule())
    after = steps > 0.5
    assert not_fresh[after].all()
    assert np.diff(steps[after]).max() <= 1.5 * STEP_PERIOD + STEP_PERIOD
    assert steps[-1] >= DURATION - 2.5 * STEP_PERIOD


def test_states_slower_than_200_hz_still_step_the_job_every_period_or_two():
    events = arrivals([0.0, 0.007], state_period=0.02)
    steps, _, _ = run(events, schedule=StepSchedule())
    assert np.diff(steps).max() <= 1.5 * STEP_PERIOD + STEP_PERIOD
    assert steps.size >= DURATION / (2.5 * STEP_PERIOD)


def test_no_step_before_every_axis_has_a_state():
    schedule = StepSchedule()
    assert not schedule.on_state(1.0, [1.0, -np.inf])
    assert schedule.on_state(1.0, [1.0, 0.999])
    schedule.stepped(1.0)
    assert not schedule.on_state(1.0 + 0.5 * STEP_PERIOD, [1.005, 1.005])
    assert not schedule.on_timer(1.0 + STEP_PERIOD)
    assert schedule.on_timer(1.0 + 1.6 * STEP_PERIOD)


@pytest.mark.parametrize('state_period', [0.005, 0.01, 0.3])
def test_the_fresh_window_follows_the_slowest_axis_state_interval(state_period):
    schedule = StepSchedule()
    assert schedule.window == pytest.approx(0.003)   # before any interval is known
    received = [-np.inf, -np.inf]
    for now, axis, _ in arrivals([0.0, 0.4 * state_period], state_period=state_period):
        received[axis] = now
        schedule.on_state(now, received)
    # FRESH_SHARE of the interval, within the jitter; never more than of a step period
    expected = FRESH_SHARE * min(state_period, STEP_PERIOD)
    assert schedule.window == pytest.approx(expected, abs=FRESH_SHARE * JITTER)
