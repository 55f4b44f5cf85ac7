"""
axis_node: one piezoworm actuator under the composite controller, live.

    ros2 run piezoworm_ros axis_node --ros-args -r __node:=x [--params-file config/stage.yaml]

The node name is the axis name (joint name in ``/joint_states``, ``AxisState.axis``). The
10 kHz loop (:class:`~piezoworm_ros.core.axis.loop.AxisLoop`) runs in a process of its own;
the ROS side only exchanges commands and snapshots with it. With ``backend: device`` and
``device.control: device`` (the default) the device runs the loop and the node streams
setpoints to it (:class:`~piezoworm_ros.core.axis.device_loop.StreamingLoop`, no loop
process). With the simulated backend
(``backend: sim``) the node starts enabled and holding the slide where it is (0 m).

Interface (relative to the node): ``~/state`` (AxisState, ``state_rate_hz``),
``~/samples`` (AxisSamples: every control sample, ``samples_rate_hz``), ``/joint_states``,
``/diagnostics`` (1 Hz), ``~/setpoint`` (Float64), ``~/trajectory`` (JointTrajectory),
``~/move_to`` (MoveAxis action), ``~/home`` (Home action), ``~/enable`` (SetBool), ``~/stop``
and ``~/reset_fault`` (Trigger); docs/interfaces.md has the rules. :class:`AxisNode` is the
lifecycle, the parameters and the commands; the publishers are
:class:`~piezoworm_ros.nodes.axis_outputs.AxisOutputs`, the action servers
:class:`~piezoworm_ros.nodes.axis_actions.AxisActions`. Construct the node, then
:meth:`AxisNode.start` it (as :func:`main` does).
"""

from __future__ import annotations

import faulthandler
import os
import signal
import sys
import time
from types import SimpleNamespace
from typing import TYPE_CHECKING

import numpy as np
from piezoworm_ros.core.axis.interface import (CHUNK_QUEUE_DEPTH, MODE_DISABLED, MODE_TRACKING,
                                               Snapshot)
from piezoworm_ros.core.axis.limits import LoopLimits
from piezoworm_ros.core.axis.loop_process import LoopConfig, LoopProcess, RemoteBackend, RemoteLoop
from piezoworm_ros.core.axis.pacer import LoopStats
from piezoworm_ros.core.axis.supervisor import MotionRefused
from piezoworm_ros.core.backends.base import AxisBackend, load_backend
from piezoworm_ros.core.errors import ParameterError, PiezowormError
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.core.planning.planner import check_not_ended
from piezoworm_ros.nodes.axis_actions import AxisActions
from piezoworm_ros.nodes.axis_outputs import AxisOutputs
from piezoworm_ros.nodes.parameters import axis_config, axis_schema, BACKEND_SPEC, LIVE_GROUPS
from piezoworm_ros.ros import cdr
from piezoworm_ros.ros.context import destroy_waitables, freeze_heap, ros_context
from piezoworm_ros.ros.parameter_schema import declare, node_values, startup_reason
from piezoworm_ros.ros.stamps import now_ns, now_s
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.executors import ExternalShutdownException
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from std_msgs.msg import Float64
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import JointTrajectory

if TYPE_CHECKING:
    from piezoworm_ros.core.axis.device_loop import StreamHandle

#: A chunk that starts this much after the previous one's end is not its continuation, s
#: (a sender's chunks share the join point, to the rounding of their stamps).
STREAM_JOIN_SLACK = 1e-6
#: How much of the sample stream the shared ring keeps for ~/samples, s.
SAMPLE_MEMORY = 2.0


class _NoLoop:
    """Stands for the loop while the node is not configured: nothing runs, motion refused."""

    samples = None
    limits = None

    def __init__(self, why: str) -> None:
        self.why = why

    def snapshot(self) -> Snapshot:
        return Snapshot(mode=MODE_DISABLED, enabled=False)

    def stats(self) -> LoopStats:
        return LoopStats()

    signals_batches = False

    def __getattr__(self, name: str):
        def refuse(*args, **kwargs):
            raise MotionRefused(self.why)
        return refuse


