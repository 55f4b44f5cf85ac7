"""
The stage job engine on fake axes and made-up time: every outcome and its reason.

A fake axis behaves as the axis node does towards the stage: it takes chunks in order
(a newer chunk replaces the older one from its first point; a chunk that does not join the
held reference within the join tolerance is refused), a stop holds where the reference is and
drops what it holds for the future, a stream that runs dry holds its last point; it sends a
state every ``state_period`` (delivered after ``latency``, optionally in bursts) and every
control sample with it, and reports the stamp of the newest stop it carried out. Its node
can stall on its own (``node_paused_until``): the commands wait while the loop runs on.
"""
import dataclasses
import math

import numpy as np
from piezoworm_ros.core.axis.interface import MODE_FAULT, MODE_HOLDING, MODE_TRACKING
from piezoworm_ros.core.planning.planner import MoveLimits, PlanningError, TimedProfile
from piezoworm_ros.core.planning.stage_plan import plan_stage_move, plan_stage_profile
from piezoworm_ros.core.stage.job import (AxisView, Feedback, Finish, JobSettings, SampleBlock,
                                          SampleTracker, SendChunk, StageJob, StopAxes)
import pytest

pytestmark = pytest.mark.unit

LIM = [MoveLimits(1e-3, 1e-2, 1.0), MoveLimits(1e-3, 1e-2, 1.0)]
SETTINGS = JobSettings(chunk_period=0.05, lookahead=0.5, start_delay=0.1, axis_timeout=0.3,
                       lone_axis_timeout=0.15, tolerance=1e-7, settle_time=0.05,
                       settle_timeout=2.0, plan_tolerance=1e-6, hold_wait=1.0)
DT = 0.01          # s, the stage's step period
SAMPLE = 1e-3      # s, the fake axes' control sample period (coarse, to keep tests fast)


class FakeAxis:
    def __init__(self, pos=0.0, error=2e-9, state_period=0.005, latency=0.002, burst=0.0,
                 join_tolerance=1e-6, phase=0.0):
        self.hold = pos
        self.traj = None               # (times, positions) being followed
        self.error = error             # setpoint - position at every sample
        self.state_period = state_period
        self.latency = latency
        self.burst = burst             # states delivered in bursts every `burst` s
        self.join_tolerance = join_tolerance
        self.phase = phase             # offset of the sample grid, s
        self.t = 0.0                   # axis time reached
        self.inbox = []                # (arrival, command)
        self.outbox = []               # (delivery, AxisView)
        self.view = None
        self.new_samples = []
        self.refused = 0
        self.silent = False
        self.paused_until = -math.inf
        self.node_paused_until = -math.inf   # the node stalled, its loop not: commands wait
        self.stop_stamp = -math.inf
        self.fault = ''
        self.offset = 0.0              # setpoint off the reference (an axis off its plan)
        self.next_state = state_period

    def reference(self, t):
        if self.traj is not None:
            times, pos = self.traj
            if t >= times[0]:
                value = float(np.interp(t, times, pos))
                if t >= times[-1]:
                    self.hold, self.traj = float(pos[-1]), None   # ran dry: hold
                return value
        return self.hold

    def command(self, t, cmd):
        if not isinstance(cmd, tuple):              # stop, with the stage's stamp
            self.hold, self.traj = self.reference(t), None
            self.stop_stamp = cmd
            return
        times, pos = cmd
        if self.traj is not None and t < self.traj[0][-1]:
            old_t, old_p = self.traj
            keep = old_t < times[0]
            self.traj = (np.concatenate([old_t[keep], times]),
                         np.concatenate([old_p[keep], pos]))
            return
        t_join = max(t, times[0])
        if abs(float(np.interp(t_join, times, pos)) - self.reference(t)) > self.join_tolerance:
            self.refused += 1
            return
        self.traj = (times, pos)

    def advance(self, now):
        while self.next_state <= now:
            ts = self.next_state
            self.next_state += self.state_period
            if ts < self.paused_until:
                continue                    # SIGSTOP: nothing runs, commands wait
            while self.inbox and self.inbox[0][0] <= ts and ts >= self.node_paused_until:
                self.command(ts, self.inbox.pop(0)[1])
            if self.silent:
                continue
            grid = self.phase + np.arange(math.floor((ts - self.state_period - self.phase)
                                                     / SAMPLE) + 1,
                                          math.floor((ts - self.phase) / SAMPLE) + 1) * SAMPLE
            block = SampleBlock(float(grid[0]), SAMPLE, np.full(grid.size, self.error))
            sp = self.reference(ts) + self.offset
            mode = (MODE_FAULT if self.fault else
                    MODE_TRACKING if self.traj is not None else MODE_HOLDING)
            deliver = ts + self.latency
            if self.burst:
                deliver = math.ceil(deliver / self.burst) * self.burst
            self.outbox.append((deliver, AxisView(ts, deliver, sp, sp - self.error, mode,
                                                  self.fault, [block], self.stop_stamp)))
        while self.outbox and self.outbox[0][0] <= now:
            view = self.outbox.pop(0)[1]
            self.new_samples += view.samples
            self.view = AxisView(view.stamp, view.received, view.setpoint, view.position,
                                 view.mode, view.fault, stop_stamp=view.stop_stamp)

    def take_view(self):
        if self.view is None:
            return None
        self.view.samples, self.new_samples = self.new_samples, []
        return self.view


