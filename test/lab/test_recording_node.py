"""
BagRecorder and the report against publishers in this process, over the real middleware.

Known messages are published (an axis ``q`` and a stage ``s`` that exist only here), so the
bag's counts and contents can be compared exactly with what was published.
"""
import json
from pathlib import Path
import re
import time
import uuid

from action_msgs.msg import GoalStatus, GoalStatusArray
import numpy as np
from numpy.testing import assert_allclose
from piezoworm_interfaces.msg import AxisSamples, AxisState, StageState
from piezoworm_ros.lab.bag import read_bag, RecordingError
from piezoworm_ros.lab.recording import BagRecorder, wanted_topics
from piezoworm_ros.lab.report import write_report
from piezoworm_ros.ros.context import RosOwner
import pytest
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Header
from support.waiting import wait_until

pytestmark = [pytest.mark.node, pytest.mark.timeout(120)]

SAMPLE_RATE = 10000.0
PER_MESSAGE = 100


@pytest.fixture
def publisher_node():
    with RosOwner() as ros:
        yield ros.create_node('recording_test_publisher')


def wait_subscribed(recorder, topics, timeout=10.0):
    if not wait_until(lambda: all(t in recorder.counts for t in topics) and all(
            recorder.node.count_publishers(t) for t in topics), timeout, period=0.05):
        raise AssertionError(f'not subscribed to {topics}: {recorder.counts}')
    time.sleep(0.3)  # let the new subscriptions match their publishers


