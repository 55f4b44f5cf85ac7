"""
StreamingLoop against an in-process streaming device, on made-up time.

The fake device is what docs/device_protocol.md (section 9) asks of the firmware, kept
small: the core's AxisLoop on the simulated plant, stepped a batch at a time on its own tick
grid; setpoint blocks applied in sequence order as a streamed trajectory (late ones counted,
never applied); an underrun or a silent host stops it with the ramp and holds. Each
``service()`` of the host is one batch of the device, and the host's clock is the device's
time plus the link's delay.
"""
import math

import numpy as np
from piezoworm_ros.core.axis.device_loop import (HOLD_SETTLE, HOLD_SLEW, MARGIN_DECAY,
                                                 StreamingLoop)
from piezoworm_ros.core.axis.homing import HomingSettings
from piezoworm_ros.core.axis.interface import MODE_FAULT, MODE_HOLDING, MODE_MOVING
from piezoworm_ros.core.axis.limits import LoopLimits
from piezoworm_ros.core.axis.loop import AxisLoop
from piezoworm_ros.core.axis.reference import streamed_trajectory
from piezoworm_ros.core.axis.supervisor import MotionRefused
from piezoworm_ros.core.backends.sim import SimulatedBackend
from piezoworm_ros.core.device import streaming as st
from piezoworm_ros.core.device.protocol import TICK_SPEED_SPARE
from piezoworm_ros.core.device.streaming import DeviceBatch
from piezoworm_ros.core.errors import ParameterError, PiezowormError
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.core.planning.planner import PlanningError
import pytest

pytestmark = pytest.mark.unit

RATE = 10_000.0
TS = 1.0 / RATE
BATCH = 10
DELAY = 150e-6               # s, the link's delay of a batch
ROS_MINUS_CLOCK_NS = 1_700_000_000 * 10**9 + 123_456_789
TICK0 = 500_000              # the device's tick at its loop's sample 0 (it ran before)


class FakeClock:

    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


