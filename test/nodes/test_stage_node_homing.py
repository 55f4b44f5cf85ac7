"""
The stage node's ~/home against fake axes with a ~/home action server (real middleware).

The fake axes (``ha``, ``hb``) publish holding states and offer ``~/home``: each goal is
recorded, takes ``duration`` s (or until canceled) and then succeeds at ``index`` or fails
with ``failure``.
"""
import time

from piezoworm_interfaces.action import Home, MoveStage
from piezoworm_interfaces.msg import AxisState
from piezoworm_ros.nodes.stage_node import HOMING_RUNS, StageNode
from piezoworm_ros.ros.action_client import ActionClient
from piezoworm_ros.ros.context import RosOwner
from piezoworm_ros.ros.stamps import to_time
import pytest
from rclpy.action import ActionServer, CancelResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger
from support.waiting import wait_for as until
from trajectory_msgs.msg import JointTrajectory

pytestmark = pytest.mark.node

WAIT = 10.0   # s, for every wait of the tests


class FakeHomingAxis:

    def __init__(self, name, ros, index, max_velocity=1e-3):
        self.node = ros.create_node(name)
        for pname, value in (('max_velocity', max_velocity), ('max_acceleration', 0.05),
                             ('travel_min', -0.025), ('travel_max', 0.025)):
            self.node.declare_parameter(pname, value)
        self.name = name
        self.index = index
        self.duration = 0.2
        self.failure = ''
        self.goals = []              # (monotonic start, goal, how it ended)
        self.pub = self.node.create_publisher(AxisState, '~/state', 5)
        # listens where the stage streams, as an axis node does (the stage waits for it)
        self.node.create_subscription(JointTrajectory, '~/trajectory', lambda msg: None, 10)
        self.node.create_timer(0.01, self.publish)
        ActionServer(self.node, Home, '~/home', execute_callback=self.execute,
                     cancel_callback=lambda gh: CancelResponse.ACCEPT,
                     callback_group=ReentrantCallbackGroup())

    def publish(self):
        msg = AxisState(axis=self.name, mode=AxisState.MODE_HOLDING)
        msg.header.stamp = to_time(time.time())
        self.pub.publish(msg)

    def execute(self, goal_handle):
        record = [time.monotonic(), goal_handle.request, None]
        self.goals.append(record)
        end = time.monotonic() + self.duration
        while time.monotonic() < end:
            if goal_handle.is_cancel_requested:
                goal_handle.canceled()
                record[2] = 'canceled'
                return Home.Result(success=False, message='canceled: controlled stop')
            goal_handle.publish_feedback(Home.Feedback(position=1e-6))
            time.sleep(0.01)
        if self.failure:
            goal_handle.abort()
            record[2] = 'aborted'
            return Home.Result(success=False, index_position=float('nan'),
                               message=self.failure)
        goal_handle.succeed()
        record[2] = 'succeeded'
        return Home.Result(success=True, index_position=self.index, message='homed')


@pytest.fixture
def rig(request):
    hb_velocity = getattr(request, 'param', {}).get('hb_max_velocity', 1e-3)
    with RosOwner() as ros:   # everything destroyed in order, a failed setup too
        stage = ros.own(StageNode('stage_home', context=ros.context,
                                  parameter_overrides=[Parameter('axes', value=['ha', 'hb'])]))
        try:
            axes = [FakeHomingAxis('ha', ros, 1e-3),
                    FakeHomingAxis('hb', ros, 2e-3, max_velocity=hb_velocity)]
            client = ros.create_node('stage_home_client')
            ros.spin(stage, events=False)
            for axis in axes:
                ros.spin(axis.node, executor=MultiThreadedExecutor(num_threads=3,
                                                                   context=ros.context))
            ros.spin(client, events=False)
            home = ActionClient(client, Home, '/stage_home/home')
            assert home.wait_for_server(timeout_sec=WAIT)
            until(lambda: all(link.view is not None for link in stage._stage_axes.links),
                  'axis states')
            until(lambda: all(c.server_is_ready() for c in stage._homer.clients), 'axis ~/home')
            yield stage, axes, client, home
        finally:
            stage.close()


def send(client, goal):
    future = client.send_goal_async(goal)
    until(future.done, 'goal response')
    return future.result()


