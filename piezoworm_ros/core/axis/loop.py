"""
The live control loop of one axis, in its own thread, paced to the wall clock.

ROS-free. :class:`AxisLoop` drives an :class:`~piezoworm_ros.core.backends.base.AxisBackend` and a
:class:`~piezoworm_ros.core.control.controller.CompositeController` and runs them at the sample
rate (10 kHz by default) in a thread of its own, never inside a ROS callback.

Timing
------
The loop's time base is ``time.monotonic() - t0`` (s), ``t0`` taken at :meth:`AxisLoop.start`;
sample ``k`` is due at ``k / sample_rate``. The thread wakes every ``batch_period``
(2 ms by default) and runs *all samples due since the last batch*, each with the reference
valid at that sample's own time (the reference is computed vectorised for the batch, then
:func:`~piezoworm_ros.core.axis.sample_batch.run_samples_per_sample` does ``read -> controller ->
write`` per sample, or the backend's own equivalent if it offers one: the simulated backend
runs it compiled). A batch that starts
more than ``LATE_AFTER`` (1 ms) after its slot counts as *late*; the largest delay is the worst
lateness. A backlog of up to ``max_lag`` (1 s) is caught up: the loop runs the
overdue samples faster than real time, at most ``max_chunk`` (10 ms of samples) per
iteration without sleeping, so the axis stays on the ROS time base (both axes of a stage
stay in step). If the loop falls further behind, it does not simulate that backlog: the
time base pauses for the excess (``t0`` and the ROS mapping shift by it; the dropped samples
are counted in ``skipped_samples``), so plant and reference both see it as time that did
not pass, with no jump in the reference; trajectory points already received then arrive
that much later. With a ``clocked`` backend (a real-time I/O link that paces the samples)
the loop does not sleep.

The mapping to ROS time is set at start (and shifts only by such gaps):
``loop_time = ros_time - ros_time_at_start`` (:meth:`AxisLoop.to_loop_time`,
:meth:`AxisLoop.to_ros_time`), with ``ros_time_at_start`` the node clock's time at loop
start, or, where the device is the ROS clock (``use_sim_time`` on an emulator in lockstep
publishing ``/clock``), the device time of the first sample. Trajectory stamps are mapped
with it.

Reference sources (one :class:`ReferenceGenerator`)
---------------------------------------------------
* hold: a constant position (startup, after a move or stop, after a fault or disable);
* setpoint: go to a position now, rate- and acceleration-limited (per-sample limiter);
* trajectory: a :class:`~piezoworm_ros.core.planning.planner.TimedProfile` on the loop time base,
  interpolated at every sample. A newer trajectory replaces the one in progress from its
  first point's time on (:meth:`TimedProfile.spliced`); before that time the old one
  continues. When the stream runs dry (after the last point) the last point is held.
  A trajectory that follows another source must start where the reference is (within
  ``join_tolerance``, 1 um: a larger step of the reference makes the supervisor switch
  clamps hard and can fault the axis), otherwise it is refused; so is one that arrives
  after its first point's time once the reference it would join has moved on by more,
  and one spliced late into the trajectory in progress that disagrees with it by more now;
* move: :func:`~piezoworm_ros.core.planning.planner.plan_move` (jerk-limited) from the reference's
  state; if the reference is moving, a :func:`plan_stop` comes first, then the move;
* stop: :func:`plan_stop` (acceleration-limited) from the reference's state, then hold;
* homing: a :class:`~piezoworm_ros.core.axis.homing.HomingSearch` from rest (see Homing).

Homing
------
:meth:`AxisLoop.home` searches for the backend's encoder index mark: the reference moves
at the homing velocity for at most the search range; every ``HOMING_STEP`` (1 ms of
samples, however long the batches) the loop hands the backend's index latch and limit switch
to the search, which turns into a stop when the mark latched. When
the axis has stopped, the backend's zero is set at the latched index position plus
``home_offset`` (:meth:`AxisBackend.set_zero`), every position from then on is in the new
frame, the axis holds where it is and :attr:`Snapshot.homed` becomes true. A stop, a fault,
disabling, a new motion command or the range exhausted ends the search without a zero,
with the reason (:attr:`Snapshot.homing`). With ``require_homing``, absolute motion
(moves, setpoints, trajectories) is refused until the axis is homed (and again after a
device lost its count: :attr:`AxisBackend.homed` false); stops and homing are allowed.

Faults
------
Following error above its limit (checked every sample), a backend error, or a stall (over
``stall_time`` the error grew above ``stall_min_error`` with no progress while the clamps
switched or the extender sat at a limit) put the loop in ``MODE_FAULT``: the extender signal
is frozen, the clamp signal goes to 0 V (the normally-clamped clamp holds, the fail-safe),
the reason is kept, and motion commands are refused until :meth:`AxisLoop.reset_fault`.

Sample stream
-------------
Every sample run is written to :attr:`AxisLoop.samples` (a
:class:`~piezoworm_ros.core.axis.sample_stream.SampleRing`, 2 s deep): reading, reference,
extender and clamp signals, engaged clamp, mode, switch count. Its index is the loop's
sample count plus the samples skipped by pauses of the time base, so stream sample ``i``
is at ROS time :meth:`AxisLoop.time_ns` ``(i)`` and a pause shows as a gap;
:attr:`Snapshot.index` is the index of the snapshot's sample (its ROS time is the stamp).

Threads: every command (move, setpoint, ...) is executed by the loop thread at the start of
the next batch; the caller waits for it (a few ms) and gets its result or its exception.
:meth:`AxisLoop.snapshot` and :meth:`AxisLoop.stats` return immutable objects replaced
once per batch, so readers never block the loop.

"""

from __future__ import annotations

from dataclasses import dataclass, replace
import math
import threading
import time
from typing import Any, Callable

import numpy as np
from piezoworm_ros.core.axis.homing import FAILED, HOMED, HomingSearch, HomingSettings, SEARCHING
from piezoworm_ros.core.axis.sample_batch import RECORD_ROWS, run_samples_per_sample, SampleBatches
from piezoworm_ros.core.axis.sample_stream import SampleRing
from piezoworm_ros.core.backends.base import ACTIVE, AxisBackend
from piezoworm_ros.core.control.controller import CompositeController, controller_step
from piezoworm_ros.core.errors import BackendError, finite_float, ParameterError, PiezowormError
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.core.model.simulation import engaged_clamp
from piezoworm_ros.core.planning.planner import (MoveLimits, plan_move, plan_stop, PlanningError,
                                                 TimedProfile)

