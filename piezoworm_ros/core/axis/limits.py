"""
The limits of one axis loop: travel, motion, following error, stall and join tolerance.

ROS-free. :class:`LoopLimits` is validated on construction and checks the commands' figures
against itself (see docs/axis_loop.md).
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Any

from piezoworm_ros.core.errors import finite_float, ParameterError
from piezoworm_ros.core.planning.planner import check_rate, MoveLimits, PlanningError


@dataclass(frozen=True)
class LoopLimits:
    """Limits of the live loop (SI units; ``max_jerk`` ``math.inf``: none); validated."""

    travel_min: float = -25e-3
    travel_max: float = 25e-3
    max_velocity: float = 1e-3
    max_acceleration: float = 0.05
    max_jerk: float = 5.0
    following_error_limit: float = 20e-6
    stall_time: float = 0.1
    stall_min_error: float = 1e-6
    join_tolerance: float = 1e-6

    def __post_init__(self) -> None:
        for name in ('travel_min', 'travel_max', 'max_velocity', 'max_acceleration',
                     'max_jerk', 'following_error_limit', 'stall_time', 'stall_min_error',
                     'join_tolerance'):
            if not (name == 'max_jerk' and self.max_jerk == math.inf):
                finite_float(name, getattr(self, name))
        if not self.travel_min < self.travel_max:
            raise ParameterError(f'travel_min ({self.travel_min:g} m) must be below '
                                 f'travel_max ({self.travel_max:g} m)')
        for name in ('max_velocity', 'max_acceleration', 'max_jerk', 'following_error_limit',
                     'stall_time', 'stall_min_error', 'join_tolerance'):
            if getattr(self, name) <= 0.0:
                raise ParameterError(f'{name}: must be > 0, got {getattr(self, name)!r}')

    def move_limits(self, max_velocity: float | None = None) -> MoveLimits:
        """Planner limits, optionally with a lower velocity."""
        return MoveLimits(max_velocity or self.max_velocity, self.max_acceleration,
                          self.max_jerk)

    def check_position(self, name: str, value: Any) -> float:
        """``value`` as a finite float inside the travel, or ParameterError."""
        v = finite_float(name, value)
        if not self.travel_min <= v <= self.travel_max:
            raise ParameterError(f'{name}: {v:.9g} m is outside the travel limits '
                                 f'[{self.travel_min:.9g}, {self.travel_max:.9g}] m')
        return v

    def check_move(self, target: Any, max_velocity: Any, tolerance: Any,
                   settle_time: Any) -> tuple[float, float | None, float, float]:
        """Validate a move's figures; return them as floats (``max_velocity`` None: the limit)."""
        target = self.check_position('target', target)
        tolerance = finite_float('tolerance', tolerance)
        settle_time = finite_float('settle_time', settle_time)
        if tolerance <= 0.0:
            raise ParameterError(f'tolerance: must be > 0, got {tolerance!r} m')
        if settle_time < 0.0:
            raise ParameterError(f'settle_time: must be >= 0, got {settle_time!r} s')
        if max_velocity is not None:
            try:
                max_velocity = check_rate('max_velocity', max_velocity,
                                          maximum=self.max_velocity)
            except PlanningError as exc:   # the loop's commands raise ParameterError
                raise ParameterError(str(exc)) from None
        return target, max_velocity, tolerance, settle_time
