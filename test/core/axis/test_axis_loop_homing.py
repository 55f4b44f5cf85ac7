"""AxisLoop homing on the simulated backend, stepped on the loop's own sample time."""
import math

import numpy as np
from numpy.testing import assert_allclose
from piezoworm_ros.core.axis.homing import FAILED, HOMED, HOMING_STEP, HomingSettings, SEARCHING
from piezoworm_ros.core.axis.interface import MODE_FAULT, MODE_HOLDING, MODE_MOVING
from piezoworm_ros.core.axis.limits import LoopLimits
from piezoworm_ros.core.axis.loop import AxisLoop
from piezoworm_ros.core.axis.supervisor import MotionRefused
from piezoworm_ros.core.backends.sim import SimulatedBackend
from piezoworm_ros.core.errors import ParameterError
from piezoworm_ros.core.model.params import AxisParameters
import pytest

pytestmark = pytest.mark.unit

SETTINGS = HomingSettings(velocity=1e-3, acceleration=0.05, max_travel=1e-3)
NOT_HOMED = 'axis x is not homed: call ~/home first (require_homing)'


def make_loop(start=0.8e-3, index=1e-3, require_homing=True):
    params = AxisParameters()
    backend = SimulatedBackend(params, seed=2, initial_position=start, index_position=index)
    loop = AxisLoop(backend, params, LoopLimits(), name='x', require_homing=require_homing)
    loop.step(20)
    return loop, backend


def run_until_done(loop, seconds=3.0):
    """Step 2 ms batches until the homing run ends; the positions on the way."""
    positions = []
    for _ in range(int(seconds / 2e-3)):
        snap = loop.step(20)
        positions.append(snap.position)
        if snap.homing is not None and snap.homing.done:
            break
    return np.array(positions)


@pytest.mark.parametrize('direction, start', [(1, 0.8e-3), (-1, 1.2e-3)])
@pytest.mark.parametrize('offset', [0.0, -0.25e-3])
def test_homing_finds_the_index_sets_the_zero_and_holds(direction, start, offset):
    loop, backend = make_loop(start)
    assert not loop.snapshot().homed
    ticket = loop.home(direction, HomingSettings(velocity=1e-3, acceleration=0.05,
                                                 max_travel=1e-3, home_offset=offset))
    assert loop.snapshot().homing is None or loop.snapshot().homing.phase == SEARCHING
    loop.step(20)
    snap = loop.snapshot()
    assert snap.mode == MODE_MOVING and snap.homing.phase == SEARCHING
    assert snap.homing.homing_id == ticket.homing_id
    positions = run_until_done(loop)
    snap = loop.snapshot()
    assert snap.homing.phase == HOMED and snap.homing.success, snap.homing
    assert snap.homed and snap.mode == MODE_HOLDING and not snap.fault
    # the mark is where the simulated scale has it, in the frame before homing
    assert_allclose(snap.homing.index_position, 1e-3, atol=1e-12)
    assert 'homed: index mark at 1.000000 mm' in snap.homing.message
    # the search went one way only, and stopped past the mark by about v^2 / 2a
    assert np.all(np.diff(positions[:-1]) * direction > -0.2e-6)
    # new frame: position = true position - (index + offset); it holds there
    zero = 1e-3 + offset
    assert_allclose(backend.zero, zero, atol=1e-15)
    loop.step(2000)
    snap = loop.snapshot()
    assert_allclose(snap.position, backend.true_position - zero, atol=30e-9)
    overshoot = (backend.true_position - 1e-3) * direction
    assert 0.0 < overshoot < 1e-3 ** 2 / (2 * 0.05) + 5e-6
    assert abs(snap.error) < 30e-9 and not snap.fault
    # absolute moves are taken now, in the new frame: 0 is index + offset on the scale
    loop.move_to(0.0)
    for _ in range(1000):
        if loop.step(20).move_settled:
            break
    assert loop.snapshot().move_settled
    assert_allclose(backend.true_position, zero, atol=60e-9)


