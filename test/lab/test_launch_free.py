"""
launch_free: command lines, and the readiness check's reasons.

Parameters given with a parameters file override its entries: ROS applies ``-p`` as a
``/**`` entry, and a file's section for the node wins over that; so beside a file the
parameters go into a second file under the node's name. Checked by how rclpy itself reads
the command line.
"""
import subprocess
import sys

from piezoworm_interfaces.msg import StageState
from piezoworm_ros.lab.launch_free import node_command, NodeProcess, write_node_parameters
from piezoworm_ros.ros.context import RosOwner
import pytest

pytestmark = pytest.mark.node

FILE = """\
/**:
  ros__parameters:
    use_sim_time: false
x:
  ros__parameters:
    backend: "sim"
    device:
      port: 47000
"""


def parameters_seen(args, names):
    """Return the values rclpy gives a node started with ``args``."""
    with RosOwner(args=args) as ros:
        node = ros.create_node('q', automatically_declare_parameters_from_overrides=True)
        values = {n: node.get_parameter(n).value for n in names}
        return values


def test_parameters_beside_a_file_override_the_nodes_own_section(tmp_path):
    config = tmp_path / 'stage.yaml'
    config.write_text(FILE)
    cmd = node_command('axis_node', 'x', {'backend': 'device', 'device.port': 47123,
                                          'use_sim_time': True, 'gain': 0.5},
                       config, overrides_file=tmp_path / 'x.parameters.yaml')
    assert '-p' not in cmd
    args = cmd[cmd.index('--ros-args'):]
    seen = parameters_seen(args, ('backend', 'device.port', 'use_sim_time', 'gain'))
    assert seen == {'backend': 'device', 'device.port': 47123, 'use_sim_time': True,
                    'gain': 0.5}


def test_a_plain_p_loses_to_the_files_section_which_is_why_the_second_file(tmp_path):
    config = tmp_path / 'stage.yaml'
    config.write_text(FILE)
    args = ['--ros-args', '-r', '__node:=x', '--params-file', str(config),
            '-p', 'backend:="device"']
    assert parameters_seen(args, ('backend',)) == {'backend': 'sim'}


def test_parameters_without_a_file_stay_on_the_command_line():
    cmd = node_command('axis_node', 'y', {'backend': 'device'})
    assert cmd[-2:] == ['-p', 'backend:="device"']


def test_parameters_beside_a_file_need_somewhere_to_go(tmp_path):
    with pytest.raises(ValueError, match='overrides_file'):
        node_command('axis_node', 'x', {'backend': 'device'}, tmp_path / 'stage.yaml')


def test_the_written_section_nests_dotted_names(tmp_path):
    path = write_node_parameters(tmp_path / 'p.yaml', 'stage',
                                 {'a.b': 1.0, 'a.c': 'on', 'd': [1, 2], 'e': True})
    assert path.read_text() == ('stage:\n  ros__parameters:\n    a:\n      b: 1.0\n'
                                '      c: "on"\n    d: [1, 2]\n    e: true\n')


@pytest.mark.parametrize('published', [True, False], ids=['states never ready', 'no state'])
def test_a_node_not_ready_is_refused_saying_whether_it_published_and_its_last_state(
        tmp_path, published):
    """
    A stage that publishes, but never holds (an axis in fault), is told from a silent one.

    A stand-in process plays the node's (it only has to stay alive); the states come from
    a publisher of the test's own, over DDS.
    """
    name = 'pw_ready_check'
    node_process = NodeProcess('stage_node', name, log_dir=tmp_path,
                               ready_when=lambda m: m.mode == StageState.MODE_HOLDING)
    node_process.proc = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])
    try:
        with RosOwner() as ros:
            node = ros.create_node(f'{name}_publisher')
            if published:
                pub = node.create_publisher(StageState, f'/{name}/state', 10)
                state = StageState(mode=StageState.MODE_FAULT, fault='axis x: link lost')
                node.create_timer(0.05, lambda: pub.publish(state))
            ros.spin(node)
            with pytest.raises(RuntimeError) as refused:
                node_process.wait_ready(timeout=3.0)
    finally:
        node_process.proc.kill()
        node_process.proc.wait()
    text = str(refused.value).splitlines()[0]
    if published:
        assert 'none ready; the last: mode FAULT, fault ' in text, text
        assert "'axis x: link lost'" in text, text
    else:
        assert text.endswith(f'not ready: no /{name}/state within 3 s'), text