class FakeDevice:
    """A streaming device channel (see the module docstring); also the host's transport."""

    def __init__(self, clock, require_homing=False, start=0.0, index=1e-3,
                 link_timeout=0.05, hold_timeout=1.0):
        self.clock = clock
        params = AxisParameters()
        self.backend = SimulatedBackend(params, seed=3, initial_position=start,
                                        index_position=index)
        self.loop = AxisLoop(self.backend, params, LoopLimits(), name='x',
                             require_homing=require_homing)
        self.t0 = clock.t - TICK0 * TS        # host time of tick 0
        self.seq = 0
        self.applied = 0
        self.inbox = []
        self.outbox = []
        self.buffer_end = TICK0 - 1           # an empty queue ends before the next tick
        self.state = st.IDLE
        self.last_frame = clock.t
        self.link_timeout, self.hold_timeout = link_timeout, hold_timeout
        self.hold_since = math.nan
        self.events = []
        self.counts = {'late': 0, 'duplicate': 0, 'underruns': 0}
        self.drop_block = lambda block: False
        self.apply_delay = 0.0                # s a block takes to reach the device
        self.ack_lag = 0                      # batches the acknowledgements lag behind
        self.acks = []
        self.drop_batch = lambda seq: False
        self.silent = False
        self.hello_answer = None              # what a HELLO finds: None no answer, rebooted
        self.slip = 0.0                       # s its tick clock slipped (an emulator's)
        self.lateness = 0.0                   # s its batches run behind its grid (catching up)
        self.rate_error = 0.0                 # its crystal: a tick lasts TS (1 + rate_error)
        self.armed = False
        self.read_index = 0
        self.sent = []
        self.refused = 0
        self.notice = ''              # what a reconnect found (recover)
        self.rebooted_by = 0      # ticks the count restarted lower (a reboot)

    @property
    def tick(self):
        """Return the next tick the device runs."""
        return TICK0 + self.loop._k - self.rebooted_by

    # -- the transport --------------------------------------------------------------------
    def open(self):  # noqa: A003 (the transport's name)
        return None

    def start_stream(self, settings):
        self.settings = settings
        self.loop.step(BATCH)                 # armed: holds where it is
        self.armed = True

    def configure_stream(self, settings):
        self.settings = settings

    def stop_stream(self):
        self.armed = False
        self.events.append('disarmed')

    def send_block(self, block):
        self.sent.append(block)
        if not self.drop_block(block):
            self.inbox.append((self.clock.t + self.apply_delay, block))

    def command(self, name, *args):
        self.last_frame = self.clock.t
        self.events.append(name)
        value = 0
        if name == 'stop':
            self.loop.stop_motion()
            self.state = st.IDLE
        elif name == 'home':
            value = self.loop.home(*args).homing_id
            self.state = st.HOMING
        elif name in ('enable', 'disable'):
            self.loop.set_enabled(name == 'enable')
        self.buffer_end = self.tick - 1      # an empty queue ends before the next tick
        return value

    def receive(self, timeout):
        if not self.outbox:
            self.run(BATCH * TS)
        out, self.outbox = self.outbox, []
        if out:
            self.clock.t = max(self.clock.t, self.t0 + (out[-1].last_tick + 1) * TS
                               * (1 + self.rate_error) + DELAY
                               + out[-1].lateness)
        return out

    def keepalive(self):
        self.last_frame = self.clock.t

    def recover(self):
        self.loop.reset_fault()
        self.state = st.IDLE
        self.buffer_end = self.tick - 1      # an empty queue ends before the next tick
        self.inbox.clear()
        self.outbox.clear()
        self.last_frame = self.clock.t
        return self.notice

    def probe_rebooted(self):
        return self.hello_answer

    def diagnostics(self):
        return {}

    def close(self):
        pass

    # -- the device -----------------------------------------------------------------------
    def slip_clock(self, seconds):
        """Its tick clock slips: its ticks come ``seconds`` later from now on, and it says so."""
        self.t0 += seconds
        self.slip += seconds

    def run(self, seconds):
        """Run the device for ``seconds`` (its batches queue up for the host)."""
        for _ in range(int(round(seconds / (BATCH * TS)))):
            self._batch()

    def _apply(self):
        """Take the blocks that arrived by the device's rules (docs/device_protocol.md 9.4)."""
        arrived = [b for t, b in self.inbox if t <= self.clock.t]
        self.inbox = [(t, b) for t, b in self.inbox if t > self.clock.t]
        for block in arrived:
            self.last_frame = self.clock.t
            if block.seq <= self.applied:
                self.counts['duplicate'] += 1
                continue
            n = len(block.positions)
            if block.first_tick < self.tick:
                self.counts['late'] += 1      # never applied late
                continue
            queued = self.state == st.STREAMING and self.buffer_end >= self.tick
            ok = (self.state in (st.IDLE, st.STREAMING) and n > 0
                  and (not queued or (block.first_tick <= self.buffer_end + 1 if block.replace
                                      else block.first_tick == self.buffer_end + 1)))
            if ok:
                times = (block.first_tick + self.rebooted_by - TICK0 + np.arange(n)) * TS
                try:
                    self.loop.send_trajectory(times, block.positions,
                                              speed_spare=TICK_SPEED_SPARE)
                except PiezowormError:         # the join, the limits: refused, as a device
                    ok = False
            if not ok:
                self.refused += 1             # a hole before it, or a join refused
                continue
            self.applied = block.seq
            self.buffer_end = block.first_tick + n - 1
            self.state = st.STREAMING

    def _ack(self):
        self.acks.append(self.applied)
        return self.acks[max(0, len(self.acks) - 1 - self.ack_lag)]

    def _batch(self):
        now = self.t0 + self.tick * TS * (1 + self.rate_error)
        self.clock.t = max(self.clock.t, now)
        self._apply()
        silent_for = self.clock.t - self.last_frame
        if self.state in (st.STREAMING, st.IDLE) and silent_for > self.link_timeout:
            self.loop.stop_motion()
            self.state, self.hold_since = st.LINK_HOLD, self.clock.t
            self.events.append('link_hold')
        elif self.state == st.LINK_HOLD and self.clock.t - self.hold_since > self.hold_timeout:
            self.loop.trigger_fault('safe state')
            self.state = st.SAFE
            self.events.append('safe_state')
        snap = self.loop.step(BATCH)
        if self.state == st.STREAMING and self.tick > self.buffer_end + 1:
            self.loop.stop_motion()
            self.state = st.UNDERRUN
            self.counts['underruns'] += 1
            self.events.append('underrun')
        homing = snap.homing
        if self.state == st.HOMING and homing is not None and homing.done:
            self.state = st.IDLE
        block = self.loop.samples.read_since(self.read_index)
        self.read_index = block.first_index + len(block)
        self.seq += 1
        batch = DeviceBatch(
            self.seq, TICK0 + block.first_index - self.rebooted_by, block.position,
            block.setpoint, block.extender_signal, block.clamp_signal, block.engaged_clamp,
            block.mode, state=self.state,
            fault=snap.fault if self.state not in st.STREAM_FAULTS else '',
            buffer_end_tick=self.buffer_end, last_block_seq=self._ack(), homed=snap.homed,
            homing_phase=homing.phase if homing is not None else '',
            homing_id=homing.homing_id if homing is not None else 0,
            index_position=homing.index_position if homing is not None else math.nan,
            late_blocks=self.counts['late'], duplicate_blocks=self.counts['duplicate'],
            refused_blocks=self.refused, underruns=self.counts['underruns'],
            lateness=self.lateness, clock_slip=self.slip)
        if not self.silent and not self.drop_batch(self.seq):
            self.outbox.append(batch)