# Modes (equal to piezoworm_interfaces/AxisState MODE_*).
MODE_DISABLED = 0
MODE_HOLDING = 1
MODE_TRACKING = 2
MODE_MOVING = 3
MODE_FAULT = 4

MODE_NAMES = {MODE_DISABLED: 'disabled', MODE_HOLDING: 'holding', MODE_TRACKING: 'tracking',
              MODE_MOVING: 'moving', MODE_FAULT: 'fault'}


def ros_to_loop_time(ros_time_at_start: float, ros_seconds: float,
                     nanoseconds: int = 0) -> float:
    """
    Convert a ROS time, ``ros_seconds`` (s) plus ``nanoseconds``, to a loop's time base.

    Pass a stamp as its two fields (``sec``, ``nanosec``): the difference is then taken
    before any sum near 1.8e9 s is rounded to a float (0.24 us steps), so streamed points
    keep their spacing exactly.
    """
    whole = math.floor(ros_time_at_start)
    return (ros_seconds - whole) + (nanoseconds * 1e-9 - (ros_time_at_start - whole))


def check_not_ended(end_time: float, now: float) -> None:
    """Refuse a trajectory that ends at ``end_time`` before ``now`` (loop time, s)."""
    if end_time < now:
        raise PlanningError(f'trajectory ends at t = {end_time:.6g} s, before now '
                            f'({now:.6g} s on the loop time base)')


class MotionRefused(PiezowormError):
    """A motion command cannot be executed now (fault, disabled, bad input)."""


#: Why homing is refused while the reference moves.
HOMING_WHILE_MOVING = 'axis is moving: stop it (or let the motion end) before homing'


def not_homed_reason(axis: str) -> str:
    """Why absolute motion is refused on an axis that must be homed first."""
    return f'axis {axis} is not homed: call ~/home first (require_homing)'


@dataclass(frozen=True)
class LoopLimits:
    """Limits of the live loop (SI units); validated on construction."""

    travel_min: float = -25e-3
    travel_max: float = 25e-3
    max_velocity: float = 1e-3
    max_acceleration: float = 0.05
    max_jerk: float = 5.0
    following_error_limit: float = 20e-6
    stall_time: float = 0.1
    stall_min_error: float = 1e-6
    join_tolerance: float = 1e-6

    def __post_init__(self) -> None:
        for name in ('travel_min', 'travel_max', 'max_velocity', 'max_acceleration',
                     'max_jerk', 'following_error_limit', 'stall_time', 'stall_min_error',
                     'join_tolerance'):
            finite_float(name, getattr(self, name))
        if not self.travel_min < self.travel_max:
            raise ParameterError(f'travel_min ({self.travel_min:g} m) must be below '
                                 f'travel_max ({self.travel_max:g} m)')
        for name in ('max_velocity', 'max_acceleration', 'max_jerk', 'following_error_limit',
                     'stall_time', 'stall_min_error', 'join_tolerance'):
            if getattr(self, name) <= 0.0:
                raise ParameterError(f'{name}: must be > 0, got {getattr(self, name)!r}')

    def move_limits(self, max_velocity: float | None = None) -> MoveLimits:
        """Planner limits, optionally with a lower velocity."""
        return MoveLimits(max_velocity or self.max_velocity, self.max_acceleration,
                          self.max_jerk)

    def check_position(self, name: str, value: Any) -> float:
        """``value`` as a finite float inside the travel, or ParameterError."""
        v = finite_float(name, value)
        if not self.travel_min <= v <= self.travel_max:
            raise ParameterError(f'{name}: {v:.9g} m is outside the travel limits '
                                 f'[{self.travel_min:.9g}, {self.travel_max:.9g}] m')
        return v


@dataclass(frozen=True)
class HomingStatus:
    """
    The last homing run of an axis: its id, phase, and once ended, its outcome.

    ``phase`` is one of :mod:`~piezoworm_ros.core.axis.homing`'s ``SEARCHING``, ``STOPPING``,
    ``HOMED``, ``FAILED``; ``index_position`` (m, in the frame before homing) is nan until
    the mark latched; ``message`` says what happened (or why it failed).
    """

    homing_id: int
    phase: str
    index_position: float = math.nan
    message: str = ''

    @property
    def done(self) -> bool:
        return self.phase in (HOMED, FAILED)

    @property
    def success(self) -> bool:
        return self.phase == HOMED


@dataclass(frozen=True)
class HomingTicket:
    """A started homing run: its id (see :attr:`HomingStatus.homing_id`), start (loop time)."""

    homing_id: int
    start_time: float


@dataclass(frozen=True)
class Snapshot:
    """State of the loop after its last batch (SI units; volts for signals)."""

    time: float = 0.0
    position: float = 0.0
    setpoint: float = 0.0
    error: float = 0.0
    velocity: float = 0.0
    extender_signal: float = 0.0
    clamp_signal: float = 0.0
    engaged_clamp: int = 0
    switch_count: int = 0
    mode: int = MODE_HOLDING
    fault: str = ''
    enabled: bool = True
    move_id: int = 0
    move_settled: bool = False
    backend_status: str = 'ok'
    running: bool = False
    index: int = 0                   # stream index of this sample (see AxisLoop.samples)
    homed: bool = False              # the zero is referenced, or homing is not required
    homing: HomingStatus | None = None   # the last homing run (None: none since start)


@dataclass(frozen=True)
class LoopStats:
    """Timing of the loop. Rates in Hz, times in s."""

    nominal_rate: float = 0.0
    achieved_rate: float = 0.0      # samples run per wall-clock second over the last ~1 s
    samples: int = 0
    batches: int = 0
    late_batches: int = 0
    worst_lateness: float = 0.0
    skipped_samples: int = 0
    elapsed: float = 0.0             # wall-clock time since start
    window_late_batches: int = 0     # late batches in the last ~1 s (wall clock) window
    window_worst_lateness: float = 0.0


class _Chain:
    """MoveProfiles one after the other (a stop, then a move)."""

    def __init__(self, *profiles: Any) -> None:
        self.profiles = profiles
        self.end_time = profiles[-1].end_time
        self.end_position = profiles[-1].end_position

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float)
        pos, vel, acc = (np.array(a, dtype=float) for a in self.profiles[0].sample(t))
        for prof in self.profiles[1:]:
            mask = t >= prof.start_time
            if np.any(mask):
                p, v, a = prof.sample(t[mask])
                pos[mask], vel[mask], acc[mask] = p, v, a
        return pos, vel, acc


