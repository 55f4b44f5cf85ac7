"""
The suite's tiers: each test in exactly one, and no unit test bound to the wall clock.

And the timing part's files: the parallel part names the files that hold timing tests, so
that the timing part (``tools/run_tests.sh``) does not collect the whole suite again.
"""

import os
from pathlib import Path

#: The tier markers (pytest markers; ``make test-unit`` and friends select one each).
TIERS = ('unit', 'node', 'system')


def tier_problems(items) -> list[str]:
    """
    Return what is wrong with the tiers of the collected ``items`` (empty: nothing).

    Each test needs exactly one tier marker, so that the tiers select the whole suite between
    them; a unit test runs on made-up time, so it has no ``timing`` marker
    (``tools/run_tests.sh -m unit`` runs no timing part).
    """
    wrong = []
    for item in items:
        tiers = {m.name for m in item.iter_markers() if m.name in TIERS}
        if len(tiers) != 1:
            wrong.append(f'{item.nodeid}: tiers {sorted(tiers) or "none"}')
        elif 'unit' in tiers and item.get_closest_marker('timing') is not None:
            wrong.append(f'{item.nodeid}: unit and timing (a unit test runs on made-up time)')
    return wrong


def timing_test_files(items, root: Path) -> list[str]:
    """Return the files (relative to ``root``, sorted) that hold a test marked ``timing``."""
    return sorted({str(Path(item.path).relative_to(root)) for item in items
                   if item.get_closest_marker('timing') is not None})


def write_timing_files(path: str, files: list[str]) -> None:
    """Write ``files`` to ``path``, one a line; whole or not at all (xdist workers race)."""
    partial = f'{path}.{os.getpid()}'
    with open(partial, 'w', encoding='utf-8') as f:
        f.write(''.join(f'{name}\n' for name in files))
    os.replace(partial, path)


def read_timing_files(path: str) -> set[str] | None:
    """Return the files :func:`write_timing_files` wrote (None: it wrote none, collect all)."""
    if not os.path.exists(path):
        return None
    with open(path, encoding='utf-8') as f:
        return {line.strip() for line in f if line.strip()}


def outside_timing_files(path: Path, root: Path, files: set[str] | None) -> bool:
    """Say whether the timing part can leave the test file ``path`` uncollected."""
    if files is None or not path.is_file():
        return False
    if not (path.name.startswith('test_') and path.suffix == '.py'):
        return False   # a conftest or a helper: collected as ever
    return str(path.relative_to(root)) not in files