def make(require_homing=False, **device):
    clock = FakeClock()
    device = FakeDevice(clock, require_homing=require_homing, **device)
    loop = StreamingLoop(device, AxisParameters(), LoopLimits(), name='x', batch_ticks=BATCH,
                         require_homing=require_homing, clock=clock,
                         ros_minus_clock_ns=ROS_MINUS_CLOCK_NS)
    loop.start(thread=False)
    return loop, device, clock


def serve(loop, seconds, until=None):
    """Run the host for ``seconds`` of batches (or until ``until(snapshot)``)."""
    for _ in range(int(round(seconds / (BATCH * TS)))):
        loop.service()
        if until is not None and until(loop.snapshot()):
            return True
    return until is None


def test_the_stream_keeps_the_lookahead_queued_and_stamps_on_the_device_grid():
    loop, device, clock = make()
    serve(loop, 0.5)
    level = device.buffer_end - (device.tick - 1)
    assert 450 <= level <= 560, level
    assert device.state == st.STREAMING and device.counts == {'late': 0, 'duplicate': 0,
                                                              'underruns': 0}
    snap = loop.snapshot()
    assert snap.mode == MODE_HOLDING and not snap.fault and snap.running
    assert loop.counters.lost_batches == 0 and loop.counters.resent_blocks == 0
    # every tick in the ring, each stamped with the earliest its batch arrives (the end of
    # the batch on the device's grid plus the link's least delay)
    block = loop.samples.read_since(0)
    assert block.gap == 0 and len(block) == loop.samples.end_index
    last_tick = device.tick - 1
    expected_ns = ROS_MINUS_CLOCK_NS + round((device.t0 + (last_tick + 1) * TS + DELAY) * 1e9)
    assert abs(loop.time_ns(snap.index) - expected_ns) < 20_000
    ros_s, ros_ns = divmod(expected_ns, 10**9)
    assert loop.to_loop_time(ros_s, ros_ns) == pytest.approx(last_tick * TS, abs=20e-6)
    assert loop.stats().samples == loop.samples.end_index


def assert_setpoints_follow(loop, block, times, positions, n):
    """Assert that ``n`` of the block's setpoints from ``times[0]`` are the trajectory's."""
    profile = streamed_trajectory(times, positions, LoopLimits(), 'x')
    index_t0 = int(round(times[0] / TS)) - loop._tick_base
    inside = slice(index_t0, index_t0 + n)
    expected = profile.sample((loop._tick_base + np.arange(len(block)))[inside] * TS)[0]
    np.testing.assert_allclose(block.setpoint[inside], expected, atol=1e-12)
    return inside


def test_a_move_is_planned_here_streamed_and_settled_on_the_devices_readings():
    loop, device, _ = make()
    serve(loop, 0.05)
    ticket = loop.move_to(50e-6, None, 50e-9, 0.02)
    assert ticket.end_time > ticket.start_time > loop.snapshot().time
    assert serve(loop, 0.05, lambda s: s.mode == MODE_MOVING)
    assert serve(loop, 1.0, lambda s: s.move_settled and s.move_id == ticket.move_id)
    snap = loop.snapshot()
    assert abs(snap.position - 50e-6) <= 50e-9 and snap.mode == MODE_HOLDING
    assert device.counts['late'] == 0 and device.counts['underruns'] == 0
    assert abs(device.loop.snapshot().position - 50e-6) <= 50e-9


