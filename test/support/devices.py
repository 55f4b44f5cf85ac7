"""
The device side for the tests: a scripted device in this process, the emulator's settings.

:class:`ScriptedDevice` answers a DeviceLink one frame at a time, as the test drives it (UDP
on 127.0.0.1); the rest is what the system tests on the emulated device share.
"""
import shutil
import socket
import threading

from piezoworm_ros.core.device import protocol as dp

#: the session token the scripted device hands out
TOKEN = 0xC0FFEE
#: the status of a configured, armed channel
ARMED = dp.STATUS_ARMED | dp.STATUS_CONFIGURED

#: the installed emulator executable (None when it is not installed)
EMULATOR = shutil.which('piezoworm_device_emulator')
#: m, where the emulated slides start: 0.1 mm before the index mark (1 mm), so homing at
#: 1 mm/s is short
START = 0.9e-3


class ScriptedDevice:
    """The device side, one frame at a time, driven by the test."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(('127.0.0.1', 0))
        self.sock.settimeout(5.0)
        self.port = self.sock.getsockname()[1]
        self.host = None
        self.seq = 0

    def receive(self):
        data, self.host = self.sock.recvfrom(2048)
        return dp.decode(data)

    def send(self, message, seq=None, session=TOKEN, channel=0, tick=0, raw=None, flags=0):
        if seq is None:
            self.seq += 1
            seq = self.seq
        data = raw if raw is not None else dp.encode(
            dp.Frame(message, channel, session, seq, 0, tick, flags=flags))
        self.sock.sendto(data, self.host)

    def sample(self, tick, seq=None, count=0, status=ARMED, fault=dp.FAULT_NONE, **kw):
        self.send(dp.Sample(count, 0, status, fault, 5.0, 10.0, 0), seq=seq, tick=tick, **kw)

    def answer_handshake(self, ack=None, requests=3):
        hello = self.receive().message
        assert isinstance(hello, dp.Hello) and hello.channel_name == 'x'
        self.send(ack or dp.HelloAck(dp.PROTOCOL_VERSION, dp.RESULT_OK, 1, 1, dp.LAYOUT_HASH,
                                     TOKEN, hello.nonce, 7, 0x010203, 99, 10_000.0, 1e8, 'x'),
                  session=0)
        for _ in range(requests):    # CONFIG, CLEAR_FAULT, ARM
            frame = self.receive()
            assert frame.session == TOKEN
            self.send(dp.Reply(frame.message.TYPE, dp.RESULT_OK, ARMED))


def in_thread(fn):
    """Run ``fn`` in a daemon thread; (the thread, a list that gets its result or exception)."""
    box = []
    thread = threading.Thread(target=lambda: box.append(_call(fn)), daemon=True)
    thread.start()
    return thread, box


def _call(fn):
    try:
        return fn()
    except Exception as exc:      # handed to the test
        return exc


def axis_parameters(port):
    """Return per-tick (control host) axis parameters on the emulator at ``port``, near START."""
    return {'backend': 'device', 'device.port': port, 'device.control': 'host',
            'device.watchdog_timeout': 1.0,
            'device.sample_timeout': 1.0, 'device.connect_timeout': 1.0,
            'homing_velocity': 1e-3, 'homing_range': 2e-3}
