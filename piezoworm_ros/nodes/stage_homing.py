"""
The stage node's ``~/home`` runs, carried out on the axes' own ``~/home`` actions.

:class:`StageHomer` belongs to a :class:`~piezoworm_ros.nodes.stage_node.StageNode` and
serves the goal, accept and cancel callbacks of its Home action server. A run is a
:class:`~piezoworm_ros.core.stage.homing_sequence.HomingSequence`: the homer sends the
axis goals it asks for, feeds it the axes' answers (callbacks, nothing waits) and makes the
goal's one terminal call when it finishes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

from piezoworm_interfaces.action import Home
from piezoworm_ros.core.planning.planner import check_rate, PlanningError
from piezoworm_ros.core.stage.homing_sequence import (CancelAxisHoming, HomeAxis,
                                                      HomingSequence)
from piezoworm_ros.core.stage.job import Finish, StageJob
from piezoworm_ros.nodes.stage_outputs import StageRecord
from piezoworm_ros.ros.action_client import ActionClient
from rclpy.action import CancelResponse, GoalResponse
from rclpy.node import Node

HOMING_RUNS = 'the stage is homing: wait for ~/home to end, or call ~/stop'


@dataclass
class HomingRun:
    """A ~/home goal in progress: its sequence and the goal handles it is carried out with."""

    goal_handle: object
    sequence: HomingSequence
    axis_goal: object = None         # the goal handle on /<axis>/home of the axis being homed


class StageHomer:
    """
    The stage's ~/home runs, one at a time (see the module docstring).

    ``active_job()`` is the job running (a ~/home goal is refused while there is one),
    ``refuse(what, reason)`` the node's refusal, ``complete(goal_handle, fin)`` the execute
    callback that makes a goal's terminal call, ``axis_limits(index)`` the limits the stage
    has read from an axis node (None: not yet).
    """

    def __init__(self, node: Node, axes: Sequence[str], record: StageRecord, *,
                 active_job: Callable[[], StageJob | None],
                 refuse: Callable[[str, str], None],
                 complete: Callable[[object, Finish], object],
                 axis_limits: Callable[[int], Mapping[str, float] | None]) -> None:
        self._node = node
        self._axes = list(axes)
        #: the axes' ~/home clients, in the order of ``axes``
        self.clients = [ActionClient(node, Home, f'/{a}/home') for a in self._axes]
        self._record = record
        self._active_job = active_job
        self._refuse = refuse
        self._complete = complete
        self._axis_limits = axis_limits
        self._run: HomingRun | None = None

    @property
    def running(self) -> bool:
        """Whether a homing run is active."""
        return self._run is not None

    # ------------------------------------------------------------------ the stage's goal

    def on_goal(self, request) -> GoalResponse:
        """Accept ~/home unless a job or a homing runs or an axis offers no ~/home."""
        reason = ''
        job = self._active_job()
        if job is not None:
            reason = f'a {job.source} job is running: stop it first'
        elif self._run is not None:
            reason = HOMING_RUNS
        elif request.direction not in (-1, 0, 1):
            reason = f'direction: must be +1, -1 or 0, got {request.direction}'
        else:
            reason = self._velocity_problem(request.max_velocity)
        if not reason:
            for name, client in zip(self._axes, self.clients):
                if not client.server_is_ready():
                    reason = f'axis {name}: no /{name}/home action server'
                    break
        if reason:
            self._refuse('home goal', reason)
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    def _velocity_problem(self, velocity: float) -> str:
        """
        Say why the axes would refuse ``velocity`` ('' if they would not, or if not known).

        The axes' own check, said here before any axis is sent off: against each axis' velocity
        limit once the stage has read it (an axis not read yet checks it when its turn comes).
        """
        try:
            check_rate('max_velocity', velocity, default="the axes' homing_velocity")
        except PlanningError as exc:
            return str(exc)
        for i, name in enumerate(self._axes):
            limit = (self._axis_limits(i) or {}).get('max_velocity')
            if limit is None:
                continue
            try:
                check_rate('max_velocity', velocity, default="the axes' homing_velocity",
                           maximum=limit)
            except PlanningError as exc:
                return f'axis {name}: {exc}'
        return ''

    def on_accepted(self, goal_handle) -> None:
        """Start the run of an accepted ~/home goal."""
        goal = goal_handle.request
        run = HomingRun(goal_handle, HomingSequence(self._axes, goal.direction,
                                                    goal.max_velocity))
        self._run = run
        self._carry_out(run, run.sequence.start())

    def on_cancel(self, goal_handle) -> CancelResponse:
        """Cancel the run of ``goal_handle``: the axis being homed stops."""
        run = self._run
        if run is None or run.goal_handle is not goal_handle:
            return CancelResponse.REJECT
        self._carry_out(run, run.sequence.cancel())
        return CancelResponse.ACCEPT

    def end(self, reason: str) -> None:
        """End the homing run: the axis being homed is stopped (cancel of its goal)."""
        run = self._run
        self._carry_out(run, run.sequence.end(reason))

    # ------------------------------------------------------------------ the axes' goals

    def _carry_out(self, run: HomingRun, actions: list) -> None:
        for action in actions:
            if isinstance(action, HomeAxis):
                self._send_goal(run, action)
            elif isinstance(action, CancelAxisHoming):
                run.axis_goal.cancel_goal_async()
            elif isinstance(action, Finish):
                self._finished(run, action)

    def _send_goal(self, run: HomingRun, action: HomeAxis) -> None:
        """Send an axis its ~/home goal; its answers arrive as callbacks."""
        goal = Home.Goal(direction=action.direction, max_velocity=action.max_velocity)

        def feedback(msg, run=run):
            if run.goal_handle.is_active:
                run.goal_handle.publish_feedback(Home.Feedback(
                    position=msg.feedback.position))
        future = self.clients[action.axis].send_goal_async(goal, feedback)
        future.add_done_callback(lambda f, run=run: self._on_axis_response(run, f))

    def _on_axis_response(self, run: HomingRun, future) -> None:
        if self._run is not run:
            return
        handle = future.result()
        accepted = handle is not None and handle.accepted
        if accepted:
            run.axis_goal = handle
        self._carry_out(run, run.sequence.on_goal_response(accepted))
        if accepted:
            handle.get_result_async().add_done_callback(
                lambda f, run=run: self._on_axis_result(run, f))

    def _on_axis_result(self, run: HomingRun, future) -> None:
        if self._run is not run:
            return
        result = future.result().result
        self._carry_out(run, run.sequence.on_result(
            result.success, result.index_position, result.message))

    def _finished(self, run: HomingRun, fin: Finish) -> None:
        """Make the one terminal call of the ~/home goal (through its execute callback)."""
        self._run = None
        logger = self._node.get_logger()
        if fin.outcome != 'succeed':
            self._record.last_abort = f'home: {fin.message}'
            logger.warning(f'home {fin.outcome}: {fin.message}')
        else:
            logger.info(f'home: {fin.message}')
        run.goal_handle.execute(lambda gh, fin=fin: self._complete(gh, fin))
