"""The emulated device in streaming mode, in-process on its own ticks (no sockets waited on)."""
import dataclasses
import math

import numpy as np
from piezoworm_ros.core.device import protocol as dp
from piezoworm_ros.emulator import cli
from piezoworm_ros.emulator.commands import CommandInterpreter
from piezoworm_ros.emulator.device import DeviceEmulator
from piezoworm_ros.emulator.streaming import UNDERRUN_MARGIN_TICKS
import pytest

pytestmark = pytest.mark.unit

RATE = 10_000.0
HOST = ('127.0.0.1', 40001)
INDEX = 20e-6          # the index mark close by: a search of a fraction of a second


class Host:
    """A scripted host in front of a DeviceEmulator whose clock is its own tick count."""

    def __init__(self, **config) -> None:
        self.events: list[dict] = []
        self.batches: list[dp.SampleBatch] = []
        self.frames: list[dp.Frame] = []
        self.dev = None
        self.dev = DeviceEmulator(['x'], port=0, clock=self._clock, emit=self.events.append,
                                  index_position=INDEX)
        self.dev.link.transmit = self._capture
        self.seq = 0
        self.ack = 0
        self.token = 0
        self.block_seq = 0
        self.connect(**config)

    def _clock(self) -> float:
        return self.dev.tick / RATE if self.dev is not None else 0.0

    def _capture(self, data: bytes, address) -> None:
        frame = dp.decode(data)
        self.ack = frame.seq
        self.frames.append(frame)
        if isinstance(frame.message, dp.SampleBatch):
            self.batches.append(frame.message)

    def send(self, message, session=None, address=HOST) -> dp.Frame | None:
        """Send ``message``; return the device's answer, if any."""
        self.seq += 1
        before = len(self.frames)
        frame = dp.Frame(message, 0, self.token if session is None else session, self.seq,
                         self.ack, self.dev.tick)
        self.dev._handle(dp.encode(frame), address)
        answers = [f for f in self.frames[before:]
                   if not isinstance(f.message, dp.SampleBatch)]
        return answers[-1] if answers else None

    def connect(self, **config) -> None:
        ack = self.send(dp.Hello(dp.PROTOCOL_VERSION, 0, dp.LAYOUT_HASH, 7, 'x'), session=0)
        self.token = ack.session
        self.boot_id = ack.message.boot_id
        # 2 ms batches: the tests below count in them (the batch size is not their subject)
        answer = self.send(dp.StreamConfig(**{'batch_ticks': 20, **config})).message
        assert answer.result == dp.RESULT_OK, answer
        self.arm()

    def arm(self) -> None:
        assert self.send(dp.ClearFault()).message.result == dp.RESULT_OK
        assert self.send(dp.Arm()).message.result == dp.RESULT_OK

    def run(self, ms: float, keep_alive: bool = True) -> None:
        """Run ``ms`` of device ticks; the host answers each run with a HEARTBEAT."""
        end = self.dev.tick + int(round(ms * RATE / 1e3))
        while self.dev.tick < end:
            self.dev.advance_batch()
            if keep_alive:
                self.send(dp.Heartbeat())

    def stream(self, first_tick: int, positions, flags_last: int = 0,
               replace: bool = False) -> None:
        """Send ``positions`` from ``first_tick`` in blocks; the last one gets ``flags_last``."""
        positions = list(positions)
        for i in range(0, len(positions), dp.BLOCK_TICKS):
            chunk = positions[i:i + dp.BLOCK_TICKS]
            flags = (dp.BLOCK_REPLACE if replace and i == 0 else 0) | \
                (flags_last if i + dp.BLOCK_TICKS >= len(positions) else 0)
            self.block_seq += 1
            self.send(dp.setpoint_block(self.block_seq, first_tick + i, chunk, flags))

    @property
    def last(self) -> dp.SampleBatch:
        return self.batches[-1]

    @property
    def slide(self) -> float:
        return self.dev.channels[0].plant.slide_position

    def setpoints(self) -> dict[int, float]:
        """Every tick's setpoint in the batches so far."""
        out = {}
        for b in self.batches:
            for i in range(b.count):
                out[b.first_tick + i] = b.setpoint[i]
        return out

    def named(self, event: str) -> list[dict]:
        return [e for e in self.events if e['event'] == event]

    def close(self) -> None:
        self.dev.link.close()