class Harness:

    def __init__(self, axes, transport=0.002):
        self.axes = axes
        self.t = 0.0
        self.transport = transport
        self.actions = []
        self.stage_paused = []         # (from, to): the stage is not stepped (SIGSTOP)
        # after a pause the node takes in each axis' queued states in turn: axis i's
        # backlog is read this long after the pause (until then the stage has the view it
        # had before the pause; those states are received when read)
        self.backlog_read = [0.0] * len(axes)
        self.drop_chunks_after = math.inf
        self._paused_from = None       # the stage's pause going on, or the last one
        self._paused_views = None
        self._resumed = None

    def deliver(self, action):
        if isinstance(action, SendChunk):
            if action.times[0] > self.drop_chunks_after:
                return
            for i, ax in enumerate(self.axes):
                ax.inbox.append((self.t + self.transport, (action.times, action.positions[i])))
        elif isinstance(action, StopAxes):
            for i in action.axes:
                self.axes[i].inbox.append((self.t + self.transport, self.t))

    def read_view(self, i, ax):
        """Return the stage's view of axis ``i`` at a step, its backlog read as the node does."""
        if self._resumed is None:
            return ax.take_view()
        read_at = self._resumed + self.backlog_read[i]
        if self.t < read_at:
            return self._paused_views[i]
        view = ax.take_view()
        if view is not None and self._paused_from <= view.received < read_at:
            view.received = read_at
        return view

    def warm(self, duration):
        """Let the axes run (and their states arrive) before a job."""
        while self.t < duration:
            self.t = round(self.t + DT, 9)
            for ax in self.axes:
                ax.advance(self.t)
                ax.take_view()

    def run(self, job, until=30.0, hooks=()):
        hooks = sorted(hooks, key=lambda h: h[0])
        while self.t < until:
            self.t = round(self.t + DT, 9)
            while hooks and hooks[0][0] <= self.t:
                hooks.pop(0)[1](self)
            for ax in self.axes:
                ax.advance(self.t)
            if any(a <= self.t < b for a, b in self.stage_paused):
                if self._paused_from is None or self._resumed is not None:
                    self._paused_from, self._resumed = self.t, None
                    self._paused_views = [ax.view for ax in self.axes]
                continue
            if self._paused_from is not None and self._resumed is None:
                self._resumed = self.t
            views = [self.read_view(i, ax) for i, ax in enumerate(self.axes)]
            for action in job.step(self.t, views):
                self.actions.append((self.t, action))
                self.deliver(action)
            if job.done:
                return job.finished
        raise AssertionError(f'job did not finish by t = {until} s (phase {job.phase})')


def move_job(target, tolerance=0.0, settings=SETTINGS):
    return StageJob('move', 'move_to', lambda start, t0: plan_stage_move(
        start, target, LIM, t0, axis_names=['x', 'y']), settings, 2, ['x', 'y'], tolerance)


def ramp_profile(end_y=200e-6, duration=2.0):
    return TimedProfile([0.0, duration], [[0.0, 0.0], [0.0, end_y]], LIM)


