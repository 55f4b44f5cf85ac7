"""
The stage's jobs (a move or a profile) as state machines stepped on given time.

ROS-free. A job is created with what it must do and a planner; the stage node calls
:meth:`StageJob.step` with the time and what it currently knows of every axis
(:class:`AxisView`) and carries out the returned actions in order:

- :class:`SendChunk`: stream points (absolute times) to the axes;
- :class:`StopAxes`: a controlled stop of some axes (sent in the same ordered channel as
  the chunks, so a stop is never overtaken by an older chunk);
- :class:`Feedback`: progress for the client;
- :class:`Finish`: the job's one outcome (``succeed``, ``abort`` or ``cancel``), its reason
  and its result fields. After it the job does nothing more.

Phases of a job:

1. *stop*: every axis is told to stop (this also drops points an axis holds for the future),
   and the job waits (``hold_wait``) for states stamped after that showing every axis
   holding and reporting that stop as carried out (``AxisView.stop_stamp``: an axis whose
   node stalled may hold while chunks sent before the stop still wait in its queue); it
   then plans from their setpoints, the motion starting ``start_delay`` after the request
   (:attr:`StageJob.created`), so that the stop's round trip does not delay it, but never
   less than ``FIRST_CHUNK_LEAD * start_delay`` after the planning: the first chunk's lead.
2. *stream*: every ``chunk_period`` the points up to ``lookahead`` ahead of now are sent
   (the first chunk only to ``2 chunk_period`` past the start, so that it is small and
   arrives in time). Each state is compared with the plan at its own stamp: an axis whose
   setpoint stays further than ``plan_tolerance`` from the plan for ``plan_deviation_time``
   of its own time (a refused or late chunk, a paused loop, another command) aborts the job.
3. *arrive*: the job succeeds only when every axis has reported a state stamped at or after
   the plan's end whose setpoint is the job's last point and whose measured position has
   stayed within ``tolerance`` of it for ``settle_time``; otherwise, ``settle_timeout`` after
   the planned end, it aborts with what the axes showed.

At any time: an axis that reports a fault, or (while streaming or arriving) that has sent
no state for ``axis_timeout``, or for ``lone_axis_timeout`` while another axis kept
reporting, aborts the job and the other axes are stopped (not judged at the first step
after a pause of the stage itself, whose queue is still unread);
:meth:`StageJob.cancel` and :meth:`StageJob.preempt` stop every axis and end the job
(``cancel`` once the axes hold, bounded by ``hold_wait``).

Eq. (11) over a profile's window is accumulated from every control sample of the axes
(:class:`SampleBlock`, on the axes' common sample grid) when they send them, else from
their states (:class:`~piezoworm_ros.core.planning.stage_plan.TrackingAccumulator`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
from typing import Callable, Sequence

import numpy as np
from piezoworm_ros.core.axis.interface import (IDLE_AFTER, MODE_DISABLED, MODE_FAULT,
                                               MODE_HOLDING, MODE_NAMES)
from piezoworm_ros.core.planning.planner import PlanningError
from piezoworm_ros.core.planning.stage_plan import StagePlan, TrackingAccumulator

__all__ = ['AxisView', 'axis_problem', 'no_state_for', 'SampleBlock', 'FIRST_CHUNK_LEAD',
           'JobSettings', 'SendChunk', 'StopAxes', 'Feedback', 'Finish', 'StageJob',
           'SampleTracker', 'StepSchedule', 'StateSchedule', 'MOVE', 'PROFILE']

MOVE, PROFILE = 'move', 'profile'
#: how exactly an axis' final setpoint must equal the job's last point, m (float rounding)
SETPOINT_EXACT = 1e-12
#: how exactly an axis' stop stamp must match a stop's time, s: float seconds of ROS time
#: (2e-7 s apart near 2e9 s) through a message's ns and back
STOP_STAMP_EXACT = 1e-6
#: s, about how often the stage node steps its active job (:class:`StepSchedule`): every
#: other state of 100 Hz axes; each step costs the stage's one thread, and chunks go out
#: every chunk_period (50 ms), far ahead of their time
STEP_PERIOD = 0.02
#: the least lead of a job's first chunk, as a fraction of ``start_delay``: the stop's round
#: trip before the planning has just shown the axes taking commands, so the chunk that follows
#: can do with a little less than the whole delay, and the start need not slip on a quiet
#: machine
FIRST_CHUNK_LEAD = 0.8
#: How close to now every axis' newest state must have arrived for a step on a state's
#: arrival, as a share of the slowest axis' state interval: two axes publishing out of phase
#: give such a moment in every interval
FRESH_SHARE = 0.6
#: s, that window before the axes' state intervals are known (0.6 of 5 ms states)
FRESH_WITHIN = 0.003


class StepSchedule:
    """
    When the stage node steps its active job: on the state that makes every view fresh.

    A job stepped on a fixed timer judges the axes on states of random age: their delivery
    plus up to a state period since they arrived. Stepped instead on the
    arrival of a state that leaves every axis' newest state received within
    ``FRESH_SHARE`` of the slowest axis' state interval (measured on the arrivals, at most
    ``FRESH_SHARE period``) of now, and at least ``0.8 period`` after the last step, it judges
    them on states about as old as their delivery. When no such state came for ``1.5 period``
    (an axis gone silent, axes slower than the steps), the next state of any axis steps the
    job, and so does a timer that calls :meth:`on_timer` every ``period`` for when no state
    comes at all: an axis gone silent must still time out. The other axes' states must
    step the job then, not the timer alone: rclpy's events executor delays a timer behind a
    backlog of messages (see :class:`StateSchedule`).

    Parameters
    ----------
    period : float
        About how often a job is stepped, s.
    fresh_within : float
        How recently every axis' newest state must have arrived for a step on a state until
        the axes' state intervals are known, s.

    """

    def __init__(self, period: float = STEP_PERIOD, fresh_within: float = FRESH_WITHIN):
        self.period = period
        self.fresh_within = fresh_within
        self.last_step = -math.inf
        self._previous: list[float] = []     # each axis' newest arrival, as last seen
        self._intervals: list[float] = []    # each axis' mean interval between states (s)

    @property
    def window(self) -> float:
        """How recently every axis' newest state must have arrived for a step on a state, s."""
        known = [g for g in self._intervals if math.isfinite(g)]
        if not known:
            return self.fresh_within
        return FRESH_SHARE * min(max(known), self.period)

    def _note_arrivals(self, received: Sequence[float]) -> None:
        """Follow each axis' interval between states (a running mean of its arrivals)."""
        if len(self._previous) != len(received):
            self._previous = list(received)
            self._intervals = [math.nan] * len(received)
            return
        for i, (r, p) in enumerate(zip(received, self._previous)):
            if r != p and math.isfinite(p) and math.isfinite(r):
                g, mean = r - p, self._intervals[i]
                self._intervals[i] = g if math.isnan(mean) else mean + 0.1 * (g - mean)
        self._previous = list(received)

    def on_state(self, now: float, received: Sequence[float]) -> bool:
        """
        Say whether a state that arrived at ``now`` should step the job now.

        Parameters
        ----------
        now : float
            Arrival time of the state (s).
        received : sequence of float
            Arrival time of each axis' newest state (s; -inf: none yet).

        Returns
        -------
        bool
            Whether to step the job (then call :meth:`stepped`).

        """
        self._note_arrivals(received)
        since = now - self.last_step
        if not all(math.isfinite(r) for r in received):
            return False
        window = self.window
        return since >= 1.5 * self.period or (
            since >= 0.8 * self.period and all(now - r <= window for r in received))

    def on_timer(self, now: float) -> bool:
        """Say whether the timer should step the job at ``now`` (no fresh states came)."""
        return now - self.last_step >= 1.5 * self.period

    def stepped(self, now: float) -> None:
        """Record that the job was stepped at ``now``."""
        self.last_step = now


