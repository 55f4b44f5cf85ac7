"""
launch/stage.launch.xml: parsed, and everything it names is installed.

There is no ``launch`` on PyPI, so the file is read as XML: its nodes (package, executable,
name), its ``$(find-pkg-share ...)`` files and its arguments are checked against the
installed tree and the parameter file.
"""
import re
import xml.etree.ElementTree as ET

import pytest
from support.paths import INSTALL_DIR, REPO_ROOT
import yaml

pytestmark = pytest.mark.system

PKG = 'piezoworm_ros'
SOURCE = REPO_ROOT / 'launch' / 'stage.launch.xml'
INSTALLED = INSTALL_DIR / PKG / 'share' / PKG / 'launch' / 'stage.launch.xml'


def share(package):
    """Return the installed share directory of ``package`` (this workspace's install/)."""
    path = INSTALL_DIR / package / 'share' / package
    assert (INSTALL_DIR / package / 'share' / 'ament_index' / 'resource_index' / 'packages'
            / package).exists(), f'package {package} is not installed'
    return path


def substitute(text, args):
    """Resolve ``$(var NAME)`` and ``$(find-pkg-share PKG)`` as launch would."""
    text = re.sub(r'\$\(var (\w+)\)', lambda m: args[m[1]], text)
    text = re.sub(r'\$\(find-pkg-share (\w+)\)', lambda m: str(share(m[1])), text)
    assert '$(' not in text, f'unhandled substitution in {text!r}'
    return text


@pytest.fixture(scope='module')
def launch():
    assert INSTALLED.is_file(), f'{INSTALLED} missing: setup.py must install launch/'
    assert INSTALLED.read_text() == SOURCE.read_text()
    root = ET.parse(INSTALLED).getroot()
    assert root.tag == 'launch'
    return root


def test_arguments_have_defaults_and_backend_is_one_the_nodes_know(launch):
    args = {a.get('name'): a.get('default') for a in launch.findall('arg')}
    assert set(args) == {'backend', 'config'}
    assert args['backend'] == 'sim'
    assert all(a.get('description') for a in launch.findall('arg'))


def test_every_node_names_an_installed_executable_and_files_that_exist(launch):
    args = {a.get('name'): a.get('default') for a in launch.findall('arg')}
    nodes = launch.findall('node')
    assert [(n.get('exec'), n.get('name')) for n in nodes] == [
        ('axis_node', 'x'), ('axis_node', 'y'), ('stage_node', 'stage')]
    for node in nodes:
        pkg = node.get('pkg')
        share(pkg)
        exe = INSTALL_DIR / pkg / 'lib' / pkg / node.get('exec')
        assert exe.is_file(), f'{exe} missing'
        for param in node.findall('param'):
            if param.get('from') is not None:
                path = substitute(param.get('from'), args)
                data = yaml.safe_load(open(path))
                # the parameter file has this node's section
                assert isinstance(data[node.get('name')]['ros__parameters'], dict), path
            else:
                assert param.get('name') and param.get('value') is not None


def test_parameters_set_in_the_launch_file_exist_in_the_config(launch):
    args = {a.get('name'): a.get('default') for a in launch.findall('arg')}
    config = yaml.safe_load(open(substitute(args['config'], args)))
    for node in launch.findall('node'):
        section = config[node.get('name')]['ros__parameters']
        for param in node.findall('param'):
            if param.get('name'):
                assert param.get('name') in section, (node.get('name'), param.get('name'))
