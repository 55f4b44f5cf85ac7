"""The loop process from the node's side, without ROS: its batch signal."""
from statistics import median
import time

from piezoworm_ros.core.axis.interface import RESTING_MODES
from piezoworm_ros.core.axis.limits import LoopLimits
from piezoworm_ros.core.axis.loop import REST_AFTER
from piezoworm_ros.core.axis.loop_process import LoopConfig, LoopProcess, RemoteLoop
from piezoworm_ros.core.model.params import AxisParameters
import pytest

# a real process on the wall clock, as the node runs it
pytestmark = pytest.mark.node

BATCH = 0.005
IDLE_BATCH = 0.01


@pytest.fixture(scope='module')
def remote():
    process = LoopProcess('lpx', 20_000)
    try:
        process.request('configure', LoopConfig(
            name='lpx', backend='sim', backend_values={}, axis_parameters=AxisParameters(),
            limits=LoopLimits(), batch_period=BATCH, idle_batch_period=IDLE_BATCH),
            timeout=120.0)
        process.request('activate', time.time() - time.monotonic())
        yield RemoteLoop(process, LoopLimits(), BATCH)
    finally:
        process.close()


def index_steps(indices):
    """Return the differences of consecutive snapshot indices."""
    return [b - a for a, b in zip(indices, indices[1:])]


def batches_seen(loop, seconds):
    """Count the batch signals seen in ``seconds``, and the snapshot index after each."""
    indices = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if loop.wait_for_batch(end - time.monotonic()):
            indices.append(loop.snapshot().index)
    return indices


def test_each_batch_is_signalled_after_its_snapshot(remote):
    remote.wait_for_batch(0.1)   # what came before
    here = remote.snapshot().position
    remote.move_to(here + 1e-3)   # a move of about 1 s: no rest in the window
    steps = index_steps(batches_seen(remote, 0.5))
    assert remote.take_period == BATCH
    # the signal comes after its batch's snapshot: a signal never shows an older one. A
    # reader can see the next batch's snapshot before it takes that batch's signal (the
    # loop publishes between the reader's two steps): that signal then shows the same
    # snapshot again, once in a while. A reader that runs late takes two batches at once,
    # a loop that catches up runs 10 ms ones, but most batches are of 5 ms (50 samples).
    assert len(steps) >= 10 and all(s >= 0 for s in steps), steps
    assert steps.count(0) <= len(steps) // 10, steps
    assert 40 <= median(steps) <= 60, steps


def test_a_resting_loop_signals_its_longer_batches(remote):
    deadline = time.monotonic() + 5.0
    while remote.snapshot().mode not in RESTING_MODES and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(REST_AFTER + 0.05)
    steps = index_steps(batches_seen(remote, 0.5))
    # as above: now and then a signal shows the snapshot its reader saw already
    assert len(steps) >= 10 and all(s >= 0 for s in steps), steps
    assert steps.count(0) <= len(steps) // 10, steps
    assert 90 <= median(steps) <= 110, steps   # 10 ms batches: about 100 samples


def test_no_batch_no_signal(remote):
    remote._process.request('deactivate')
    try:
        remote.wait_for_batch(0.05)   # the last batch before the stop
        assert not remote.wait_for_batch(0.1)
    finally:
        remote._process.request('activate', time.time() - time.monotonic())
