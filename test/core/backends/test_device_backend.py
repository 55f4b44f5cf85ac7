"""
DeviceBackend on the backend interface, against a scripted device in this process.

The device talks UDP on 127.0.0.1. Checked: its settings, the Reading it makes of a SAMPLE,
hook failures with the reason.
"""
import math

from numpy.testing import assert_allclose
from piezoworm_ros.core.backends import base as bk
from piezoworm_ros.core.backends.base import BackendParameter, load_backend
from piezoworm_ros.core.backends.device import DeviceBackend, READING_STATUS
from piezoworm_ros.core.device import protocol as dp
from piezoworm_ros.core.errors import BackendError, ParameterError
from piezoworm_ros.core.model.params import AxisParameters
import pytest
from support.devices import ARMED, in_thread, ScriptedDevice

pytestmark = [pytest.mark.unit, pytest.mark.timeout(60)]


@pytest.mark.parametrize('device_bit, reading_bit', [
    (dp.STATUS_ARMED, 0), (dp.STATUS_CONFIGURED, 0),
    (dp.STATUS_FAULT_LATCHED, bk.STATUS_FAULT),
    (dp.STATUS_WATCHDOG_TRIPPED, bk.STATUS_WATCHDOG_TRIPPED),
    (dp.STATUS_AMPLIFIER_FAULT, bk.STATUS_AMPLIFIER_FAULT),
    (dp.STATUS_LIMIT_POSITIVE, bk.STATUS_LIMIT_POSITIVE),
    (dp.STATUS_LIMIT_NEGATIVE, bk.STATUS_LIMIT_NEGATIVE),
    (dp.STATUS_INDEX_LATCHED, bk.STATUS_INDEX_LATCHED),
])
def test_each_device_status_bit_becomes_its_reading_bit(device_bit, reading_bit):
    assert READING_STATUS[device_bit] == reading_bit
    assert READING_STATUS[device_bit | ARMED] == reading_bit


def test_the_registry_finds_the_device_backend_and_its_startup_settings():
    assert load_backend('device') is DeviceBackend
    params = DeviceBackend.parameters
    assert set(params) == {'host', 'port', 'channel', 'watchdog_timeout', 'connect_timeout',
                           'sample_timeout', 'control', 'stream_lookahead', 'link_timeout',
                           'hold_timeout'}
    assert all(isinstance(p, BackendParameter) and not p.live for p in params.values())


def test_create_takes_the_values_and_defaults_the_channel_to_the_axis_name():
    values = {key: p.default for key, p in DeviceBackend.parameters.items()}
    backend = DeviceBackend.create({**values, 'port': 47001, 'watchdog_timeout': 5e-3}, 'y')
    assert (backend.link.port, backend.link.channel) == (47001, 'y')
    assert backend.watchdog_timeout == 5e-3
    assert not backend.link.connected          # the socket is opened by configure
    named = DeviceBackend.create({**values, 'channel': 'upper'}, 'y')
    assert named.link.channel == 'upper'


@pytest.mark.parametrize('change, words', [
    ({'port': 0}, 'device.port must be an integer in \\[1, 65535\\]'),
    ({'port': 70000}, 'device.port'),
    ({'watchdog_timeout': 0.0}, 'device.watchdog_timeout must be in'),
    ({'connect_timeout': 2.0}, 'device.connect_timeout must be in \\[0.001, 1.5\\]'),
    ({'sample_timeout': math.nan}, 'device.sample_timeout'),
])
def test_bad_settings_are_refused_with_the_parameter_name(change, words):
    values = {key: p.default for key, p in DeviceBackend.parameters.items()}
    with pytest.raises(ParameterError, match=words):
        DeviceBackend.create({**values, **change}, 'x')


def configured(device, params):
    backend = DeviceBackend('127.0.0.1', device.port, 'x', connect_timeout=1.5,
                            sample_timeout=0.3)
    thread, box = in_thread(lambda: backend.configure(params, params.sample_rate))
    device.answer_handshake(requests=1)        # CONFIG
    thread.join(5.0)
    assert box and not isinstance(box[0], Exception), box
    return backend


def test_a_sample_becomes_a_reading_with_its_status_bits_and_clamp_voltage():
    device = ScriptedDevice()
    params = AxisParameters()
    backend = configured(device, params)
    try:
        assert backend.lifecycle_state == 'inactive' and not backend.homed
        thread, box = in_thread(backend.activate)
        for _ in range(2):                         # CLEAR_FAULT, ARM
            frame = device.receive()
            device.send(dp.Reply(frame.message.TYPE, dp.RESULT_OK, ARMED))
        thread.join(5.0)
        assert box == [None], box
        status = ARMED | dp.STATUS_INDEX_LATCHED | dp.STATUS_LIMIT_POSITIVE
        device.send(dp.Sample(1234, 1000, status, dp.FAULT_NONE, 5.0, 3.0, 0), tick=1)
        reading = backend.read(0.0)
        assert_allclose(reading.position, 1234 / 1e8)
        assert reading.status == bk.STATUS_INDEX_LATCHED | bk.STATUS_LIMIT_POSITIVE
        assert not reading.status & bk.FAULT_BITS
        assert_allclose(reading.clamp_voltage, 3.0 * params.amplifier.gain)
        assert backend.index_latched and backend.index_position == pytest.approx(1e-5)
        assert backend.diagnostics()['link samples'] == '1'
    finally:
        backend.link.close()
        device.sock.close()


def test_cleanup_closes_the_link():
    device = ScriptedDevice()
    backend = configured(device, AxisParameters())
    try:
        assert backend.link.connected
        backend.cleanup()
        assert backend.lifecycle_state == 'unconfigured' and not backend.link.connected
    finally:
        device.sock.close()


def test_a_device_of_another_rate_fails_configure_with_the_remedy():
    device = ScriptedDevice()                   # the scripted device samples at 10 kHz
    backend = DeviceBackend('127.0.0.1', device.port, 'x', connect_timeout=1.5)
    params = AxisParameters(sample_rate=5000.0)
    thread, box = in_thread(lambda: backend.configure(params, params.sample_rate))
    device.answer_handshake(requests=0)
    thread.join(5.0)
    try:
        assert isinstance(box[0], BackendError), box
        assert 'configure: the device samples at 10000 Hz but sample_rate_hz is 5000 Hz; ' \
               'set sample_rate_hz to 10000' in str(box[0])
        assert backend.lifecycle_state == 'unconfigured' and not backend.link.connected
    finally:
        device.sock.close()


def test_control_says_who_closes_the_loop_and_refuses_anything_else():
    assert DeviceBackend.streams({}) is True               # the default: the device
    assert DeviceBackend.streams({'control': 'host'}) is False
    with pytest.raises(ParameterError, match='device.control must be one of device, host'):
        DeviceBackend.streams({'control': 'Device'})
