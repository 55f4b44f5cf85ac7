"""
DeviceStream (the streaming session of the link) against a scripted device (UDP, 127.0.0.1).

Checked: the start-up sequence and the loop settings it sends, a refused configuration, the
batches as the host reads them, the blocks and commands it sends, the batches that arrive
while a command waits (kept), a FAULT frame's reason on the batches after it.
"""
import dataclasses
import time

import numpy as np
from piezoworm_ros.core.axis.limits import LoopLimits
from piezoworm_ros.core.device import protocol as dp
from piezoworm_ros.core.device.link import DeviceLink, DeviceLinkError, DeviceStream
from piezoworm_ros.core.device.streaming import SetpointBlock, StreamSettings
from piezoworm_ros.core.model.params import AxisParameters
import pytest
from support.devices import ARMED, in_thread, ScriptedDevice, TOKEN

pytestmark = [pytest.mark.unit, pytest.mark.timeout(60)]

SETTINGS = StreamSettings(AxisParameters(), LoopLimits(max_velocity=2e-3), link_timeout=0.08,
                          hold_timeout=0.5, require_homing=True)


def batch(seq, first_tick, state=dp.STREAM_STREAMING, fault=dp.FAULT_NONE, **kw):
    """Return a SAMPLE_BATCH of ten ticks at 1 um + tick * 1 nm."""
    positions = tuple(1e-6 + (first_tick + i) * 1e-9 for i in range(dp.BATCH_TICKS))
    return dp.SampleBatch(batch_seq=seq, count=dp.BATCH_TICKS, stream_state=state,
                          fault_code=fault, loop_flags=dp.LOOP_ENABLED | dp.LOOP_HOMED,
                          first_tick=first_tick, buffer_end_tick=first_tick + 509,
                          last_block_seq=3, position=positions, setpoint=positions,
                          engaged_clamp=(1,) * dp.BATCH_TICKS, mode=(2,) * dp.BATCH_TICKS,
                          **kw)


def handshake(device):
    hello = device.receive().message
    assert isinstance(hello, dp.Hello)
    device.send(dp.HelloAck(dp.PROTOCOL_VERSION, dp.RESULT_OK, 1, 1, dp.LAYOUT_HASH, TOKEN,
                            hello.nonce, 7, 0x010203, 99, 10_000.0, 1e8, 'x'), session=0)


def open_stream(device):
    link = DeviceLink('127.0.0.1', device.port, 'x', connect_timeout=3.0, sample_timeout=0.3)
    checked = []
    stream = DeviceStream(link, checked.append)
    thread, box = in_thread(lambda: (stream.open(), stream.start_stream(SETTINGS)))
    handshake(device)
    return stream, thread, box, checked


@pytest.fixture
def streaming():
    device = ScriptedDevice()
    stream, thread, box, checked = open_stream(device)
    frame = device.receive()
    assert isinstance(frame.message, dp.StreamConfig)
    device.send(dp.StreamConfigAck(stream_state=dp.STREAM_SAFE))
    device.send(batch(1, 100, state=dp.STREAM_SAFE, fault=dp.FAULT_POWER_UP))   # before ARM
    for _ in range(2):    # CLEAR_FAULT, ARM
        frame = device.receive()
        while isinstance(frame.message, dp.Heartbeat):
            frame = device.receive()
        device.send(dp.Reply(frame.message.TYPE, dp.RESULT_OK, ARMED))
    thread.join(5.0)
    assert box and not isinstance(box[0], Exception), box
    assert len(checked) == 1 and checked[0].sample_rate == 10_000.0
    yield device, stream
    stream.close()
    device.sock.close()


def test_the_stream_config_carries_the_loop_and_the_timeouts():
    device = ScriptedDevice()
    stream, thread, box, _ = open_stream(device)
    config = device.receive().message
    params = SETTINGS.axis_parameters
    assert config.sample_rate == 10_000.0 and config.batch_ticks == dp.BATCH_TICKS
    assert config.require_homing == 1
    assert config.link_timeout_us == 80_000 and config.hold_timeout_us == 500_000
    assert config.regulator_gain == params.regulator.gain
    assert config.supervisor_upper_limit == params.supervisor.upper_limit
    assert config.limit_max_velocity == 2e-3
    field = 1 + [f.name for f in dataclasses.fields(dp.StreamConfig)].index('limit_max_velocity')
    device.send(dp.StreamConfigAck(result=dp.RESULT_BAD_CONFIG, field=field,
                                   text='limit_max_velocity: too fast'))
    thread.join(5.0)
    assert isinstance(box[0], DeviceLinkError)
    assert 'the device cannot run this loop (limit_max_velocity)' in str(box[0])
    assert 'too fast' in str(box[0])
    stream.close()
    device.sock.close()


