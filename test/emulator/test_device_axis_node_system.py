"""
System test: the INSTALLED axis_node with ``backend: device`` on the installed emulator.

Both are processes; the test talks to the node over DDS and watches the emulator's events.
The emulator runs in lockstep with a 0.2 s watchdog: this checks function (the node drives
the device, state and diagnostics show it; SIGKILL of the node leaves its loop process, which
disarms the channel; SIGKILL of the node and its loop process together, a host crash, trips
the device watchdog; the clamp goes to 0 V either way), not timing
(tools/bench_device_link.py prints the figures).
"""
import os
import signal
import subprocess

from diagnostic_msgs.msg import DiagnosticArray
from piezoworm_interfaces.msg import AxisState
from piezoworm_ros.emulator.process import EmulatorProcess
from piezoworm_ros.ros.context import RosOwner
import pytest
from std_msgs.msg import Float64
from support.devices import EMULATOR
from support.processes import AXIS_NODE, child_env
from support.waiting import wait_until

pytestmark = [pytest.mark.system, pytest.mark.timeout(240)]

WATCHDOG = 0.2


class Watcher:
    """Subscribes to /x/state and /diagnostics in a background thread."""

    def __init__(self):
        self.states, self.diags = [], []
        self.ros = RosOwner()
        try:
            self.node = self.ros.create_node('device_test_client')
            self.node.create_subscription(AxisState, '/x/state', self.states.append, 50)
            self.node.create_subscription(DiagnosticArray, '/diagnostics', self.diags.append,
                                          10)
            self.setpoint = self.node.create_publisher(Float64, '/x/setpoint', 10)
            self.ros.spin(self.node, events=False)
        except BaseException:
            self.ros.close()   # what was made, destroyed in order
            raise

    def close(self):
        self.ros.close()


def device_diagnostics(watcher):
    """Return the newest /diagnostics values of axis x that carry the device's link figures."""
    for arr in reversed(watcher.diags):
        for status in arr.status:
            keys = {kv.key: kv.value for kv in status.values}
            if status.hardware_id == 'x' and 'link samples' in keys:
                return keys
    return None


def start_node_on_emulator():
    """Start the emulator, the installed axis node x on it, and a watcher; the node drives x."""
    assert EMULATOR, 'piezoworm_device_emulator is not installed (make setup)'
    emu = EmulatorProcess(['--pace', 'lockstep', '--channels', 'x,y'], executable=EMULATOR)
    cmd = [str(AXIS_NODE), '--ros-args', '-r', '__node:=x', '-p', 'backend:=device',
           '-p', 'device.control:=host', '-p', f'device.port:={emu.port}',
           '-p', f'device.watchdog_timeout:={WATCHDOG}',
           '-p', 'device.sample_timeout:=1.0',
           '-p', 'require_homing:=false']   # it drives the unhomed axis (homing: its own test)
    node = subprocess.Popen(cmd, env=child_env({'PYTHONUNBUFFERED': '1'}),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    watcher = Watcher()
    assert emu.wait_for('armed', timeout=90.0, channel='x'), node.poll()
    assert wait_until(lambda: watcher.states, 30.0), 'no /x/state'
    assert wait_until(lambda: device_diagnostics(watcher) is not None, 10.0)
    return emu, node, watcher


def stop_all(emu, node, watcher):
    if node.poll() is None:
        node.kill()
    output = node.communicate(timeout=10)[0]
    watcher.close()
    emu.stop()
    return output


def test_axis_node_drives_the_device_and_sigkill_leaves_the_channel_disarmed():
    emu, node, watcher = start_node_on_emulator()
    try:
        state = watcher.states[-1]
        assert state.mode != AxisState.MODE_FAULT, state.fault
        assert state.homed is False            # a device's encoder needs homing
        start = state.position
        watcher.setpoint.publish(Float64(data=start + 2e-6))
        assert wait_until(lambda: abs(watcher.states[-1].position - start - 2e-6) < 50e-9,
                          60.0), watcher.states[-1]
        assert abs(emu.report('x')['position_m'] - start - 2e-6) < 50e-9
        keys = device_diagnostics(watcher)
        assert int(keys['link samples']) > 0 and keys['homed'] == 'False'
        assert 'round trip median (us)' in keys

        mark = len(emu.events)
        node.send_signal(signal.SIGKILL)
        # the loop process sees its lifeline close and disarms: clamp 0 V at once
        assert emu.wait_for('disarmed', timeout=10.0, after=mark, channel='x'), \
            emu.events[mark:]
        state = emu.report('x')
        assert state['clamp_signal'] == 0.0 and not state['armed']
    finally:
        stop_all(emu, node, watcher)


def test_host_crash_node_and_loop_process_killed_trips_the_device_watchdog():
    emu, node, watcher = start_node_on_emulator()
    try:
        loop_pid = int(device_diagnostics(watcher)['loop_process'])
        assert loop_pid != node.pid
        mark = len(emu.events)
        os.kill(loop_pid, signal.SIGKILL)      # nothing on the host commands the device
        node.send_signal(signal.SIGKILL)
        trip = emu.wait_for('watchdog_trip', timeout=10.0, after=mark, channel='x')
        assert trip is not None, emu.events[mark:]
        assert trip['since_last_command_ms'] >= WATCHDOG * 1e3
        state = emu.report('x')
        assert state['clamp_signal'] == 0.0 and not state['armed']
    finally:
        stop_all(emu, node, watcher)
