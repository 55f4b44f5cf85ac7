"""The axis' shared constants agree with the message definitions (read as text, no ROS)."""
import re

from piezoworm_ros.core import simulation
from piezoworm_ros.core.axis import interface
import pytest
from support.paths import REPO_ROOT

pytestmark = pytest.mark.unit

AXIS_STATE = REPO_ROOT / 'piezoworm_interfaces' / 'msg' / 'AxisState.msg'


def msg_constants(path, prefix):
    """Return the ``uint8 PREFIX_NAME=value`` constants of a .msg file, as a dict."""
    found = {}
    for line in path.read_text().splitlines():
        match = re.match(rf'\s*u?int\d+\s+({prefix}\w+)\s*=\s*(\d+)', line)
        if match:
            found[match.group(1)] = int(match.group(2))
    return found


def test_the_modes_are_axis_states_and_each_has_a_name():
    modes = msg_constants(AXIS_STATE, 'MODE_')
    assert len(modes) == 5
    assert {name: getattr(interface, name, None) for name in modes} == modes
    assert sorted(interface.MODE_NAMES) == sorted(modes.values())
    assert {n for n in dir(interface) if n.startswith('MODE_') and n != 'MODE_NAMES'} == set(modes)


def test_the_clamp_states_are_axis_states():
    clamps = msg_constants(AXIS_STATE, 'CLAMP_')
    assert len(clamps) == 3
    assert {name: getattr(simulation, name, None) for name in clamps} == clamps
