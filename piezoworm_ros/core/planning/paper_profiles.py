"""
Reference generators for the paper's tests, sampled at the controller rate (metres).

Every generator returns positions in metres, one value per sample, at times
``t = n / sample_rate`` for ``n = 0, 1, ...`` (see :func:`sample_times`).

Step and sine
-------------
:func:`step` holds ``start_position`` until ``delay`` and then ``start_position +
amplitude``. :func:`sine` is ``offset + amplitude * sin(2 pi f t)``, with ``amplitude`` the
**peak** value. The paper's "1 Hz, 20 um sine" is read as 20 um peak (40 um
peak-to-peak): the position axis of Fig. 10 in the OCR text runs to 25 um, which fits a
+-20 um sine and would be twice too wide for a +-10 um one.

Two-axis regime profile
-----------------------
One closed 2-D shape, a **circle** traversed once, used at three scales a factor 100
apart. It starts and ends at rest at its start point, the origin::

    x(t) = R (1 - cos(theta(t))),   y(t) = R sin(theta(t)),   theta = 2 pi s(t)

so ``x`` spans ``[0, 2R]`` and ``y`` spans ``[-R, R]``: the extent (diameter) ``D = 2R`` on
both axes. Each axis moves out and back once, so each reverses direction, which
exercises both clamps. The phase ``s(t)`` rises from 0 to 1 with a smooth start and stop:
the path speed ramps up over the first 10 % of the duration as the quintic smoothstep
``10 u^3 - 15 u^4 + 6 u^5`` (``u`` = time / ramp time), cruises, and ramps down the same way
over the last 10 %. Speed and acceleration are continuous and zero at both ends, so the
reference is C3 in time (jerk continuous, including at the ends where it meets rest).
The cruise speed is ``pi D / (0.9 T)``.

The duration scales with the square root of the extent, ``T = 2 s * sqrt(D / 20 um)``, so a
factor 100 in size is a factor 10 in duration and speed:

=========  ===========  ========  ======================  ==========================
regime     extent D     duration  cruise speed            clamp switches expected
=========  ===========  ========  ======================  ==========================
``'nm'``   200 nm       0.2 s     3.5 um/s                none (D << one 3.9 um stroke)
``'um'``   20 um        2 s       35 um/s                 yes (each axis travels 40 um)
``'mm'``   2 mm         20 s      0.35 mm/s               many (each axis travels 4 mm)
=========  ===========  ========  ======================  ==========================

The mm regime stays within [0, 2] mm x [-1, 1] mm and well below the stage's top speed
of a few mm/s. A float ``scale`` is the extent ``D`` in metres, with the same duration rule.

"""

from __future__ import annotations

import math

import numpy as np
from piezoworm_ros.core.errors import ParameterError

__all__ = ['REGIME_EXTENTS', 'RAMP_FRACTION', 'regime_duration', 'regime_extent',
           'regime_profile', 'sample_times', 'sine', 'step']

#: Extent (circle diameter, m) of each named regime: a factor 100 apart.
REGIME_EXTENTS: dict[str, float] = {'nm': 200e-9, 'um': 20e-6, 'mm': 2e-3}

#: Fraction of the regime duration spent ramping the path speed up (and again down).
RAMP_FRACTION = 0.1

_REFERENCE_EXTENT = 20e-6  # m, extent of the 'um' regime
_REFERENCE_DURATION = 2.0  # s, duration of the 'um' regime


def _check_positive(name: str, value: float) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f'{name}: must be a number, got {value!r}') from None
    if not (math.isfinite(value) and value > 0.0):
        raise ParameterError(f'{name}: must be a finite number > 0, got {value!r}')
    return value


def _check_finite(name: str, value: float) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f'{name}: must be a number, got {value!r}') from None
    if not math.isfinite(value):
        raise ParameterError(f'{name}: must be finite, got {value!r}')
    return value


def sample_times(duration: float, sample_rate: float) -> np.ndarray:
    """
    Sample instants ``n / sample_rate`` covering ``[0, duration)``.

    Parameters
    ----------
    duration : float
        Length of the signal in seconds (> 0).
    sample_rate : float
        Samples per second (> 0).

    Returns
    -------
    numpy.ndarray
        ``round(duration * sample_rate)`` times in seconds (at least one).

    """
    duration = _check_positive('duration', duration)
    sample_rate = _check_positive('sample_rate', sample_rate)
    count = max(1, int(round(duration * sample_rate)))
    return np.arange(count) / sample_rate


def step(amplitude: float, duration: float, sample_rate: float,
         start_position: float = 0.0, delay: float = 0.0) -> np.ndarray:
    """
    Step reference: ``start_position`` before ``delay``, then ``start_position + amplitude``.

    Parameters
    ----------
    amplitude : float
        Step height in metres (either sign).
    duration : float
        Length of the reference in seconds.
    sample_rate : float
        Samples per second.
    start_position : float, optional
        Position before the step in metres.
    delay : float, optional
        Time of the step in seconds (>= 0); samples at ``t >= delay`` take the new value.

    Returns
    -------
    numpy.ndarray
        Reference positions in metres, one per sample.

    """
    amplitude = _check_finite('amplitude', amplitude)
    start_position = _check_finite('start_position', start_position)
    delay = _check_finite('delay', delay)
    if delay < 0.0:
        raise ParameterError(f'delay: must be >= 0, got {delay!r}')
    t = sample_times(duration, sample_rate)
    # Compare sample indices, not float times, so a delay of k / sample_rate is exact.
    first = int(math.ceil(delay * float(sample_rate) - 1e-9))
    ref = np.full(t.shape, start_position)
    ref[np.arange(t.size) >= first] += amplitude
    return ref


