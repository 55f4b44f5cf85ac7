"""
Goal admission: a stage request checked and turned into a :class:`StageJob`, ROS-free.

The stage node unpacks a ``~/move_to`` or ``~/follow_profile`` goal or a ``~/profile`` /
``~/path`` message into numbers and hands them here; a bad request raises
:class:`~piezoworm_ros.core.planning.planner.PlanningError` with the reason the node refuses
it with. :func:`check_move_duration` refuses a move too long from where the axes are, at goal
time; :func:`limit_problem` says when the stage's own planning limits exceed an axis'.
"""

from __future__ import annotations

import math
from typing import Callable, Mapping, Sequence

import numpy as np
from piezoworm_ros.core.planning.planner import (check_rate, MIN_VELOCITY, MoveLimits,
                                                 plan_coordinated_move, PlanningError,
                                                 time_parameterise_path, TimedProfile)
from piezoworm_ros.core.planning.stage_plan import plan_stage_move, plan_stage_profile
from piezoworm_ros.core.stage.job import JobSettings, MOVE, PROFILE, StageJob

__all__ = ['MAX_JOB_DURATION', 'MIN_GOAL_VELOCITY', 'MAX_PATH_POSES', 'MAX_PROFILE_POINTS',
           'AXIS_LIMITS', 'check_move_goal', 'check_move_duration', 'check_pose_count',
           'check_point_count', 'move_job', 'profile_job', 'check_profile_start',
           'profile_from_points', 'profile_along_path', 'limit_problem']

#: longest move, profile or path the stage takes, s
MAX_JOB_DURATION = 3600.0
#: smallest goal max_velocity taken, m/s (the planner's, for every entry)
MIN_GOAL_VELOCITY = MIN_VELOCITY
#: most poses a path may have: its planning (off the node's executor) stays within seconds
MAX_PATH_POSES = 10_000
#: most points a profile (JointTrajectory) may have: 100 s at 1 kHz (the mm circle, 20 s at
#: 1 kHz, has 20,001), decoded and checked off the node's executor within seconds
MAX_PROFILE_POINTS = 100_000
#: the axis node's parameters that bound the stage's: (axis parameter, stage parameter, sign)
AXIS_LIMITS = [('max_velocity', 'max_velocity', 1), ('max_acceleration', 'max_acceleration', 1),
               ('travel_min', 'travel_min', -1), ('travel_max', 'travel_max', 1)]


def check_move_goal(axes: Sequence[str], target: Sequence[float], max_velocity: float,
                    tolerance: float, travel: Sequence[tuple[float, float]]) -> None:
    """
    Check a MoveStage goal's numbers.

    Parameters
    ----------
    axes : sequence of str
        The stage's axes (a move needs two).
    target : sequence of float
        The goal's position per axis, m.
    max_velocity : float
        The goal's velocity cap, m/s (0: the stage's limits).
    tolerance : float
        The goal's tolerance, m (0: the stage's default).
    travel : sequence of (float, float)
        Each axis' soft travel range, m.

    Raises
    ------
    PlanningError
        With the reason of the first check that fails.

    """
    if len(axes) != 2:
        raise PlanningError(f'MoveStage needs 2 axes, the stage has {len(axes)}')
    check_rate('max_velocity', max_velocity, default='default')
    tol = tolerance
    if not (math.isfinite(tol) and tol >= 0.0):
        raise PlanningError(f'tolerance must be finite and >= 0 (0 = default), '
                            f'got {tol!r} m')
    for a, value, (lo, hi) in zip(axes, target, travel):
        if not math.isfinite(value):
            raise PlanningError(f'target {a} must be finite, got {value!r}')
        if not lo <= value <= hi:
            raise PlanningError(f'target {a} = {value:.9g} m is outside travel '
                                f'[{lo:.9g}, {hi:.9g}] m')


def _check_job_duration(duration: float, max_velocity: float, at_least: bool = False) -> None:
    """Refuse a move lasting more than :data:`MAX_JOB_DURATION`, naming the velocity asked."""
    if duration > MAX_JOB_DURATION:
        cap = (f'max_velocity {max_velocity:g} m/s' if max_velocity > 0.0
               else "the stage's max_velocity")
        raise PlanningError(f'the move would last {"at least " if at_least else ""}'
                            f'{duration:.6g} s, more than {MAX_JOB_DURATION:g} s ({cap})')


