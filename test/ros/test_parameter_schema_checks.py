"""ROS descriptors of ParamSpecs without a node: type, description with unit, ranges, access."""
import math

from hypothesis import given
from hypothesis import strategies as st
from piezoworm_ros.core.parameters import ParamSpec
from piezoworm_ros.ros.parameter_schema import (descriptor, READ_ONLY_CONSTRAINT,
                                                STARTUP_ONLY_CONSTRAINT)
import pytest
from support.schemas import SCHEMA

pytestmark = pytest.mark.unit


@pytest.mark.parametrize('name, low, high', [
    ('low', -1.0, 1.0), ('mass', 1e-300, math.inf), ('slope', -math.inf, -1e-300)])
def test_float_ranges_in_the_descriptor_with_open_ends_infinite(name, low, high):
    d = descriptor(SCHEMA.specs[name])
    assert d.name == name and d.type == 3 and not d.integer_range
    r = d.floating_point_range[0]
    assert (r.from_value, r.to_value, r.step) == (low, high, 0.0)


@pytest.mark.parametrize('name, low, high', [('count', 1, 10), ('cpu', -1, 2**63 - 1)])
def test_integer_ranges_in_the_descriptor_with_an_open_end_at_int64(name, low, high):
    d = descriptor(SCHEMA.specs[name])
    assert d.type == 2 and not d.floating_point_range
    r = d.integer_range[0]
    assert (r.from_value, r.to_value, r.step) == (low, high, 1)


@pytest.mark.parametrize('name, ptype, read_only, constraint, suffix', [
    ('names', 9, True, READ_ONLY_CONSTRAINT, False),
    ('mode', 4, False, STARTUP_ONLY_CONSTRAINT, True),
    ('gain', 3, False, '', False),
])
def test_descriptors_say_read_only_or_startup_only(name, ptype, read_only, constraint, suffix):
    d = descriptor(SCHEMA.specs[name])
    assert d.type == ptype and d.read_only == read_only
    assert d.additional_constraints == constraint
    assert d.description.endswith('; startup only') == suffix
    assert not d.floating_point_range and not d.integer_range


def test_the_description_carries_the_unit_before_the_startup_only_mark():
    assert descriptor(SCHEMA.specs['mass']).description == 'a mass [kg]'
    assert descriptor(SCHEMA.specs['count']).description == 'a count'
    spec = ParamSpec('rate', 10.0, 'a rate', (1.0, 100.0), 'Hz', startup_only=True)
    assert descriptor(spec).description == 'a rate [Hz]; startup only'
    assert descriptor(ParamSpec('v', [0.5, 1.5], 'doubles')).type == 8


@given(st.integers(min_value=-2**63, max_value=2**63 - 1))
def test_an_integer_range_open_above_is_what_ros_checks_too(n):
    r = descriptor(SCHEMA.specs['cpu']).integer_range[0]
    assert (r.from_value <= n <= r.to_value) == (SCHEMA.check({'cpu': n}, {}) == '')


@given(low=st.one_of(st.none(), st.floats(-1e6, 1e6)),
       high=st.one_of(st.none(), st.floats(-1e6, 1e6)),
       x=st.floats(-2e6, 2e6))
def test_the_descriptor_range_and_the_check_agree(low, high, x):
    if low is not None and high is not None and low > high:
        low, high = high, low
    spec = ParamSpec('v', 0.0, 'v', (low, high))
    r = descriptor(spec).floating_point_range[0]
    assert (r.from_value <= x <= r.to_value) == (spec.check(x) == '')