def test_no_index_within_the_range_fails_with_the_reason_and_stays_unhomed():
    loop, backend = make_loop(start=0.0, index=5e-3)
    loop.home(1, SETTINGS)
    run_until_done(loop)
    snap = loop.snapshot()
    assert snap.homing.phase == FAILED and not snap.homing.success
    assert 'no index mark within 1 mm in the + direction' in snap.homing.message
    assert math.isnan(snap.homing.index_position)
    assert not snap.homed and backend.zero == 0.0
    loop.step(200)
    assert_allclose(loop.snapshot().position, 1e-3, atol=100e-9)   # at the range's end
    with pytest.raises(MotionRefused, match='not homed'):
        loop.move_to(0.0)


def test_stop_mid_search_ends_homing_with_the_reason_and_stops_the_axis():
    loop, backend = make_loop(start=0.0)
    loop.home(1, SETTINGS)
    loop.step(1000)                       # 0.1 s: searching, ~90 um on
    assert loop.snapshot().homing.phase == SEARCHING
    loop.stop_motion()
    snap = loop.step(20)
    assert snap.homing.phase == FAILED and snap.homing.message == 'stopped'
    loop.step(2000)
    snap = loop.snapshot()
    assert snap.mode == MODE_HOLDING and not snap.homed and backend.zero == 0.0
    assert 50e-6 < snap.position < 200e-6 and not backend.index_latched


def test_fault_mid_search_ends_homing_with_the_fault():
    loop, backend = make_loop(start=0.0)
    loop.home(1, SETTINGS)
    loop.step(500)
    backend.inject_error('encoder cable')
    loop.step(20)
    snap = loop.snapshot()
    assert snap.mode == MODE_FAULT
    assert snap.homing.phase == FAILED
    assert snap.homing.message.startswith('fault: backend: simulated I/O error: encoder cable')
    assert not snap.homed
    with pytest.raises(MotionRefused, match='in fault'):
        loop.home(1, SETTINGS)


@pytest.mark.parametrize('command, reason', [
    (lambda lp: lp.move_to(0.1e-3), 'superseded by a move'),
    (lambda lp: lp.set_setpoint(0.1e-3), 'superseded by a setpoint'),
    (lambda lp: lp.set_enabled(False), 'axis disabled'),
])
def test_a_new_command_supersedes_homing_with_the_reason(command, reason):
    loop, _ = make_loop(start=0.0, require_homing=False)
    assert loop.snapshot().homed            # sim, homing not required: homed from the start
    loop.home(1, SETTINGS)
    loop.step(200)
    command(loop)
    loop.step(20)
    snap = loop.snapshot()
    assert snap.homing.phase == FAILED and snap.homing.message == reason
    assert snap.homed


def test_homing_again_after_a_latch_rearms_the_index():
    loop, backend = make_loop(start=0.8e-3)
    loop.home(1, SETTINGS)
    run_until_done(loop)
    first = loop.snapshot().homing
    assert first.success and backend.index_latched
    loop.step(500)
    loop.home(-1, SETTINGS)                 # back over the mark, now in the new frame
    assert not backend.index_latched
    run_until_done(loop)
    second = loop.snapshot().homing
    assert second.success and second.homing_id == first.homing_id + 1
    assert_allclose(second.index_position, 0.0, atol=1e-12)   # the mark is the zero now
    assert_allclose(backend.zero, 1e-3, atol=1e-15)


def test_require_homing_refuses_absolute_motion_but_not_stops():
    loop, _ = make_loop()
    with pytest.raises(MotionRefused) as err:
        loop.move_to(0.0)
    assert str(err.value) == NOT_HOMED
    with pytest.raises(MotionRefused, match='not homed'):
        loop.set_setpoint(0.0)
    with pytest.raises(MotionRefused, match='not homed'):
        loop.send_trajectory([0.01, 0.02], [0.8e-3, 0.8e-3])
    loop.stop_motion()                       # allowed
    loop.set_enabled(False)
    loop.set_enabled(True)
    assert loop.snapshot().mode == MODE_HOLDING


