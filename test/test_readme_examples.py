"""
README.md's example blocks, run against a simulated stage.

A block fenced ```python is run as a script, a block fenced ```sh line by line, each against
one node set for the module (x, y and stage, launch-free, ``config/stage.yaml``), as a user
runs them against ``piezoworm up``. Blocks fenced ```console (make, ``ros2 run``, launch) or
```text (synopses, printed output) are not run. A ```text block right after a ```python
block is what the script prints: line for line the same words, the figures free.
"""
from dataclasses import dataclass
import os
import re
import subprocess
import sys

from piezoworm_ros.lab.launch_free import stage_node_set
import pytest
from support.paths import CONFIG, installed_executable, REPO_ROOT
from support.processes import assert_exited_cleanly, child_env

pytestmark = [pytest.mark.system, pytest.mark.timeout(600)]

README = REPO_ROOT / 'README.md'
#: where ``source env.sh`` puts the console scripts on PATH
SCRIPTS = installed_executable('piezoworm').parent
RUN = ('python', 'sh')  # the fences whose blocks are run
NOT_RUN = ('console', 'text')  # the fences whose blocks are shown only
TIMEOUT = 180.0  # s for one block or command
NUMBER = r'[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?'


@dataclass(frozen=True)
class Block:
    """A fenced block of README.md: its fence language, first line number and text."""

    lang: str
    line: int
    text: str

    def where(self) -> str:
        """Return the block for a failure message."""
        return f'README.md line {self.line} (```{self.lang})'


@dataclass(frozen=True)
class Readme:
    """README.md parsed: its closed fenced blocks, in order, and what is wrong with its fences."""

    blocks: tuple[Block, ...]
    #: (line, language) of each fence neither run nor shown
    unknown: tuple[tuple[int, str], ...]
    #: the first line of a block that is never closed, or None
    unclosed: int | None


def parse() -> Readme:
    """Parse README.md's fenced blocks (no check: the tests report what is wrong)."""
    found, unknown, lang, start, body = [], [], None, 0, []
    for number, line in enumerate(README.read_text().splitlines(), 1):
        if line.startswith('```'):
            if lang is None:
                lang, start, body = line[3:].strip(), number + 1, []
                if lang not in RUN + NOT_RUN:
                    unknown.append((number, lang))
            else:
                found.append(Block(lang, start, '\n'.join(body) + '\n'))
                lang = None
        elif lang is not None:
            body.append(line)
    return Readme(tuple(found), tuple(unknown), start - 1 if lang is not None else None)


#: README.md, parsed once for the module (at collection, by the parametrizations)
PARSED = parse()


def runnable(lang: str) -> list[Block]:
    """Return the run blocks of one fence language."""
    return [b for b in PARSED.blocks if b.lang == lang]


def printed_after(block: Block) -> Block | None:
    """Return the ```text block that follows ``block`` (what it prints), if any."""
    following = [b for b in PARSED.blocks if b.line > block.line]
    return following[0] if following and following[0].lang == 'text' else None


def shape(line: str) -> str:
    """Return a pattern for a printed line: the same words, any figures."""
    parts = re.split(f'({NUMBER})', line.strip())
    return ''.join(NUMBER if i % 2 else re.escape(p) for i, p in enumerate(parts))


def environment() -> dict:
    """Return the environment of a README example: the tests', with the console scripts."""
    env = child_env()
    env['PATH'] = f'{SCRIPTS}{os.pathsep}{env.get("PATH", "")}'
    return env


@pytest.fixture(scope='module')
def stage(tmp_path_factory):
    """Start x, y and the stage as ``piezoworm up`` does, for the whole module."""
    nodes = stage_node_set(CONFIG, log_dir=tmp_path_factory.mktemp('readme_nodes'))
    try:
        nodes.start()
        yield nodes
    finally:
        statuses = nodes.stop()
    assert_exited_cleanly(nodes, statuses)


def test_every_block_is_fenced_to_be_run_or_shown():
    for number, lang in PARSED.unknown:
        pytest.fail(f'README.md line {number}: a block fenced ```{lang}: run ({RUN}) or '
                    f'shown ({NOT_RUN})?')
    assert PARSED.unclosed is None, (
        f'README.md line {PARSED.unclosed}: a block that is never closed')
    langs = {b.lang for b in PARSED.blocks}
    assert set(RUN) <= langs, f'README.md runs no ```{set(RUN) - langs} block'


@pytest.mark.parametrize('block', runnable('python'), ids=lambda b: f'line{b.line}')
def test_python_block(stage, tmp_path, block):
    proc = subprocess.run([sys.executable, '-c', block.text], cwd=tmp_path, env=environment(),
                          capture_output=True, text=True, timeout=TIMEOUT)
    assert proc.returncode == 0, f'{block.where()} failed:\n{proc.stdout}\n{proc.stderr}'
    expected = printed_after(block)
    if expected is not None:
        want = expected.text.strip().splitlines()
        got = proc.stdout.strip().splitlines()
        assert len(got) == len(want), (
            f'{block.where()} printed {got}, the README shows {want} ({expected.where()})')
        for printed, shown in zip(got, want):
            assert re.fullmatch(shape(shown), printed), (
                f'{block.where()} printed {printed!r}, the README shows {shown!r}')


@pytest.mark.parametrize('block', runnable('sh'), ids=lambda b: f'line{b.line}')
def test_shell_block(stage, tmp_path, block):
    commands = [c for c in block.text.splitlines() if c.strip() and not c.startswith('#')]
    assert commands, f'{block.where()}: no command'
    for command in commands:
        proc = subprocess.run(['bash', '-c', command], cwd=tmp_path, env=environment(),
                              capture_output=True, text=True, timeout=TIMEOUT)
        assert proc.returncode == 0, (
            f'{block.where()}: {command!r} exited with {proc.returncode}:\n'
            f'{proc.stdout}\n{proc.stderr}')
        assert 'error' not in proc.stderr.lower(), f'{command!r}:\n{proc.stderr}'