class AxisNode(LifecycleNode):
    """
    One axis: a managed node with parameters, topics, the move_to action and services.

    The loop runs in a process of its own (:mod:`piezoworm_ros.core.axis.loop_process`).

    Lifecycle: configure = start the loop process, build the backend, connect and
    handshake; activate = arm and hold; deactivate = fail-safe (clamp 0 V); cleanup =
    disconnect and end the loop process. Constructing it declares and checks the parameters
    and creates the endpoints; :meth:`start` starts the outputs and, with ``autostart``,
    walks it to active; :meth:`close` (or ``destroy_node``) ends it.
    """

    def __init__(self, **kwargs) -> None:
        # the lifecycle services are in the node's default (mutually exclusive) group: one
        # transition at a time
        super().__init__('axis', **kwargs)
        self._transition_error = ''
        self.axis = self.get_name()
        self._cb = ReentrantCallbackGroup()
        # streamed commands one at a time, in arrival order: two chunks taken on two
        # threads could be applied the wrong way round (the older one then replaces the
        # newer one from its first point on)
        self._stream_cb = MutuallyExclusiveCallbackGroup()
        self._declare()
        self.axis_params, self.limits = self._startup_config()
        self._process: LoopProcess | StreamHandle | None = None
        self.loop = _NoLoop('axis node is unconfigured (lifecycle); configure and activate it')
        self.backend: RemoteBackend | None = None
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._closing = False
        self._refused = {'setpoint': 0, 'trajectory': 0}
        self._last_refusal = ''
        self._stream_end: float | None = None   # loop time of the streamed trajectory's end
        self._stream_gaps = 0   # chunks that started after the one before them ended

        self._outputs = AxisOutputs(self, self._cb)
        self.create_subscription(Float64, '~/setpoint', self._on_setpoint, 10,
                                 callback_group=self._stream_cb)
        # taken raw: the stage's chunks are read as arrays (cdr.read_one_joint_points)
        self.create_subscription(JointTrajectory, '~/trajectory', self._on_trajectory,
                                 CHUNK_QUEUE_DEPTH, callback_group=self._stream_cb, raw=True)
        self.create_service(SetBool, '~/enable', self._on_enable, callback_group=self._cb)
        self.create_service(Trigger, '~/stop', self._on_stop, callback_group=self._cb)
        self.create_service(Trigger, '~/reset_fault', self._on_reset_fault,
                            callback_group=self._cb)
        self._actions = AxisActions(self, self._cb)

    def start(self) -> None:
        """
        Start the outputs' thread and, with ``autostart``, walk the node to active.

        Raises
        ------
        PiezowormError
            With the reason, when configure or activate failed (the node is closed then).

        """
        self._outputs.start()
        if not self._param('autostart'):
            self.get_logger().info(f'axis {self.axis}: unconfigured (autostart false)')
            return
        for step in (self.trigger_configure, self.trigger_activate):
            if step() != TransitionCallbackReturn.SUCCESS:
                self.close()
                raise PiezowormError(f'autostart: {self._transition_error}')
            if step == self.trigger_configure:
                # the full collection's pause comes before the loop runs, never during it
                # (a streaming device holds when the host is silent for its link_timeout)
                freeze_heap()
        self.get_logger().info(
            f'axis {self.axis}: backend {self._backend_name}, '
            f'{self.axis_params.sample_rate:g} Hz, loop process {self.process.pid}, '
            f'enabled and holding at {self.loop.snapshot().position:.9g} m')

    # ------------------------------------------------------------------ lifecycle
    def _loop_config(self) -> LoopConfig:
        cpu = int(self._param('loop_cpu'))
        return LoopConfig(
            name=self.axis, backend=self._backend_name,
            backend_values=self._backend_values(node_values(self, self._schema)),
            axis_parameters=self.axis_params, limits=self.limits,
            batch_period=float(self._param('batch_period')),
            idle_batch_period=self._rest_batch_period(),
            longest_idle_batch_period=float(self._param('idle_batch_period')),
            sample_memory=SAMPLE_MEMORY,
            realtime_priority=int(self._param('realtime_priority')),
            cpu_affinity=() if cpu < 0 else (cpu,),
            require_homing=bool(self._param('require_homing')))

    def _rest_batch_period(self, idle_rate_hz: float | None = None,
                           state_rate_hz: float | None = None) -> float:
        """
        Return the loop's batch period at rest: ``idle_batch_period``, at least batch_period.

        At most a period of the rate at rest (``idle_rate_hz``, or with 0 the full
        ``state_rate_hz``): a state is published per batch, and one between two batches
        would only repeat the newest.
        """
        batch = float(self._param('batch_period'))
        period = max(float(self._param('idle_batch_period')), batch)
        idle = float(self._param('idle_rate_hz') if idle_rate_hz is None else idle_rate_hz)
        state = float(self._param('state_rate_hz') if state_rate_hz is None else state_rate_hz)
        return max(batch, min(period, 1.0 / (idle if idle > 0.0 else state)))

    def _fail(self, what: str, exc: BaseException) -> TransitionCallbackReturn:
        self._transition_error = f'{what}: {exc}'
        self.get_logger().error(self._transition_error)
        return TransitionCallbackReturn.FAILURE

    def on_configure(self, state) -> TransitionCallbackReturn:
        """Start the loop process; it builds the backend, connects and handshakes."""
        values = self._backend_values(node_values(self, self._schema))
        streams = getattr(self._backend_cls, 'streams', None)
        try:
            if streams is not None and streams(values):
                return self._configure_stream(values)
        except PiezowormError as exc:
            return self._fail('configure', exc)
        capacity = int(round(SAMPLE_MEMORY * self.axis_params.sample_rate))
        process = LoopProcess(self.axis, capacity)
        config = self._loop_config()
        try:
            process.request('configure', config, timeout=120.0)   # first run compiles
        except (PiezowormError, ValueError) as exc:
            process.close()
            return self._fail('configure', exc)
        self._process = process
        self.backend = RemoteBackend(process)
        loop = RemoteLoop(process, self.limits, config.batch_period)
        loop.accepting = False
        self.loop = loop
        return TransitionCallbackReturn.SUCCESS

    def _configure_stream(self, values: dict) -> TransitionCallbackReturn:
        """Stream to a device that closes the loop (no loop process): connect and handshake."""
        # here, not at the top: the streaming loop's setpoint kernels (numba) cost a simulated
        # axis' node a second of CPU time at its start, for nothing
        from piezoworm_ros.core.axis.device_loop import StreamHandle, StreamingLoop
        cls = self._backend_cls
        loop = StreamingLoop(cls.stream_transport(values, self.axis, self.axis_params),
                             self.axis_params, self.limits, name=self.axis,
                             require_homing=bool(self._param('require_homing')),
                             realtime_priority=int(self._param('realtime_priority')),
                             sample_memory=SAMPLE_MEMORY, **cls.stream_options(values))
        loop.configure()   # the handshake; raises with the reason
        loop.accepting = False
        handle = StreamHandle(loop)
        self._process, self.backend, self.loop = handle, handle, loop
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state) -> TransitionCallbackReturn:
        """Arm the backend and hold where the axis is."""
        # loop time 0 = the ROS time when the loop's clock starts (CLOCK_MONOTONIC is shared);
        # on sim time the device publishes the clock, and its first sample's tick is time 0
        if self.get_parameter('use_sim_time').value:
            offset = None
        else:
            offset = now_s(self) - time.monotonic()
        try:
            self._process.request('activate', offset)
        except PiezowormError as exc:
            return self._fail('activate', exc)
        self.loop.accepting = True
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        """Fail-safe: end the goal, stop the loop, clamp 0 V, backend inactive."""
        self.loop.accepting = False
        self._actions.supersede('axis deactivated (lifecycle)')
        try:
            self._process.request('deactivate')
        except PiezowormError as exc:
            return self._fail('deactivate', exc)
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        """Disconnect the backend and end the loop process."""
        self._end_process('cleanup')
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        self._actions.supersede('node shutting down')
        self._end_process('exit')
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state) -> TransitionCallbackReturn:
        self._end_process('exit')
        return TransitionCallbackReturn.SUCCESS

    def _end_process(self, kind: str) -> None:
        process, self._process = self._process, None
        if process is None:
            return
        self.loop = _NoLoop(f'axis node is unconfigured (lifecycle, after {kind})')
        state = process.close(kind)
        if self.backend is not None:
            self.backend.ended(state)

    # ------------------------------------------------------------------ parameters
    def _declare(self) -> None:
        """Declare the backend parameter, then the schema its backend completes."""
        declare(self, [BACKEND_SPEC])
        self._backend_name = str(self._param('backend'))
        try:
            self._backend_cls: type[AxisBackend] = load_backend(self._backend_name)
        except PiezowormError as exc:
            raise ParameterError(f'backend: {exc}') from None
        self._schema = axis_schema(self._backend_name, self._backend_cls)
        declare(self, self._schema)

    def _startup_config(self) -> tuple[AxisParameters, LoopLimits]:
        """Check the values read at startup together; raises ParameterError with why."""
        reason = startup_reason(self, self._schema)
        if reason:
            raise ParameterError(reason)
        return axis_config(self._schema.merged(node_values(self, self._schema), {}))

    def _on_set_parameters(self, params) -> SetParametersResult:
        changes = {p.name: p.value for p in params}
        current = node_values(self, self._schema)
        reason = self._schema.check(changes, current)
        if reason:
            return SetParametersResult(successful=False, reason=reason)
        new_params, new_limits = axis_config(self._schema.merged(changes, current))
        # everything validated: apply all at once
        try:
            if self._process is not None:   # else taken at configure
                if 'idle_rate_hz' in changes or 'state_rate_hz' in changes:
                    self.loop.set_idle_batch_period(self._rest_batch_period(
                        changes.get('idle_rate_hz'), changes.get('state_rate_hz')))
                if any(n.startswith(LIVE_GROUPS) for n in changes):
                    self.loop.set_controller_parameters(new_params)
                if new_limits != self.limits:
                    self.loop.set_limits(new_limits)
                for name, value in changes.items():
                    key = self._backend_key(name)
                    if key is not None and value != current.get(name):
                        self.backend.apply_setting(key, value)
        except PiezowormError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self.axis_params, self.limits = new_params, new_limits
        self._outputs.set_rates(changes.get('state_rate_hz'), changes.get('samples_rate_hz'),
                                changes.get('idle_rate_hz'))
        if 'idle_rate_hz' in changes:
            self.wake()
        return SetParametersResult(successful=True)

    def _backend_key(self, name: str) -> str | None:
        """Return the backend setting a parameter name is (``<backend>.<key>``), or None."""
        prefix = self._backend_name + '.'
        if name.startswith(prefix) and name[len(prefix):] in self._backend_cls.parameters:
            return name[len(prefix):]
        return None

    def _backend_values(self, values: dict) -> dict:
        """Return the backend's settings among the parameter values, keyed without prefix."""
        return {key: values[f'{self._backend_name}.{key}']
                for key in self._backend_cls.parameters}

    def _param(self, name):
        return self.get_parameter(name).value

    # ------------------------------------------------------------------ for the outputs, actions
    @property
    def process(self) -> LoopProcess | StreamHandle | None:
        """Return the handle of the loop process; None while unconfigured."""
        return self._process

    @property
    def lifecycle_state(self) -> str:
        """Return the managed node's state label (``unconfigured``, ``active``, ...)."""
        return self._state_machine.current_state[1]

    def wake(self) -> None:
        """Note a command: the outputs run at their full rates (see :class:`AxisOutputs`)."""
        self._outputs.wake()

    def end_stream(self) -> None:
        """Forget the streamed trajectory's end: a command other than a chunk took the axis."""
        self._stream_end = None

    def command_diagnostics(self) -> dict[str, str]:
        """Return the /diagnostics values of the commands: refusals and stream holes."""
        return {'refused_setpoints': str(self._refused['setpoint']),
                'refused_trajectories': str(self._refused['trajectory']),
                'trajectory_gaps': str(self._stream_gaps),
                'last_refusal': self._last_refusal}

    # ------------------------------------------------------------------ topics
    def _refuse(self, kind: str, reason: str) -> None:
        self._refused[kind] += 1
        self._last_refusal = f'{kind}: {reason}'
        self.get_logger().warning(f'refused {kind}: {reason}', throttle_duration_sec=1.0)

    def _on_setpoint(self, msg: Float64) -> None:
        self.wake()
        try:
            self.limits.check_position('setpoint', msg.data)
            snap = self.loop.snapshot()
            if snap.fault or not snap.enabled or (self._param('require_homing')
                                                  and not snap.homed):
                # refused (MotionRefused with the reason) before it ends the active goal
                self.loop.set_setpoint(msg.data)
            self._actions.supersede('superseded by a ~/setpoint message')
            self.end_stream()
            self.loop.set_setpoint(msg.data)
        except PiezowormError as exc:
            self._refuse('setpoint', str(exc))

    def _on_trajectory(self, data: bytes) -> None:
        self.wake()
        try:
            msg = self._trajectory_points(data)
            if not msg.point_count and list(msg.joint_names) in ([], [self.axis]):
                # as joint_trajectory_controller: an empty trajectory stops (controlled)
                # and drops what was streamed; it is ordered with the chunks before it
                self._actions.supersede('stopped by an empty ~/trajectory')
                self.end_stream()
                first_index = self.loop.stop_motion()
                stamp = msg.header.stamp
                if stamp.sec == 0 and stamp.nanosec == 0:
                    stamp = self.get_clock().now().to_msg()
                self._outputs.note_stop(stamp, first_index)
                return
            if list(msg.joint_names) != [self.axis]:
                raise ParameterError(f'joint_names must be [{self.axis!r}], got '
                                     f'{list(msg.joint_names)!r}')
            if msg.bad_point is not None:
                k, n = msg.bad_point
                raise ParameterError(f'point {k} has {n} positions, expected 1 (joint '
                                     f'{self.axis!r})')
            now_sec, now_nanosec = divmod(now_ns(self), 10**9)
            now = self.loop.to_loop_time(now_sec, now_nanosec)
            sec, nanosec = msg.header.stamp.sec, msg.header.stamp.nanosec
            if sec == 0 and nanosec == 0:                           # 0 = start now
                sec, nanosec = now_sec, now_nanosec
            t0 = self.loop.to_loop_time(sec, nanosec)
            times = t0 + 1e-9 * np.asarray(msg.time_from_start, dtype=float)
            positions = msg.positions
            # refused here, as the loop would: a node that stalled works through its
            # queue of stale chunks without a round trip to the loop process each. A stale
            # chunk is said to be stale even when it also starts before the node did.
            check_not_ended(times[-1], now)
            if times[0] < 0.0:
                raise ParameterError(f'trajectory starts {-times[0]:.3g} s before the node '
                                     'started')
            streaming = self.loop.snapshot().mode == MODE_TRACKING
            self.loop.send_trajectory(times, positions)   # validates (PlanningError)
            self._actions.supersede('superseded by a ~/trajectory message')
            self._note_stream_join(streaming, now, times[0], times[-1])
        except PiezowormError as exc:
            self._refuse('trajectory', str(exc))

    def _trajectory_points(self, data: bytes) -> SimpleNamespace:
        """
        Read a ``~/trajectory`` message taken raw (see :func:`cdr.read_one_joint_points`).

        A chunk of the stage's (one position a point) is read as arrays; any other form
        point by point, ``bad_point`` (index, positions) naming the first point that does not
        hold exactly one position (then no arrays). ``point_count`` counts the points (0: a
        stop). ParameterError if malformed.
        """
        try:
            msg = cdr.read_one_joint_points(data)
            if msg is not None:
                msg.bad_point, msg.point_count = None, len(msg.positions)
                return msg
            full = cdr.read_joint_trajectory(data)
        except ValueError as exc:
            raise ParameterError(f'malformed trajectory: {exc}') from None
        points = full.points
        bad = next(((k, len(p.positions)) for k, p in enumerate(points)
                    if len(p.positions) != 1), None)
        return SimpleNamespace(
            header=full.header, joint_names=full.joint_names, bad_point=bad,
            point_count=len(points),
            positions=np.array([p.positions[0] for p in points] if bad is None else [],
                               dtype=float),
            time_from_start=np.array([p.time_from_start.sec * 10**9 + p.time_from_start.nanosec
                                      for p in points] if bad is None else [], dtype=np.int64))

    def _note_stream_join(self, streaming: bool, now: float, first: float,
                          last: float) -> None:
        """
        Count (and say) a chunk that starts after the one still in progress ends.

        A chunk of the stream between them was lost or is late, and the reference is
        interpolated across the hole.
        """
        end, self._stream_end = self._stream_end, last
        if not streaming or end is None or first <= end + STREAM_JOIN_SLACK:
            return
        if now < end:   # the one before was still playing
            self._stream_gaps += 1
            self.get_logger().warning(
                f'trajectory starts {first - end:.3g} s after the one in progress ends: a '
                f'chunk of the stream was lost or is late; the reference is interpolated '
                f'across the gap ({self._stream_gaps} such gaps so far)')

    # ------------------------------------------------------------------ services
    def _on_enable(self, request, response):
        self.wake()
        snap = self.loop.snapshot()
        if request.data and snap.fault:
            response.success = False
            response.message = f'in fault ({snap.fault}); call ~/reset_fault first'
            return response
        if not request.data:
            self._actions.supersede('axis disabled by ~/enable')
        try:
            self.loop.set_enabled(request.data)
        except PiezowormError as exc:
            response.success, response.message = False, str(exc)
            return response
        snap = self.loop.snapshot()
        response.success = True
        response.message = (f'enabled, holding at {snap.position:.9g} m' if request.data else
                            'disabled: controller frozen, clamp signal 0 V (NC clamp holds)')
        return response

    def _on_stop(self, request, response):
        self.wake()
        self._actions.supersede('stopped by ~/stop')
        self.end_stream()
        try:
            self.loop.stop_motion()
        except PiezowormError as exc:
            response.success, response.message = False, str(exc)
            return response
        response.success = True
        response.message = 'controlled stop, then hold'
        return response

    def _on_reset_fault(self, request, response):
        self.wake()
        try:
            response.message = self.loop.reset_fault()
            response.success = True
        except PiezowormError as exc:
            response.success, response.message = False, str(exc)
        return response

    # ------------------------------------------------------------------ shutdown
    def close(self) -> None:
        """Stop the outputs, end the goal, stop the loop and deactivate the backend."""
        if self._closing:
            return
        self._closing = True
        self._outputs.close()
        self._actions.close()
        self._end_process('exit')   # the loop stops in the fail-safe, the backend inactive

    def destroy_node(self) -> None:
        self.close()
        destroy_waitables(self)
        super().destroy_node()


