"""
Threads that leave SIGINT and SIGTERM to the main thread.

Linux gives a process' signal to any thread that does not block it. A thread that takes one
sets Python's flag but does not wake the main thread from ``time.sleep``, a blocking read or
a wait: Ctrl-C or a SIGTERM would then wait for that call's end (a script's two-minute sleep,
say). A thread inherits its creator's signal mask when it is made, so the package makes
every thread with both blocked, and only the main thread takes them.

numpy's BLAS starts worker threads of its own when numpy is first imported: the ROS layer,
the nodes and the lab tools import it through :func:`import_numpy` first (this module, the
core's lowest, imports nothing heavy).
"""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Any, Callable, Iterator

__all__ = ['ENDING_SIGNALS', 'ending_signals_blocked', 'import_numpy', 'start_thread']

#: The signals a process ends by.
ENDING_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def ending_signals_blocked() -> Iterator[None]:
    """
    Block SIGINT and SIGTERM in the calling thread for the block: threads made in it block both.

    For threads the package does not make itself (rclpy's, Fast DDS's). A no-op off the main
    thread, whose threads already block them.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, ENDING_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def start_thread(target: Callable[..., Any], name: str | None = None, args: tuple = (),
                 daemon: bool = True) -> threading.Thread:
    """
    Start ``target(*args)`` in a thread that blocks SIGINT and SIGTERM from its first instant.

    Parameters
    ----------
    target : callable
        What the thread runs.
    name : str, optional
        The thread's name.
    args : tuple
        ``target``'s arguments.
    daemon : bool
        Whether the thread is a daemon (the interpreter does not wait for it at exit).

    Returns
    -------
    threading.Thread
        The thread, started.

    """
    thread = threading.Thread(target=target, name=name, args=args, daemon=daemon)
    with ending_signals_blocked():
        thread.start()
    return thread


def import_numpy() -> None:
    """
    Import numpy with SIGINT and SIGTERM blocked, so that its BLAS threads block them.

    Nothing changes if numpy is imported already (its threads are as they were made).
    """
    with ending_signals_blocked():
        import numpy  # noqa: F401
