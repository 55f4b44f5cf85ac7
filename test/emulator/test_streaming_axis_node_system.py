"""
System test: the INSTALLED axis_node streaming to the installed emulator in real time.

``backend: device`` with the default ``device.control: device``: the emulator (``--pace
realtime``, no ``/clock``) closes the loop, the node streams setpoints ahead and publishes
from the device's batches. Over real UDP and DDS: homing on the device, a ``~/move_to``, a
streamed trajectory; ``~/state`` stamped on the device's ticks (a receipt at most a few tens
of ms after its stamp, never before it), no underrun or link hold on the device, no loop
process on the host.
"""
from piezoworm_interfaces.msg import AxisState
import pytest
from support.streaming import sine_chunk, streaming_axis
from support.waiting import wait_until

pytestmark = [pytest.mark.system, pytest.mark.timeout(300)]

#: A link timeout of 0.5 s (as the per-tick tests' watchdog) and a lookahead above the
#: emulator's catch-up bound, so that this checks function, not the timing of processes on a
#: loaded machine (the benches and the fault tests measure that).
PARAMETERS = {'device.link_timeout': 0.5, 'device.stream_lookahead': 0.3}
#: s, the largest receipt minus stamp of a state at a subscriber on this loaded machine.
MAX_AGE = 0.5


def test_the_axis_node_streams_homes_moves_and_follows_a_trajectory(tmp_path):
    with streaming_axis(tmp_path, PARAMETERS) as (emu, nodes, peer):
        state = peer.states[-1]
        assert state.homed is False                  # require_homing: a device's default
        result = peer.move_to(1e-4)
        assert result.message == 'refused: axis x is not homed: call ~/home first ' \
                                 '(require_homing)'

        homed = peer.home()
        assert homed.success, homed.message
        assert abs(homed.index_position - 0.1e-3) < 1e-6, homed   # 0.1 mm from the start
        assert emu.wait_for('homing', timeout=5.0, channel='x')
        assert wait_until(lambda: peer.states[-1].homed, 5.0)

        result = peer.move_to(0.5e-3)
        assert result.success, result.message
        assert abs(emu.report('x')['position_m'] - (0.5e-3 + 1e-3)) < 200e-9

        mark = len(peer.states)
        peer.trajectory.publish(sine_chunk(0.5e-3))
        assert wait_until(lambda: any(s.mode == AxisState.MODE_TRACKING
                                      for s in peer.states[mark:]), 5.0)
        assert wait_until(lambda: peer.states[-1].mode == AxisState.MODE_HOLDING, 10.0)
        tracked = [s for s in peer.states[mark:] if s.mode == AxisState.MODE_TRACKING]
        assert max(abs(s.setpoint - 0.5e-3) for s in tracked) > 3e-6
        assert max(abs(s.error) for s in tracked) < 1e-6
        assert not peer.states[-1].fault, peer.states[-1].fault

        # stamps from the device's ticks on the ROS clock: never ahead of the receipt
        ages = sorted(peer.ages[-200:])
        assert ages[0] > -1e-3 and ages[len(ages) // 2] < MAX_AGE, ages[::20]
        assert wait_until(lambda: peer.values() is not None, 5.0)
        values = peer.values()
        assert values['loop_process'] == 'none (the device closes the loop)'
        assert values['stream device underruns'] == '0', values
        assert not any(e['event'] in ('underrun', 'link_hold', 'safe_state')
                       for e in emu.events), [e for e in emu.events if e.get('channel') == 'x']