@pytest.fixture
def host():
    made = []

    def make(**config):
        h = Host(**config)
        made.append(h)
        return h
    yield make
    for h in made:
        h.close()


def _ramp(start: float, velocity: float, n: int) -> np.ndarray:
    return start + velocity * np.arange(1, n + 1) / RATE


def test_appended_blocks_are_the_setpoints_tick_for_tick(host):
    h = host()
    h.run(2)
    assert h.last.stream_state == dp.STREAM_IDLE
    first = h.dev.tick + 30
    target = _ramp(h.last.setpoint[h.last.count - 1], 5e-4, 300)
    h.stream(first, target, dp.BLOCK_END)
    assert h.last.last_block_seq == 0
    h.run(40)
    got = h.setpoints()
    assert [got[first + i] for i in range(300)] == pytest.approx(target, abs=1e-15)
    assert h.last.stream_state == dp.STREAM_IDLE and h.last.underruns == 0
    assert h.last.last_block_seq == h.block_seq and h.last.buffer_end_tick == first + 299
    assert abs(h.slide - target[-1]) < 0.2e-6


def test_replace_splices_from_its_first_tick(host):
    h = host()
    h.run(2)
    p0 = h.last.setpoint[h.last.count - 1]
    first = h.dev.tick + 30
    h.stream(first, _ramp(p0, 5e-4, 400), dp.BLOCK_END)
    h.run(5)
    splice = first + 100
    old = _ramp(p0, 5e-4, 400)
    new = old[99] + np.cumsum(np.linspace(5e-8, 0.0, 200))   # slows down to a stop
    h.stream(splice, new, dp.BLOCK_END, replace=True)
    h.run(60)
    got = h.setpoints()
    assert [got[first + i] for i in range(100)] == pytest.approx(old[:100], abs=1e-15)
    assert [got[splice + i] for i in range(200)] == pytest.approx(new, abs=1e-15)
    assert got[splice + 250] == pytest.approx(new[-1], abs=1e-15)   # held where it ended
    assert h.last.refused_blocks == 0 and h.last.late_blocks == 0


def test_a_late_block_is_never_applied_and_a_duplicate_is_ignored(host):
    h = host()
    h.run(5)
    p0 = h.last.setpoint[h.last.count - 1]
    late = dp.setpoint_block(1, h.dev.tick - 1, list(_ramp(p0, 5e-4, 50)))
    h.send(late)
    h.run(10)
    assert h.last.late_blocks == 1 and h.last.last_block_seq == 0
    assert set(h.setpoints().values()) == {p0}
    good = dp.setpoint_block(2, h.dev.tick + 20, list(_ramp(p0, 5e-4, 50)), dp.BLOCK_END)
    h.send(good)
    h.send(good)                                   # resent: safe
    h.run(10)
    assert h.last.duplicate_blocks == 1 and h.last.last_block_seq == 2
    h.send(late)                                   # an old number: a duplicate now
    assert h.dev.channels[0].stream.duplicate_blocks == 2
    h.run(3)
    assert [e['total'] for e in h.named('late_blocks')][-1:] in ([], [1])


def test_underrun_stops_with_the_ramp_and_holds(host):
    h = host()
    h.run(2)
    p0 = h.last.setpoint[h.last.count - 1]
    v = 1e-3
    first = h.dev.tick + 30
    target = _ramp(p0, v, 1000)                      # no END: the stream runs dry
    h.stream(first, target)
    h.run(150)
    [event] = h.named('underrun')
    assert event['stop_tick'] == first + 999 - UNDERRUN_MARGIN_TICKS + 1
    assert h.last.stream_state == dp.STREAM_UNDERRUN and h.last.underruns == 1
    got = h.setpoints()
    ticks = sorted(t for t in got if t >= event['stop_tick'])
    sp = np.array([got[t] for t in ticks])
    assert np.all(np.diff(sp) >= -1e-15)                         # no way back
    accel = 0.05                                                 # LoopLimits default
    assert sp[-1] - sp[0] <= v * v / (2 * accel) + v * 1e-3      # a ramp, not a run-on
    assert np.all(np.abs(np.diff(sp, 2)) * RATE * RATE <= accel * 1.01 + 1e-9)
    held = sp[-1]
    assert sp[-200:] == pytest.approx(held, abs=1e-15)           # holding
    before = h.slide
    refused = h.last.refused_blocks
    h.stream(h.dev.tick + 20, _ramp(held, v, 50), dp.BLOCK_END)
    h.run(100)
    assert abs(h.slide - before) < 1e-6                          # held under closed loop
    assert abs(h.slide - held) < 0.2e-6
    assert h.last.refused_blocks == refused + 1                  # until RESUME
    answer = h.send(dp.StreamCommand(1, dp.CMD_RESUME)).message
    assert answer.result == dp.RESULT_OK
    h.run(2)
    assert h.last.stream_state == dp.STREAM_IDLE


