"""In-process tests of the axis node's pieces with a MultiThreadedExecutor (bounded spins)."""
import math
import threading
import time

import numpy as np
from piezoworm_interfaces.msg import AxisState
from piezoworm_ros.core.axis.interface import IDLE_AFTER, RESTING_MODES
from piezoworm_ros.core.errors import ParameterError
from piezoworm_ros.nodes.axis_node import AxisNode
from piezoworm_ros.ros.context import RosOwner
import pytest
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64
from support.waiting import wait_for

pytestmark = pytest.mark.node


@pytest.fixture(scope='module')
def running():
    """
    Start the node and a peer node, spun by one executor.

    Tests leave the publishers and subscriptions they create on the peer to the teardown:
    rclpy's executor thread can die (InvalidHandle, ros2/rclpy#1142) when one is destroyed
    while it builds its wait set.
    """
    with RosOwner() as ros:   # everything destroyed in order, a failed setup too
        node = ros.own(AxisNode(context=ros.context,
                                cli_args=['--ros-args', '-r', '__node:=inproc_x']))
        node.start()
        peer = ros.create_node('inproc_peer')
        ros.spin(node, peer, executor=MultiThreadedExecutor(num_threads=4, context=ros.context))
        yield node, peer
    assert node.backend.lifecycle_state == 'inactive'


def test_name_descriptors_and_defaults(running):
    node, _ = running
    assert node.axis == 'inproc_x'
    assert node.get_parameter('state_rate_hz').value >= 100.0
    assert node.get_parameter('travel_min').value == -25e-3
    d = node.describe_parameter('plant.slide_mass')
    assert 'kg' in d.description and d.floating_point_range[0].from_value > 0.0
    d = node.describe_parameter('max_velocity')
    assert 'm/s' in d.description
    assert node.has_parameter('supervisor.start_on_nu')
    assert node.has_parameter('sim.seed') and node.has_parameter('sim.load_force')


@pytest.mark.parametrize('name, value, words', [
    ('max_velocity', -1.0, ''),                        # descriptor range
    ('travel_min', 0.03, 'travel_min'),                # above travel_max
    ('regulator.gain', 0.0, 'must not be zero'),       # AxisParameters validation
    ('supervisor.lower_limit', 9.0, 'supervisor'),
    ('plant.slide_mass', 1.0, 'startup only'),         # valid but not live
    ('backend', 'hardware', 'backend'),
    ('tolerance', 0.0, ''),
    ('hysteresis.width', 0.12, 'piezoworm_bench --model lab'),   # lab effect: not simulated
])
def test_parameter_refusal(running, name, value, words):
    node, _ = running
    before = node.get_parameter(name).value
    result = node.set_parameters([Parameter(name, value=value)])[0]
    assert not result.successful
    assert words in result.reason
    assert node.get_parameter(name).value == before


@pytest.mark.parametrize('name, value, words', [
    ('travel_max', -0.03, 'must be below travel_max'),           # a rule
    ('following_error_limit', 1.0, 'out of range'),             # the descriptor's range
    ('stall_time', math.nan, 'out of range'),
    ('plant.slide_mass', 1.0, 'startup only'),
    ('glitch.nu_preload_force', 1.0, 'piezoworm_bench --model lab'),
])
def test_a_mixed_change_leaves_both_unchanged(running, name, value, words):
    node, _ = running
    before = node.get_parameter('max_velocity').value
    other = node.get_parameter(name).value
    loop_limits = node.loop.limits
    result = node.set_parameters_atomically([Parameter('max_velocity', value=0.5e-3),
                                             Parameter(name, value=value)])
    assert not result.successful and words in result.reason, result.reason
    assert node.get_parameter('max_velocity').value == before
    assert node.get_parameter(name).value == other
    assert node.limits.max_velocity == before and node.loop.limits == loop_limits


