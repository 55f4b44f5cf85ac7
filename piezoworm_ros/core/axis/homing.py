"""
Homing on the encoder's index mark: the index model and the search procedure.

ROS-free, stepped on given time. An incremental encoder counts from wherever the slide was
at power-up, so its zero means nothing until the axis has been *homed*: the slide moves
slowly in one direction until the encoder's index mark latches the counter, stops, and the
axis' zero is put at the latched position plus ``home_offset``.

:class:`IndexMark` is the mark as the device and the simulation see it (the latched count
is the count of the mark's position, as an index pulse latches the counter where it fires).
:class:`HomingSearch` is the procedure: call :meth:`HomingSearch.update` once per sample
(or batch) with the time and what the index latch says, and feed the returned position
reference to the controller. It is also a profile (:meth:`HomingSearch.sample`,
:attr:`HomingSearch.end_time`, :attr:`HomingSearch.end_position`, as
:class:`~piezoworm_ros.core.planning.planner.MoveProfile`), so that a loop can sample it for a
whole batch; the plan it samples changes when the mark latches (the search becomes a stop).
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np
from piezoworm_ros.core.errors import finite_float, ParameterError
from piezoworm_ros.core.planning.planner import MoveLimits, plan_move, plan_stop

#: Default position of the index mark on the emulated and simulated scale (m).
DEFAULT_INDEX_POSITION = 1e-3

SEARCHING = 'searching'
STOPPING = 'stopping'
HOMED = 'homed'
FAILED = 'failed'


class IndexMark:
    """
    An encoder index mark at ``position`` (m) that latches once per arming.

    Parameters
    ----------
    position : float
        Where the mark is on the scale, m (in the encoder's power-up frame).
    resolution : float
        Encoder resolution, m: the latched value is the count of the mark's position.

    """

    def __init__(self, position: float = DEFAULT_INDEX_POSITION,
                 resolution: float = 10e-9) -> None:
        self.position = finite_float('index position', position)
        self.resolution = finite_float('encoder resolution', resolution)
        if self.resolution <= 0.0:
            raise ParameterError(f'encoder resolution must be > 0, got {resolution!r}')
        self.count = round(self.position / self.resolution)
        self.latched = False

    def rearm(self) -> None:
        """Forget the latch (ARM, or the start of a homing search)."""
        self.latched = False

    def update(self, previous_position: float, position: float) -> bool:
        """
        Latch if the slide went over the mark from ``previous_position`` to ``position``.

        Returns True when this call latched it (the first crossing since :meth:`rearm`).
        """
        if self.latched:
            return False
        low, high = min(previous_position, position), max(previous_position, position)
        if low <= self.position <= high and low != high:
            self.latched = True
            return True
        return False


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
        for name in ('velocity', 'acceleration', 'max_travel'):
            value = finite_float(f'homing {name}', getattr(self, name))
            if value <= 0.0:
                raise ParameterError(f'homing {name} must be > 0, got {value!r}')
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
