#!/usr/bin/env python3
"""
Test helper (not a test): serve one piezoworm_interfaces action in its own process.

    python test/action_server_child.py MoveAxis|MoveStage|FollowProfile

Prints ``READY`` on stdout once the server exists, then serves until SIGINT or
``--lifetime`` seconds (default 60) pass, so it can never outlive a test run.
For each goal it publishes a few feedback messages and returns a result whose
fields are derived from the goal (see ``result_for``), so the client can check
what crossed the process boundary in both directions.
"""
import argparse
import math
import sys
import time

from piezoworm_interfaces.action import FollowProfile, MoveAxis, MoveStage
from piezoworm_ros.ros.context import ros_context
from rclpy.action import ActionServer
from rclpy.executors import ExternalShutdownException

ACTIONS = {'MoveAxis': MoveAxis, 'MoveStage': MoveStage, 'FollowProfile': FollowProfile}
FEEDBACK_COUNT = 10
FEEDBACK_PERIOD = 0.05  # s


def feedback_for(action, goal, k):
    """Build the k-th of FEEDBACK_COUNT feedback messages (k = 1..FEEDBACK_COUNT)."""
    f = k / FEEDBACK_COUNT
    if action is MoveAxis:
        pos = f * goal.target
        return MoveAxis.Feedback(position=pos, error=goal.target - pos,
                                 remaining=abs(goal.target - pos))
    if action is MoveStage:
        return MoveStage.Feedback(x=f * goal.x, y=f * goal.y,
                                  remaining=(1 - f) * math.hypot(goal.x, goal.y))
    return FollowProfile.Feedback(progress=f, tracking_error=1e-9 * k, rms_error=1e-9)


def result_for(action, goal):
    if action is MoveAxis:
        return MoveAxis.Result(success=True, final_position=goal.target,
                               final_error=goal.tolerance / 2, elapsed=goal.settle_time,
                               message='MoveAxis to %g' % goal.target)
    if action is MoveStage:
        return MoveStage.Result(success=True, final_x=goal.x, final_y=goal.y,
                                final_error=goal.tolerance / 2, elapsed=0.5,
                                message='MoveStage to (%g, %g)' % (goal.x, goal.y))
    pts = goal.profile.points
    last = pts[-1].time_from_start if pts else None
    return FollowProfile.Result(
        success=list(goal.profile.joint_names) == ['x', 'y'],
        rms_error=1e-9, max_error=2e-9,
        duration=(last.sec + last.nanosec * 1e-9) if last else 0.0,
        samples=len(pts), message='FollowProfile ' + ','.join(goal.profile.joint_names))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('action', choices=sorted(ACTIONS))
    ap.add_argument('--name', default='piezoworm_test_action')
    ap.add_argument('--lifetime', type=float, default=60.0)
    args = ap.parse_args()
    action = ACTIONS[args.action]

    def execute(handle):
        for k in range(1, FEEDBACK_COUNT + 1):
            handle.publish_feedback(feedback_for(action, handle.request, k))
            time.sleep(FEEDBACK_PERIOD)
        handle.succeed()
        return result_for(action, handle.request)

    # the owner (DDS on loopback unless the environment says otherwise) destroys the
    # server, the node, the executor and the context in order, however the loop ends
    with ros_context() as ros:
        node = ros.create_node('action_server_child')
        ActionServer(node, action, args.name, execute)
        executor = ros.executor(node, events=False)
        print('READY', flush=True)
        deadline = time.monotonic() + args.lifetime
        try:
            while ros.context.ok() and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.1)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
    return 0


if __name__ == '__main__':
    sys.exit(main())