def test_a_streamed_trajectory_reaches_the_device_tick_for_tick():
    loop, device, _ = make()
    serve(loop, 0.05)
    t0 = loop.snapshot().time + 0.02
    times = t0 + np.arange(0, 0.3, 0.01)
    positions = 20e-6 * np.sin(2 * np.pi * 2 * (times - t0))
    loop.send_trajectory(times, positions)
    serve(loop, 0.4)
    block = loop.samples.read_since(0)
    ticks = device.loop.samples.read_since(0)
    # the device followed exactly what the host sampled, on the same ticks
    inside = assert_setpoints_follow(loop, block, times, positions, 2900)
    assert np.max(np.abs(block.error[inside])) < 1e-6
    assert len(ticks) >= len(block)
    assert device.counts['late'] == 0 and loop.counters.replaced_from == 1   # the splice


def test_chunks_that_begin_beyond_the_stream_are_appended_never_sent_twice():
    loop, device, _ = make()
    serve(loop, 0.05)
    t0 = loop.snapshot().time + 0.2
    times = t0 + np.arange(0, 0.61, 0.01)
    positions = 20e-6 * np.sin(2 * np.pi * 2 * (times - t0))
    loop.send_trajectory(times[:31], positions[:31])
    serve(loop, 0.25)                     # the first chunk plays; the next one is queued
    loop.send_trajectory(times[30:], positions[30:])
    serve(loop, 0.6)
    assert loop.counters.replaced_from == 0 and loop.counters.resent_blocks == 0
    firsts = [b.first_tick for b in device.sent]
    assert len(firsts) == len(set(firsts))   # every tick went once
    block = loop.samples.read_since(0)
    assert_setpoints_follow(loop, block, times, positions, 6000)
    assert device.counts['late'] == 0 and device.refused == 0


def test_a_stop_replaces_what_was_streamed_from_the_tick_it_takes_effect():
    loop, device, _ = make()
    serve(loop, 0.05)
    loop.move_to(1e-3)
    serve(loop, 0.1)
    moving_at = loop.snapshot().setpoint
    index = loop.stop_motion()
    assert serve(loop, 0.5, lambda s: s.mode == MODE_HOLDING)
    block = loop.samples.read_since(index)
    assert block.first_index == index and block.gap == 0
    steps = np.diff(block.setpoint)
    assert np.all(steps >= -1e-15)                   # it decelerates, never turns back
    assert steps[-1] == 0.0 and block.setpoint[-1] < 0.5e-3
    assert block.setpoint[-1] > moving_at
    assert device.counts['late'] == 0 and device.state == st.STREAMING


def test_lost_blocks_are_resent_and_the_device_never_runs_dry():
    loop, device, _ = make()
    dropped = set()

    def drop(block):
        if 5 <= block.seq <= 7 and block.seq not in dropped:   # mid-move
            dropped.add(block.seq)
            return True
        return False
    device.drop_block = drop
    loop.move_to(100e-6)
    assert serve(loop, 1.0, lambda s: s.move_settled)
    assert dropped == {5, 6, 7}
    assert 3 <= loop.counters.resent_blocks <= 3 + 10
    assert device.counts['underruns'] == 0 and device.counts['late'] == 0
    assert not loop.snapshot().fault


def test_a_splice_the_device_passed_unapplied_is_streamed_again_from_the_margin():
    loop, device, _ = make()
    serve(loop, 0.05)
    lost = []

    def drop(block):   # the trajectory's REPLACE block and its resends: its tick passes
        if block.replace and not lost:
            lost.append(block.seq)
        return block.seq in lost
    device.drop_block = drop
    t0 = loop.snapshot().time + 0.04   # after the second splice, before the queue ends
    times = t0 + np.arange(0, 0.3, 0.01)
    positions = 20e-6 * np.sin(2 * np.pi * 2 * (times - t0))
    loop.send_trajectory(times, positions)
    serve(loop, 0.4)
    assert lost and loop.counters.missed_blocks == 1, loop.counters
    assert device.counts['underruns'] == 0 and device.refused > 0
    assert not loop.snapshot().fault
    # the device played the whole trajectory, spliced again while it still held
    block = loop.samples.read_since(0)
    assert_setpoints_follow(loop, block, times, positions, 2900)
    # the next splice lands further ahead; after a quiet while the margin comes back
    assert loop.margin_ticks == 2 * loop.base_margin_ticks
    serve(loop, MARGIN_DECAY + 0.1)
    assert loop.margin_ticks == loop.base_margin_ticks


