"""
The wall-clock pacing of one axis loop: when each batch runs and how many samples it takes.

ROS-free and stepped on given time: :class:`Pacer` is told the loop time at each wake-up and
answers how long to sleep, how many samples are due and how many to skip, and keeps the
timing statistics (:class:`LoopStats`). The loop thread does the sleeping (see
docs/axis_loop.md).
"""

from __future__ import annotations

from dataclasses import dataclass
import math
import os

#: s behind its slot beyond which a batch counts as late (``late_batches``), whatever the
#: batch period: the lateness a hardware loop would have to keep under
LATE_AFTER = 1e-3
#: s before its slot beyond which a wake-up counts as early (woken, not timed out)
EARLY_AFTER = 1e-4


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


class Pacer:
    """
    Paces batches of samples to the clock; catches up a backlog, skips beyond ``max_lag``.

    Parameters
    ----------
    sample_time : float
        Sample period (s); sample ``k`` is due at loop time ``k * sample_time``.
    batch_period : float
        Period of the wake-ups (s).
    max_lag : float
        Backlog that is caught up (s); beyond it the samples are skipped (the loop pauses
        its time base for them).
    max_chunk : float
        Most samples one batch runs while catching up (s of samples).
    clocked : bool
        The backend paces the samples itself (its reads wait for the device): no sleeping,
        a batch period of samples per batch.
    idle_period : float, optional
        Period of the wake-ups while the loop says it is idle (s; default ``batch_period``):
        fewer, longer batches of the same samples when nobody waits for them.

    """

    def __init__(self, sample_time: float, batch_period: float, max_lag: float,
                 max_chunk: float, clocked: bool = False,
                 idle_period: float | None = None) -> None:
        self.sample_time = sample_time
        self.batch_period = batch_period
        self.idle_period = batch_period if idle_period is None else idle_period
        self.clocked = clocked
        #: wall-clock period of the wake-up paced last (idle_period while idle), s
        self.period = batch_period
        self.per_batch = max(1, int(round(batch_period / sample_time)))
        self.max_lag_samples = max(self.per_batch, int(round(max_lag / sample_time)))
        self.max_chunk_samples = max(self.per_batch, int(round(max_chunk / sample_time)))
        self.next_wake = batch_period
        self.late = 0
        self.worst = 0.0
        self.skipped = 0
        self.batches = 0
        self.rate = 0.0
        self._window = (0.0, 0, 0)          # wall clock, samples, late batches at its start
        self._worst_window = 0.0
        self._window_result = (0, 0.0)

    def begin(self, wall: float, samples: int) -> None:
        """Start the loop thread's pacing: wall clock ``wall`` (s), ``samples`` run so far."""
        self.next_wake = self.batch_period
        self._window = (wall, samples, 0)
        self._worst_window = 0.0
        self._window_result = (0, 0.0)

    def wait(self, now: float) -> float:
        """How long to sleep at loop time ``now`` before the next batch (s; 0: none)."""
        if self.clocked or not now < self.next_wake:
            return 0.0
        return self.next_wake - now

    def pace(self, now: float, samples: int, idle: bool = False) -> tuple[int, int]:
        """
        Pace the wake-up at loop time ``now``, ``samples`` run so far: (to run, to skip).

        To run is at most ``max_chunk`` and may be 0 or less (nothing due); to skip is what
        lies beyond ``max_lag``, for the loop to pause its time base by. ``idle``: the next
        wake-up is ``idle_period`` away instead of ``batch_period``. A wake-up before its
        slot (the loop woken by a command) runs what is due and starts the grid again there.
        """
        if self.clocked:
            return self.per_batch, 0
        ts = self.sample_time
        bp = self.period = self.idle_period if idle else self.batch_period
        if now < self.next_wake - EARLY_AFTER:
            self.next_wake = now
        lateness = now - self.next_wake
        if lateness > self.worst:
            self.worst = lateness
        if lateness > self._worst_window:
            self._worst_window = lateness
        if lateness > LATE_AFTER:
            self.late += 1
        self.next_wake += bp
        if self.next_wake <= now:
            self.next_wake = (math.floor(now / bp) + 1) * bp
        n = int(now / ts) - samples + 1
        if n <= 0:
            return n, 0
        skip = 0
        if n > self.max_lag_samples:
            skip = n - self.max_lag_samples
            gap = skip * ts
            self.next_wake -= gap
            now -= gap
            self.skipped += skip
            n = self.max_lag_samples
        if n > self.max_chunk_samples:
            n = self.max_chunk_samples     # catch up over the next batches ...
            self.next_wake = now           # ... without sleeping
        return n, skip

    def count(self, wall: float, samples: int, nominal_rate: float,
              elapsed: float) -> LoopStats:
        """Count a batch run (wall clock ``wall``, ``samples`` run so far); return the stats."""
        self.batches += 1
        win_t, win_k, win_late = self._window
        if wall - win_t >= 1.0:   # rates against wall time, not the (pausable) loop time
            self.rate = (samples - win_k) / (wall - win_t)
            self._window = (wall, samples, self.late)
            self._window_result = (self.late - win_late, self._worst_window)
            self._worst_window = 0.0
        return LoopStats(nominal_rate, self.rate, samples, self.batches, self.late, self.worst,
                         self.skipped, elapsed, *self._window_result)


def set_fifo(priority: int, *thread_ids: int) -> str:
    """
    Give the threads (native ids; 0 = the calling one) SCHED_FIFO ``priority``.

    Returns what was granted, in words for /diagnostics: Linux refuses it without
    CAP_SYS_NICE (or an rtprio limit), and the threads then stay on SCHED_OTHER.
    """
    param = os.sched_param(int(priority))
    try:
        for tid in thread_ids:
            os.sched_setscheduler(tid, os.SCHED_FIFO, param)
    except (OSError, AttributeError) as exc:
        return f'SCHED_FIFO refused ({exc}); SCHED_OTHER'
    return f'SCHED_FIFO priority {int(priority)}'