def main(args=None) -> int:
    """
    Console script ``axis_node``; returns the exit status.

    Run as the console script (``args`` None), the process ends with ``os._exit`` once
    the node is down (loop stopped, backend deactivated, context shut down), so that the
    interpreter's final collection of the ROS and numba objects does not delay the exit.
    """
    code = _run(args)
    if args is None:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _run(args=None) -> int:
    sys.setswitchinterval(0.001)   # the outputs' thread gets the GIL back within ~1 ms
    faulthandler.register(signal.SIGUSR1, all_threads=True)   # debugging aid: dump stacks
    node = None
    try:
        with ros_context(args=args) as ros:   # destroys the node, the executor, the context
            # the events executor: a Python one rebuilds its wait set of every entity (the
            # services, two action servers, the QoS event handlers) three times a message;
            # nothing waits on it (a goal is watched in a thread, see AxisActions)
            executor = ros.executor()
            try:
                node = ros.own(AxisNode())
                freeze_heap()
                node.start()
            except Exception as exc:   # bad parameters, a failed autostart: say why and exit
                if not rclpy.ok():
                    return 0           # SIGINT/SIGTERM during startup
                print(f'axis_node: {exc}', file=sys.stderr)
                return 1
            try:
                executor.add_node(node)
                freeze_heap()   # what activation made too; a short collection after the others
                # bounded spins, as the stage node's: rclpy 7.1's events executor in spin()
                # starved the node's other threads (its outputs, its goal watchers)
                while rclpy.ok(context=ros.context):
                    executor.spin_once(timeout_sec=0.1)
            finally:
                node.close()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.close()   # idempotent: the loop is stopped and the backend deactivated
    return 0


if __name__ == '__main__':
    sys.exit(main())