class StateSchedule:
    """
    When the stage node publishes its ``~/state``: at its rate, slower at rest, on a change.

    A change of what it reports (an axis' mode or fault) goes out at once. The node asks
    on every axis state it takes in, and on a timer at the full rate for when no states
    come. The timer alone does not keep the rate on a loaded machine: rclpy's events
    executor takes a timer's tick through its event queue up to three times (the check that
    finds it due, the dispatch, the check that re-arms it), so behind a backlog of ``Q`` s
    of queued messages a timer of period ``P`` ticks about every ``max(P, 3 Q)``. The axis
    states are handled at their throughput.

    Publication times keep to a grid of the period while the node asks often enough: the
    mean rate is the rate, and after a pause one state goes out, not a burst.

    Parameters
    ----------
    now : float
        The time at start, s: the full rate holds for ``idle_after`` from it.
    idle_after : float
        How long the stage must be at rest (no job or homing) before the idle rate, s.

    """

    def __init__(self, now: float = -math.inf, idle_after: float = IDLE_AFTER):
        self.idle_after = idle_after
        self.active_until = now + idle_after
        self.last = -math.inf

    def due(self, now: float, rate_hz: float, idle_rate_hz: float = 0.0,
            busy: bool = False, changed: bool = False) -> bool:
        """
        Say whether a state should go out at ``now`` (and if so, count it as sent).

        Parameters
        ----------
        now : float
            Time of asking, s.
        rate_hz : float
            Full rate, Hz.
        idle_rate_hz : float
            Rate at rest, Hz; 0: the full rate always.
        busy : bool
            Whether a job or a homing run is active.
        changed : bool
            Whether what the state reports changed (an axis' mode or fault): due at once.

        """
        period = 1.0 / self.rate(now, rate_hz, idle_rate_hz, busy)
        nominal = self.last + period
        if now >= nominal:
            # on the grid unless a period or more behind: then from now, without a burst
            self.last = nominal if now - nominal < period else now
            return True
        if changed:
            self.last = now
            return True
        return False

    def rate(self, now: float, rate_hz: float, idle_rate_hz: float = 0.0,
             busy: bool = False) -> float:
        """Return the rate at ``now``: ``idle_rate_hz`` at rest, else ``rate_hz`` (Hz)."""
        if busy:
            self.active_until = now + self.idle_after
        resting = idle_rate_hz > 0.0 and now >= self.active_until
        return idle_rate_hz if resting else rate_hz


