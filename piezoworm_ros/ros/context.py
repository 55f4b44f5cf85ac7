"""How the package enters and leaves rclpy: the context, spin threads, a node's teardown."""

import contextlib
import gc
import threading
from typing import Any, Iterator

from piezoworm_ros.ros.network import configure_dds
import rclpy
from rclpy.context import Context
from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.node import Node


@contextlib.contextmanager
def ros_context(args: Any = None, **init_kwargs: Any) -> Iterator[None]:
    """
    ``with rclpy.init(args=args):`` on every rclpy.

    rclpy >= 8 returns a context manager from ``init()``; Jazzy's rclpy 7.1 returns None,
    so the context is shut down here on exit. ``init_kwargs`` go to ``rclpy.init`` (for
    example ``signal_handler_options``).
    """
    configure_dds()   # DDS on loopback unless the user's profile says otherwise
    handle = rclpy.init(args=args, **init_kwargs)
    if hasattr(handle, '__enter__'):
        with handle:
            yield
        return
    try:
        yield
    finally:
        rclpy.try_shutdown()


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


class NodeSpinner:
    """
    Spin one node on an executor of its own (:func:`events_executor`) in a :class:`SpinThread`.

    For a process that takes in many messages besides its own work, such as the lab client
    and the bag recorder; :meth:`stop` ends it in the order :class:`SpinThread` asks for.

    Parameters
    ----------
    node : rclpy.node.Node
        The node to spin.
    context : rclpy.context.Context
        The node's context.
    name : str
        The thread's name.

    """

    def __init__(self, node: Node, context: Context, name: str) -> None:
        self.executor = events_executor(context)
        self.executor.add_node(node)
        self._node = node
        self._thread = SpinThread(self.executor, name)

    def stop(self) -> None:
        """Stop spinning and wait for the thread; the node can be destroyed after this."""
        self._thread.stop()
        self.executor.remove_node(self._node)
        self.executor.shutdown(timeout_sec=0.0)
