"""
Shared test setup: keep DDS on this machine and on a test-only domain.

Both variables are set here, at import time, before any test module imports
rclpy, so the tests are safe however pytest is started. Child processes
inherit them through ``os.environ`` (see the ``run_python`` / ``spawn_python``
fixtures, which also pass the same environment explicitly).
"""
import contextlib
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time

import pytest

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
if os.environ.get('PIEZOWORM_TEST_DOMAIN_ID'):
    os.environ['ROS_DOMAIN_ID'] = str(int(os.environ['PIEZOWORM_TEST_DOMAIN_ID']))
else:
    os.environ['ROS_DOMAIN_ID'] = str(os.getpid() % 100 + 1)  # 1..100
os.environ['PIEZOWORM_TEST_DOMAIN_ID'] = os.environ['ROS_DOMAIN_ID']  # children: same domain

REPO_ROOT = Path(__file__).resolve().parent.parent
# TEMPORARY (layout move): cross-directory test imports until test/support exists
for _d in sorted(Path(__file__).resolve().parent.rglob('test_*.py')):
    if str(_d.parent) not in sys.path:
        sys.path.insert(0, str(_d.parent))
TEST_DIR = REPO_ROOT / 'test'
INSTALL_DIR = REPO_ROOT / 'install'
#: every Python file of the package (its code, tests, tools and setup.py): the lint tests' paths
LINTED_PATHS = [str(REPO_ROOT / name) for name in ('piezoworm_ros', 'test', 'tools', 'setup.py')]


def child_env(extra=None):
    """Return the environment for child processes: this one, plus ``extra``."""
    env = dict(os.environ)
    env.update(extra or {})
    return env


@pytest.fixture
def run_python():
    """
    Run a Python snippet in a subprocess with the tests' environment.

    ``run_python(code, *args, timeout=60, env=None)`` returns the
    ``subprocess.CompletedProcess`` (text mode, stdout/stderr captured).
    """
    def run(code, *args, timeout=60.0, env=None):
        return subprocess.run(
            [sys.executable, '-c', code, *map(str, args)],
            cwd=str(REPO_ROOT), env=child_env(env), capture_output=True, text=True,
            timeout=timeout)
    return run


@pytest.fixture
def spawn_python():
    """
    Start a Python script or snippet in the background; killed after the test.

    ``spawn_python(script_path_or_None, *args, code=None, env=None)`` returns a
    ``subprocess.Popen`` (text mode, stdout piped, stderr piped).
    """
    procs = []

    def spawn(script=None, *args, code=None, env=None):
        cmd = [sys.executable, '-u']
        cmd += ['-c', code] if code is not None else [str(script)]
        cmd += [str(a) for a in args]
        proc = subprocess.Popen(cmd, cwd=str(REPO_ROOT), env=child_env(env),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(proc)
        return proc

    yield spawn
    for proc in procs:
        kill(proc)


class Spinners:
    """
    Spin rclpy executors, each in a thread of its own (``SpinThread``: bounded spins).

    :meth:`close` stops and joins the threads before it shuts the executors down (see
    ``SpinThread`` for why); do not destroy a node's entities while its executor spins
    either (InvalidHandle, ros2/rclpy#1142).
    """

    def __init__(self, *executors):
        from piezoworm_ros.ros.context import SpinThread
        self.executors = executors
        self._threads = [SpinThread(ex) for ex in executors]

    def stop(self, join_timeout=5.0):
        """Stop the spins and wait for their threads (the executors stay usable)."""
        for thread in self._threads:
            thread.stop(join_timeout)

    def close(self, join_timeout=5.0):
        """Stop the spins, then shut the executors down."""
        self.stop(join_timeout)
        for executor in self.executors:
            executor.shutdown(timeout_sec=1.0)


@contextlib.contextmanager
def received(msg_type, topic, depth=200):
    """
    Collect ``topic`` (RELIABLE) into a list while the ``with`` block runs.

    The subscription is on a node of its own context, spun by a thread of its own that
    stops before the node is destroyed: rclpy's executor dies (InvalidHandle,
    ros2/rclpy#1142) when an entity is destroyed while it spins. Yields ``(messages,
    lock)``.
    """
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('received_' + topic.strip('/').replace('/', '_'),
                             context=context)
    messages, lock = [], threading.Lock()

    def keep(msg):
        with lock:
            messages.append(msg)
    node.create_subscription(msg_type, topic, keep,
                             QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        with spinning(executor):
            yield messages, lock
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        context.try_shutdown()


@contextlib.contextmanager
def spinning(executor, join_timeout=5.0):
    """
    Spin ``executor`` in a thread of its own (bounded spins) while the ``with`` block runs.

    The thread has stopped when the block is left, so the executor's nodes and their
    entities can then be destroyed (see :class:`Spinners`).
    """
    spinners = Spinners(executor)
    try:
        yield
    finally:
        spinners.stop(join_timeout)


def assert_exited_cleanly(nodes, statuses):
    """Assert that every node of ``nodes`` (a NodeSet) stopped with status 0 (log if not)."""
    for name, status in statuses.items():
        assert status == 0, f'{name} exited with {status}:\n{nodes[name].log()}'


def wait_for(predicate, what, timeout=10.0):
    """Poll ``predicate`` every 10 ms; AssertionError naming ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f'{what} not reached within {timeout:g} s')
        time.sleep(0.01)


def outcome(job, timeout):
    """Wait for the end of a StageClient ``job``; the stage's Result, succeeded or not."""
    from piezoworm_ros.lab.client import StageClientError
    try:
        return job.result(timeout)
    except StageClientError as exc:
        assert exc.result is not None, f'no answer within {timeout} s: {exc}'
        return exc.result


def stop_process(pid, seconds):
    """Stop process ``pid`` (SIGSTOP) for ``seconds`` s; SIGCONT even if interrupted."""
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(pid, signal.SIGCONT)


def kill(proc, timeout=5.0):
    """Terminate ``proc`` (SIGINT, then SIGKILL); return (stdout, stderr)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            return proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
    try:
        return proc.communicate(timeout=timeout)
    except (subprocess.TimeoutExpired, ValueError):
        return '', ''


TIERS = ('unit', 'node', 'system')


def pytest_configure(config):
    config.addinivalue_line('markers', 'unit: ROS-free core on made-up time, no processes')
    config.addinivalue_line('markers', 'node: ROS nodes in this process, over the real middleware')
    config.addinivalue_line('markers', 'system: installed executables as processes, over DDS')


def pytest_collection_modifyitems(config, items):
    """
    Refuse a test that is not in exactly one tier (module-level ``pytestmark``).

    So ``make test-unit`` and friends select the whole suite between them.
    """
    wrong = []
    for item in items:
        tiers = {m.name for m in item.iter_markers() if m.name in TIERS}
        if len(tiers) != 1:
            wrong.append('%s: tiers %s' % (item.nodeid, sorted(tiers) or 'none'))
    if wrong:
        raise pytest.UsageError('each test needs exactly one of the markers %s:\n  %s'
                                % (', '.join(TIERS), '\n  '.join(wrong)))
