"""How the package enters and leaves rclpy: the context, spin threads, a node's teardown."""

import contextlib
import gc
import threading
from typing import Any, Iterator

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
#: points) for a late result request. rclpy's default, 900 s, kept every profile of the last
#: quarter hour, a heap whose full collections stopped the stage node for 200 ms.
ACTION_RESULT_TIMEOUT = 60.0


def destroy_waitables(node: Node) -> None:
    """
    Destroy ``node``'s action clients and servers (call it before ``node.destroy_node()``).

    ``Node.destroy_node`` leaves them to the garbage collector, which runs them down later
    in whatever thread it happens to run in, after the context's end too; Fast DDS was seen
    to deadlock there (deleting a reader of a participant that was shutting down). Call it
    once no executor spins the node.
    """
    for waitable in list(node.waitables):
        destroy = getattr(waitable, 'destroy', None)
        if destroy is not None:
            destroy()


def freeze_heap() -> None:
    """
    Take what the process has allocated so far out of the cycle collector's reach.

    Call it once a node is up. rclpy, numpy, numba and the message types make a large heap,
    and a full collection of it stopped the stage node for 200-250 ms in the middle of jobs
    (seen with ``gc.callbacks``), long enough to send a job's first chunk after its start.
    Objects made later are still collected.
    """
    gc.collect()
    gc.freeze()


class SpinThread:
    """
    Spin ``executor`` in a daemon thread of its own, in bounded spins, until :meth:`stop`.

    Do not end an ``executor.spin()`` in another thread with ``executor.shutdown()``:
    rclpy 7.1's ``shutdown`` does not wait for that spin, it destroys the guard condition the
    spin waits on (the thread dies in ``gc.trigger``) and the callback in progress fails on
    destroyed entities ("exception was never retrieved"). Stopped and joined here first,
    nothing runs when the executor is shut down and its nodes are destroyed.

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

    The events executor (C++) takes about a fifth of the single-threaded executor's CPU
    time per message (figures for the client and the recorder at
    :class:`piezoworm_ros.lab.client.Spinner`).
    """
    try:
        from rclpy.experimental import EventsExecutor
    except ImportError:
        return SingleThreadedExecutor(context=context)
    return EventsExecutor(context=context)
