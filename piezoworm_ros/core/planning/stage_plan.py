"""
What the stage node streams and measures, on top of :mod:`piezoworm_ros.core.planning.planner`.

ROS-free (numpy only), SI units, absolute times on the stage's clock.

:class:`StagePlan`
    One job of the stage: an approach move (a
    :class:`~piezoworm_ros.core.planning.planner.CoordinatedMove`
    from where the axes hold to a target or to a profile's first point), a dwell, and
    optionally a :class:`~piezoworm_ros.core.planning.planner.TimedProfile` placed on the absolute
    time base. :meth:`StagePlan.chunk` gives the points to stream for a time window, on a
    grid that is the same for every chunk, so consecutive chunks share their join point.
:func:`plan_stage_move`, :func:`plan_stage_profile`
    Build the plans.
:class:`TrackingAccumulator`
    Eq. (11) over the axes' state streams: pairs each sample of the first axis with the
    nearest-in-time sample of every other axis (within a tolerance), keeps the RMS, the
    maximum and the number of pairs for a time window.
"""

from __future__ import annotations

from collections import deque
import math
from typing import Sequence

import numpy as np
from piezoworm_ros.core.planning.planner import (MoveLimits, plan_coordinated_move, PlanningError,
                                                 TimedProfile)

__all__ = ['StagePlan', 'TrackingAccumulator', 'plan_stage_move', 'plan_stage_profile']


class StagePlan:
    """
    An approach move, a dwell, then optionally a timed profile, on absolute time.

    Parameters
    ----------
    approach : CoordinatedMove
        The point-to-point move from the start (its ``start_time`` is the plan's).
    profile : TimedProfile, optional
        The profile; its time 0 is placed at ``approach.end_time + dwell``, so its first
        point is at ``approach.end_time + dwell + profile.times[0]`` (held until then).
    dwell : float
        Hold at the profile's first point before the profile starts, s (>= 0).
    point_period : float
        Spacing of the streamed points, s (> 0).

    Notes
    -----
    Before ``start_time`` the plan holds its start, after ``end_time`` its last position.
    The tracking window (:attr:`track_start`, :attr:`track_end`) is the profile's first to
    last point; for a move it is ``None``.

    """

    def __init__(self, approach, profile: TimedProfile | None = None, dwell: float = 0.0,
                 point_period: float = 1e-3) -> None:
        if not (math.isfinite(point_period) and point_period > 0.0):
            raise PlanningError(f'point_period must be finite and > 0, got {point_period!r} s')
        if not (math.isfinite(dwell) and dwell >= 0.0):
            raise PlanningError(f'dwell must be finite and >= 0, got {dwell!r} s')
        self.approach = approach
        self.profile = profile
        self.point_period = float(point_period)
        self.start_time = float(approach.start_time)
        if profile is None:
            self.profile_origin = None
            self.track_start = None
            self.track_end = None
            self.end_time = float(approach.end_time)
            self.target = np.array(approach.end_positions, dtype=float)
            self._grid_origin = self.start_time
        else:
            if profile.n_axes != approach.n_axes:
                raise PlanningError(f'profile has {profile.n_axes} axes, the approach '
                                    f'{approach.n_axes}')
            self.profile_origin = float(approach.end_time) + float(dwell)
            self.track_start = self.profile_origin + profile.start_time
            self.track_end = self.profile_origin + profile.end_time
            self.end_time = self.track_end
            self.target = np.array(profile.positions[-1], dtype=float)
            self._grid_origin = self.track_start  # the profile's first point is a grid point

    @property
    def n_axes(self) -> int:
        """Axis count."""
        return self.approach.n_axes

    @property
    def duration(self) -> float:
        """Time from the start of the approach to the end, s."""
        return self.end_time - self.start_time

    def sample(self, t: float | np.ndarray) -> np.ndarray:
        """
        Positions at absolute time(s) ``t``.

        Parameters
        ----------
        t : float or ndarray
            Absolute time(s) (s).

        Returns
        -------
        ndarray
            Positions (m), shape ``(n_axes,) + np.shape(t)``.

        """
        t = np.asarray(t, dtype=float)
        if self.profile is not None and np.all(t >= self.profile_origin):
            return self.profile.sample(t - self.profile_origin)   # the approach is over
        out = np.asarray(self.approach.sample(t)[0], dtype=float)
        if self.profile is not None:
            late = t >= self.profile_origin
            if np.any(late):
                if t.ndim == 0:
                    out = self.profile.sample(t - self.profile_origin)
                else:
                    out = out.copy()
                    out[:, late] = self.profile.sample(t[late] - self.profile_origin)
        return out

    def progress(self, t: float) -> float:
        """
        Fraction done at time ``t``: of the profile if there is one, else of the move.

        Parameters
        ----------
        t : float
            Absolute time (s).

        Returns
        -------
        float
            0 to 1.

        """
        start, end = ((self.start_time, self.end_time) if self.profile is None
                      else (self.track_start, self.track_end))
        if end <= start:
            return 1.0 if t >= end else 0.0
        return float(min(1.0, max(0.0, (t - start) / (end - start))))

    def grid_index(self, t: float) -> int:
        """
        Index of the last grid point at or before ``t`` (grid points: origin + k period).

        Parameters
        ----------
        t : float
            Absolute time (s).

        Returns
        -------
        int
            The grid index ``k``.

        """
        return int(math.floor((t - self._grid_origin) / self.point_period + 1e-9))

    def first_index(self) -> int:
        """Index of the first grid point to stream (at or before :attr:`start_time`)."""
        return self.grid_index(self.start_time)

    def last_index(self) -> int:
        """Index of the first grid point at or after :attr:`end_time` (the last streamed)."""
        return int(math.ceil((self.end_time - self._grid_origin) / self.point_period - 1e-9))

    def chunk(self, k_from: int, t_to: float) -> tuple[np.ndarray, np.ndarray, int]:
        """
        Points from grid index ``k_from`` to the last grid point at or before ``t_to``.

        At least two points are returned (``k_from`` and the next), never beyond
        :meth:`last_index`.

        Parameters
        ----------
        k_from : int
            Grid index of the first point (the previous chunk's last).
        t_to : float
            Absolute time up to which to stream (s).

        Returns
        -------
        times : ndarray, shape (M,)
            Absolute times, s.
        positions : ndarray, shape (n_axes, M)
            Positions, m.
        k_last : int
            Grid index of the last point (the next chunk starts there).

        """
        k_last = min(max(self.grid_index(t_to), k_from + 1), self.last_index())
        k_last = max(k_last, k_from)
        ks = np.arange(k_from, k_last + 1)
        times = self._grid_origin + ks * self.point_period
        return times, self.sample(times), int(k_last)


