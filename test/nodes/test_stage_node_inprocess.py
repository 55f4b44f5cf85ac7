"""
The stage node in this process (its own single-threaded executor), bounded waits.

No axis nodes run here: what is tested needs none (parameter refusal, refusal of bad goals
and messages with their reasons, the state topic saying the axes are missing).
"""
import math
import time

from geometry_msgs.msg import PoseStamped
from hypothesis import given, settings
from hypothesis import strategies as st
from nav_msgs.msg import Path
import numpy as np
from piezoworm_interfaces.action import FollowProfile, MoveStage
from piezoworm_interfaces.msg import StageState
from piezoworm_ros.core.errors import ParameterError
from piezoworm_ros.nodes.stage_axes import AxisLink, OFFSET_WINDOW
from piezoworm_ros.nodes.stage_node import StageNode
from piezoworm_ros.ros.context import RosOwner
from piezoworm_ros.ros.stamps import to_duration, to_time
import pytest
from rclpy.exceptions import InvalidParameterValueException
from rclpy.parameter import Parameter
from support.ros import action_client
from support.waiting import wait_future
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

pytestmark = pytest.mark.node

WAIT = 10.0  # s, bound on every wait


@pytest.fixture(scope='module')
def ros():
    """
    Start the stage node and a client node, each spun by an executor of its own.

    Tests leave the publishers and subscriptions they create on the client to the teardown:
    rclpy's executor thread can die (InvalidHandle, ros2/rclpy#1142) when one is destroyed
    while it builds its wait set.
    """
    with RosOwner() as ros:   # everything destroyed in order, a failed setup too
        node = ros.own(StageNode('stage_inproc', context=ros.context))
        try:
            client = ros.create_node('stage_inproc_client')
            ros.spin(node, events=False)
            ros.spin(client, events=False)
            yield node, client
        finally:
            node.close()


def send_goal(client, action, name, goal):
    """Send a goal; return its handle (accepted or not)."""
    return wait_future(action_client(client, action, name, WAIT).send_goal_async(goal))


def trajectory(names, points):
    msg = JointTrajectory(joint_names=list(names))
    for t, pos in points:
        msg.points.append(JointTrajectoryPoint(positions=list(pos),
                                               time_from_start=to_duration(t)))
    return msg


@pytest.mark.parametrize('name, value, reason', [
    ('lookahead', 0.06, 'at least twice chunk_period'),
    ('chunk_period', math.nan, 'chunk_period'),
    ('state_rate_hz', 0.0, 'state_rate_hz'),
    ('x.travel_min', 0.03, 'must be below x.travel_max'),
    ('y.max_velocity', -1.0, 'y.max_velocity'),
    ('point_period', 0.09, 'must not exceed chunk_period'),
    ('lone_axis_timeout', 0.5, 'must not exceed axis_timeout'),
    ('axis_timeout', 0.2, 'must not exceed axis_timeout'),
])
def test_bad_parameters_are_refused_with_a_reason(ros, name, value, reason):
    node, _ = ros
    before = node.get_parameter(name).value
    result = node.set_parameters([Parameter(name, value=value)])[0]
    assert not result.successful
    assert reason in result.reason
    assert node.get_parameter(name).value == before


def test_wrong_type_and_read_only_axes_are_refused(ros):
    node, _ = ros
    assert not node.set_parameters([Parameter('path_speed', value='fast')])[0].successful
    assert not node.set_parameters([Parameter('axes', value=['a', 'b'])])[0].successful
    assert node.axes == ['x', 'y']


def test_good_parameter_is_taken(ros):
    node, _ = ros
    assert node.set_parameters([Parameter('path_speed', value=2e-4)])[0].successful
    assert node.get_parameter('path_speed').value == 2e-4
    assert node.set_parameters([Parameter('state_rate_hz', value=40.0)])[0].successful


@pytest.mark.parametrize('overrides, reason', [
    # consistent only together: each against the other's default would be refused
    ({'chunk_period': 0.3, 'lookahead': 0.8}, ''),
    ({'x.travel_min': 0.03, 'x.travel_max': 0.04}, ''),
    ({'axis_timeout': 0.2, 'lone_axis_timeout': 0.1}, ''),
    ({'lookahead': 0.06}, 'at least twice chunk_period'),
    ({'x.travel_max': -0.03}, 'must be below x.travel_max'),
    ({'path_speed': math.nan}, 'out of range'),   # the descriptor's range, as declared
])
def test_startup_parameters_are_checked_as_a_whole(overrides, reason):
    with RosOwner() as ros:
        params = [Parameter(n, value=v) for n, v in overrides.items()]
        if reason:
            with pytest.raises((ParameterError, InvalidParameterValueException), match=reason):
                StageNode('stage_startup', context=ros.context, parameter_overrides=params)
            return
        node = ros.own(StageNode('stage_startup', context=ros.context,
                                 parameter_overrides=params))
        assert {n: node.get_parameter(n).value for n in overrides} == overrides