def circle_profile(radius=1e-6, duration=1.0, n=200):
    t = np.linspace(0.0, duration, n + 1)
    pos = np.column_stack([radius * np.sin(2 * np.pi * t / duration),
                           radius * (1 - np.cos(2 * np.pi * t / duration))])
    return TimedProfile(t, pos, LIM)


def profile_job(profile, settings=SETTINGS):
    return StageJob('profile', 'follow_profile', lambda start, t0: plan_stage_profile(
        start, profile, LIM, t0, dwell=0.0), settings, 2, ['x', 'y'])


def finished_ok(fin, axes, target):
    assert fin.outcome == 'succeed', fin.message
    for ax, value in zip(axes, target):
        assert ax.view.setpoint == pytest.approx(value, abs=1e-12)
        assert abs(ax.view.position - value) <= 1e-7


def test_move_arrives_and_succeeds_only_at_the_target():
    axes = [FakeAxis(), FakeAxis()]
    fin = Harness(axes).run(move_job([50e-6, -20e-6]))
    finished_ok(fin, axes, [50e-6, -20e-6])
    assert 'arrived within' in fin.message
    assert fin.fields['final_error'] <= 1e-7
    kinds = [type(a).__name__ for _, a in Harness(axes).actions] or None
    assert kinds is None   # a fresh harness has no actions: nothing leaks between runs


def test_a_job_starts_with_a_stop_and_plans_from_where_the_axes_hold():
    axes = [FakeAxis(pos=10e-6), FakeAxis(pos=-5e-6)]
    h = Harness(axes)
    job = move_job([0.0, 0.0])
    h.run(job)
    first = h.actions[0][1]
    assert isinstance(first, StopAxes) and first.axes == [0, 1]
    chunks = [a for _, a in h.actions if isinstance(a, SendChunk)]
    np.testing.assert_allclose(chunks[0].positions[:, 0], [10e-6, -5e-6])
    # the first chunk arrives before the motion starts and is short; then the lookahead
    t_first = next(t for t, a in h.actions if isinstance(a, SendChunk))
    assert t_first < job.plan.start_time
    assert chunks[0].times[-1] <= job.plan.start_time + 2 * SETTINGS.chunk_period + 1e-9


def test_a_job_plans_only_once_every_axis_has_carried_out_its_stop():
    """
    The node of x stalls with the stop in its queue while its loop holds and reports so.

    The job must not take that hold for the stop's: it plans once x reports the stop done
    (x's chunks would otherwise start before its node reads them and be refused).
    """
    axes = [FakeAxis(), FakeAxis()]
    h = Harness(axes)
    h.warm(0.2)
    axes[0].node_paused_until = 0.8
    job = move_job([50e-6, 50e-6])
    result = h.run(job)
    assert result.outcome == 'succeed', result.message
    assert job.plan.start_time >= 0.8 + SETTINGS.start_delay - 0.05
    assert axes[0].refused == 0


def test_profile_result_counts_every_sample_of_the_window():
    axes = [FakeAxis(error=3e-9), FakeAxis(error=4e-9, phase=0.3 * SAMPLE)]
    fin = Harness(axes).run(profile_job(circle_profile(duration=1.0)))
    finished_ok(fin, axes, [0.0, 0.0])
    assert fin.fields['samples'] == round(1.0 / SAMPLE)
    assert fin.fields['rms_error'] == pytest.approx(5e-9, rel=1e-9)
    assert fin.fields['max_error'] == pytest.approx(5e-9, rel=1e-9)
    assert fin.fields['duration'] == pytest.approx(1.0)


def test_feedback_is_sent_during_a_profile_with_progress_to_1():
    axes = [FakeAxis(), FakeAxis()]
    h = Harness(axes)
    h.run(profile_job(circle_profile()))
    progress = [a.progress for _, a in h.actions if isinstance(a, Feedback)]
    assert len(progress) > 10 and progress == sorted(progress) and progress[-1] == 1.0


