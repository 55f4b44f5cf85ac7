"""
The stage node's links to its axes: chunks and stops out; states, samples and limits in.

:class:`StageAxes` belongs to a :class:`~piezoworm_ros.nodes.stage_node.StageNode`. Per axis
it publishes ``/<axis>/trajectory`` (one ordered, reliable channel; a stop is an empty
``JointTrajectory``), takes ``/<axis>/state`` and ``/<axis>/samples`` into an
:class:`AxisLink` (the newest :class:`~piezoworm_ros.core.stage.job.AxisView`, the samples a
job has still to step, the receipt ages and the clock offset) and reads the axis node's limits
once from its parameter service.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
import math
from types import SimpleNamespace
from typing import Callable, Sequence

import numpy as np
from piezoworm_interfaces.msg import AxisSamples, AxisState
from piezoworm_ros.core.axis.interface import MODE_DISABLED, MODE_HOLDING
from piezoworm_ros.core.stage.admission import AXIS_LIMITS, limit_problem
from piezoworm_ros.core.stage.job import axis_problem, AxisView, SampleBlock, SendChunk
from piezoworm_ros.ros import cdr
from piezoworm_ros.ros.stamps import now_s, seconds, split_ns, to_time
from rcl_interfaces.msg import ParameterType
from rclpy.node import Node
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from trajectory_msgs.msg import JointTrajectory

AGE_WINDOW = 1000          # receipts kept per axis for the age and clock-offset figures
OFFSET_WINDOW = 1.0        # s of receipts over which the clock offset is taken (least age)


@dataclass
class AxisLink:
    """What the node knows of one axis."""

    name: str
    view: AxisView | None = None
    samples: list = field(default_factory=list)            # SampleBlocks not yet stepped
    state_ages: deque = field(default_factory=lambda: deque(maxlen=AGE_WINDOW))
    sample_ages: deque = field(default_factory=lambda: deque(maxlen=AGE_WINDOW))
    # (receipt, age) of the last OFFSET_WINDOW, ages increasing: its first is the least
    offset_window: deque = field(default_factory=deque)
    used_ages: deque = field(default_factory=lambda: deque(maxlen=AGE_WINDOW))
    limits: dict | None = None                             # the axis node's own limits
    limits_asked: bool = False
    sample_gaps: int = 0

    def note_receipt(self, received: float, age: float) -> None:
        """Count a state received at ``received`` with ``age`` = receipt - stamp, s."""
        window = self.offset_window
        while window and window[-1][1] >= age:   # never the least while this one is newer
            window.pop()
        window.append((received, age))

    def clock_offset(self, now: float) -> float:
        """Least (receipt - stamp) of the states of the last OFFSET_WINDOW, s (nan: none)."""
        window = self.offset_window
        while window and window[0][0] < now - OFFSET_WINDOW:
            window.popleft()
        return window[0][1] if window else math.nan


class StageAxes:
    """
    The endpoints towards the axes and what the node knows of them (see the module docstring).

    ``on_state(index, msg)`` is the node's callback for an axis state (it hands the state to
    :meth:`take_state`); samples are kept for the job only while ``keep_samples()`` says so.
    Both are taken raw; a state is handed on as :func:`~piezoworm_ros.ros.cdr.read_axis_state`
    reads it (the message's attribute names).
    """

    def __init__(self, node: Node, axes: Sequence[str], reliable: QoSProfile, *,
                 on_state: Callable[[int, SimpleNamespace], None],
                 keep_samples: Callable[[], bool]) -> None:
        self._node = node
        self.axes = list(axes)
        self.links = [AxisLink(a) for a in self.axes]
        # use_sim_time is ROS's own parameter (startup only here): one /clock for all nodes
        self.sim_time = bool(node.get_parameter('use_sim_time').value)
        self.chunks_sent = 0
        self._keep_samples = keep_samples
        # states: only the newest matters; samples: every one (reliable, as the axes publish
        # them), two seconds deep
        latest = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT,
                            history=HistoryPolicy.KEEP_LAST)
        every = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE,
                           history=HistoryPolicy.KEEP_LAST)
        self._traj_pub = [node.create_publisher(JointTrajectory, f'/{a}/trajectory', reliable)
                          for a in self.axes]
        # taken raw and read here: hundreds a second, of which the stage uses a few fields
        for i, a in enumerate(self.axes):
            node.create_subscription(AxisState, f'/{a}/state',
                                     lambda data, i=i: on_state(i, cdr.read_axis_state(data)),
                                     latest, raw=True)
            node.create_subscription(AxisSamples, f'/{a}/samples',
                                     lambda data, i=i: self._on_samples(i, data), every,
                                     raw=True)
        self._param_clients = [AsyncParameterClient(node, a) for a in self.axes]

    def _p(self, name: str):
        return self._node.get_parameter(name).value

    # ------------------------------------------------------------------ in

    def take_state(self, index: int, msg: SimpleNamespace) -> tuple[float, bool] | None:
        """
        Take an axis state; ask the axis' limits if not yet asked.

        Returns (receipt time, whether its mode or fault changed), or None for a state not
        newer than the one held (handled late, it must not replace it).
        """
        link = self.links[index]
        now = now_s(self._node)
        stamp = seconds(msg.header.stamp)
        link.state_ages.append(now - stamp)
        link.note_receipt(now, now - stamp)
        if link.view is not None and stamp <= link.view.stamp:
            return None
        changed = link.view is None or (link.view.mode, link.view.fault) != (msg.mode, msg.fault)
        link.view = AxisView(stamp, now, msg.setpoint, msg.position, msg.mode, msg.fault,
                             stop_stamp=seconds(msg.stop_stamp))
        if not link.limits_asked:
            self._ask_limits(index)
        return now, changed

    def _on_samples(self, index: int, data: bytes) -> None:
        link = self.links[index]
        keep = self._keep_samples()
        msg = cdr.read_axis_samples(data, arrays=keep)   # the arrays only for a job
        link.sample_ages.append(now_s(self._node) - seconds(msg.header.stamp))
        link.sample_gaps += msg.gap
        if keep:
            link.samples.append(SampleBlock(seconds(msg.first_sample_time), msg.sample_period,
                                            msg.error))

    def _ask_limits(self, index: int) -> None:
        """
        Read the axis node's limits once, asynchronously.

        The answer comes back as a callback; nothing waits for it.
        """
        link = self.links[index]
        client = self._param_clients[index]
        if not client.services_are_ready():
            return
        link.limits_asked = True
        names = [name for name, _, _ in AXIS_LIMITS]

        def done(future, link=link, names=names):
            try:
                values = future.result().values
            except Exception:   # the axis went away: ask again when it is back
                link.limits_asked = False
                return
            link.limits = {n: v.double_value for n, v in zip(names, values)
                           if v.type == ParameterType.PARAMETER_DOUBLE}
        client.get_parameters(names).add_done_callback(done)

    def receipts(self) -> list[float]:
        """Return the receipt time of each axis' newest state, s (-inf: none yet)."""
        return [lk.view.received if lk.view is not None else -math.inf for lk in self.links]

    def views(self) -> list[AxisView | None]:
        """Return each axis' view, the samples received since the last call handed over."""
        views = []
        for link in self.links:
            if link.view is not None:
                link.view.samples, link.samples = link.samples, []
            views.append(link.view)
        return views

    def move_start(self, still: bool,
                   settle: float) -> tuple[list[float], list[float]] | None:
        """
        Say where a new job would plan from: each axis' newest setpoint and its reach, m.

        The reach is how far the axis may still move before the job plans: 0 for an axis
        holding while ``still`` (no job of the stage runs), else its own velocity limit over
        the age of its state and ``settle`` s (inf while its limits are not known). None
        while an axis has not reported.
        """
        now = now_s(self._node)
        setpoints, reach = [], []
        for link in self.links:
            view = link.view
            if view is None:
                return None
            setpoints.append(view.setpoint)
            if still and view.mode in (MODE_HOLDING, MODE_DISABLED):
                reach.append(0.0)
            else:
                speed = (link.limits or {}).get('max_velocity', math.inf)
                reach.append(speed * (max(0.0, now - view.stamp) + settle))
        return setpoints, reach

    def count_used(self, now: float, views: list[AxisView | None]) -> None:
        """Count the age at ``now`` of each state a job step uses."""
        for link, v in zip(self.links, views):
            if v is not None:
                link.used_ages.append(now - v.stamp)

    # ------------------------------------------------------------------ checks

    def problem(self, stale: bool = False) -> str:
        """
        Say why a job cannot be taken now ('' if it can).

        ``stale``: an axis silent for ``axis_timeout`` counts too (a job itself waits for
        fresh states before it plans).
        """
        now = now_s(self._node)
        timeout = self._p('axis_timeout') if stale else math.inf
        limit = self._p('max_clock_offset')
        for link, pub in zip(self.links, self._traj_pub):
            offset = math.nan if self.sim_time else link.clock_offset(now)
            reason = (axis_problem(link.name, link.view, now, where=f' on /{link.name}/state',
                                   timeout=timeout, clock_offset=offset,
                                   max_clock_offset=limit)
                      or self.limit_problem(link))
            # its states reaching us do not prove our trajectories reach it: the two
            # directions are matched apart, and a chunk sent before the match is lost
            if not reason and pub.get_subscription_count() == 0:
                reason = (f'axis {link.name}: nothing subscribes to /{link.name}/trajectory '
                          f'yet (its node is starting or gone)')
            if reason:
                return reason
        return ''

    def limit_problem(self, link: AxisLink) -> str:
        """Say whether the stage's limits for ``link`` exceed the axis node's ('' if not)."""
        return limit_problem(link.name, link.limits,
                             lambda stage_name: self._p(f'{link.name}.{stage_name}'))

    # ------------------------------------------------------------------ out

    def send_chunk(self, chunk: SendChunk) -> None:
        """Publish a job's chunk: one trajectory per axis, stamped at its first point."""
        times = np.asarray(chunk.times, dtype=float)
        sec, nanosec = split_ns(float(times[0]))
        # differences of nearby doubles are exact: each offset is rounded once, to 1 ns
        offsets = np.rint((times - times[0]) * 1e9).astype(np.int64)
        for i, publisher in enumerate(self._traj_pub):
            # as bytes: a message object of its points costs more than ten times as much
            publisher.publish(cdr.joint_trajectory_bytes(sec * 1_000_000_000 + nanosec, 'stage',
                                                         self.axes[i], chunk.positions[i],
                                                         offsets))
        self.chunks_sent += 1

    def stop(self, axes) -> None:
        """
        Stop the axes under control: an empty trajectory, after the chunks already sent.

        Stamped now (after the job step that asked for it): each axis reports the stamp of
        the newest stop it carried out, which tells the job its stop is done.
        """
        stamp = to_time(now_s(self._node))
        for i in axes:
            msg = JointTrajectory(joint_names=[self.axes[i]])
            msg.header.stamp = stamp
            self._traj_pub[i].publish(msg)
