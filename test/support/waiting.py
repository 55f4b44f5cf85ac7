"""
The tests' bounded waits: poll a condition (or an rclpy future) until it holds or time is up.

Two flavours: :func:`wait_for` and :func:`wait_future` fail the test (AssertionError) when
the time is up; :func:`wait_until` returns the condition's last value, for a test that
asserts on it itself or tells the timeout apart from other failures.
"""
from piezoworm_ros.emulator import process

#: s between two looks at the condition: short next to every bound the tests set
POLL = 0.005


def wait_until(predicate, timeout, period=POLL):
    """
    Poll ``predicate`` until it returns a true value or ``timeout`` s have passed.

    Returns that value, or the (false) value of a last look after the timeout.
    """
    return process.wait_until(predicate, timeout, period)


def wait_for(predicate, what='condition', timeout=10.0, period=POLL):
    """Poll ``predicate`` until true; its value. AssertionError naming ``what`` on timeout."""
    value = wait_until(predicate, timeout, period)
    if not value:
        raise AssertionError(f'{what} not reached within {timeout:g} s')
    return value


def wait_future(future, timeout=10.0, what='answer', period=POLL):
    """Wait for ``future`` (spun by another thread) to be done; its result."""
    if not wait_until(future.done, timeout, period):
        raise AssertionError(f'no {what} within {timeout:g} s')
    return future.result()


def service_result(client, request):
    """Call a service client with ``request``; return the answer (asserting it in time)."""
    assert client.wait_for_service(timeout_sec=5.0)
    return wait_future(client.call_async(request), 10.0, 'service answer')


def goal_result(client, goal):
    """Send ``goal`` on an action client; return its result (asserting each step in time)."""
    assert client.wait_for_server(timeout_sec=5.0)
    handle = wait_future(client.send_goal_async(goal), 10.0, 'goal answer')
    return wait_future(handle.get_result_async(), 30.0, 'goal result').result
