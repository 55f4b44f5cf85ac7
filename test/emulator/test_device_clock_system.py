"""
The emulator as the ROS clock (``--clock``): its ticks on ``/clock``, over DDS.

The installed emulator as a process, a host link over UDP on 127.0.0.1 and a subscriber
of the test's own. In lockstep the device time advances only with the host's commands, so
``/clock`` stops with them and resumes exactly where the ticks are.
"""
import subprocess
import threading

from piezoworm_ros.core.control.controller import CompositeController, controller_step
from piezoworm_ros.core.device.link import ChannelConfig, DeviceLink
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.emulator.process import EmulatorProcess
from piezoworm_ros.ros.context import RosOwner
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from support.devices import EMULATOR
from support.processes import child_env
from support.waiting import wait_for

pytestmark = [pytest.mark.system, pytest.mark.timeout(120)]

TICK_NS = 100_000          # 10 kHz
PERIOD_NS = 1_000_000      # --clock-period default, 1 ms


class ClockListener:
    """Collects /clock in nanoseconds, in a context of its own."""

    def __init__(self):
        self.lock = threading.Lock()
        self.times = []
        self.ros = RosOwner()
        try:
            self.node = self.ros.create_node('clock_listener')
            self.node.create_subscription(
                Clock, '/clock', self._on_clock,
                QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
            self.ros.spin(self.node, events=False)
        except BaseException:
            self.ros.close()   # what was made, destroyed in order
            raise

    def _on_clock(self, msg):
        with self.lock:
            self.times.append(msg.clock.sec * 10**9 + msg.clock.nanosec)

    def newest(self):
        with self.lock:
            return self.times[-1] if self.times else None

    def close(self):
        self.ros.close()


@pytest.fixture
def listener():
    lst = ClockListener()
    yield lst
    lst.close()


def test_the_lockstep_device_time_is_on_clock_and_stops_with_the_host(listener):
    assert EMULATOR, 'piezoworm_device_emulator is not installed (make setup)'
    params = AxisParameters()
    with EmulatorProcess(['--pace', 'lockstep', '--channels', 'x', '--clock'],
                         executable=EMULATOR) as emu:
        # nothing armed: the ticks follow the wall clock
        wait_for(lambda: (listener.newest() or 0) >= 20 * PERIOD_NS, '20 ms on /clock', 30.0)
        link = DeviceLink('127.0.0.1', emu.port, 'x', connect_timeout=5.0, sample_timeout=1.0)
        link.open()
        link.configure(ChannelConfig(watchdog_timeout=1.0))
        link.clear_fault()
        link.arm()
        c = CompositeController(params.regulator, params.supervisor, params.sample_time)
        sample = link.read_sample()
        for _ in range(1000):
            ext, clamp = controller_step(c.state, c.params, 0.0, 0.0)
            link.send_command(ext, clamp)
            sample = link.read_sample()
        # armed and not commanded: the device waits, and so does its clock
        expected = sample.tick * TICK_NS // PERIOD_NS * PERIOD_NS
        try:
            wait_for(lambda: listener.newest() == expected, f'/clock at {expected} ns', 10.0)
        except AssertionError as exc:
            raise AssertionError(f'{exc}: tick {sample.tick}, newest {listener.newest()}')
        emu.command('report')
        assert emu.wait_for('state', channel='x', timeout=5.0)
        assert listener.newest() == expected
        emu.command('reboot')        # the device time goes on through a reboot
        assert emu.wait_for('reboot', timeout=5.0)
        wait_for(lambda: listener.newest() > expected + 10 * PERIOD_NS, 'clock after reboot',
                 30.0)
        link.close()
    with listener.lock:
        times = list(listener.times)
    assert all(b > a for a, b in zip(times, times[1:])), 'the clock went back'


@pytest.mark.parametrize('args, words', [
    (['--pace', 'realtime', '--clock'], '--clock needs --pace lockstep'),
    (['--pace', 'lockstep', '--clock', '--clock-period', '0'], '--clock-period must be in'),
])
def test_a_clock_without_lockstep_or_with_a_bad_period_is_refused(args, words):
    assert EMULATOR, 'piezoworm_device_emulator is not installed (make setup)'
    proc = subprocess.run([EMULATOR, '--port', '0', *args], env=child_env(),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert words in proc.stderr
