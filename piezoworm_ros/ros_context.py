"""One way for the nodes' ``main()`` to enter and leave an rclpy context."""

import contextlib
import gc
from typing import Any, Iterator

import rclpy
from rclpy.context import Context
from rclpy.executors import Executor, SingleThreadedExecutor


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


def events_executor(context: Context | None = None) -> Executor:
    """
    Return rclpy's events executor where this rclpy has it, else the single-threaded one.

    The events executor (C++) takes about a fifth of the single-threaded executor's CPU
    time per message (figures for the client and the recorder at
    :class:`piezoworm_ros.client.Spinner`).
    """
    try:
        from rclpy.experimental import EventsExecutor
    except ImportError:
        return SingleThreadedExecutor(context=context)
    return EventsExecutor(context=context)
