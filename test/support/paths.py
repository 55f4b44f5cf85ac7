"""The repository's directories and the files the tests read."""
import importlib.util
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
TEST_DIR = REPO_ROOT / 'test'
INSTALL_DIR = REPO_ROOT / 'install'
#: every Python file of the package (its code, tests, tools and setup.py): the lint tests' paths
LINTED_PATHS = [str(REPO_ROOT / name) for name in ('piezoworm_ros', 'test', 'tools', 'setup.py')]
#: the stage's parameters for the nodes the system tests start
CONFIG = REPO_ROOT / 'config' / 'stage.yaml'
#: the XML namespace of a Fast DDS profile (config/fastdds_*.xml), for ElementTree's finds
FASTDDS_PROFILE_NS = {'f': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}


def installed_executable(name):
    """Return the path of the package's installed executable ``name`` (colcon install)."""
    return INSTALL_DIR / 'piezoworm_ros' / 'lib' / 'piezoworm_ros' / name


def import_tool(name):
    """Import ``tools/<name>.py`` as a module (tools/ is no package)."""
    spec = importlib.util.spec_from_file_location(name, REPO_ROOT / 'tools' / f'{name}.py')
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
