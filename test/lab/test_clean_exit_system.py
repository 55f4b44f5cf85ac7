"""
Scripts that never call ``close()`` exit cleanly: the client, the recorder, ``piezoworm record``.

Each script runs as a process against one simulated stage for the module. Its rclpy entities
are then taken down by their owner at interpreter exit (piezoworm_ros.ros.context.RosOwner):
exit status 0 after a successful run, and neither ``terminate called`` nor ``Fatal Python
error`` on stderr, also after SIGINT, SIGTERM and an exception raised in the script.
"""
import signal
import subprocess
import sys
import time

from piezoworm_ros.lab.bag import read_bag
from piezoworm_ros.lab.launch_free import stage_node_set
import pytest
from support.paths import CONFIG, installed_executable, REPO_ROOT
from support.processes import assert_exited_cleanly, child_env, describe_threads, kill

pytestmark = [pytest.mark.system, pytest.mark.timeout(300)]

ABORTS = ('terminate called', 'Fatal Python error', 'Segmentation fault', 'core dumped')

# a script that does not end tells why: SIGUSR1 prints its threads' Python stacks
DUMP_ON_SIGUSR1 = """
import faulthandler, signal
faulthandler.register(signal.SIGUSR1, all_threads=True)
"""

CLIENT = DUMP_ON_SIGUSR1 + """
import sys, time
from piezoworm_ros.lab.client import StageClient
c = StageClient(timeout=30.0)
snap = c.wait_ready(60.0)
res = c.move_to(snap.stage.setpoint_x + 1e-6, snap.stage.setpoint_y)
print('moved', res.success, flush=True)
if sys.argv[1] == 'raise':
    raise RuntimeError('the script failed')
if sys.argv[1] == 'wait':
    time.sleep(120.0)
"""

RECORDER = DUMP_ON_SIGUSR1 + """
import sys, time
from piezoworm_ros.lab.recording import BagRecorder
rec = BagRecorder(sys.argv[1], topics=['/stage/state'])
deadline = time.monotonic() + 60.0
while not rec.counts.get('/stage/state') and time.monotonic() < deadline:
    time.sleep(0.01)
print('recorded', rec.counts, flush=True)
if sys.argv[2] == 'wait':
    time.sleep(120.0)
"""


@pytest.fixture(scope='module')
def stage(tmp_path_factory):
    nodes = stage_node_set(CONFIG, log_dir=tmp_path_factory.mktemp('clean_exit_nodes'))
    try:
        nodes.start()
        yield nodes
    finally:
        statuses = nodes.stop()
    assert_exited_cleanly(nodes, statuses)


def _default_signals():
    # as from a terminal: default handlers, not blocked. The scripts inherit what the test
    # process has; in the fresh-clone runs a SIGINT test's script slept on through its
    # SIGINT (exit 0 after 120 s) after the serial tier's earlier modules
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, (signal.SIGINT, signal.SIGTERM))


def spawn(*command):
    return subprocess.Popen(list(map(str, command)), cwd=str(REPO_ROOT), env=child_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_signals)


def script(code, *args):
    return spawn(sys.executable, '-u', '-c', code, *args)


def finish(proc, sig=None, after=None, wait=0.0):
    """
    Read ``proc``'s stdout up to a line holding ``after``, send ``sig``; (status, out, err).

    ``sig`` is sent ``wait`` s after that line; without ``sig`` the process ends by itself.
    """
    out = ''
    try:
        if sig is not None:
            while after not in out:
                line = proc.stdout.readline()
                assert line, f'the script ended before printing {after!r}: {proc.stderr.read()}'
                out += line
            time.sleep(wait)
            proc.send_signal(sig)
        try:
            # the scripts that wait sleep 120 s: still running after half of it, a script
            # slept through its signal, or hangs on its way out
            more, err = proc.communicate(timeout=60.0)
        except subprocess.TimeoutExpired:
            threads = describe_threads(proc.pid)
            proc.send_signal(signal.SIGUSR1)
            try:
                _, err = proc.communicate(timeout=5.0)
            except subprocess.TimeoutExpired as exc:
                err = (exc.stderr if isinstance(exc.stderr, str)
                       else (exc.stderr or b'').decode(errors='replace'))
            # a script already past Python's finalisation has no faulthandler: SIGUSR1
            # ends it (status -10) and prints no stacks
            raise AssertionError(f'the script did not end within 60 s of {sig!r}\n'
                                 f'{threads}\nits Python stacks (SIGUSR1; status then '
                                 f'{proc.poll()}):\n{err}') from None
    finally:
        kill(proc)
    assert not [a for a in ABORTS if a in err], err
    return proc.returncode, out + more, err


def test_a_client_script_without_close_exits_0(stage):
    status, out, err = finish(script(CLIENT, 'end'))
    assert (status, out.strip()) == (0, 'moved True'), err


def test_a_client_script_that_raises_exits_1_with_its_traceback(stage):
    status, out, err = finish(script(CLIENT, 'raise'))
    assert status == 1 and 'RuntimeError: the script failed' in err, (out, err)
    assert 'moved True' in out


@pytest.mark.parametrize('sig, expected', [(signal.SIGINT, -signal.SIGINT),
                                           (signal.SIGTERM, 128 + signal.SIGTERM)])
def test_a_client_script_ended_by_a_signal_exits_without_an_abort(stage, sig, expected):
    status, out, err = finish(script(CLIENT, 'wait'), sig, 'moved True')
    assert status == expected, err


@pytest.mark.parametrize('end', ['end', 'wait'])
def test_a_recorder_never_closed_writes_its_bag_and_exits_cleanly(stage, tmp_path, end):
    bag = tmp_path / 'bag'
    proc = script(RECORDER, bag, end)
    status, out, err = finish(proc, None if end == 'end' else signal.SIGTERM, 'recorded')
    assert status == (0 if end == 'end' else 128 + signal.SIGTERM), err
    assert "'/stage/state': 0" not in out, out
    assert any(topic == '/stage/state' for topic, _, _ in read_bag(bag))


@pytest.mark.parametrize('form', ['sigint', 'duration'])
def test_piezoworm_record_exits_0_with_its_bag_written(stage, tmp_path, form):
    bag = tmp_path / 'bag'
    exe = installed_executable('piezoworm')
    if form == 'sigint':   # Ctrl-C a second into the recording
        status, out, err = finish(spawn(exe, 'record', bag), signal.SIGINT, '+ /stage/state',
                                  wait=1.0)
    else:
        status, out, err = finish(spawn(exe, 'record', bag, '--duration', 1.0))
    assert status == 0, err
    counts = {}
    for topic, _, _ in read_bag(bag):
        counts[topic] = counts.get(topic, 0) + 1
    printed = dict(line.split() for line in out.splitlines()
                   if line.startswith('  /') and len(line.split()) == 2)
    assert {t: n for t, n in printed.items() if n != '0'} == {
        t: str(n) for t, n in counts.items()}, out
