"""How the package enters and leaves rclpy: the context, spin threads, a node's teardown."""

from __future__ import annotations

import atexit
import contextlib
import gc
import signal
import sys
import threading
from typing import Any, Callable, Iterator

from piezoworm_ros.core.threads import ending_signals_blocked
from piezoworm_ros.ros.network import configure_dds
import rclpy
from rclpy.context import Context
from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import get_current_signal_handlers_options, SignalHandlerOptions


@contextlib.contextmanager
def ros_context(args: Any = None, **init_kwargs: Any) -> Iterator[RosOwner]:
    """
    Initialise rclpy's default context for the ``with`` block; yield its :class:`RosOwner`.

    The owner is closed when the block is left (and at interpreter exit, see
    :class:`RosOwner`). ``init_kwargs`` go to ``rclpy.init`` (for example
    ``signal_handler_options``).
    """
    owner = RosOwner(rclpy.get_default_context(), args=args, **init_kwargs)
    try:
        yield owner
    finally:
        owner.close()


#: s an action server keeps an ended goal (and its request: a profile of up to 100,000
#: points) for a late result request: shorter than rclpy's 900 s, so that ended profiles do
#: not grow the heap that full collections scan (docs/benchmarks.md, garbage collection).
ACTION_RESULT_TIMEOUT = 60.0


def destroy_waitables(node: Node) -> None:
    """
    Destroy ``node``'s action clients and servers (call it before ``node.destroy_node()``).

    ``Node.destroy_node`` leaves them to the garbage collector, which may run them down in
    any thread, after the context's end too, where Fast DDS can deadlock deleting a reader
    of a participant that is shutting down (docs/reliability.md). Call it once no executor
    spins the node.
    """
    for waitable in list(node.waitables):
        destroy = getattr(waitable, 'destroy', None)
        if destroy is not None:
            destroy()


def freeze_heap() -> None:
    """
    Take what the process has allocated so far out of the cycle collector's reach.

    Call it once a node is up. rclpy, numpy, numba and the message types make a large heap
    whose full collections pause the node long enough to send a job's first chunk late
    (docs/benchmarks.md, garbage collection). Objects made later are still collected.
    """
    gc.collect()
    gc.freeze()


class SpinThread:
    """
    Spin ``executor`` in a daemon thread of its own, in bounded spins, until :meth:`stop`.

    Do not end an ``executor.spin()`` in another thread with ``executor.shutdown()``: rclpy
    7.1's ``shutdown`` does not wait for that spin but destroys the guard condition it waits
    on, and the callback in progress then fails on destroyed entities. Stopped and joined
    here first, nothing runs when the executor is shut down and its nodes are destroyed.

    Parameters
    ----------
    executor : rclpy.executors.Executor
        The executor, its nodes added.
    name : str, optional
        The thread's name.

    """

    def __init__(self, executor: Executor, name: str | None = None) -> None:
        self.executor = executor
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True, name=name)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self.executor.context.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def stop(self, timeout: float = 5.0) -> None:
        """Stop spinning and wait (up to ``timeout`` s) for the thread to end."""
        self._stop.set()
        self._thread.join(timeout)


def events_executor(context: Context | None = None) -> Executor:
    """
    Return rclpy's events executor where this rclpy has it, else the single-threaded one.

    The events executor (C++) costs much less CPU time per message than the single-threaded
    one (docs/benchmarks.md, stage, client and recorder CPU).
    """
    try:
        from rclpy.experimental import EventsExecutor
    except ImportError:
        return SingleThreadedExecutor(context=context)
    return EventsExecutor(context=context)


