"""
DeviceLink against a scripted device in this process (UDP on 127.0.0.1, made-up ticks).

Checked: the handshake checks, and how each odd SAMPLE stream is counted.
"""
import dataclasses
import re
import time

from piezoworm_ros.core.device import protocol as dp
from piezoworm_ros.core.device.link import ChannelConfig, DeviceLink, DeviceLinkError
import pytest
from support.devices import in_thread, ScriptedDevice, TOKEN

pytestmark = [pytest.mark.unit, pytest.mark.timeout(60)]


@pytest.fixture
def armed():
    device = ScriptedDevice()
    link = DeviceLink('127.0.0.1', device.port, 'x', connect_timeout=3.0, sample_timeout=0.3)

    def start():
        info = link.open()
        link.configure(ChannelConfig())
        link.clear_fault()
        link.arm()
        return info
    thread, box = in_thread(start)
    device.answer_handshake()
    thread.join(5.0)
    assert box and not isinstance(box[0], Exception), box
    yield device, link, box[0]
    link.close()
    device.sock.close()


def test_handshake_gives_the_device_info(armed):
    _, link, info = armed
    assert info.firmware == '1.2.3' and info.device_id == 7 and info.boot_id == 99
    assert link.armed and link.token == TOKEN


def test_gaps_duplicates_foreign_and_crc_are_counted(armed):
    device, link, _ = armed
    n = device.seq                               # the handshake's last seq
    device.sample(1, seq=n + 1)
    assert link.read_sample().tick == 1
    device.sample(2, seq=n + 1)                  # duplicate seq: dropped
    device.sample(2, seq=n + 4, session=1234)    # another session: dropped
    bad = bytearray(dp.encode(dp.Frame(dp.Sample(), 0, TOKEN, n + 2, 0, 2)))
    bad[-1] ^= 1
    device.send(None, raw=bytes(bad))            # CRC failure
    device.sample(4, seq=n + 5, count=5)         # 3 frames lost (n+2..n+4), ticks 2-3 missed
    s = link.read_sample()
    assert (s.tick, s.encoder_count) == (4, 5)
    c = link.counters
    assert (c.duplicates, c.foreign, c.crc_errors) == (1, 1, 1)
    assert c.sequence_gaps == 3 and c.missed_ticks == 2 and c.samples == 2


def test_the_newest_waiting_sample_wins(armed):
    device, link, _ = armed
    for tick in (1, 2, 3):
        device.sample(tick)
    time.sleep(0.05)
    assert link.read_sample().tick == 3
    assert link.counters.stale_samples == 2


def test_a_resent_sample_is_answered_with_the_same_command(armed):
    device, link, _ = armed
    device.sample(5)
    link.read_sample()
    link.send_command(6.0, 10.0)
    first = device.receive()
    device.sample(5)                             # re-sent: the command was lost
    device.sample(6)
    assert link.read_sample().tick == 6
    again = device.receive()
    assert again.message == first.message == dp.Command(5, 6.0, 10.0)
    assert link.counters.resent_commands == 1


def test_a_sample_read_but_not_answered_is_returned_again(armed):
    device, link, _ = armed
    device.sample(8)
    assert link.read_sample().tick == 8
    device.sample(8)                             # lockstep re-send, nothing was answered
    assert link.read_sample().tick == 8


@pytest.mark.parametrize('status, fault, words', [
    (dp.STATUS_CONFIGURED | dp.STATUS_WATCHDOG_TRIPPED, dp.FAULT_WATCHDOG, 'watchdog tripped'),
    (dp.STATUS_CONFIGURED | dp.STATUS_AMPLIFIER_FAULT, dp.FAULT_AMPLIFIER, 'amplifier fault'),
    (dp.STATUS_CONFIGURED, dp.FAULT_POWER_UP, 'device rebooted: the axis must be homed again'),
])
def test_a_device_fault_ends_the_stream_with_its_reason(armed, status, fault, words):
    device, link, _ = armed
    device.sample(1, status=status, fault=fault)
    with pytest.raises(DeviceLinkError, match=words):
        link.read_sample()
    assert not link.armed


def test_silence_is_a_link_loss_with_a_remedy(armed):
    _, link, _ = armed
    with pytest.raises(DeviceLinkError, match='no SAMPLE from the device for 300 ms.*reset the '
                                              'fault'):
        link.read_sample()


def test_a_fault_frame_while_streaming_is_raised(armed):
    device, link, _ = armed
    device.send(dp.Fault(dp.FAULT_LIMIT, dp.STATUS_LIMIT_POSITIVE, 0, 'limit +'))
    with pytest.raises(DeviceLinkError, match='limit switch.*positive limit'):
        link.read_sample()


@pytest.mark.parametrize('ack, words', [
    (dp.HelloAck(1, dp.RESULT_VERSION_MISMATCH, 1, 1, 0xABCD, 0, 0, 1, 0, 1, 1e4, 1e8, 'x'),
     'speaks protocol version 1 \\(layout hash 0x0000abcd\\), this host speaks version 2'),
    (dp.HelloAck(dp.PROTOCOL_VERSION, dp.RESULT_CHANNEL_BUSY, 1, 1, dp.LAYOUT_HASH, 0, 0, 1,
                 0, 1, 1e4, 1e8, 'x'), 'armed by another host'),
])
def test_handshake_refusals_name_the_cause(ack, words):
    device = ScriptedDevice()
    link = DeviceLink('127.0.0.1', device.port, 'x', connect_timeout=3.0)
    thread, box = in_thread(link.open)
    hello = device.receive().message
    device.send(dataclasses.replace(ack, nonce=hello.nonce), session=0)
    thread.join(5.0)
    assert isinstance(box[0], DeviceLinkError), box
    assert re.search(words, str(box[0])), box[0]
    device.sock.close()
