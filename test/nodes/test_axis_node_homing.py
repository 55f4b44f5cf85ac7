"""The axis node's ~/home action and the require_homing refusals, on sim, over the middleware."""
import math
import time

from builtin_interfaces.msg import Duration
from piezoworm_interfaces.action import Home, MoveAxis
from piezoworm_interfaces.msg import AxisState
from piezoworm_ros.nodes.axis_node import AxisNode
from piezoworm_ros.ros.context import RosOwner
import pytest
from rclpy.action import ActionClient
from rclpy.executors import MultiThreadedExecutor
from std_msgs.msg import Float64
from std_srvs.srv import Trigger
from support.waiting import wait_for
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

pytestmark = pytest.mark.node

AXIS = 'home_x'
NOT_HOMED = f'axis {AXIS} is not homed: call ~/home first (require_homing)'


@pytest.fixture(scope='module')
def running():
    with RosOwner() as ros:   # everything destroyed in order, a failed setup too
        node = ros.own(AxisNode(context=ros.context, cli_args=[
            '--ros-args', '-r', f'__node:={AXIS}', '-p', 'require_homing:=true',
            '-p', 'sim.index_position:=0.2e-3', '-p', 'homing_velocity:=2.5e-4',
            '-p', 'homing_range:=0.5e-3', '-p', 'home_offset:=1e-5']))
        node.start()
        peer = ros.create_node('home_peer')
        ros.spin(node, peer, executor=MultiThreadedExecutor(num_threads=4, context=ros.context))
        states = []
        peer.create_subscription(AxisState, f'/{AXIS}/state', states.append, 10)
        home = ActionClient(peer, Home, f'/{AXIS}/home')
        move = ActionClient(peer, MoveAxis, f'/{AXIS}/move_to')
        assert home.wait_for_server(timeout_sec=10.0) and move.wait_for_server(timeout_sec=10.0)
        yield node, peer, home, move, states


def run_goal(client, goal, feedback=None, timeout=20.0):
    """Send a goal; (accepted, result) once it ended."""
    sent = client.send_goal_async(goal, feedback_callback=feedback)
    wait_for(sent.done, 'goal response', timeout)
    handle = sent.result()
    if not handle.accepted:
        return False, None
    result = handle.get_result_async()
    wait_for(result.done, 'goal result', timeout)
    return True, result.result().result


def call(peer, name):
    cli = peer.create_client(Trigger, name)
    assert cli.wait_for_service(timeout_sec=5.0)
    future = cli.call_async(Trigger.Request())
    wait_for(future.done, 'service answer', 5.0)
    peer.destroy_client(cli)
    return future.result()


def test_not_homed_refuses_absolute_motion_but_allows_stop(running):
    node, peer, _, move, states = running
    wait_for(lambda: states and states[-1].mode == AxisState.MODE_HOLDING, 'holding')
    assert states[-1].homed is False
    accepted, result = run_goal(move, MoveAxis.Goal(target=1e-4))
    assert accepted and not result.success
    assert result.message == f'refused: {NOT_HOMED}'
    pub = peer.create_publisher(Float64, f'/{AXIS}/setpoint', 10)
    traj = peer.create_publisher(JointTrajectory, f'/{AXIS}/trajectory', 10)
    wait_for(lambda: pub.get_subscription_count() and traj.get_subscription_count(),
             'the node subscribed')
    before = dict(node._refused)
    pub.publish(Float64(data=1e-4))
    wait_for(lambda: node._refused['setpoint'] == before['setpoint'] + 1, 'setpoint refused')
    assert NOT_HOMED in node._last_refusal
    msg = JointTrajectory(joint_names=[AXIS], points=[
        JointTrajectoryPoint(positions=[0.0], time_from_start=Duration(nanosec=10_000_000)),
        JointTrajectoryPoint(positions=[1e-6], time_from_start=Duration(nanosec=20_000_000))])
    traj.publish(msg)
    wait_for(lambda: node._refused['trajectory'] == before['trajectory'] + 1,
             'trajectory refused')
    assert NOT_HOMED in node._last_refusal
    assert call(peer, f'/{AXIS}/stop').success
    assert abs(node.loop.snapshot().position) < 1e-7      # nothing moved


@pytest.mark.parametrize('goal, words', [
    (Home.Goal(direction=2), 'direction: must be +1, -1 or 0'),
    (Home.Goal(max_velocity=math.nan), 'max_velocity must be 0 (homing_velocity) or finite'),
    (Home.Goal(max_velocity=1e-300), 'max_velocity must be 0 (homing_velocity) or finite and '
                                     '>= 1e-09 m/s'),
    (Home.Goal(max_velocity=0.5), 'exceeds the axis limit'),
])
def test_invalid_home_goals_are_refused_with_the_reason(running, goal, words):
    _, _, home, _, _ = running
    accepted, result = run_goal(home, goal)
    assert accepted and not result.success
    assert result.message.startswith('refused: ') and words in result.message


def test_home_finds_the_index_then_absolute_moves_work(running):
    node, _, home, move, states = running
    feedback = []
    accepted, result = run_goal(home, Home.Goal(direction=0, max_velocity=0.0),
                                feedback=lambda fb: feedback.append(fb.feedback.position))
    assert accepted and result.success, result.message
    assert abs(result.index_position - 0.2e-3) < 1e-12
    assert 'homed: index mark at 0.200000 mm' in result.message
    # it moved towards the mark (+), never back. How far the feedback got is not asserted:
    # it is sampled by the goal's thread, and on a loaded CI run the last one received before
    # the result was at 98.65 um (the search latched at 0.2 mm)
    assert len(feedback) >= 2 and feedback[-1] > feedback[0], feedback
    assert all(b >= a - 1e-9 for a, b in zip(feedback, feedback[1:])), feedback
    wait_for(lambda: states[-1].homed, 'homed state')
    # zero = index + home_offset: the slide stopped just past the mark, near -offset + overshoot
    assert -1e-5 < states[-1].position < 2e-5
    accepted, result = run_goal(move, MoveAxis.Goal(target=0.0))
    assert accepted and result.success, result.message
    true = node.backend.call('__getattribute__', 'true_position')
    assert abs(true - 0.21e-3) < 100e-9                     # 0 is index + offset on the scale


def test_stop_ends_a_homing_run_with_the_reason(running):
    _, peer, home, _, _ = running
    sent = home.send_goal_async(Home.Goal(direction=1, max_velocity=1e-4))
    wait_for(sent.done, 'goal response')
    handle = sent.result()
    assert handle.accepted
    time.sleep(0.3)
    assert call(peer, f'/{AXIS}/stop').success
    future = handle.get_result_async()
    wait_for(future.done, 'goal result')
    result = future.result().result
    assert not result.success and result.message == 'stopped by ~/stop'
