"""
Performance figures of the paper's tests: step response, RMS, eq. (11), switching peaks.

All inputs and outputs are in SI units (seconds, metres).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np
from piezoworm_ros.core.errors import ParameterError

__all__ = ['StepMetrics', 'peak_errors_at_and_between_switches', 'rms', 'step_metrics',
           'tracking_error']

#: Fraction of a run, at its end, over which the steady-state error is averaged.
STEADY_WINDOW_FRACTION = 0.1


class StepMetrics(NamedTuple):
    """
    Figures of one step response.

    Attributes
    ----------
    overshoot_m : float
        Largest excursion beyond the target in the direction of motion (m), 0 if none.
    settle_time_s : float
        Time from the step until the error stays within the band for the rest of the
        run (s); ``inf`` if the last sample is still outside the band.
    steady_error_m : float
        Mean absolute error over the last 10 % of the run (m).

    """

    overshoot_m: float
    settle_time_s: float
    steady_error_m: float


def _as_1d(name: str, values: np.ndarray) -> np.ndarray:
    array = np.asarray(values, dtype=float)
    if array.ndim != 1 or array.size == 0:
        raise ParameterError(f'{name}: must be a non-empty 1-D array, got shape {array.shape}')
    return array


def _same_length(**arrays: np.ndarray) -> None:
    sizes = {name: a.size for name, a in arrays.items()}
    if len(set(sizes.values())) != 1:
        raise ParameterError('array lengths differ: ' +
                             ', '.join(f'{n}={s}' for n, s in sizes.items()))


def step_metrics(time: np.ndarray, position: np.ndarray, target: float,
                 band: float = 10e-9, step_time: float | None = None,
                 start_position: float | None = None) -> StepMetrics:
    """
    Overshoot, settling time and steady-state error of a step response.

    Parameters
    ----------
    time : array_like
        Sample times (s), increasing.
    position : array_like
        Position at each sample (m); use the true slide position, not the noisy encoder.
    target : float
        Commanded final position (m).
    band : float, optional
        Half-width of the settling band around the target (m), 10 nm by default.
    step_time : float, optional
        Time at which the step was commanded (s); defaults to ``time[0]``. Samples before
        it are ignored.
    start_position : float, optional
        Position before the step (m), which sets the direction of motion; defaults to
        the first position at or after ``step_time``.

    Returns
    -------
    StepMetrics
        ``overshoot_m`` (max excursion past the target in the direction of motion, 0 if
        none), ``settle_time_s`` (``t_settle - step_time`` where ``t_settle`` is the first
        sample after which ``|position - target| <= band`` holds to the end; 0 if the whole
        response is in band, ``inf`` if the last sample is out of band) and
        ``steady_error_m`` (mean ``|position - target|`` over the last 10 % of the samples
        after the step, at least one sample).

    """
    time = _as_1d('time', time)
    position = _as_1d('position', position)
    _same_length(time=time, position=position)
    if not (math.isfinite(band) and band > 0.0):
        raise ParameterError(f'band: must be a finite number > 0, got {band!r}')
    step_time = float(time[0]) if step_time is None else float(step_time)
    after = time >= step_time
    if not np.any(after):
        raise ParameterError(f'step_time: {step_time!r} s is after the last sample')
    time, position = time[after], position[after]
    start = float(position[0]) if start_position is None else float(start_position)
    direction = math.copysign(1.0, target - start) if target != start else 0.0

    error = position - target
    overshoot = float(max(0.0, np.max(error * direction))) if direction else 0.0

    outside = np.flatnonzero(np.abs(error) > band)
    if outside.size == 0:
        settle = 0.0
    elif outside[-1] == error.size - 1:
        settle = math.inf
    else:
        settle = float(time[outside[-1] + 1] - step_time)

    window = max(1, int(math.ceil(STEADY_WINDOW_FRACTION * error.size)))
    steady = float(np.mean(np.abs(error[-window:])))
    return StepMetrics(overshoot, settle, steady)


def rms(x: np.ndarray) -> float:
    """
    Root mean square of a signal.

    Parameters
    ----------
    x : array_like
        Samples (any unit).

    Returns
    -------
    float
        ``sqrt(mean(x ** 2))``, in the unit of ``x``.

    """
    x = _as_1d('x', np.ravel(x))
    return float(np.sqrt(np.mean(np.square(x))))


def pooled_rms(rms_values: Sequence[float], counts: Sequence[int]) -> float:
    """
    RMS over the samples of several runs, from each run's RMS and sample count.

    Parameters
    ----------
    rms_values : sequence of float
        RMS of each run (any unit).
    counts : sequence of int
        Number of samples of each run (their sum must be > 0).

    Returns
    -------
    float
        ``sqrt(sum(n_k rms_k^2) / sum(n_k))``, in the unit of the RMS values.

    """
    total = int(sum(counts))
    if len(rms_values) != len(counts) or total <= 0:
        raise ParameterError(f'pooled_rms: need as many counts as RMS values and samples > 0, '
                             f'got {len(rms_values)} values, counts {list(counts)}')
    return math.sqrt(sum(n * r * r for r, n in zip(rms_values, counts)) / total)


def tracking_error(ex: np.ndarray, ey: np.ndarray) -> np.ndarray:
    """
    Two-axis tracking error of eq. (11), ``sqrt(e_x^2 + e_y^2)`` per sample.

    Parameters
    ----------
    ex, ey : array_like
        Error of each axis (m), same length.

    Returns
    -------
    numpy.ndarray
        Euclidean error magnitude (m) at each sample. Its :func:`rms` is the paper's
        RMS tracking error.

    """
    ex = _as_1d('ex', ex)
    ey = _as_1d('ey', ey)
    _same_length(ex=ex, ey=ey)
    return np.hypot(ex, ey)


def peak_errors_at_and_between_switches(time: np.ndarray, error: np.ndarray,
                                        switch_count: np.ndarray,
                                        window: float = 0.01) -> tuple[float, float]:
    """
    Peak absolute error at clamp switches and between them.

    A sample is "at a switch" if it lies within ``window`` seconds after a sample where
    the cumulative switch count increased (``0 <= t - t_switch < window``); every other
    sample is "between switches".

    Parameters
    ----------
    time : array_like
        Sample times (s).
    error : array_like
        Error at each sample (m).
    switch_count : array_like
        Cumulative number of clamp switches at each sample.
    window : float, optional
        Length of the interval after each switch counted as "at the switch" (s); 10 ms
        by default, the duration of the paper's error spikes.

    Returns
    -------
    peak_at, peak_between : float
        Largest ``|error|`` at and between switches (m); 0.0 for an empty set (no
        switch, or every sample near a switch).

    """
    time = _as_1d('time', time)
    error = _as_1d('error', error)
    counts = _as_1d('switch_count', switch_count)
    _same_length(time=time, error=error, switch_count=counts)
    if not (math.isfinite(window) and window >= 0.0):
        raise ParameterError(f'window: must be a finite number >= 0, got {window!r}')
    switch_times = time[np.flatnonzero(np.diff(counts) > 0) + 1]
    # the latest switch at or before each sample, if any
    latest = np.searchsorted(switch_times, time, side='right') - 1
    at = latest >= 0
    at[at] = time[at] - switch_times[latest[at]] < window
    magnitude = np.abs(error)
    peak_at = float(np.max(magnitude[at])) if np.any(at) else 0.0
    peak_between = float(np.max(magnitude[~at])) if np.any(~at) else 0.0
    return peak_at, peak_between
