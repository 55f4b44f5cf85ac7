"""
Shared test setup: DDS on this machine and on a test-only domain; fixtures; the tiers.

Both variables are set here, at import time, before any test module imports rclpy, so the
tests are safe however pytest is started. Child processes inherit them through
``os.environ`` (see the ``run_python`` / ``spawn_python`` fixtures, which also pass the same
environment explicitly). What the tests share besides fixtures is in ``test/support``
(``import support``: pytest puts this directory on ``sys.path`` for this file).
"""
import os
from pathlib import Path
import subprocess
import sys

from piezoworm_ros.ros.network import configure_dds
import pytest

# pytest rewrites the asserts of test modules only: the shared helpers' asserts explain a
# failure as the tests' own do once registered, before the first import of them
pytest.register_assert_rewrite('support')

import support  # noqa: E402
from support.domains import run_domain_id  # noqa: E402
from support.paths import CONFIG, REPO_ROOT, TEST_DIR  # noqa: E402
from support.processes import assert_exited_cleanly, child_env, kill  # noqa: E402
from support.tiers import (outside_timing_files, read_timing_files, tier_problems,  # noqa: E402
                           timing_test_files, write_timing_files)

# the package's loopback profile whatever the developer's shell names: tests never leave
# this machine (docs/network.md)
configure_dds(override=True)


def _test_domain_id() -> int:
    """Return this process' domain (``PIEZOWORM_TEST_DOMAIN_ID`` or from the pid, per worker)."""
    try:
        return run_domain_id(os.getpid(), os.environ.get('PIEZOWORM_TEST_DOMAIN_ID'),
                             os.environ.get('PYTEST_XDIST_WORKER', ''))
    except ValueError as exc:
        raise pytest.UsageError(str(exc)) from None


os.environ['ROS_DOMAIN_ID'] = str(_test_domain_id())
os.environ['PIEZOWORM_TEST_DOMAIN_ID'] = os.environ['ROS_DOMAIN_ID']  # children: same domain

# a module of the same name imported first (a plugin, an installed package) would stand in
# for test/support in every test: refuse to run instead
if Path(support.__file__).resolve().parent != TEST_DIR / 'support':
    raise ImportError(f"'support' is {support.__file__}, not {TEST_DIR / 'support'}")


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


@pytest.fixture(scope='session')
def bench():
    """Compute the core benchmark's in-process regime figures (same code as piezoworm_bench)."""
    from piezoworm_ros.core.model.params import AxisParameters
    from piezoworm_ros.lab import bench as core_bench
    params = AxisParameters()
    return {s: core_bench.run_regime(params, s, quick=False)[0] for s in ('nm', 'um')}


@pytest.fixture(scope='module')
def simulated_stage(tmp_path_factory):
    """
    Start the x, y and stage nodes for one module (``config/stage.yaml``); yield the NodeSet.

    For probes that only read them (the graph, the declared parameters). Module scope, not
    session: the nodes' names are fixed, so a set left running would meet the next module's.
    """
    from piezoworm_ros.lab.launch_free import stage_node_set  # rclpy after the env is set
    nodes = stage_node_set(CONFIG, log_dir=tmp_path_factory.mktemp('simulated_stage'))
    try:
        nodes.start()
        yield nodes
    finally:
        statuses = nodes.stop()
    assert_exited_cleanly(nodes, statuses)


def pytest_configure(config):
    config.addinivalue_line('markers', 'unit: ROS-free core on made-up time, no processes')
    config.addinivalue_line('markers', 'node: ROS nodes in this process, over the real middleware')
    config.addinivalue_line('markers', 'system: installed executables as processes, over DDS')
    config.addinivalue_line('markers', 'timing: asserts wall-clock bounds; run alone on the '
                                       'machine (tools/run_tests.sh: after the parallel part)')
    path = config.getoption('--timing-files')
    config.timing_files = (read_timing_files(path) if path is not None
                           and config.getoption('--timing') == 'only' else None)


def pytest_addoption(parser):
    parser.addoption('--timing', choices=('all', 'skip', 'only'), default='all',
                     help="tests marked 'timing': run them too (all), leave them out (skip) "
                          'or run only them (only)')
    parser.addoption('--timing-files', metavar='PATH', default=None,
                     help='with --timing skip: write here the test files that hold timing '
                          'tests; with --timing only: collect only the files named there (if '
                          'it exists), not the whole suite again')


def pytest_ignore_collect(collection_path, config):
    """With ``--timing only --timing-files``: leave out the test files with no timing test."""
    return outside_timing_files(collection_path, config.rootpath, config.timing_files) or None


def pytest_collection_modifyitems(config, items):
    """Refuse tiers that are wrong (``support.tiers``); keep the tests of the ``--timing`` part."""
    wrong = tier_problems(items)
    if wrong:
        raise pytest.UsageError('the tiers of the suite:\n  ' + '\n  '.join(wrong))
    phase = config.getoption('--timing')
    if phase != 'all':
        keep = [it for it in items
                if (it.get_closest_marker('timing') is not None) == (phase == 'only')]
        config.hook.pytest_deselected(items=[it for it in items if it not in keep])
        path = config.getoption('--timing-files')
        if phase == 'skip' and path is not None:
            write_timing_files(path, timing_test_files(items, config.rootpath))
        items[:] = keep
