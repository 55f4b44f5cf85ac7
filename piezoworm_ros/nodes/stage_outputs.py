"""
What the stage node publishes of itself: ``~/state`` and ``/diagnostics``.

:class:`StageOutputs` belongs to a :class:`~piezoworm_ros.nodes.stage_node.StageNode`.
``~/state`` goes out on the axis states it is made of (the node calls
:meth:`StageOutputs.publish_state_if_due` on each) and on a timer for when none come: at
``state_rate_hz`` while busy, ``idle_rate_hz`` at rest (the timer too), a change of an axis'
mode or fault at once. ``/diagnostics`` comes from a 1 Hz timer. Both read the node's axes
(:class:`~piezoworm_ros.nodes.stage_axes.StageAxes`) and its :class:`StageRecord` as they are
at each message.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
import time
from typing import Callable

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
from piezoworm_interfaces.msg import StageState
from piezoworm_ros.core.stage.job import MOVE, StageJob, StateSchedule
from piezoworm_ros.nodes.stage_axes import StageAxes
from piezoworm_ros.ros import cdr
from piezoworm_ros.ros.stamps import now_ns, now_s
from rclpy.node import Node

DIAGNOSTICS_PERIOD = 1.0   # s


@dataclass
class StageRecord:
    """What the stage node did so far, as its diagnostics and ~/state report it."""

    refused: int = 0
    last_refusal: str = ''
    last_abort: str = ''
    jobs_done: int = 0
    late_chunks: int = 0
    worst_plan_deviation: float = 0.0
    last_job: StageJob | None = None


def _percentiles(values) -> str:
    if not values:
        return 'none'
    arr = np.asarray(values)
    return f'{np.median(arr) * 1e3:.2f} / {np.percentile(arr, 99) * 1e3:.2f}'


class StageOutputs:
    """
    The stage's ~/state and /diagnostics publishers and timers (see the module docstring).

    ``active_job()`` is the job running (None: none), ``busy()`` whether a job or a homing
    run is active. Nothing is published after :meth:`close`.
    """

    def __init__(self, node: Node, axes: StageAxes, record: StageRecord, *,
                 active_job: Callable[[], StageJob | None],
                 busy: Callable[[], bool]) -> None:
        self._node = node
        self._axes = axes
        self._record = record
        self._active_job = active_job
        self._busy = busy
        self._closed = False
        self._state_pub = node.create_publisher(StageState, '~/state', 10)
        self._diag_pub = node.create_publisher(DiagnosticArray, '/diagnostics', 10)
        # ~/state on the axis states it is made of, and on this timer when none come; the
        # timer runs at the rate of the moment (idle_rate_hz at rest), as each wake-up costs
        self._state_schedule = StateSchedule(now=time.monotonic())
        self._state_due = True
        self._timer_rate = self._p('state_rate_hz')
        self._state_timer = node.create_timer(1.0 / self._timer_rate, self.publish_state_if_due)
        node.create_timer(DIAGNOSTICS_PERIOD, self.publish_diagnostics)

    def _p(self, name: str):
        return self._node.get_parameter(name).value

    def close(self) -> None:
        """Publish nothing more."""
        self._closed = True

    def _retime(self, rate_hz: float) -> None:
        """Run the ~/state timer at ``rate_hz`` (the rate changed, or the stage rests)."""
        rate_hz = float(rate_hz)
        if rate_hz != self._timer_rate:
            self._node.destroy_timer(self._state_timer)
            self._timer_rate = rate_hz
            self._state_timer = self._node.create_timer(1.0 / rate_hz,
                                                        self.publish_state_if_due)

    def state_changed(self) -> None:
        """Note a change that ~/state reports at once, at rest too (an axis' mode or fault)."""
        self._state_due = True

    # ------------------------------------------------------------------ ~/state

    def publish_state_if_due(self) -> None:
        """Publish ~/state if due: state_rate_hz, idle_rate_hz at rest, a change at once."""
        now, busy = time.monotonic(), self._busy()
        rate, idle_rate = self._p('state_rate_hz'), self._p('idle_rate_hz')
        if self._state_schedule.due(now, rate, idle_rate, busy=busy, changed=self._state_due):
            self._state_due = False
            self._publish_state()
        self._retime(self._state_schedule.rate(now, rate, idle_rate, busy))

    def _publish_state(self) -> None:
        if self._closed:
            return
        node = self._node
        stamp_ns = now_ns(node)
        views = [link.view for link in self._axes.links]
        x = y = setpoint_x = setpoint_y = error_x = error_y = tracking = 0.0
        if len(views) >= 2 and views[0] is not None and views[1] is not None:
            x, y = views[0].position, views[1].position
            setpoint_x, setpoint_y = views[0].setpoint, views[1].setpoint
            error_x, error_y = views[0].error, views[1].error
            tracking = math.hypot(error_x, error_y)
        rms = progress = 0.0
        job = self._active_job()
        shown = job or self._record.last_job
        if shown is not None:
            acc = shown.samples if shown.samples is not None else shown.states
            rms = acc.rms if acc is not None else 0.0
            if shown.plan is not None:
                progress = shown.plan.progress(stamp_ns * 1e-9)
        problem = self._axes.problem(stale=True)
        fault = ''
        if any(v is None for v in views):
            mode = StageState.MODE_IDLE
        elif problem:
            mode, fault = StageState.MODE_FAULT, problem
        elif job is not None:
            mode = StageState.MODE_MOVING if job.kind == MOVE else StageState.MODE_PROFILE
        else:
            mode = StageState.MODE_HOLDING
        # as bytes: a message object costs several times more to convert and publish
        self._state_pub.publish(cdr.stage_state_bytes(
            stamp_ns, 'stage', (x, y, setpoint_x, setpoint_y, error_x, error_y, tracking, rms,
                                progress), mode, fault))

    # ------------------------------------------------------------------ /diagnostics

    def publish_diagnostics(self) -> None:
        """Publish the stage's /diagnostics status: its jobs, refusals and each axis' link."""
        if self._closed:
            return
        node, axes, record = self._node, self._axes, self._record
        problem = axes.problem(stale=True)
        job = self._active_job()
        values = {
            'axes': ','.join(axes.axes),
            'active job': job.source if job else 'none',
            'jobs done': str(record.jobs_done),
            'chunks sent': str(axes.chunks_sent),
            'late chunks': str(record.late_chunks),
            'refused messages': str(record.refused),
            'last refusal': record.last_refusal,
            'last abort': record.last_abort,
            'worst plan deviation (m)': f'{record.worst_plan_deviation:.3g}',
        }
        now = now_s(node)
        for link in axes.links:
            a = link.name
            age = now - link.view.received if link.view is not None else math.inf
            values[f'{a} state age (s)'] = f'{age:.3f}' if math.isfinite(age) else 'never'
            values[f'{a} state age median / p99 (ms)'] = _percentiles(link.state_ages)
            values[f'{a} samples age median / p99 (ms)'] = _percentiles(link.sample_ages)
            values[f'{a} used state age median / p99 (ms)'] = _percentiles(link.used_ages)
            offset = link.clock_offset(now)
            values[f'{a} clock offset (ms)'] = (
                'none: one /clock (use_sim_time)' if axes.sim_time else
                f'{offset * 1e3:+.2f}' if math.isfinite(offset) else 'unknown')
            values[f'{a} sample gaps'] = str(link.sample_gaps)
            values[f'{a} limits'] = ('unknown' if link.limits is None else
                                     axes.limit_problem(link) or "within the axis' own")
        status = DiagnosticStatus(name=f'{node.get_name()}: stage', hardware_id='piezoworm stage')
        if problem:
            status.level, status.message = DiagnosticStatus.ERROR, problem
        elif record.late_chunks:
            status.level, status.message = DiagnosticStatus.WARN, 'late trajectory chunks'
        else:
            status.level, status.message = DiagnosticStatus.OK, 'ok'
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = node.get_clock().now().to_msg()
        self._diag_pub.publish(arr)
