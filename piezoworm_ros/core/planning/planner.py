"""
Motion planning for the piezoworm stage: moves, stops, timed profiles and paths.

ROS-free: only numpy and the standard library. SI units throughout (metres, seconds).
Both the axis node and the stage node call into this module; it never talks to hardware.

Public API
----------
:class:`MoveLimits`
    Per-axis velocity, acceleration and jerk limits (``max_jerk = math.inf`` means
    acceleration-limited).
:func:`plan_move` -> :class:`MoveProfile`
    Exact rest-to-rest point-to-point move of one axis: jerk-limited S-curve (up to seven
    constant-jerk segments), or a trapezoid/triangle when ``max_jerk`` is infinite.
:func:`plan_stop` -> :class:`MoveProfile`
    Controlled, acceleration-limited stop of a moving axis (cancel and stop).
:func:`plan_coordinated_move` -> :class:`CoordinatedMove`
    Several axes start together and arrive together, each within its own limits.
:class:`TimedProfile`
    Validated, interpolated sequence of timed multi-axis points (streamed trajectories and
    lab-automation profiles).
:func:`time_parameterise_path` -> :class:`TimedProfile`
    A geometric polyline travelled at a path speed within per-axis limits.
:func:`arc_points`, :func:`circle_points`
    Polyline generators for arcs and circles in a plane.

Every profile object has ``start_time``, ``end_time``, ``duration`` and a vectorised
``sample(t)``; before ``start_time`` it holds its first position, after ``end_time`` its last.
Every refusal raises :class:`PlanningError` with a message naming the offending value.

"""

from __future__ import annotations

from dataclasses import dataclass
import math
import time
from typing import Sequence

import numpy as np
from piezoworm_ros.core.errors import finite_float, PiezowormError

__all__ = [
    'PlanningError',
    'MIN_VELOCITY',
    'MIN_ACCELERATION',
    'check_rate',
    'MoveLimits',
    'MoveProfile',
    'CoordinatedMove',
    'TimedProfile',
    'plan_move',
    'plan_stop',
    'plan_coordinated_move',
    'time_parameterise_path',
    'arc_points',
    'circle_points',
]

# Relative tolerance used when checking samples against limits (absorbs rounding only).
_LIMIT_RTOL = 1e-9
# Two consecutive path directions closer than this (1 - cos angle) count as collinear.
_COLLINEAR_TOL = 1e-12
#: path segments planned between two yields of the interpreter lock (time_parameterise_path)
YIELD_EVERY = 50


class PlanningError(PiezowormError, ValueError):
    """A motion request is malformed, non-finite, out of travel or infeasible."""


def _finite_float(name: str, value: object) -> float:
    """Return ``value`` as a float, or raise :class:`PlanningError` naming ``name``."""
    return finite_float(name, value, PlanningError)


#: slowest velocity a goal may ask for, m/s: slower, a move over the travel would outlast any
#: job and its segment times overflow the planner's arithmetic
MIN_VELOCITY = 1e-9
#: smallest acceleration a goal may ask for, m/s^2 (same reason)
MIN_ACCELERATION = 1e-9


def check_not_ended(end_time: float, now: float) -> None:
    """Refuse a trajectory that ends at ``end_time`` before ``now`` (loop time, s)."""
    if end_time < now:
        raise PlanningError(f'trajectory ends at t = {end_time:.6g} s, before now '
                            f'({now:.6g} s on the loop time base)')


def check_rate(name: str, value: object, *, minimum: float = MIN_VELOCITY, unit: str = 'm/s',
               maximum: float = math.inf, default: str = '',
               limit: str = 'the axis limit') -> float:
    """
    Check a velocity or acceleration that a goal asks for; the one check of every entry.

    Parameters
    ----------
    name : str
        The field, for the message.
    value : object
        The value asked for.
    minimum : float, optional
        Least value taken (:data:`MIN_VELOCITY`, or :data:`MIN_ACCELERATION` with
        ``unit='m/s^2'``).
    unit : str, optional
        Unit of the value, for the message.
    maximum : float, optional
        Greatest value taken (``math.inf``: no bound here, the caller caps it).
    default : str, optional
        What 0 stands for; empty: 0 is refused.
    limit : str, optional
        What ``maximum`` is, for the message.

    Returns
    -------
    float
        The value (0.0 for the default).

    Raises
    ------
    PlanningError
        Naming the field, the bounds and the value.

    """
    try:
        v = float(value) if not isinstance(value, bool) else math.nan
    except (TypeError, ValueError):
        v = math.nan
    if default and v == 0.0:
        return 0.0
    if not (math.isfinite(v) and v >= minimum):
        zero = f'0 ({default}) or ' if default else ''
        raise PlanningError(f'{name} must be {zero}finite and >= {minimum:g} {unit}, '
                            f'got {value!r} {unit}')
    if v > maximum:
        raise PlanningError(f'{name}: {v:g} {unit} exceeds {limit} {maximum:g} {unit}')
    return v


