"""ParamSpec and ParameterSchema without a node: descriptors, per-value and whole checks."""
import math

from hypothesis import given
from hypothesis import strategies as st
from piezoworm_ros.ros.parameter_schema import (ParameterSchema, ParamSpec, READ_ONLY_CONSTRAINT,
                                                STARTUP_ONLY_CONSTRAINT)
import pytest

pytestmark = pytest.mark.unit


def rules(v):
    return '' if v['low'] < v['high'] else f'low ({v["low"]!r}) must be below high'


SCHEMA = ParameterSchema([
    ParamSpec('low', 0.0, 'low end, m', (-1.0, 1.0)),
    ParamSpec('high', 0.5, 'high end, m', (-1.0, 1.0)),
    ParamSpec('count', 3, 'a count', (1, 10)),
    ParamSpec('mode', 'sim', 'backend', startup_only=True),
    ParamSpec('names', ['x', 'y'], 'axis names', read_only=True),
    ParamSpec('mass', 0.5, 'a mass, kg', (1e-300, None)),         # open above
    ParamSpec('slope', -0.05, 'a slope, N/V', (None, -1e-300)),   # open below
    ParamSpec('cpu', -1, 'a CPU, -1 = any', (-1, None)),          # integer open above
    ParamSpec('gain', 1.0, 'a gain with no range'),
], rules)


@pytest.mark.parametrize('proposed, reason', [
    ({'low': math.nan}, 'low must be finite'),
    ({'gain': math.inf}, 'gain must be finite'),
    ({'low': 'a'}, 'low must be a number'),
    ({'low': True}, 'low must be a number'),
    ({'low': 2.0}, 'outside [-1.0, 1.0]'),
    ({'low': 0.6}, 'must be below high'),
    ({'count': 1.5}, 'count must be an integer'),
    ({'count': True}, 'count must be an integer'),
    ({'count': 11}, 'outside [1, 10]'),
    ({'mode': 'hw'}, "mode: read at startup only (running with 'sim')"),
    ({'mode': 3}, 'read at startup only'),
    ({'mass': 0.0}, 'mass = 0.0 is below its least value 1e-300'),
    ({'mass': -math.inf}, 'mass must be finite'),
    ({'slope': 0.0}, 'slope = 0.0 is above its greatest value -1e-300'),
    ({'cpu': -2}, 'cpu = -2 is below its least value -1'),
    ({'names': 'x'}, 'names must be a list'),
])
def test_bad_changes_are_refused_with_the_reason(proposed, reason):
    assert reason in SCHEMA.check(proposed, SCHEMA.defaults())


def test_the_first_bad_value_decides_and_the_rules_see_only_valid_values():
    seen = []
    schema = ParameterSchema([ParamSpec('a', 1.0, 'a', (0.0, 2.0)),
                              ParamSpec('b', 1.0, 'b', (0.0, 2.0))],
                             lambda v: seen.append(dict(v)) or '')
    assert 'b = 3.0' in schema.check({'a': 1.5, 'b': 3.0}, schema.defaults())
    assert seen == []
    assert schema.check({'a': 1.5}, {'b': 0.5}) == ''
    assert seen == [{'a': 1.5, 'b': 0.5}]


def test_good_change_and_a_change_that_is_only_valid_as_a_whole():
    assert SCHEMA.check({'low': 0.7, 'high': 0.9}, SCHEMA.defaults()) == ''
    assert SCHEMA.check({'low': 1}, {'high': 0.5}) != ''   # int taken as float, then ruled
    assert SCHEMA.check({'mode': 'hw'}, SCHEMA.defaults(), started=False) == ''
    assert SCHEMA.check({'mode': 'sim'}, SCHEMA.defaults()) == ''   # unchanged: no change
    assert SCHEMA.check({'use_sim_time': True}, SCHEMA.defaults()) == ''   # not ours