GOOD = [(0.0, (0.0, 0.0)), (0.5, (1e-6, 1e-6)), (1.0, (0.0, 0.0))]


@pytest.mark.parametrize('names, points, reason', [
    (['x', 'z'], GOOD, "joint_names ['x', 'z'] must name the axes"),
    (['x', 'x'], GOOD, 'once each'),
    (['x', 'y'], GOOD[:1], 'at least 2 points'),
    (['x', 'y'], [(0.0, (0.0, 0.0)), (0.5, (math.nan, 0.0))], 'must be finite'),
    (['x', 'y'], [(0.0, (0.0, 0.0)), (0.5, (1e-6, 0.0)), (0.5, (0.0, 0.0))],
     'strictly increasing'),
    (['x', 'y'], [(0.0, (0.0, 0.0)), (1.0, (0.0, 0.03))], 'outside travel'),
    (['x', 'y'], [(0.0, (0.0, 0.0)), (0.01, (1e-3, 0.0))], 'exceeding max_velocity'),
    (['x', 'y'], [(0.0, (0.0,)), (1.0, (0.0, 0.0))], 'point 0 has 1 positions for 2 joints'),
])
def test_bad_profile_goal_is_rejected_with_the_reason(ros, names, points, reason):
    node, client = ros
    goal = FollowProfile.Goal(profile=trajectory(names, points))
    handle = send_goal(client, FollowProfile, '/stage_inproc/follow_profile', goal)
    assert not handle.accepted
    assert node.record.last_refusal.startswith('follow_profile goal: ')
    assert reason in node.record.last_refusal


@pytest.mark.parametrize('goal, reason', [
    (MoveStage.Goal(x=math.nan, y=0.0), 'target x must be finite'),
    (MoveStage.Goal(x=0.0, y=0.03), 'target y = 0.03 m is outside travel'),
    (MoveStage.Goal(x=0.0, y=0.0, max_velocity=-1.0), 'max_velocity must be'),
    (MoveStage.Goal(x=0.0, y=0.0, tolerance=-1e-9), 'tolerance must be'),
    (MoveStage.Goal(x=0.0, y=0.0, max_velocity=1e-300), 'max_velocity must be 0 (default)'),
    (MoveStage.Goal(x=0.0, y=0.0, max_velocity=math.inf), 'max_velocity must be'),
])
def test_bad_move_goal_is_rejected_with_the_reason(ros, goal, reason):
    node, client = ros
    handle = send_goal(client, MoveStage, '/stage_inproc/move_to', goal)
    assert not handle.accepted
    assert reason in node.record.last_refusal


def test_good_goal_without_axes_is_rejected_saying_which_axis_is_missing(ros):
    node, client = ros
    handle = send_goal(client, MoveStage, '/stage_inproc/move_to', MoveStage.Goal(x=1e-6, y=0.0))
    assert not handle.accepted
    assert 'axis x: no state received on /x/state' in node.record.last_refusal


def test_bad_topic_messages_are_counted_and_state_shows_missing_axes(ros):
    node, client = ros
    states = []
    client.create_subscription(StageState, '/stage_inproc/state', states.append, 10)
    prof_pub = client.create_publisher(JointTrajectory, '/stage_inproc/profile', 10)
    path_pub = client.create_publisher(Path, '/stage_inproc/path', 10)
    before = node.record.refused
    deadline = time.monotonic() + WAIT
    while (prof_pub.get_subscription_count() == 0 or path_pub.get_subscription_count() == 0) \
            and time.monotonic() < deadline:
        time.sleep(0.01)
    prof_pub.publish(trajectory(['x'], GOOD))
    path = Path()
    path.poses = [PoseStamped()]
    path_pub.publish(path)
    while node.record.refused < before + 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert node.record.refused == before + 2
    assert 'at least 2 poses' in node.record.last_refusal
    while not states and time.monotonic() < deadline:
        time.sleep(0.01)
    assert states and states[-1].mode == StageState.MODE_IDLE


