"""The suite's own tier check (test/support/tiers.py) on made-up collected items."""
from types import SimpleNamespace

import pytest
from support.tiers import (outside_timing_files, read_timing_files, tier_problems,
                           timing_test_files, write_timing_files)

pytestmark = pytest.mark.unit


class FakeItem:
    """What the check reads of a collected test: its id and its markers."""

    def __init__(self, nodeid, *markers):
        self.nodeid = nodeid
        self._markers = [SimpleNamespace(name=m) for m in markers]

    def iter_markers(self):
        return iter(self._markers)

    def get_closest_marker(self, name):
        return next((m for m in self._markers if m.name == name), None)


@pytest.mark.parametrize('markers', [('unit',), ('node', 'timing'), ('system', 'timing')])
def test_a_test_in_one_tier_passes(markers):
    assert tier_problems([FakeItem('t.py::a', *markers)]) == []


@pytest.mark.parametrize('markers, why', [
    ((), 'tiers none'),
    (('unit', 'system'), "tiers ['system', 'unit']"),
    (('unit', 'timing'), 'unit and timing'),
])
def test_a_test_in_no_tier_two_tiers_or_unit_and_timing_is_named(markers, why):
    problems = tier_problems([FakeItem('t.py::ok', 'unit'), FakeItem('t.py::bad', *markers)])
    assert len(problems) == 1
    assert problems[0].startswith('t.py::bad: ') and why in problems[0]


class FiledItem(FakeItem):
    """A collected test with the file it is in."""

    def __init__(self, path, nodeid, *markers):
        super().__init__(nodeid, *markers)
        self.path = path


def test_the_timing_part_collects_only_the_files_with_timing_tests(tmp_path):
    (tmp_path / 'a').mkdir()
    for name in ('a/test_fast.py', 'a/test_slow.py', 'a/helpers.py', 'a/conftest.py',
                 'test_other.py'):
        (tmp_path / name).write_text('')
    items = [FiledItem(tmp_path / 'a/test_fast.py', 'a/test_fast.py::t', 'unit'),
             FiledItem(tmp_path / 'a/test_slow.py', 'a/test_slow.py::t', 'system', 'timing'),
             FiledItem(tmp_path / 'a/test_slow.py', 'a/test_slow.py::u', 'system', 'timing'),
             FiledItem(tmp_path / 'test_other.py', 'test_other.py::t', 'node')]
    listing = str(tmp_path / 'timing_files')
    assert read_timing_files(listing) is None   # none written: the whole suite is collected
    write_timing_files(listing, timing_test_files(items, tmp_path))
    files = read_timing_files(listing)
    assert files == {'a/test_slow.py'}
    left_out = {name for name in ('a/test_fast.py', 'a/test_slow.py', 'a/helpers.py',
                                  'a/conftest.py', 'test_other.py', 'a')
                if outside_timing_files(tmp_path / name, tmp_path, files)}
    assert left_out == {'a/test_fast.py', 'test_other.py'}
    assert not outside_timing_files(tmp_path / 'a/test_fast.py', tmp_path, None)
