"""
The axis' control loop in a process of its own, and the node's handle on it.

No rclpy here: the loop process (``python -m piezoworm_ros.core.axis.loop_process``) imports
only the core and the standard library, so no ROS thread or garbage shares its interpreter.
The node starts it (:class:`LoopProcess`), sends it requests over a socket pair and reads
its snapshot, statistics and samples from shared memory; a *lifeline* pipe makes the loop
fail safe at once when the node dies, and an eventfd tells the node of each batch (its
``~/state`` goes out then, as fresh as the batch). See docs/axis_loop.md (The loop process).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
import gc
import math
import mmap
from multiprocessing.connection import Connection, wait
import os
import pickle
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import Any

from piezoworm_ros.core.axis.interface import MODE_DISABLED, MODE_FAULT, Snapshot
from piezoworm_ros.core.axis.pacer import set_fifo
from piezoworm_ros.core.axis.sample_stream import ring_nbytes, SampleRing
from piezoworm_ros.core.axis.shared_box import SharedBox
from piezoworm_ros.core.axis.supervisor import MotionRefused
from piezoworm_ros.core.axis.timebase import ros_to_loop_time
from piezoworm_ros.core.backends.base import load_backend
from piezoworm_ros.core.errors import BackendError, PiezowormError

_BOX_BYTES = 64 * 1024
#: How often the loop process' request thread checks that its parent is still the node, s
#: (a backstop: the node's death closes the lifeline, which wakes that thread at once).
WATCH_PERIOD = 0.5


@dataclass(frozen=True)
class LoopConfig:
    """Everything the loop process needs to build the backend and the loop (picklable)."""

    name: str
    backend: str
    backend_values: dict
    axis_parameters: Any               # AxisParameters
    limits: Any                        # LoopLimits
    batch_period: float
    sample_memory: float = 2.0
    idle_batch_period: float | None = None   # AxisLoop(idle_batch_period=...)
    longest_idle_batch_period: float = 0.0   # the longest the loop may be given live, s
    realtime_priority: int = 0         # SCHED_FIFO priority of the loop thread; 0 = no
    cpu_affinity: tuple = ()           # CPUs of the loop process; () = any
    require_homing: bool = False       # AxisLoop(require_homing=...)


@dataclass(frozen=True)
class LoopShared:
    """What the loop process replaces after every batch."""

    snapshot: Any
    stats: Any
    ros_time_at_start: float
    backend_lifecycle: str
    info: dict = field(default_factory=dict)
    batch_period: float = 0.0   # of the batches now (longer at rest), s; 0: not known


def _layout(capacity: int) -> tuple[int, int]:
    """(offset of the sample ring, total size) of the shared block."""
    return _BOX_BYTES, _BOX_BYTES + ring_nbytes(capacity)


# ====================================================================== loop process side
class _Server:
    """The loop process: builds the backend and the loop, serves the node's requests."""

    def __init__(self, conn: Connection, shm: mmap.mmap, capacity: int,
                 lifeline: int, batch_signal: int) -> None:
        self.conn = conn
        self.lifeline = lifeline
        self.batch_signal = batch_signal   # eventfd: one count per batch published
        self.node_gone_at: float | None = None   # monotonic time the loop thread saw it
        self.shm = shm
        self.capacity = capacity
        self.box = SharedBox(shm, 0, _BOX_BYTES)
        self.box_lock = threading.Lock()
        self.loop = None
        self.backend = None
        self.info: dict = {'pid': os.getpid()}
        self.parent = os.getppid()

    # -- shared state ------------------------------------------------------------------
    def publish(self, batch: bool = True) -> None:
        """Replace the shared state; signal the node when a batch (a new sample) made it."""
        loop = self.loop
        with self.box_lock:
            self.box.write(LoopShared(loop.snapshot(), loop.stats(), loop.ros_time_at_start,
                                      self.backend.lifecycle_state, self.info,
                                      loop.current_batch_period))
        if not batch:   # a backend request's answer: the node would publish a repeat state
            return
        try:
            os.eventfd_write(self.batch_signal, 1)
        except OSError:   # a counter at its maximum: the node has a batch to see anyway
            pass

    # -- requests ----------------------------------------------------------------------
    def configure(self, cfg: LoopConfig) -> dict:
        # here, not at the top: the node imports this module, and the loop's kernels (numba)
        # are the loop process' to load
        from piezoworm_ros.core.axis.loop import AxisLoop, MAX_CHUNK
        cls = load_backend(cfg.backend)
        backend = cls.create(cfg.backend_values, cfg.name)
        backend.configure(cls.settings_from(cfg.backend_values, cfg.axis_parameters),
                          cfg.axis_parameters.sample_rate)
        offset, _ = _layout(self.capacity)
        loop = AxisLoop(backend, cfg.axis_parameters, cfg.limits,
                        batch_period=cfg.batch_period,
                        idle_batch_period=cfg.idle_batch_period, name=cfg.name,
                        max_chunk=max(MAX_CHUNK, cfg.idle_batch_period or 0.0,
                                      cfg.longest_idle_batch_period),
                        sample_memory=cfg.sample_memory,
                        sample_buffer=memoryview(self.shm)[offset:],
                        require_homing=cfg.require_homing)
        loop.warm_up()   # numba compiles on first use: before the loop's clock starts
        self.backend, self.loop = backend, loop
        self.info.update(self._place(cfg))
        loop.on_batch = self.publish
        gc.collect()
        gc.freeze()      # what exists now is never scanned again
        gc.disable()     # and nothing the loop allocates needs the cycle collector
        self.info['gc'] = 'frozen and disabled in the loop process'
        self.info['memory'] = _lock_memory() if cfg.realtime_priority > 0 else 'not locked'
        self.publish()
        return dict(self.info)

    def _place(self, cfg: LoopConfig) -> dict:
        """CPU affinity now; SCHED_FIFO for the loop thread when it starts."""
        info = {}
        if cfg.cpu_affinity:
            try:
                os.sched_setaffinity(0, set(cfg.cpu_affinity))
                info['cpu_affinity'] = ','.join(map(str, sorted(os.sched_getaffinity(0))))
            except (OSError, ValueError) as exc:
                info['cpu_affinity'] = f'refused ({exc}); any CPU'
        else:
            info['cpu_affinity'] = 'not asked; any CPU'
        info['scheduling'] = ('not asked (realtime_priority 0); SCHED_OTHER'
                              if cfg.realtime_priority <= 0 else 'pending')
        self._priority = int(cfg.realtime_priority)
        return info

    def _set_realtime(self) -> None:
        """
        Run once in the loop thread (SCHED_FIFO is per thread on Linux).

        The process' main thread (the requests) gets the same priority: it takes the GIL
        now and then, and preempted by ordinary work while holding it, it would stall the
        loop thread (priority inversion through the GIL).
        """
        if self._priority <= 0:
            return
        self.info['scheduling'] = set_fifo(self._priority, 0,
                                           threading.main_thread().native_id)

    def activate(self, ros_minus_monotonic: float | None) -> None:
        """
        Start the loop; ROS time = monotonic + ``ros_minus_monotonic``.

        None: the device is the ROS clock (the node runs on ``use_sim_time`` and the device
        publishes ``/clock``), so loop time 0 is the device time of the first sample.
        """
        loop = self.loop
        backend = self.backend
        if ros_minus_monotonic is None and not backend.clocked:
            raise BackendError(
                f'use_sim_time needs a backend that is the clock (the device emulator in '
                f'lockstep with --clock); {type(backend).__name__} runs on the wall clock')
        first = [True]
        publish = self.publish

        lifeline = [self.lifeline]

        def on_batch() -> None:
            if first[0]:
                first[0] = False
                self._set_realtime()
            if select.select(lifeline, (), (), 0.0)[0]:   # readable = EOF: the node is gone
                if self.node_gone_at is None:
                    self.node_gone_at = time.monotonic()
                    loop.write_fail_safe()
            publish()
        loop.on_batch = on_batch
        if ros_minus_monotonic is None:
            loop.start(lambda: backend.device_time)
        else:
            loop.start(lambda: time.monotonic() + ros_minus_monotonic)

    def deactivate(self) -> None:
        self.loop.stop()

    def handle(self, request: tuple) -> Any:
        kind = request[0]
        if kind == 'configure':
            return self.configure(request[1])
        if kind == 'activate':
            return self.activate(request[1])
        if kind == 'deactivate':
            return self.deactivate()
        if kind == 'call':
            _, method, args = request
            return getattr(self.loop, method)(*args)
        if kind == 'backend':
            _, method, args = request
            result = getattr(self.backend, method)(*args)
            self.publish(batch=False)
            return result
        raise BackendError(f'loop process: unknown request {kind!r}')

    # -- main --------------------------------------------------------------------------
    def serve(self) -> int:
        conn = self.conn
        while True:
            # asleep until a request comes or the lifeline closes: no periodic wake-up
            # competes with the loop thread for the GIL
            ready = wait((conn, self.lifeline), WATCH_PERIOD)
            if self.lifeline in ready:   # readable = EOF: the node is gone
                return self.fail_safe('the node closed its lifeline (node process gone)')
            try:
                request = conn.recv() if ready else None
            except (EOFError, OSError):
                return self.fail_safe('the node closed its link (node process gone)')
            if request is None:
                if os.getppid() != self.parent:
                    return self.fail_safe('the node process is gone')
                continue
            kind = request[0]
            if kind in ('cleanup', 'exit'):
                reply = self._finish(kind)
                try:
                    conn.send(reply)
                except OSError:
                    pass
                return 0
            try:
                reply = ('ok', self.handle(request))
            except BaseException as exc:   # handed to the node with its reason
                reply = ('err', _picklable(exc))
            try:
                conn.send(reply)
            except OSError:
                return self.fail_safe('the node closed its link (node process gone)')

    def _finish(self, kind: str) -> tuple:
        try:
            if self.loop is not None and self.backend.lifecycle_state == 'active':
                self.loop.stop()
            if kind == 'cleanup' and self.backend is not None and \
                    self.backend.lifecycle_state == 'inactive':
                self.backend.cleanup()
            state = self.backend.lifecycle_state if self.backend is not None else 'unconfigured'
            if self.loop is not None:
                self.publish()
            return ('ok', state)
        except BaseException as exc:
            return ('err', _picklable(exc))

    def fail_safe(self, why: str) -> int:
        """Fail safe when the node is gone: clamp 0 V, backend deactivated, say so, exit."""
        t_seen = time.monotonic() if self.node_gone_at is None else self.node_gone_at
        clamp = extender = math.nan
        if self.loop is not None:
            if self.backend.lifecycle_state == 'active':
                self.loop.stop()    # writes the fail-safe, deactivates the backend
            clamp = self.backend.last_clamp_signal
            extender = self.backend.last_extender_signal
            self.publish()
        state = self.backend.lifecycle_state if self.backend is not None else 'unconfigured'
        print(f'loop process {os.getpid()}: {why}; fail-safe at monotonic {t_seen:.6f} s: '
              f'clamp signal {clamp:g} V, extender held at {extender:g} V, backend {state}; '
              f'exiting', file=sys.stderr, flush=True)
        return 0