HOLD, SETPOINT, PROFILE, TRAJECTORY = 'hold', 'setpoint', 'profile', 'trajectory'
#: How much of a streamed trajectory's past the reference keeps (state_at looks 1 ms back), s.
TRAJECTORY_MEMORY = 0.1
#: s behind its slot beyond which a batch counts as late (``late_batches``), whatever the
#: batch period: the lateness a hardware loop would have to keep under
LATE_AFTER = 1e-3
#: s of samples between two looks at the index latch and the limit switch while homing,
#: whatever the batch period: the search reacts within that much travel
HOMING_STEP = 1e-3


class ReferenceGenerator:
    """All reference sources of one axis; sampled by the loop thread only."""

    def __init__(self, position: float, limits: LoopLimits, sample_time: float) -> None:
        self.kind = HOLD
        self.hold_position = float(position)
        self.limits = limits
        self.sample_time = sample_time
        self.profile: Any = None          # MoveProfile or _Chain
        self.trajectory: TimedProfile | None = None
        self.pending: TimedProfile | None = None   # trajectory waiting for its first time
        self.sp_pos = self.sp_vel = self.sp_target = 0.0
        self.sp_vmax = limits.max_velocity
        self.last = float(position)

    # -- what the reference is doing at time t ------------------------------------------
    def state_at(self, t: float) -> tuple[float, float, float]:
        """Return the reference (position, velocity, acceleration) at loop time ``t``."""
        if self.kind == PROFILE:
            p, v, a = self.profile.sample(np.array([t]))
            return float(p[0]), float(v[0]), float(a[0])
        if self.kind == TRAJECTORY:
            h = 1e-3
            p = self.trajectory.sample(np.array([t - h, t, t + h]))[0]
            return float(p[1]), float((p[2] - p[0]) / (2 * h)), \
                float((p[2] - 2 * p[1] + p[0]) / h ** 2)
        if self.kind == SETPOINT:
            return self.sp_pos, self.sp_vel, 0.0
        return self.hold_position, 0.0, 0.0

    @property
    def mode(self) -> int:
        if self.kind == PROFILE:
            return MODE_MOVING
        if self.kind in (TRAJECTORY, SETPOINT) or self.pending is not None:
            return MODE_TRACKING
        return MODE_HOLDING

    # -- source changes (loop thread) ----------------------------------------------------
    def hold(self, position: float) -> None:
        self.kind, self.hold_position = HOLD, float(position)
        self.last = self.hold_position
        self.profile = self.trajectory = self.pending = None

    def _moving_state(self, t: float) -> tuple[float, float, float]:
        p, v, a = self.state_at(t)
        if abs(v) < 1e-12:
            v = 0.0
        return p, v, a

    def move(self, t: float, target: float, limits: MoveLimits) -> Any:
        p, v, a = self._moving_state(t)
        if v != 0.0:
            stop = plan_stop(p, v, a, limits, t)
            prof = _Chain(stop, plan_move(stop.end_position, target, limits, stop.end_time))
        else:
            prof = plan_move(p, target, limits, t)
        self.kind, self.profile = PROFILE, prof
        self.trajectory = self.pending = None
        return prof

    def follow(self, profile: Any) -> None:
        """
        Follow ``profile``, then hold where it ends.

        ``profile`` is anything with ``sample``, ``end_time``, ``end_position``, e.g. a
        homing search.
        """
        self.kind, self.profile = PROFILE, profile
        self.trajectory = self.pending = None

    def stop(self, t: float, limits: MoveLimits) -> Any:
        p, v, a = self._moving_state(t)
        prof = plan_stop(p, v, a, limits, t)
        self.kind, self.profile = PROFILE, prof
        self.trajectory = self.pending = None
        return prof

    def setpoint(self, t: float, target: float, max_velocity: float) -> None:
        p, v, _ = self._moving_state(t)
        if self.kind != SETPOINT:
            self.sp_pos, self.sp_vel = p, v
        self.kind, self.sp_target, self.sp_vmax = SETPOINT, float(target), max_velocity
        self.profile = self.trajectory = self.pending = None

    def add_trajectory(self, t: float, newer: TimedProfile, jump_limit: float) -> None:
        if self.kind == TRAJECTORY:
            # the past beyond TRAJECTORY_MEMORY is dropped (splicing stays O(chunk))
            spliced = self.trajectory.spliced(newer, t - TRAJECTORY_MEMORY)
            if newer.start_time < t:
                # it arrived after its first point: the splice moves the reference at once
                # by what the two disagree on now (nothing for a late chunk of one plan)
                self._check_join(t, t, spliced, newer, jump_limit)
            self.trajectory = spliced
            return
        if self.pending is not None:
            newer = self.pending.spliced(newer)
        t_switch = max(t, newer.start_time)
        self._check_join(t, t_switch, newer, newer, jump_limit)
        if newer.start_time <= t:
            self.kind, self.trajectory = TRAJECTORY, newer
            self.profile = None
            self.pending = None
        else:
            self.pending = newer

    def _check_join(self, t: float, t_switch: float, joined: TimedProfile,
                    newer: TimedProfile, jump_limit: float) -> None:
        """Refuse ``newer`` if ``joined`` steps the reference by more than ``jump_limit``."""
        p_now = self.state_at(t_switch)[0] if t_switch > t else self.state_at(t)[0]
        jump = abs(float(joined.sample(t_switch)[0]) - p_now)
        if jump > jump_limit:
            late = f' (it arrived {t - newer.start_time:.3g} s after its first point)' if (
                newer.start_time < t) else ''
            raise PlanningError(
                f'trajectory starts {jump:.3g} m away from the reference ({p_now:.9g} m) at '
                f't = {t_switch:.6g} s{late}; more than join_tolerance {jump_limit:.3g} m')

    # -- sampling --------------------------------------------------------------------------
    def sample(self, times: np.ndarray) -> list[float]:
        """Return the reference at each sample time of a batch (loop thread)."""
        if self.pending is not None and times[-1] >= self.pending.start_time:
            split = int(np.searchsorted(times, self.pending.start_time))
            first = self.sample(times[:split]) if split > 0 else []
            self.kind, self.trajectory, self.pending = TRAJECTORY, self.pending, None
            self.profile = None
            return first + self.sample(times[split:])
        kind = self.kind
        if kind == HOLD:
            out = [self.hold_position] * len(times)
        elif kind == PROFILE:
            prof = self.profile
            pos = prof.sample(times)[0]
            out = pos.tolist()
            if times[-1] >= prof.end_time:
                self.hold(prof.end_position)
        elif kind == TRAJECTORY:
            traj = self.trajectory
            out = traj.sample(times)[0].tolist()
            if times[-1] >= traj.end_time:
                self.hold(float(traj.positions[-1, 0]))   # the stream ran dry
        else:
            out = self._limit(len(times))
        if out:
            self.last = out[-1]
        return out

    def _limit(self, n: int) -> list[float]:
        """Rate- and acceleration-limited approach to the setpoint, one step per sample."""
        p, v, target = self.sp_pos, self.sp_vel, self.sp_target
        vmax, amax, dt = self.sp_vmax, self.limits.max_acceleration, self.sample_time
        dv = amax * dt
        out = [0.0] * n
        for i in range(n):
            d = target - p
            if abs(d) <= abs(v) * dt + 0.5 * dv * dt and abs(v) <= dv:
                p, v = target, 0.0
            else:
                v_des = math.copysign(min(vmax, math.sqrt(2.0 * amax * abs(d))), d)
                v_new = v + min(max(v_des - v, -dv), dv)
                p += 0.5 * (v + v_new) * dt
                v = v_new
            out[i] = p
        self.sp_pos, self.sp_vel = p, v
        if p == target and v == 0.0:
            self.hold(target)
        return out