@pytest.mark.parametrize('kind', ['profile', 'move'])
def test_the_last_feedback_before_a_success_shows_it_done(kind):
    """However the feedback period falls against the arrival (here: once per 100 s)."""
    axes = [FakeAxis(), FakeAxis()]
    h = Harness(axes)
    settings = dataclasses.replace(SETTINGS, feedback_period=100.0)
    job = (profile_job(circle_profile(), settings) if kind == 'profile' else
           move_job([20e-6, -10e-6], settings=settings))
    fin = h.run(job)
    assert fin.outcome == 'succeed', fin.message
    actions = [a for _, a in h.actions]
    last = actions[actions.index(fin) - 1]
    assert isinstance(last, Feedback)
    if kind == 'profile':
        assert last.progress == 1.0
    else:
        assert last.remaining == pytest.approx(0.0, abs=1e-7)


def test_stage_paused_near_the_end_never_reports_success_short_of_the_last_point():
    """
    A stage paused near the end never reports success short of the last point.

    The reported case: the stage process stopped for 0.7 s shortly before a ramp's end,
    the streams run dry, the axes hold short of the end and refuse the late chunks.
    """
    axes = [FakeAxis(), FakeAxis()]
    h = Harness(axes)
    job = profile_job(ramp_profile())
    h.stage_paused.append((1.3, 2.0))      # the ramp runs from 0.12 s to 2.12 s
    fin = h.run(job)
    assert fin.outcome == 'abort', fin.message
    assert 'off the streamed plan' in fin.message
    assert axes[1].view.setpoint < 190e-6          # y really is short of the end
    assert axes[1].refused >= 1


@pytest.mark.parametrize('pause_before_end', [0.05, 0.3, 0.55, 0.6, 1.0])
def test_stage_pause_anywhere_near_the_end_is_success_only_at_the_last_point(pause_before_end):
    axes = [FakeAxis(), FakeAxis()]
    h = Harness(axes)
    job = profile_job(ramp_profile())
    plan_end = 0.1 + 0.01 + 2.0 + 0.02     # start delay, first step, ramp, margin (approx.)
    h.stage_paused.append((plan_end - pause_before_end, plan_end - pause_before_end + 0.7))
    fin = h.run(job)
    if fin.outcome == 'succeed':
        finished_ok(fin, axes, [0.0, 200e-6])
    else:
        assert fin.message


def test_refused_chunk_aborts_off_plan_with_the_reason():
    axes = [FakeAxis(), FakeAxis(join_tolerance=1e-6)]
    h = Harness(axes)
    job = move_job([0.0, 1e-3])

    def lose_y(h):   # y misses the stream for 0.6 s (a dropped chunk): it runs dry
        h.drop_chunks_after = h.t
        h.stage_paused.append((h.t + 0.6, h.t + 0.6))

    def restore(h):
        h.drop_chunks_after = math.inf
    fin = h.run(job, hooks=[(0.3, lose_y), (1.0, restore)])
    assert fin.outcome == 'abort'
    assert 'off the streamed plan' in fin.message and 'axis' in fin.message


@pytest.mark.parametrize('offset, word', [(5e-6, '+'), (-5e-6, '-')])
def test_axis_ahead_or_behind_its_plan_aborts_naming_it(offset, word):
    axes = [FakeAxis(), FakeAxis()]

    def shift(h):
        axes[0].offset = offset
    fin = Harness(axes).run(move_job([0.0, 1e-3]), hooks=[(0.5, shift)])
    assert fin.outcome == 'abort'
    assert fin.message.startswith('axis x is off the streamed plan') and f'({word}5e-06' in \
        fin.message


def test_small_transient_off_plan_is_tolerated():
    axes = [FakeAxis(), FakeAxis()]

    def shift(h):
        axes[0].offset = 5e-6

    def back(h):
        axes[0].offset = 0.0
    fin = Harness(axes).run(move_job([0.0, 1e-3]), hooks=[(0.5, shift), (0.55, back)])
    finished_ok(fin, axes, [0.0, 1e-3])