def test_a_device_that_ran_late_and_caught_up_gets_its_splice_ahead_of_its_tick():
    loop, device, clock = make()
    serve(loop, 1.0)                      # on time: the earliest grid is known
    late = 0.05
    device.t0 += late                     # the device falls behind its own grid ...
    serve(loop, 2.0)                      # ... long enough for the model to follow it late
    device.t0 -= late                     # it runs its missed ticks back to back
    device.run(late)
    loop.move_to(50e-6)                   # spliced before the host saw the caught-up ticks
    assert serve(loop, 1.0, lambda s: s.move_settled)
    assert device.counts['late'] == 0 and loop.counters.missed_blocks == 0, device.counts
    assert device.counts['underruns'] == 0 and not loop.snapshot().fault


def stamp_error(loop, device):
    """Return the newest sample's stamp minus its arrival on the device's grid (s)."""
    last_tick = device.tick - 1
    expected_ns = ROS_MINUS_CLOCK_NS + round((device.t0 + (last_tick + 1) * TS + DELAY) * 1e9)
    return (loop.time_ns(loop.snapshot().index) - expected_ns) * 1e-9


def test_batches_a_device_sent_late_and_said_so_stay_stamped_on_its_grid():
    loop, device, _ = make()
    serve(loop, 1.0)
    for k in range(200):                  # 2 s running further behind, up to 19.9 ms
        device.lateness = k * 1e-4
        serve(loop, 0.01)
    assert abs(loop.model.drift) < 2e-6, loop.model.drift
    assert abs(stamp_error(loop, device)) < 50e-6
    device.lateness = 0.0                 # caught up
    serve(loop, 0.5)
    assert abs(stamp_error(loop, device)) < 50e-6
    assert loop.model.restarts == 0 and not loop.snapshot().fault


def test_a_drifting_device_is_stamped_on_its_ticks_at_the_nominal_period():
    loop, device, _ = make()
    device.t0 -= TICK0 * TS * 40e-6       # the same grid at TICK0, ticks 40 ppm long
    device.rate_error = 40e-6
    serve(loop, 12.0)
    assert loop.model.drift == pytest.approx(40e-6, abs=5e-6)
    # the stamps follow the device's ticks; the period is the nominal one, so that a window
    # of ROS time counts its samples whatever the model's drift is uncertain by
    last_tick = device.tick - 1
    arrival = device.t0 + (last_tick + 1) * TS * (1 + 40e-6) + DELAY
    assert abs(loop.time_ns(loop.snapshot().index) * 1e-9 - ROS_MINUS_CLOCK_NS * 1e-9
               - arrival) < 50e-6
    assert loop.samples.sample_period == TS
    first = loop.time_ns(loop.snapshot().index - 2 * BATCH + 1)
    serve(loop, loop.take_period)         # the next take's stamps join the last ones'
    assert abs(loop.time_ns(loop.snapshot().index - 2 * BATCH + 1) - first
               - round(loop.take_period * 1e9)) < 100


def test_a_device_whose_clock_slipped_is_stamped_on_its_new_grid_without_a_jump():
    loop, device, _ = make()
    serve(loop, 1.0)
    stamps = [loop.time_ns(loop.snapshot().index)]
    device.slip_clock(0.03)
    for _ in range(60):                   # 0.6 s
        serve(loop, 0.01)
        stamps.append(loop.time_ns(loop.snapshot().index))
    # the stamps catch up at HOLD_SLEW of host time: no jump, never back (each step is
    # 10 ms of ticks; the host waited 40 ms for the first one after the slip)
    steps = np.diff(stamps) * 1e-9
    assert np.all(steps > 0) and np.max(steps) <= 0.01 + HOLD_SLEW * 0.04 + 1e-5, steps.max()
    assert abs(stamp_error(loop, device)) < 100e-6   # not 30 ms early
    assert not loop.snapshot().fault and device.counts['late'] == 0


def test_chunks_of_a_stream_join_across_a_clock_slip_and_the_stamps_follow_once_it_ends():
    loop, device, _ = make()
    serve(loop, 0.5)
    velocity, rise = 0.8e-3, 0.05         # m/s (about the stage's approach), s
    ros0 = loop.time_ns(loop.snapshot().index) * 1e-9 + 0.03

    def chunk(k):                         # 50 ms of a smooth ramp in ROS time, mapped now
        ros = ros0 + k * 0.05 + np.arange(0, 0.0501, 0.005)
        sec = ros[0] // 1
        loop_times = [loop.to_loop_time(int(sec), int(round((r - sec) * 1e9))) for r in ros]
        age = ros - ros0
        loop.send_trajectory(loop_times, velocity * (age - rise * (1 - np.exp(-age / rise))))
    chunk(0)
    serve(loop, 0.02)
    for k in range(1, 12):
        if k == 4:
            device.slip_clock(0.005)      # mid-stream
        chunk(k)                          # refused (PlanningError) if a join jumped
        serve(loop, 0.05)
    # the mapping stayed as it was while the axis moved: the stamps stay on the chunks' grid
    error = stamp_error(loop, device)
    assert abs(error + 5e-3) < 2e-5, error
    assert not loop.snapshot().fault and device.counts['underruns'] == 0
    serve(loop, HOLD_SETTLE + 0.5)        # the stream ended: held a while, the stamps catch up
    assert abs(stamp_error(loop, device)) < 1e-4