def result_of(handle):
    future = handle.get_result_async()
    until(future.done, 'result')
    return future.result().result


def test_home_homes_the_axes_in_order_and_passes_the_goal_on(rig):
    stage, axes, _, home = rig
    handle = send(home, Home.Goal(direction=-1, max_velocity=5e-4))
    assert handle.accepted
    result = result_of(handle)
    assert result.success, result.message
    assert result.message == 'homed ha index at 1.000000 mm, hb index at 2.000000 mm'
    assert result.index_position == 2e-3
    (t_a, goal_a, how_a), = axes[0].goals
    (t_b, goal_b, how_b), = axes[1].goals
    assert how_a == how_b == 'succeeded'
    assert t_b >= t_a + axes[0].duration                  # y only after x is homed
    assert (goal_b.direction, goal_b.max_velocity) == (-1, 5e-4)
    assert not stage.busy


def test_the_axis_that_fails_is_named_and_the_rest_is_not_homed(rig):
    stage, axes, _, home = rig
    axes[0].failure = 'no index mark within 30 mm in the + direction: check the wiring'
    result = result_of(send(home, Home.Goal()))
    assert not result.success
    assert result.message == ('axis ha failed to home: no index mark within 30 mm in the + '
                              'direction: check the wiring')
    assert axes[1].goals == []
    assert stage.record.last_abort.startswith('home: axis ha failed')


@pytest.mark.parametrize('rig', [{'hb_max_velocity': 5e-4}], indirect=True)
def test_a_homing_velocity_above_an_axis_limit_is_refused_up_front_naming_it(rig):
    stage, axes, _, home = rig
    until(lambda: all(link.limits is not None for link in stage._stage_axes.links),
          'axis limits read')
    assert not send(home, Home.Goal(max_velocity=8e-4)).accepted
    assert stage.record.last_refusal == ('home goal: axis hb: max_velocity: 0.0008 m/s exceeds '
                                         'the axis limit 0.0005 m/s')
    assert axes[0].goals == [] and axes[1].goals == []    # neither axis was sent off
    handle = send(home, Home.Goal(max_velocity=5e-4))       # at the limit: taken
    assert handle.accepted, stage.record.last_refusal
    assert result_of(handle).success


def test_jobs_are_refused_while_homing_and_homing_while_a_job_runs(rig):
    stage, axes, client, home = rig
    axes[0].duration = 2.0
    handle = send(home, Home.Goal())
    assert handle.accepted
    move = ActionClient(client, MoveStage, '/stage_home/move_to')
    assert move.wait_for_server(timeout_sec=WAIT)
    assert not send(move, MoveStage.Goal(x=1e-5, y=0.0)).accepted
    assert stage.record.last_refusal == f'move_to goal: {HOMING_RUNS}'
    assert not send(home, Home.Goal()).accepted          # one homing at a time
    assert stage.record.last_refusal == f'home goal: {HOMING_RUNS}'
    cancel = handle.cancel_goal_async()
    until(cancel.done, 'cancel response')
    result = result_of(handle)
    assert not result.success and result.message.startswith('canceled while homing axis ha')
    assert axes[0].goals[0][2] == 'canceled' and axes[1].goals == []
    # a job now: ~/home is refused while it runs
    job = send(move, MoveStage.Goal(x=1e-5, y=0.0))
    assert job.accepted, stage.record.last_refusal
    assert not send(home, Home.Goal()).accepted
    assert 'job is running: stop it first' in stage.record.last_refusal


def test_stop_ends_homing_with_the_reason(rig):
    stage, axes, client, home = rig
    axes[1].duration = 3.0
    handle = send(home, Home.Goal())
    until(lambda: axes[1].goals, 'y homing')
    stop = client.create_client(Trigger, '/stage_home/stop')
    assert stop.wait_for_service(timeout_sec=WAIT)
    answer = stop.call_async(Trigger.Request())
    until(answer.done, 'stop answer')
    result = result_of(handle)
    assert not result.success
    assert result.message == ('stopped by ~/stop while homing axis hb (canceled: controlled '
                              'stop)')
    assert axes[1].goals[0][2] == 'canceled' and not stage.busy