def test_silent_host_holds_after_link_timeout_then_goes_to_the_safe_state(host):
    h = host(hold_timeout_us=200_000)
    h.run(2)
    p0 = h.last.setpoint[h.last.count - 1]
    h.stream(h.dev.tick + 30, _ramp(p0, 5e-4, 5000))
    h.run(20)
    silent_from = h.dev.tick
    h.run(60, keep_alive=False)
    [hold] = h.named('link_hold')
    assert 0 <= hold['tick'] - silent_from - 500 <= 20                # within 2 ms of 50 ms
    assert h.last.stream_state == dp.STREAM_LINK_HOLD
    h.run(100, keep_alive=False)
    at_hold = h.slide
    h.run(60, keep_alive=False)
    assert abs(h.slide - at_hold) < 1e-6
    assert h.named('safe_state') == []
    h.run(60, keep_alive=False)
    [safe] = h.named('safe_state')
    assert 0 <= safe['tick'] - silent_from - 2500 <= 20
    b = h.last
    assert b.stream_state == dp.STREAM_SAFE and b.fault_code == dp.FAULT_HOLD_TIMEOUT
    assert b.clamp_signal[b.count - 1] == 0.0
    assert any(isinstance(f.message, dp.Fault) and f.message.code == dp.FAULT_HOLD_TIMEOUT
               for f in h.frames)
    # nothing moves until re-armed: blocks refused, ARM refused while the fault is latched
    still = h.slide
    h.stream(h.dev.tick + 20, [still] * 50, dp.BLOCK_END)
    assert h.send(dp.Arm()).message.result == dp.RESULT_FAULT_LATCHED
    h.run(50)
    assert abs(h.slide - still) < 1e-6 and h.last.stream_state == dp.STREAM_SAFE
    h.arm()
    h.run(5)
    assert h.last.stream_state == dp.STREAM_IDLE and h.last.fault_code == dp.FAULT_NONE


def test_reboot_needs_homing_again_and_homing_runs_on_the_device(host):
    h = host(require_homing=1)
    h.run(2)
    assert not h.last.loop_flags & dp.LOOP_HOMED
    p0 = h.last.setpoint[h.last.count - 1]
    h.stream(h.dev.tick + 20, _ramp(p0, 5e-4, 50), dp.BLOCK_END)
    h.run(5)
    assert h.last.refused_blocks == 1 and h.last.last_block_seq == 0
    result = h.send(dp.StreamCommand(1, dp.CMD_HOME, 1, (1e-4, 1e-2, 1e-3, 0.0))).message
    assert result.result == dp.RESULT_OK, result
    h.run(2)
    assert h.last.stream_state == dp.STREAM_HOMING and h.last.homing_id == result.value
    h.run(600)
    b = h.last
    assert b.homing_phase == dp.HOMING_HOMED and b.loop_flags & dp.LOOP_HOMED
    assert b.stream_state == dp.STREAM_IDLE and math.isfinite(b.homing_index_position)
    here = b.setpoint[b.count - 1]
    h.stream(h.dev.tick + 20, _ramp(here, 5e-4, 50), dp.BLOCK_END)
    h.run(10)
    assert h.last.last_block_seq == h.block_seq                     # homed: applied
    first_boot = h.boot_id
    CommandInterpreter(h.dev).command('reboot')
    assert h.named('reboot') and h.dev.channels[0].stream is None
    h.block_seq = 0
    h.connect(require_homing=1)
    assert h.boot_id != first_boot
    h.run(3)
    b = h.last
    assert b.batch_seq < 10 and not b.loop_flags & dp.LOOP_HOMED
    assert b.homing_phase == dp.HOMING_NONE
    h.stream(h.dev.tick + 20, [b.setpoint[b.count - 1]] * 50, dp.BLOCK_END)
    h.run(3)
    assert h.last.refused_blocks == 1