def _check_start(start: Sequence[float], n_axes: int) -> np.ndarray:
    arr = np.asarray(start, dtype=float).reshape(-1)
    if arr.size != n_axes or not np.all(np.isfinite(arr)):
        raise PlanningError(f'start position must be {n_axes} finite values, got {start!r}')
    return arr


def plan_stage_move(start: Sequence[float], target: Sequence[float],
                    limits: Sequence[MoveLimits], start_time: float,
                    travel: Sequence[tuple[float, float]] | None = None,
                    axis_names: Sequence[str] | None = None,
                    point_period: float = 1e-3) -> StagePlan:
    """
    Plan a coordinated point-to-point move of all axes from ``start`` to ``target``.

    ``target`` is checked against ``travel`` first; the message names the axis.

    Parameters
    ----------
    start, target : sequence of float
        Where the axes are and where they go (m), one per axis.
    limits : sequence of MoveLimits
        Limits, one per axis.
    start_time : float
        Absolute time the move starts (s).
    travel : sequence of (low, high), optional
        Per-axis travel range (m).
    axis_names : sequence of str, optional
        Names for the messages.
    point_period : float
        Spacing of the streamed points (s).

    Returns
    -------
    StagePlan
        The move, without a profile.

    Raises
    ------
    PlanningError
        For a target that is not finite or outside travel, or a bad start or limit.

    """
    target_arr = np.asarray(target, dtype=float).reshape(-1)
    names = list(axis_names) if axis_names is not None else [
        f'axis {i}' for i in range(target_arr.size)]
    for i, value in enumerate(target_arr):
        if not math.isfinite(value):
            raise PlanningError(f'target of {names[i]} must be finite, got {value!r}')
        if travel is not None:
            low, high = travel[i]
            if not low <= value <= high:
                raise PlanningError(f'target of {names[i]} {value:.9g} m is outside travel '
                                    f'[{low:.9g}, {high:.9g}] m')
    start_arr = _check_start(start, target_arr.size)
    move = plan_coordinated_move(start_arr, target_arr, limits, start_time)
    return StagePlan(move, None, 0.0, point_period)


def plan_stage_profile(start: Sequence[float], profile: TimedProfile,
                       limits: Sequence[MoveLimits], start_time: float,
                       dwell: float = 0.0, point_period: float = 1e-3,
                       profile_origin: float | None = None) -> StagePlan:
    """
    Approach ``profile``'s first point from ``start``, dwell, then follow the profile.

    With ``start`` already at the first point (the approach has zero length) there is no
    dwell: the profile's time 0 is ``start_time``. With ``profile_origin`` the profile's
    time 0 is put there instead (a profile scheduled at a given time), the approach ending
    ``dwell`` before it.

    Parameters
    ----------
    start : sequence of float
        Where the axes are (m), one per axis.
    profile : TimedProfile
        The profile (times from its own 0).
    limits : sequence of MoveLimits
        Limits of the approach, one per axis.
    start_time : float
        Absolute time the approach starts (s).
    dwell : float
        Hold at the first point before the profile (s).
    point_period : float
        Spacing of the streamed points (s).
    profile_origin : float, optional
        Absolute time of the profile's time 0 (s).

    Returns
    -------
    StagePlan
        Approach, dwell and profile.

    Raises
    ------
    PlanningError
        If the approach, started at ``start_time``, cannot end by ``profile_origin``, or
        for a bad start or limit.

    """
    start_arr = _check_start(start, profile.n_axes)
    move = plan_coordinated_move(start_arr, profile.positions[0], limits, start_time)
    plan = StagePlan(move, profile, dwell if move.duration > 0.0 else 0.0, point_period)
    if profile_origin is None:
        return plan
    shift = profile_origin - plan.profile_origin
    if not shift >= 0.0:
        raise PlanningError(f'the profile is scheduled to start at {profile_origin:.6f} s but '
                            f'its first point cannot be reached before '
                            f'{plan.profile_origin:.6f} s')
    move = plan_coordinated_move(start_arr, profile.positions[0], limits, start_time + shift)
    return StagePlan(move, profile, plan.profile_origin - plan.approach.end_time, point_period)


