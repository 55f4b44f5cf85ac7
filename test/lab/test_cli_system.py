"""
The ``piezoworm`` console script, run as processes.

Errors without nodes; then against nodes started by ``piezoworm up`` itself: each command, a
recording of a 5 s circle at the mm regime's speed (stopped with SIGTERM, read back, counts
compared), a recording stopped with SIGINT, and the report of the circle's bag.
"""
from collections import Counter
import json
import re
import signal
import subprocess
import threading
import time

import numpy as np
from piezoworm_interfaces.msg import AxisState, StageState
from piezoworm_ros.core.planning.paper_profiles import regime_profile
from piezoworm_ros.lab.bag import read_bag
from piezoworm_ros.ros.context import RosOwner
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
from support.paths import CONFIG, installed_executable, REPO_ROOT
from support.processes import child_env, kill

pytestmark = [pytest.mark.system, pytest.mark.timeout(600)]

EXE = installed_executable('piezoworm')
#: s of the recorded circle (at the mm regime's speed)
CIRCLE_SECONDS = 5.0


def run(*args, timeout=120.0):
    return subprocess.run([str(EXE), *map(str, args)], env=child_env(), capture_output=True,
                          text=True, timeout=timeout)


def spawn(*args):
    return subprocess.Popen([str(EXE), *map(str, args)], env=child_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_recording(recorder, topics):
    """Read the recorder's '+ TOPIC (TYPE)' lines until it records every one of ``topics``."""
    pending = set(topics)
    while pending:
        line = recorder.stdout.readline()
        assert line, f'the recorder ended before recording {pending}'
        if line.strip().startswith('+ '):
            pending.discard(line.split()[1])


def one_error_line(proc, command):
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f'piezoworm {command}: error: '), proc.stderr
    assert 'Traceback' not in proc.stderr + proc.stdout
    return lines[0]


# ----------------------------------------------------------------------------- without nodes

@pytest.mark.parametrize('args, code, match', [
    (['move', '1xx', '0'], 2, "bad length '1xx'"),
    (['move', '1mm', '20 furlongs'], 2, 'unknown unit'),
    (['move', '1mm', '1mm', '--speed', 'fast'], 2, "bad speed 'fast'"),
    (['follow', 'no_such_profile.csv'], 1, 'no such file'),
    (['report', 'no_such_bag'], 1, 'no such bag'),
    (['up', '--config', 'no_such.yaml'], 1, 'no such config file'),
    (['move', '1mm'], 2, 'required'),
    (['record', REPO_ROOT / 'launch'], 1, 'exists already'),
])
def test_bad_input_is_one_line_and_a_non_zero_status(args, code, match):
    proc = run(*args)
    assert proc.returncode == code, (proc.stdout, proc.stderr)
    assert match in one_error_line(proc, args[0])


def test_up_with_a_parameter_the_axis_refuses_names_the_reason(tmp_path):
    config = tmp_path / 'bad.yaml'
    text = CONFIG.read_text()
    assert 'following_error_limit: 2.0e-05' in text
    config.write_text(text.replace('following_error_limit: 2.0e-05',
                                   'following_error_limit: -1.0', 1))  # x's section
    proc = run('up', '--config', config, '--log-dir', tmp_path / 'logs', timeout=180.0)
    assert proc.returncode == 1
    line = one_error_line(proc, 'up')
    assert 'node x (axis_node) not ready' in line
    assert 'following_error_limit' in line.split('not ready')[1], line  # the node's reason


def test_state_without_a_stage_fails_within_its_timeout():
    began = time.monotonic()
    proc = run('state', '--timeout', '1', '--stage', 'no_such_stage')
    assert proc.returncode == 1
    assert 'no state from /no_such_stage/state' in one_error_line(proc, 'state')
    assert time.monotonic() - began < 20.0  # 1 s timeout plus interpreter start (loaded CPU)


def test_report_of_a_folder_that_is_not_a_bag(tmp_path):
    proc = run('report', tmp_path)
    assert proc.returncode == 1
    assert 'not a readable bag' in one_error_line(proc, 'report')


# ----------------------------------------------------------------------------- with nodes

class StateCounter:
    """Header stamps of every /x/state, /y/state and /stage/state this process receives."""

    def __init__(self):
        self.lock = threading.Lock()
        self.stamps = {t: [] for t in ('/x/state', '/y/state', '/stage/state')}
        self.ros = RosOwner()
        try:
            self.node = self.ros.create_node('cli_test_counter')
            qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
            for topic, kind in (('/x/state', AxisState), ('/y/state', AxisState),
                                ('/stage/state', StageState)):
                self.node.create_subscription(kind, topic,
                                              lambda m, topic=topic: self._add(topic, m), qos)
            # the events executor, as the client's: the test process takes less of the
            # machine the nodes run on
            self.ros.spin(self.node, name='cli_test_counter')
        except BaseException:
            self.ros.close()   # what was made, destroyed in order
            raise

    def _add(self, topic, msg):
        with self.lock:
            self.stamps[topic].append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)

    def close(self):
        self.ros.close()