def test_chunks_at_the_speed_limit_join_while_the_model_finds_a_drift():
    loop, device, _ = make()
    device.t0 -= TICK0 * TS * 40e-6       # ticks 40 ppm long: a drift from 5 s of arrivals
    device.rate_error = 40e-6
    serve(loop, 3.0)
    assert loop.model.drift == 0.0
    velocity = loop.limits.max_velocity
    ros0 = loop.time_ns(loop.snapshot().index) * 1e-9 + 0.1

    def chunk(k):                         # 50 ms, 1 ms points, mapped now: up to the speed
        ros = ros0 + k * 0.05 + np.arange(0, 0.0505, 0.001)   # limit in 0.1 s, then on it
        sec = ros[0] // 1
        loop_times = [loop.to_loop_time(int(sec), int(round((r - sec) * 1e9))) for r in ros]
        age = ros - ros0
        loop.send_trajectory(loop_times, velocity * np.where(age < 0.1, age ** 2 / 0.2,
                                                             age - 0.05))
    for k in range(60):                   # 3 s: the model's drift goes from 0 to 40 ppm
        chunk(k)                          # refused (PlanningError) if a join sped up
        serve(loop, 0.05)
    assert loop.model.drift == pytest.approx(40e-6, abs=10e-6)
    assert device.refused == 0 and device.counts['underruns'] == 0
    assert not loop.snapshot().fault


def test_a_ros_time_just_mapped_keeps_the_mapping_still_while_the_axis_holds():
    loop, device, _ = make()
    serve(loop, HOLD_SETTLE + 0.2)        # held long enough: steps are taken up at once
    sec, nanosec = divmod(loop.time_ns(loop.snapshot().index), 10**9)
    loop.to_loop_time(sec, nanosec)       # a chunk's times, mapped in the node's thread
    device.slip_clock(0.005)              # then the clock model steps 5 ms
    serve(loop, 0.05)                     # the command would reach the stream by now
    assert stamp_error(loop, device) < -5e-3 + 1e-4   # the chunk's grid: unchanged
    serve(loop, HOLD_SETTLE)              # nothing mapped for a while: back on the model
    assert abs(stamp_error(loop, device)) < 1e-4


def test_blocks_acknowledged_late_are_not_resent():
    loop, device, _ = make()
    device.apply_delay = 1e-3             # slow paths both ways, nothing lost
    device.ack_lag = 8
    loop.move_to(100e-6)
    assert serve(loop, 1.0, lambda s: s.move_settled)
    assert loop.counters.resent_blocks == 0 and device.counts['duplicate'] == 0
    assert device.counts['underruns'] == 0 and device.counts['late'] == 0


def test_lost_batches_are_gaps_counted_and_marked():
    loop, device, _ = make()
    device.drop_batch = lambda seq: seq in (40, 41, 42)
    serve(loop, 0.1)
    assert loop.counters.lost_batches == 3 and loop.stats().skipped_samples == 3 * BATCH
    gaps, since = 0, 0
    while True:
        block = loop.samples.read_since(since)
        if not len(block):
            break
        gaps += block.gap
        since = block.first_index + len(block)
    assert gaps == 3 * BATCH
    assert not loop.snapshot().fault


def test_a_host_stall_runs_the_device_dry_it_holds_and_the_host_faults_until_reset():
    loop, device, _ = make(link_timeout=1.0)
    loop.move_to(1e-3)
    serve(loop, 0.05)
    device.run(0.2)                       # the host stalls: the device runs on, dry
    assert device.events[-1] == 'underrun'
    serve(loop, 0.02)
    snap = loop.snapshot()
    assert snap.mode == MODE_FAULT and 'underrun' in snap.fault
    with pytest.raises(MotionRefused, match='underrun'):
        loop.move_to(0.0)
    held = device.loop.snapshot().setpoint
    serve(loop, 0.1)                      # nothing streams: the device keeps holding
    assert device.loop.snapshot().setpoint == held
    assert 'fault reset' in loop.reset_fault()
    serve(loop, 0.1)
    snap = loop.snapshot()
    assert not snap.fault and snap.mode == MODE_HOLDING
    assert snap.setpoint == pytest.approx(held, abs=1e-12)
    assert device.state == st.STREAMING
    loop.move_to(0.0)
    assert serve(loop, 2.0, lambda s: s.move_settled)


