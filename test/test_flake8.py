"""
flake8 over the whole package as ament_flake8 configures it (ament_python lint).

``ament_flake8.main_with_errors`` runs in a fresh interpreter: flake8 forks worker processes,
and a fork of this test process (with the threads that the node tests' rclpy contexts, DDS
and numba leave behind) crashed one of them with a segmentation fault.
"""
import subprocess
import sys

import pytest
from support.paths import LINTED_PATHS, REPO_ROOT

pytestmark = pytest.mark.unit

RUN = ('import sys\n'
       'from ament_flake8.main import main_with_errors\n'
       'rc, errors = main_with_errors(argv=sys.argv[1:])\n'
       'print("\\n".join(errors))\n'
       'sys.exit(rc)\n')


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    run = subprocess.run([sys.executable, '-c', RUN, *LINTED_PATHS], cwd=REPO_ROOT,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, f'code style errors / warnings:\n{run.stdout}{run.stderr}'
