"""
~/samples over the real middleware: every control sample, in order, matching the loop.

An axis node runs in this process (so the test can read its loop's sample count); a second
node subscribes to ``~/samples`` and ``~/state`` through DDS while the axis moves.
"""
import threading
import time

import numpy as np
from piezoworm_interfaces.msg import AxisSamples, AxisState
from piezoworm_ros.nodes.axis_node import AxisNode
from piezoworm_ros.ros.context import RosOwner
import pytest
from rclpy.executors import MultiThreadedExecutor
from std_msgs.msg import Float64
from support.waiting import wait_until

pytestmark = pytest.mark.node

NAME = 'samples_x'
SECONDS = 3.0


def _ns(stamp) -> int:
    return stamp.sec * 10**9 + stamp.nanosec


@pytest.fixture(scope='module')
def recorded():
    with RosOwner() as ros:   # everything destroyed in order, a failed setup too
        node = ros.own(AxisNode(context=ros.context,
                                cli_args=['--ros-args', '-r', f'__node:={NAME}']))
        node.start()
        peer = ros.create_node('samples_peer')
        samples, states, lock = [], [], threading.Lock()
        recording = threading.Event()

        def keep(store):
            def cb(msg):
                if recording.is_set():
                    with lock:
                        store.append(msg)
            return cb
        peer.create_subscription(AxisSamples, f'/{NAME}/samples', keep(samples), 1000)
        peer.create_subscription(AxisState, f'/{NAME}/state', keep(states), 1000)
        setpoint = peer.create_publisher(Float64, f'/{NAME}/setpoint', 10)
        ros.spin(node, peer, executor=MultiThreadedExecutor(num_threads=4, context=ros.context))
        deadline = time.monotonic() + 10.0
        while setpoint.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.3)   # the subscriptions are matched too
        loop = node.loop
        recording.set()
        time.sleep(0.1)
        before = loop.stats()
        start = time.monotonic()
        setpoint.publish(Float64(data=500e-6))   # a move: values that change every sample
        # the whole move (about 0.5 s) in the window, however late a loaded machine takes
        # the message
        wait_until(lambda: loop.snapshot().setpoint >= 499.999e-6, 30.0)
        time.sleep(max(0.2, SECONDS - (time.monotonic() - start)))
        after = loop.stats()
        # the last messages of the window arrive: on a loaded machine the publisher and this
        # process's executor can trail the loop by a second or more
        last = after.samples + after.skipped_samples - 1

        def covered():
            with lock:
                return any(m.first_index + len(m.position) > last for m in samples[-50:])
        deadline = time.monotonic() + 15.0
        while not covered() and time.monotonic() < deadline:
            time.sleep(0.02)
        recording.clear()
        with lock:
            yield {'samples': list(samples), 'states': list(states), 'before': before,
                   'after': after, 'loop': loop, 'node': node}


def _stream(msgs):
    """Index -> (position, setpoint, error, extender, clamp, engaged) from the messages."""
    table = {}
    for m in msgs:
        cols = (m.position, m.setpoint, m.error, m.extender_signal, m.clamp_signal,
                m.engaged_clamp)
        for i in range(len(m.position)):
            table[m.first_index + i] = tuple(c[i] for c in cols)
    return table


def test_messages_are_well_formed_and_stamped_on_the_sample_grid(recorded):
    msgs = recorded['samples']
    rate = recorded['node'].get_parameter('samples_rate_hz').value
    per_message = round(1e4 / rate)   # samples of a message at 10 kHz
    assert len(msgs) >= 0.3 * SECONDS * rate   # fewer on a starved machine
    sizes = []
    for m in msgs:
        n = len(m.position)
        assert n > 0
        assert m.axis == NAME
        assert m.sample_period == pytest.approx(1e-4)
        for column in (m.setpoint, m.error, m.extender_signal, m.clamp_signal,
                       m.engaged_clamp):
            assert len(column) == n
        np.testing.assert_allclose(np.asarray(m.error),
                                   np.asarray(m.setpoint) - np.asarray(m.position))
        # header.stamp = ROS time of the newest sample, on the grid of first_sample_time
        assert _ns(m.header.stamp) - _ns(m.first_sample_time) == round((n - 1) * 1e5)
        sizes.append(n)
    # about a period's worth per message; a late publisher sends at most two periods' worth
    # per message (and then more messages)
    assert 0.2 * per_message <= np.median(sizes) <= 2 * per_message
    assert max(sizes) <= 2 * per_message


def test_every_sample_in_order_and_gaps_marked(recorded):
    msgs = sorted(recorded['samples'], key=lambda m: m.first_index)
    assert [m.first_index for m in msgs] == [m.first_index for m in recorded['samples']]
    t0 = _ns(msgs[0].first_sample_time) - round(msgs[0].first_index * 1e5)
    for prev, m in zip(msgs, msgs[1:]):
        # the next message continues this one, or says how many samples are missing
        assert m.first_index == prev.first_index + len(prev.position) + m.gap
        # one time grid for the whole stream: sample i at t0 + i * period
        assert _ns(m.first_sample_time) == t0 + round(m.first_index * 1e5)
    before, after = recorded['before'], recorded['after']
    skipped = after.skipped_samples - before.skipped_samples
    gaps = sum(m.gap for m in msgs[1:])
    # a pause of the loop's time base is a gap; every gap is counted in diagnostics
    assert skipped <= gaps <= recorded['node']._outputs.samples_gaps
    # every sample the loop ran in the window is on the wire, once
    first = before.samples + before.skipped_samples
    last = after.samples + after.skipped_samples
    table = _stream(msgs)
    window = [i for i in table if first <= i < last]
    assert len(window) == (after.samples - before.samples)
    assert after.samples - before.samples >= 0.5 * SECONDS * 10_000


def test_values_match_the_loops_state(recorded):
    table = _stream(recorded['samples'])
    msgs = recorded['samples']
    t0 = _ns(msgs[0].first_sample_time) - round(msgs[0].first_index * 1e5)
    matched = in_range = 0
    moving = set()
    newest = max(table)
    for s in recorded['states']:
        offset = _ns(s.header.stamp) - t0
        index = round(offset / 1e5)
        assert abs(offset - index * 1e5) <= 1   # ~/state is stamped with a sample's time
        if index > newest:
            continue   # a state newer than the last sample recorded (states go out first)
        in_range += 1
        if index not in table:
            continue
        position, setpoint, error, extender, clamp, engaged = table[index]
        assert (position, setpoint, extender, clamp) == (
            s.position, s.setpoint, s.extender_signal, s.clamp_signal)
        if 1e-6 < setpoint < 499e-6:
            moving.add(index)
        matched += 1
    assert matched >= 0.8 * in_range and matched >= 20
    assert len(moving) >= 2   # some of the values compared were taken during the move


def test_no_samples_are_published_before_the_ring_has_a_time_base():
    """A ring whose loop has not set its time base yet (period 0): nothing to publish, no error."""
    from types import SimpleNamespace

    from piezoworm_ros.core.axis.sample_stream import SampleRing
    from piezoworm_ros.nodes.axis_outputs import AxisOutputs

    published = []
    outputs = AxisOutputs.__new__(AxisOutputs)   # the publishing step alone, without a node
    outputs._closed, outputs._samples_next = False, 0
    outputs._samples_pub = SimpleNamespace(publish=published.append)
    outputs._node = SimpleNamespace(loop=SimpleNamespace(samples=SampleRing(100)))
    outputs._publish_samples(0.01)
    assert published == []
