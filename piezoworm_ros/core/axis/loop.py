"""
The live control loop of one axis, in its own thread, paced to the wall clock.

ROS-free. :class:`AxisLoop` runs a backend and a controller at the sample rate and combines
the parts of the loop: the reference it follows (:mod:`.reference`), the supervisor that
judges it (:mod:`.supervisor`), the pacer that times it (:mod:`.pacer`), its time base
(:mod:`.timebase`), homing (:mod:`.homing`), its command queue (:mod:`.commands`) and the
sample stream (:mod:`.recorder`). The design is in docs/axis_loop.md.
"""

from __future__ import annotations

from dataclasses import replace
import math
import threading
import time
from typing import Any, Callable

import numpy as np
from piezoworm_ros.core.axis.commands import CommandQueue
from piezoworm_ros.core.axis.homing import (AxisHoming, check_home_request, HOMING_STEP,
                                            HOMING_WHILE_MOVING, HomingSettings, HomingTicket,
                                            not_homed_reason)
from piezoworm_ros.core.axis.interface import IDLE_AFTER, RESTING_MODES, Snapshot
from piezoworm_ros.core.axis.limits import LoopLimits
from piezoworm_ros.core.axis.pacer import LoopStats, Pacer
from piezoworm_ros.core.axis.recorder import clamp_voltage, StreamRecorder
from piezoworm_ros.core.axis.reference import (ReferenceGenerator, SPEED_SPARE,
                                               streamed_trajectory,
                                               warm_up as warm_up_reference)
from piezoworm_ros.core.axis.sample_stream import SampleRing
from piezoworm_ros.core.axis.supervisor import MotionRefused, MoveTicket, Supervisor
from piezoworm_ros.core.axis.timebase import TimeBase
from piezoworm_ros.core.backends.base import ACTIVE, AxisBackend
from piezoworm_ros.core.backends.sample_batch import run_samples_per_sample, SampleBatches
from piezoworm_ros.core.control.controller import CompositeController, controller_step
from piezoworm_ros.core.errors import BackendError
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.core.planning.planner import check_not_ended
from piezoworm_ros.core.simulation import engaged_clamp
from piezoworm_ros.core.threads import start_thread

#: Loop time (s) an axis stays holding, disabled or in fault, with no command, before its
#: batches take ``idle_batch_period``: a gap between two moves keeps the short batches. The
#: node's outputs keep their full rates as long after motion, and a state goes out per batch
REST_AFTER = IDLE_AFTER
#: Default of the most samples one iteration runs while catching up, s of samples
MAX_CHUNK = 0.01


