"""
piezoworm_ros.ros.network: the package's Fast DDS profile and who wins over it.

The precedence on made-up environments (the user's profile wins, the user's range wins, a
missing profile is refused rather than left to Fast DDS's every-interface defaults), and
the profile itself read as XML: loopback UDP only, no shared memory, enough peers.
"""
import os
import subprocess
import sys
import xml.etree.ElementTree as ET

from piezoworm_ros.ros import network
from piezoworm_ros.ros.network import (configure_dds, DdsConfigurationError, loopback_profile,
                                       PROFILE_RANGE, PROFILE_VARIABLE, RANGE_VARIABLE)
import pytest
from support.paths import FASTDDS_PROFILE_NS as NS, INSTALL_DIR, REPO_ROOT

pytestmark = pytest.mark.unit

SOURCE = REPO_ROOT / 'config' / 'fastdds_loopback.xml'
INSTALLED = (INSTALL_DIR / 'piezoworm_ros' / 'share' / 'piezoworm_ros' / 'config'
             / 'fastdds_loopback.xml')


@pytest.fixture
def user_profile(tmp_path):
    path = tmp_path / 'lab.xml'
    path.write_text('<dds/>')
    return str(path)


def test_without_user_settings_the_loopback_profile_and_system_default():
    env = {}
    assert configure_dds(env) == (str(loopback_profile()), PROFILE_RANGE)
    assert env == {PROFILE_VARIABLE: str(loopback_profile()), RANGE_VARIABLE: 'SYSTEM_DEFAULT'}


def test_an_empty_variable_counts_as_unset():
    env = {PROFILE_VARIABLE: '', RANGE_VARIABLE: ''}
    assert configure_dds(env) == (str(loopback_profile()), 'SYSTEM_DEFAULT')


def test_the_users_profile_wins(user_profile):
    env = {PROFILE_VARIABLE: user_profile}
    assert configure_dds(env) == (user_profile, 'SYSTEM_DEFAULT')


def test_the_users_range_wins():
    env = {RANGE_VARIABLE: 'LOCALHOST'}
    assert configure_dds(env) == (str(loopback_profile()), 'LOCALHOST')


def test_the_users_profile_and_range_are_left_alone(user_profile):
    env = {PROFILE_VARIABLE: user_profile, RANGE_VARIABLE: 'SUBNET', 'OTHER': '1'}
    before = dict(env)
    configure_dds(env)
    assert env == before


def test_override_replaces_the_users_settings(user_profile):
    env = {PROFILE_VARIABLE: user_profile, RANGE_VARIABLE: 'SUBNET'}
    assert configure_dds(env, override=True) == (str(loopback_profile()), 'SYSTEM_DEFAULT')


def test_a_user_profile_that_is_no_file_is_refused(tmp_path):
    env = {PROFILE_VARIABLE: str(tmp_path / 'missing.xml')}
    with pytest.raises(DdsConfigurationError, match='missing.xml.*is not a file'):
        configure_dds(env)
    assert RANGE_VARIABLE not in env   # never SYSTEM_DEFAULT without a profile


@pytest.mark.parametrize('user_range', [None, 'SYSTEM_DEFAULT'])
def test_no_package_profile_and_none_of_the_users_is_refused(monkeypatch, user_range):
    monkeypatch.setattr(network, 'PROFILE_RELATIVE', network.PROFILE_RELATIVE.with_name('gone'))
    env = {} if user_range is None else {RANGE_VARIABLE: user_range}
    before = dict(env)
    with pytest.raises(DdsConfigurationError, match='every network interface'):
        configure_dds(env)
    assert env == before


def test_the_environment_of_the_process_by_default(monkeypatch):
    monkeypatch.delenv(PROFILE_VARIABLE, raising=False)
    monkeypatch.delenv(RANGE_VARIABLE, raising=False)
    configure_dds()
    assert os.environ[PROFILE_VARIABLE] == str(loopback_profile())
    assert os.environ[RANGE_VARIABLE] == 'SYSTEM_DEFAULT'


def test_importing_the_module_loads_no_middleware():
    code = ('import sys, piezoworm_ros.ros.network as n; n.configure_dds({}); '
            'sys.exit("rclpy" in sys.modules)')
    assert subprocess.run([sys.executable, '-c', code], timeout=60).returncode == 0


def test_the_profile_is_installed_and_found_through_the_share_directory():
    assert INSTALLED.is_file(), 'make setup installs config/fastdds_*.xml'
    assert INSTALLED.read_text() == SOURCE.read_text()
    assert loopback_profile() == INSTALLED


def test_the_profile_is_loopback_udp_only_without_shared_memory():
    root = ET.parse(SOURCE).getroot()
    transports = root.findall('f:profiles/f:transport_descriptors/f:transport_descriptor', NS)
    assert [t.findtext('f:type', namespaces=NS) for t in transports] == ['UDPv4']
    transport = transports[0]
    assert [a.text for a in transport.findall('f:interfaceWhiteList/f:address', NS)] == [
        '127.0.0.1']
    # sixteen participants per domain are proven to meet (test_network_safety_system.py)
    assert int(transport.findtext('f:maxInitialPeersRange', namespaces=NS)) >= 16
    participants = root.findall('f:profiles/f:participant', NS)
    assert len(participants) == 1 and participants[0].get('is_default_profile') == 'true'
    rtps = participants[0].find('f:rtps', NS)
    assert rtps.findtext('f:useBuiltinTransports', namespaces=NS) == 'false'
    assert [t.text for t in rtps.findall('f:userTransports/f:transport_id', NS)] == [
        transport.findtext('f:transport_id', namespaces=NS)]
    lists = {element.tag.split('}')[1]: [a.text for a in element.iter(f'{{{NS["f"]}}}address')]
             for element in rtps.iter() if element.tag.endswith('LocatorList')
             or element.tag.endswith('initialPeersList')}
    assert lists == {'metatrafficUnicastLocatorList': ['127.0.0.1'],
                     'initialPeersList': ['127.0.0.1'],
                     'defaultUnicastLocatorList': ['127.0.0.1']}


def test_the_launch_file_sets_the_same_defaults_before_its_nodes():
    root = ET.parse(REPO_ROOT / 'launch' / 'stage.launch.xml').getroot()
    tags = [child.tag for child in root]
    assert tags.index('set_env') < tags.index('node')
    values = {e.get('name'): e.get('value') for e in root.findall('set_env')}
    # $(env NAME DEFAULT): the user's variable wins, else the package's default
    assert values == {
        PROFILE_VARIABLE: f'$(env {PROFILE_VARIABLE} $(find-pkg-share piezoworm_ros)/'
                          'config/fastdds_loopback.xml)',
        RANGE_VARIABLE: f'$(env {RANGE_VARIABLE} {PROFILE_RANGE})'}