def _lock_memory() -> str:
    """mlockall: no page fault (and no wait on the kernel's paging) in the loop."""
    import ctypes
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(1 | 2) != 0:             # MCL_CURRENT | MCL_FUTURE
            return f'mlockall refused ({os.strerror(ctypes.get_errno())})'
    except (OSError, AttributeError) as exc:
        return f'mlockall unavailable ({exc})'
    return 'locked (mlockall)'


def _picklable(exc: BaseException) -> BaseException:
    try:
        pickle.dumps(exc)
        return exc
    except Exception:
        return BackendError(f'{type(exc).__name__}: {exc}')


def main(argv: list[str] | None = None) -> int:
    """
    Run the loop process: ``python -m piezoworm_ros.core.axis.loop_process`` (started by the node).

    The arguments are ``CONN_FD SHM_FD CAPACITY LIFELINE_FD BATCH_SIGNAL_FD``.
    """
    args = sys.argv[1:] if argv is None else argv
    conn_fd, shm_fd, capacity, lifeline, batch_signal = (int(a) for a in args[:5])
    # Ctrl-C in a terminal reaches the whole process group: the node decides, the loop
    # follows (or notices the node gone). SIGTERM to this process alone: fail-safe, exit.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # a request (main thread) holding the GIL hands it to the loop thread within 0.5 ms
    sys.setswitchinterval(0.0005)
    conn = Connection(conn_fd)
    # every page of the shared block mapped now: a page fault in the loop thread would wait
    # on kernel locks that the node's own (ordinary priority) work may hold
    shm = mmap.mmap(shm_fd, _layout(capacity)[1],
                    flags=mmap.MAP_SHARED | getattr(mmap, 'MAP_POPULATE', 0))
    server = _Server(conn, shm, capacity, lifeline, batch_signal)

    def on_term(signum, frame):
        raise SystemExit(server.fail_safe(f'signal {signum}'))
    signal.signal(signal.SIGTERM, on_term)
    try:
        return server.serve()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()


