"""
What an axis node publishes: ``~/state``, ``/joint_states``, ``~/samples`` and ``/diagnostics``.

:class:`AxisOutputs` belongs to an :class:`~piezoworm_ros.nodes.axis_node.AxisNode` and reads
its loop, loop process and backend as they are at each message (they change with the
lifecycle). ``~/state`` and ``/joint_states`` (``state_rate_hz``) and ``~/samples``
(``samples_rate_hz``) come from a thread of its own, paced with ``time.monotonic``: rclpy
timers behind a busy executor fall short of those rates. A state goes out as each
batch of the loop process comes (over a device that closes the loop: each take of its
sample batches, every 10 ms), the newest sample, not up to a period old; on the clock only
when no batch came for ``TAKES_MISSED`` batch periods. ``/diagnostics`` comes from a 1 Hz
timer of the node.
"""

from __future__ import annotations

from dataclasses import replace
import threading
import time
from typing import TYPE_CHECKING

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from piezoworm_interfaces.msg import AxisSamples, AxisState
from piezoworm_ros.core.axis.interface import (IDLE_AFTER, MODE_DISABLED, MODE_NAMES,
                                               RESTING_MODES, Snapshot)
from piezoworm_ros.core.axis.loop_process import RemoteLoop
from piezoworm_ros.core.errors import PiezowormError
from piezoworm_ros.core.threads import start_thread
from piezoworm_ros.ros import cdr
from piezoworm_ros.ros.stamps import now_ns
import rclpy
from sensor_msgs.msg import JointState

if TYPE_CHECKING:   # the node owns its outputs: imported for the annotations only
    from piezoworm_ros.nodes.axis_node import AxisNode

#: Most ~/samples messages sent per samples period (two periods' worth each): a backlog
#: drains at up to 20 times the sample rate, well within the ring's memory after a 1 s stall.
SAMPLES_CATCH_UP = 10
#: how long the output thread is waited for at close, s
JOIN_TIMEOUT = 1.0
#: a state is published on a batch's arrival when this fraction of a state period has passed
#: since the last: batches faster than state_rate_hz are not all published
BATCH_STATE_SPACING = 0.5
#: a loop that says when a batch came (a streaming device; the loop process while the axis
#: does not rest) has a state go out on the clock only when no batch came for this many of
#: its current batch periods (a stalled loop is still seen): a state between two batches
#: that are merely late would repeat the newest one's stamp and values
TAKES_MISSED = 3.0


def _period(rate_hz: float) -> float:
    """Return the period of a rate, s (0 for a rate of 0: off)."""
    return 1.0 / float(rate_hz) if rate_hz > 0.0 else 0.0


