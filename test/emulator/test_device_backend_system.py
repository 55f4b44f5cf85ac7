"""
Backend ``device`` under the axis loop (ROS-free), and homing over the link.

Against the installed emulator as a process over UDP on 127.0.0.1.
"""
import time

from numpy.testing import assert_allclose
from piezoworm_ros.core.axis.homing import HomingSearch, HomingSettings
from piezoworm_ros.core.axis.interface import MODE_FAULT
from piezoworm_ros.core.axis.loop import AxisLoop
from piezoworm_ros.core.backends.device import DeviceBackend
from piezoworm_ros.core.control.controller import CompositeController, controller_step
from piezoworm_ros.core.device import protocol as dp
from piezoworm_ros.core.errors import BackendError
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.emulator.process import EmulatorProcess
import pytest
from support.devices import EMULATOR
from support.waiting import wait_until

pytestmark = [pytest.mark.system, pytest.mark.timeout(180)]

WATCHDOG = 0.5          # lockstep: the watchdog counts wall-clock time on a shared machine


def emulator(*args):
    assert EMULATOR, 'piezoworm_device_emulator is not installed (make setup)'
    return EmulatorProcess(['--pace', 'lockstep', '--channels', 'x', *args],
                           executable=EMULATOR)


def test_loop_holds_and_moves_on_the_device_and_disarms_at_stop():
    params = AxisParameters()
    with emulator() as emu:
        backend = DeviceBackend('127.0.0.1', emu.port, 'x', watchdog_timeout=WATCHDOG,
                                connect_timeout=1.5, sample_timeout=1.0)
        loop = AxisLoop(backend, params, name='x')
        loop.start()
        try:
            assert emu.wait_for('armed', channel='x')
            ticket = loop.move_to(5e-6)
            assert wait_until(lambda: loop.snapshot().move_settled, 60.0), loop.snapshot()
            snap = loop.snapshot()
            assert snap.fault == ''
            assert_allclose(snap.position, 5e-6, atol=50e-9)
            assert_allclose(emu.report('x')['position_m'], 5e-6, atol=50e-9)
            assert ticket is not None
            assert backend.link.counters.crc_errors == 0
            diag = backend.diagnostics()
            assert diag['link late commands'] == '0' and diag['homed'] == 'False'
        finally:
            mark = len(emu.events)
            loop.stop()
        assert emu.wait_for('disarmed', after=mark, channel='x')
        assert emu.report('x')['clamp_signal'] == 0.0


def test_device_killed_faults_the_axis_and_reset_fault_reconnects_unhomed():
    params = AxisParameters()
    emu = emulator()
    port = emu.port
    # reset_fault reconnects inside the loop thread: connect_timeout stays below the
    # loop's 2 s command timeout
    backend = DeviceBackend('127.0.0.1', port, 'x', watchdog_timeout=WATCHDOG,
                            connect_timeout=1.0, sample_timeout=0.1)
    loop = AxisLoop(backend, params, name='x')
    try:
        loop.start()
        backend.set_zero(0.0)
        assert backend.homed
        time.sleep(0.3)
        emu.kill()
        t_kill = time.monotonic()
        assert wait_until(lambda: loop.snapshot().mode == MODE_FAULT, 5.0)
        detected = time.monotonic() - t_kill
        print(f'device killed -> axis fault in {detected * 1e3:.1f} ms')
        fault = loop.snapshot().fault
        assert 'not listening' in fault or 'no SAMPLE' in fault, fault
        with pytest.raises(Exception, match='backend still in error'):
            loop.reset_fault()               # nothing to reconnect to yet
        with emulator('--port', str(port)) as emu2:
            message = loop.reset_fault()
            assert 'holding' in message
            assert wait_until(lambda: loop.snapshot().fault == '', 2.0), loop.snapshot()
            assert not backend.homed
            assert backend.notice == 'device rebooted: the axis must be homed again'
            assert emu2.wait_for('armed', channel='x')
            # it holds where it is: no motion after the reconnect
            time.sleep(0.3)
            assert abs(emu2.report('x')['position_m']) < 50e-9
            loop.stop()
    finally:
        loop.stop()
        emu.kill()