@dataclass
class SampleBlock:
    """Consecutive control samples of one axis: sample i at ``t0 + i * period``."""

    t0: float
    period: float
    error: np.ndarray           # setpoint - position, m
    setpoint: np.ndarray | None = None
    position: np.ndarray | None = None


@dataclass
class AxisView:
    """
    What the stage knows of one axis at a step.

    ``stamp`` is the axis' time of its newest state, ``received`` the stage's time when that
    state arrived (both on the stage's clock time base, s). ``samples`` are the control
    samples received since the previous step (may be empty; each is given once).
    ``stop_stamp`` is the time the stage gave the newest stop this axis has carried out
    (:class:`StopAxes`; -inf: none).
    """

    stamp: float
    received: float
    setpoint: float
    position: float
    mode: int = MODE_HOLDING
    fault: str = ''
    samples: list[SampleBlock] = field(default_factory=list)
    stop_stamp: float = -math.inf

    @property
    def error(self) -> float:
        """Setpoint - position, m."""
        return self.setpoint - self.position


def axis_problem(name: str, view: AxisView | None, now: float, *, where: str = '',
                 timeout: float = math.inf, clock_offset: float = math.nan,
                 max_clock_offset: float = math.inf) -> str:
    """
    Say why axis ``name`` cannot take part in a job now ('' if it can).

    In this order: no state yet, no state for more than ``timeout``, a fault, a clock offset
    beyond ``max_clock_offset``. The stage node checks an axis with it before it takes a
    job, and :class:`StageJob` while one runs.

    Parameters
    ----------
    name : str
        The axis, for the message.
    view : AxisView or None
        What the stage knows of the axis (None: no state received yet).
    now : float
        Time on the views' time base, s.
    where : str, optional
        Where its states come from, for the message (e.g. ``' on /x/state'``).
    timeout : float, optional
        Longest silence (now - :attr:`AxisView.received`) taken, s (inf: not checked).
    clock_offset : float, optional
        The axis' clock offset (state receipt minus stamp), s (nan: not measured).
    max_clock_offset : float, optional
        Largest ``abs(clock_offset)`` taken, s.

    Returns
    -------
    str
        The reason, or ''.

    """
    if view is None:
        return f'axis {name}: no state received{where} yet'
    if now - view.received > timeout:
        return no_state_for(name, now - view.received)
    if view.mode == MODE_FAULT:
        return f'axis {name} fault: {view.fault or "(no reason given)"}'
    if math.isfinite(clock_offset) and abs(clock_offset) > max_clock_offset:
        if clock_offset > 0:
            # the least receipt - stamp of a second cannot tell a clock offset from a delay
            # that every state had (a starved machine): both are named
            cause = ('the clocks differ or every state of the last second arrived that '
                     'late; synchronise the clocks (chrony or PTP) or relieve the machine')
        else:
            cause = 'the clocks differ; synchronise the clocks (chrony or PTP)'
        return (f'axis {name}: clock offset {clock_offset * 1e3:+.1f} ms (state receipt '
                f'minus stamp) exceeds max_clock_offset {max_clock_offset * 1e3:g} ms: '
                f'{cause}')
    return ''


