"""
An action server in a child process and a client here talk over DDS, per action type.

The server is test/ros/action_server_child.py; it derives its feedback and result
from the goal, so the checks below see data cross the process boundary both ways.
All waits are bounded; the child is always stopped in a ``finally``.
"""
import math
import select
import sys
import time

from action_msgs.msg import GoalStatus
from builtin_interfaces.msg import Duration
from piezoworm_interfaces.action import FollowProfile, MoveAxis, MoveStage
from piezoworm_ros.ros.action_client import ActionClient
from piezoworm_ros.ros.context import RosOwner
import pytest
from support.paths import TEST_DIR
from support.processes import kill
from trajectory_msgs.msg import JointTrajectoryPoint

pytestmark = pytest.mark.system

SERVER = TEST_DIR / 'ros' / 'action_server_child.py'
WAIT = 20.0  # s, upper bound for each stage (start, discovery, goal, result)


def make_goal(name):
    if name == 'MoveAxis':
        return MoveAxis.Goal(target=1.5e-6, max_velocity=2e-5, tolerance=1e-8, settle_time=0.25)
    if name == 'MoveStage':
        return MoveStage.Goal(x=3e-4, y=-4e-4, max_velocity=1e-3, tolerance=2e-8)
    goal = FollowProfile.Goal()
    goal.profile.joint_names = ['x', 'y']
    goal.profile.points = [
        JointTrajectoryPoint(positions=[1e-6 * i, -1e-6 * i],
                             time_from_start=Duration(sec=i, nanosec=500_000_000))
        for i in range(3)]
    return goal


def check_result(name, goal, result, feedback):
    assert result.success is True
    assert feedback, 'no feedback received'
    if name == 'MoveAxis':
        assert result.final_position == goal.target
        assert result.final_error == goal.tolerance / 2
        assert result.elapsed == goal.settle_time
        assert result.message == 'MoveAxis to 1.5e-06'
        assert feedback[-1].position == pytest.approx(goal.target)
        assert feedback[-1].remaining == pytest.approx(0.0, abs=1e-15)
        assert all(f.error == pytest.approx(goal.target - f.position) for f in feedback)
    elif name == 'MoveStage':
        assert (result.final_x, result.final_y) == (goal.x, goal.y)
        assert result.final_error == goal.tolerance / 2
        assert result.message == 'MoveStage to (0.0003, -0.0004)'
        assert (feedback[-1].x, feedback[-1].y) == pytest.approx((goal.x, goal.y))
        assert feedback[0].remaining <= math.hypot(goal.x, goal.y)
    else:
        assert result.samples == 3
        assert result.duration == pytest.approx(2.5)
        assert (result.rms_error, result.max_error) == (1e-9, 2e-9)
        assert result.message == 'FollowProfile x,y'
        assert feedback[-1].progress == pytest.approx(1.0)
        progress = [f.progress for f in feedback]
        assert progress == sorted(progress)


def wait_ready(proc, timeout):
    """Wait for the child's READY line; fail with its stderr if it dies or stalls."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            break
        ready, _, _ = select.select([proc.stdout], [], [], 0.2)
        if ready:
            line = proc.stdout.readline()
            if line.strip() == 'READY':
                return
            if not line:
                break
    _, err = kill(proc)
    pytest.fail('action server child not ready (rc=%s):\n%s' % (proc.returncode, err))


@pytest.mark.parametrize('name', ['MoveAxis', 'MoveStage', 'FollowProfile'])
def test_action_across_processes(name, spawn_python):
    action = {'MoveAxis': MoveAxis, 'MoveStage': MoveStage, 'FollowProfile': FollowProfile}[name]
    action_name = 'piezoworm_test_%s' % name.lower()
    proc = spawn_python(SERVER, name, '--name', action_name, '--lifetime', 120)
    try:
        with RosOwner() as ros:   # everything destroyed in order, a failed test too
            wait_ready(proc, WAIT)
            node = ros.create_node('action_client_%s' % name.lower())
            executor = ros.executor(node, events=False)
            client = ActionClient(node, action, action_name)
            assert client.wait_for_server(timeout_sec=WAIT), 'server not discovered'

            feedback = []
            goal = make_goal(name)
            send = client.send_goal_async(goal, feedback_callback=lambda m: feedback.append(
                m.feedback))
            executor.spin_until_future_complete(send, timeout_sec=WAIT)
            assert send.done(), 'no answer to the goal'
            handle = send.result()
            assert handle.accepted, 'goal rejected'

            result_future = handle.get_result_async()
            executor.spin_until_future_complete(result_future, timeout_sec=WAIT)
            assert result_future.done(), 'no result'
            wrapped = result_future.result()
            assert wrapped.status == GoalStatus.STATUS_SUCCEEDED
            # Feedback may still be in flight behind the result; give it a moment.
            deadline = time.monotonic() + 1.0
            while not feedback and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
            assert isinstance(wrapped.result, action.Result)
            print('%s: %d feedback messages' % (name, len(feedback)))
            check_result(name, goal, wrapped.result, feedback)
    finally:
        out, err = kill(proc)
        print(out, err, file=sys.stderr)