def test_rebooted_device_answers_with_a_new_boot_id_and_the_power_up_fault(host):
    h = host()
    first_boot = h.boot_id
    CommandInterpreter(h.dev).command('reboot')
    ack = h.send(dp.Hello(dp.PROTOCOL_VERSION, 0, dp.LAYOUT_HASH, 9, 'x'), session=0)
    assert ack.message.boot_id != first_boot
    h.token = ack.session
    assert h.send(dp.StreamConfig(batch_ticks=20)).message.result == dp.RESULT_OK
    assert h.send(dp.Arm()).message.result == dp.RESULT_FAULT_LATCHED
    h.run(2)
    assert h.last.fault_code == dp.FAULT_POWER_UP and h.last.stream_state == dp.STREAM_SAFE


def test_foreign_blocks_are_dropped_and_counted(host):
    h = host()
    h.run(2)
    p0 = h.last.setpoint[h.last.count - 1]
    block = dp.setpoint_block(1, h.dev.tick + 20, list(_ramp(p0, 5e-4, 50)), dp.BLOCK_END)
    h.send(block, session=h.token ^ 0x5A5A)                        # a foreign token
    h.send(block, address=('127.0.0.1', 40002))                    # another host, same token
    h.run(10)
    assert h.last.foreign_frames == 2 and h.last.last_block_seq == 0
    assert set(h.setpoints().values()) == {p0}


def test_starve_runs_the_stream_dry(host):
    h = host()
    h.run(2)
    p0 = h.last.setpoint[h.last.count - 1]
    h.stream(h.dev.tick + 30, _ramp(p0, 5e-4, 300))
    CommandInterpreter(h.dev).command('starve x 500')
    h.stream(h.dev.tick + 330, _ramp(p0 + 5e-4 * 300 / RATE, 5e-4, 300))   # ignored
    h.run(60)
    assert h.named('starve') and h.named('underrun')
    assert h.last.stream_state == dp.STREAM_UNDERRUN
    assert h.dev.starved_blocks == -(-300 // dp.BLOCK_TICKS)   # every block of the ramp


@pytest.mark.parametrize('change, result, field', [
    ({'sample_rate': 5000.0}, dp.RESULT_UNSUPPORTED, 'sample_rate'),
    ({'batch_ticks': dp.BATCH_TICKS + 1}, dp.RESULT_BAD_CONFIG, 'batch_ticks'),
    ({'link_timeout_us': 10}, dp.RESULT_BAD_CONFIG, 'link_timeout_us'),
    ({'supervisor_upper_limit': 1.0}, dp.RESULT_BAD_CONFIG, 'supervisor_upper_limit'),
    ({'limit_max_velocity': -1.0}, dp.RESULT_BAD_CONFIG, 'limit_max_velocity'),
    ({'regulator_gain': 0.0}, dp.RESULT_BAD_CONFIG, 'regulator_gain'),
])
def test_a_stream_config_the_device_cannot_run_is_refused_naming_the_field(
        host, change, result, field):
    h = host()
    answer = h.send(dp.StreamConfig(**change)).message
    names = [f.name for f in dataclasses.fields(dp.StreamConfig)]
    assert answer.result in (result, dp.RESULT_CHANNEL_BUSY)
    h.send(dp.Disarm())
    answer = h.send(dp.StreamConfig(**change)).message
    assert answer.result == result and names[answer.field - 1] == field, answer
    assert answer.text


@pytest.mark.parametrize('priority', ['-1', '100'])
def test_a_realtime_priority_out_of_range_is_refused_before_the_device_is_built(priority, capsys):
    assert cli.main(['--port', '0', '--realtime-priority', priority]) == 2
    assert '--realtime-priority must be in 0-99' in capsys.readouterr().err
