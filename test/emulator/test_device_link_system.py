"""
The host link against the installed emulator as a process, over real UDP on 127.0.0.1.

Functional checks run the emulator in lockstep (deterministic whatever the machine load);
the late-command check in realtime. Timing figures are printed
by tools/bench_device_link.py, not asserted here.
"""
import concurrent.futures
import time

from numpy.testing import assert_allclose
from piezoworm_ros.core.control.controller import CompositeController, controller_step
from piezoworm_ros.core.device import protocol as dp
from piezoworm_ros.core.device.link import ChannelConfig, DeviceLink, DeviceLinkError
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.emulator.process import EmulatorProcess
import pytest
from support.devices import EMULATOR
from support.waiting import wait_until

pytestmark = [pytest.mark.system, pytest.mark.timeout(120)]

# Lockstep: the watchdog counts wall-clock time, which a shared machine stretches; generous
# timeouts keep the functional checks about function.
LOCKSTEP_WATCHDOG = 0.5
SAMPLE_TIMEOUT = 1.0


@pytest.fixture(scope='module')
def controller_compiled():
    params = AxisParameters()
    c = CompositeController(params.regulator, params.supervisor, params.sample_time)
    controller_step(c.state.copy(), c.params, 0.0, 0.0)
    return params


def emulator(*args):
    assert EMULATOR, 'piezoworm_device_emulator is not installed (make setup)'
    return EmulatorProcess(list(args), executable=EMULATOR)


def armed_link(emu, channel='x', watchdog=LOCKSTEP_WATCHDOG, sample_timeout=SAMPLE_TIMEOUT):
    link = DeviceLink('127.0.0.1', emu.port, channel, connect_timeout=5.0,
                      sample_timeout=sample_timeout)
    try:
        link.open()
        link.configure(ChannelConfig(watchdog_timeout=watchdog))
        link.clear_fault()
        link.arm()
    except DeviceLinkError as exc:   # what the device was doing meanwhile
        raise DeviceLinkError(f'{exc}; {emu.describe()}') from exc
    return link


def run_closed_loop(link, params, ticks, offset=1e-6):
    """Hold, then a step of ``offset``; returns the last reading (m) and the sample count."""
    c = CompositeController(params.regulator, params.supervisor, params.sample_time)
    cpm = link.info.counts_per_metre
    sample = link.read_sample()
    start = sample.encoder_count / cpm
    for i in range(ticks):
        reference = start + (offset if i >= 100 else 0.0)
        ext, clamp = controller_step(c.state, c.params, reference, sample.encoder_count / cpm)
        link.send_command(ext, clamp)
        sample = link.read_sample()
    return sample.encoder_count / cpm - start


def test_handshake_reports_the_device(controller_compiled):
    with emulator('--pace', 'lockstep', '--channels', 'x,y') as emu:
        link = DeviceLink('127.0.0.1', emu.port, 'y', connect_timeout=5.0)
        info = link.open()
        assert info.channel_name == 'y' and info.channel_index == 1
        assert info.channel_count == 2 and info.index_support
        assert info.sample_rate == 10_000.0 and info.counts_per_metre == pytest.approx(1e8)
        assert info.protocol_version == dp.PROTOCOL_VERSION
        assert info.layout_hash == dp.LAYOUT_HASH and info.firmware == '2.0.0'
        assert emu.wait_for('hello', channel='y', result='ok')
        link.close()


def test_closed_loop_step_over_the_link(controller_compiled):
    with emulator('--pace', 'lockstep', '--channels', 'x') as emu:
        link = armed_link(emu)
        moved = run_closed_loop(link, controller_compiled, 3000)
        assert_allclose(moved, 1e-6, atol=30e-9)
        c = link.counters
        assert c.samples == 3001 and c.commands == 3000
        assert c.crc_errors == c.malformed == c.foreign == c.duplicates == 0
        assert c.sequence_gaps == 0 and c.late_commands == 0
        assert link.round_trips.count > 2000
        state = emu.report('x')
        assert state['armed'] and state['late_commands'] == 0
        assert_allclose(state['position_m'], moved, atol=30e-9)


@pytest.mark.parametrize('option, value, words', [
    ('--layout-hash', '0x12345678', ['layout hash 0x12345678', f'{dp.LAYOUT_HASH:#010x}']),
    ('--protocol-version', '1', ['protocol version 1', f'speaks version {dp.PROTOCOL_VERSION}']),
])
def test_version_or_layout_mismatch_is_refused_naming_both(option, value, words):
    with emulator('--pace', 'lockstep', option, value) as emu:
        link = DeviceLink('127.0.0.1', emu.port, 'x', connect_timeout=5.0)
        with pytest.raises(DeviceLinkError, match='protocol mismatch') as info:
            link.open()
        for w in words:
            assert w in str(info.value)
        assert emu.wait_for('hello', result='protocol version or layout mismatch')


