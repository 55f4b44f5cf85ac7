"""
System tests: the managed axis node and its loop process (the installed executable).

Lifecycle transitions through the standard ``lifecycle_msgs`` services with their effects
on the backend; ``autostart`` false; the loop process imports no rclpy; the node killed
with SIGKILL: the loop process writes the fail-safe within 50 ms and exits; a backend from
another package (``test/backend_plugin``), found through its entry point and used.
"""
import os
import re
import signal
import subprocess
import time

from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from piezoworm_ros.lab.launch_free import child_pids
import pytest
from std_msgs.msg import Float64
from support.observers import AxisClient
from support.paths import TEST_DIR
from support.processes import AXIS_NODE, child_env, READY_TIMEOUT, start_node, stop_process
from support.waiting import wait_until

pytestmark = pytest.mark.system


def alive(pid):
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read().rsplit(')', 1)[1].split()[0] != 'Z'
    except FileNotFoundError:
        return False


class Lifecycle(AxisClient):

    def __init__(self, axis):
        super().__init__(axis)
        self.change = self.node.create_client(ChangeState, f'/{axis}/change_state')
        self.get = self.node.create_client(GetState, f'/{axis}/get_state')

    def state_label(self):
        assert self.get.wait_for_service(timeout_sec=READY_TIMEOUT)
        return self.wait_future(self.get.call_async(GetState.Request())).current_state.label

    def transition(self, transition_id, timeout=READY_TIMEOUT):
        assert self.change.wait_for_service(timeout_sec=10.0)
        req = ChangeState.Request(transition=Transition(id=transition_id))
        return self.wait_future(self.change.call_async(req), timeout).success

    def diag(self, key, since):
        """Return the newest value of ``key`` in this axis' /diagnostics since ``since``."""
        with self.lock:
            for t, arr in reversed(self.diags):
                if t < since:
                    break
                for status in arr.status:
                    if status.hardware_id == self.axis:
                        values = {kv.key: kv.value for kv in status.values}
                        if key in values:
                            return values[key]
        return None

    def wait_diag(self, key, value, timeout=5.0):
        since = time.monotonic()
        return wait_until(lambda: self.diag(key, since) == value, timeout)


def test_lifecycle_transitions_drive_the_backend():
    proc = start_node('lc_x', 'autostart:=false')
    client = Lifecycle('lc_x')
    try:
        assert client.state_label() == 'unconfigured'
        time.sleep(1.0)
        assert client.state() is None                 # nothing runs: no ~/state
        assert child_pids(proc.pid) == []               # and no loop process
        assert client.wait_diag('backend_lifecycle', 'unconfigured')

        assert client.transition(Transition.TRANSITION_CONFIGURE)
        assert client.state_label() == 'inactive'
        (loop_pid,) = child_pids(proc.pid)
        assert client.wait_diag('backend_lifecycle', 'inactive')
        assert client.wait_diag('loop_process', str(loop_pid))
        with open(f'/proc/{loop_pid}/maps') as f:
            assert 'rclpy' not in f.read()            # the loop process has no ROS in it

        assert client.transition(Transition.TRANSITION_ACTIVATE)
        assert client.state_label() == 'active'
        assert client.wait_diag('backend_lifecycle', 'active')
        assert client.wait_state(lambda s: s.mode == s.MODE_HOLDING, 10.0)
        client.setpoint_pub.publish(Float64(data=2e-6))
        assert client.wait_state(lambda s: abs(s.position - 2e-6) < 0.2e-6, 10.0)
        # what the OS granted the loop thread is reported, granted or not
        assert re.search(r'SCHED_FIFO|SCHED_OTHER',
                         wait_until(lambda: client.diag('loop_scheduling', 0.0), 3.0) or '')

        assert client.transition(Transition.TRANSITION_DEACTIVATE)
        assert client.wait_diag('backend_lifecycle', 'inactive')   # fail-safe, not driven
        assert client.wait_state(lambda s: s.mode == s.MODE_DISABLED, 5.0)
        before = client.state().position
        client.setpoint_pub.publish(Float64(data=5e-6))             # refused while inactive
        time.sleep(0.5)
        assert abs(client.state().position - before) < 0.2e-6
        assert wait_until(lambda: 'inactive' in (client.diag('last_refusal', 0.0) or ''), 3.0)

        assert client.transition(Transition.TRANSITION_ACTIVATE)    # and back again
        assert client.wait_diag('backend_lifecycle', 'active')
        assert client.transition(Transition.TRANSITION_DEACTIVATE)
        assert client.transition(Transition.TRANSITION_CLEANUP)
        assert client.state_label() == 'unconfigured'
        assert wait_until(lambda: not alive(loop_pid), 5.0)        # disconnected, ended
        assert client.wait_diag('backend_lifecycle', 'unconfigured')

        assert client.transition(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)
        assert client.state_label() == 'finalized'
    finally:
        client.close()
        stop_process(proc)