def stamp(t):
    from builtin_interfaces.msg import Time
    ns = int(round(t * 1e9))
    return Time(sec=ns // 10**9, nanosec=ns % 10**9)


def test_wanted_topics():
    assert wanted_topics(('q',), 's') == [
        '/q/samples', '/q/state', '/q/trajectory', '/s/state', '/diagnostics', '/s/profile',
        '/s/path', '/s/move_to/_action/status', '/s/move_to/_action/feedback',
        '/s/follow_profile/_action/status', '/s/follow_profile/_action/feedback',
        '/s/home/_action/status', '/s/home/_action/feedback']


def test_action_feedback_is_recorded_with_its_definition(publisher_node, tmp_path):
    from piezoworm_interfaces.action import FollowProfile
    message = FollowProfile.Impl.FeedbackMessage
    pub = publisher_node.create_publisher(message, '/s/follow_profile/_action/feedback', 10)
    goal = np.frombuffer(uuid.uuid4().bytes, dtype=np.uint8)
    bag = tmp_path / 'feedback'
    recorder = BagRecorder(bag, axes=(), stage='s')
    try:
        wait_subscribed(recorder, ['/s/follow_profile/_action/feedback'])
        for k in range(20):
            msg = message()
            msg.goal_id.uuid = goal
            msg.feedback.progress = k / 19
            msg.feedback.tracking_error = 1e-9 * k
            pub.publish(msg)
            time.sleep(0.005)
        deadline = time.monotonic() + 10.0
        while recorder.counts.get('/s/follow_profile/_action/feedback', 0) < 20 \
                and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        recorder.close()
    got = [m for _, _, m in read_bag(bag, topics=['/s/follow_profile/_action/feedback'])]
    assert [m.feedback.progress for m in got] == [k / 19 for k in range(20)]
    assert bytes(got[0].goal_id.uuid) == goal.tobytes()
    assert_allclose([m.feedback.tracking_error for m in got], 1e-9 * np.arange(20))
    from ament_index_python.packages import get_package_share_directory
    share = Path(get_package_share_directory('piezoworm_interfaces')) / 'action'
    hashes = json.loads((share / 'FollowProfile.json').read_text())['type_hashes']
    own = next(h['hash_string'] for h in hashes
               if h['type_name'] == 'piezoworm_interfaces/action/FollowProfile_FeedbackMessage')
    assert own in (bag / 'metadata.yaml').read_text()


def test_every_published_message_is_in_the_bag(publisher_node, tmp_path):
    reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    state_pub = publisher_node.create_publisher(AxisState, '/q/state', reliable)
    bag = tmp_path / 'bag'
    recorder = BagRecorder(bag, axes=('q',), stage='s')
    try:
        wait_subscribed(recorder, ['/q/state'])
        # a topic that appears after the recording started is recorded from then on
        samples_pub = publisher_node.create_publisher(AxisSamples, '/q/samples', reliable)
        wait_subscribed(recorder, ['/q/samples'])
        for i in range(2000):
            state_pub.publish(AxisState(axis='q', position=float(i)))
            if i % 10 == 0:
                k = i // 10
                samples_pub.publish(AxisSamples(
                    axis='q', first_index=k * PER_MESSAGE, sample_period=1.0 / SAMPLE_RATE,
                    position=[float(k * PER_MESSAGE + j) for j in range(PER_MESSAGE)]))
            time.sleep(0.001)  # 1 kHz, faster than any stream of the nodes
        deadline = time.monotonic() + 20.0
        while recorder.counts.get('/q/state', 0) < 2000 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        counts = recorder.close()
    # (other topics, such as /diagnostics, come from whatever else runs on this domain)
    assert {t: counts.get(t) for t in ('/q/state', '/q/samples')} == {
        '/q/state': 2000, '/q/samples': 200}
    assert recorder.close() == counts  # idempotent
    positions, indices = [], []
    for topic, t_ns, msg in read_bag(bag, topics=['/q/state', '/q/samples']):
        assert t_ns > 0
        if topic == '/q/state':
            positions.append(msg.position)
        else:
            indices.append(msg.first_index)
            assert_allclose(msg.position, msg.first_index + np.arange(PER_MESSAGE))
    assert positions == [float(i) for i in range(2000)]
    assert indices == [k * PER_MESSAGE for k in range(200)]
    meta = (bag / 'metadata.yaml').read_text()
    assert 'storage_identifier: mcap' in meta and 'piezoworm_interfaces/msg/AxisSamples' in meta
    # the type hashes are rosidl's own (what ros2 bag play checks against the running types)
    from ament_index_python.packages import get_package_share_directory
    share = Path(get_package_share_directory('piezoworm_interfaces')) / 'msg'
    for name in ('AxisState', 'AxisSamples'):
        hashes = json.loads((share / f'{name}.json').read_text())['type_hashes']
        own = next(h['hash_string'] for h in hashes if h['type_name'].endswith(f'/{name}'))
        assert own in meta, name


def test_an_existing_bag_is_not_overwritten_and_a_folder_is_not_a_bag(tmp_path):
    (tmp_path / 'taken').mkdir()
    with pytest.raises(RecordingError, match='exists'):
        BagRecorder(tmp_path / 'taken')
    with pytest.raises(RecordingError, match='not a readable bag'):
        list(read_bag(tmp_path / 'taken'))


def test_report_of_a_recorded_job_links_files_that_exist(publisher_node, tmp_path):
    """
    Report a synthetic job: one goal, 1 s of samples, two clamp switches.

    The goal is executing, then succeeded, on the status stream; both axes' sample streams
    follow a 1 s line, with two clamp switches on q; the stage's state shows a profile.
    """
    reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    samples = {a: publisher_node.create_publisher(AxisSamples, f'/{a}/samples', reliable)
               for a in ('q', 'r')}
    stage_pub = publisher_node.create_publisher(StageState, '/s/state', reliable)
    status_pub = publisher_node.create_publisher(
        GoalStatusArray, '/s/follow_profile/_action/status', latched)
    bag = tmp_path / 'job'
    recorder = BagRecorder(bag, axes=('q', 'r'), stage='s')
    t0 = 1000.0
    goal = GoalStatus()
    goal.goal_info.goal_id.uuid = np.frombuffer(uuid.uuid4().bytes, dtype=np.uint8)
    goal.goal_info.stamp = stamp(t0)
    try:
        wait_subscribed(recorder, ['/q/samples', '/r/samples', '/s/state',
                                   '/s/follow_profile/_action/status'])
        goal.status = GoalStatus.STATUS_EXECUTING
        status_pub.publish(GoalStatusArray(status_list=[goal]))
        n = int(SAMPLE_RATE)  # 1 s
        t = np.arange(n) / SAMPLE_RATE
        line = 1e-5 * t
        err = {'q': 2e-9 * np.sin(40 * t), 'r': 1e-9 * np.cos(40 * t)}
        clamp = np.ones(n, dtype=np.uint8)
        clamp[3000:6000] = 0  # two switches on q: NU -> NC -> NU
        for k in range(0, n, PER_MESSAGE):
            sl = slice(k, k + PER_MESSAGE)
            for a in ('q', 'r'):
                samples[a].publish(AxisSamples(
                    axis=a, first_sample_time=stamp(t0 + t[k]), sample_period=1 / SAMPLE_RATE,
                    first_index=k, setpoint=line[sl].tolist(),
                    position=(line[sl] - err[a][sl]).tolist(), error=err[a][sl].tolist(),
                    extender_signal=[5.0] * PER_MESSAGE, clamp_signal=[10.0] * PER_MESSAGE,
                    engaged_clamp=(clamp[sl] if a == 'q' else np.ones(PER_MESSAGE,
                                                                      np.uint8)).tolist()))
            stage_pub.publish(StageState(header=Header(stamp=stamp(t0 + t[k])),
                                         mode=StageState.MODE_PROFILE))
        stage_pub.publish(StageState(header=Header(stamp=stamp(t0 + 1.0)),
                                     mode=StageState.MODE_HOLDING))
        goal.status = GoalStatus.STATUS_SUCCEEDED
        status_pub.publish(GoalStatusArray(status_list=[goal]))
        deadline = time.monotonic() + 20.0
        while recorder.counts.get('/s/state', 0) < 101 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)
    finally:
        recorder.close()

    index = write_report(bag, tmp_path / 'report', axes=('q', 'r'), stage='s')
    page = index.read_text()
    links = re.findall(r'(?:src|href)="([^"#]+)"', page)
    assert sorted(ln for ln in links if ln.endswith('.png')) == [
        'job_001_axes.png', 'job_001_error.png', 'job_001_xy.png']
    for link in links:
        assert (index.parent / link).is_file(), link
    rows = (index.parent / 'jobs.csv').read_text().splitlines()
    assert rows[0] == 'job,kind,duration_s,rms_m,max_m,switches,result,stage_rms_m'
    assert len(rows) == 2
    job, kind, duration, rms, mx, switches, result, stage_rms = rows[1].split(',')
    assert float(stage_rms) == 0.0  # as published
    assert (job, kind, switches, result) == ('1', 'follow_profile', '2/0', 'succeeded')
    assert float(duration) == pytest.approx(1.0, abs=0.01)
    expected = np.sqrt(np.mean(err['q'] ** 2 + err['r'] ** 2))
    assert float(rms) == pytest.approx(expected, rel=0.01)
    assert float(mx) <= np.sqrt(5) * 1e-9 * 1.0001
