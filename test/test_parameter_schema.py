"""ParameterSchema: declaration on a real node, whole-change checks with reasons."""
import math

import pytest
import rclpy
from hypothesis import given, strategies as st
from rclpy.context import Context
from rclpy.parameter import Parameter

from piezoworm_ros.parameter_schema import ParameterSchema, ParamSpec

pytestmark = pytest.mark.node


def rules(v):
    return '' if v['low'] < v['high'] else f'low ({v["low"]!r}) must be below high'


SCHEMA = ParameterSchema([
    ParamSpec('low', 0.0, 'low end, m', (-1.0, 1.0)),
    ParamSpec('high', 0.5, 'high end, m', (-1.0, 1.0)),
    ParamSpec('count', 3, 'a count', (1, 10)),
    ParamSpec('mode', 'sim', 'backend', startup_only=True),
    ParamSpec('names', ['x', 'y'], 'axis names', read_only=True),
], rules)


@pytest.mark.parametrize('proposed, reason', [
    ({'low': math.nan}, 'low must be finite'),
    ({'low': 'a'}, 'low must be a number'),
    ({'low': True}, 'low must be a number'),
    ({'low': 2.0}, 'outside [-1.0, 1.0]'),
    ({'low': 0.6}, 'must be below high'),
    ({'count': 1.5}, 'count must be an integer'),
    ({'count': 11}, 'outside [1, 10]'),
    ({'mode': 'hw'}, 'read at startup only'),
])
def test_bad_changes_are_refused_with_the_reason(proposed, reason):
    assert reason in SCHEMA.check(proposed, SCHEMA.defaults())


def test_good_change_and_a_change_that_is_only_valid_as_a_whole():
    assert SCHEMA.check({'low': 0.7, 'high': 0.9}, SCHEMA.defaults()) == ''
    assert SCHEMA.check({'low': 1}, {'high': 0.5}) != ''   # int taken as float, then ruled
    assert SCHEMA.check({'mode': 'hw'}, SCHEMA.defaults(), started=False) == ''


@given(st.floats(allow_nan=True, allow_infinity=True))
def test_any_float_is_accepted_exactly_when_finite_and_in_range(x):
    ok = math.isfinite(x) and -1.0 <= x <= 1.0 and x < 0.5
    assert (SCHEMA.check({'low': x}, SCHEMA.defaults()) == '') == ok


def test_declared_on_a_node_with_descriptors_and_refusal():
    context = Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node('schema_test', context=context)
        node.add_on_set_parameters_callback(lambda params: _callback(node, params))
        SCHEMA.declare(node)
        d = node.describe_parameter('low')
        assert d.floating_point_range[0].from_value == -1.0 and 'low end' in d.description
        assert node.describe_parameter('names').read_only
        assert 'startup only' in node.describe_parameter('mode').description
        res = node.set_parameters([Parameter('low', value=0.9)])[0]
        assert not res.successful and 'below high' in res.reason
        assert node.get_parameter('low').value == 0.0
        res = node.set_parameters_atomically([Parameter('high', value=1.0),
                                              Parameter('low', value=0.9)])
        assert res.successful and node.get_parameter('low').value == 0.9
        node.destroy_node()
    finally:
        context.try_shutdown()


def _callback(node, params):
    from rcl_interfaces.msg import SetParametersResult
    reason = SCHEMA.check({p.name: p.value for p in params}, SCHEMA.values(node))
    return SetParametersResult(successful=not reason, reason=reason)
