"""
The package's layering (``.importlinter``), checked with import-linter's ``lint-imports``.

The contracts: the core imports nothing of ROS nor of the layers above it; the lab tools sit
over the nodes and the emulator, over the ROS layer, over the core; the core's subpackages
are layered; no package has a cycle between its modules.
"""
import configparser
from pathlib import Path
import subprocess
import sys
import sysconfig

import pytest
from support.paths import REPO_ROOT

pytestmark = pytest.mark.unit

CONTRACTS = REPO_ROOT / '.importlinter'


def test_import_contracts_are_kept():
    lint_imports = Path(sysconfig.get_path('scripts')) / 'lint-imports'
    run = subprocess.run([str(lint_imports), '--no-cache', str(CONTRACTS)], cwd=REPO_ROOT,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, f'import contracts broken:\n{run.stdout}{run.stderr}'


def ros_python_packages() -> set[str]:
    """Return the Python packages of this environment that ROS packages installed."""
    site = Path(sysconfig.get_path('purelib'))
    share = Path(sys.prefix) / 'share'
    return {init.parent.name for init in site.glob('*/__init__.py')
            if (share / init.parent.name / 'package.xml').is_file()}


def test_the_core_is_forbidden_every_ros_package():
    config = configparser.ConfigParser()
    config.read(CONTRACTS)
    forbidden = set(config['importlinter:contract:core-without-ros']['forbidden_modules'].split())
    ros = ros_python_packages()
    assert {'rclpy', 'std_msgs', 'builtin_interfaces'} <= ros   # the search finds them
    assert ros | {'piezoworm_interfaces'} <= forbidden, \
        f'add to forbidden_modules in {CONTRACTS.name}: {sorted(ros - forbidden)}'


@pytest.mark.parametrize('module', ['piezoworm_ros.nodes.axis_node',
                                    'piezoworm_ros.nodes.stage_node',
                                    'piezoworm_ros.lab.cli'])
def test_a_node_or_the_command_line_starts_without_the_kernels(module):
    """
    Only the loop (its process, or the streaming loop) loads numba and scipy.

    They are most of a process' start-up CPU time: a simulated axis' node, the stage and each
    command would pay it for nothing.
    """
    run = subprocess.run([sys.executable, '-c', f'import sys, {module}; '
                          'print(sorted({"numba", "scipy"} & set(sys.modules)))'],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == '[]', f'{module} imports {run.stdout.strip()}'
