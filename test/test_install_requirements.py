"""tools/install_requirements.py gives uv the package locations pip is configured with."""
import subprocess

import pytest
from support.paths import import_tool

pytestmark = pytest.mark.unit

TOOL = import_tool('install_requirements')


def _pip_says(monkeypatch, listing: str) -> None:
    def fake_pip(*args):
        assert args == ('config', 'list')
        return subprocess.CompletedProcess(args, 0, stdout=listing, stderr='')
    monkeypatch.setattr(TOOL, 'pip', fake_pip)


def test_pip_locations_become_uv_options_and_the_environment_wins(monkeypatch):
    _pip_says(monkeypatch, "global.cert='/etc/ssl/ca.crt'\n"
                           "global.extra-index-url='file:///a/simple file:///b/simple'\n"
                           "global.find-links='/opt/old'\n"
                           ":env:.find-links='/opt/wheels'\n"
                           "global.constraint='/etc/pip/constraints.txt'\n")
    config = TOOL.pip_configuration()
    assert config['find-links'] == '/opt/wheels'
    assert config['cert'] == '/etc/ssl/ca.crt'
    assert TOOL.uv_arguments(config) == [
        '--index-strategy', 'unsafe-best-match',
        '--extra-index-url', 'file:///a/simple', '--extra-index-url', 'file:///b/simple',
        '--find-links', '/opt/wheels', '--constraint', '/etc/pip/constraints.txt']


def test_no_index_is_kept_and_nothing_configured_means_the_default_index(monkeypatch):
    assert TOOL.uv_arguments({}) == ['--index-strategy', 'unsafe-best-match']
    assert TOOL.uv_arguments({'no-index': 'true', 'find-links': '/w'}) == [
        '--index-strategy', 'unsafe-best-match', '--no-index', '--find-links', '/w']


@pytest.mark.parametrize('argv', [[], ['requirements.txt'], ['-r'], ['-x', 'a.txt']])
def test_anything_but_requirement_files_is_refused_with_the_usage(argv, capsys):
    assert TOOL.main(argv) == 2
    assert 'Usage' in capsys.readouterr().err