@pytest.fixture(scope='module')
def up(tmp_path_factory):
    """``piezoworm up`` as a process; at the end SIGINT must stop it (and its nodes) with 0."""
    logs = tmp_path_factory.mktemp('up_logs')
    proc = spawn('up', '--config', CONFIG, '--log-dir', logs)
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    deadline = time.monotonic() + 180.0
    while not any('ready after' in ln for ln in lines) and time.monotonic() < deadline:
        assert proc.poll() is None, f'piezoworm up exited {proc.returncode}: {proc.stderr.read()}'
        time.sleep(0.1)
    assert any('ready after' in ln for ln in lines), lines
    yield proc
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(30.0)
    finally:
        out, err = kill(proc)
    reader.join(5.0)
    assert proc.returncode == 0, (lines, err)
    assert any('nodes stopped' in ln for ln in lines), lines
    assert 'Traceback' not in err


def test_state_prints_a_line_per_axis_and_the_stage(up):
    # what is printed, not how soon: a new process' first state of each node came 0-2.8 s
    # after its client was made (14 runs here), and once more than the default 5 s
    # (DDS matching); the timeout itself is tested with a stage that does not exist
    proc = run('state', '--timeout', '30')
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert [ln.split()[0] for ln in lines] == ['x', 'y', 'stage'], proc.stdout
    assert all('HOLDING' in ln for ln in lines), proc.stdout


def test_state_watch_prints_until_interrupted(up):
    proc = spawn('state', '--watch')
    try:
        blocks = [proc.stdout.readline() for _ in range(8)]  # two blocks of 3 lines and a gap
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30.0)
    assert proc.returncode == 0, err
    assert [ln.split()[0] for ln in blocks if ln.strip()] == ['x', 'y', 'stage'] * 2, blocks


def test_move_with_units(up):
    proc = run('move', '100um', '-50 um', '--speed', '0.5mm/s', '--tolerance', '200nm')
    assert proc.returncode == 0, proc.stderr
    m = re.search(r'at \((\S+) (\S+), (\S+) (\S+)\)', proc.stdout)
    assert m, proc.stdout
    scale = {'mm': 1e-3, 'um': 1e-6, 'nm': 1e-9}
    x, y = float(m[1]) * scale[m[2]], float(m[3]) * scale[m[4]]
    assert (x, y) == pytest.approx((1e-4, -5e-5), abs=2e-7)


@pytest.mark.parametrize('fmt', ['csv', 'json'])
def test_follow_a_file(up, tmp_path, fmt):
    t = np.linspace(0.0, 1.0, 201)
    x = 1e-4 + 1e-5 * np.sin(np.pi * t) ** 2
    y = -5e-5 + 0.0 * t
    path = tmp_path / f'profile.{fmt}'
    if fmt == 'csv':
        rows = zip(t.tolist(), x.tolist(), y.tolist())
        path.write_text('t,x,y\n' + ''.join(f'{a},{b},{c}\n' for a, b, c in rows))
    else:
        path.write_text(json.dumps({'t': t.tolist(), 'x': x.tolist(), 'y': y.tolist()}))
    proc = run('follow', path)
    assert proc.returncode == 0, proc.stderr
    assert 'RMS' in proc.stdout and 'samples' in proc.stdout, proc.stdout


def test_a_refused_move_is_one_line(up):
    proc = run('move', '1', '0')  # 1 m: beyond the soft travel
    assert proc.returncode == 1
    assert 'travel' in one_error_line(proc, 'move')


def test_stop_and_home(up):
    proc = run('stop')
    assert proc.returncode == 0, proc.stderr
    proc = run('home', '--speed', '1mm/s')
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith('homed x index at'), proc.stdout


