"""The command queue of an axis loop: results and errors to the caller, no caller left waiting."""
import threading

from piezoworm_ros.core.axis.commands import CommandQueue
from piezoworm_ros.core.errors import BackendError
import pytest
from support.waiting import wait_for

pytestmark = pytest.mark.unit


def test_the_caller_gets_the_result_or_the_exception_from_the_loop_thread():
    queue = CommandQueue('x')
    stop = threading.Event()

    def loop_thread():
        while not stop.is_set():
            if queue.pending:
                queue.run(0.25)
    thread = threading.Thread(target=loop_thread)
    thread.start()
    try:
        assert queue.submit(lambda t: t * 2.0, timeout=10.0) == 0.5

        def refuse(t):
            raise ValueError(f'refused at {t}')
        with pytest.raises(ValueError, match='refused at 0.25'):
            queue.submit(refuse, timeout=10.0)
    finally:
        stop.set()
        thread.join()


def test_closing_answers_a_waiting_caller_with_the_error():
    queue = CommandQueue('x')
    answers = []

    def caller():
        try:
            queue.submit(lambda t: 'ran', timeout=10.0)
        except BackendError as exc:
            answers.append(str(exc))
    thread = threading.Thread(target=caller)
    thread.start()
    wait_for(lambda: queue.pending, 'the command queued', 5.0)
    queue.close(BackendError('axis loop x stopped'))
    thread.join()
    assert answers == ['axis loop x stopped'] and not queue.pending


def test_an_unanswered_command_times_out_and_still_runs_at_the_next_batch():
    queue = CommandQueue('x')
    ran = []
    with pytest.raises(BackendError, match='axis loop x did not answer within 0 s'):
        queue.submit(ran.append, timeout=0.0)
    assert queue.pending
    queue.run(1.5)
    assert ran == [1.5] and not queue.pending


def test_a_submitted_command_calls_on_submit_before_it_waits():
    woken, submitted = [], threading.Event()

    def on_submit():
        woken.append(queue.pending)
        submitted.set()
    queue = CommandQueue('x', on_submit=on_submit)

    def runner():
        submitted.wait(5.0)
        queue.run(0.5)
    thread = threading.Thread(target=runner)
    thread.start()
    assert queue.submit(lambda t: t * 2, timeout=5.0) == 1.0
    thread.join()
    assert woken == [True]          # called once, with the command already queued
