"""Packaging: package.xml, setup.py and __init__ agree; scripts are installed."""
import ast
import configparser
import os
import subprocess
import xml.etree.ElementTree as ET

import pytest
from support.paths import INSTALL_DIR, REPO_ROOT
from support.processes import child_env

pytestmark = pytest.mark.system

PKG = 'piezoworm_ros'
SCRIPTS = ['axis_node', 'stage_node', 'piezoworm_bench', 'piezoworm']
# Console scripts that are still placeholders; remove a name when its issue lands.
DEPENDS = ['rclpy', 'std_msgs', 'std_srvs', 'sensor_msgs', 'geometry_msgs', 'trajectory_msgs',
           'nav_msgs', 'diagnostic_msgs', 'piezoworm_interfaces', 'python3-numpy',
           'python3-scipy']


def package_xml(path=REPO_ROOT / 'package.xml'):
    return ET.parse(path).getroot()


def module_constants(path):
    """Top-level NAME = 'literal' assignments of a Python file, without running it."""
    out = {}
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.Assign) and isinstance(node.value, ast.Constant):
            for target in node.targets:
                if isinstance(target, ast.Name):
                    out[target.id] = node.value.value
    return out


def test_package_xml_is_format3_ament_python_with_the_issue_deps():
    root = package_xml()
    assert root.get('format') == '3'
    assert root.findtext('name') == PKG
    assert root.findtext('export/build_type') == 'ament_python'
    assert root.findtext('license') == 'Apache-2.0'
    assert [d.text for d in root.findall('depend')] == DEPENDS


def test_setup_py_name_and_version_match_package_xml():
    root = package_xml()
    consts = module_constants(REPO_ROOT / 'setup.py')
    assert consts['PACKAGE'] == root.findtext('name')
    assert consts['VERSION'] == root.findtext('version')
    init = module_constants(REPO_ROOT / PKG / '__init__.py')
    assert init['__version__'] == root.findtext('version')


def test_setup_py_version_as_setuptools_sees_it():
    out = subprocess.run(['python', 'setup.py', '--name', '--version'], cwd=str(REPO_ROOT),
                         env=child_env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    name, version = out.stdout.split()[-2:]
    assert name.replace('-', '_') == PKG
    assert version == package_xml().findtext('version')


def test_setup_py_declares_the_console_scripts():
    text = (REPO_ROOT / 'setup.py').read_text()
    for script, target in [('axis_node', 'piezoworm_ros.nodes.axis_node:main'),
                           ('stage_node', 'piezoworm_ros.nodes.stage_node:main'),
                           ('piezoworm_bench', 'piezoworm_ros.lab.bench:main'),
                           ('piezoworm', 'piezoworm_ros.lab.cli:main')]:
        assert "'%s = %s'" % (script, target) in text


def test_setup_cfg_installs_scripts_where_ros2_run_looks():
    cfg = configparser.ConfigParser(interpolation=None)
    cfg.read(REPO_ROOT / 'setup.cfg')
    assert cfg['install']['install_scripts'] == '$base/lib/' + PKG
    assert cfg['develop']['script_dir'] == '$base/lib/' + PKG


def test_interface_package_is_ament_cmake_rosidl():
    root = package_xml(REPO_ROOT / 'piezoworm_interfaces' / 'package.xml')
    assert root.get('format') == '3'
    assert root.findtext('name') == 'piezoworm_interfaces'
    assert root.findtext('export/build_type') == 'ament_cmake'
    assert root.findtext('member_of_group') == 'rosidl_interface_packages'


def test_ament_index_marker_and_config_installed():
    share = INSTALL_DIR / PKG / 'share'
    assert (REPO_ROOT / 'resource' / PKG).is_file()
    assert (share / 'ament_index' / 'resource_index' / 'packages' / PKG).exists()
    assert (share / PKG / 'package.xml').exists()
    assert (share / PKG / 'config' / 'stage.yaml').exists()
    assert (share / PKG / 'launch' / 'stage.launch.xml').exists()


@pytest.mark.parametrize('script', SCRIPTS)
def test_console_script_installed(script):
    path = INSTALL_DIR / PKG / 'lib' / PKG / script
    assert path.is_file(), '%s missing: run make setup' % path
    assert os.access(path, os.X_OK)
    # env.sh puts it on PATH (the README's commands run it by name)
    found = subprocess.run(['bash', '-c', f'source {REPO_ROOT / "env.sh"} && command -v {script}'],
                           capture_output=True, text=True, timeout=60)
    assert found.stdout.strip() == str(path), found


def test_config_has_a_section_per_node():
    import yaml
    data = yaml.safe_load((REPO_ROOT / 'config' / 'stage.yaml').read_text())
    for node in ('x', 'y', 'stage'):
        assert isinstance(data[node]['ros__parameters'], dict), node


# third-party modules the package imports -> their rosdep keys in package.xml
IMPORT_KEYS = {'numpy': 'python3-numpy', 'scipy': 'python3-scipy', 'numba': 'python3-numba',
               'matplotlib': 'python3-matplotlib', 'rosbags': 'python3-rosbags-pip',
               'rich': 'python3-rich'}


# optional extras (setup.py extras_require): subpackage -> the modules only it may import
EXTRAS = {'bluesky': {'bluesky', 'event_model', 'ophyd_async'}}


def imported_modules(paths):
    """Return the top-level modules the files at ``paths`` import (absolute imports)."""
    imported = set()
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                imported |= {a.name.split('.')[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                imported.add(node.module.split('.')[0])
    return imported


def test_package_xml_names_every_module_the_package_imports():
    import sys
    keys = {d.text for d in package_xml() if d.tag in ('depend', 'exec_depend')}
    extras = [REPO_ROOT / PKG / name for name in EXTRAS]
    paths = [p for p in (REPO_ROOT / PKG).rglob('*.py')
             if not any(p.is_relative_to(e) for e in extras)]
    imported = imported_modules(paths)
    missing = []
    for module in sorted(imported - set(sys.stdlib_module_names) - {PKG, '__future__'}):
        key = IMPORT_KEYS.get(module, module)  # ROS packages: the key is the package name
        if key not in keys:
            missing.append(f'{module} ({key})')
    assert not missing, f'package.xml lacks {missing}'


@pytest.mark.parametrize('extra', sorted(EXTRAS))
def test_an_extra_imports_only_its_own_requirements_beyond_the_package_xml(extra):
    import sys
    keys = {d.text for d in package_xml() if d.tag in ('depend', 'exec_depend')}
    imported = imported_modules((REPO_ROOT / PKG / extra).rglob('*.py'))
    outside = sorted(m for m in imported - set(sys.stdlib_module_names) - {PKG, '__future__'}
                     - EXTRAS[extra] if IMPORT_KEYS.get(m, m) not in keys)
    assert not outside, f'piezoworm_ros.{extra} imports {outside}: not its extra, not package.xml'
    # the extra's distributions are the ones setup.py declares for it
    setup = (REPO_ROOT / 'setup.py').read_text()
    for module in EXTRAS[extra] - {'event_model'}:   # event_model comes with bluesky
        assert module.replace('_', '-') in setup, f'setup.py extras_require lacks {module}'