def check_move_duration(start: Sequence[float], target: Sequence[float],
                        limits: Sequence[MoveLimits], max_velocity: float,
                        reach: Sequence[float]) -> None:
    """
    Refuse, at goal time, a checked move (:func:`check_move_goal`) too long from any start near.

    The job plans from where the axes hold when it starts, which is known only within
    ``reach`` of where they are now: the bound is the plan from the start within reach
    nearest the target on each axis (a move's duration grows with its distance), so a move
    that would fit is never refused; the job's planner checks its own plan again.

    Parameters
    ----------
    start : sequence of float
        Each axis' setpoint now, m.
    target : sequence of float
        The goal's position per axis, m.
    limits : sequence of MoveLimits
        Per axis, velocity already capped by the goal's (as for :func:`move_job`).
    max_velocity : float
        The goal's velocity cap, m/s (0: the stage's limits), for the message.
    reach : sequence of float
        How far each axis may still move before the job plans, m (0: it holds; inf: not
        known, no bound on that axis).

    Raises
    ------
    PlanningError
        If even that plan lasts more than :data:`MAX_JOB_DURATION`.

    """
    near = [g if abs(g - s) <= r else s + math.copysign(r, g - s)
            for s, g, r in zip(start, target, reach)]
    duration = plan_coordinated_move(near, target, limits).duration
    _check_job_duration(duration, max_velocity, at_least=any(r > 0.0 for r in reach))


def check_pose_count(count: int) -> None:
    """
    Refuse a path of more than :data:`MAX_PATH_POSES` poses, before anything else of it is read.

    Raises
    ------
    PlanningError
        With the bound.

    """
    if count > MAX_PATH_POSES:
        raise PlanningError(f'the path has {count} poses, more than {MAX_PATH_POSES}')


def check_point_count(count: int) -> None:
    """
    Refuse a profile of more than :data:`MAX_PROFILE_POINTS` points, before anything else.

    Raises
    ------
    PlanningError
        With the bound.

    """
    if count > MAX_PROFILE_POINTS:
        raise PlanningError(f'the profile has {count} points, more than {MAX_PROFILE_POINTS}')


def move_job(target: Sequence[float], max_velocity: float, tolerance: float,
             axes: Sequence[str], limits: Sequence[MoveLimits],
             travel: Sequence[tuple[float, float]], point_period: float,
             settings: JobSettings) -> StageJob:
    """
    Make the job of a checked move (see :func:`check_move_goal`).

    Parameters
    ----------
    target : sequence of float
        Position per axis, m.
    max_velocity : float
        The goal's velocity cap, m/s, for the message of a move too long.
    tolerance : float
        The goal's tolerance, m (0: the settings').
    axes : sequence of str
        The axes' names.
    limits : sequence of MoveLimits
        Per axis, velocity already capped by the goal's.
    travel : sequence of (float, float)
        Each axis' soft travel range, m.
    point_period : float
        Spacing of the plan's points, s.
    settings : JobSettings
        The job parameters.

    Returns
    -------
    StageJob
        Its planner raises PlanningError when the move would last more than
        ``MAX_JOB_DURATION`` (the start may differ from the one checked at goal time, see
        :func:`check_move_duration`).

    """
    axes = list(axes)

    def planner(start, t0):
        plan = plan_stage_move(start, target, limits, t0, travel, axes, point_period)
        _check_job_duration(plan.duration, max_velocity)
        return plan
    return StageJob(MOVE, 'move_to', planner, settings, len(axes), axes, tolerance)


def profile_job(prof: TimedProfile, source: str, start_stamp: float, axes: Sequence[str],
                limits: Sequence[MoveLimits], dwell: float, point_period: float,
                settings: JobSettings) -> StageJob:
    """
    Make the job of a profile.

    Parameters
    ----------
    prof : TimedProfile
        The profile, columns in ``axes`` order.
    source : str
        What the job came from, for its messages.
    start_stamp : float
        Time at which the profile's time 0 is scheduled, s (0: as soon as possible).
    axes : sequence of str
        The axes' names.
    limits : sequence of MoveLimits
        Per axis, for the approach.
    dwell : float
        Rest at the profile's first point before it starts, s.
    point_period : float
        Spacing of the plan's points, s.
    settings : JobSettings
        The job parameters.

    Returns
    -------
    StageJob

    """
    def planner(start, t0):
        return plan_stage_profile(start, prof, limits, t0, dwell, point_period,
                                  start_stamp if start_stamp > 0.0 else None)
    return StageJob(PROFILE, source, planner, settings, len(axes), axes)