# --------------------------------------------------------------------------------------
# Limits
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MoveLimits:
    """
    Kinematic limits of one axis.

    Parameters
    ----------
    max_velocity : float
        Maximum speed in m/s; finite and > 0.
    max_acceleration : float
        Maximum magnitude of acceleration in m/s^2; finite and > 0.
    max_jerk : float, optional
        Maximum magnitude of jerk in m/s^3; > 0, or ``math.inf`` (the default) for
        acceleration-limited (trapezoidal) planning.

    Raises
    ------
    PlanningError
        If a field is not a number, not finite where required, or not positive; the
        message names the field.

    """

    max_velocity: float
    max_acceleration: float
    max_jerk: float = math.inf

    def __post_init__(self) -> None:
        for name in ('max_velocity', 'max_acceleration', 'max_jerk'):
            value = getattr(self, name)
            if isinstance(value, bool):
                raise PlanningError(f'MoveLimits.{name} must be a number, got {value!r}')
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise PlanningError(
                    f'MoveLimits.{name} must be a number, got {value!r}') from None
            if math.isnan(value) or (math.isinf(value) and name != 'max_jerk'):
                raise PlanningError(f'MoveLimits.{name} must be finite, got {value!r}')
            if value <= 0.0:
                raise PlanningError(f'MoveLimits.{name} must be > 0, got {value!r}')
            object.__setattr__(self, name, value)

    def scaled_in_time(self, factor: float) -> MoveLimits:
        """
        Limits under which the fastest move takes ``factor`` times longer.

        Stretching a profile in time by ``factor`` divides velocity by ``factor``,
        acceleration by ``factor**2`` and jerk by ``factor**3``.

        Parameters
        ----------
        factor : float
            Time-stretch factor, finite and >= 1.

        Returns
        -------
        MoveLimits
            The scaled limits.

        """
        factor = _finite_float('time-scale factor', factor)
        if factor < 1.0:
            raise PlanningError(f'time-scale factor must be >= 1, got {factor!r}')
        return MoveLimits(self.max_velocity / factor,
                          self.max_acceleration / factor ** 2,
                          self.max_jerk / factor ** 3)


def _check_limits(name: str, limits: object) -> MoveLimits:
    if not isinstance(limits, MoveLimits):
        raise PlanningError(f'{name} must be a MoveLimits, got {type(limits).__name__}')
    return limits


def _check_limits_list(limits: object, n_axes: int) -> tuple[MoveLimits, ...]:
    try:
        items = tuple(limits)  # type: ignore[arg-type]
    except TypeError:
        raise PlanningError(
            f'limits must be a sequence of MoveLimits, got {type(limits).__name__}') from None
    if len(items) != n_axes:
        raise PlanningError(f'limits has {len(items)} entries for {n_axes} axes')
    return tuple(_check_limits(f'limits[{i}]', lim) for i, lim in enumerate(items))


# --------------------------------------------------------------------------------------
# One axis: piecewise-constant-jerk profiles
# --------------------------------------------------------------------------------------

