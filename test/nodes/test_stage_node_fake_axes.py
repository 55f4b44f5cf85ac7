"""
The stage node in this process against fake axis nodes in this process (real middleware).

The fake axes (``fa``, ``fb``) declare the limit parameters an axis node has, publish
holding states (optionally stamped in the past, as an axis with an offset clock would) and
record what reaches their ``~/trajectory``.
"""
import re
import time

from builtin_interfaces.msg import Time
from piezoworm_interfaces.action import MoveStage
from piezoworm_interfaces.msg import AxisState
from piezoworm_ros.core.stage.job import STEP_PERIOD
from piezoworm_ros.nodes.stage_node import StageNode
from piezoworm_ros.ros.context import RosOwner
from piezoworm_ros.ros.stamps import to_time
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from support.ros import action_client
from support.waiting import wait_for as until
from trajectory_msgs.msg import JointTrajectory

pytestmark = pytest.mark.node

WAIT = 10.0


class FakeAxis:

    def __init__(self, name, ros, max_velocity=1e-3, clock_offset=0.0):
        self.node = ros.create_node(name)
        for pname, value in (('max_velocity', max_velocity), ('max_acceleration', 0.05),
                             ('travel_min', -0.025), ('travel_max', 0.025)):
            self.node.declare_parameter(pname, value)
        self.name = name
        self.clock_offset = clock_offset
        self.received = []
        self.pub = self.node.create_publisher(
            AxisState, '~/state', QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE))
        self.stop_stamp = Time()
        self.node.create_subscription(JointTrajectory, '~/trajectory', self.on_trajectory, 50)
        self.node.create_timer(0.005, self.publish)

    def on_trajectory(self, msg):
        self.received.append(msg)
        if not msg.points:   # a stop, carried out at once: reported as an axis node does
            self.stop_stamp = msg.header.stamp

    def publish(self):
        msg = AxisState(axis=self.name, mode=AxisState.MODE_HOLDING, stop_stamp=self.stop_stamp)
        msg.header.stamp = to_time(time.time() - self.clock_offset)
        self.pub.publish(msg)


@pytest.fixture
def rig(request):
    options = dict(getattr(request, 'param', {}))
    sim_time = options.pop('sim_time', False)
    from rclpy.parameter import Parameter
    overrides = [Parameter('axes', value=['fa', 'fb'])]
    overrides += [Parameter(n, value=v) for n, v in options.pop('stage', {}).items()]
    if sim_time:   # the stage on /clock, which a node of the test's publishes (system time)
        overrides.append(Parameter('use_sim_time', value=True))
    with RosOwner() as ros:   # everything destroyed in order, a failed setup too
        stage = ros.own(StageNode('stage_fake', context=ros.context,
                                  parameter_overrides=overrides))
        try:
            axes = [FakeAxis('fa', ros, **options), FakeAxis('fb', ros)]
            client = ros.create_node('stage_fake_client')
            if sim_time:
                clock = client.create_publisher(Clock, '/clock', 10)
                client.create_timer(0.001,
                                    lambda: clock.publish(Clock(clock=to_time(time.time()))))
            for node in (stage, axes[0].node, axes[1].node, client):
                ros.spin(node, events=False)
            yield stage, axes, client
        finally:
            stage.close()


def send_move(client, x=1e-5, y=0.0, v=0.0):
    ac = action_client(client, MoveStage, '/stage_fake/move_to', WAIT)
    future = ac.send_goal_async(MoveStage.Goal(x=x, y=y, max_velocity=v))
    until(future.done, 'goal response')
    return ac, future.result()


def test_a_job_stops_the_axes_first_then_streams_in_the_same_channel(rig):
    stage, axes, client = rig
    until(lambda: all(link.limits is not None for link in stage._stage_axes.links),
          'axis limits read')
    ac, handle = send_move(client)
    assert handle.accepted
    until(lambda: len(axes[0].received) >= 2, 'stop and a chunk')
    first, second = axes[0].received[:2]
    assert first.points == [] and list(first.joint_names) == ['fa']     # the stop
    assert len(second.points) >= 2 and list(second.joint_names) == ['fa']