def test_silent_axis_aborts_within_its_lone_timeout_and_the_other_is_stopped():
    axes = [FakeAxis(), FakeAxis()]
    h = Harness(axes)
    lost = {}

    def kill_x(h):
        axes[0].silent = True
        lost['t'] = h.t
    fin = h.run(profile_job(ramp_profile()), hooks=[(1.0, kill_x)])
    t_end = h.actions[-1][0]
    assert fin.outcome == 'abort' and fin.message.startswith('axis x: no state for')
    assert 'while the other axes reported (lone_axis_timeout 0.15 s)' in fin.message
    # y kept reporting: x is lost after lone_axis_timeout, well before axis_timeout
    # (its last state came up to a state period before the silence began)
    lone = SETTINGS.lone_axis_timeout
    assert lone - DT < t_end - lost['t'] <= lone + 2 * DT
    stops = [a for _, a in h.actions if isinstance(a, StopAxes)]
    assert stops[-1].axes == [1]


def test_every_axis_silent_aborts_after_axis_timeout_not_the_lone_one():
    axes = [FakeAxis(), FakeAxis()]
    h = Harness(axes)
    lost = {}

    def kill_both(h):
        axes[0].silent = axes[1].silent = True
        lost['t'] = h.t
    fin = h.run(profile_job(ramp_profile()), hooks=[(1.0, kill_both)])
    t_end = h.actions[-1][0]
    assert fin.outcome == 'abort' and '(axis_timeout 0.3 s)' in fin.message
    assert 'axis x: no state for' in fin.message and 'axis y: no state for' in fin.message
    assert SETTINGS.axis_timeout - DT < t_end - lost['t'] <= SETTINGS.axis_timeout + 2 * DT


@pytest.mark.parametrize('gap', [0.1, 0.14])
def test_one_axis_silent_shorter_than_its_lone_timeout_is_not_lost(gap):
    axes = [FakeAxis(), FakeAxis()]
    h = Harness(axes)

    def mute(h):
        axes[0].silent = True

    def unmute(h):
        axes[0].silent = False
    fin = h.run(profile_job(ramp_profile()), hooks=[(1.0, mute), (1.0 + gap, unmute)])
    finished_ok(fin, axes, [0.0, 200e-6])


def test_axis_fault_aborts_with_its_reason_and_the_other_is_stopped():
    axes = [FakeAxis(), FakeAxis()]
    h = Harness(axes)

    def fault(h):
        axes[1].fault = 'following error 2.1e-05 m'
    fin = h.run(profile_job(ramp_profile()), hooks=[(1.0, fault)])
    assert fin.outcome == 'abort'
    assert fin.message == 'axis y fault: following error 2.1e-05 m'
    assert [a for _, a in h.actions if isinstance(a, StopAxes)][-1].axes == [0]


def test_missing_axis_aborts_at_once():
    axes = [FakeAxis(), FakeAxis()]
    axes[1].silent = True
    fin = Harness(axes).run(move_job([1e-6, 0.0]), until=1.0)
    assert fin.outcome == 'abort' and 'axis y: no state received yet' in fin.message


@pytest.mark.parametrize('latency, burst', [(0.5, 0.0), (0.002, 0.2), (0.1, 0.25)])
def test_late_or_bursty_states_still_end_at_the_last_point(latency, burst):
    axes = [FakeAxis(latency=latency, burst=burst), FakeAxis(latency=latency, burst=burst)]
    h = Harness(axes)
    h.warm(1.0)
    fin = h.run(profile_job(circle_profile(duration=1.0)), until=30.0)
    finished_ok(fin, axes, [0.0, 0.0])
    assert fin.fields['samples'] == round(1.0 / SAMPLE)


def test_an_axis_silent_while_the_stage_steps_only_rarely_still_aborts():
    """A stage stepped every 0.2 s (every step late) must still see the silent axis."""
    axes = [FakeAxis(), FakeAxis()]
    h = Harness(axes)
    h.stage_paused += [(k * 0.2 + 0.005, k * 0.2 + 0.195) for k in range(3, 100)]
    lost = {}

    def kill_x(h):
        axes[0].silent = True
        lost['t'] = h.t
    fin = h.run(profile_job(ramp_profile()), hooks=[(1.0, kill_x)])
    assert fin.outcome == 'abort' and fin.message.startswith('axis x: no state for')
    # judged at the second late step after the silence is long enough: not skipped forever
    assert h.actions[-1][0] - lost['t'] <= SETTINGS.lone_axis_timeout + 2 * 0.2