def test_recording_a_5_s_circle_holds_every_state_and_the_report_links_its_files(
        up, tmp_path):
    counter = StateCounter()
    bag = tmp_path / 'circle'
    recorder = spawn('record', bag)
    try:
        assert 'recording to' in recorder.stdout.readline()
        wait_recording(recorder, ['/x/state', '/y/state', '/stage/state', '/diagnostics'])
        time.sleep(0.5)  # the subscriptions match their publishers
        # the mm regime's speed (a 2 mm circle in 20 s) on a 0.5 mm circle in 5 s: the
        # recorder's load per second as long as the regime's, a quarter of the test's time
        t, cx, cy = regime_profile(0.5e-3, 1000.0, duration=CIRCLE_SECONDS)
        profile = tmp_path / 'circle.csv'
        # the circle from (100 um, -50 um), where test_move_with_units left the stage
        profile.write_text(''.join(f'{a},{1e-4 + b},{-5e-5 + c}\n'
                                   for a, b, c in zip(t.tolist(), cx.tolist(), cy.tolist())))
        follow = run('follow', profile, timeout=180.0)
        # the recording is checked either way; on a starved machine the stage may abort the
        # job (an axis loop paused): then that is the result the report must show
        if follow.returncode != 0:
            assert 'aborted' in one_error_line(follow, 'follow')
        result = 'succeeded' if follow.returncode == 0 else 'aborted'
        time.sleep(1.0)
        recorder.send_signal(signal.SIGTERM)
        out, err = recorder.communicate(timeout=60.0)
        assert recorder.returncode == 0, err
        assert 'wrote' in out and 'Traceback' not in err
    finally:
        counter.close()
        kill(recorder)

    in_bag = {topic: [] for topic in counter.stamps}
    topics = set()
    next_index, samples = {}, {'x': 0, 'y': 0}
    for topic, _, msg in read_bag(bag):
        topics.add(topic)
        if topic in in_bag:
            in_bag[topic].append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
        if topic.endswith('/samples'):
            # every control sample the axis published since the first one recorded: each
            # message continues the previous one, but for the samples the axis itself
            # reports lost (gap: its sample ring overran on a starved machine)
            a = msg.axis
            expected = next_index.get(a, msg.first_index - msg.gap) + msg.gap
            assert msg.first_index == expected, (a, msg.first_index, expected, msg.gap)
            next_index[a] = msg.first_index + len(msg.position)
            samples[a] += len(msg.position)
    assert {'/x/samples', '/y/samples', '/x/state', '/y/state', '/stage/state', '/diagnostics',
            '/x/trajectory', '/stage/follow_profile/_action/status'} <= topics
    if result == 'succeeded':   # an aborted job ran less; its samples are checked above
        assert min(samples.values()) >= CIRCLE_SECONDS * 10000, samples  # at 10 kHz, at least
    for topic, stamps in in_bag.items():
        lo, hi = (stamps[0], stamps[-1]) if stamps else (0, -1)
        seen = Counter(s for s in counter.stamps[topic] if lo <= s <= hi)
        # the job done: CIRCLE_SECONDS of states at their rates (the axes 100 Hz, the stage
        # 50 Hz), half of them at least.
        # Aborted, it may have run a second or two, the rest at the idle rate (10 Hz): then
        # only enough for the comparison below to mean something.
        least = (CIRCLE_SECONDS * (50 if topic != '/stage/state' else 25)
                 if result == 'succeeded' else 20)
        # how many this process received in the same span tells "not published" (both few)
        # from "not recorded" (the bag alone short)
        assert len(stamps) > least, (
            f'{topic}: {len(stamps)} in the bag over {(hi - lo) * 1e-9:.1f} s, '
            f'{sum(seen.values())} received by this process in that span')
        # the messages another subscriber received in the bag's span are in the bag (as
        # often: a starved axis loop publishes its last sample's stamp more than once).
        # Completeness is promised by the sample streams (checked above by their indices);
        # ~/state keeps 10 messages at its publisher (100 ms at 100 Hz), so a reader whose
        # DDS threads are starved longer than that loses one at the DDS level, whichever
        # reader it is (docs/reliability.md).
        missing = sum((seen - Counter(stamps)).values())
        assert missing <= sum(seen.values()) // 1000, f'{topic}: {missing} missing'

    proc = run('report', bag)
    assert proc.returncode == 0, proc.stderr
    index = tmp_path / 'circle_report' / 'index.html'
    assert str(index) in proc.stdout
    page = index.read_text()
    links = re.findall(r'(?:src|href)="([^"#]+)"', page)
    assert sum(ln.endswith('.png') for ln in links) >= 3, links
    for link in links:
        assert (index.parent / link).is_file(), link
    assert 'follow_profile' in page and result in page
    rows = (index.parent / 'jobs.csv').read_text().splitlines()[1:]
    assert [r.split(',')[1] for r in rows][-1:] == ['follow_profile'], rows
    assert rows[-1].split(',')[6] == result, rows


def test_a_recording_stopped_with_sigint_is_readable(up, tmp_path):
    bag = tmp_path / 'short'
    recorder = spawn('record', bag)
    try:
        assert 'recording to' in recorder.stdout.readline()
        wait_recording(recorder, ['/x/state', '/y/state', '/stage/state'])
        time.sleep(2.0)
    finally:
        recorder.send_signal(signal.SIGINT)
    out, err = recorder.communicate(timeout=60.0)
    assert recorder.returncode == 0, err
    counts = {}
    for topic, _, _ in read_bag(bag):
        counts[topic] = counts.get(topic, 0) + 1
    # 2 s of a stage at rest: x publishes at its idle_rate_hz (10 Hz in config/stage.yaml)
    assert counts.get('/x/state', 0) >= 0.5 * 2.0 * 10.0, counts
    for line in out.splitlines()[1:]:  # the counts printed are those in the bag
        parts = line.split()
        if len(parts) == 2 and parts[0].startswith('/'):
            assert counts.get(parts[0], 0) == int(parts[1]), (line, counts)
