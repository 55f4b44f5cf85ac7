"""
The hostile-user survey's inputs against the stage node, in this process, over the middleware.

Each is refused with the reason (``record.last_refusal``, what ``~/refusals`` carries) and
the node answers on; a message over the size bound is refused at once; a path of the
largest size taken plans off the executor, while ``~/state`` keeps its rate. No axis nodes
run: every check here comes before the one that asks for them.
"""
import math
import threading
import time

from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
from piezoworm_interfaces.action import FollowProfile, Home, MoveStage
from piezoworm_interfaces.msg import StageState
from piezoworm_ros.core.stage.admission import MAX_PATH_POSES, MAX_PROFILE_POINTS
from piezoworm_ros.nodes.stage_node import StageNode
from piezoworm_ros.ros.context import RosOwner
from piezoworm_ros.ros.stamps import to_duration, to_time
import pytest
from support.ros import action_client
from support.waiting import wait_for, wait_future
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

pytestmark = pytest.mark.node

WAIT = 10.0               # s, bound on every wait
REFUSED_WITHIN = 1.0      # s from the publish of a message over the bound to its refusal
STATE_GAP = 0.1           # s, the largest gap of ~/state (50 Hz) while a path plans
TINY = [1e-300, 1e-200, 5e-324]
NAME = 'stage_bad'


@pytest.fixture(scope='module')
def ros():
    """Start the stage node and a client node, each spun by an executor of its own."""
    states, lock = [], threading.Lock()

    def keep(msg):
        with lock:
            states.append(msg)
    with RosOwner() as owner:   # everything destroyed in order, a failed setup too
        node = owner.own(StageNode(NAME, context=owner.context))
        try:
            client = owner.create_node('stage_bad_client')
            owner.spin(node, events=False)
            owner.spin(client, events=False)
            client.create_subscription(StageState, f'/{NAME}/state', keep, 100)
            pubs = {'path': client.create_publisher(Path, f'/{NAME}/path', 10),
                    'profile': client.create_publisher(JointTrajectory, f'/{NAME}/profile',
                                                       10)}
            wait_for(lambda: all(p.get_subscription_count() for p in pubs.values()), 'matched',
                     WAIT)
            yield node, client, pubs, (states, lock)
        finally:
            node.close()


def refused_goal(ros, action, leaf, goal, reason):
    """Send ``goal``; assert it is rejected with ``reason`` in the stage's refusal."""
    node, client, _, _ = ros
    ac = action_client(client, action, f'/{NAME}/{leaf}', WAIT)
    before = node.record.refused
    handle = wait_future(ac.send_goal_async(goal))
    assert not handle.accepted
    assert node.record.refused == before + 1
    assert reason in node.record.last_refusal, node.record.last_refusal


def refused_message(ros, topic, msg, reason, within=WAIT):
    """Publish ``msg``; the refusal naming ``reason`` within ``within`` s; the time it took."""
    node, _, pubs, _ = ros
    before = node.record.refused
    pubs[topic].publish(msg)
    sent = time.monotonic()
    wait_for(lambda: node.record.refused > before, f'refusal of the {topic}', WAIT)
    took = time.monotonic() - sent
    assert reason in node.record.last_refusal, node.record.last_refusal
    assert took <= within, took
    return took


def profile(n=3, duration=1.0):
    msg = JointTrajectory(joint_names=['x', 'y'])
    msg.points = [JointTrajectoryPoint(positions=[0.0, 0.0],
                                       time_from_start=to_duration(duration * k / (n - 1)))
                  for k in range(n)]
    return msg


@pytest.mark.parametrize('v', TINY)
def test_a_tiny_move_velocity_is_refused_with_the_bound(ros, v):
    refused_goal(ros, MoveStage, 'move_to', MoveStage.Goal(x=1e-6, y=0.0, max_velocity=v),
                 f'max_velocity must be 0 (default) or finite and >= 1e-09 m/s, got {v!r}')


@pytest.mark.parametrize('v', TINY + [math.nan, -1e-3])
def test_a_tiny_homing_velocity_is_refused_with_the_bound(ros, v):
    refused_goal(ros, Home, 'home', Home.Goal(max_velocity=v),
                 "max_velocity must be 0 (the axes' homing_velocity) or finite and >= 1e-09")