class AxisLoop:
    """
    Live control loop of one axis (see docs/axis_loop.md).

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
    idle_batch_period : float, optional
        Wall-clock period of the batches while the axis rests (holding, disabled or in fault
        for :data:`REST_AFTER`, no command waiting; s, at most ``max_chunk``): the same
        samples in fewer wake-ups. A command wakes the loop at once and the batches are
        ``batch_period`` again. Default ``batch_period`` (no change at rest).
    max_lag : float
        Backlog that is caught up (s); beyond it the time base pauses for the excess.
    max_chunk : float, optional
        Most samples run in one iteration while catching up (s of samples). Default
        :data:`MAX_CHUNK`, or ``idle_batch_period`` if longer: a batch at rest runs whole.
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
        Refuse absolute motion until :meth:`home` succeeded; without it the axis counts
        as homed when its backend does.
    sleep : callable
        Sleeps the loop thread between batches (s); with ``clock``, made-up time for tests.

    """

    def __init__(self, backend: AxisBackend, params: AxisParameters,
                 limits: LoopLimits | None = None, batch_period: float = 2e-3,
                 idle_batch_period: float | None = None, max_lag: float = 1.0,
                 max_chunk: float | None = None,
                 clock: Callable[[], float] = time.monotonic, name: str = 'axis',
                 sample_memory: float = 2.0, sample_buffer=None,
                 on_batch: Callable[[], None] | None = None,
                 require_homing: bool = False,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.backend = backend
        self.params = params
        self.limits = limits or LoopLimits()
        self.name = name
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
        self.require_homing = bool(require_homing)
        self.on_batch = on_batch
        #: Every sample run, numbered on the ROS time grid (see :meth:`time_ns`).
        self.samples = SampleRing(max(1, int(round(sample_memory * params.sample_rate))),
                                  sample_buffer)
        self._ref = ReferenceGenerator(0.0, self.limits, self.sample_time)
        self._supervisor = Supervisor()
        self._homing = AxisHoming()
        self._time = TimeBase(clock, self.sample_time)
        idle_period = batch_period if idle_batch_period is None else idle_batch_period
        if max_chunk is None:
            max_chunk = max(MAX_CHUNK, idle_period)
        self._check_idle_period(idle_period, batch_period, max_chunk)
        self._pacer = Pacer(self.sample_time, float(batch_period), float(max_lag),
                            float(max_chunk), backend.clocked, float(idle_period))
        # a command wakes a loop that sleeps through a long batch at rest
        self._wake = threading.Event()
        self._commands = CommandQueue(name, on_submit=self._wake.set)
        self._rest_since: float | None = None   # loop time the axis came to rest
        self._recorder = StreamRecorder(self.samples, self._pacer.max_chunk_samples)
        self._sleep = sleep
        self._thread: threading.Thread | None = None
        self._stop_event = threading.Event()
        self._k = 0                      # samples run since the start
        self._velocity = 0.0             # filtered from the batch means, m/s
        self._last_mean: float | None = None
        self._last_m = 0.0               # the last reading, m
        self._snapshot = Snapshot()
        self._stats = LoopStats(nominal_rate=params.sample_rate)

    # ------------------------------------------------------------------ time base
    @property
    def ros_time_at_start(self) -> float:
        """ROS time (s) that corresponds to loop time 0."""
        return self._time.ros_t0

    def now(self) -> float:
        """Return the current loop time (s)."""
        return self._time.now()

    def to_loop_time(self, ros_seconds: float, nanoseconds: int = 0) -> float:
        """
        Map a ROS time, ``ros_seconds`` (s) plus ``nanoseconds``, to the loop's time base.

        See :func:`~piezoworm_ros.core.axis.timebase.ros_to_loop_time`.
        """
        return self._time.to_loop_time(ros_seconds, nanoseconds)

    def to_ros_time(self, loop_seconds: float) -> float:
        """Map a loop time (s) to ROS time."""
        return self._time.to_ros_time(loop_seconds)

    def stream_index(self, k: int) -> int:
        """
        Stream index of the loop's sample ``k``: ``k`` plus the samples skipped so far.

        The stream numbers samples on the ROS time grid (sample ``i`` at
        :meth:`time_ns` ``(i)``), so a pause of the time base is a jump of the index.
        """
        return self._time.stream_index(k)

    def time_ns(self, index: int) -> int:
        """ROS time (ns) of stream sample ``index``; the stamp of ``~/state`` and the stream."""
        return self.samples.time_ns(index)

    # ------------------------------------------------------------------ lifecycle
    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def warm_up(self) -> None:
        """Compile the controller and backend kernels (numba; slow the first time)."""
        controller_step(self.controller.state.copy(), self.controller.params, 0.0, 0.0)
        warm_up_reference()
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
        self._thread = start_thread(self._run, name=f'axis_loop_{self.name}')

    def step(self, samples: int,
             ros_time_at_start: float | Callable[[], float | None] = 0.0) -> Snapshot:
        """
        Run ``samples`` samples now in the calling thread, on the loop's sample time.

        For offline use and tests on made-up time: no thread, no wall clock; commands
        (:meth:`move_to`, :meth:`home`, ...) called between steps apply at once. The first
        call activates the backend and holds where the axis is, as :meth:`start` does
        with ``ros_time_at_start``. Returns the snapshot after the last batch.
        """
        if self.running:
            raise BackendError('step: the loop thread is running; stop it first')
        if self.backend.lifecycle_state != ACTIVE:
            self._begin(ros_time_at_start)
        per_batch = self._pacer.per_batch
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
            self._recorder.last_clamp_voltage = clamp_voltage(
                latched.clamp_voltage, self.controller.clamp_signal, self.params.amplifier)
        except BackendError as exc:
            position = 0.0
            fault = f'backend: {exc}'
        ros_t0 = ros_time_at_start() if callable(ros_time_at_start) else ros_time_at_start
        if ros_t0 is None or not math.isfinite(ros_t0):
            fault = fault or 'no time for the first sample (the device clock gave none)'
            ros_t0 = 0.0
        self._time.start(float(ros_t0), self.samples)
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
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self._thread = None
        self._homing.end(self._k * self.sample_time, 'axis loop stopped')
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
        self._wake.set()
        if self.backend.lifecycle_state == ACTIVE:
            try:
                self.backend.write(self.now(), self.controller.extender_signal,
                                   self._fail_safe_clamp)
            except BackendError:
                pass

    # ------------------------------------------------------------------ reading
    @property
    def current_batch_period(self) -> float:
        """Return the wall-clock period of the batches now (longer while resting), s."""
        return self._pacer.period

    def snapshot(self) -> Snapshot:
        """State after the last batch (thread-safe, never blocks)."""
        return self._snapshot

    def stats(self) -> LoopStats:
        """Return the timing statistics (thread-safe, never blocks)."""
        return self._stats

    @property
    def homed(self) -> bool:
        """Whether the axis' zero is referenced (or homing not required and the backend's is)."""
        return self._is_homed()

    def _is_homed(self) -> bool:
        return self.backend.homed and (self._homing.homed_here or not self.require_homing)

    # ------------------------------------------------------------------ commands
    def _call(self, fn: Callable[[float], Any], timeout: float = 2.0) -> Any:
        """Run ``fn(t_batch)`` in the loop thread at the next batch; return its result."""
        if not self.running:
            return fn(self._k * self.sample_time)
        return self._commands.submit(fn, timeout)

    def _check_motion(self, absolute: bool = True) -> None:
        """Raise MotionRefused unless the axis may move now (``absolute``: to a position)."""
        self._supervisor.check_motion()
        if absolute and self.require_homing and not self._is_homed():
            raise MotionRefused(not_homed_reason(self.name))

    def home(self, direction: int = 1, settings: HomingSettings | None = None) -> HomingTicket:
        """
        Start a search for the index mark from rest; returns its ticket.

        ``direction`` is +1 or -1; ``settings`` the velocity (at most the axis'
        ``max_velocity``), acceleration, search range and ``home_offset``. Follow it in
        :attr:`Snapshot.homing`. Raises MotionRefused in fault, disabled, while the axis
        moves, or if the backend has no index; ParameterError for bad input.
        """
        settings = check_home_request(direction, settings, self.limits.max_velocity)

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
            search, ticket = self._homing.begin(p, t, direction, settings)
            self._supervisor.move = None
            self._ref.follow(search)
            return ticket
        return self._call(apply)

    def move_to(self, target: float, max_velocity: float | None = None,
                tolerance: float = 50e-9, settle_time: float = 0.02) -> MoveTicket:
        """
        Start a jerk-limited point-to-point move; returns its id, start and end time.

        The move is settled (``snapshot().move_settled``) once the profile has ended and
        the batch-mean error stayed within ``tolerance`` for ``settle_time``.
        """
        target, max_velocity, tolerance, settle_time = self.limits.check_move(
            target, max_velocity, tolerance, settle_time)

        def apply(t: float) -> MoveTicket:
            self._check_motion()
            self._homing.end(t, 'superseded by a move')
            prof = self._ref.move(t, target, self.limits.move_limits(max_velocity))
            move_id = self._supervisor.begin_move(target, tolerance, settle_time,
                                                  prof.end_time)
            return MoveTicket(move_id, t, prof.end_time)
        return self._call(apply)

    def set_setpoint(self, position: float) -> None:
        """Go to ``position`` now, rate- and acceleration-limited."""
        position = self.limits.check_position('setpoint', position)

        def apply(t: float) -> None:
            self._check_motion()
            self._homing.end(t, 'superseded by a setpoint')
            self._supervisor.move = None
            self._ref.setpoint(t, position, self.limits.max_velocity)
        self._call(apply)

    def send_trajectory(self, times: Any, positions: Any,
                        speed_spare: float = SPEED_SPARE) -> None:
        """
        Stream a trajectory: ``times`` on the loop time base (s), ``positions`` (m).

        ``speed_spare``: the fraction its speed may exceed ``max_velocity`` by.
        """
        lim = self.limits
        profile = streamed_trajectory(times, positions, lim, self.name, speed_spare)

        def apply(t: float) -> None:
            self._check_motion()
            check_not_ended(profile.end_time, t)
            self._supervisor.move = None
            self._ref.add_trajectory(t, profile, lim.join_tolerance)
            self._homing.end(t, 'superseded by a trajectory')
        self._call(apply)

    def stop_motion(self) -> int:
        """
        Stop under control (acceleration-limited), then hold.

        Returns the stream index of the first sample run under the stop: a snapshot with an
        :attr:`Snapshot.index` at or above it shows the stop's effect.
        """
        def apply(t: float) -> int:
            self._supervisor.move = None
            self._homing.end(t, 'stopped')
            if self._supervisor.supervising:
                self._ref.stop(t, self.limits.move_limits())
            return self.stream_index(self._k)
        return self._call(apply)

    def set_enabled(self, enabled: bool) -> None:
        """Enable (hold where the axis is) or disable (freeze, clamp 0 V)."""
        def apply(t: float) -> None:
            sup = self._supervisor
            enabled_ = bool(enabled)
            if enabled_ == sup.enabled:
                return
            sup.enabled = enabled_
            sup.move = None
            self._homing.end(t, 'axis disabled')
            m = self._last_m
            self._ref.hold(m)
            if sup.fault:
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
            sup = self._supervisor
            if not sup.fault:
                return 'no fault to reset'
            status = self.backend.clear_error()
            if not status.ok:
                raise MotionRefused(f'backend still in error: {status.reason}')
            old = sup.fault
            sup.clear_fault()
            m = self._last_m
            try:
                m = self.backend.read(t).position
            except BackendError as exc:
                sup.fault = f'backend: {exc}'
                raise MotionRefused(sup.fault) from None
            self._ref.hold(m)
            if sup.enabled:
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

    @staticmethod
    def _check_idle_period(idle_period: float, batch_period: float, max_chunk: float) -> None:
        if not batch_period <= idle_period <= max(max_chunk, batch_period):
            raise BackendError(f'idle_batch_period must be within batch_period ({batch_period:g}'
                               f' s) and max_chunk ({max_chunk:g} s), got {idle_period:g} s')

    def set_idle_batch_period(self, period: float) -> None:
        """
        Replace the period of the batches at rest (from the next wake-up on).

        Parameters
        ----------
        period : float
            Wall-clock period of the batches while the axis rests (s), within the batch
            period and ``max_chunk``; the batch period itself: no longer batches at rest.

        """
        pacer = self._pacer
        self._check_idle_period(period, pacer.batch_period,
                                pacer.max_chunk_samples * self.sample_time)
        pacer.idle_period = float(period)
        self._wake.set()   # a loop asleep through a longer rest batch takes it now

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
        """Fault: freeze the extender, clamp 0 V, hold; end a move or homing run."""
        if not self._supervisor.enter_fault(reason):
            return
        self._homing.end(t, f'fault: {reason}')
        self.controller.freeze(self._fail_safe_clamp)
        self._ref.hold(self._last_m)

    def _shift_frame(self, t: float, zero: float) -> None:
        """Positions are now ``old - zero``: hold where the axis is, in the new frame."""
        self._ref.hold(self._ref.state_at(t)[0] - zero)
        self.controller.shift_frame(-zero)
        self._last_m -= zero
        if self._last_mean is not None:
            self._last_mean -= zero
        self._supervisor.forget_stall()

    def _run(self) -> None:
        """Run batches paced by the pacer until stopped (the loop thread)."""
        pacer = self._pacer
        pacer.begin(self.clock(), self._k)
        # only a real sleep can be woken; made-up time (tests) sleeps as it is told
        wakeable = self._sleep is time.sleep
        idle = False
        try:
            while not self._stop_event.is_set():
                now = self.now()
                wait = pacer.wait(now)
                if wait > 0.0:
                    if idle and wakeable and pacer.idle_period > pacer.batch_period:
                        self._wake.clear()
                        if not self._commands.pending:
                            self._wake.wait(wait)
                    else:
                        self._sleep(wait)
                    now = self.now()
                idle = self._resting(now)
                n, skip = pacer.pace(now, self._k, idle)
                if n <= 0:
                    continue
                if skip:
                    gap = self._time.pause(skip)
                    self._ref.pause(gap)
                    now -= gap
                self._guarded_batch(n, now)
                wall = self.clock()
                self._stats = pacer.count(wall, self._k, self.params.sample_rate,
                                          wall - self._time.wall0)
                if self.on_batch is not None:
                    self.on_batch()
        finally:
            # answer any waiting caller so nobody blocks on a dead loop
            self._commands.close(BackendError(f'axis loop {self.name} stopped'))

    def _resting(self, now: float) -> bool:
        """Whether the axis has rested for REST_AFTER and no command waits (loop thread)."""
        if (self._commands.pending or self._homing.searching
                or self._mode() not in RESTING_MODES):
            self._rest_since = None
            return False
        if self._rest_since is None:
            self._rest_since = now
        return now - self._rest_since >= REST_AFTER

    def _guarded_batch(self, n: int, now: float) -> None:
        """Run a batch; a bug in it faults the axis instead of leaving it uncontrolled."""
        try:
            self._batch(n)
        except Exception as exc:
            self._k += n
            self._enter_fault(f'internal error in the axis loop: {exc!r}', now)
            try:
                self.backend.write(now, self.controller.extender_signal, self._fail_safe_clamp)
            except Exception:
                pass
            self._publish(now, self._last_m, self._ref.last, self.controller.switch_count)

    def _batch(self, n: int) -> None:
        # while a search runs, the batch goes in steps of HOMING_STEP: the search looks at
        # the index latch and the limit switch once a step, however long the batches
        if self._homing.searching:
            step = max(1, int(round(HOMING_STEP / self.sample_time)))
            while n > step and self._homing.searching:
                self._run_batch(step)
                n -= step
        self._run_batch(n)

    def _run_batch(self, n: int) -> None:
        """Run ``n`` samples: commands, homing, reference, closed loop, judgement, stream."""
        ts = self.sample_time
        k0 = self._k
        t0 = k0 * ts
        if self._commands.pending:
            self._commands.run(t0)
        if self._homing.searching:
            zero = self._homing.step(t0, self.backend)
            if zero is not None:
                self._shift_frame(t0, zero)
        refs = np.array(self._ref.sample((k0 + np.arange(n)) * ts), dtype=float)
        i, m, total = self._close_loop(t0, refs)
        ctrl = self.controller
        if i < n:   # not run (fault): the held reading and outputs, the fail-safe clamp
            self._recorder.hold(i, n, m, ctrl)
        self._k = k0 + n
        self._last_m = m
        mean = total / i if i > 0 else m
        t_end = t0 + (n - 1) * ts
        if self._last_mean is not None and i > 0:
            raw = (mean - self._last_mean) / (n * ts)
            self._velocity += 0.2 * (raw - self._velocity)
        self._last_mean = mean if i > 0 else self._last_mean
        sup = self._supervisor
        if sup.supervising:
            why = sup.judge(t_end, refs[i - 1] if i > 0 else refs[-1], m, mean, self.limits,
                            ctrl, self.params.supervisor)
            if why:
                self._enter_fault(why, t_end)
        elif not sup.enabled and not sup.fault:
            self._ref.hold(m)
        self._recorder.write(self.stream_index(k0), refs, self._mode(), self.params)
        self._publish(t_end, m, self._ref.last, ctrl.switch_count)

    def _close_loop(self, t0: float, refs: np.ndarray) -> tuple[int, float, float]:
        """
        Run the samples of ``refs`` from loop time ``t0`` through backend and controller.

        Returns the samples run, the last reading and the sum of the readings; a backend
        error ends the run with a fault, a following error faults and runs on frozen.
        """
        ts = self.sample_time
        ctrl = self.controller
        n = len(refs)
        record = self._recorder.rows(n)
        lim = self._supervisor.error_limit(self.limits)
        total = 0.0
        m = self._last_m
        i = 0                      # samples run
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
        return i, m, total

    def _mode(self) -> int:
        return self._supervisor.mode(self._ref.mode)

    def _publish(self, t: float, m: float, setpoint: float, switches: int) -> None:
        ctrl = self.controller
        pp = self.params.plant
        sup = self._supervisor
        mode = self._mode()
        status = self.backend.status
        clamp_v = float(self._recorder.last_clamp_voltage)
        self._snapshot = Snapshot(
            time=t, position=m, setpoint=setpoint, error=setpoint - m,
            velocity=self._velocity, extender_signal=ctrl.extender_signal,
            clamp_signal=ctrl.clamp_signal,
            engaged_clamp=int(engaged_clamp(clamp_v, pp.nu_threshold_voltage,
                                            pp.nc_threshold_voltage)),
            switch_count=switches, mode=mode, fault=sup.fault, enabled=sup.enabled,
            move_id=sup.move_id, move_settled=sup.move_settled,
            backend_status=str(status), running=self._thread is not None,
            index=self.stream_index(max(self._k - 1, 0)), homed=self._is_homed(),
            homing=self._homing.status)