def test_unknown_channel_and_no_device_are_refused_with_a_remedy():
    with emulator('--pace', 'lockstep', '--channels', 'x') as emu:
        with pytest.raises(DeviceLinkError, match="no channel named 'z'.*device.channel"):
            DeviceLink('127.0.0.1', emu.port, 'z', connect_timeout=5.0).open()
        port = emu.port
    with pytest.raises(DeviceLinkError, match='no answer from the device.*device.port'):
        DeviceLink('127.0.0.1', port, 'x', connect_timeout=0.3).open()


def test_only_the_session_host_can_command(controller_compiled):
    with emulator('--pace', 'lockstep', '--channels', 'x') as emu:
        owner = armed_link(emu)
        intruder = DeviceLink('127.0.0.1', emu.port, 'x', connect_timeout=5.0)
        with pytest.raises(DeviceLinkError, match='armed by another host'):
            intruder.open()
        # a raw COMMAND with a guessed token from another socket is dropped and counted
        import socket
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(('127.0.0.1', 0))
        for token in (0, 1, owner.token):
            s.sendto(dp.encode_command(0, token, 10, 0, 0, 0, 10.0, 10.0),
                     ('127.0.0.1', emu.port))
        s.close()
        moved = run_closed_loop(owner, controller_compiled, 500, offset=0.0)
        assert abs(moved) < 30e-9
        assert emu.report('x')['foreign_frames'] == 3


def test_watchdog_trips_without_commands_and_the_clamp_goes_to_zero(controller_compiled):
    with emulator('--pace', 'lockstep', '--channels', 'x') as emu:
        link = armed_link(emu, watchdog=0.05)
        sample = link.read_sample()
        link.send_command(5.0, 10.0)            # NU clamp engaged
        link.read_sample()
        mark = len(emu.events)
        with pytest.raises(DeviceLinkError, match='watchdog tripped'):
            while True:                          # the host stops commanding
                link.read_sample()
        trip = emu.wait_for('watchdog_trip', after=mark, channel='x')
        assert trip is not None and trip['since_last_command_ms'] >= 50.0
        state = emu.report('x')
        assert state['clamp_signal'] == 0.0 and not state['armed']
        assert sample.status & dp.STATUS_ARMED
        # the fault is latched: ARM is refused until CLEAR_FAULT
        with pytest.raises(DeviceLinkError, match='fault latched'):
            link.arm()
        link.clear_fault()
        link.arm()


def test_late_commands_are_counted_and_never_applied(controller_compiled):
    with emulator('--pace', 'realtime', '--channels', 'x') as emu:
        link = armed_link(emu, watchdog=0.5)
        link.read_sample()
        time.sleep(0.01)                          # 100 ticks later
        link.send_command(9.0, 0.0)               # for a tick long past
        time.sleep(0.01)
        state = emu.report('x')
        assert state['late_commands'] == 1
        assert state['extender_signal'] == 5.0   # the safe value, not 9 V
        link.read_sample()                        # the host reports the device's count
        assert link.counters.late_commands == 1


def test_hellos_retransmitted_while_the_device_is_busy_open_one_session():
    """
    A device that answers late gets the host's retransmitted HELLOs all at once.

    It must answer them with one session: the host takes the first HELLO_ACK it reads, and a
    later token would make every request after it foreign (no reply within the timeout).
    """
    with emulator('--pace', 'lockstep', '--channels', 'x') as emu:
        mark = len(emu.events)
        emu.command('busy 60000')             # the device reads nothing until 'busy 0'
        assert emu.wait_for('busy', after=mark) is not None
        link = DeviceLink('127.0.0.1', emu.port, 'x', connect_timeout=30.0)
        with concurrent.futures.ThreadPoolExecutor(1) as opening:
            opened = opening.submit(link.open)
            wait_until(lambda: link.counters.hellos_sent >= 3 or opened.done(), 20.0)
            assert link.counters.hellos_sent >= 3 and not opened.done()
            emu.command('busy 0')
            opened.result(timeout=20.0)
        link.configure(ChannelConfig(watchdog_timeout=LOCKSTEP_WATCHDOG))
        link.clear_fault()
        link.arm()
        state = emu.report('x')               # its event comes after every HELLO's
        hellos = [e for e in emu.events[mark:] if e.get('event') == 'hello']
        assert len(hellos) == link.counters.hellos_sent, hellos   # each one queued was read
        assert [e['repeated'] for e in hellos] == [False] + [True] * (len(hellos) - 1)
        assert state['foreign_frames'] == 0


