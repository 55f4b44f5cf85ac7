"""PEP 257 docstrings over the whole package as ament_pep257 checks them (ament_python lint)."""
from ament_pep257.main import main
import pytest
from support.paths import LINTED_PATHS

pytestmark = pytest.mark.unit


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257():
    rc = main(argv=LINTED_PATHS)
    assert rc == 0, 'Found code style errors / warnings'