@pytest.mark.parametrize('ahead', [86400.0, None])
def test_a_profile_stamped_too_far_ahead_is_refused(ros, ahead):
    msg = profile()
    msg.header.stamp = to_time(time.time() + ahead) if ahead else to_time(2.0 ** 31 - 1)
    refused_goal(ros, FollowProfile, 'follow_profile', FollowProfile.Goal(profile=msg),
                 's ahead, more than max_start_delay 60 s')


def malformed(case):
    msg = profile()
    points = msg.points
    if case == 'one velocity':
        for p in points:
            p.velocities = [0.0]
    elif case == 'three velocities':
        for p in points:
            p.velocities = [0.0] * 3
    elif case == 'velocities on half':
        points[0].velocities = [0.0, 0.0]
    elif case == 'nan acceleration':
        for p in points:
            p.accelerations = [0.0, math.nan]
    elif case == 'nan effort':
        for p in points:
            p.effort = [math.nan, 0.0]
    elif case == 'time_from_start nanosec':
        points[1].time_from_start.sec, points[1].time_from_start.nanosec = 0, 1_500_000_000
    elif case == 'header nanosec':
        msg.header.stamp.sec, msg.header.stamp.nanosec = int(time.time()), 1_000_000_000
    return msg


MALFORMED = [
    ('one velocity', 'point 0 has 1 velocities for 2 joints'),
    ('three velocities', 'point 0 has 3 velocities for 2 joints'),
    ('velocities on half', 'point 1 lacks velocities'),
    ('nan acceleration', 'point 0: accelerations[1] must be finite, got nan'),
    ('nan effort', 'point 0: effort[0] must be finite, got nan'),
    ('time_from_start nanosec', 'point 1: time_from_start.nanosec must be in [0, 1e9)'),
    ('header nanosec', 'header.stamp.nanosec must be in [0, 1e9), got 1000000000'),
]


@pytest.mark.parametrize('case, reason', MALFORMED)
def test_malformed_optional_fields_of_a_goal_are_refused_with_the_field_named(
        ros, case, reason):
    refused_goal(ros, FollowProfile, 'follow_profile', FollowProfile.Goal(
        profile=malformed(case)), reason)


@pytest.mark.parametrize('case, reason', MALFORMED)
def test_malformed_optional_fields_on_the_topic_are_refused_with_the_field_named(
        ros, case, reason):
    refused_message(ros, 'profile', malformed(case), reason)


def zigzag_path(n):
    """Build a path of ``n`` poses, 1 nm apart in a zigzag."""
    msg = Path()
    msg.poses = [PoseStamped() for _ in range(n)]
    for k, pose in enumerate(msg.poses):
        pose.pose.position.x = 1e-9 * (k % 2)
        pose.pose.position.y = 1e-9 * k
    return msg


def test_a_path_over_the_bound_is_refused_at_once(ros):
    refused_message(ros, 'path', zigzag_path(100_000),
                    f'the path has 100000 poses, more than {MAX_PATH_POSES}', REFUSED_WITHIN)


def test_a_profile_over_the_bound_is_refused_at_once(ros):
    msg = profile()
    n = 2 * MAX_PROFILE_POINTS
    msg.points = [JointTrajectoryPoint(positions=[0.0, 0.0]) for _ in range(n)]
    refused_message(ros, 'profile', msg,
                    f'the profile has {n} points, more than {MAX_PROFILE_POINTS}',
                    REFUSED_WITHIN)


@pytest.mark.timing
def test_a_path_of_the_bound_plans_while_the_state_stream_goes_on(ros):
    node, _, pubs, (states, lock) = ros
    msg = zigzag_path(MAX_PATH_POSES)
    with lock:
        first = len(states)
    before = node.record.refused
    started = time.time()
    pubs['path'].publish(msg)
    # planned whole, then refused for the missing axes: the plan ran to its end
    wait_for(lambda: node.record.refused > before, 'the path planned', 60.0)
    ended = time.time()
    assert 'no state received on /x/state' in node.record.last_refusal, \
        node.record.last_refusal
    with lock:
        stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in states[first:]]
    window = [t for t in stamps if started <= t <= ended]
    gaps = [b - a for a, b in zip([started] + window, window + [ended])]
    assert ended - started > 3 * STATE_GAP, 'the plan was too short to tell anything'
    worst = max(range(len(gaps)), key=gaps.__getitem__)
    gap_at = ([started] + window)[worst] - started
    assert max(gaps) <= STATE_GAP, (max(gaps), 'at', gap_at, 'of', ended - started)