def check_profile_start(stamp: float, end_time: float, now: float,
                        max_start_delay: float = math.inf) -> None:
    """
    Refuse a profile scheduled wholly in the past, or further ahead than ``max_start_delay``.

    Parameters
    ----------
    stamp : float
        Time of the profile's time 0, s (0: as soon as possible, never refused).
    end_time : float
        The profile's end on its own time, s.
    now : float
        Time now, on the time base of ``stamp``, s.
    max_start_delay : float, optional
        Furthest ahead of ``now`` the stamp may be, s (a stamp beyond is a mistake more
        often than a plan, and would hold the stage idle and busy).

    Raises
    ------
    PlanningError
        If the profile ended before ``now`` or starts too far ahead.

    """
    if stamp > 0.0 and stamp + end_time < now:
        raise PlanningError(f'the profile stamped {stamp:.6f} s ended '
                            f'{now - stamp - end_time:.3f} s ago')
    if stamp > 0.0 and stamp - now > max_start_delay:
        raise PlanningError(f'the profile stamped {stamp:.6f} s starts {stamp - now:.6g} s '
                            f'ahead, more than max_start_delay {max_start_delay:g} s')


def _optional_fields(field: str, rows: Sequence[Sequence[float]], joints: int) -> bool:
    """
    Check one optional field of every point (velocities, accelerations or effort).

    Each point's must be empty or have one finite value per joint, the same on every point.

    Returns
    -------
    bool
        Whether the points carry it.

    Raises
    ------
    PlanningError
        Naming the field and the first point that breaks the rule.

    """
    present = None
    for k, row in enumerate(rows):
        n = len(row)
        if n not in (0, joints):
            raise PlanningError(f'point {k} has {n} {field} for {joints} joints (give none '
                                f'or one per joint)')
        if present is None:
            present = n > 0
        elif present != (n > 0):
            raise PlanningError(f'point {k} {"lacks" if present else "has"} {field}: give '
                                f'them on every point or on none')
        for i, value in enumerate(row):
            if not math.isfinite(value):
                raise PlanningError(f'point {k}: {field}[{i}] must be finite, got {value!r}')
    return bool(present)


def profile_from_points(joint_names: Sequence[str], axes: Sequence[str],
                        times: Sequence[float], positions: Sequence[Sequence[float]],
                        velocities: Sequence[Sequence[float]], limits: Sequence[MoveLimits],
                        travel: Sequence[tuple[float, float]],
                        accelerations: Sequence[Sequence[float]] = (),
                        efforts: Sequence[Sequence[float]] = ()) -> TimedProfile:
    """
    Build a validated :class:`TimedProfile` (columns in ``axes`` order) from trajectory points.

    At most :data:`MAX_PROFILE_POINTS` points (checked first). Joints must name exactly the
    axes (any order); each point needs one position per joint. Velocities, accelerations and
    efforts are optional, but each is on every point or on none, with one finite value per
    joint. With velocities the profile is the cubic Hermite through them, otherwise PCHIP;
    accelerations and efforts are checked, not used.

    Parameters
    ----------
    joint_names : sequence of str
        The joints, in the order of each point's values.
    axes : sequence of str
        The stage's axes, the profile's column order.
    times : sequence of float
        Each point's time from the profile's start, s.
    positions, velocities : sequence of sequence of float
        Each point's values per joint, m and m/s (velocities may be empty).
    limits : sequence of MoveLimits
        Per axis, checked along the profile.
    travel : sequence of (float, float)
        Each axis' soft travel range, m.
    accelerations, efforts : sequence of sequence of float, optional
        Each point's, per joint (m/s^2; effort in the joint's unit), or empty.

    Returns
    -------
    TimedProfile

    Raises
    ------
    PlanningError
        With the reason.

    """
    check_point_count(len(times))
    axes = list(axes)
    names = list(joint_names)
    if len(names) != len(set(names)) or sorted(names) != sorted(axes):
        raise PlanningError(f'joint_names {names} must name the axes {axes} once each '
                            f'(any order)')
    if len(times) < 2:
        raise PlanningError(f'a profile needs at least 2 points, got {len(times)}')
    order = [names.index(a) for a in axes]
    n = len(times)
    pos = np.empty((n, len(axes)))
    with_velocities = _optional_fields('velocities', velocities, len(names))
    _optional_fields('accelerations', accelerations, len(names))
    _optional_fields('effort', efforts, len(names))
    vel = np.empty((n, len(axes))) if with_velocities else None
    for k, row in enumerate(positions):
        if len(row) != len(names):
            raise PlanningError(f'point {k} has {len(row)} positions for '
                                f'{len(names)} joints')
        pos[k] = [row[i] for i in order]
        if vel is not None:
            vel[k] = [velocities[k][i] for i in order]
    times = np.asarray(times, dtype=float)
    if times[-1] - times[0] > MAX_JOB_DURATION:
        raise PlanningError(f'the profile lasts {times[-1] - times[0]:.6g} s, more than '
                            f'{MAX_JOB_DURATION:g} s')
    return TimedProfile(times, pos, limits, travel, axis_names=axes, velocities=vel)