def sine(amplitude: float, frequency: float, duration: float, sample_rate: float,
         offset: float = 0.0) -> np.ndarray:
    """
    Sine reference ``offset + amplitude * sin(2 pi frequency t)``.

    Parameters
    ----------
    amplitude : float
        Peak amplitude in metres (half the peak-to-peak swing).
    frequency : float
        Frequency in hertz (> 0).
    duration : float
        Length of the reference in seconds.
    sample_rate : float
        Samples per second.
    offset : float, optional
        Centre position in metres; the sine starts there at t = 0.

    Returns
    -------
    numpy.ndarray
        Reference positions in metres, one per sample.

    """
    amplitude = _check_finite('amplitude', amplitude)
    frequency = _check_positive('frequency', frequency)
    offset = _check_finite('offset', offset)
    t = sample_times(duration, sample_rate)
    return offset + amplitude * np.sin(2.0 * np.pi * frequency * t)


def regime_extent(scale: str | float) -> float:
    """
    Extent (circle diameter) of a named regime or of a float scale in metres.

    Parameters
    ----------
    scale : {'nm', 'um', 'mm'} or float
        Named regime, or the extent itself (m, > 0).

    Returns
    -------
    float
        The extent (m).

    """
    if isinstance(scale, str):
        try:
            return REGIME_EXTENTS[scale]
        except KeyError:
            raise ParameterError(f'scale: must be one of {sorted(REGIME_EXTENTS)} or an extent '
                                 f'in metres, got {scale!r}') from None
    return _check_positive('scale', scale)


def regime_duration(scale: str | float) -> float:
    """
    Duration of the regime profile: ``2 s * sqrt(extent / 20 um)``.

    Parameters
    ----------
    scale : {'nm', 'um', 'mm'} or float
        Named regime, or the extent (m).

    Returns
    -------
    float
        The duration (s).

    """
    return _REFERENCE_DURATION * math.sqrt(regime_extent(scale) / _REFERENCE_EXTENT)


def _phase(t: np.ndarray, duration: float, ramp: float) -> np.ndarray:
    """Phase s(t) in [0, 1]: speed ramps up as a quintic smoothstep, cruises, ramps down."""

    def ramp_integral(u: np.ndarray) -> np.ndarray:
        # integral over [0, u] of 10 v^3 - 15 v^4 + 6 v^5, times the ramp time
        return ramp * (2.5 * u**4 - 3.0 * u**5 + u**6)

    total = duration - ramp  # integral of the speed profile (two half-ramps lost)
    t = np.clip(t, 0.0, duration)
    s = np.empty_like(t)
    up = t < ramp
    down = t > duration - ramp
    cruise = ~(up | down)
    s[up] = ramp_integral(t[up] / ramp)
    s[cruise] = 0.5 * ramp + (t[cruise] - ramp)
    s[down] = total - ramp_integral((duration - t[down]) / ramp)
    return s / total


def regime_profile(scale: str | float, sample_rate: float,
                   duration: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Build the two-axis regime profile: one circle, started and stopped smoothly at the origin.

    Parameters
    ----------
    scale : {'nm', 'um', 'mm'} or float
        Named regime (extents 200 nm, 20 um, 2 mm) or the extent (diameter) in metres.
    sample_rate : float
        Samples per second.
    duration : float, optional
        Override of the duration in seconds; by default ``2 s * sqrt(extent / 20 um)``
        (0.2 s, 2 s and 20 s for the named regimes).

    Returns
    -------
    t, x, y : numpy.ndarray
        Sample times (s, from 0 to the duration inclusive) and reference positions (m)
        relative to the start point; ``x[0] == x[-1] == 0`` and ``y[0] == y[-1] == 0``.

    Raises
    ------
    ParameterError
        For an unknown regime name or a non-positive scale, sample rate or duration.

    """
    extent = regime_extent(scale)
    sample_rate = _check_positive('sample_rate', sample_rate)
    if duration is None:
        duration = regime_duration(extent)
    else:
        duration = _check_positive('duration', duration)
    count = int(round(duration * sample_rate)) + 1
    if count < 11:
        raise ParameterError(f'duration: {duration!r} s gives fewer than 10 sample periods at '
                             f'{sample_rate:g} Hz; the profile needs at least 10')
    t = np.arange(count) / sample_rate
    duration = t[-1]  # closes exactly on a sample
    theta = 2.0 * np.pi * _phase(t, duration, RAMP_FRACTION * duration)
    radius = 0.5 * extent
    x = radius * (1.0 - np.cos(theta))
    y = radius * np.sin(theta)
    x[-1] = y[-1] = 0.0  # remove the round-off of cos(2 pi), sin(2 pi)
    return t, x, y