class MoveProfile:
    """
    Exact one-axis motion made of constant-jerk segments.

    Within each segment the position is the cubic
    ``p0 + v0*dt + a0*dt**2/2 + j*dt**3/6``. The acceleration at the start of every segment
    is given explicitly, so acceleration steps (trapezoidal profiles, stops) are allowed;
    position and velocity are integrated exactly across segments.

    Parameters
    ----------
    start_time : float
        Time of the start of the first segment, s.
    position : float
        Position at ``start_time``, m.
    velocity : float
        Velocity at ``start_time``, m/s.
    segments : sequence of (duration, acceleration, jerk)
        Duration (s, >= 0; zero-length segments are dropped), acceleration at the start of
        the segment (m/s^2) and constant jerk (m/s^3) of each segment.
    end_position : float, optional
        Position held after the end. Defaults to the integrated end position; when given it
        must agree with it to rounding (it lets a planner state the target exactly).

    Notes
    -----
    Usually built by :func:`plan_move` or :func:`plan_stop`. Before ``start_time``,
    :meth:`sample` returns ``(position, 0, 0)``; from ``end_time`` on,
    ``(end_position, 0, 0)``.

    """

    def __init__(self, start_time: float, position: float, velocity: float,
                 segments: Sequence[tuple[float, float, float]],
                 end_position: float | None = None) -> None:
        self._start_time = _finite_float('start_time', start_time)
        self._start_position = _finite_float('position', position)
        velocity = _finite_float('velocity', velocity)
        rows = []
        for k, seg in enumerate(segments):
            duration, accel, jerk = (_finite_float(f'segments[{k}][{i}]', x)
                                     for i, x in enumerate(seg))
            if duration < 0.0:
                raise PlanningError(f'segments[{k}] has negative duration {duration!r} s')
            if duration > 0.0:
                rows.append((duration, accel, jerk))
        n = len(rows)
        self._t0 = np.zeros(n)
        self._p0 = np.zeros(n)
        self._v0 = np.zeros(n)
        self._a0 = np.zeros(n)
        self._j = np.zeros(n)
        t, p, v = 0.0, self._start_position, velocity
        for k, (dt, a, j) in enumerate(rows):
            self._t0[k], self._p0[k], self._v0[k], self._a0[k], self._j[k] = t, p, v, a, j
            p = p + v * dt + a * dt ** 2 / 2.0 + j * dt ** 3 / 6.0
            v = v + a * dt + j * dt ** 2 / 2.0
            t = t + dt
        self._duration = t
        if end_position is None:
            self._end_position = p
        else:
            end_position = _finite_float('end_position', end_position)
            scale = max(abs(end_position), abs(self._start_position), abs(p), 1e-9)
            if abs(end_position - p) > 1e-9 * scale:
                raise PlanningError(
                    f'end_position {end_position!r} m disagrees with the integrated end '
                    f'position {p!r} m')
            self._end_position = end_position

    @property
    def start_time(self) -> float:
        """Time at which the motion starts, s."""
        return self._start_time

    @property
    def duration(self) -> float:
        """Duration of the motion, s (0 for a zero-length move)."""
        return self._duration

    @property
    def end_time(self) -> float:
        """Time at which the axis is at rest at :attr:`end_position`, s."""
        return self._start_time + self._duration

    @property
    def start_position(self) -> float:
        """Position at :attr:`start_time`, m."""
        return self._start_position

    @property
    def end_position(self) -> float:
        """Position held from :attr:`end_time` on, m."""
        return self._end_position

    def sample(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Position, velocity and acceleration at time(s) ``t``.

        Parameters
        ----------
        t : float or array_like
            Absolute time(s), s.

        Returns
        -------
        position, velocity, acceleration : ndarray
            Each with the shape of ``t`` (0-d arrays for a scalar ``t``), in m, m/s, m/s^2.

        """
        t = np.asarray(t, dtype=float)
        tau = t - self._start_time
        pos = np.full(t.shape, self._start_position)
        vel = np.zeros(t.shape)
        acc = np.zeros(t.shape)
        after = (tau >= self._duration) | (t >= self.end_time)
        if self._t0.size:
            inside = (tau >= 0.0) & ~after
            ti = tau[inside]
            k = np.clip(np.searchsorted(self._t0, ti, side='right') - 1, 0, self._t0.size - 1)
            dt = ti - self._t0[k]
            a0, j = self._a0[k], self._j[k]
            v0 = self._v0[k]
            pos[inside] = self._p0[k] + dt * (v0 + dt * (a0 / 2.0 + dt * j / 6.0))
            vel[inside] = v0 + dt * (a0 + dt * j / 2.0)
            acc[inside] = a0 + dt * j
        pos[after] = self._end_position
        return pos, vel, acc


def _scurve_segments(distance: float, limits: MoveLimits) -> list[tuple[float, float, float]]:
    """Segments of the time-optimal rest-to-rest move over ``distance`` >= 0."""
    vmax, amax, jmax = limits.max_velocity, limits.max_acceleration, limits.max_jerk
    if distance == 0.0:
        return []
    if math.isinf(jmax):
        # Trapezoid, or triangle when max_velocity is not reached.
        if distance * amax >= vmax ** 2:
            ta, v_peak = vmax / amax, vmax
            tv = distance / vmax - ta
        else:
            v_peak = math.sqrt(distance * amax)
            ta, tv = v_peak / amax, 0.0
        return [(ta, amax, 0.0), (tv, 0.0, 0.0), (ta, -amax, 0.0)]
    # Jerk-limited S-curve. tj: jerk time, ta: whole acceleration phase, tv: cruise.
    if vmax * jmax >= amax ** 2:
        tj = amax / jmax
        ta = tj + vmax / amax
    else:  # max_velocity reached before max_acceleration
        tj = math.sqrt(vmax / jmax)
        ta = 2.0 * tj
    if distance >= vmax * ta:
        tv = distance / vmax - ta
    else:
        tv = 0.0
        tj = amax / jmax
        # Peak velocity with max_acceleration reached: vp**2/amax + vp*tj - distance = 0.
        v_peak = amax * (-tj + math.sqrt(tj ** 2 + 4.0 * distance / amax)) / 2.0
        if v_peak >= amax * tj:
            ta = tj + v_peak / amax
        else:  # neither max_velocity nor max_acceleration reached
            tj = (distance / (2.0 * jmax)) ** (1.0 / 3.0)
            ta = 2.0 * tj
    ta = max(ta, 2.0 * tj)
    a_peak = min(jmax * tj, amax)
    tc = ta - 2.0 * tj  # constant-acceleration time
    return [(tj, 0.0, jmax), (tc, a_peak, 0.0), (tj, a_peak, -jmax), (tv, 0.0, 0.0),
            (tj, 0.0, -jmax), (tc, -a_peak, 0.0), (tj, -a_peak, jmax)]


def plan_move(start: float, target: float, limits: MoveLimits,
              start_time: float = 0.0) -> MoveProfile:
    """
    Plan the fastest rest-to-rest move of one axis within its limits.

    With a finite ``max_jerk`` the profile is the jerk-limited S-curve of up to seven
    constant-jerk segments (jerk up, constant acceleration, jerk down, cruise, and the
    mirror image); segments drop out when the move is too short to reach
    ``max_velocity`` or ``max_acceleration``. With ``max_jerk = inf`` it is a trapezoid,
    or a triangle for short moves. The profile is analytic, symmetric in time, never
    exceeds the limits and is exactly at ``target`` from ``end_time`` on.

    Parameters
    ----------
    start, target : float
        Start and target positions, m.
    limits : MoveLimits
        Limits of the axis.
    start_time : float, optional
        Time at which the move starts, s.

    Returns
    -------
    MoveProfile
        The move; ``duration`` is 0 when ``start == target``.

    Raises
    ------
    PlanningError
        If an input is not finite or ``limits`` is not a :class:`MoveLimits`.

    """
    start = _finite_float('start', start)
    target = _finite_float('target', target)
    start_time = _finite_float('start_time', start_time)
    limits = _check_limits('limits', limits)
    distance = target - start
    if not math.isfinite(distance):
        raise PlanningError(f'move from {start!r} m to {target!r} m overflows')
    sign = 1.0 if distance >= 0.0 else -1.0
    try:   # limits far below what a goal may ask for (see check_rate) overflow here
        segments = [(dt, sign * a, sign * j)
                    for dt, a, j in _scurve_segments(abs(distance), limits)]
        if all(math.isfinite(dt) for dt, _, _ in segments):
            return MoveProfile(start_time, start, 0.0, segments, end_position=target)
    except OverflowError:
        pass
    raise PlanningError(f'a move of {distance:.6g} m at {limits.max_velocity:g} m/s cannot '
                        f'be planned: ask for a velocity >= {MIN_VELOCITY:g} m/s')


def plan_stop(position: float, velocity: float, acceleration: float, limits: MoveLimits,
              start_time: float) -> MoveProfile:
    """
    Plan the quickest controlled stop of a moving axis (cancel and stop requests).

    The stop is acceleration-limited: from ``start_time`` the acceleration steps to
    ``-sign(velocity) * max_acceleration`` and is held until the axis is at rest, which
    takes ``|velocity| / max_acceleration`` and covers ``velocity**2 / (2 max_acceleration)``.
    The jerk limit is deliberately not applied, because a jerk-limited stop from a state
    that is still accelerating takes longer and travels further; the current
    ``acceleration`` is only validated.

    Parameters
    ----------
    position : float
        Current position, m.
    velocity : float
        Current velocity, m/s (any magnitude; a speed above ``max_velocity`` is simply
        decelerated).
    acceleration : float
        Current acceleration, m/s^2 (validated, then superseded by the stop).
    limits : MoveLimits
        Limits of the axis.
    start_time : float
        Time at which the axis has the given state, s.

    Returns
    -------
    MoveProfile
        The stop; zero duration when ``velocity == 0``.

    Raises
    ------
    PlanningError
        If an input is not finite or ``limits`` is not a :class:`MoveLimits`.

    """
    position = _finite_float('position', position)
    velocity = _finite_float('velocity', velocity)
    _finite_float('acceleration', acceleration)
    start_time = _finite_float('start_time', start_time)
    limits = _check_limits('limits', limits)
    amax = limits.max_acceleration
    if velocity == 0.0:
        return MoveProfile(start_time, position, 0.0, [])
    decel = -math.copysign(amax, velocity)
    return MoveProfile(start_time, position, velocity, [(abs(velocity) / amax, decel, 0.0)])


# --------------------------------------------------------------------------------------
# Several axes: coordinated point-to-point move
# --------------------------------------------------------------------------------------

class CoordinatedMove:
    """
    Point-to-point moves of several axes that start and arrive together.

    Parameters
    ----------
    axes : sequence of MoveProfile
        One profile per axis, all with the same ``start_time``.

    Notes
    -----
    Built by :func:`plan_coordinated_move`.

    """

    def __init__(self, axes: Sequence[MoveProfile]) -> None:
        self._axes = tuple(axes)
        if not self._axes:
            raise PlanningError('a coordinated move needs at least one axis')
        self._start_time = self._axes[0].start_time
        for i, axis in enumerate(self._axes):
            if axis.start_time != self._start_time:
                raise PlanningError(
                    f'axis {i} starts at {axis.start_time!r} s, not {self._start_time!r} s')
        self._duration = max(axis.duration for axis in self._axes)

    @property
    def axes(self) -> tuple[MoveProfile, ...]:
        """Per-axis profiles."""
        return self._axes

    @property
    def n_axes(self) -> int:
        """Axis count."""
        return len(self._axes)

    @property
    def start_time(self) -> float:
        """Time at which all axes start, s."""
        return self._start_time

    @property
    def duration(self) -> float:
        """Duration of the move, s."""
        return self._duration

    @property
    def end_time(self) -> float:
        """Time at which all axes arrive, s."""
        return self._start_time + self._duration

    @property
    def end_positions(self) -> np.ndarray:
        """Targets of the axes, m, shape ``(n_axes,)``."""
        return np.array([axis.end_position for axis in self._axes])

    def sample(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Positions, velocities and accelerations of all axes at time(s) ``t``.

        Parameters
        ----------
        t : float or array_like
            Absolute time(s), s.

        Returns
        -------
        position, velocity, acceleration : ndarray
            Each of shape ``(n_axes,) + np.shape(t)``, in m, m/s, m/s^2.

        """
        samples = [axis.sample(t) for axis in self._axes]
        return tuple(np.stack([s[i] for s in samples]) for i in range(3))  # type: ignore


def _check_vector(name: str, values: object) -> np.ndarray:
    try:
        array = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise PlanningError(f'{name} must be a sequence of numbers, got {values!r}') from None
    if array.ndim != 1 or array.size == 0:
        raise PlanningError(f'{name} must be a non-empty 1-D sequence, got shape {array.shape}')
    bad = np.flatnonzero(~np.isfinite(array))
    if bad.size:
        raise PlanningError(f'{name}[{bad[0]}] must be finite, got {float(array[bad[0]])!r}')
    return array


def plan_coordinated_move(start: Sequence[float], target: Sequence[float],
                          limits: Sequence[MoveLimits],
                          start_time: float = 0.0) -> CoordinatedMove:
    """
    Plan a move of several axes that start together and arrive together.

    Method: each axis' fastest move (:func:`plan_move`) gives its duration ``T_i``; the
    move takes ``T = max T_i``. Every other axis is re-planned under its limits scaled for
    the time-stretch factor ``k_i = T / T_i`` (velocity / k, acceleration / k^2,
    jerk / k^3, see :meth:`MoveLimits.scaled_in_time`). That yields exactly its fastest
    profile stretched in time by ``k_i >= 1``, so it ends at ``T`` and stays within its own
    limits. Each axis keeps the shape of its own fastest profile, so the path in space is
    a straight line only when the axes' profiles have the same shape (for example equal
    limits and equal distances); use :func:`time_parameterise_path` for a straight line.

    Parameters
    ----------
    start, target : sequence of float
        Start and target positions, m, one per axis.
    limits : sequence of MoveLimits
        Limits, one per axis.
    start_time : float, optional
        Time at which all axes start, s.

    Returns
    -------
    CoordinatedMove
        The coordinated move.

    Raises
    ------
    PlanningError
        If the lengths differ, a value is not finite, or a limit is not a MoveLimits.

    """
    start_arr = _check_vector('start', start)
    target_arr = _check_vector('target', target)
    if start_arr.size != target_arr.size:
        raise PlanningError(
            f'start has {start_arr.size} axes but target has {target_arr.size}')
    lims = _check_limits_list(limits, start_arr.size)
    start_time = _finite_float('start_time', start_time)
    fastest = [plan_move(s, g, lim, start_time)
               for s, g, lim in zip(start_arr, target_arr, lims)]
    duration = max(p.duration for p in fastest)
    axes = []
    for s, g, lim, profile in zip(start_arr, target_arr, lims, fastest):
        if 0.0 < profile.duration < duration:
            profile = plan_move(s, g, lim.scaled_in_time(duration / profile.duration),
                                start_time)
        axes.append(profile)
    return CoordinatedMove(axes)


# --------------------------------------------------------------------------------------
# Timed profiles
# --------------------------------------------------------------------------------------

def _pchip_slopes(times: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """
    Knot slopes of the monotone cubic Hermite interpolant, zero at both ends.

    Interior slopes are the weighted harmonic mean of the adjacent secants (Fritsch and
    Butland, as in scipy's PchipInterpolator), zero where the secants change sign or one
    is zero. End slopes are zero: the profile starts and ends at rest.
    """
    slopes = np.zeros_like(positions)
    if times.size < 3:
        return slopes
    h = np.diff(times)[:, None]
    delta = np.diff(positions, axis=0) / h
    d0, d1 = delta[:-1], delta[1:]
    h0, h1 = h[:-1], h[1:]
    w1 = 2.0 * h1 + h0
    w2 = h1 + 2.0 * h0
    same_sign = d0 * d1 > 0.0
    with np.errstate(divide='ignore', invalid='ignore'):
        mean = (w1 + w2) / (w1 / d0 + w2 / d1)
    slopes[1:-1] = np.where(same_sign, mean, 0.0)
    return slopes


#: Points of a profile closer than this to a splicing profile's first point are the same
#: point (:meth:`TimedProfile.spliced`), s.
SPLICE_TIME_TOLERANCE = 1e-6


class TimedProfile:
    """
    A validated sequence of timed multi-axis points, interpolated in between.

    Interpolation is a cubic Hermite per axis through every point, with the given
    ``velocities`` as the knot slopes when there are any; otherwise it is a monotone
    piecewise-cubic Hermite (PCHIP) per axis: it passes
    through every point, is continuous in position and velocity (C1), and never
    overshoots: on each segment the position stays between the segment's two end
    points. The knot slopes are zero at the first and last point, so the profile starts
    and ends at rest and joins the holds smoothly: before ``times[0]`` it holds the first
    point, after ``times[-1]`` the last.

    Parameters
    ----------
    times : array_like, shape (N,)
        Strictly increasing times, s, with ``times[0] >= 0``.
    positions : array_like, shape (N, n_axes)
        Positions of the axes at ``times``, m.
    limits : sequence of MoveLimits, optional
        Per-axis limits. When given, the profile must be feasible: every segment velocity
        ``(p[k+1] - p[k]) / (t[k+1] - t[k])`` within ``max_velocity`` and, at every
        interior point, the finite-difference acceleration between the two adjacent
        segments (velocity change divided by the mean of their durations) within
        ``max_acceleration``. The transitions from and to rest at the ends and the jerk
        are not checked.
    travel : sequence of (low, high), optional
        Per-axis travel range, m; every point must lie within ``[low, high]``.
    axis_names : sequence of str, optional
        Names used in error messages (default ``axis 0``, ``axis 1``, ...).
    velocities : array_like, shape (N, n_axes), optional
        Velocities at the points, m/s (finite, within ``max_velocity``): cubic Hermite
        interpolation with these slopes (it may overshoot between points, as the caller's
        velocities ask).

    Raises
    ------
    PlanningError
        If there is no point, a value is not finite, the times are negative or not
        strictly increasing, a point is outside travel, or a segment exceeds a limit;
        the message names the index, axis and excess.

    Notes
    -----
    To replace the tail of a trajectory in progress by a newer one, use :meth:`spliced`
    rather than switching between profiles, so that the join is interpolated too.

    """

    def __init__(self, times: np.ndarray, positions: np.ndarray,
                 limits: Sequence[MoveLimits] | None = None,
                 travel: Sequence[tuple[float, float]] | None = None,
                 *, axis_names: Sequence[str] | None = None,
                 velocities: np.ndarray | None = None) -> None:
        t, p, names = self._check_points(times, positions, axis_names)
        self._travel = None
        if travel is not None:
            self._travel = self._check_travel(travel, p, t, names)
        self._limits = None
        if limits is not None:
            self._limits = _check_limits_list(limits, p.shape[1])
            self._check_feasible(t, p, self._limits, names)
        t.flags.writeable = False
        p.flags.writeable = False
        self._times = t
        self._positions = p
        self._axis_names = None if axis_names is None else tuple(axis_names)
        if velocities is None:
            self._slopes = _pchip_slopes(t, p)
        else:
            self._slopes = self._check_velocities(velocities, p, names)

    @staticmethod
    def _check_points(times: np.ndarray, positions: np.ndarray,
                      axis_names: Sequence[str] | None
                      ) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """Check times and positions; return them as new float arrays and the axes' names."""
        try:
            t = np.array(times, dtype=float)
            p = np.array(positions, dtype=float)
        except (TypeError, ValueError) as exc:
            raise PlanningError(f'times and positions must be numeric arrays: {exc}') from None
        if t.ndim != 1:
            raise PlanningError(f'times must be 1-D, got shape {t.shape}')
        if t.size == 0:
            raise PlanningError('a timed profile needs at least one point, got 0')
        if p.ndim != 2 or p.shape[0] != t.size or p.shape[1] == 0:
            raise PlanningError(
                f'positions must have shape (N, n_axes) = ({t.size}, n_axes >= 1), '
                f'got {p.shape}')
        n_axes = p.shape[1]
        if axis_names is None:
            names = [f'axis {i}' for i in range(n_axes)]
        else:
            names = [f'axis {name!r}' for name in axis_names]
            if len(names) != n_axes:
                raise PlanningError(f'axis_names has {len(names)} entries for {n_axes} axes')
        bad = np.flatnonzero(~np.isfinite(t))
        if bad.size:
            raise PlanningError(f'times[{bad[0]}] must be finite, got {float(t[bad[0]])!r}')
        bad_k, bad_i = np.nonzero(~np.isfinite(p))
        if bad_k.size:
            k, i = bad_k[0], bad_i[0]
            raise PlanningError(
                f'position of point {k} on {names[i]} must be finite, got {float(p[k, i])!r}')
        if t[0] < 0.0:
            raise PlanningError(f'times[0] = {float(t[0])!r} s must be >= 0')
        bad = np.flatnonzero(np.diff(t) <= 0.0)
        if bad.size:
            k = bad[0] + 1
            raise PlanningError(
                f'times must be strictly increasing: times[{k}] = {float(t[k])!r} s is not after '
                f'times[{k - 1}] = {float(t[k - 1])!r} s')
        return t, p, names

    def _check_velocities(self, velocities: np.ndarray, p: np.ndarray,
                          names: list[str]) -> np.ndarray:
        """Check the given knot velocities against the limits; return them read-only."""
        v = np.array(velocities, dtype=float)
        if v.shape != p.shape:
            raise PlanningError(f'velocities must have the shape of positions {p.shape}, '
                                f'got {v.shape}')
        bad_k, bad_i = np.nonzero(~np.isfinite(v))
        if bad_k.size:
            raise PlanningError(f'velocity of point {bad_k[0]} on {names[bad_i[0]]} must '
                                f'be finite, got {float(v[bad_k[0], bad_i[0]])!r}')
        if self._limits is not None:
            vmax = np.array([lim.max_velocity for lim in self._limits])
            over_k, over_i = np.nonzero(np.abs(v) > vmax)
            if over_k.size:
                k, i = over_k[0], over_i[0]
                raise PlanningError(f'velocity of point {k} on {names[i]} '
                                    f'{float(v[k, i]):.6g} m/s exceeds max_velocity '
                                    f'{vmax[i]:.6g} m/s')
        v.flags.writeable = False
        return v

    @staticmethod
    def _check_travel(travel: Sequence[tuple[float, float]], p: np.ndarray, t: np.ndarray,
                      names: list[str]) -> tuple[tuple[float, float], ...]:
        ranges = []
        try:
            items = list(travel)
        except TypeError:
            raise PlanningError('travel must be a sequence of (low, high) pairs') from None
        if len(items) != p.shape[1]:
            raise PlanningError(f'travel has {len(items)} entries for {p.shape[1]} axes')
        for i, pair in enumerate(items):
            try:
                low, high = pair
            except (TypeError, ValueError):
                raise PlanningError(
                    f'travel of {names[i]} must be a (low, high) pair, got {pair!r}') from None
            low = _finite_float(f'travel low of {names[i]}', low)
            high = _finite_float(f'travel high of {names[i]}', high)
            if not low < high:
                raise PlanningError(
                    f'travel of {names[i]} must have low < high, got [{low!r}, {high!r}] m')
            outside = np.flatnonzero((p[:, i] < low) | (p[:, i] > high))
            if outside.size:
                k = outside[0]
                raise PlanningError(
                    f'point {k} (t = {t[k]:.6g} s) on {names[i]} is at {p[k, i]:.9g} m, '
                    f'outside travel [{low:.9g}, {high:.9g}] m '
                    f'({outside.size} point(s) outside)')
            ranges.append((low, high))
        return tuple(ranges)

    @staticmethod
    def _check_feasible(t: np.ndarray, p: np.ndarray, limits: tuple[MoveLimits, ...],
                        names: list[str]) -> None:
        if t.size < 2:
            return
        h = np.diff(t)
        vel = np.diff(p, axis=0) / h[:, None]
        acc = np.diff(vel, axis=0) / ((h[:-1] + h[1:]) / 2.0)[:, None]
        for i, lim in enumerate(limits):
            excess = np.abs(vel[:, i]) - lim.max_velocity * (1.0 + _LIMIT_RTOL)
            if np.any(excess > 0.0):
                k = int(np.argmax(excess))
                v = abs(vel[k, i])
                raise PlanningError(
                    f'segment {k} (t = {t[k]:.6g} s to {t[k + 1]:.6g} s) on {names[i]} needs '
                    f'velocity {v:.6g} m/s, exceeding max_velocity {lim.max_velocity:.6g} m/s '
                    f'by {v - lim.max_velocity:.3g} m/s '
                    f'({100.0 * (v / lim.max_velocity - 1.0):.3g} %); '
                    f'{int(np.sum(excess > 0.0))} segment(s) too fast, worst shown')
            if acc.shape[0] == 0:
                continue
            excess = np.abs(acc[:, i]) - lim.max_acceleration * (1.0 + _LIMIT_RTOL)
            if np.any(excess > 0.0):
                k = int(np.argmax(excess))
                a = abs(acc[k, i])
                raise PlanningError(
                    f'point {k + 1} (t = {t[k + 1]:.6g} s, between segments {k} and {k + 1}) '
                    f'on {names[i]} needs acceleration {a:.6g} m/s^2, exceeding '
                    f'max_acceleration {lim.max_acceleration:.6g} m/s^2 by '
                    f'{a - lim.max_acceleration:.3g} m/s^2 '
                    f'({100.0 * (a / lim.max_acceleration - 1.0):.3g} %); '
                    f'{int(np.sum(excess > 0.0))} point(s) too abrupt, worst shown')

    @property
    def times(self) -> np.ndarray:
        """Point times, s, shape ``(N,)`` (read-only)."""
        return self._times

    @property
    def positions(self) -> np.ndarray:
        """Point positions, m, shape ``(N, n_axes)`` (read-only)."""
        return self._positions

    @property
    def slopes(self) -> np.ndarray:
        """Knot velocities of the interpolant, m/s, shape ``(N, n_axes)``."""
        return self._slopes

    @property
    def n_axes(self) -> int:
        """Axis count."""
        return self._positions.shape[1]

    @property
    def limits(self) -> tuple[MoveLimits, ...] | None:
        """Limits the profile was validated against, or None."""
        return self._limits

    @property
    def travel(self) -> tuple[tuple[float, float], ...] | None:
        """Travel ranges the profile was validated against, or None."""
        return self._travel

    @property
    def start_time(self) -> float:
        """Time of the first point, s."""
        return float(self._times[0])

    @property
    def end_time(self) -> float:
        """Time of the last point, s."""
        return float(self._times[-1])

    @property
    def duration(self) -> float:
        """Time from the first to the last point, s (0 for a single point)."""
        return float(self._times[-1] - self._times[0])

    def sample(self, t: float | np.ndarray) -> np.ndarray:
        """
        Interpolated positions at time(s) ``t``.

        Parameters
        ----------
        t : float or array_like
            Time(s), s, on the same time base as :attr:`times`.

        Returns
        -------
        ndarray
            Positions, m, of shape ``(n_axes,) + np.shape(t)``.

        """
        t = np.asarray(t, dtype=float)
        flat = t.reshape(-1)
        times, pos, slopes = self._times, self._positions, self._slopes
        if times.size == 1:
            out = np.repeat(pos[0][:, None], flat.size, axis=1)
            return out.reshape((self.n_axes,) + t.shape)
        tc = np.clip(flat, times[0], times[-1])
        k = np.clip(np.searchsorted(times, tc, side='right') - 1, 0, times.size - 2)
        h = times[k + 1] - times[k]
        s = ((tc - times[k]) / h)[:, None]
        s2, s3 = s * s, s * s * s
        h00 = 2.0 * s3 - 3.0 * s2 + 1.0
        h10 = s3 - 2.0 * s2 + s
        h01 = -2.0 * s3 + 3.0 * s2
        h11 = s3 - s2
        hh = h[:, None]
        out = (h00 * pos[k] + h10 * hh * slopes[k] + h01 * pos[k + 1]
               + h11 * hh * slopes[k + 1])
        # Exact at and after the last point (and at every knot up to rounding).
        out[flat >= times[-1]] = pos[-1]
        return out.T.reshape((self.n_axes,) + t.shape)

    def spliced(self, newer: TimedProfile, keep_after: float = -math.inf) -> TimedProfile:
        """
        Return this profile up to the first point of ``newer``, then ``newer``.

        Points of this profile at or after ``newer.times[0] - SPLICE_TIME_TOLERANCE`` are
        replaced: a streamed chunk that starts at a point the previous chunk ended with
        carries that point's time with the rounding of its own stamp (absolute times near
        1.8e9 s as float carry about 0.24 us), and keeping both copies would put a
        sub-microsecond segment into the interpolation, which brings the PCHIP to rest at
        every join. The result is validated against this profile's limits and travel, so
        an infeasible join is refused.

        Parameters
        ----------
        newer : TimedProfile
            The profile that replaces this one from its first point's time on.
        keep_after : float
            Points of this profile before this time (s) are dropped, all but the last one
            before the segment that contains it, so the profile from ``keep_after`` on is
            interpolated exactly as without dropping (a stream that is spliced for hours
            stays short).

        Returns
        -------
        TimedProfile
            The combined profile.

        Raises
        ------
        PlanningError
            If the axis counts differ or the combined profile is infeasible.

        """
        if not isinstance(newer, TimedProfile):
            raise PlanningError(f'newer must be a TimedProfile, got {type(newer).__name__}')
        if newer.n_axes != self.n_axes:
            raise PlanningError(
                f'newer profile has {newer.n_axes} axes, this one has {self.n_axes}')
        keep = self._times < newer.times[0] - SPLICE_TIME_TOLERANCE
        # the PCHIP slope at a point depends on its neighbours: keep the point before the
        # segment that contains keep_after as the (zero-slope) first point
        first = max(int(np.searchsorted(self._times, keep_after, side='right')) - 2, 0)
        keep[:first] = False
        return TimedProfile(np.concatenate([self._times[keep], newer.times]),
                            np.concatenate([self._positions[keep], newer.positions]),
                            self._limits, self._travel, axis_names=self._axis_names)


# --------------------------------------------------------------------------------------
# Geometric paths
# --------------------------------------------------------------------------------------

def time_parameterise_path(points: np.ndarray, speed: float, limits: Sequence[MoveLimits],
                           sample_period: float = 1e-3) -> TimedProfile:
    """
    Time a polyline at a path speed, within per-axis limits, stopping at corners.

    Corner scheme: stop at every corner. Consecutive duplicate points are dropped and
    vertices where the direction does not change (collinear, same direction) are passed
    through. Each straight run between corners is travelled by a rest-to-rest S-curve in
    arc length (:func:`plan_move`) whose limits are the tightest of ``speed`` and, for each
    axis ``i`` with direction cosine ``u_i``, ``max_velocity_i / |u_i|``,
    ``max_acceleration_i / |u_i|`` and ``max_jerk_i / |u_i|``. The speed along the path
    therefore never exceeds ``speed`` and every axis stays within its limits. Each run is
    sampled uniformly at a period of at most ``sample_period``, with a sample exactly at
    every corner, and the result is validated as a :class:`TimedProfile` with ``limits``.

    Parameters
    ----------
    points : array_like, shape (N, n_axes)
        Vertices of the polyline, m.
    speed : float
        Path speed, m/s, finite and > 0.
    limits : sequence of MoveLimits
        Per-axis limits.
    sample_period : float, optional
        Largest spacing of the output samples, s.

    Returns
    -------
    TimedProfile
        Times from 0; a single point (after dropping duplicates) gives one sample.

    Raises
    ------
    PlanningError
        If a point is not finite, the shape is wrong, ``speed`` or ``sample_period`` is
        not finite and positive, or the limits do not match the axes.

    """
    try:
        pts = np.array(points, dtype=float)
    except (TypeError, ValueError):
        raise PlanningError('points must be a numeric array of shape (N, n_axes)') from None
    if pts.ndim != 2 or pts.shape[0] == 0 or pts.shape[1] == 0:
        raise PlanningError(f'points must have shape (N >= 1, n_axes >= 1), got {pts.shape}')
    bad_k, bad_i = np.nonzero(~np.isfinite(pts))
    if bad_k.size:
        k, i = bad_k[0], bad_i[0]
        raise PlanningError(f'points[{k}, {i}] must be finite, got {float(pts[k, i])!r}')
    speed = _finite_float('speed', speed)
    if speed <= 0.0:
        raise PlanningError(f'speed must be > 0, got {speed!r} m/s')
    sample_period = _finite_float('sample_period', sample_period)
    if sample_period <= 0.0:
        raise PlanningError(f'sample_period must be > 0, got {sample_period!r} s')
    lims = _check_limits_list(limits, pts.shape[1])

    keep = np.concatenate([[True], np.any(np.diff(pts, axis=0) != 0.0, axis=1)])
    pts = pts[keep]
    if pts.shape[0] == 1:
        return TimedProfile(np.zeros(1), pts, lims)
    seg = np.diff(pts, axis=0)
    unit = seg / np.linalg.norm(seg, axis=1)[:, None]
    corner = np.concatenate(
        [[True], np.sum(unit[:-1] * unit[1:], axis=1) < 1.0 - _COLLINEAR_TOL, [True]])
    vertices = pts[corner]

    all_times = [np.zeros(1)]
    all_pos = [vertices[:1]]
    t_offset = 0.0
    for k, (a, b) in enumerate(zip(vertices[:-1], vertices[1:])):
        if k % YIELD_EVERY == YIELD_EVERY - 1:
            # many short numpy calls, each releasing and retaking the interpreter lock, keep
            # the other threads of the process (a node's executor) from it: let them run
            time.sleep(0)
        length = float(np.linalg.norm(b - a))
        u = (b - a) / length
        v_path, a_path, j_path = speed, math.inf, math.inf
        for ui, lim in zip(np.abs(u), lims):
            if ui > 0.0:
                v_path = min(v_path, lim.max_velocity / ui)
                a_path = min(a_path, lim.max_acceleration / ui)
                j_path = min(j_path, lim.max_jerk / ui)
        move = plan_move(0.0, length, MoveLimits(v_path, a_path, j_path))
        n = max(1, math.ceil(move.duration / sample_period - 1e-9))
        local = np.linspace(0.0, move.duration, n + 1)[1:]
        s = move.sample(local)[0]
        run = a + s[:, None] * u
        run[-1] = b
        all_times.append(t_offset + local)
        all_pos.append(run)
        t_offset += move.duration
    return TimedProfile(np.concatenate(all_times), np.concatenate(all_pos), lims)


def arc_points(center: Sequence[float], radius: float, start_angle: float,
               end_angle: float, n: int) -> np.ndarray:
    """
    Points of a circular arc in a plane.

    Parameters
    ----------
    center : sequence of 2 floats
        Centre of the arc, m.
    radius : float
        Radius, m, finite and > 0.
    start_angle, end_angle : float
        Angles of the first and last point, rad, counter-clockwise from the first axis;
        ``end_angle < start_angle`` runs clockwise.
    n : int
        Number of points, >= 2, both ends included.

    Returns
    -------
    ndarray, shape (n, 2)
        The points, m.

    """
    c = _check_vector('center', center)
    if c.size != 2:
        raise PlanningError(f'center must have 2 coordinates, got {c.size}')
    radius = _finite_float('radius', radius)
    if radius <= 0.0:
        raise PlanningError(f'radius must be > 0, got {radius!r} m')
    start_angle = _finite_float('start_angle', start_angle)
    end_angle = _finite_float('end_angle', end_angle)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
        raise PlanningError(f'n must be an integer >= 2, got {n!r}')
    angles = np.linspace(start_angle, end_angle, int(n))
    return c + radius * np.column_stack([np.cos(angles), np.sin(angles)])


def circle_points(center: Sequence[float], radius: float, n: int) -> np.ndarray:
    """
    Build a closed polyline of ``n`` segments on a circle, counter-clockwise from angle 0.

    Parameters
    ----------
    center : sequence of 2 floats
        Centre, m.
    radius : float
        Radius, m, finite and > 0.
    n : int
        Number of segments, >= 3.

    Returns
    -------
    ndarray, shape (n + 1, 2)
        The points, m; the last point equals the first exactly.

    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 3:
        raise PlanningError(f'n must be an integer >= 3, got {n!r}')
    pts = arc_points(center, radius, 0.0, 2.0 * math.pi, int(n) + 1)
    pts[-1] = pts[0]
    return pts