@pytest.mark.timing
def test_autostart_walks_to_active_and_a_killed_node_leaves_the_axis_fail_safe():
    proc = start_node('kill_x')
    client = Lifecycle('kill_x')
    try:
        assert client.state_label() == 'active'
        assert client.wait_state(lambda s: s.mode == s.MODE_HOLDING, READY_TIMEOUT)
        (loop_pid,) = child_pids(proc.pid)
        # on the NU clamp: the clamp signal is up until the fail-safe takes it to 0 V
        assert client.wait_state(lambda s: s.clamp_signal > 5.0, 5.0)
        t_kill = time.monotonic()     # CLOCK_MONOTONIC: the same clock in every process
        os.kill(proc.pid, signal.SIGKILL)
        assert wait_until(lambda: not alive(loop_pid), 5.0), 'the loop process lives on'
        _, out = stop_process(proc)
        line = [ln for ln in out.splitlines() if ln.startswith(f'loop process {loop_pid}:')]
        assert line, out
        found = re.search(r'fail-safe at monotonic ([0-9.]+) s: clamp signal ([-0-9.e]+) V',
                          line[0])
        assert found, line[0]
        t_safe, clamp = float(found.group(1)), float(found.group(2))
        assert clamp == 0.0                           # the last clamp signal written
        assert 'backend inactive' in line[0]
        assert 0.0 <= t_safe - t_kill < 0.05, f'noticed after {t_safe - t_kill:.3f} s'
    finally:
        client.close()
        if proc.poll() is None:
            stop_process(proc)


PLUGIN_DIR = TEST_DIR / 'backend_plugin'


def start_with_plugin(name, *params):
    cmd = [str(AXIS_NODE), '--ros-args', '-r', f'__node:={name}', '-p', 'backend:=test_double']
    for p in params:
        cmd += ['-p', p]
    path = os.pathsep.join([str(PLUGIN_DIR)] + [p for p in [os.environ.get('PYTHONPATH')]
                                                if p])
    return subprocess.Popen(cmd, env=child_env({'PYTHONPATH': path, 'PYTHONUNBUFFERED': '1'}),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_an_out_of_tree_backend_is_found_through_its_entry_point_and_used():
    proc = start_with_plugin('plug_x', 'test_double.position:=1.25e-6')
    client = Lifecycle('plug_x')
    try:
        # the node declared the backend's own settings and the loop reads its slide
        # (states between configure and activate read the slide too, as MODE_DISABLED)
        state = client.wait_state(lambda s: s.position == 1.25e-6
                                  and s.mode == s.MODE_HOLDING, READY_TIMEOUT)
        assert state is not None, stop_process(proc)[1]
        assert not state.fault
        assert client.wait_diag('backend_lifecycle', 'active')
    finally:
        client.close()
        stop_process(proc)


def test_a_backend_that_refuses_to_configure_stops_the_node_with_its_reason():
    proc = start_with_plugin('plug_bad', 'test_double.port:=ttyS9')
    out, _ = proc.communicate(timeout=READY_TIMEOUT)
    assert proc.returncode == 1, out
    assert "configure: no device at 'ttyS9'" in out