@pytest.mark.parametrize('backlog_read', [[0.0, 0.0], [0.05, 0.0], [0.0, 0.2]])
def test_a_stage_resumed_from_a_1_s_pause_rides_it_out_with_a_long_lookahead(backlog_read):
    """The axes' backlogs are read one after the other: no axis is taken for lost."""
    axes = [FakeAxis(), FakeAxis()]
    h = Harness(axes)
    h.stage_paused.append((1.0, 2.0))
    h.backlog_read = backlog_read
    settings = dataclasses.replace(SETTINGS, lookahead=1.3)
    fin = h.run(profile_job(ramp_profile(duration=3.0), settings))
    finished_ok(fin, axes, [0.0, 200e-6])


def test_an_axis_lost_during_a_pause_of_the_stage_is_named_after_it():
    axes = [FakeAxis(), FakeAxis()]
    h = Harness(axes)
    h.stage_paused.append((1.0, 2.0))
    h.backlog_read = [0.0, 0.05]

    def kill_x(h):
        axes[0].silent = True
    settings = dataclasses.replace(SETTINGS, lookahead=1.3)
    fin = h.run(profile_job(ramp_profile(duration=3.0), settings), hooks=[(1.5, kill_x)])
    assert fin.outcome == 'abort'
    assert fin.message.startswith('axis x: no state for'), fin.message
    assert 'axis y' not in fin.message
    # silence counted from the end of the pause, and axis_timeout allowed for the backlogs
    assert 2.0 + SETTINGS.axis_timeout < h.actions[-1][0] <= 2.0 + SETTINGS.axis_timeout + 2 * DT


def test_stage_stepped_late_does_not_take_its_own_pause_for_a_lost_axis():
    axes = [FakeAxis(), FakeAxis()]
    h = Harness(axes)
    h.stage_paused.append((0.05, 0.5))     # before the motion: the stream is not yet needed
    fin = h.run(move_job([0.0, 20e-6]))
    finished_ok(fin, axes, [0.0, 20e-6])


def test_preemption_stops_the_axes_and_ends_the_job_at_once():
    axes = [FakeAxis(), FakeAxis()]
    h = Harness(axes)
    job = move_job([0.0, 500e-6])

    def preempt(h):
        job.preempt('preempted by a new move_to goal')
    fin = h.run(job, hooks=[(0.5, preempt)])
    assert fin.outcome == 'abort' and fin.message == 'preempted by a new move_to goal'
    assert isinstance(h.actions[-2][1], StopAxes) and h.actions[-2][1].axes == [0, 1]
    # the next job stops again and plans from where the axes came to hold
    h2 = Harness(axes)
    h2.t = h.t
    nxt = move_job([0.0, 0.0])
    fin2 = h2.run(nxt, until=h.t + 30.0)
    finished_ok(fin2, axes, [0.0, 0.0])


def test_cancel_ends_canceled_once_the_axes_hold():
    axes = [FakeAxis(), FakeAxis()]
    h = Harness(axes)
    job = move_job([0.0, 500e-6])

    def cancel(h):
        job.cancel()
    fin = h.run(job, hooks=[(0.5, cancel)])
    assert fin.outcome == 'cancel' and 'axes stopped' in fin.message
    assert all(ax.view.mode == MODE_HOLDING and ax.traj is None for ax in axes)


def test_far_future_trajectory_on_an_axis_does_not_lock_the_stage_out():
    axes = [FakeAxis(), FakeAxis()]
    axes[0].traj = (np.array([1000.0, 1001.0]), np.array([0.0, 1e-6]))   # pending
    fin = Harness(axes).run(move_job([10e-6, 0.0]))
    finished_ok(fin, axes, [10e-6, 0.0])


def test_axes_that_never_hold_abort_with_what_they_showed():
    axes = [FakeAxis(), FakeAxis()]
    axes[1].traj = (np.array([0.0, 1000.0]), np.array([0.0, 1e-3]))

    def refuse_stops(h):
        axes[1].command = lambda t, cmd: None
    fin = Harness(axes).run(move_job([0.0, 0.0]), hooks=[(0.0, refuse_stops)])
    assert fin.outcome == 'abort' and 'do not hold still' in fin.message
    assert 'y: tracking' in fin.message