def test_home_is_refused_while_moving_and_for_bad_input():
    loop, _ = make_loop(require_homing=False)
    loop.move_to(0.5e-3)
    loop.step(100)
    with pytest.raises(MotionRefused, match='axis is moving'):
        loop.home(1, SETTINGS)
    with pytest.raises(ParameterError, match='direction'):
        loop.home(0, SETTINGS)
    with pytest.raises(ParameterError, match='exceeds the axis limit'):
        loop.home(1, HomingSettings(velocity=2e-3))
    with pytest.raises(ParameterError, match='must be > 0'):
        HomingSettings(max_travel=0.0)


def test_stopping_the_loop_ends_homing_and_a_restart_holds():
    loop, backend = make_loop(start=0.0)
    loop.home(1, SETTINGS)
    loop.step(500)
    loop.stop()
    assert backend.lifecycle_state == 'inactive'
    snap = loop.step(200)                   # activates again and holds where it is
    assert snap.homing.phase == FAILED and snap.homing.message == 'axis loop stopped'
    assert snap.mode == MODE_HOLDING and not snap.homed and backend.zero == 0.0


@pytest.mark.parametrize('direction, switches, words', [
    (1, (-1.0, 0.9e-3), 'the + limit switch was reached'),
    (-1, (0.7e-3, 1.0), 'the - limit switch was reached'),
])
def test_a_limit_switch_before_the_mark_ends_homing_stopped_and_unhomed(direction, switches,
                                                                        words):
    params = AxisParameters()
    index = 1e-3 if direction > 0 else 0.5e-3
    backend = SimulatedBackend(params, seed=2, initial_position=0.8e-3, index_position=index,
                               limit_switches=switches)
    loop = AxisLoop(backend, params, LoopLimits(), name='x', require_homing=True)
    loop.step(20)
    loop.home(direction, SETTINGS)
    run_until_done(loop)
    snap = loop.snapshot()
    assert snap.homing.phase == FAILED and words in snap.homing.message, snap.homing
    assert not snap.homed and backend.zero == 0.0
    loop.step(500)
    # it held just past the switch (v^2 / 2a = 10 um at 1 mm/s, 0.05 m/s^2), not at the mark
    beyond = (backend.true_position - switches[0 if direction < 0 else 1]) * direction
    assert 0.0 <= beyond < 15e-6
    assert loop.snapshot().mode == MODE_HOLDING


def stop_past_the_switch(batch_period, switch=0.9e-3):
    """Home towards a + switch in batches of ``batch_period``; how far past it the axis held."""
    params = AxisParameters()
    backend = SimulatedBackend(params, seed=2, initial_position=0.8e-3, index_position=1e-3,
                               limit_switches=(-1.0, switch))
    loop = AxisLoop(backend, params, LoopLimits(), name='x', require_homing=True,
                    batch_period=batch_period)
    per_batch = max(1, int(round(batch_period * params.sample_rate)))
    loop.step(per_batch)
    loop.home(1, SETTINGS)
    for _ in range(int(1.0 / batch_period)):
        snap = loop.step(per_batch)
        if snap.homing.done:
            break
    assert snap.homing.phase == FAILED and 'the + limit switch' in snap.homing.message
    loop.step(5000)
    return backend.true_position - switch


@pytest.mark.parametrize('batch_period', [2e-3, 5e-3, 10e-3])
def test_the_search_stops_as_promptly_at_a_switch_with_long_batches(batch_period):
    """The switch is looked at every HOMING_STEP, not once a batch: the same stop at any."""
    promptest = stop_past_the_switch(1e-4)   # a batch of one sample: the switch every sample
    assert 0.0 < promptest < 15e-6
    # at most one step of travel (1 um at 1 mm/s) further; once a batch it would be 10 um
    # for 10 ms batches
    assert 0.0 <= stop_past_the_switch(batch_period) - promptest \
        <= SETTINGS.velocity * HOMING_STEP + 1e-8
