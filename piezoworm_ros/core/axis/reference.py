"""
The reference one axis follows: hold, setpoint, move, stop, streamed trajectory, homing.

ROS-free. :class:`ReferenceGenerator` holds the source the reference comes from now and
samples it for every sample of a batch; a newer streamed trajectory is spliced into the one
in progress from its first point's time on (see docs/axis_loop.md).
"""

from __future__ import annotations

import math
from typing import Any

from numba import njit
import numpy as np
from piezoworm_ros.core.axis.interface import MODE_HOLDING, MODE_MOVING, MODE_TRACKING
from piezoworm_ros.core.axis.limits import LoopLimits
from piezoworm_ros.core.planning.planner import (MoveLimits, plan_move, plan_stop, PlanningError,
                                                 TimedProfile)

HOLD, SETPOINT, PROFILE, TRAJECTORY = 'hold', 'setpoint', 'profile', 'trajectory'
#: How much of a streamed trajectory's past the reference keeps (state_at looks 1 ms back), s.
TRAJECTORY_MEMORY = 0.1


#: Speed a streamed trajectory may have above ``max_velocity`` (fraction): a sender that plans
#: at the limit rounds its times to the nanosecond
SPEED_SPARE = 1e-4


def streamed_trajectory(times: Any, positions: Any, limits: LoopLimits, axis: str,
                        speed_spare: float = SPEED_SPARE) -> TimedProfile:
    """
    Return a streamed trajectory as a profile, checked: finite, increasing, travel, speed.

    The speed has ``speed_spare`` to spare; the acceleration is the sender's business (finite
    differences of sparse chunks would refuse good joins), hence a practically infinite one.
    """
    pos = np.asarray(positions, dtype=float).reshape(-1, 1)
    return TimedProfile(np.asarray(times, dtype=float), pos,
                        limits=[MoveLimits(limits.max_velocity * (1 + speed_spare), 1e12)],
                        travel=[(limits.travel_min, limits.travel_max)],
                        axis_names=[axis])


@njit(cache=True)
def _hermite_until(times: np.ndarray, positions: np.ndarray, slopes: np.ndarray,
                   t: np.ndarray, end: float) -> np.ndarray:
    """
    Sample a one-axis :class:`TimedProfile` at ``min(t, end)``, compiled.

    The same arithmetic, in the same order, as :meth:`TimedProfile.sample` (so the same
    numbers to the bit): a batch of a few dozen samples costs numpy's per-call overhead
    many times over.
    """
    n = times.size
    out = np.empty(t.size)
    first, last = times[0], times[n - 1]
    for j in range(t.size):
        tj = min(t[j], end)
        if n == 1 or tj >= last:
            out[j] = positions[n - 1]
            continue
        tc = min(max(tj, first), last)
        k = min(max(np.searchsorted(times, tc, side='right') - 1, 0), n - 2)
        h = times[k + 1] - times[k]
        s = (tc - times[k]) / h
        s2, s3 = s * s, s * s * s
        h00 = 2.0 * s3 - 3.0 * s2 + 1.0
        h10 = s3 - 2.0 * s2 + s
        h01 = -2.0 * s3 + 3.0 * s2
        h11 = s3 - s2
        out[j] = (h00 * positions[k] + h10 * h * slopes[k] + h01 * positions[k + 1]
                  + h11 * h * slopes[k + 1])
    return out


def warm_up() -> None:
    """Compile the trajectory sampling (numba: slow the first time, then cached on disk)."""
    prof = TimedProfile(np.array([0.0, 1.0]), np.zeros((2, 1)))
    fixed = prof.slopes.copy()
    fixed.flags.writeable = False   # knot velocities given by the sender are read-only
    for slopes in (prof.slopes, fixed):
        _hermite_until(prof.times, prof.positions[:, 0], slopes[:, 0], np.zeros(1), 1.0)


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
        # loop time past which the streamed trajectory is not followed: the newest chunk's
        # end, brought forward by every pause of the time base since (the sender's stamps
        # are ROS time, and a pause shifts loop time against it)
        self.stream_end = math.inf
        self.sp_pos = self.sp_vel = self.sp_target = 0.0
        self.sp_vmax = limits.max_velocity
        self.last = float(position)
        self.last_time = -math.inf       # loop time of the newest sample out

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

    def pause(self, gap: float) -> None:
        """
        Take a pause of the loop's time base by ``gap`` s (the samples it skipped).

        The streamed points still to come keep their loop times, which now fall ``gap``
        later in ROS time: the stream ends ``gap`` earlier, so that the axis never runs
        past the ROS time up to which its sender streamed.
        """
        self.stream_end -= gap

    def add_trajectory(self, t: float, newer: TimedProfile, jump_limit: float) -> None:
        self._add_trajectory(t, newer, jump_limit)
        self.stream_end = newer.end_time

    def _add_trajectory(self, t: float, newer: TimedProfile, jump_limit: float) -> None:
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
        if len(times) == 0:   # a splice at the first tick not yet sampled: nothing to run
            return []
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
            end = min(traj.end_time, self.stream_end)
            if end < self.last_time:
                # a pause took the rest of the stream: stop where the reference is, never
                # back to where the stream's end now falls (the axis played past it)
                out = [self.last] * len(times)
            else:
                out = _hermite_until(traj.times, traj.positions[:, 0], traj.slopes[:, 0],
                                     np.asarray(times, dtype=float), end).tolist()
            if times[-1] >= end:
                self.hold(out[-1])   # the stream ran dry
        else:
            out = self._limit(len(times))
        if out:
            self.last, self.last_time = out[-1], float(times[-1])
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
