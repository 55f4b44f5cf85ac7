"""
Homing on the encoder's index mark: the search procedure and the axis' homing runs.

ROS-free, stepped on given time. An incremental encoder counts from wherever the slide was
at power-up, so its zero means nothing until the axis has been *homed*: the slide moves
slowly in one direction until the encoder's index mark
(:class:`~piezoworm_ros.core.model.index_mark.IndexMark`) latches the counter, stops, and the
axis' zero is put at the latched position plus ``home_offset``.

:class:`HomingSearch` is the procedure: call :meth:`HomingSearch.update` once per sample
(or batch) with the time and what the index latch says, and feed the returned position
reference to the controller. It is also a profile (:meth:`HomingSearch.sample`,
:attr:`HomingSearch.end_time`, :attr:`HomingSearch.end_position`, as
:class:`~piezoworm_ros.core.planning.planner.MoveProfile`), so that a loop can sample it for a
whole batch; the plan it samples changes when the mark latches (the search becomes a stop).
:class:`AxisHoming` is the loop's side: the search in progress, the status of the last run,
and whether a run set the zero. See docs/axis_loop.md.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
import math

import numpy as np
from piezoworm_ros.core.errors import BackendError, finite_float, ParameterError
from piezoworm_ros.core.planning.planner import (check_rate, MIN_ACCELERATION, MoveLimits,
                                                 plan_move, plan_stop, PlanningError)

SEARCHING = 'searching'
STOPPING = 'stopping'
HOMED = 'homed'
FAILED = 'failed'

#: s of samples between two looks at the index latch and the limit switch while homing,
#: whatever the batch period: the search reacts within that much travel
HOMING_STEP = 1e-3


@dataclass(frozen=True)
class HomingSettings:
    """
    How to search for the index mark.

    Attributes
    ----------
    velocity : float
        Search speed, m/s (slow: the stop after the latch overshoots by v^2 / 2a).
    acceleration : float
        Acceleration of the search start and of the stop, m/s^2.
    max_travel : float
        Give up after this distance without the mark, m.
    home_offset : float
        The axis' zero is this far from the index mark, m (zero = index + home_offset).

    """

    velocity: float = 1e-4
    acceleration: float = 1e-2
    max_travel: float = 0.03
    home_offset: float = 0.0

    def __post_init__(self) -> None:
        try:   # the planner's bounds, as for every goal's velocity
            check_rate('homing velocity', self.velocity)
            check_rate('homing acceleration', self.acceleration, minimum=MIN_ACCELERATION,
                       unit='m/s^2')
        except PlanningError as exc:
            raise ParameterError(str(exc)) from None
        value = finite_float('homing max_travel', self.max_travel)
        if value <= 0.0:
            raise ParameterError(f'homing max_travel must be > 0, got {value!r}')
        finite_float('home_offset', self.home_offset)


@dataclass(frozen=True)
class HomingResult:
    """
    The outcome of a finished search.

    Attributes
    ----------
    success : bool
        The mark was found and the zero set.
    index_position : float
        Where the mark latched, m, in the frame the search ran in (nan if not found).
    zero : float
        The new zero in that frame, ``index_position + home_offset`` (nan if not found).
    message : str
        What happened, for the user.

    """

    success: bool
    index_position: float
    zero: float
    message: str


class HomingSearch:
    """
    Search for the index mark from rest at ``start_position``, stepped on given time.

    Parameters
    ----------
    start_position : float
        Where the axis holds when the search starts, m.
    start_time : float
        Time of that position, s.
    direction : int
        +1 or -1: which way to search.
    settings : HomingSettings
        Speed, acceleration, travel and offset.

    """

    def __init__(self, start_position: float, start_time: float, direction: int = 1,
                 settings: HomingSettings | None = None) -> None:
        if direction not in (1, -1):
            raise ParameterError(f'homing direction must be +1 or -1, got {direction!r}')
        self.settings = settings if settings is not None else HomingSettings()
        s = self.settings
        self.direction = direction
        self.start_position = finite_float('homing start position', start_position)
        self._limits = MoveLimits(s.velocity, s.acceleration)
        self._profile = plan_move(self.start_position,
                                  self.start_position + direction * s.max_travel,
                                  self._limits, finite_float('homing start time', start_time))
        self.phase = SEARCHING
        self.result: HomingResult | None = None
        self._index_position = math.nan
        self._failure = ''      # why the stop under way ends the search without a zero

    @property
    def done(self) -> bool:
        """Whether the search ended (homed or failed)."""
        return self.phase in (HOMED, FAILED)

    @property
    def index_position(self) -> float:
        """Where the mark latched, m, in the search's frame (nan until it latched)."""
        return self._index_position

    @property
    def end_time(self) -> float:
        """When the current plan (the search, or the stop after the latch) ends, s."""
        return self._profile.end_time

    @property
    def end_position(self) -> float:
        """Where the current plan ends, m."""
        return self._profile.end_position

    def sample(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        (position, velocity, acceleration) of the current plan at the times ``t`` (s).

        Does not advance the search: :meth:`update` does.
        """
        return self._profile.sample(t)

    def update(self, t: float, index_latched: bool, index_position: float,
               limit_reached: bool = False) -> float:
        """
        Advance to time ``t``; returns the position reference for ``t`` (m).

        Parameters
        ----------
        t : float
            Time, s (non-decreasing across calls).
        index_latched : bool
            The index latch is set (it was re-armed when the search started).
        index_position : float
            The latched position, m (read only when ``index_latched``).
        limit_reached : bool
            The end-of-travel switch in the search direction is active: the search stops
            there and fails (before homing the soft travel limits mean nothing, the switches
            are what bounds the search besides ``max_travel``).

        """
        position, velocity, acceleration = (float(v) for v in self._profile.sample(t))
        if self.phase == SEARCHING:
            if index_latched:
                self._index_position = finite_float('index position', index_position)
                self._begin_stop(t, position, velocity, acceleration, STOPPING)
            elif limit_reached:
                sign = '+' if self.direction > 0 else '-'
                self._failure = (f'the {sign} limit switch was reached before the index mark: '
                                 f'home in the other direction, or check the index signal '
                                 f'wiring')
                self._begin_stop(t, position, velocity, acceleration, STOPPING)
            elif t >= self._profile.end_time:
                s = self.settings
                self._finish(False, f'no index mark within {s.max_travel * 1e3:g} mm in the '
                             f'{"+" if self.direction > 0 else "-"} direction: check the '
                             'index signal wiring, or home in the other direction')
        elif t >= self._profile.end_time and self._failure and not self.done:
            self._finish(False, self._failure)
        elif t >= self._profile.end_time and not self.done:
            zero = self._index_position + self.settings.home_offset
            self._finish(True, f'homed: index mark at {self._index_position * 1e3:.6f} mm, '
                         f'zero set {self.settings.home_offset * 1e3:g} mm from it', zero)
        return position

    def abort(self, t: float, reason: str) -> None:
        """End the search now without a zero (the caller stops the axis)."""
        if not self.done:
            self._finish(False, reason)

    def _begin_stop(self, t, position, velocity, acceleration, phase) -> None:
        self._profile = plan_stop(position, velocity, acceleration, self._limits, t)
        self.phase = phase

    def _finish(self, success: bool, message: str, zero: float = math.nan) -> None:
        self.phase = HOMED if success else FAILED
        self.result = HomingResult(success, self._index_position if success else math.nan,
                                   zero, message)


#: Why homing is refused while the reference moves.
HOMING_WHILE_MOVING = 'axis is moving: stop it (or let the motion end) before homing'


def not_homed_reason(axis: str) -> str:
    """Why absolute motion is refused on an axis that must be homed first."""
    return f'axis {axis} is not homed: call ~/home first (require_homing)'


def check_home_request(direction: int, settings: HomingSettings | None,
                       max_velocity: float) -> HomingSettings:
    """Validate a homing request on an axis limited to ``max_velocity``; return its settings."""
    if direction not in (1, -1):
        raise ParameterError(f'direction: must be +1 or -1, got {direction!r}')
    settings = settings if settings is not None else HomingSettings()
    if not isinstance(settings, HomingSettings):
        raise ParameterError(f'settings: expected HomingSettings, got {settings!r}')
    if settings.velocity > max_velocity:
        raise ParameterError(f'homing velocity {settings.velocity:g} m/s exceeds the axis '
                             f'limit max_velocity {max_velocity:g} m/s')
    return settings


@dataclass(frozen=True)
class HomingStatus:
    """
    The last homing run of an axis: its id, phase, and once ended, its outcome.

    ``phase`` is one of ``SEARCHING``, ``STOPPING``, ``HOMED``, ``FAILED``;
    ``index_position`` (m, in the frame before homing) is nan until the mark latched;
    ``message`` says what happened (or why it failed).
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


class AxisHoming:
    """
    The homing runs of one axis loop: the search in progress and the last run's status.

    Stepped by the loop thread (:meth:`step` every :data:`HOMING_STEP` of samples while a
    search runs); the loop follows the search as its reference and shifts its frame to the
    zero :meth:`step` returns.
    """

    def __init__(self) -> None:
        self.search: HomingSearch | None = None     # the search in progress
        self.status: HomingStatus | None = None     # the last run (None: none yet)
        self.homed_here = False    # a run set the zero (the backend may forget it: reboot)
        self._counter = 0

    @property
    def searching(self) -> bool:
        """Whether a search is in progress."""
        return self.search is not None

    def begin(self, position: float, t: float, direction: int,
              settings: HomingSettings) -> tuple[HomingSearch, HomingTicket]:
        """Start a search from rest at ``position`` at loop time ``t``; the loop follows it."""
        search = HomingSearch(position, t, direction, settings)
        self.search = search
        self._counter += 1
        self.status = HomingStatus(self._counter, SEARCHING)
        return search, HomingTicket(self._counter, t)

    def end(self, t: float, reason: str) -> None:
        """End the search in progress (if any) without a zero, with ``reason``."""
        search = self.search
        if search is None:
            return
        search.abort(t, reason)
        self.search = None
        self.status = replace(self.status, phase=FAILED, index_position=search.index_position,
                              message=reason)

    def step(self, t: float, backend) -> float | None:
        """
        Hand the backend's index latch and limit switch to the search at loop time ``t``.

        Once the search succeeded, sets the backend's zero; returns that zero (m, in the
        frame before), or None while searching, after a failure or if the zero was refused.
        """
        search = self.search
        negative, positive = backend.limit_switches
        search.update(t, backend.index_latched, backend.index_position,
                      positive if search.direction > 0 else negative)
        status = replace(self.status, phase=search.phase, index_position=search.index_position)
        zero = None
        if search.done:
            self.search = None
            result = search.result
            status = replace(status, message=result.message)
            if result.success:
                try:
                    backend.set_zero(result.zero)
                except BackendError as exc:
                    status = replace(status, phase=FAILED, message=f'cannot set the zero: {exc}')
                else:
                    zero = result.zero
                    self.homed_here = True
        self.status = status
        return zero