def test_planning_error_aborts_with_the_reason():
    def bad_planner(start, t0):
        raise PlanningError('target of y 0.03 m is outside travel')
    job = StageJob('move', 'move_to', bad_planner, SETTINGS, 2, ['x', 'y'])
    fin = Harness([FakeAxis(), FakeAxis()]).run(job)
    assert fin.outcome == 'abort'
    assert fin.message == 'planning failed: target of y 0.03 m is outside travel'


def test_move_that_does_not_settle_aborts_after_the_settle_timeout():
    axes = [FakeAxis(error=5e-7), FakeAxis()]     # x 500 nm off, tolerance 100 nm
    fin = Harness(axes).run(move_job([10e-6, 0.0]))
    assert fin.outcome == 'abort' and 'did not arrive' in fin.message
    assert 'x: holding' in fin.message or 'x: tracking' in fin.message


def test_exactly_one_finish_and_nothing_after_it():
    axes = [FakeAxis(), FakeAxis()]
    h = Harness(axes)
    job = move_job([1e-6, 0.0])
    h.run(job)
    assert sum(isinstance(a, Finish) for _, a in h.actions) == 1
    assert job.step(h.t + 1.0, [ax.take_view() for ax in axes]) == []
    job.preempt('late')
    assert job.step(h.t + 2.0, [ax.take_view() for ax in axes]) == []


def test_late_chunks_are_counted():
    axes = [FakeAxis(), FakeAxis()]
    h = Harness(axes)
    job = move_job([0.0, 1e-3])
    h.stage_paused.append((0.6, 0.75))
    h.run(job)
    assert job.late_chunks >= 1


# ---------------------------------------------------------------------- SampleTracker

def test_sample_tracker_pairs_on_the_grid_and_marks_gaps():
    tr = SampleTracker(2, start=1.0, end=1.01, period=1e-3)
    assert tr.n == 10
    tr.add(0, SampleBlock(0.995, 1e-3, np.full(20, 3.0)))        # covers the whole window
    tr.add(1, SampleBlock(1.0002, 1e-3, np.full(4, 4.0)))        # k 0..3
    assert tr.count == 4 and not tr.complete
    tr.add(1, SampleBlock(1.0062, 1e-3, np.full(10, 4.0)))       # k 6..: 4, 5 lost
    assert tr.complete and tr.count == 8 and tr.missing == 2
    assert tr.rms == pytest.approx(5.0) and tr.max_error == pytest.approx(5.0)
    tr.add(1, SampleBlock(1.0002, 1e-3, np.full(4, 100.0)))      # repeated: ignored
    assert tr.count == 8


def test_sample_tracker_in_any_block_order_across_axes_gives_the_same_figures():
    rng = np.random.default_rng(1)
    e = rng.normal(size=(2, 300)) * 1e-9
    expected = np.sqrt(np.mean(e[0] ** 2 + e[1] ** 2))
    for order in ([0, 1], [1, 0]):
        tr = SampleTracker(2, 0.0, 0.03, 1e-4)
        for k in range(0, 300, 50):
            for axis in order:
                tr.add(axis, SampleBlock(k * 1e-4, 1e-4, e[axis, k:k + 50]))
        assert tr.count == 300 and tr.missing == 0
        np.testing.assert_allclose(tr.rms, expected, rtol=1e-12)


@pytest.mark.parametrize('start', [1797810000.123456, 1797810123.7, 1797810555.55555])
def test_sample_tracker_counts_every_sample_of_an_axis_halfway_between_grid_points(start):
    """
    Axis 1's samples fall halfway between the grid's points, stamped as ROS time in ns.

    In float seconds (0.24 us resolution near 1.8e9 s) its blocks round to either
    neighbour; consecutive blocks must still cover consecutive grid points.
    """
    period, n = 1e-4, 2000
    tr = SampleTracker(2, start, start + n * period, period)
    start_ns = round(start * 1e9)
    for axis, offset in ((0, 0.0), (1, 0.5)):
        for b in range(-1, 21):
            t0_ns = start_ns + round((b * 100 + offset) * period * 1e9)
            tr.add(axis, SampleBlock(t0_ns * 1e-9, period, np.full(100, 1e-9)))
    assert tr.complete and tr.missing == 0 and tr.count == n