def test_stall_of_50_ms_faults_the_link_and_trips_the_watchdog(controller_compiled):
    """Lockstep with a 30 ms watchdog: the 50 ms stall outlasts it whatever the load."""
    with emulator('--pace', 'lockstep', '--channels', 'x') as emu:
        link = armed_link(emu, watchdog=0.03, sample_timeout=0.03)
        for _attempt in range(5):     # a loaded machine may trip the watchdog by itself
            try:
                run_closed_loop(link, controller_compiled, 100, offset=0.0)
                break
            except DeviceLinkError:
                link.clear_fault()
                link.arm()
        mark = len(emu.events)
        emu.command('stall 50')
        with pytest.raises(DeviceLinkError, match='no SAMPLE .* 30 ms|watchdog'):
            while True:
                link.send_command(5.0, 10.0)
                link.read_sample()
        trip = emu.wait_for('watchdog_trip', after=mark, channel='x')
        assert trip is not None and trip['since_last_command_ms'] >= 30.0
        assert emu.report('x')['clamp_signal'] == 0.0


def test_killed_and_restarted_device_is_reported_and_reconnect_stays_disarmed(
        controller_compiled):
    emu = emulator('--pace', 'lockstep', '--channels', 'x')
    port = emu.port
    try:
        link = armed_link(emu, sample_timeout=0.1)
        first_boot = link.info.boot_id
        run_closed_loop(link, controller_compiled, 200, offset=0.0)
        emu.kill()
        t0 = time.monotonic()
        with pytest.raises(DeviceLinkError, match='not listening|no SAMPLE'):
            while True:
                link.send_command(5.0, 10.0)
                link.read_sample()
        assert time.monotonic() - t0 < 1.0
    finally:
        emu.kill()
    with emulator('--pace', 'lockstep', '--channels', 'x', '--port', str(port)) as emu:
        info = link.reconnect()
        assert link.rebooted and info.boot_id != first_boot
        assert not link.armed
        state = emu.report('x')
        assert not state['armed'] and state['fault'] == dp.FAULT_POWER_UP
        assert emu.wait_for('armed', timeout=0.5) is None


def test_dropped_and_corrupted_frames_are_counted_and_the_loop_keeps_tracking(
        controller_compiled):
    with emulator('--pace', 'lockstep', '--channels', 'x', '--drop', '0.05',
                  '--corrupt', '0.01', '--seed', '4') as emu:
        link = armed_link(emu)
        moved = run_closed_loop(link, controller_compiled, 3000)
        assert_allclose(moved, 1e-6, atol=30e-9)
        c = link.counters
        assert c.crc_errors > 0 and c.sequence_gaps > 0 and c.resent_commands > 0
        emu.command('report')
        assert emu.wait_for('bad_frames', timeout=3.0) is not None


def test_duplicated_and_reordered_frames_are_dropped(controller_compiled):
    with emulator('--pace', 'lockstep', '--channels', 'x', '--duplicate', '0.05',
                  '--reorder', '0.05') as emu:
        link = armed_link(emu)
        moved = run_closed_loop(link, controller_compiled, 2000)
        assert_allclose(moved, 1e-6, atol=30e-9)
        assert link.counters.duplicates > 0


def test_amplifier_fault_is_reported_and_blocks_clear_fault(controller_compiled):
    with emulator('--pace', 'lockstep', '--channels', 'x') as emu:
        link = armed_link(emu)
        run_closed_loop(link, controller_compiled, 100, offset=0.0)
        emu.command('amp_fault x')
        with pytest.raises(DeviceLinkError, match='amplifier fault'):
            while True:
                link.send_command(5.0, 10.0)
                link.read_sample()
        with pytest.raises(DeviceLinkError,
                           match="CLEAR_FAULT refused by the device: the fault's cause"):
            link.clear_fault()
        emu.command('amp_ok x')
        assert emu.wait_for('injected', what='amp_ok')
        link.clear_fault()
        link.arm()


def test_stuck_encoder_freezes_the_count(controller_compiled):
    with emulator('--pace', 'lockstep', '--channels', 'x') as emu:
        link = armed_link(emu)
        run_closed_loop(link, controller_compiled, 100, offset=0.0)
        emu.command('stuck x')
        assert emu.wait_for('injected', what='stuck')
        counts = set()
        for _ in range(300):
            link.send_command(8.0, 10.0)         # pushes the slide
            counts.add(link.read_sample().encoder_count)
        assert len(counts) <= 2                  # the count of before and after the latch
        assert abs(emu.report('x')['position_m']) > 100e-9


def test_index_mark_latches_when_the_slide_crosses_it(controller_compiled):
    with emulator('--pace', 'lockstep', '--channels', 'x', '--index-position',
                  '0.5e-6') as emu:
        link = armed_link(emu)
        cpm = link.info.counts_per_metre
        c = CompositeController(controller_compiled.regulator, controller_compiled.supervisor,
                                controller_compiled.sample_time)
        sample = link.read_sample()
        assert not sample.index_latched
        for i in range(2000):
            reference = min(i * 1e-9, 1e-6)
            ext, clamp = controller_step(c.state, c.params, reference, sample.encoder_count / cpm)
            link.send_command(ext, clamp)
            sample = link.read_sample()
        assert sample.index_latched
        assert sample.index_count == 50
