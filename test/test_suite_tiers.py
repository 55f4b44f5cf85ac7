"""The suite's own tier check (test/support/tiers.py) on made-up collected items."""
from types import SimpleNamespace

import pytest
from support.tiers import tier_problems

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