def test_homing_runs_on_the_device_and_the_host_holds_where_it_ends():
    loop, device, _ = make(require_homing=True, start=0.8e-3, index=1e-3)
    serve(loop, 0.02)
    with pytest.raises(MotionRefused, match='not homed'):
        loop.move_to(0.0)
    ticket = loop.home(1, HomingSettings(velocity=1e-3, acceleration=1e-2))
    serve(loop, 0.01)
    assert loop.snapshot().homing.homing_id == ticket.homing_id
    assert loop.snapshot().mode == MODE_MOVING and device.state == st.HOMING
    assert serve(loop, 2.0, lambda s: s.homing.done)
    snap = loop.snapshot()
    assert snap.homing.success and snap.homed, snap.homing
    assert snap.homing.index_position == pytest.approx(1e-3, abs=1e-9)
    assert 'home' in device.events
    serve(loop, 0.05)
    assert device.state == st.STREAMING and not loop.snapshot().fault
    loop.move_to(-10e-6)
    assert serve(loop, 1.0, lambda s: s.move_settled)
    assert device.loop.snapshot().position == pytest.approx(-10e-6, abs=50e-9)


def test_a_device_that_rebooted_faults_the_axis():
    loop, device, _ = make()
    serve(loop, 0.05)
    device.rebooted_by = 400_000          # its ticks start again from a lower count
    serve(loop, 0.01)
    assert loop.snapshot().fault == st.REBOOTED


def test_after_a_reboot_the_reset_streams_on_the_devices_new_ticks():
    loop, device, _ = make()
    serve(loop, 0.05)
    device.rebooted_by = 400_000
    serve(loop, 0.01)
    assert loop.snapshot().fault == st.REBOOTED
    device.notice = st.REBOOTED           # the reconnect saw a new boot id
    assert loop.reset_fault().endswith(f'({st.REBOOTED})')
    serve(loop, 0.1)
    assert not loop.snapshot().fault and device.state == st.STREAMING
    loop.move_to(10e-6)
    assert serve(loop, 1.0, lambda s: s.move_settled)
    block = loop.samples.read_since(loop.samples.end_index - 100)
    assert block.gap == 0 and len(block) == 100


def test_a_silent_device_faults_the_axis_with_the_reason():
    loop, device, _ = make()
    serve(loop, 0.05)
    device.silent = True
    serve(loop, 0.09)
    assert not loop.snapshot().fault      # a hiccup of the link: the device streams on
    serve(loop, 0.02)
    assert 'no sample batch from the device for 100 ms' in loop.snapshot().fault


def pause_machine(loop, device, clock, seconds, monkeypatch):
    """
    Stop host and device together for ``seconds`` (a paused VM), then let the host look first.

    The device's own time resumes with it; the host's first look after the pause finds
    nothing, as the device has not run yet.
    """
    clock.t += seconds
    device.t0 += seconds
    device.last_frame += seconds
    receive = device.receive
    monkeypatch.setattr(device, 'receive', lambda timeout: [])
    loop.service()
    monkeypatch.setattr(device, 'receive', receive)


def test_time_the_host_did_not_run_is_not_the_devices_silence(monkeypatch):
    loop, device, clock = make()
    serve(loop, 0.05)
    device.silent = True                  # from now on the device sends nothing
    pause_machine(loop, device, clock, 0.3, monkeypatch)
    assert not loop.snapshot().fault
    assert loop.counters.host_stalls == 1 and loop.counters.worst_host_stall >= 0.29
    serve(loop, 0.09)                     # silent while the host listens: 90 ms
    assert not loop.snapshot().fault
    serve(loop, 0.02)                     # beyond 100 ms of listening
    assert 'no sample batch from the device for 100 ms' in loop.snapshot().fault


def test_a_device_paused_with_the_host_streams_on_when_both_resume(monkeypatch):
    loop, device, clock = make()
    serve(loop, 0.05)
    pause_machine(loop, device, clock, 0.3, monkeypatch)
    serve(loop, 0.1)
    assert not loop.snapshot().fault and device.state == st.STREAMING
    assert loop.counters.lost_batches == 0 and loop.counters.host_stalls == 1


