"""ParamSpec and ParameterSchema (ROS-free): per-value and whole checks, no-limit convention."""
import math

from hypothesis import given
from hypothesis import strategies as st
from piezoworm_ros.core.backends.base import BackendParameter
from piezoworm_ros.core.parameters import (jerk_limit, LIVE, NO_LIMIT, ParameterSchema,
                                           ParamSpec, READ_ONLY, STARTUP_ONLY)
from piezoworm_ros.core.planning.planner import MoveLimits, plan_move
import pytest
from support.schemas import SCHEMA

pytestmark = pytest.mark.unit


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


def test_a_spec_list_with_a_name_twice_or_an_empty_range_is_refused():
    with pytest.raises(ValueError, match='listed twice'):
        ParameterSchema([ParamSpec('a', 1.0, 'a'), ParamSpec('a', 2.0, 'b')])
    with pytest.raises(ValueError, match='empty'):
        ParamSpec('a', 1.0, 'a', (2.0, 1.0))


@pytest.mark.parametrize('name, type_name, access, low, high', [
    ('low', 'double', LIVE, -1.0, 1.0), ('count', 'integer', LIVE, 1, 10),
    ('mode', 'string', STARTUP_ONLY, None, None), ('names', 'string[]', READ_ONLY, None, None),
    ('mass', 'double', LIVE, 1e-300, None), ('slope', 'double', LIVE, None, -1e-300),
])
def test_a_spec_tells_its_type_access_and_range_ends(name, type_name, access, low, high):
    spec = SCHEMA.specs[name]
    assert (spec.type_name, spec.access, spec.low, spec.high) == (type_name, access, low, high)


def test_replace_gives_a_plain_spec_and_a_backend_setting_is_a_spec():
    setting = BackendParameter(0.0, 'a force', -1.0, 1.0, live=True, unit='N')
    assert isinstance(setting, ParamSpec) and setting.live and setting.access == LIVE
    assert (setting.low, setting.high, setting.unit) == (-1.0, 1.0, 'N')
    named = setting.replace(name='sim.force')
    assert type(named) is ParamSpec and named.name == 'sim.force'
    assert (named.default, named.range, named.unit, named.startup_only) == (0.0, (-1.0, 1.0),
                                                                            'N', False)
    assert not BackendParameter(0, 'a seed').live
    assert BackendParameter(0, 'a seed').range is None


def test_no_jerk_limit_is_zero_at_the_interface_and_infinite_in_the_planner():
    assert NO_LIMIT == 0.0 and jerk_limit(NO_LIMIT) == math.inf and jerk_limit(5) == 5.0
    trapezoid = plan_move(0.0, 1e-3, MoveLimits(1e-3, 0.05, jerk_limit(0.0)))
    s_curve = plan_move(0.0, 1e-3, MoveLimits(1e-3, 0.05, jerk_limit(1.0)))
    assert trapezoid.duration < s_curve.duration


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