@pytest.mark.parametrize('overrides, words', [
    ({'travel_min': 0.03}, 'travel_min (0.03 m) must be below travel_max (0.025 m)'),
    ({'regulator.gain': 0.0}, 'regulator.gain: must not be zero'),
    ({'hysteresis.width': 0.1}, 'piezoworm_bench --model lab'),
    ({'regulator.gain': math.nan}, 'regulator.gain must be finite'),
    ({'backend': 'no_such_backend'}, 'backend: '),
])
def test_startup_values_the_schema_refuses_stop_the_node_with_the_reason(overrides, words):
    with RosOwner() as ros:
        with pytest.raises(ParameterError) as info:
            ros.own(AxisNode(context=ros.context,
                             cli_args=['--ros-args', '-r', '__node:=inproc_bad'],
                             parameter_overrides=[Parameter(n, value=v) for n, v in
                                                  dict(overrides, autostart=False).items()]))
        assert words in str(info.value)


def test_startup_values_are_checked_as_a_whole():
    """travel_min 0.03 is refused against the default travel_max, taken with its own."""
    with RosOwner() as ros:
        node = ros.own(AxisNode(context=ros.context,
                                cli_args=['--ros-args', '-r', '__node:=inproc_whole'],
                                parameter_overrides=[Parameter('autostart', value=False),
                                                     Parameter('travel_max', value=0.04),
                                                     Parameter('travel_min', value=0.03)]))
        assert (node.limits.travel_min, node.limits.travel_max) == (0.03, 0.04)
        d = node.describe_parameter('plant.slide_mass')
        assert d.description.endswith('; startup only') and 'restart' in \
            d.additional_constraints
        assert not node.describe_parameter('regulator.gain').additional_constraints


def test_good_parameter_applies_live(running):
    node, _ = running
    result = node.set_parameters([Parameter('following_error_limit', value=30e-6)])[0]
    assert result.successful, result.reason
    deadline = time.monotonic() + 1.0
    while node.loop.limits.following_error_limit != 30e-6 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert node.loop.limits.following_error_limit == 30e-6
    result = node.set_parameters([Parameter('regulator.gain', value=3.0e6)])[0]
    assert result.successful, result.reason


def test_bad_setpoint_is_refused_and_counted(running):
    node, peer = running
    pub = peer.create_publisher(Float64, '/inproc_x/setpoint', 10)
    deadline = time.monotonic() + 5.0
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    before = node._refused['setpoint']
    pub.publish(Float64(data=math.nan))
    pub.publish(Float64(data=1.0))
    deadline = time.monotonic() + 3.0
    while node._refused['setpoint'] < before + 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert node._refused['setpoint'] == before + 2
    assert 'travel' in node._last_refusal
    assert node.loop.snapshot().mode == AxisState.MODE_HOLDING


def test_a_hole_in_the_stream_is_counted_and_a_continuation_is_not(running):
    """
    A hole in the chunk stream is counted in trajectory_gaps, a continuation is not.

    A chunk that starts after the one still playing ends (a chunk between them lost) is
    counted; one that starts where the previous one ends is not.
    """
    from piezoworm_ros.ros.stamps import to_duration, to_time
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
    node, peer = running
    pub = peer.create_publisher(JointTrajectory, '/inproc_x/trajectory', 10)
    try:
        deadline = time.monotonic() + 10.0
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        p0 = node.loop.snapshot().setpoint
        refused, gaps = node._refused['trajectory'], node._stream_gaps
        t0 = time.time() + 0.2

        def chunk(start, end, p_start, p_end):
            msg = JointTrajectory(joint_names=['inproc_x'])
            msg.header.stamp = to_time(t0 + start)
            msg.points = [JointTrajectoryPoint(positions=[p], time_from_start=to_duration(d))
                          for p, d in ((p_start, 0.0), (p_end, end - start))]
            pub.publish(msg)

        def settled(count):
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                if node._stream_gaps == count and node._refused['trajectory'] == refused:
                    return True
                time.sleep(0.01)
            return False
        chunk(-0.45, -0.25, p0, p0)                   # stale (a stalled node's queue)
        deadline = time.monotonic() + 5.0
        while node._refused['trajectory'] == refused and time.monotonic() < deadline:
            time.sleep(0.01)
        assert 'before now' in node._last_refusal, node._last_refusal
        refused += 1
        chunk(0.0, 2.0, p0, p0 + 1e-7)
        chunk(2.5, 3.0, p0 + 1e-7, p0 + 2e-7)        # 2.0-2.5 s missing: a hole
        assert settled(gaps + 1), (node._stream_gaps, node._last_refusal)
        chunk(3.0, 3.5, p0 + 2e-7, p0 + 1e-7)        # continues at the end: no hole
        time.sleep(0.3)
        assert settled(gaps + 1), (node._stream_gaps, node._last_refusal)
        assert node._stream_gaps == gaps + 1
    finally:
        stop = JointTrajectory(joint_names=['inproc_x'])
        node._on_trajectory(serialize_message(stop))   # the stream ends (controlled stop)


