"""
System tests: what the streaming device and the axis node do when the host side fails.

The installed axis node streams to the installed emulator in real time (``--pace realtime``)
with the default stream settings (``device.link_timeout`` 50 ms, ``device.hold_timeout``
1 s, ``device.stream_lookahead`` 50 ms), over real UDP and DDS. Each test breaks one thing
mid-profile and asserts what the device did (its JSON events, in device time) and what the
host reported (``~/state``): the node killed or stopped, the link cut, the stream starved,
the device rebooted, blocks from a second host.
"""
import signal
import socket
import time

from piezoworm_interfaces.msg import AxisState
from piezoworm_ros.core.device import protocol as dp
from piezoworm_ros.core.device.streaming import REBOOTED
import pytest
from support.streaming import sine_chunk, streaming_axis
from support.waiting import wait_until

pytestmark = [pytest.mark.system, pytest.mark.timeout(240)]

#: The documented defaults, in ms (docs/parameters.md)
LINK_TIMEOUT_MS = 50.0
HOLD_TIMEOUT_MS = 1000.0
#: ms the device's check adds to link_timeout at most: it checks between its batches (1 ms),
#: plus a batch of slack
CHECK_MS = 2.0
#: Not homed first: these tests are about the stream, not the zero
UNHOMED = {'require_homing': False}


def start_profile(peer, seconds=3.0):
    """Stream a sine of ``seconds`` around where x holds; return once x tracks it."""
    mark = len(peer.states)
    peer.trajectory.publish(sine_chunk(peer.states[-1].setpoint, lead=0.2, seconds=seconds))
    assert wait_until(lambda: any(s.mode == AxisState.MODE_TRACKING
                                  for s in peer.states[mark:]), 5.0), peer.states[-1:]
    time.sleep(0.3)                   # well inside the profile


def fault_reported(peer, words, timeout=5.0):
    """Wait for a state whose fault contains ``words``; return that fault."""
    found = wait_until(lambda: any(words in s.fault for s in peer.states[-20:]), timeout)
    assert found, [s.fault for s in peer.states[-3:]]
    return next(s.fault for s in reversed(peer.states) if words in s.fault)


def slide(emu):
    """Return the slide's position on the emulator (its own frame), m."""
    report = emu.report('x')
    assert report is not None, emu.describe()
    return report['position_m']


def assert_still(emu, seconds=0.5, within=10e-9):
    """Assert that the slide moves less than ``within`` in ``seconds``."""
    before = slide(emu)
    time.sleep(seconds)
    assert abs(slide(emu) - before) < within


@pytest.mark.parametrize('how', ['SIGKILL', 'SIGSTOP'])
def test_the_node_gone_mid_profile_the_device_holds_then_goes_safe(tmp_path, how):
    with streaming_axis(tmp_path, UNHOMED) as (emu, nodes, peer):
        start_profile(peer)
        mark = len(emu.events)
        sent = time.monotonic()
        nodes['x'].proc.send_signal(getattr(signal, how))
        link = emu.wait_for('link_hold', 2.0, after=mark, channel='x')
        assert link is not None, emu.events[mark:]
        wall_ms = (time.monotonic() - sent) * 1e3
        assert LINK_TIMEOUT_MS <= link['silent_ms'] <= LINK_TIMEOUT_MS + CHECK_MS, link
        # the stream may run dry (its lookahead is as long) just before: the first stop holds
        dry = emu.wait_for('underrun', 0.0, after=mark, channel='x')
        hold = dry if dry is not None and dry['tick'] < link['tick'] else link
        last_heard = link['tick'] - link['silent_ms'] * 10.0       # ticks of 0.1 ms
        held_after_ms = (hold['tick'] - last_heard) / 10.0
        print(f'{how}: held ({hold["event"]}) {held_after_ms:.1f} ms after the host\'s last '
              f'frame (device time); link_hold event {wall_ms:.1f} ms wall after the signal')
        assert held_after_ms <= LINK_TIMEOUT_MS + CHECK_MS, (dry, link)
        safe = emu.wait_for('safe_state', 5.0, after=mark, channel='x')
        assert safe is not None, emu.events[mark:]
        held_ms = (safe['tick'] - link['tick']) / 10.0
        assert HOLD_TIMEOUT_MS - CHECK_MS <= held_ms <= HOLD_TIMEOUT_MS + CHECK_MS, (hold, safe)
        # held under closed loop, then the safe state (clamp 0 V: the slide is let go, not
        # driven): under 1 um from where the hold began, then and after
        assert abs(safe['position_m'] - hold['slide_position_m']) < 1e-6, (hold, safe)
        time.sleep(0.5)
        assert abs(slide(emu) - hold['slide_position_m']) < 1e-6
        if how == 'SIGKILL':
            return
        nodes['x'].proc.send_signal(signal.SIGCONT)
        fault = fault_reported(peer, 'device')
        result = peer.move_to(peer.states[-1].setpoint + 10e-6)
        assert not result.success and 'fault' in result.message, result.message
        time.sleep(0.5)
        report = emu.report('x')
        assert report['stream_state'] == 'safe' and not report['armed'], report
        assert abs(report['position_m'] - hold['slide_position_m']) < 1e-6, report
        mark = len(emu.events)
        reset = peer.reset_fault()
        assert reset.success, reset.message
        assert wait_until(peer.holding, 5.0), (reset.message, peer.states[-1].fault,
                                               emu.events[mark:])
        print(f'SIGCONT: the axis reported {fault!r}; after ~/reset_fault: {reset.message}')