def test_profile_joints_in_any_order_and_path_conversion():
    from piezoworm_ros.core.planning.planner import MoveLimits
    from piezoworm_ros.nodes.stage_node import profile_from_path, profile_from_trajectory
    lim = [MoveLimits(1e-3, 1e-2, 1.0)] * 2
    travel = [(-0.025, 0.025)] * 2
    msg = trajectory(['y', 'x'], [(0.0, (1e-6, 2e-6)), (1.0, (3e-6, 4e-6))])
    prof = profile_from_trajectory(msg, ['x', 'y'], lim, travel)
    assert prof.positions.tolist() == [[2e-6, 1e-6], [4e-6, 3e-6]]
    path = Path()
    for x, y in ((0.0, 0.0), (1e-5, 0.0), (1e-5, 1e-5)):
        pose = PoseStamped()
        pose.pose.position.x, pose.pose.position.y = x, y
        path.poses.append(pose)
    prof = profile_from_path(path, ['x', 'y'], 1e-4, lim, travel, 1e-3)
    assert prof.positions[-1].tolist() == [1e-5, 1e-5]
    assert prof.duration >= 2e-5 / 1e-4  # never faster than the path speed


def test_stream_stamps_are_exact_to_the_nanosecond_near_1_8e9_s():
    """
    A stamp is its time to the nanosecond.

    t * 1e9 as one float near 1.8e18 rounds to 256 ns: chunk joins then carry up to
    2.6e-4 of a 1 ms spacing, enough to refuse a chunk planned at max_velocity.
    """
    for t in 1_797_280_728.0 + np.random.default_rng(0).uniform(0.0, 100.0, 500):
        st = to_time(float(t))
        whole = math.floor(t)
        error = (st.sec - whole) + (st.nanosec * 1e-9 - (t - whole))   # exact difference
        assert abs(error) <= 0.5e-9 + 1e-15 and 0 <= st.nanosec < 10**9, (t, st)


@pytest.mark.parametrize('x, reason', [
    (1e6, 'pose 1: x = 1000000.0 m is not within travel'),
    (1.0, 'pose 1: x = 1.0 m is not within travel'),
    (math.nan, 'pose 1: x = nan m'),
])
def test_path_beyond_travel_is_refused_before_any_point_is_built(x, reason):
    from piezoworm_ros.core.planning.planner import MoveLimits, PlanningError
    from piezoworm_ros.nodes.stage_node import profile_from_path
    path = Path()
    for px in (0.0, x):
        pose = PoseStamped()
        pose.pose.position.x = px
        path.poses.append(pose)
    t0 = time.process_time()
    with pytest.raises(PlanningError, match=reason.replace('(', r'\(')):
        profile_from_path(path, ['x', 'y'], 1e-4, [MoveLimits(1e-3, 1e-2, 1.0)] * 2,
                          [(-0.025, 0.025)] * 2, 1e-3)
    assert time.process_time() - t0 < 0.5    # nothing built: far from a second of CPU


def test_a_path_message_at_1e6_m_is_refused_and_the_node_lives_on(ros):
    node, client = ros
    pub = client.create_publisher(Path, '/stage_inproc/path', 10)
    deadline = time.monotonic() + WAIT
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    before = node.record.refused
    path = Path()
    for px in (0.0, 1e6):
        pose = PoseStamped()
        pose.pose.position.x = px
        path.poses.append(pose)
    pub.publish(path)
    while node.record.refused == before and time.monotonic() < deadline:
        time.sleep(0.01)
    assert 'not within travel' in node.record.last_refusal
    handle = send_goal(client, MoveStage, '/stage_inproc/move_to',
                       MoveStage.Goal(x=math.nan, y=0.0))
    assert not handle.accepted       # still answering


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 0.5), st.floats(-0.1, 0.1)), min_size=1,
                max_size=300), st.integers(0, 299))
def test_the_clock_offset_is_the_least_age_of_the_last_window(steps, query_every):
    """The sliding minimum equals the minimum over the receipts of the last OFFSET_WINDOW."""
    link, now, seen = AxisLink('x'), 100.0, []
    for k, (dt, age) in enumerate(steps):
        now += dt
        link.note_receipt(now, age)
        seen.append((now, age))
        if query_every and k % query_every == 0 or k == len(steps) - 1:
            recent = [a for rx, a in seen if rx >= now - OFFSET_WINDOW]
            expected = min(recent) if recent else math.nan
            got = link.clock_offset(now)
            assert got == expected or (math.isnan(got) and math.isnan(expected))
