"""
The project's ActionClient over the real middleware: feedback that comes after the result.

A goal's feedback (a topic) and its result (a service) travel apart, so the last feedback,
published before the result, can reach the client after it. rclpy forgets the goal's
feedback callback when the result comes in; the project's client must still deliver it.
"""
import threading
import time

from piezoworm_interfaces.action import FollowProfile
from piezoworm_ros.ros.action_client import ActionClient, FINISHED_GOALS_KEPT
from piezoworm_ros.ros.context import RosOwner
import pytest
from rclpy.action import ActionServer
from rclpy.executors import MultiThreadedExecutor
from support.waiting import wait_for

pytestmark = pytest.mark.node

ACTION = 'late_feedback_test'


@pytest.fixture
def peers():
    def execute(goal_handle):
        goal_handle.publish_feedback(FollowProfile.Feedback(progress=0.5))
        goal_handle.succeed()
        return FollowProfile.Result(success=True, message='done')
    with RosOwner() as ros:   # everything destroyed in order, a failed setup too
        server_node = ros.create_node('late_feedback_server')
        client_node = ros.create_node('late_feedback_client')
        ActionServer(server_node, FollowProfile, ACTION, execute_callback=execute)
        client = ActionClient(client_node, FollowProfile, ACTION)
        # the feedback topic of the action, written directly: feedback that arrives late
        late_pub = server_node.create_publisher(FollowProfile.Impl.FeedbackMessage,
                                                f'/{ACTION}/_action/feedback', 10)
        ros.spin(server_node, client_node,
                 executor=MultiThreadedExecutor(num_threads=2, context=ros.context))
        assert client.wait_for_server(timeout_sec=10.0)
        yield client, late_pub


def run_goal(client, received):
    """Send a goal, wait for its result; return its goal id."""
    lock = threading.Lock()

    def on_feedback(msg):
        with lock:
            received.append(msg.feedback.progress)
    future = client.send_goal_async(FollowProfile.Goal(), feedback_callback=on_feedback)
    wait_for(future.done, 'goal response')
    handle = future.result()
    assert handle.accepted
    result = handle.get_result_async()
    wait_for(result.done, 'result')
    assert result.result().result.success
    time.sleep(0.2)   # the result's done callbacks (they drop rclpy's feedback callback) ran
    return handle.goal_id


def test_feedback_that_arrives_after_the_result_reaches_the_goal_callback(peers):
    client, late_pub = peers
    received = []
    goal_id = run_goal(client, received)
    late_pub.publish(FollowProfile.Impl.FeedbackMessage(
        goal_id=goal_id, feedback=FollowProfile.Feedback(progress=1.0)))
    wait_for(lambda: 1.0 in received, 'the late feedback delivered', timeout=5.0)
    assert received[-1] == 1.0


def test_late_feedback_is_kept_for_the_latest_goals_only(peers):
    client, late_pub = peers
    first = []
    first_id = run_goal(client, first)
    for _ in range(FINISHED_GOALS_KEPT):
        run_goal(client, [])
    later = []
    later_id = run_goal(client, later)
    for goal_id in (first_id, later_id):
        late_pub.publish(FollowProfile.Impl.FeedbackMessage(
            goal_id=goal_id, feedback=FollowProfile.Feedback(progress=1.0)))
    wait_for(lambda: 1.0 in later, 'the late feedback of the latest goal', timeout=5.0)
    time.sleep(0.2)
    assert 1.0 not in first   # more than FINISHED_GOALS_KEPT goals ago: forgotten
