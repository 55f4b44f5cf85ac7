"""flake8 over the whole package as ament_flake8 configures it (ament_python lint)."""
from ament_flake8.main import main_with_errors
from conftest import LINTED_PATHS
import pytest

pytestmark = pytest.mark.unit


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    rc, errors = main_with_errors(argv=LINTED_PATHS)
    assert rc == 0, \
        'Found %d code style errors / warnings:\n' % len(errors) + \
        '\n'.join(errors)