def profile_along_path(points: Sequence[tuple[float, float]], axes: Sequence[str],
                       speed: float, limits: Sequence[MoveLimits],
                       travel: Sequence[tuple[float, float]],
                       point_period: float) -> TimedProfile:
    """
    Build a :class:`TimedProfile` along a path of (x, y) points at ``speed``.

    Stop-at-corner timing of :func:`time_parameterise_path`. At most :data:`MAX_PATH_POSES`
    points (checked first); the points are checked (finite, within travel) and the duration
    bounded before any point of the profile is built.

    Parameters
    ----------
    points : sequence of (float, float)
        The path, m (x, y -> the two axes).
    axes : sequence of str
        The stage's axes (a path needs two).
    speed : float
        Path speed, m/s.
    limits : sequence of MoveLimits
        Per axis.
    travel : sequence of (float, float)
        Each axis' soft travel range, m.
    point_period : float
        Spacing of the profile's points, s.

    Returns
    -------
    TimedProfile

    Raises
    ------
    PlanningError
        With the reason.

    """
    check_pose_count(len(points))
    axes = list(axes)
    if len(axes) != 2:
        raise PlanningError(f'a path needs exactly 2 axes, the stage has {len(axes)}')
    if len(points) < 2:
        raise PlanningError(f'a path needs at least 2 poses, got {len(points)}')
    pts = np.array(points, dtype=float)
    for k, row in enumerate(pts):
        for i, (value, (low, high)) in enumerate(zip(row, travel)):
            if not (math.isfinite(value) and low <= value <= high):
                raise PlanningError(f'pose {k}: {axes[i]} = {float(value)!r} m is not within '
                                    f'travel [{low:.9g}, {high:.9g}] m')
    length = float(np.sum(np.hypot(*np.diff(pts, axis=0).T)))
    if length / speed > MAX_JOB_DURATION:
        raise PlanningError(f'the path ({length:.6g} m at {speed:.3g} m/s) would last '
                            f'{length / speed:.6g} s, more than {MAX_JOB_DURATION:g} s')
    prof = time_parameterise_path(pts, speed, limits, sample_period=point_period)
    if prof.times.size < 2:
        raise PlanningError('a path needs at least 2 distinct poses')
    return TimedProfile(prof.times, prof.positions, limits, travel, axis_names=axes)


def limit_problem(axis: str, axis_limits: Mapping[str, float] | None,
                  stage_limit: Callable[[str], float]) -> str:
    """
    Say whether the stage's planning limits for ``axis`` exceed the axis node's own.

    Parameters
    ----------
    axis : str
        The axis, for the message.
    axis_limits : mapping or None
        The axis node's parameters of :data:`AXIS_LIMITS` it reported (None: not known yet).
    stage_limit : callable
        The stage's value of a limit of :data:`AXIS_LIMITS` for this axis, by the stage
        parameter's name without the axis prefix (read only for the limits the axis reported).

    Returns
    -------
    str
        The first limit exceeded and what to do, or ''.

    """
    if axis_limits is None:
        return ''
    for axis_name, stage_name, sign in AXIS_LIMITS:
        if axis_name not in axis_limits:
            continue
        mine = stage_limit(stage_name)
        theirs = axis_limits[axis_name]
        if sign * mine > sign * theirs:
            return (f"{axis}.{stage_name} = {mine:.6g} exceeds the axis node's "
                    f"{axis_name} = {theirs:.6g}: lower it (or raise the axis')")
    return ''