class AxisOutputs:
    """
    The publishers of an axis node and the thread that paces them (see the module docstring).

    :meth:`start` starts the thread, :meth:`close` stops it; nothing is published after
    :meth:`close`. At rest for ``IDLE_AFTER`` (no command, :meth:`wake`) the outputs slow to
    ``idle_rate_hz`` if it is set.
    """

    def __init__(self, node: AxisNode, callback_group) -> None:
        self._node = node
        self.axis = node.axis
        self._state_pub = node.create_publisher(AxisState, '~/state', 10)
        # deep enough for 1 s of messages: a subscriber's short stall must not lose samples
        self._samples_pub = node.create_publisher(AxisSamples, '~/samples', 100)
        self._joint_pub = node.create_publisher(JointState, '/joint_states', 10)
        self._diag_pub = node.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._samples_next = 0   # stream index of the next sample to publish
        self.samples_gaps = 0    # samples missing from ~/samples (AxisSamples.gap) so far
        # The stamp of the newest stop carried out (AxisState.stop_stamp), and a newer one
        # with the stream index of the first sample the loop ran under it: the states of
        # the samples before it, still to be published, must not report it.
        self._stop_stamp = Time()
        self._pending_stop: tuple[Time, int] | None = None
        self._loop_lost = False
        self.set_rates(state_rate_hz=node.get_parameter('state_rate_hz').value,
                       samples_rate_hz=node.get_parameter('samples_rate_hz').value,
                       idle_rate_hz=node.get_parameter('idle_rate_hz').value)
        self.active_until = time.monotonic() + IDLE_AFTER
        self._published_rest: tuple = ()      # (mode, fault, homed) of the last ~/state
        self._published_index = -1            # the sample index of the last ~/state
        self._closed = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        node.create_timer(1.0, self.publish_diagnostics, callback_group=callback_group)

    # ------------------------------------------------------------------ control
    def start(self) -> None:
        """Start the thread of ~/state, /joint_states and ~/samples."""
        self._thread = start_thread(self._run, name=f'axis_state_{self.axis}')

    def close(self) -> None:
        """Publish nothing more; stop the thread (waited for up to ``JOIN_TIMEOUT``)."""
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(JOIN_TIMEOUT)

    def wake(self) -> None:
        """Note a command: the full output rates from now on (for IDLE_AFTER at least)."""
        self.active_until = time.monotonic() + IDLE_AFTER

    def set_rates(self, state_rate_hz: float | None = None, samples_rate_hz: float | None = None,
                  idle_rate_hz: float | None = None) -> None:
        """Take new output rates, Hz (None: unchanged; idle 0: always the full rates)."""
        if state_rate_hz is not None:
            self._state_period = 1.0 / float(state_rate_hz)
        if samples_rate_hz is not None:
            self._samples_period = 1.0 / float(samples_rate_hz)
        if idle_rate_hz is not None:
            self._idle_period = _period(idle_rate_hz)

    def note_stop(self, stamp: Time, first_index: int) -> None:
        """Report ``stamp`` as AxisState.stop_stamp from the state of sample ``first_index`` on."""
        self._pending_stop = (stamp, first_index)

    # ------------------------------------------------------------------ the thread
    def _run(self) -> None:
        """
        ~/state at state_rate_hz and ~/samples at samples_rate_hz, on one thread.

        At rest for IDLE_AFTER both slow to idle_rate_hz (if set), and the thread looks at
        the axis at each batch: a command (:meth:`wake`) brings the full rates back at the
        batch it wakes in the loop, a change of mode, fault or homing is published with the
        batch that shows it.
        """
        now = time.monotonic()
        next_state, next_samples = now + self._state_period, now + self._samples_period
        last_state = last_samples = now
        while not self._stop.is_set():
            loop = self._node.loop
            # a loop that says when a batch came (a streaming device, the loop process) has
            # the state go out then, as fresh as the batch, not up to a period later, and
            # the samples with it: one wake-up a batch, at rest too
            on_batches = loop.signals_batches
            take_period = loop.take_period if on_batches else 0.0
            state_period = self._state_period
            if on_batches:
                # a state per batch; on the clock only when no batch came (a state of the
                # same sample again would only read older)
                state_period = max(state_period, TAKES_MISSED * take_period)
                delay = next_state - time.monotonic()
            else:
                delay = min(next_state, next_samples) - time.monotonic()
            fresh = False
            if delay > 0.0 and on_batches:
                fresh = loop.wait_for_batch(delay)
            elif delay > 0.0:
                self._stop.wait(delay)
            now = time.monotonic()
            samples_due = next_samples
            if on_batches:
                # a signal can come for a snapshot already published (it was read before
                # the signal was taken): only a new sample goes out at once
                if (fresh and now - last_state >= BATCH_STATE_SPACING * self._state_period
                        and loop.snapshot().index != self._published_index):
                    next_state = min(next_state, now)
                # the samples go with the batch nearest their time
                samples_due -= 0.5 * take_period
            idle = self._idle_period if now >= self.active_until else 0.0
            # at rest too: the idle publications go with the batch nearest their time
            idle_due = idle - 0.5 * take_period if idle else 0.0
            try:
                # the state first: after a stall (a stopped process, a starved machine) the
                # newest state is what a supervisor waits for; the samples catch up after
                if now >= next_state:
                    if not idle or now - last_state >= idle_due or self._rest_changed():
                        if self._publish_state() not in RESTING_MODES:
                            self.active_until = now + IDLE_AFTER
                        last_state = now
                    # fell behind (the thread ran late): no second state right after this
                    # one, which could only repeat it
                    next_state = max(next_state + state_period,
                                     now + BATCH_STATE_SPACING * state_period)
                if now >= samples_due:
                    if not idle or now - last_samples >= idle_due:
                        self._publish_samples(max(self._samples_period, idle))
                        last_samples = now
                    next_samples = max(next_samples + self._samples_period, now)
            except Exception as exc:
                if not rclpy.ok(context=self._node.context):
                    return   # context shut down underneath: stop quietly
                # anything else is a bug that silences the axis: said, and tried again
                self._node.get_logger().error(
                    f'axis {self.axis}: publishing the outputs failed: {exc!r}',
                    throttle_duration_sec=1.0)

    def _rest_changed(self) -> bool:
        """Whether what a resting axis reports (mode, fault, homed) changed since published."""
        s = self._reported_snapshot()
        return (s.mode, s.fault, s.homed) != self._published_rest

    def _reported_snapshot(self) -> Snapshot:
        """Return the loop's snapshot as ~/state reports it (inactive: disabled)."""
        loop = self._node.loop
        s = loop.snapshot()
        if not loop.accepting and not s.fault:   # inactive: nothing drives the axis
            s = replace(s, mode=MODE_DISABLED)
        return s

    # ------------------------------------------------------------------ messages
    def _publish_state(self) -> int | None:
        """Publish ~/state and /joint_states; return the mode published (None: nothing)."""
        node = self._node
        process = node.process
        if self._closed or process is None:
            return None
        if not process.alive and not self._loop_lost:
            self._loop_lost = True
            node.get_logger().error(f'axis {self.axis}: the loop process is gone (exit status '
                                    f'{process.proc.poll()}); axis in fault')
        s = self._reported_snapshot()
        ring = node.loop.samples
        if ring is None or ring.end_index == 0:
            # no control sample yet (configured, not yet active): the state is of now, not
            # of a sample on a time base that does not exist yet (it read as 1970)
            stamp_ns = now_ns(node)
        else:
            stamp_ns = node.loop.time_ns(s.index)
        pending = self._pending_stop
        if pending is not None and s.index >= pending[1]:
            self._stop_stamp, self._pending_stop = pending[0], None
        stop = self._stop_stamp
        # as bytes: hundreds a second, and a message object costs several times more
        self._state_pub.publish(cdr.axis_state_bytes(
            stamp_ns, self.axis, s.position, s.setpoint, s.error, s.velocity,
            s.extender_signal, s.clamp_signal, s.engaged_clamp, s.switch_count, s.mode,
            s.fault, s.homed, (stop.sec, stop.nanosec)))
        if self._joint_pub.get_subscription_count():   # often none: 100 Hz of nothing
            self._joint_pub.publish(cdr.joint_state_bytes(stamp_ns, self.axis, s.position,
                                                          s.velocity))
        self._published_rest = (s.mode, s.fault, s.homed)
        self._published_index = s.index
        return s.mode

    def _axis_homed(self) -> bool:
        """
        Compute AxisState.homed: whether the axis' zero means something.

        It does when the zero is referenced by ~/home, or when homing is not required and
        the backend's zero means something (the simulated slide's does; a device's
        incremental encoder's does only after homing).
        """
        return self._node.loop.snapshot().homed

    def _publish_samples(self, period: float) -> None:
        """
        Publish the samples since the last message, in messages of at most two periods' worth.

        A backlog (after a stall) goes out at most ``SAMPLES_CATCH_UP`` messages per period,
        so that the states in between stay on time; the ring holds the node's
        ``SAMPLE_MEMORY``.
        """
        if self._closed:
            return
        ring = self._node.loop.samples
        if ring is None or ring.sample_period <= 0.0:   # no time base yet: no sample either
            return
        per_message = max(1, round(2.0 * period / ring.sample_period))
        for _ in range(SAMPLES_CATCH_UP):
            block = ring.read_since(self._samples_next, limit=per_message)
            n = len(block)
            if n == 0:
                return
            last = block.first_index + n - 1
            self._samples_pub.publish(cdr.axis_samples_bytes(
                ring.time_ns(last), self.axis, ring.time_ns(block.first_index),
                ring.sample_period, block.first_index, block.gap, int(block.mode[-1]),
                self._axis_homed(), int(block.switch_count[-1]), block.position,
                block.setpoint, block.error, block.extender_signal, block.clamp_signal,
                block.engaged_clamp))
            self._samples_next = last + 1
            self.samples_gaps += block.gap
            if n < per_message:
                return

    def publish_diagnostics(self) -> None:
        """Publish the axis' /diagnostics status: the loop, the process, the backend, commands."""
        if self._closed:
            return
        node = self._node
        loop, process, backend = node.loop, node.process, node.backend
        s, st = loop.snapshot(), loop.stats()
        status = DiagnosticStatus(name=f'{node.get_fully_qualified_name()}: axis loop',
                                  hardware_id=self.axis)
        if s.fault:
            status.level, status.message = DiagnosticStatus.ERROR, f'fault: {s.fault}'
        elif st.achieved_rate and st.achieved_rate < 0.95 * st.nominal_rate:
            status.level, status.message = DiagnosticStatus.WARN, 'loop rate below nominal'
        else:
            status.level, status.message = DiagnosticStatus.OK, MODE_NAMES[s.mode]
        process_alive = process is not None and process.alive
        values = {
            'achieved_rate_hz': f'{st.achieved_rate:.1f}',
            'nominal_rate_hz': f'{st.nominal_rate:.1f}',
            'late_batches': str(st.late_batches),
            'worst_lateness_ms': f'{st.worst_lateness * 1e3:.3f}',
            'skipped_samples': str(st.skipped_samples),
            'samples_stream_gaps': str(self.samples_gaps),
            'late_batches_last_s': str(st.window_late_batches),
            'worst_lateness_last_s_ms': f'{st.window_worst_lateness * 1e3:.3f}',
            'samples': str(st.samples),
            'mode': MODE_NAMES[s.mode],
            'fault': s.fault,
            'backend': s.backend_status,
            'lifecycle': node.lifecycle_state,
            'backend_lifecycle': (backend.lifecycle_state if backend is not None
                                  else 'unconfigured'),
            'loop_process': str(process.pid) if process_alive else 'none',
            # what the OS granted the loop process: reported either way
            **{f'loop_{key}': str(value) for key, value in
               (loop.info if isinstance(loop, RemoteLoop) else {}).items()
               if key in ('scheduling', 'cpu_affinity', 'gc', 'memory')},
            'switch_count': str(s.switch_count),
            **node.command_diagnostics(),
        }
        if backend is not None and process_alive:
            try:   # the backend's own figures (a device's link counters, round trip)
                values.update(backend.diagnostics())
            except PiezowormError as exc:
                values['backend_diagnostics'] = f'unavailable: {exc}'
        values['homed'] = str(s.homed)   # the axis' (the backend's own may say otherwise)
        values['require_homing'] = str(bool(node.get_parameter('require_homing').value))
        if s.homing is None:
            values['homing'] = 'not run since start'
        else:
            values['homing'] = s.homing.phase + (f': {s.homing.message}' if s.homing.message
                                                 else '')
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = node.get_clock().now().to_msg()
        self._diag_pub.publish(arr)