@dataclass(frozen=True)
class MoveTicket:
    """A started move: its id (see ``Snapshot.move_id``) and planned times (loop time)."""

    move_id: int
    start_time: float
    end_time: float


@dataclass
class _Move:
    move_id: int
    target: float
    tolerance: float
    settle_time: float
    end_time: float
    settle_start: float | None = None
    settled: bool = False


class AxisLoop:
    """
    Live control loop of one axis (see the module docstring).

    Parameters
    ----------
    backend : AxisBackend
        Configured backend (one whose settings are the ``params`` themselves, as the
        simulated one's, is configured here if need be); the loop activates it.
    params : AxisParameters
        Sample rate, controller and supervisor.
    limits : LoopLimits
        Travel, default move limits, following-error and stall limits.
    batch_period : float
        Wall-clock period of the batches (s).
    max_lag : float
        Backlog that is caught up (s); beyond it the time base pauses for the excess.
    max_chunk : float
        Most samples run in one iteration while catching up (s of samples).
    clock : callable
        Monotonic clock (s).
    sample_memory : float
        How much of the sample stream :attr:`samples` keeps for its readers (s).
    sample_buffer : writable buffer, optional
        Where the stream lives (a shared-memory block for readers in another process; at
        least ``ring_nbytes(round(sample_memory * sample_rate))`` bytes).
    on_batch : callable, optional
        Called by the loop thread after every batch (and after start and stop), e.g. to
        publish :meth:`snapshot` and :meth:`stats` to another process.
    require_homing : bool
        Refuse absolute motion until :meth:`home` succeeded (see Homing in the module
        docstring); without it the axis counts as homed when its backend does.

    """

    def __init__(self, backend: AxisBackend, params: AxisParameters,
                 limits: LoopLimits | None = None, batch_period: float = 2e-3,
                 max_lag: float = 1.0, max_chunk: float = 0.01,
                 clock: Callable[[], float] = time.monotonic, name: str = 'axis',
                 sample_memory: float = 2.0, sample_buffer=None,
                 on_batch: Callable[[], None] | None = None,
                 require_homing: bool = False) -> None:
        self.backend = backend
        self.params = params
        self.limits = limits or LoopLimits()
        self.name = name
        self.batch_period = float(batch_period)
        self.max_lag = float(max_lag)
        self.max_chunk = float(max_chunk)
        self.clock = clock
        self.sample_time = params.sample_time
        if backend.lifecycle_state == 'unconfigured':
            if not isinstance(params, backend.settings_type):
                raise BackendError('backend is not configured')
            backend.configure(params, params.sample_rate)
        if isinstance(backend, SampleBatches):   # the backend's own fast path
            self._run_samples = backend.run_samples
        else:
            def generic(*args):
                return run_samples_per_sample(backend, *args)
            self._run_samples = generic
        self.controller = CompositeController(params.regulator, params.supervisor,
                                              params.sample_time)
        self._fail_safe_clamp = params.supervisor.signal_min
        self._ref = ReferenceGenerator(0.0, self.limits, self.sample_time)
        self._k = 0
        self._t0 = 0.0
        self._wall0 = 0.0
        self._ros_t0 = 0.0
        self._thread: threading.Thread | None = None
        self._stop_event = threading.Event()
        self._cmd_lock = threading.Lock()
        self._commands: list[tuple[Callable[[float], Any], threading.Event, list]] = []
        self._fault = ''
        self._enabled = True
        self._move: _Move | None = None
        self._move_counter = 0
        self._stall: tuple[float, float, float, int] | None = None
        self._stall_saturated = False
        self._velocity = 0.0
        self._last_mean: float | None = None
        self._last_m = 0.0
        self._snapshot = Snapshot()
        self._stats = LoopStats(nominal_rate=params.sample_rate)
        self._late = 0
        self._worst = 0.0
        self._skipped = 0
        self._batches = 0
        self._win = (0.0, 0)
        self._rate = 0.0
        #: Every sample run, numbered on the ROS time grid (see :meth:`time_ns`).
        self.samples = SampleRing(max(1, int(round(sample_memory * params.sample_rate))),
                                  sample_buffer)
        self._index_offset = 0   # stream index minus loop sample count (pauses, restarts)
        self.on_batch = on_batch
        self._last_clamp_v = 0.0
        self.require_homing = bool(require_homing)
        self._homed_here = False     # home() succeeded (the backend may forget it: reboot)
        self._homing: HomingSearch | None = None      # the search in progress
        self._homing_status: HomingStatus | None = None
        self._homing_counter = 0
        self._record = np.zeros((RECORD_ROWS,
                                 max(1, int(round(self.max_chunk / self.sample_time)),
                                     int(round(self.batch_period / self.sample_time)))))

    # ------------------------------------------------------------------ time base
    @property
    def ros_time_at_start(self) -> float:
        """ROS time (s) that corresponds to loop time 0."""
        return self._ros_t0

    def now(self) -> float:
        """Return the current loop time (s)."""
        return self.clock() - self._t0

    def to_loop_time(self, ros_seconds: float, nanoseconds: int = 0) -> float:
        """
        Map a ROS time, ``ros_seconds`` (s) plus ``nanoseconds``, to the loop's time base.

        See :func:`ros_to_loop_time`.
        """
        return ros_to_loop_time(self._ros_t0, ros_seconds, nanoseconds)

    def to_ros_time(self, loop_seconds: float) -> float:
        """Map a loop time (s) to ROS time."""
        return loop_seconds + self._ros_t0

    def stream_index(self, k: int) -> int:
        """
        Stream index of the loop's sample ``k``: ``k`` plus the samples skipped so far.

        The stream numbers samples on the ROS time grid (sample ``i`` at
        :meth:`time_ns` ``(i)``), so a pause of the time base is a jump of the index.
        """
        return k + self._index_offset

    def time_ns(self, index: int) -> int:
        """ROS time (ns) of stream sample ``index``; the stamp of ``~/state`` and the stream."""
        return self.samples.time_ns(index)

    # ------------------------------------------------------------------ lifecycle
    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def warm_up(self) -> None:
        """Compile the controller and backend kernels (numba; ~10 s the first time)."""
        controller_step(self.controller.state.copy(), self.controller.params, 0.0, 0.0)
        self.backend.warm_up()

    def start(self, ros_time_at_start: float | Callable[[], float | None] = 0.0) -> None:
        """
        Activate the backend, hold the current position and start the thread.

        ``ros_time_at_start`` is the ROS time (s) of loop time 0, or a clock to read it
        from; a clock is read right after the first sample (after warm-up and activation,
        which take a while), so that loop time and ROS time agree. A clock that gives None
        (a device clock without a sample) faults the axis.
        """
        if self.running:
            raise BackendError('loop already running')
        self.warm_up()
        self._begin(ros_time_at_start)
        self._stop_event.clear()
        self._thread = threading.Thread(target=self._run, name=f'axis_loop_{self.name}',
                                        daemon=True)
        self._thread.start()

    def step(self, samples: int) -> Snapshot:
        """
        Run ``samples`` samples now in the calling thread, on the loop's sample time.

        For offline use and tests on made-up time: no thread, no wall clock; commands
        (:meth:`move_to`, :meth:`home`, ...) called between steps apply at once. The first
        call activates the backend and holds where the axis is (as :meth:`start`, with
        ROS time 0 at loop time 0). Returns the snapshot after the last batch.
        """
        if self.running:
            raise BackendError('step: the loop thread is running; stop it first')
        if self.backend.lifecycle_state != ACTIVE:
            self._begin(0.0)
        per_batch = max(1, int(round(self.batch_period / self.sample_time)))
        left = int(samples)
        while left > 0:
            n = min(per_batch, left)
            self._batch(n)
            left -= n
        return self._snapshot

    def _begin(self, ros_time_at_start: float | Callable[[], float | None]) -> None:
        """Activate the backend, set the time bases, hold where the axis is."""
        if self.backend.lifecycle_state != ACTIVE:
            self.backend.activate()
        # the first sample (loop time 0) first: a clocked backend's read waits for the
        # device's next tick, and a clock given as a callable (the device's own, or the
        # wall clock) is read for that instant
        fault = ''
        try:
            latched = self.backend.read(0.0)
            position = latched.position
            self._last_clamp_v = self._clamp_voltage(latched.clamp_voltage,
                                                     self.controller.clamp_signal)
        except BackendError as exc:
            position = 0.0
            fault = f'backend: {exc}'
        ros_t0 = ros_time_at_start() if callable(ros_time_at_start) else ros_time_at_start
        if ros_t0 is None or not math.isfinite(ros_t0):
            fault = fault or 'no time for the first sample (the device clock gave none)'
            ros_t0 = 0.0
        self._ros_t0 = float(ros_t0)
        self._t0 = self.clock()
        ring = self.samples
        if ring.end_index == 0:
            ring.set_time_base(round(self._ros_t0 * 1e9), self.sample_time)
            self._index_offset = 0
        else:   # a restart continues the stream's grid: the time stopped is a gap
            since = (round(self._ros_t0 * 1e9) - ring.time_ns(0)) * 1e-9 / self.sample_time
            self._index_offset = max(ring.end_index, math.ceil(since))
        self._wall0 = self._t0
        self._k = 0
        if fault:
            self._enter_fault(fault, 0.0)
        self._ref.hold(position)
        self._last_m = position
        self._publish(0.0, position, position, 0)
        if self.on_batch is not None:
            self.on_batch()

    def stop(self, timeout: float = 1.0) -> None:
        """Stop the thread, write the fail-safe (clamp 0 V) and deactivate the backend."""
        self._stop_event.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self._thread = None
        self._end_homing(self._k * self.sample_time, 'axis loop stopped')
        if self.backend.lifecycle_state == ACTIVE:
            self.write_fail_safe()
            self.backend.deactivate()
        self._snapshot = replace(self._snapshot, running=False)
        if self.on_batch is not None:
            self.on_batch()

    def write_fail_safe(self) -> None:
        """
        Write the fail-safe now (clamp 0 V, extender held); the thread ends after this batch.

        Callable from the loop thread itself (``on_batch``) too. :meth:`stop` follows.
        """
        self._stop_event.set()
        if self.backend.lifecycle_state == ACTIVE:
            try:
                self.backend.write(self.now(), self.controller.extender_signal,
                                   self._fail_safe_clamp)
            except BackendError:
                pass

    # ------------------------------------------------------------------ reading
    def snapshot(self) -> Snapshot:
        """State after the last batch (thread-safe, never blocks)."""
        return self._snapshot

    def stats(self) -> LoopStats:
        """Return the timing statistics (thread-safe, never blocks)."""
        return self._stats

    # ------------------------------------------------------------------ commands
    def _call(self, fn: Callable[[float], Any], timeout: float = 2.0) -> Any:
        """Run ``fn(t_batch)`` in the loop thread at the next batch; return its result."""
        if not self.running:
            return fn(self._k * self.sample_time)
        done = threading.Event()
        box: list = []
        with self._cmd_lock:
            self._commands.append((fn, done, box))
        if not done.wait(timeout):
            raise BackendError(f'axis loop {self.name} did not answer within {timeout:g} s')
        if box and isinstance(box[0], BaseException):
            raise box[0]
        return box[0] if box else None

    def _check_motion(self, absolute: bool = True) -> None:
        """Raise MotionRefused unless the axis may move now (``absolute``: to a position)."""
        if self._fault:
            raise MotionRefused(f'axis is in fault ({self._fault}); call reset_fault first')
        if not self._enabled:
            raise MotionRefused('axis is disabled; enable it first')
        if absolute and self.require_homing and not self._is_homed():
            raise MotionRefused(not_homed_reason(self.name))

    def _is_homed(self) -> bool:
        return self.backend.homed and (self._homed_here or not self.require_homing)

    @property
    def homed(self) -> bool:
        """Whether the axis' zero is referenced (or homing not required and the backend's is)."""
        return self._is_homed()

    def home(self, direction: int = 1, settings: HomingSettings | None = None) -> HomingTicket:
        """
        Start a search for the index mark from rest (see Homing); returns its ticket.

        ``direction`` is +1 or -1; ``settings`` the velocity (at most the axis'
        ``max_velocity``), acceleration, search range and ``home_offset``. Follow it in
        :attr:`Snapshot.homing`. Raises MotionRefused in fault, disabled, while the axis
        moves, or if the backend has no index; ParameterError for bad input.
        """
        if direction not in (1, -1):
            raise ParameterError(f'direction: must be +1 or -1, got {direction!r}')
        settings = settings if settings is not None else HomingSettings()
        if not isinstance(settings, HomingSettings):
            raise ParameterError(f'settings: expected HomingSettings, got {settings!r}')
        if settings.velocity > self.limits.max_velocity:
            raise ParameterError(f'homing velocity {settings.velocity:g} m/s exceeds the axis '
                                 f'limit max_velocity {self.limits.max_velocity:g} m/s')

        def apply(t: float) -> HomingTicket:
            self._check_motion(absolute=False)
            p, v, _ = self._ref.state_at(t)
            if abs(v) > 1e-12 or self._ref.pending is not None:
                raise MotionRefused(HOMING_WHILE_MOVING)
            try:
                if self.backend.index_latched:
                    self.backend.rearm_index()
            except BackendError as exc:
                raise MotionRefused(f'cannot home: {exc}') from None
            search = HomingSearch(p, t, direction, settings)
            self._move = None
            self._ref.follow(search)
            self._homing = search
            self._homing_counter += 1
            self._homing_status = HomingStatus(self._homing_counter, SEARCHING)
            return HomingTicket(self._homing_counter, t)
        return self._call(apply)

    def _end_homing(self, t: float, reason: str) -> None:
        """End the search in progress (if any) without a zero, with ``reason``."""
        search = self._homing
        if search is None:
            return
        search.abort(t, reason)
        self._homing = None
        self._homing_status = replace(self._homing_status, phase=FAILED,
                                      index_position=search.index_position, message=reason)

    def _step_homing(self, t: float) -> None:
        """Hand the index latch to the search; on success set the zero there (loop thread)."""
        search = self._homing
        backend = self.backend
        negative, positive = backend.limit_switches
        search.update(t, backend.index_latched, backend.index_position,
                      positive if search.direction > 0 else negative)
        status = replace(self._homing_status, phase=search.phase,
                         index_position=search.index_position)
        if search.done:
            self._homing = None
            result = search.result
            status = replace(status, message=result.message)
            if result.success:
                try:
                    backend.set_zero(result.zero)
                except BackendError as exc:
                    status = replace(status, phase=FAILED, message=f'cannot set the zero: {exc}')
                else:
                    self._shift_frame(t, result.zero)
                    self._homed_here = True
        self._homing_status = status

    def _shift_frame(self, t: float, zero: float) -> None:
        """Positions are now ``old - zero``: hold where the axis is, in the new frame."""
        self._ref.hold(self._ref.state_at(t)[0] - zero)
        self.controller.shift_frame(-zero)
        self._last_m -= zero
        if self._last_mean is not None:
            self._last_mean -= zero
        self._stall = None

    def move_to(self, target: float, max_velocity: float | None = None,
                tolerance: float = 50e-9, settle_time: float = 0.02) -> 'MoveTicket':
        """
        Start a jerk-limited point-to-point move; returns its id, start and end time.

        The move is settled (``snapshot().move_settled``) once the profile has ended and
        the batch-mean error stayed within ``tolerance`` for ``settle_time``.
        """
        target = self.limits.check_position('target', target)
        tolerance = finite_float('tolerance', tolerance)
        settle_time = finite_float('settle_time', settle_time)
        if tolerance <= 0.0:
            raise ParameterError(f'tolerance: must be > 0, got {tolerance!r} m')
        if settle_time < 0.0:
            raise ParameterError(f'settle_time: must be >= 0, got {settle_time!r} s')
        if max_velocity is not None:
            max_velocity = finite_float('max_velocity', max_velocity)
            if max_velocity <= 0.0:
                raise ParameterError(f'max_velocity: must be > 0, got {max_velocity!r} m/s')
            if max_velocity > self.limits.max_velocity:
                raise ParameterError(
                    f'max_velocity: {max_velocity:g} m/s exceeds the axis limit '
                    f'{self.limits.max_velocity:g} m/s')

        def apply(t: float) -> MoveTicket:
            self._check_motion()
            self._end_homing(t, 'superseded by a move')
            prof = self._ref.move(t, target, self.limits.move_limits(max_velocity))
            self._move_counter += 1
            self._move = _Move(self._move_counter, target, tolerance, settle_time,
                               prof.end_time)
            return MoveTicket(self._move_counter, t, prof.end_time)
        return self._call(apply)

    def set_setpoint(self, position: float) -> None:
        """Go to ``position`` now, rate- and acceleration-limited."""
        position = self.limits.check_position('setpoint', position)

        def apply(t: float) -> None:
            self._check_motion()
            self._end_homing(t, 'superseded by a setpoint')
            self._move = None
            self._ref.setpoint(t, position, self.limits.max_velocity)
        self._call(apply)

    def send_trajectory(self, times: Any, positions: Any) -> None:
        """Stream a trajectory: ``times`` on the loop time base (s), ``positions`` (m)."""
        lim = self.limits
        pos = np.asarray(positions, dtype=float).reshape(-1, 1)
        # Checked: finite, strictly increasing, travel, max_velocity (with 1e-4 to spare:
        # a sender that plans at the limit sends times to the nanosecond, which is 1e-5 of
        # a 0.1 ms point spacing). The acceleration of a streamed trajectory is the
        # sender's business (finite differences of sparse chunks would refuse good
        # joins), hence the practically infinite acceleration.
        profile = TimedProfile(np.asarray(times, dtype=float), pos,
                               limits=[MoveLimits(lim.max_velocity * (1 + 1e-4), 1e12)],
                               travel=[(lim.travel_min, lim.travel_max)],
                               axis_names=[self.name])

        def apply(t: float) -> None:
            self._check_motion()
            check_not_ended(profile.end_time, t)
            self._move = None
            self._ref.add_trajectory(t, profile, lim.join_tolerance)
            self._end_homing(t, 'superseded by a trajectory')
        self._call(apply)

    def stop_motion(self) -> int:
        """
        Stop under control (acceleration-limited), then hold.

        Returns the stream index of the first sample run under the stop: a snapshot with an
        :attr:`Snapshot.index` at or above it shows the stop's effect.
        """
        def apply(t: float) -> int:
            self._move = None
            self._end_homing(t, 'stopped')
            if not self._fault and self._enabled:
                self._ref.stop(t, self.limits.move_limits())
            return self.stream_index(self._k)
        return self._call(apply)

    def set_enabled(self, enabled: bool) -> None:
        """Enable (hold where the axis is) or disable (freeze, clamp 0 V)."""
        def apply(t: float) -> None:
            enabled_ = bool(enabled)
            if enabled_ == self._enabled:
                return
            self._enabled = enabled_
            self._move = None
            self._end_homing(t, 'axis disabled')
            m = self._last_m
            self._ref.hold(m)
            if self._fault:
                return
            if enabled_:
                self.controller.resume(m, m)
            else:
                self.controller.freeze(self._fail_safe_clamp)
        self._call(apply)

    def reset_fault(self) -> str:
        """
        Clear the fault and hold where the axis is; returns a message.

        Raises MotionRefused if the backend still reports an error.
        """
        def apply(t: float) -> str:
            if not self._fault:
                return 'no fault to reset'
            status = self.backend.clear_error()
            if not status.ok:
                raise MotionRefused(f'backend still in error: {status.reason}')
            old = self._fault
            self._fault = ''
            self._stall = None
            m = self._last_m
            try:
                m = self.backend.read(t).position
            except BackendError as exc:
                self._fault = f'backend: {exc}'
                raise MotionRefused(self._fault) from None
            self._ref.hold(m)
            if self._enabled:
                self.controller.resume(m, m)
            return f'fault reset (was: {old}); holding at {m:.9g} m'
        return self._call(apply)

    def trigger_fault(self, reason: str) -> None:
        """Put the axis in fault from outside (e.g. the node's watchdog)."""
        self._call(lambda t: self._enter_fault(str(reason), t))

    def set_limits(self, limits: LoopLimits) -> None:
        """Replace the limits (applied at the next batch)."""
        def apply(t: float) -> None:
            self.limits = limits
            self._ref.limits = limits
        self._call(apply)

    def set_controller_parameters(self, params: AxisParameters) -> None:
        """Take over new regulator/supervisor coefficients without a jump."""
        def apply(t: float) -> None:
            new = CompositeController(params.regulator, params.supervisor,
                                      params.sample_time)
            new.take_over(self.controller, self._ref.last, self._last_m)
            self.controller = new
            self.params = params
            self._fail_safe_clamp = params.supervisor.signal_min
        self._call(apply)

    # ------------------------------------------------------------------ loop thread
    def _enter_fault(self, reason: str, t: float) -> None:
        if self._fault:
            return
        self._fault = reason
        self._move = None
        self._end_homing(t, f'fault: {reason}')
        self._stall = None
        self.controller.freeze(self._fail_safe_clamp)
        self._ref.hold(self._last_m)

    def _run_commands(self, t: float) -> None:
        with self._cmd_lock:
            commands, self._commands = self._commands, []
        for fn, done, box in commands:
            try:
                box.append(fn(t))
            except BaseException as exc:   # handed to the caller
                box.append(exc)
            done.set()

    def _run(self) -> None:
        ts = self.sample_time
        bp = self.batch_period
        per_batch = max(1, int(round(bp / ts)))
        clocked = self.backend.clocked
        max_lag_samples = max(per_batch, int(round(self.max_lag / ts)))
        max_chunk = max(per_batch, int(round(self.max_chunk / ts)))
        next_wake = bp
        win_t, win_k, win_late = self.clock(), self._k, 0
        self._worst_window = 0.0
        self._win_result = (0, 0.0)
        try:
            while not self._stop_event.is_set():
                now = self.now()
                if not clocked:
                    if now < next_wake:
                        time.sleep(next_wake - now)
                        now = self.now()
                    lateness = now - next_wake
                    if lateness > self._worst:
                        self._worst = lateness
                    if lateness > self._worst_window:
                        self._worst_window = lateness
                    if lateness > LATE_AFTER:
                        self._late += 1
                    next_wake += bp
                    if next_wake <= now:
                        next_wake = (math.floor(now / bp) + 1) * bp
                    last_due = int(now / ts)
                    n = last_due - self._k + 1
                    if n <= 0:
                        continue
                    if n > max_lag_samples:
                        # Far behind: pause the time base for the excess instead of
                        # simulating it (or jumping the reference): loop time, and with it
                        # the ROS mapping, shifts by the gap.
                        skip = n - max_lag_samples
                        gap = skip * ts
                        self._t0 += gap
                        self._ros_t0 += gap
                        next_wake -= gap
                        now -= gap
                        self._skipped += skip
                        self._index_offset += skip
                        n = max_lag_samples
                    if n > max_chunk:
                        n = max_chunk          # catch up over the next iterations
                        next_wake = now        # ... without sleeping
                else:
                    n = per_batch
                try:
                    self._batch(n)
                except Exception as exc:   # a bug must not leave the axis uncontrolled
                    self._k += n
                    self._enter_fault(f'internal error in the axis loop: {exc!r}', now)
                    try:
                        self.backend.write(now, self.controller.extender_signal,
                                           self._fail_safe_clamp)
                    except Exception:
                        pass
                    self._publish(now, self._last_m, self._ref.last,
                                  self.controller.switch_count)
                self._batches += 1
                wall = self.clock()   # rates against wall time, not the (pausable) loop time
                if wall - win_t >= 1.0:
                    self._rate = (self._k - win_k) / (wall - win_t)
                    win_t, win_k = wall, self._k
                    self._win_result = (self._late - win_late, self._worst_window)
                    win_late, self._worst_window = self._late, 0.0
                self._stats = LoopStats(self.params.sample_rate, self._rate, self._k,
                                        self._batches, self._late, self._worst,
                                        self._skipped, wall - self._wall0,
                                        *self._win_result)
                if self.on_batch is not None:
                    self.on_batch()
        finally:
            # answer any waiting caller so nobody blocks on a dead loop
            with self._cmd_lock:
                commands, self._commands = self._commands, []
            for _, done, box in commands:
                box.append(BackendError(f'axis loop {self.name} stopped'))
                done.set()

    def _batch(self, n: int) -> None:
        # A search looks at the index latch and the limit switch once a step, so while one
        # runs the batch goes in steps of HOMING_STEP: its stop is then as prompt with
        # 5 ms batches as with 1 ms ones.
        if self._homing is not None:
            step = max(1, int(round(HOMING_STEP / self.sample_time)))
            while n > step and self._homing is not None:
                self._run_batch(step)
                n -= step
        self._run_batch(n)

    def _run_batch(self, n: int) -> None:
        ts = self.sample_time
        k0 = self._k
        t0 = k0 * ts
        if self._commands:
            self._run_commands(t0)
        if self._homing is not None:
            self._step_homing(t0)
        times = (k0 + np.arange(n)) * ts
        refs = np.array(self._ref.sample(times), dtype=float)
        ctrl = self.controller
        check = not self._fault and self._enabled
        lim = self.limits.following_error_limit if check else math.inf
        total = 0.0
        m = self._last_m
        i = 0                      # samples run
        if self._record.shape[1] < n:
            self._record = np.zeros((RECORD_ROWS, n))
        record = self._record
        while i < n:
            run = self._run_samples(t0 + i * ts, ts, refs[i:], ctrl.state, ctrl.params, lim,
                                    record[:, i:])
            if run.completed:
                m = run.last_reading
            i += run.completed
            total += run.reading_sum
            if run.error is not None:
                self._last_m = m
                self._enter_fault(f'backend: {run.error}', t0 + i * ts)
                try:
                    self.backend.write(t0 + i * ts, ctrl.extender_signal,
                                       self._fail_safe_clamp)
                except BackendError:
                    pass
                break
            if run.limit_exceeded:
                # the controller is frozen from the next sample on (one sample after the
                # reading that exceeded the limit)
                self._last_m = m
                self._enter_fault(f'following error {refs[i - 1] - m:.3g} m exceeds the '
                                  f'limit {lim:.3g} m at {m:.9g} m (setpoint '
                                  f'{refs[i - 1]:.9g} m)', t0 + (i - 1) * ts)
                lim = math.inf
        r = refs[i - 1] if i > 0 else refs[-1]
        if i < n:   # not run (fault): the held reading and outputs, the fail-safe clamp
            record[0, i:n] = m
            record[1, i:n] = ctrl.extender_signal
            record[2, i:n] = ctrl.clamp_signal
            record[3, i:n] = math.nan
            record[4, i:n] = ctrl.switch_count
        self._k = k0 + n
        self._last_m = m
        done = max(i, 1)
        mean = total / done if i > 0 else m
        t_end = t0 + (n - 1) * ts
        if self._last_mean is not None and i > 0:
            raw = (mean - self._last_mean) / (n * ts)
            self._velocity += 0.2 * (raw - self._velocity)
        self._last_mean = mean if i > 0 else self._last_mean
        if not self._fault and self._enabled:
            self._supervise(t_end, r, m, mean)
        elif not self._enabled and not self._fault:
            self._ref.hold(m)
        volts = record[3, :n]
        unmeasured = np.isnan(volts)
        if unmeasured.any():
            volts[unmeasured] = self._clamp_voltage(math.nan, record[2, :n][unmeasured])
        self._last_clamp_v = float(volts[-1])
        pp = self.params.plant
        self.samples.write(self.stream_index(k0), record[0, :n], refs, record[1, :n],
                           record[2, :n], engaged_clamp(record[3, :n], pp.nu_threshold_voltage,
                                                        pp.nc_threshold_voltage),
                           self._mode(), record[4, :n])
        self._publish(t_end, m, self._ref.last, ctrl.switch_count)

    def _clamp_voltage(self, measured, clamp_signal):
        """Return the measured clamp voltage, or (nan) the amplifier's output for the signal."""
        if not np.all(np.isnan(measured)):
            return measured
        amp = self.params.amplifier
        return np.clip(np.asarray(clamp_signal, dtype=float) * amp.gain, 0.0,
                       amp.max_output_voltage)

    def _mode(self) -> int:
        if self._fault:
            return MODE_FAULT
        return MODE_DISABLED if not self._enabled else self._ref.mode

    def _supervise(self, t: float, r: float, m: float, mean: float) -> None:
        """Settling of the active move and stall detection (once per batch)."""
        mv = self._move
        if mv is not None and not mv.settled:
            if t >= mv.end_time and abs(mv.target - mean) <= mv.tolerance:
                if mv.settle_start is None:
                    mv.settle_start = t
                if t - mv.settle_start >= mv.settle_time:
                    mv.settled = True
            else:
                mv.settle_start = None
        lim = self.limits
        e = r - m
        if abs(e) <= lim.stall_min_error:
            self._stall = None
            return
        ctrl = self.controller
        sup = self.params.supervisor
        u = ctrl.extender_signal
        if self._stall is None:
            self._stall = (t, abs(e), m, ctrl.switch_count)
            self._stall_saturated = False
            return
        if u <= sup.lower_limit or u >= sup.upper_limit:
            self._stall_saturated = True
        t_s, e_s, m_s, sw_s = self._stall
        if t - t_s < lim.stall_time:
            return
        switching = ctrl.switch_count > sw_s
        progress = (m - m_s) * math.copysign(1.0, e)
        if abs(e) > e_s and progress < lim.stall_min_error and (switching or
                                                                self._stall_saturated):
            why = 'clamps switching' if switching else 'extender at its limit'
            self._enter_fault(
                f'stall: error grew from {e_s:.3g} m to {abs(e):.3g} m in {t - t_s:.3g} s '
                f'with no progress ({why})', t)
            return
        self._stall = (t, abs(e), m, ctrl.switch_count)
        self._stall_saturated = False

    def _publish(self, t: float, m: float, setpoint: float, switches: int) -> None:
        ctrl = self.controller
        pp = self.params.plant
        fault = self._fault
        mode = self._mode()
        mv = self._move
        status = self.backend.status
        clamp_v = float(self._last_clamp_v)
        self._snapshot = Snapshot(
            time=t, position=m, setpoint=setpoint, error=setpoint - m,
            velocity=self._velocity, extender_signal=ctrl.extender_signal,
            clamp_signal=ctrl.clamp_signal,
            engaged_clamp=int(engaged_clamp(clamp_v, pp.nu_threshold_voltage,
                                            pp.nc_threshold_voltage)),
            switch_count=switches, mode=mode, fault=fault, enabled=self._enabled,
            move_id=mv.move_id if mv is not None else 0,
            move_settled=bool(mv is not None and mv.settled),
            backend_status=str(status), running=self._thread is not None,
            index=self.stream_index(max(self._k - 1, 0)), homed=self._is_homed(),
            homing=self._homing_status)