def test_a_move_too_long_is_refused_up_front_and_nothing_moves(rig):
    stage, axes, client = rig
    until(lambda: all(link.limits is not None and link.view is not None
                      for link in stage._stage_axes.links), 'states and limits')
    ac, handle = send_move(client, x=1e-3, v=1e-8)      # 1 mm at 10 nm/s, from 0
    assert not handle.accepted
    assert stage.record.last_refusal == ('move_to goal: the move would last 100000 s, more '
                                         'than 3600 s (max_velocity 1e-08 m/s)')
    assert axes[0].received == [] and axes[1].received == []   # not even a stop
    ac, handle = send_move(client, x=3e-5, v=1e-8)      # 3000 s: it fits, it is taken
    assert handle.accepted, stage.record.last_refusal
    until(lambda: stage.busy, 'the job active')
    # while that job runs the axes may yet move at their limit (1 mm/s) for the states' age
    # and 1.45 s: 20 mm is refused from the least of what is left (18.5 mm: 1.85e6 s)
    refused = stage.record.refused
    ac2, handle = send_move(client, x=20e-3, v=1e-8)
    assert not handle.accepted
    assert re.fullmatch(r'move_to goal: the move would last at least 1\.8\d*e\+06 s, more '
                        r'than 3600 s \(max_velocity 1e-08 m/s\)', stage.record.last_refusal), \
        stage.record.last_refusal
    assert stage.record.refused == refused + 1 and stage.busy   # the first job goes on


def timer_periods(node):
    """Return the periods of ``node``'s timers, sorted, s."""
    return sorted(round(t.timer_period_ns * 1e-9, 6) for t in node.timers)


@pytest.mark.parametrize('rig', [{'stage': {'state_rate_hz': 50.0, 'idle_rate_hz': 10.0}}],
                         indirect=True)
def test_a_resting_stage_wakes_only_at_its_idle_rate_and_a_job_brings_the_step_timer(rig):
    stage, axes, client = rig
    until(lambda: all(link.limits is not None and link.view is not None
                      for link in stage._stage_axes.links), 'states and limits')
    # at rest: /diagnostics at 1 Hz and ~/state's timer at idle_rate_hz, no step timer
    until(lambda: timer_periods(stage) == [0.1, 1.0], 'the timers of a resting stage')
    ac, handle = send_move(client)
    assert handle.accepted
    # the job lasts its start_delay (0.3 s) and more: the fake axes never move, so it aborts
    # off its plan; then the stage rests again
    until(lambda: STEP_PERIOD in timer_periods(stage), 'the step timer of the job')
    until(lambda: stage.record.jobs_done == 1, 'the job ended')
    assert 'off the streamed plan' in stage.record.last_abort
    until(lambda: timer_periods(stage) == [0.1, 1.0], 'the timers of a resting stage again')


@pytest.mark.parametrize('rig', [{'max_velocity': 5e-4}], indirect=True)
def test_planning_limits_above_an_axis_own_are_refused_with_the_reason(rig):
    stage, axes, client = rig
    until(lambda: stage._stage_axes.links[0].limits is not None, 'axis limits read')
    ac, handle = send_move(client)
    assert not handle.accepted
    assert "fa.max_velocity = 0.001 exceeds the axis node's max_velocity = 0.0005" in \
        stage.record.last_refusal
    assert axes[0].received == []


@pytest.mark.parametrize('rig', [{'clock_offset': 0.2}], indirect=True)
def test_an_axis_clock_offset_beyond_the_limit_is_refused_with_the_figure(rig):
    stage, axes, client = rig
    until(lambda: stage._stage_axes.links[0].view is not None, 'states')
    time.sleep(0.2)
    ac, handle = send_move(client)
    assert not handle.accepted
    assert re.search(r'axis fa: clock offset \+20\d\.\d ms', stage.record.last_refusal), \
        stage.record.last_refusal
    assert 'exceeds max_clock_offset 20 ms' in stage.record.last_refusal
    # states stamped 0.2 s before their receipt: a clock behind, or a delay; both are named
    assert 'or every state of the last second arrived that late' in stage.record.last_refusal


@pytest.mark.parametrize('rig', [{'clock_offset': 0.2, 'sim_time': True}], indirect=True)
def test_on_one_clock_there_is_no_offset_to_refuse(rig):
    """use_sim_time: every node reads one /clock, so an offset check has nothing to check."""
    stage, axes, client = rig
    until(lambda: all(link.limits is not None and link.view is not None
                      for link in stage._stage_axes.links), 'states and limits')
    time.sleep(0.2)
    ac, handle = send_move(client)
    assert handle.accepted, stage.record.last_refusal