def test_merged_takes_defaults_then_current_then_the_change_with_ints_as_floats():
    merged = SCHEMA.merged({'low': 0, 'count': 4, 'use_sim_time': True}, {'high': 0.75})
    assert merged['low'] == 0.0 and type(merged['low']) is float
    assert merged['count'] == 4 and type(merged['count']) is int
    assert merged['high'] == 0.75 and merged['mass'] == 0.5 and merged['use_sim_time']
    assert merged['mode'] == 'sim'


@pytest.mark.parametrize('name, low, high', [
    ('low', -1.0, 1.0), ('mass', 1e-300, math.inf), ('slope', -math.inf, -1e-300)])
def test_float_ranges_in_the_descriptor_with_open_ends_infinite(name, low, high):
    d = SCHEMA.specs[name].descriptor()
    assert d.name == name and d.type == 3 and not d.integer_range
    r = d.floating_point_range[0]
    assert (r.from_value, r.to_value, r.step) == (low, high, 0.0)


@pytest.mark.parametrize('name, low, high', [('count', 1, 10), ('cpu', -1, 2**63 - 1)])
def test_integer_ranges_in_the_descriptor_with_an_open_end_at_int64(name, low, high):
    d = SCHEMA.specs[name].descriptor()
    assert d.type == 2 and not d.floating_point_range
    r = d.integer_range[0]
    assert (r.from_value, r.to_value, r.step) == (low, high, 1)


@pytest.mark.parametrize('name, ptype, read_only, constraint, suffix', [
    ('names', 9, True, READ_ONLY_CONSTRAINT, False),
    ('mode', 4, False, STARTUP_ONLY_CONSTRAINT, True),
    ('gain', 3, False, '', False),
])
def test_descriptors_say_read_only_or_startup_only(name, ptype, read_only, constraint, suffix):
    d = SCHEMA.specs[name].descriptor()
    assert d.type == ptype and d.read_only == read_only
    assert d.additional_constraints == constraint
    assert d.description.endswith('; startup only') == suffix
    assert not d.floating_point_range and not d.integer_range


def test_a_spec_list_with_a_name_twice_or_an_empty_range_is_refused():
    with pytest.raises(ValueError, match='listed twice'):
        ParameterSchema([ParamSpec('a', 1.0, 'a'), ParamSpec('a', 2.0, 'b')])
    with pytest.raises(ValueError, match='empty'):
        ParamSpec('a', 1.0, 'a', (2.0, 1.0))


@given(st.floats(allow_nan=True, allow_infinity=True))
def test_any_float_is_accepted_exactly_when_finite_and_in_range(x):
    ok = math.isfinite(x) and -1.0 <= x <= 1.0 and x < 0.5
    assert (SCHEMA.check({'low': x}, SCHEMA.defaults()) == '') == ok


@given(st.floats(allow_nan=True, allow_infinity=True))
def test_a_one_sided_range_accepts_exactly_the_finite_values_on_its_side(x):
    assert (SCHEMA.check({'mass': x}, {}) == '') == (math.isfinite(x) and x >= 1e-300)
    assert (SCHEMA.check({'slope': x}, {}) == '') == (math.isfinite(x) and x <= -1e-300)


@given(st.integers(min_value=-2**63, max_value=2**63 - 1))
def test_an_integer_range_open_above_accepts_every_int64_from_its_low_end(n):
    assert (SCHEMA.check({'cpu': n}, {}) == '') == (n >= -1)
    r = SCHEMA.specs['cpu'].descriptor().integer_range[0]
    assert (r.from_value <= n <= r.to_value) == (n >= -1)   # what ROS checks agrees


@given(low=st.one_of(st.none(), st.floats(-1e6, 1e6)),
       high=st.one_of(st.none(), st.floats(-1e6, 1e6)),
       x=st.floats(-2e6, 2e6))
def test_the_descriptor_range_and_the_check_agree(low, high, x):
    if low is not None and high is not None and low > high:
        low, high = high, low
    spec = ParamSpec('v', 0.0, 'v', (low, high))
    r = spec.descriptor().floating_point_range[0]
    assert (r.from_value <= x <= r.to_value) == (spec.check(x) == '')