def test_a_chunk_from_before_the_node_started_is_refused_with_that_reason(running):
    """A chunk that is still current but starts before the node's time base is refused."""
    from piezoworm_ros.ros.stamps import to_duration, to_time
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
    node, _ = running
    p0 = node.loop.snapshot().setpoint
    refused = node._refused['trajectory']
    msg = JointTrajectory(joint_names=['inproc_x'])
    msg.header.stamp = to_time(time.time() - 1000.0)
    msg.points = [JointTrajectoryPoint(positions=[p0], time_from_start=to_duration(d))
                  for d in (0.0, 1000.5)]
    node._on_trajectory(serialize_message(msg))   # as the subscription takes it: raw
    assert node._refused['trajectory'] == refused + 1
    assert 'before the node started' in node._last_refusal, node._last_refusal
    assert node.loop.snapshot().mode == AxisState.MODE_HOLDING


def test_at_rest_at_the_full_rates_each_state_is_of_a_new_sample(running):
    """
    idle_rate_hz 0 at rest: the loop's rest batches within a state period, no state repeated.

    A state goes out per batch of the loop; with idle_batch_period's longer batches at rest
    every other state repeated the one before (40 % of them did), so with the full rates at
    rest the loop keeps its batch period, and takes idle_batch_period again once
    idle_rate_hz is set. A repeat is sent only when no batch came for TAKES_MISSED batch
    periods (a stalled loop is still seen), which on this busy test process (its
    collector, its executor threads) happens about once in 100 states. The rate itself is
    the system tier's (test_axis_node_system.py).
    """
    node, peer = running
    stamps, lock = [], threading.Lock()

    def keep(msg):
        with lock:
            stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)

    def rest_period():
        wait_for(lambda: node.loop.snapshot().mode in RESTING_MODES, 'the axis at rest')
        time.sleep(IDLE_AFTER + 0.2)   # the loop's own rest (REST_AFTER, as long) begins
        return node.loop.take_period

    peer.create_subscription(AxisState, '/inproc_x/state', keep, 100)
    batch = node.get_parameter('batch_period').value
    idle_batch = node.get_parameter('idle_batch_period').value
    assert node.get_parameter('idle_rate_hz').value == 0.0
    assert idle_batch > 1.0 / node.get_parameter('state_rate_hz').value >= batch
    assert rest_period() == batch
    with lock:
        stamps.clear()
    time.sleep(2.0)
    with lock:
        got = np.array(stamps)
    assert len(got) >= 20, len(got)
    repeats = int(np.count_nonzero(np.diff(got) <= 0))
    assert repeats <= 0.05 * len(got), f'{repeats} of {len(got)} states repeat the one before'
    try:
        assert node.set_parameters([Parameter('idle_rate_hz', value=10.0)])[0].successful
        assert rest_period() == idle_batch
    finally:
        assert node.set_parameters([Parameter('idle_rate_hz', value=0.0)])[0].successful
    assert rest_period() == batch