def test_batches_after_the_arm_are_read_as_the_host_sees_them(streaming):
    device, stream = streaming
    n = dp.BATCH_TICKS
    device.send(batch(2, 110))
    device.send(batch(3, 110 + n))
    got = stream.receive(1.0)
    assert [b.seq for b in got] == [2, 3]    # the one from before ARM is dropped
    b = got[0]
    assert b.first_tick == 110 and b.last_tick == 109 + n and b.state == 'streaming'
    np.testing.assert_allclose(b.position, 1e-6 + np.arange(110, 110 + n) * 1e-9)
    assert b.engaged_clamp.dtype == np.uint8 and list(b.mode) == [2] * n
    assert b.homed and b.buffer_end_tick == 619 and b.last_block_seq == 3 and not b.fault
    assert stream.receive(0.05) == []


def test_blocks_and_commands_go_out_and_batches_during_a_command_are_kept(streaming):
    device, stream = streaming
    stream.send_block(SetpointBlock(4, 700, np.linspace(0.0, 1e-6, 50), replace=True))
    block = device.receive().message
    assert isinstance(block, dp.SetpointBlock)
    assert block.block_seq == 4 and block.first_tick == 700 and block.count == 50
    assert block.flags == dp.BLOCK_REPLACE
    assert block.positions[block.count - 1] == pytest.approx(1e-6)
    thread, box = in_thread(lambda: stream.command('home', -1, type(
        'S', (), {'velocity': 1e-3, 'acceleration': 1e-2, 'max_travel': 2e-3,
                  'home_offset': 0.0})()))
    command = device.receive().message
    assert command.command == dp.CMD_HOME and command.direction == -1
    assert command.args == (1e-3, 1e-2, 2e-3, 0.0)
    device.send(batch(2, 110))                            # while the command waits
    device.send(dp.StreamResult(command.request_id, dp.CMD_HOME, dp.RESULT_OK, 115, 7))
    thread.join(5.0)
    assert box == [7]
    assert [b.seq for b in stream.receive(0.5)] == [2]


def test_a_refused_command_says_why(streaming):
    device, stream = streaming
    thread, box = in_thread(lambda: stream.command('stop'))
    command = device.receive().message
    device.send(dp.StreamResult(command.request_id, dp.CMD_STOP, dp.RESULT_REFUSED, 0, 0,
                                'axis is disabled'))
    thread.join(5.0)
    assert isinstance(box[0], DeviceLinkError)
    assert str(box[0]) == ('STOP refused by the device: refused by the axis loop: '
                           'axis is disabled')


def test_a_fault_frame_gives_its_reason_to_the_batches_after_it(streaming):
    device, stream = streaming
    device.send(dp.Fault(dp.FAULT_LOOP, ARMED, 0, 'following error 3e-05 m'))
    device.send(batch(2, 110, state=dp.STREAM_SAFE, fault=dp.FAULT_LOOP))
    got = stream.receive(1.0)
    assert got[-1].state == 'safe'
    assert got[-1].fault.startswith("the device's axis loop faulted (following error 3e-05 m)")


def test_the_host_answers_each_batch_that_asks_and_else_keeps_the_link_alive(streaming):
    device, stream = streaming
    device.sock.setblocking(False)   # a datagram on the loopback is there when sent
    period = SETTINGS.link_timeout / 5
    now = [time.monotonic()]
    stream.link.clock = lambda: now[0]     # made-up time from here: the keepalive's clock

    def heartbeats(seconds):
        """Call keepalive every made-up ms for ``seconds``; return the HEARTBEATs' times."""
        times = []
        for _ in range(round(seconds * 1e3)):
            stream.keepalive()
            try:
                while True:
                    assert isinstance(device.receive().message, dp.Heartbeat)
                    times.append(now[0])
            except BlockingIOError:
                pass
            now[0] += 1e-3
        return times

    # a realtime device's batches: a HEARTBEAT when nothing went for link_timeout / 5
    device.send(batch(2, 110))
    assert [b.seq for b in stream.receive(1.0)] == [2]
    beats = heartbeats(10 * period)
    gaps = np.diff(beats)     # at the first made-up ms at least a period after the last
    assert len(beats) >= 9 and np.all((gaps > period - 1e-9) & (gaps < period + 1.5e-3)), gaps
    # a lockstep device's: each answered at once, once
    for seq in (3, 4):
        device.send(batch(seq, 110 + (seq - 2) * dp.BATCH_TICKS), flags=dp.FLAG_ACK_REQUEST)
        assert [b.seq for b in stream.receive(1.0)] == [seq]
        asked = now[0]
        assert heartbeats(0.5 * period) == [asked]