def no_state_for(name: str, silent: float, why: str = '') -> str:
    """Say that axis ``name`` sent no state for ``silent`` s (``why``: which limit, if any)."""
    return f'axis {name}: no state for {silent:.2f} s' + (f' {why}' if why else '')


@dataclass(frozen=True)
class JobSettings:
    """The parameters a job runs with (read once, when the job is created)."""

    chunk_period: float = 0.05
    lookahead: float = 0.5
    start_delay: float = 0.3
    axis_timeout: float = 0.45
    lone_axis_timeout: float = 0.35
    tolerance: float = 1e-7
    settle_time: float = 0.05
    settle_timeout: float = 2.0
    pair_tolerance: float = 0.01
    plan_tolerance: float = 1e-6
    plan_deviation_time: float = 0.1
    hold_wait: float = 1.0
    feedback_period: float = 0.05


@dataclass
class SendChunk:
    """Stream ``positions[i]`` at absolute ``times`` to axis i (every axis)."""

    times: np.ndarray
    positions: np.ndarray       # shape (n_axes, len(times))


@dataclass
class StopAxes:
    """
    Controlled stop of the axes with these indices.

    Stamped with the time of the step that asked for it (or later): an axis reports the
    stamp of the newest stop it carried out (:attr:`AxisView.stop_stamp`).
    """

    axes: list[int]


@dataclass
class Feedback:
    """
    Progress of a job.

    ``positions`` (m), ``remaining`` distance of a move (m), ``progress`` (0-1),
    ``tracking_error`` (m, now) and ``rms_error`` (m, so far) of a profile.
    """

    positions: list[float]
    remaining: float = 0.0
    progress: float = 0.0
    tracking_error: float = 0.0
    rms_error: float = 0.0


@dataclass
class Finish:
    """
    The job's outcome: ``succeed``, ``abort`` or ``cancel``, why, and the result fields.

    The fields are ``positions``, ``final_error``, ``elapsed``, and for a profile
    ``rms_error``, ``max_error``, ``duration``, ``samples``.
    """

    outcome: str
    message: str
    fields: dict


class SampleTracker:
    """
    Eq. (11) sample by sample over a window, on the axes' common sample grid.

    Sample k of the grid is at ``start + k period`` for ``0 <= k < n`` with
    ``n = round((end - start) / period)``; an axis' sample is put on the nearest grid point,
    and a block that continues the axis' previous one (its first sample one period after
    that block's last) goes on the grid points right after it. An axis whose samples fall
    halfway between two grid points would otherwise be rounded to either from block to
    block (float seconds of ROS time resolve 0.24 us), leaving a grid point without it.
    A grid point counts once every axis has a sample there; one that an axis skipped (a
    gap) counts in :attr:`missing`. Memory is bounded by the spread between the axes.
    """

    def __init__(self, n_axes: int, start: float, end: float, period: float) -> None:
        if not (math.isfinite(period) and period > 0.0):
            raise PlanningError(f'sample period must be finite and > 0, got {period!r} s')
        self.n_axes = n_axes
        self.start = float(start)
        self.period = float(period)
        self.n = max(0, int(round((end - start) / period)))
        self._blocks: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(n_axes)]
        self._covered = [-1] * n_axes      # highest grid index received per axis
        # per axis: (time of the sample after its newest block, its grid index)
        self._next: list[tuple[float, int] | None] = [None] * n_axes
        self._done = 0                     # grid points [0, _done) are counted
        self.sum_sq = 0.0
        self.count = 0
        self.max_error = 0.0
        self.last_error = math.nan
        self.missing = 0

    @property
    def rms(self) -> float:
        """RMS of eq. (11) so far, m (0 before the first sample)."""
        return math.sqrt(self.sum_sq / self.count) if self.count else 0.0

    @property
    def complete(self) -> bool:
        """Every grid point has been counted or found missing."""
        return self._done >= self.n

    def add(self, axis: int, block: SampleBlock) -> None:
        """
        Add one axis' samples (in time order; older or repeated ones are ignored).

        Parameters
        ----------
        axis : int
            Index of the axis.
        block : SampleBlock
            Its next samples.

        """
        err = np.asarray(block.error, dtype=float)
        if err.size == 0:
            return
        k0 = int(round((block.t0 - self.start) / self.period))
        follows = self._next[axis]
        if follows is not None and abs(block.t0 - follows[0]) < 0.25 * self.period:
            k0 = follows[1]
        if follows is None or k0 + err.size > follows[1]:   # not an older, repeated block
            self._next[axis] = (block.t0 + err.size * block.period, k0 + err.size)
        ks = k0 + np.arange(err.size)
        keep = (ks > self._covered[axis]) & (ks >= self._done) & (ks < self.n)
        if np.any(keep):
            first = int(np.argmax(keep))
            self._blocks[axis].append((k0 + first, err[first:][keep[first:]]))
        self._covered[axis] = max(self._covered[axis], min(int(ks[-1]), self.n - 1))
        self._advance()

    def _advance(self) -> None:
        upto = min(self._covered) + 1
        if upto <= self._done:
            return
        span = upto - self._done
        squares = np.zeros(span)
        present = np.ones(span, dtype=bool)
        for axis in range(self.n_axes):
            values = np.full(span, np.nan)
            rest = []
            for k_first, err in self._blocks[axis]:
                lo = max(k_first, self._done)
                hi = min(k_first + err.size, upto)
                if hi > lo:
                    values[lo - self._done:hi - self._done] = err[lo - k_first:hi - k_first]
                if k_first + err.size > upto:
                    rest.append((k_first, err))
            self._blocks[axis] = rest
            present &= np.isfinite(values)
            squares += np.where(np.isfinite(values), values, 0.0) ** 2
        self.missing += int(span - np.count_nonzero(present))
        sq = squares[present]
        if sq.size:
            self.sum_sq += float(sq.sum())
            self.count += int(sq.size)
            self.max_error = max(self.max_error, float(np.sqrt(sq.max())))
            self.last_error = float(np.sqrt(sq[-1]))
        self._done = upto


