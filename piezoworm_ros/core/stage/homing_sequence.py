"""
The stage's ~/home run: the axes homed one after the other, as a state machine.

ROS-free. The stage node creates a :class:`HomingSequence` when it accepts a ~/home goal,
feeds it what the axes' own ~/home actions answer, and carries out the actions it returns,
in order:

- :class:`HomeAxis`: send axis ``axis`` a ~/home goal (direction and velocity passed on);
- :class:`CancelAxisHoming`: cancel the goal of axis ``axis`` (it stops, not homed);
- :class:`~piezoworm_ros.core.stage.job.Finish`: the run's one outcome (``succeed``,
  ``abort`` or ``cancel``) with its message and ``index_position`` (the last axis'). After
  it the sequence does nothing more.

The run succeeds when every axis homed; a rejected goal or a failed axis ends it at once
(the axes after it are not homed). :meth:`HomingSequence.end` (``~/stop``, shutdown) and
:meth:`HomingSequence.cancel` (the goal's cancel) stop the axis being homed and end the run
when that axis' goal has ended. Nothing in it depends on time: the axes' own actions bound
each search (``homing_range``), so the sequence is stepped by their answers alone.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Sequence

from piezoworm_ros.core.stage.job import Finish

__all__ = ['HomeAxis', 'CancelAxisHoming', 'HomingSequence']


@dataclass
class HomeAxis:
    """Send axis ``axis`` (an index) a ~/home goal with this direction and velocity."""

    axis: int
    direction: int
    max_velocity: float


@dataclass
class CancelAxisHoming:
    """Cancel the ~/home goal of axis ``axis`` (an index): it stops, not homed."""

    axis: int


class HomingSequence:
    """
    One ~/home run of the stage (see the module docstring).

    Parameters
    ----------
    axis_names : sequence of str
        The axes, in the order they are homed.
    direction : int, optional
        The goal's search direction, passed on to each axis (0: the axis' default).
    max_velocity : float, optional
        The goal's search velocity, m/s, passed on to each axis (0: the axis' default).

    """

    def __init__(self, axis_names: Sequence[str], direction: int = 0,
                 max_velocity: float = 0.0) -> None:
        if not axis_names:
            raise ValueError('a homing run needs at least one axis')
        self.names = list(axis_names)
        self.direction = direction
        self.max_velocity = max_velocity
        self.axis = 0                    # index of the axis being homed
        self.found: list[tuple[str, float]] = []   # (axis name, index position) so far
        self.end_reason = ''             # set by end() or cancel()
        self.cancel_requested = False
        self.finished: Finish | None = None
        self._goal_accepted = False      # the current axis' goal accepted, not yet ended

    @property
    def done(self) -> bool:
        """Whether the run has finished (:attr:`finished` holds the outcome)."""
        return self.finished is not None

    @property
    def axis_name(self) -> str:
        """Name the axis being homed (the last one, once done)."""
        return self.names[min(self.axis, len(self.names) - 1)]

    # ------------------------------------------------------------------ events

    def start(self) -> list:
        """Begin the run: home the first axis."""
        return [self._home_current()]

    def on_goal_response(self, accepted: bool) -> list:
        """Take the current axis' answer to its goal (accepted or rejected)."""
        if self.done:
            return []
        if not accepted:
            return self._finish('abort', f'axis {self.axis_name}: its ~/home goal was rejected')
        self._goal_accepted = True
        if self.end_reason:              # ended while the goal was on its way
            return [CancelAxisHoming(self.axis)]
        return []

    def on_result(self, success: bool, index_position: float, message: str) -> list:
        """Take the current axis' result: home the next axis, or finish."""
        if self.done:
            return []
        self._goal_accepted = False
        name = self.axis_name
        if self.end_reason:
            outcome = 'cancel' if self.cancel_requested else 'abort'
            return self._finish(outcome, f'{self.end_reason} while homing axis {name} '
                                f'({message})')
        if not success:
            return self._finish('abort', f'axis {name} failed to home: {message}',
                                index_position)
        self.found.append((name, index_position))
        self.axis += 1
        if self.axis < len(self.names):
            return [self._home_current()]
        found = ', '.join(f'{n} index at {p * 1e3:.6f} mm' for n, p in self.found)
        return self._finish('succeed', f'homed {found}', self.found[-1][1])

    def cancel(self) -> list:
        """End the run canceled (the goal's cancel): the axis being homed stops."""
        self.cancel_requested = True
        return self.end('canceled')

    def end(self, reason: str) -> list:
        """End the run with ``reason``: the axis being homed stops (the first reason stays)."""
        if self.done or self.end_reason:
            return []
        self.end_reason = reason
        return [CancelAxisHoming(self.axis)] if self._goal_accepted else []

    # ------------------------------------------------------------------ helpers

    def _home_current(self) -> HomeAxis:
        return HomeAxis(self.axis, self.direction, self.max_velocity)

    def _finish(self, outcome: str, message: str, index_position: float = math.nan) -> list:
        self.finished = Finish(outcome, message, {'index_position': float(index_position)})
        return [self.finished]