# ====================================================================== node side
class LoopProcess:
    """
    The node's handle on its loop process: start, requests, the shared state.

    Parameters
    ----------
    name : str
        Axis name (for messages).
    sample_capacity : int
        Samples the shared stream holds.

    """

    def __init__(self, name: str, sample_capacity: int) -> None:
        self.name = name
        self.capacity = int(sample_capacity)
        offset, size = _layout(self.capacity)
        self._shm_fd = os.memfd_create(f'piezoworm-loop-{name}', 0)
        os.ftruncate(self._shm_fd, size)
        self._shm = mmap.mmap(self._shm_fd, size)
        self.box = SharedBox(self._shm, 0, _BOX_BYTES)
        self.samples = SampleRing(self.capacity, memoryview(self._shm)[offset:])
        ours, theirs = socket.socketpair()
        self._conn = Connection(ours.detach())
        child_fd = theirs.detach()
        # the lifeline: only this process holds the write end; it closes when we die
        life_read, self._lifeline = os.pipe()
        self._batch_signal = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
        self.proc = subprocess.Popen(
            [sys.executable, '-m', 'piezoworm_ros.core.axis.loop_process', str(child_fd),
             str(self._shm_fd), str(self.capacity), str(life_read), str(self._batch_signal)],
            pass_fds=(child_fd, self._shm_fd, life_read, self._batch_signal),
            env=dict(os.environ), close_fds=True)
        os.close(child_fd)
        os.close(life_read)
        self._lock = threading.Lock()
        self.closed = False
        self.last: LoopShared | None = None

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def alive(self) -> bool:
        return not self.closed and self.proc.poll() is None

    def request(self, *request: Any, timeout: float = 5.0) -> Any:
        """Send a request, wait for the reply; raises what the loop process raised."""
        with self._lock:
            if self.closed:
                raise BackendError(f'axis loop {self.name}: the loop process is stopped')
            try:
                self._conn.send(request)
                if not self._conn.poll(timeout):
                    raise BackendError(f'axis loop {self.name}: no answer from the loop '
                                       f'process within {timeout:g} s')
                status, value = self._conn.recv()
            except (EOFError, OSError):
                self.closed = True
                raise BackendError(f'axis loop {self.name}: the loop process is gone '
                                   f'(exit status {self.proc.poll()})') from None
        if status == 'err':
            raise value
        return value

    def wait_for_batch(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for a batch published since the last call; whether one was."""
        if not select.select((self._batch_signal,), (), (), max(timeout, 0.0))[0]:
            return False
        try:
            os.eventfd_read(self._batch_signal)   # back to zero: the next call waits anew
        except BlockingIOError:
            return False
        return True

    def shared(self) -> LoopShared | None:
        """Return the latest snapshot, statistics and time base the loop published."""
        try:
            value = self.box.read()
        except TimeoutError:
            value = None
        if value is not None:
            self.last = value
        return self.last

    def close(self, kind: str = 'exit', timeout: float = 2.0) -> str:
        """Stop the loop (fail-safe) and end the process; returns the backend's last state."""
        state = self.last.backend_lifecycle if self.last is not None else 'unconfigured'
        if not self.closed:
            try:
                state = self.request(kind, timeout=timeout)
            except PiezowormError:
                pass
            self.closed = True
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(1.0)
        self.shared()
        try:
            self._conn.close()
        except OSError:
            pass
        return state

    def __del__(self) -> None:
        for fd in ('_shm_fd', '_lifeline', '_batch_signal'):
            try:
                os.close(getattr(self, fd))
            except (OSError, AttributeError):
                pass


class RemoteLoop:
    """
    The node's view of the :class:`~piezoworm_ros.core.axis.loop.AxisLoop` in the loop process.

    The same methods, run there; snapshot, statistics and samples from shared memory.
    """

    def __init__(self, process: LoopProcess, limits: Any, batch_period: float) -> None:
        self._process = process
        self.limits = limits
        self.samples = process.samples
        self._batch_period = float(batch_period)
        self.wait_for_batch = process.wait_for_batch
        #: Motion commands are taken (the node is active); otherwise refused with the reason.
        self.accepting = True

    #: the node publishes on the batch signal, at rest too: a resting axis' state is as
    #: fresh as its batch, and the node wakes once an idle batch, not on a clock of its own
    signals_batches = True

    @property
    def take_period(self) -> float:
        """Return how often the loop publishes a batch now (idle_batch_period at rest), s."""
        shared = self._process.shared()
        return shared.batch_period if shared is not None and shared.batch_period > 0.0 \
            else self._batch_period

    def _shared(self) -> LoopShared:
        shared = self._process.shared()
        if shared is None:
            raise BackendError('the loop process has not published its state yet')
        return shared

    def snapshot(self):
        shared = self._process.shared()
        if shared is None:
            return Snapshot(mode=MODE_DISABLED, enabled=False, fault='loop process not started')
        snap = shared.snapshot
        if not self._process.alive:
            return replace(snap, running=False, fault=snap.fault or
                           'the loop process is gone', mode=MODE_FAULT)
        return snap

    def stats(self):
        return self._shared().stats

    @property
    def ros_time_at_start(self) -> float:
        return self._shared().ros_time_at_start

    def time_ns(self, index: int) -> int:
        return self.samples.time_ns(index)

    def to_loop_time(self, ros_seconds: float, nanoseconds: int = 0) -> float:
        return ros_to_loop_time(self.ros_time_at_start, ros_seconds, nanoseconds)

    def _call(self, method: str, *args: Any) -> Any:
        return self._process.request('call', method, args)

    def _motion(self, method: str, *args: Any) -> Any:
        if not self.accepting:
            raise MotionRefused('axis node is inactive (lifecycle); activate it')
        return self._call(method, *args)

    @property
    def info(self) -> dict:
        """Report of the loop process about itself (pid, scheduling, affinity, gc)."""
        shared = self._process.shared()
        return dict(shared.info) if shared is not None else {}

    def move_to(self, *args):
        return self._motion('move_to', *args)

    def set_idle_batch_period(self, period: float) -> None:
        self._call('set_idle_batch_period', float(period))

    def set_setpoint(self, position):
        return self._motion('set_setpoint', position)

    def home(self, direction, settings):
        """Start homing (:meth:`AxisLoop.home`); follow it in ``snapshot().homing``."""
        return self._motion('home', int(direction), settings)

    def send_trajectory(self, times, positions):
        return self._motion('send_trajectory', list(times), list(positions))

    def stop_motion(self):
        return self._motion('stop_motion')

    def set_enabled(self, enabled):
        return self._motion('set_enabled', bool(enabled))

    def reset_fault(self):
        return self._motion('reset_fault')

    def trigger_fault(self, reason):
        return self._call('trigger_fault', str(reason))

    def set_controller_parameters(self, params):
        return self._call('set_controller_parameters', params)

    def set_limits(self, limits):
        self._call('set_limits', limits)
        self.limits = limits


class RemoteBackend:
    """The node's view of the backend in the loop process."""

    def __init__(self, process: LoopProcess) -> None:
        self._process = process
        self._final: str | None = None

    @property
    def lifecycle_state(self) -> str:
        if self._final is not None:
            return self._final
        shared = self._process.shared()
        return shared.backend_lifecycle if shared is not None else 'unconfigured'

    def diagnostics(self) -> dict[str, str]:
        """Return the backend's own ``/diagnostics`` figures (a request to the loop process)."""
        return self._process.request('backend', 'diagnostics', ())

    def ended(self, state: str) -> None:
        """Record that the loop process ended with the backend in ``state``."""
        self._final = state

    def apply_setting(self, key: str, value: Any) -> None:
        self._process.request('backend', 'apply_setting', (key, value))

    def call(self, method: str, *args: Any) -> Any:
        """Call a method of the backend object (tests, e.g. ``inject_error``)."""
        return self._process.request('backend', method, args)


if __name__ == '__main__':
    # run the imported module's main, so that what it pickles names
    # piezoworm_ros.core.axis.loop_process
    from piezoworm_ros.core.axis.loop_process import main as _main
    sys.exit(_main())