def test_the_link_cut_for_200_ms_the_device_holds_and_the_host_names_it(tmp_path):
    with streaming_axis(tmp_path, UNHOMED) as (emu, nodes, peer):
        start = len(emu.events)
        start_profile(peer)
        mark = len(emu.events)
        # a hold the device is already in gives no new link_hold: say so, not 'no hold'
        stopped = [e for e in emu.events[start:mark]
                   if e.get('event') in ('link_hold', 'underrun', 'safe_state')]
        assert not stopped, f'x stopped before the cut: {stopped}'
        emu.command('cut 200')
        hold = emu.wait_for('link_hold', 2.0, after=mark, channel='x')
        assert hold is not None, emu.events[mark:]
        assert hold['silent_ms'] <= LINK_TIMEOUT_MS + CHECK_MS, hold
        fault = fault_reported(peer, 'device')
        assert 'link' in fault, fault
        assert emu.wait_for('safe_state', 0.5, after=mark, channel='x') is None
        reset = peer.reset_fault()
        assert reset.success, reset.message
        assert wait_until(peer.holding, 5.0), peer.states[-1:]


def test_a_stream_run_dry_ramps_to_a_stop_and_the_axis_says_so(tmp_path):
    with streaming_axis(tmp_path, UNHOMED) as (emu, nodes, peer):
        start_profile(peer)
        mark = len(emu.events)
        emu.command('starve x 500')
        dry = emu.wait_for('underrun', 2.0, after=mark, channel='x')
        assert dry is not None, emu.events[mark:]
        fault = fault_reported(peer, 'underrun')
        assert 'holds under closed loop' in fault, fault
        assert emu.wait_for('link_hold', 0.3, after=mark, channel='x') is None
        assert_still(emu, within=50e-9)          # held under closed loop: encoder noise


def test_a_device_rebooted_mid_profile_faults_the_axis_and_needs_homing(tmp_path):
    with streaming_axis(tmp_path) as (emu, nodes, peer):
        homed = peer.home()
        assert homed.success, homed.message
        assert wait_until(lambda: peer.states[-1].homed, 5.0)
        start_profile(peer)
        emu.command('reboot')
        assert fault_reported(peer, 'rebooted') == REBOOTED
        reset = peer.reset_fault()
        assert reset.success, reset.message
        assert wait_until(peer.holding, 10.0), peer.states[-1:]
        assert peer.states[-1].homed is False
        result = peer.move_to(peer.states[-1].setpoint + 10e-6)
        assert 'not homed' in result.message, result.message


def test_blocks_from_a_second_host_are_dropped_and_counted_and_nothing_moves(tmp_path):
    with streaming_axis(tmp_path, UNHOMED) as (emu, nodes, peer):
        before = emu.report('x')
        intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            intruder.bind(('127.0.0.1', 0))
            for k in range(50):       # 100 um away, on ticks just ahead, a made-up token
                block = dp.SetpointBlock(block_seq=10_000 + k, count=dp.BLOCK_TICKS,
                                         first_tick=before['tick'] + 2_000 + 50 * k,
                                         positions=(before['position_m'] + 1e-4,)
                                         * dp.BLOCK_TICKS)
                intruder.sendto(dp.encode(dp.Frame(block, 0, 0xBAD, k + 1, 0, 0)),
                                ('127.0.0.1', emu.port))
        finally:
            intruder.close()
        assert wait_until(lambda: emu.report('x')['foreign_frames']
                          >= before['foreign_frames'] + 50, 5.0), emu.report('x')
        assert_still(emu, seconds=0.5, within=50e-9)
        assert peer.holding(), peer.states[-1]