class StageJob:
    """
    One move or profile of the stage (see the module docstring).

    Parameters
    ----------
    kind : {'move', 'profile'}
        What the job is.
    source : str
        Where it came from (for messages), e.g. ``'move_to'``.
    planner : callable
        ``planner(start_positions, start_time) -> StagePlan``; may raise PlanningError.
    settings : JobSettings
        Parameters.
    n_axes : int
        Number of axes.
    axis_names : sequence of str, optional
        For messages.
    tolerance : float, optional
        Distance to the last point within which the job has arrived, m (0: the settings').

    """

    def __init__(self, kind: str, source: str, planner: Callable[[list, float], StagePlan],
                 settings: JobSettings, n_axes: int, axis_names: Sequence[str] | None = None,
                 tolerance: float = 0.0) -> None:
        if kind not in (MOVE, PROFILE):
            raise ValueError(f'kind must be {MOVE!r} or {PROFILE!r}, got {kind!r}')
        self.kind = kind
        self.source = source
        self.planner = planner
        self.settings = settings
        self.n_axes = n_axes
        self.names = list(axis_names) if axis_names else [f'axis {i}' for i in range(n_axes)]
        self.tolerance = tolerance if tolerance > 0.0 else settings.tolerance
        self.plan: StagePlan | None = None
        self.phase = 'new'
        self.finished: Finish | None = None
        #: the request's time (s, the stage's clock): set by the caller when it took the
        #: request in, else the first step's; ``start_delay`` and ``elapsed`` count from it
        self.created: float | None = None
        self.worst_plan_deviation = 0.0
        self.late_chunks = 0
        self.chunks_sent = 0
        self.samples: SampleTracker | None = None
        self.states: TrackingAccumulator | None = None
        self._stop_time = -math.inf
        self._end_request: tuple[str, str] | None = None   # (outcome, reason)
        self._k_next = 0
        self._k_end = 0
        self._last_chunk = -math.inf
        self._last_feedback = -math.inf
        self._last_step = None
        # the first step after a pause of the stage itself (a late step after a late one
        # is the same pause); silence is counted from then
        self._resumed_at = -math.inf
        self._late_before = False
        self._off_since: dict[int, float] = {}
        self._settled_since: float | None = None
        self._last_stamp = [-math.inf] * n_axes

    # ------------------------------------------------------------------ requests

    def cancel(self, reason: str = 'canceled') -> None:
        """
        End the job canceled at the next step (the axes are stopped first).

        Parameters
        ----------
        reason : str
            The outcome's message (before ``': axes stopped'``).

        """
        if self._end_request is None:
            self._end_request = ('cancel', reason)

    def preempt(self, reason: str) -> None:
        """
        End the job aborted at the next step (the axes are stopped).

        Parameters
        ----------
        reason : str
            The outcome's message.

        """
        if self._end_request is None:
            self._end_request = ('abort', reason)

    @property
    def done(self) -> bool:
        """Whether the job has finished (:attr:`finished` holds the outcome)."""
        return self.finished is not None

    # ------------------------------------------------------------------ stepping

    def step(self, now: float, views: Sequence[AxisView | None]) -> list:
        """
        Advance the job to time ``now`` given what is known of the axes.

        Parameters
        ----------
        now : float
            The stage's time (s).
        views : sequence of AxisView or None
            Each axis' newest state (None: none received yet).

        Returns
        -------
        list
            The actions to carry out, in order (:class:`SendChunk`, :class:`StopAxes`,
            :class:`Feedback`, :class:`Finish`); empty once the job is done.

        """
        if self.finished is not None:
            return []
        if self.created is None:
            self.created = now
        actions: list = []
        late = self._last_step is not None and (
            now - self._last_step > 0.5 * self.settings.axis_timeout)
        # after a pause of the stage itself its queue is unread: the node takes in each
        # axis' backlog in turn, stepping the job in between, so an axis' silence counts
        # only from the end of the pause. A stage stepped late time after time is reading
        # its queue and must still see an axis that went silent: the first late step of a
        # run counts
        if late and not self._late_before:
            self._resumed_at = now
        self._late_before = late
        self._last_step = now
        try:
            self._step(now, list(views), actions)
        except PlanningError as exc:
            self._finish(actions, 'abort', f'planning failed: {exc}', now, views,
                         stop=list(range(self.n_axes)))
        return actions

    def _step(self, now: float, views: list, actions: list) -> None:
        s = self.settings
        self._accumulate(views)
        if self._end_request is not None and self.phase != 'ending':
            outcome, reason = self._end_request
            actions.append(StopAxes(list(range(self.n_axes))))
            if outcome == 'abort':
                return self._finish(actions, 'abort', reason, now, views)
            self.phase, self._stop_time = 'ending', now
        problem, bad = self._axis_problem(now, views)
        if problem:
            others = [i for i in range(self.n_axes) if i not in bad]
            return self._finish(actions, 'abort', problem, now, views, stop=others)
        if self.phase == 'ending':
            if self._holding(views) or now - self._stop_time > s.hold_wait:
                return self._finish(actions, 'cancel', self._end_request[1] + ': axes stopped',
                                    now, views)
            return
        if self.phase == 'new':
            actions.append(StopAxes(list(range(self.n_axes))))
            self.phase, self._stop_time = 'stopping', now
            return
        if self.phase == 'stopping':
            if not self._holding(views):
                if now - self._stop_time > s.hold_wait:
                    return self._finish(actions, 'abort', 'the axes do not hold still '
                                        f'{s.hold_wait:g} s after a stop '
                                        f'({self._show(views, now=now)})', now, views)
                return
            self._start(now, views)
        if self.phase == 'stream':
            off = self._off_plan(views)
            if off:
                return self._finish(actions, 'abort', off, now, views,
                                    stop=list(range(self.n_axes)))
            self._stream(now, actions)
            if self._k_next >= self._k_end:
                self.phase = 'arrive'
        elif self.phase == 'arrive':
            off = self._off_plan(views)
            if off:
                return self._finish(actions, 'abort', off, now, views,
                                    stop=list(range(self.n_axes)))
        if self.phase == 'arrive':
            verdict = self._arrival(now, views)
            if verdict is not None:
                return self._finish(actions, *verdict, now, views)
        if now - self._last_feedback >= s.feedback_period:
            self._last_feedback = now
            actions.append(self._feedback(views))

    # ------------------------------------------------------------------ phases

    def _start(self, now: float, views: list) -> None:
        s = self.settings
        start = [v.setpoint for v in views]
        self.plan = self.planner(start, max(self.created + s.start_delay,
                                            now + FIRST_CHUNK_LEAD * s.start_delay))
        plan = self.plan
        self._k_next = plan.first_index()
        self._k_end = plan.last_index()
        if self.kind == PROFILE:
            self.states = TrackingAccumulator(self.n_axes, plan.track_start, plan.track_end,
                                              self.settings.pair_tolerance)
        self.phase = 'stream'

    def _stream(self, now: float, actions: list) -> None:
        s = self.settings
        if now - self._last_chunk < s.chunk_period:
            return
        if self._last_chunk > -math.inf and now - self._last_chunk > 2.0 * s.chunk_period:
            self.late_chunks += 1
        if self._last_chunk == -math.inf:
            # a small first chunk reaches the axes quickly, before the motion starts
            self._send(actions, min(now + s.lookahead,
                                    self.plan.start_time + 2.0 * s.chunk_period))
        if self._k_next < self._k_end:
            self._send(actions, now + s.lookahead)
        self._last_chunk = now

    def _send(self, actions: list, t_to: float) -> None:
        times, pos, k_last = self.plan.chunk(self._k_next, t_to)
        actions.append(SendChunk(times, pos))
        self.chunks_sent += 1
        self._k_next = k_last

    def _arrival(self, now: float, views: list):
        """None while arriving; else (outcome, message)."""
        s = self.settings
        target = self.plan.target
        axis_time = min(v.stamp for v in views)
        if axis_time >= self.plan.end_time:
            exact = all(abs(v.setpoint - target[i]) <= SETPOINT_EXACT
                        for i, v in enumerate(views))
            distance = math.sqrt(sum((v.position - target[i]) ** 2
                                     for i, v in enumerate(views)))
            if exact and distance <= self.tolerance:
                if self._settled_since is None:
                    self._settled_since = axis_time
                if axis_time - self._settled_since >= s.settle_time and self._window_done():
                    return 'succeed', self._success_message(distance)
            else:
                self._settled_since = None
        if now > self.plan.end_time + s.settle_timeout:
            return 'abort', (f'did not arrive: not at the last point within tolerance '
                             f'{self.tolerance:.3g} m {s.settle_timeout:g} s after the planned '
                             f'end ({self._show(views, target)})')
        return None

    def _window_done(self) -> bool:
        """Tell whether a profile's eq. 11 window has been seen whole (samples or states)."""
        if self.kind != PROFILE:
            return True
        if self.samples is not None:
            return self.samples.complete
        return True

    def _success_message(self, distance: float) -> str:
        if self.kind == MOVE:
            return f'arrived within {self.tolerance:.3g} m (distance {distance:.3g} m)'
        acc = self._tracking()
        return (f'profile done: RMS {acc.rms:.3g} m, max {acc.max_error:.3g} m over '
                f'{acc.count} samples; arrived within {self.tolerance:.3g} m')

    # ------------------------------------------------------------------ checks

    def _axis_problem(self, now: float, views: list) -> tuple[str, set]:
        """Say what is wrong with which axes: (the reasons joined, their indices)."""
        bad, reasons = set(), []
        heard = [v.received for v in views if v is not None]
        for i, v in enumerate(views):
            reason = axis_problem(self.names[i], v, now) or self._silence(now, i, v, heard)
            if reason:
                bad.add(i)
                reasons.append(reason)
        return '; '.join(reasons), bad

    def _silence(self, now: float, i: int, v: AxisView, heard: list) -> str:
        """Say that axis i is lost while streaming or arriving ('' if it is not)."""
        s = self.settings
        if self.phase not in ('stream', 'arrive'):
            # before the motion the stop phase waits for fresh states instead (bounded by
            # hold_wait)
            return ''
        since = max(v.received, self._resumed_at)
        silent = now - since
        # the other axes heard from since: not a stage or a machine that is slow for every
        # axis alike, so this one is lost sooner; but not within axis_timeout of a pause,
        # while the backlogs are read one after the other
        alone = max(heard) - since
        if silent > s.axis_timeout:
            why = f'(axis_timeout {s.axis_timeout:g} s)'
        elif alone > s.lone_axis_timeout and now - self._resumed_at > s.axis_timeout:
            why = f'while the other axes reported (lone_axis_timeout {s.lone_axis_timeout:g} s)'
        else:
            return ''
        return no_state_for(self.names[i], now - v.received, why)

    def _stop_done(self, v: AxisView) -> bool:
        """Whether the axis reports the job's latest stop as carried out."""
        return v.stop_stamp >= self._stop_time - STOP_STAMP_EXACT

    def _holding(self, views: list) -> bool:
        return all(v is not None and v.stamp > self._stop_time and self._stop_done(v)
                   and v.mode in (MODE_HOLDING, MODE_DISABLED) for v in views)

    def _off_plan(self, views: list) -> str:
        s = self.settings
        # only newer states: nothing new to judge in the others; the plan sampled once
        fresh = [(i, v) for i, v in enumerate(views) if v.stamp > self._last_stamp[i]]
        if not fresh:
            return ''
        planned = self.plan.sample(np.array([v.stamp for _, v in fresh]))
        for k, (i, v) in enumerate(fresh):
            self._last_stamp[i] = v.stamp
            expected = float(planned[i, k])
            deviation = v.setpoint - expected
            self.worst_plan_deviation = max(self.worst_plan_deviation, abs(deviation))
            if abs(deviation) <= s.plan_tolerance:
                self._off_since.pop(i, None)
                continue
            since = self._off_since.setdefault(i, v.stamp)
            if v.stamp - since >= s.plan_deviation_time:
                return (f'axis {self.names[i]} is off the streamed plan: setpoint '
                        f'{v.setpoint:.9g} m at t = {v.stamp:.3f} s where the plan is at '
                        f'{expected:.9g} m ({deviation:+.3g} m for {v.stamp - since:.3f} s; '
                        f'plan_tolerance {s.plan_tolerance:g} m): it refused or missed a '
                        f'chunk, its loop paused, or another command reached it')
        return ''

    def _show(self, views: list, target=None, now: float | None = None) -> str:
        parts = []
        for i, v in enumerate(views):
            if v is None:
                parts.append(f'{self.names[i]}: no state')
                continue
            text = (f'{self.names[i]}: {MODE_NAMES.get(v.mode, v.mode)}, setpoint '
                    f'{v.setpoint:.9g} m, position {v.position:.9g} m')
            if now is not None:
                text += f', latest state {now - v.stamp:.3f} s old'
                if not self._stop_done(v):
                    text += ', the stop not carried out yet'
            if target is not None:
                text += f' (last point {target[i]:.9g} m)'
            parts.append(text)
        return '; '.join(parts)

    # ------------------------------------------------------------------ eq. 11, results

    def _accumulate(self, views: list) -> None:
        plan = self.plan
        for i, v in enumerate(views):
            if v is None:
                continue
            if self.kind == PROFILE and plan is not None:
                for block in v.samples:
                    if self.samples is None:
                        self.samples = SampleTracker(self.n_axes, plan.track_start,
                                                     plan.track_end, block.period)
                    self.samples.add(i, block)
                if self.states is not None:
                    self.states.add(i, v.stamp, v.error)

    def _tracking(self):
        return self.samples if self.samples is not None else self.states

    def _feedback(self, views: list) -> Feedback:
        pos = [v.position for v in views]
        if self.kind == MOVE or self.plan is None:
            target = self.plan.target if self.plan is not None else pos
            return Feedback(pos, remaining=math.dist(pos, target))
        acc = self._tracking()
        return Feedback(pos, progress=self.plan.progress(min(v.stamp for v in views)),
                        tracking_error=math.sqrt(sum(v.error ** 2 for v in views)),
                        rms_error=acc.rms if acc is not None else 0.0)

    def _finish(self, actions: list, outcome: str, message: str, now: float, views,
                stop: list | None = None) -> None:
        if stop:
            actions.append(StopAxes(stop))
        pos = [v.position if v is not None else math.nan for v in views]
        target = self.plan.target if self.plan is not None else [math.nan] * self.n_axes
        fields = {'positions': pos, 'final_error': math.dist(pos, target),
                  'elapsed': now - (self.created if self.created is not None else now)}
        if self.kind == PROFILE:
            if self.states is not None:
                self.states.finish()
            acc = self._tracking()
            fields.update(rms_error=acc.rms if acc else 0.0,
                          max_error=acc.max_error if acc else 0.0,
                          duration=(self.plan.track_end - self.plan.track_start
                                    if self.plan is not None else 0.0),
                          samples=acc.count if acc else 0)
        if self.kind == PROFILE and outcome == 'succeed' and fields['samples'] == 0:
            outcome, message = 'abort', 'profile done but no samples for eq. 11'
        if outcome == 'succeed' and all(v is not None for v in views):
            # the last feedback before a success shows it done (progress 1, remaining 0),
            # however the feedback period fell against the arrival
            actions.append(self._feedback(views))
        self.finished = Finish(outcome, message, fields)
        self.phase = 'done'
        actions.append(self.finished)