class RosOwner:
    """
    The one owner of an rclpy context and of what is made in it: nodes, executors, spins.

    :meth:`close` takes them down in the one order that is safe: the spin threads stopped
    and joined, each node's action clients and servers destroyed, then the node (its
    subscriptions, timers, publishers, services), the executors, and the context last.
    Left to the garbage collector, an entity may be finalised after its context ended
    (Fast DDS can deadlock or crash there), and a daemon thread still inside rclpy's C++
    when the interpreter finalises ends the process with ``std::terminate``.

    So an owner that was not closed is closed at interpreter exit: registered with
    ``atexit`` after its ``rclpy.init``, it runs before whatever rclpy registers there and
    before module teardown, while the spin threads still run. An uncaught exception and
    KeyboardInterrupt end there too; so does SIGTERM (exit status 143) when neither the
    process nor rclpy handles it. An owner not closed is kept until then.

    Parameters
    ----------
    context : rclpy.context.Context, optional
        The (not yet initialised) context to own; default a new one.
    on_exit : callable, optional
        What interpreter exit calls instead of :meth:`close`, for an owner's user with more
        to finish (a bag to write); it must call :meth:`close`.
    **init_kwargs
        Go to ``rclpy.init`` (``args``, ``signal_handler_options``, ``domain_id``).

    """

    def __init__(self, context: Context | None = None,
                 on_exit: Callable[[], Any] | None = None, **init_kwargs: Any) -> None:
        self.context = Context() if context is None else context
        configure_dds()   # DDS on loopback unless the user's profile says otherwise
        with ending_signals_blocked():
            rclpy.init(context=self.context, **init_kwargs)
        self._lock = threading.Lock()
        self._nodes: list[Node] = []
        self._executors: list[Executor] = []
        self._threads: list[SpinThread] = []
        self._closed = False
        self._on_exit = self.close if on_exit is None else on_exit
        atexit.register(self._at_exit)
        _exit_on_sigterm()

    def create_node(self, name: str, **kwargs: Any) -> Node:
        """Create a node in the owner's context (``rclpy.create_node`` arguments)."""
        with ending_signals_blocked():   # the node's DDS participant starts its threads
            return self.own(rclpy.create_node(name, context=self.context, **kwargs))

    def own(self, node: Node) -> Node:
        """Take ``node`` (made in the owner's context) to destroy in :meth:`close`."""
        with self._lock:
            self._nodes.append(node)
        return node

    def executor(self, *nodes: Node, events: bool = True,
                 executor: Executor | None = None) -> Executor:
        """
        Return an executor of the owner's context with ``nodes`` added, shut down on close.

        ``executor`` if given (made in the owner's context), else the events executor where
        this rclpy has it (:func:`events_executor`), else (or with ``events`` False) the
        single-threaded one.
        """
        with ending_signals_blocked():
            if executor is None:
                executor = (events_executor(self.context) if events
                            else SingleThreadedExecutor(context=self.context))
            for node in nodes:
                executor.add_node(node)
        with self._lock:
            self._executors.append(executor)
        return executor

    def spin(self, *nodes: Node, name: str | None = None, events: bool = True,
             executor: Executor | None = None) -> Executor:
        """Spin ``nodes`` on an executor (:meth:`executor`) in a :class:`SpinThread`."""
        executor = self.executor(*nodes, events=events, executor=executor)
        with ending_signals_blocked():
            thread = SpinThread(executor, name)
        with self._lock:
            self._threads.append(thread)
        return executor

    def stop_spinning(self) -> None:
        """Stop and join the spin threads; the entities can then be destroyed."""
        with self._lock:
            threads, self._threads = self._threads, []
        for thread in threads:
            thread.stop()

    def close(self) -> None:
        """Destroy everything owned, in order (see the class docstring); idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        atexit.unregister(self._at_exit)
        try:
            self.stop_spinning()
            with self._lock:
                nodes, self._nodes = self._nodes, []
                executors, self._executors = self._executors, []
            for executor in executors:
                for node in executor.get_nodes():
                    executor.remove_node(node)
            for node in reversed(nodes):
                destroy_waitables(node)
                node.destroy_node()
            for executor in executors:
                executor.shutdown(timeout_sec=0.0)
        finally:
            if self.context is rclpy.get_default_context():
                rclpy.try_shutdown()   # and rclpy's signal handlers uninstalled
            else:
                self.context.try_shutdown()

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has run."""
        return self._closed

    def __enter__(self) -> RosOwner:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _at_exit(self) -> None:
        self._on_exit()


def _raise_exit(signum: int, frame: Any) -> None:
    sys.exit(128 + signum)


def _exit_on_sigterm() -> None:
    """
    Make SIGTERM end the process through SystemExit, so that the owners close first.

    Only where SIGTERM would kill the process outright: the process set no handler of its
    own and rclpy none of its (a context initialised with signal handlers off).
    """
    if threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        return
    if get_current_signal_handlers_options() in (SignalHandlerOptions.SIGTERM,
                                                 SignalHandlerOptions.ALL):
        return
    signal.signal(signal.SIGTERM, _raise_exit)
