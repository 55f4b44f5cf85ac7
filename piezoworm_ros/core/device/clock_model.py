"""
The device's tick grid on the host's clock: offset and drift from the batches' arrival.

ROS-free, stepped on given time. A streaming device sends a sample batch after the last tick
of each batch; the host notes when it arrives. The arrival is the tick's time plus a delay
that is never negative and only sometimes large (a busy host, a queued datagram), so the
model follows the *lower envelope* of the arrivals: the earliest arrival of each window of
host time, then a least-squares line through the lower half of those minima for the drift,
fitted once they span a few seconds. A late packet moves nothing; a device that rebooted (its
tick went back) or whose grid stepped (every window far from the line for a while) starts
the model afresh.

Host times are whatever clock the caller uses (the node's monotonic clock); the model keeps
them relative to its first observation so that the fit keeps sub-microsecond resolution.
"""

from __future__ import annotations

from collections import deque
import math

import numpy as np
from piezoworm_ros.core.errors import finite_float, ParameterError

#: Fractional drift beyond which the fit is clamped (a crystal is within 1e-4).
MAX_DRIFT = 1e-3


class ClockModel:
    """
    Host time of a device tick, and the tick at a host time.

    Parameters
    ----------
    sample_rate : float
        The device's nominal tick rate (Hz).
    window : float
        Host time over which the earliest arrival is taken (s).
    fit_span : float
        Host time of windows the drift is fitted over (s): long, so that a host whose
        least delay wanders by 100 us over tens of seconds (a busy machine) still gives
        the drift to a few ppm.
    min_drift_span : float
        Host time the windows must span before a drift is fitted (s; 0 until then).
    step_threshold : float
        An arrival this much earlier than the model, or windows whose earliest arrival is
        this much later for ``step_windows`` windows in a row, restart the model (s).
    step_windows : int
        Windows in a row beyond ``step_threshold`` (late) that count as a step; more than a
        host stall's burst of queued batches fills.

    """

    def __init__(self, sample_rate: float, window: float = 0.1, fit_span: float = 60.0,
                 step_threshold: float = 5e-3, step_windows: int = 10,
                 min_drift_span: float = 5.0) -> None:
        rate = finite_float('sample_rate', sample_rate)
        for name, value in (('sample_rate', rate), ('window', window), ('fit_span', fit_span),
                            ('step_threshold', step_threshold)):
            if not finite_float(name, value) > 0.0:
                raise ParameterError(f'{name}: must be > 0, got {value!r}')
        if not finite_float('min_drift_span', min_drift_span) >= 0.0:
            raise ParameterError(f'min_drift_span: must be >= 0, got {min_drift_span!r}')
        self.min_drift_span = float(min_drift_span)
        if int(step_windows) < 1:
            raise ParameterError(f'step_windows: must be >= 1, got {step_windows!r}')
        self.period = 1.0 / rate
        self.window = float(window)
        self.step_threshold = float(step_threshold)
        self.step_windows = int(step_windows)
        self._windows: deque = deque(maxlen=max(2, int(math.ceil(fit_span / window))))
        #: Times the model started afresh (reboot or step), not counting the first start.
        self.restarts = 0
        #: Why the model last started afresh ('' before any restart).
        self.last_restart = ''
        self._reset()

    def _reset(self) -> None:
        self._k0: int | None = None      # reference tick
        self._h0 = 0.0                   # host time of the reference tick's nominal grid
        self._last_tick = -1
        self._win_start = 0.0
        self._win_min: tuple[float, float] | None = None   # (x, residual) of this window
        self._windows.clear()
        self._late_windows = 0
        self._intercept = 0.0            # residual of the line at x = 0, s
        self._drift = 0.0                # residual per second of ticks
        self._spread = math.inf

    # -- observations --------------------------------------------------------------------
    def observe(self, tick: int, host_time: float) -> str:
        """
        Note that the batch ending at ``tick`` arrived at ``host_time`` (s).

        Returns '' or why the model started afresh with this observation ('rebooted':
        the tick went back; 'stepped': the arrivals left the model).
        """
        tick = int(tick)
        host_time = float(host_time)
        why = ''
        if self._k0 is not None and tick < self._last_tick:
            why = 'rebooted'
        elif self._k0 is not None:
            x, r = self._xr(tick, host_time)
            if r < self._line(x) - self.step_threshold:
                why = 'stepped'
        if why:
            self.restarts += 1
            self.last_restart = why
            self._reset()
        if self._k0 is None:
            self._k0, self._h0 = tick, host_time
            self._win_start = host_time
        self._last_tick = tick
        x, r = self._xr(tick, host_time)
        if host_time - self._win_start >= self.window and self._win_min is not None:
            self._close_window()
            self._win_start = host_time
            if self._late_windows >= self.step_windows:
                self.restarts += 1
                self.last_restart = why = 'stepped'
                self._reset()
                self._k0, self._h0, self._win_start = tick, host_time, host_time
                self._last_tick = tick
                x, r = 0.0, 0.0
        if self._win_min is None or r < self._win_min[1]:
            self._win_min = (x, r)
        if not self._windows:   # until a window closes: the earliest arrival so far
            self._intercept, self._drift = self._win_min[1], 0.0
        elif r < self._line(x):
            # earlier than the model: the line goes below this arrival at once, so that no
            # tick is stamped later than its batch was received (the next fit keeps that:
            # the arrival is its window's minimum)
            self._intercept -= self._line(x) - r
        return why

    def _xr(self, tick: int, host_time: float) -> tuple[float, float]:
        """Return (s of ticks since the reference, arrival minus the nominal grid)."""
        x = (tick - self._k0) * self.period
        return x, (host_time - self._h0) - x

    def _line(self, x: float) -> float:
        return self._intercept + self._drift * x

    def _close_window(self) -> None:
        x, r = self._win_min
        self._win_min = None
        if self._windows and r > self._line(x) + self.step_threshold:
            self._late_windows += 1
        else:
            self._late_windows = 0
        self._windows.append((x, r))
        self._fit()

    def _fit(self) -> None:
        pts = np.array(self._windows)
        xs, rs = pts[:, 0], pts[:, 1]
        drift = 0.0
        if len(pts) >= 3 and np.ptp(xs) >= max(self.min_drift_span, 1e-9):
            slope, icpt = np.polyfit(xs, rs, 1)
            # then through the windows at or below the median residual: the least delayed
            # half, so that stretches a busy host received late tilt the line less
            residual = rs - (slope * xs + icpt)
            low = residual <= np.median(residual)
            if np.count_nonzero(low) >= 3 and np.ptp(xs[low]) > 0.0:
                slope = np.polyfit(xs[low], rs[low], 1)[0]
            drift = min(max(float(slope), -MAX_DRIFT), MAX_DRIFT)
        # the line goes through the lower envelope: late windows raise the fitted line
        # less than they would raise a mean
        dev = rs - drift * xs
        recent = dev[-min(len(dev), 5):]
        self._intercept = float(np.min(recent))
        self._drift = drift
        self._spread = float(np.std(dev - self._intercept)) if len(dev) >= 3 else math.inf

    # -- the mapping ---------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        """Whether an arrival was seen since the (re)start."""
        return self._k0 is not None

    @property
    def drift(self) -> float:
        """Fractional rate error of the device's ticks against the host clock (s/s)."""
        return self._drift

    @property
    def seconds_per_tick(self) -> float:
        """Host seconds per device tick (the nominal period times 1 + drift)."""
        return self.period * (1.0 + self._drift)

    @property
    def uncertainty(self) -> float:
        """Spread of the windows' earliest arrivals about the model (s; inf: too few)."""
        return self._spread

    def host_time(self, tick: float) -> float:
        """Host time (s) of device ``tick``."""
        self._need()
        x = (tick - self._k0) * self.period
        return self._h0 + x + self._line(x)

    def tick_at(self, host_time: float) -> float:
        """Device tick (fractional) at ``host_time`` (s)."""
        self._need()
        x = (host_time - self._h0 - self._intercept) / (1.0 + self._drift)
        return self._k0 + x / self.period

    def _need(self) -> None:
        if self._k0 is None:
            raise ParameterError('clock model: no batch has arrived yet')