def test_protocol_hash_mismatch_is_refused_at_configure():
    with emulator('--layout-hash', '0xdeadbeef') as emu:
        backend = DeviceBackend('127.0.0.1', emu.port, 'x', connect_timeout=1.5)
        with pytest.raises(BackendError, match='protocol mismatch.*0xdeadbeef.*'
                                               f'{dp.LAYOUT_HASH:#010x}'):
            backend.configure(AxisParameters())
        assert backend.lifecycle_state == 'unconfigured'


def test_sample_rate_mismatch_is_refused_at_configure():
    with emulator() as emu:
        backend = DeviceBackend('127.0.0.1', emu.port, 'x', connect_timeout=1.5)
        with pytest.raises(BackendError, match='samples at 10000 Hz but sample_rate_hz is '
                                               '5000 Hz'):
            backend.configure(AxisParameters(sample_rate=5000.0))


def test_homing_over_the_device_finds_the_index_and_sets_zero():
    """The HomingSearch drives the reference tick by tick; the device's index latch stops it."""
    params = AxisParameters()
    with emulator('--index-position', '20e-6', '--initial-position', '0') as emu:
        backend = DeviceBackend('127.0.0.1', emu.port, 'x', watchdog_timeout=WATCHDOG,
                                connect_timeout=1.5, sample_timeout=1.0)
        backend.configure(params)
        c = CompositeController(params.regulator, params.supervisor, params.sample_time)
        controller_step(c.state.copy(), c.params, 0.0, 0.0)
        backend.activate()
        position = backend.read(0.0).position
        settings = HomingSettings(velocity=5e-4, acceleration=1e-2, home_offset=1e-6)
        search = HomingSearch(position, 0.0, 1, settings)
        k = 0
        while not search.done and k < 20000:
            t = k * params.sample_time
            reference = search.update(t, backend.index_latched, backend.index_position)
            ext, clamp = controller_step(c.state, c.params, reference, position)
            backend.write(t, ext, clamp)
            k += 1
            position = backend.read(k * params.sample_time).position
        assert search.result is not None and search.result.success, search.result
        assert_allclose(search.result.index_position, 20e-6, atol=1e-12)
        backend.set_zero(search.result.zero)
        assert backend.homed
        position = backend.read(k * params.sample_time).position
        # the slide stopped just past the mark: 21 um - zero (21 um) is within the overshoot
        true = emu.report('x')['position_m']
        assert_allclose(position, true - 21e-6, atol=50e-9)
        backend.deactivate()


def test_the_loop_homes_twice_on_the_device_rearming_the_index_latch():
    """
    AxisLoop.home on the device homes twice, the second run re-arming the index latch.

    The first run finds the mark (latched since ARM), the second, back over it, re-arms the
    latch (DISARM, CLEAR_FAULT, ARM) and finds it at the new zero; absolute moves are
    refused until the first one succeeded.
    """
    params = AxisParameters()
    settings = HomingSettings(velocity=1e-3, acceleration=0.05, max_travel=1e-3)
    with emulator('--index-position', '1e-3', '--initial-position', '0.9e-3') as emu:
        backend = DeviceBackend('127.0.0.1', emu.port, 'x', watchdog_timeout=WATCHDOG,
                                connect_timeout=1.5, sample_timeout=1.0)
        loop = AxisLoop(backend, params, name='x', require_homing=True)
        loop.start()
        try:
            assert emu.wait_for('armed', channel='x')
            with pytest.raises(Exception, match='axis x is not homed'):
                loop.move_to(0.0)
            for direction, index in ((1, 0.1e-3), (-1, 0.0)):
                ticket = loop.home(direction, settings)
                assert wait_until(lambda: (loop.snapshot().homing is not None and
                                           loop.snapshot().homing.homing_id ==
                                           ticket.homing_id and
                                           loop.snapshot().homing.done), 60.0)
                status = loop.snapshot().homing
                assert status.success, status
                # the device counts from where it powered up, 0.1 mm before the mark
                assert_allclose(status.index_position, index, atol=1e-12)
                assert loop.snapshot().homed and backend.homed and not loop.snapshot().fault
            assert_allclose(backend.zero, 0.1e-3, atol=1e-12)
            loop.move_to(0.0)
            assert wait_until(lambda: loop.snapshot().move_settled, 60.0), loop.snapshot()
            assert_allclose(emu.report('x')['position_m'], 1e-3, atol=100e-9)   # the mark
        finally:
            loop.stop()