def test_a_link_hold_after_the_host_stalled_is_put_down_to_the_host(monkeypatch):
    """The host's thread stopped for 150 ms after a receive while the device ran on."""
    loop, device, clock = make()
    serve(loop, 0.05)
    receive = device.receive

    def stalled_receive(timeout):
        out = receive(timeout)
        device.run(0.15)                  # its batches wait in the socket, unread
        return out
    monkeypatch.setattr(device, 'receive', stalled_receive)
    loop.service()
    monkeypatch.setattr(device, 'receive', receive)
    assert not loop.snapshot().fault      # the silence was this thread's, not the device's
    serve(loop, 0.02)
    fault = loop.snapshot().fault
    # the queue ran dry (the lookahead, 50 ms) as the device's link timeout (50 ms) ran out
    assert ('underrun' in fault or 'link hold' in fault), fault
    assert "this host's stream thread did not run for 14" in fault, fault
    assert loop.counters.lost_batches == 0


def test_batches_are_taken_in_pairs_and_the_outputs_told_of_each_take():
    loop, device, _ = make()
    serve(loop, 0.01)
    assert loop.wait_for_batch(0.0)         # taken since the start
    assert not loop.wait_for_batch(0.0)     # told once
    index = loop.snapshot().index
    loop.service()                          # one batch: held for the next
    assert not loop.wait_for_batch(0.0) and loop.snapshot().index == index
    loop.service()
    assert loop.wait_for_batch(0.0) and loop.snapshot().index == index + 2 * BATCH
    assert loop.counters.batches == device.seq and loop.counters.lost_batches == 0


def test_a_batch_whose_next_is_late_or_lost_is_taken_alone():
    loop, device, clock = make()
    serve(loop, 0.01)
    loop.wait_for_batch(0.0)
    index = loop.snapshot().index
    device.silent = True
    loop.service()                          # nothing comes
    assert not loop.wait_for_batch(0.001) and loop.snapshot().index == index
    device.silent = False
    loop.service()                          # one batch, held
    device.drop_batch = lambda seq: True
    loop.service()                          # its next lost: held
    assert not loop.wait_for_batch(0.0)
    clock.t += 1.6 * BATCH * TS             # ... no longer than 1.5 batch periods
    loop.service()
    # taken alone: the batch lost while silent is a gap of its ticks before it
    assert loop.wait_for_batch(0.0) and loop.snapshot().index == index + 2 * BATCH
    assert loop.counters.lost_batches == 1
    device.drop_batch = lambda seq: False
    serve(loop, 0.02)
    # one lost while silent, two while dropped (the service after the clock's step ran one)
    assert loop.counters.lost_batches == 3 and loop.snapshot().index > index + 4 * BATCH


def test_a_device_that_went_silent_and_answers_a_hello_as_rebooted_faults_so():
    loop, device, _ = make()
    serve(loop, 0.05)
    device.silent = True                  # its session gone: no batches
    serve(loop, 0.11)
    assert 'no sample batch from the device' in loop.snapshot().fault
    device.hello_answer = True            # it answers a HELLO, with a new boot id
    serve(loop, 0.6)                      # the next probe
    assert loop.snapshot().fault == st.REBOOTED


def test_bad_commands_are_refused_before_they_reach_the_device():
    loop, device, _ = make()
    serve(loop, 0.02)
    with pytest.raises(PlanningError):
        loop.send_trajectory([1.0, 0.5], [0.0, 0.0])
    with pytest.raises(PlanningError, match='before now'):
        loop.send_trajectory([0.0, 0.001], [0.0, 0.0])
    with pytest.raises(ParameterError, match='shorter than a setpoint block'):
        StreamingLoop(device, AxisParameters(), LoopLimits(), lookahead=1e-3)
    loop.accepting = False
    with pytest.raises(MotionRefused, match='inactive'):
        loop.move_to(0.0)


def test_a_silent_host_gets_a_link_hold_then_the_safe_state_and_the_axis_says_so():
    loop, device, _ = make(link_timeout=0.02, hold_timeout=0.2)
    loop.move_to(1e-3)
    serve(loop, 0.05)
    device.run(0.3)                       # the host is silent (no block, no keepalive)
    assert device.events[-2:] == ['link_hold', 'safe_state']
    serve(loop, 0.01)
    snap = loop.snapshot()
    assert snap.mode == MODE_FAULT and 'link hold' in snap.fault