class TrackingAccumulator:
    """
    RMS and maximum of eq. (11) over a time window, from per-axis state samples.

    Pairing: every sample of axis 0 whose time lies in ``[start, end]`` is paired with the
    nearest-in-time sample of each other axis; the pair counts only if every partner lies
    within ``tolerance`` of it (otherwise it is dropped and counted in
    :attr:`unpaired`). A partner is chosen once a later sample of that axis has arrived (or
    at :meth:`finish`), so the result does not depend on arrival order across axes. Each
    axis' samples must arrive in time order (older ones are ignored). Because the mean of
    ``e_x^2 + e_y^2`` does not depend on which samples are paired, the RMS is insensitive
    to the pairing; the maximum is that of the paired samples.

    Parameters
    ----------
    n_axes : int
        Number of axes (>= 1).
    start, end : float
        The window (absolute times, s).
    tolerance : float
        Largest time offset of a partner sample, s.
    keep : bool
        Keep the paired samples (:attr:`times`, :attr:`errors`) for plotting.

    """

    def __init__(self, n_axes: int, start: float, end: float, tolerance: float,
                 keep: bool = False) -> None:
        if n_axes < 1:
            raise PlanningError(f'n_axes must be >= 1, got {n_axes!r}')
        self.n_axes = int(n_axes)
        self.start = float(start)
        self.end = float(end)
        self.tolerance = float(tolerance)
        self.keep = keep
        self._pending = [deque() for _ in range(self.n_axes)]
        self._last_time = [-math.inf] * self.n_axes
        self.sum_sq = 0.0
        self.count = 0
        self.max_error = 0.0
        self.last_error = math.nan
        self.unpaired = 0
        self.times: list[float] = []
        self.errors: list[float] = []

    @property
    def rms(self) -> float:
        """RMS of the paired eq. (11) errors so far, m (0 before the first pair)."""
        return math.sqrt(self.sum_sq / self.count) if self.count else 0.0

    def add(self, axis: int, t: float, error: float) -> None:
        """
        Add one state sample of an axis.

        Parameters
        ----------
        axis : int
            Index of the axis.
        t : float
            Stamp of the state (s).
        error : float
            Its error, setpoint - position (m).

        """
        if t <= self._last_time[axis] or not math.isfinite(error):
            return
        self._last_time[axis] = t
        if axis != 0 and t < self.start - self.tolerance:
            # keep only the latest early sample: it may still be the nearest partner
            self._pending[axis].clear()
        if axis == 0 and not self.start <= t <= self.end:
            return
        self._pending[axis].append((t, error))
        self._pair(final=False)

    def finish(self) -> None:
        """Pair what is left with the samples that have arrived (end of the window)."""
        self._pair(final=True)

    def _partner(self, axis: int, t0: float, final: bool):
        """Nearest sample of ``axis`` to ``t0``; None to wait; False if none in tolerance."""
        queue = self._pending[axis]
        while len(queue) >= 2 and queue[1][0] <= t0:
            queue.popleft()
        if not queue:
            return None if not final else False
        if queue[0][0] > t0:  # only later samples
            best = queue[0]
        elif len(queue) >= 2:
            best = min(queue[0], queue[1], key=lambda s: abs(s[0] - t0))
        elif final or self._last_time[axis] > t0 + self.tolerance:
            best = queue[0]
        else:
            return None  # a nearer, later sample may still come
        return best if abs(best[0] - t0) <= self.tolerance else False

    def _pair(self, final: bool) -> None:
        ref = self._pending[0]
        while ref:
            t0, e0 = ref[0]
            squares = e0 * e0
            ok = True
            for axis in range(1, self.n_axes):
                partner = self._partner(axis, t0, final)
                if partner is None:
                    return
                if partner is False:
                    ok = False
                    break
                squares += partner[1] * partner[1]
            ref.popleft()
            if not ok:
                self.unpaired += 1
                continue
            err = math.sqrt(squares)
            self.sum_sq += squares
            self.count += 1
            self.max_error = max(self.max_error, err)
            self.last_error = err
            if self.keep:
                self.times.append(t0)
                self.errors.append(err)
