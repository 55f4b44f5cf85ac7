"""
The judge of one axis loop: its fault, whether it may move, its mode, settling and stalls.

ROS-free. :class:`Supervisor` keeps the fault reason and the enabled flag, refuses motion
that may not run now, follows the settling of the active move and detects stalls once per
batch; the following error itself is checked every sample in the closed loop, against
:meth:`Supervisor.error_limit` (see docs/axis_loop.md).
"""

from __future__ import annotations

from dataclasses import dataclass
import math

from piezoworm_ros.core.axis.interface import MODE_DISABLED, MODE_FAULT
from piezoworm_ros.core.axis.limits import LoopLimits
from piezoworm_ros.core.errors import PiezowormError


class MotionRefused(PiezowormError):
    """A motion command cannot be executed now (fault, disabled, bad input)."""


@dataclass(frozen=True)
class MoveTicket:
    """A started move: its id (see ``Snapshot.move_id``) and planned times (loop time)."""

    move_id: int
    start_time: float
    end_time: float


@dataclass
class _Move:
    move_id: int
    target: float
    tolerance: float
    settle_time: float
    end_time: float
    settle_start: float | None = None
    settled: bool = False


class Supervisor:
    """Fault, enabled flag, active move and stall watch of one axis (loop thread)."""

    def __init__(self) -> None:
        self.fault = ''          # the reason of the fault; '' when healthy
        self.enabled = True
        self.move: _Move | None = None
        self._move_counter = 0
        self._stall: tuple[float, float, float, int] | None = None
        self._stall_saturated = False

    # -- what the axis may do ---------------------------------------------------------------
    @property
    def supervising(self) -> bool:
        """Healthy and enabled: the following error and stalls are watched."""
        return not self.fault and self.enabled

    def mode(self, reference_mode: int) -> int:
        """Return the axis' ``MODE_*``: the reference's, unless in fault or disabled."""
        if self.fault:
            return MODE_FAULT
        return MODE_DISABLED if not self.enabled else reference_mode

    def error_limit(self, limits: LoopLimits) -> float:
        """Return the following-error limit of the closed loop now (m; inf: not checked)."""
        return limits.following_error_limit if self.supervising else math.inf

    def check_motion(self) -> None:
        """Raise MotionRefused unless the axis may move now (not in fault, enabled)."""
        if self.fault:
            raise MotionRefused(f'axis is in fault ({self.fault}); call reset_fault first')
        if not self.enabled:
            raise MotionRefused('axis is disabled; enable it first')

    # -- state changes -------------------------------------------------------------------------
    def enter_fault(self, reason: str) -> bool:
        """Note the fault ``reason`` (the move ends); False if already in fault."""
        if self.fault:
            return False
        self.fault = reason
        self.move = None
        self._stall = None
        return True

    def clear_fault(self) -> None:
        """Forget the fault (and the stall watch)."""
        self.fault = ''
        self._stall = None

    def forget_stall(self) -> None:
        """Restart the stall watch (the frame of the positions changed)."""
        self._stall = None

    def begin_move(self, target: float, tolerance: float, settle_time: float,
                   end_time: float) -> int:
        """Watch the settling of a new move; returns its id."""
        self._move_counter += 1
        self.move = _Move(self._move_counter, target, tolerance, settle_time, end_time)
        return self._move_counter

    @property
    def move_id(self) -> int:
        """Id of the active move (0: none)."""
        return self.move.move_id if self.move is not None else 0

    @property
    def move_settled(self) -> bool:
        """Whether the active move has settled."""
        return bool(self.move is not None and self.move.settled)

    # -- once per batch --------------------------------------------------------------------------
    def judge(self, t: float, reference: float, reading: float, mean: float,
              limits: LoopLimits, controller, signal_limits) -> str:
        """
        Settle the active move and watch for a stall at the end of a batch (loop time ``t``).

        ``reference`` and ``reading`` are the batch's last, ``mean`` its mean reading (m);
        ``signal_limits`` the supervisor parameters (extender limits, V). Returns the
        reason of a stall, or ''.
        """
        self._settle(t, mean)
        e = reference - reading
        if abs(e) <= limits.stall_min_error:
            self._stall = None
            return ''
        u = controller.extender_signal
        if self._stall is None:
            self._stall = (t, abs(e), reading, controller.switch_count)
            self._stall_saturated = False
            return ''
        if u <= signal_limits.lower_limit or u >= signal_limits.upper_limit:
            self._stall_saturated = True
        t_s, e_s, m_s, sw_s = self._stall
        if t - t_s < limits.stall_time:
            return ''
        switching = controller.switch_count > sw_s
        progress = (reading - m_s) * math.copysign(1.0, e)
        if abs(e) > e_s and progress < limits.stall_min_error and (switching or
                                                                   self._stall_saturated):
            why = 'clamps switching' if switching else 'extender at its limit'
            return (f'stall: error grew from {e_s:.3g} m to {abs(e):.3g} m in {t - t_s:.3g} s '
                    f'with no progress ({why})')
        self._stall = (t, abs(e), reading, controller.switch_count)
        self._stall_saturated = False
        return ''

    def _settle(self, t: float, mean: float) -> None:
        """Settle the move once it ended and the mean stayed within its tolerance."""
        mv = self.move
        if mv is not None and not mv.settled:
            if t >= mv.end_time and abs(mv.target - mean) <= mv.tolerance:
                if mv.settle_start is None:
                    mv.settle_start = t
                if t - mv.settle_start >= mv.settle_time:
                    mv.settled = True
            else:
                mv.settle_start = None
