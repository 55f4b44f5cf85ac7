"""
A parameter schema on a real node: declaration, descriptors, whole-change refusals over ROS.

The checks themselves, without a node: test/core/test_parameters.py; the descriptors:
test_parameter_schema_checks.py.
"""

from piezoworm_ros.ros.context import RosOwner
from piezoworm_ros.ros.parameter_schema import declare, descriptor, node_values, startup_reason
import pytest
from rclpy.parameter import Parameter
from support.schemas import SCHEMA

pytestmark = pytest.mark.node


def test_declared_on_a_node_with_descriptors_and_refusal():
    with RosOwner() as ros:
        node = ros.create_node('schema_test')
        node.add_on_set_parameters_callback(lambda params: _callback(node, params))
        declare(node, SCHEMA)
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
        # one-sided ranges as ROS enforces them: open ends are infinite / int64
        assert not node.set_parameters([Parameter('mass', value=0.0)])[0].successful
        assert node.set_parameters([Parameter('mass', value=1e6)])[0].successful
        assert not node.set_parameters([Parameter('cpu', value=-2)])[0].successful
        assert node.set_parameters([Parameter('cpu', value=2**40)])[0].successful
        # a change refused by the rules leaves the valid part unchanged too
        res = node.set_parameters_atomically([Parameter('count', value=4),
                                              Parameter('low', value=1.0)])
        assert not res.successful and 'below high' in res.reason
        assert node.get_parameter('count').value == 3


def _callback(node, params):
    from rcl_interfaces.msg import SetParametersResult
    reason = SCHEMA.check({p.name: p.value for p in params}, node_values(node, SCHEMA))
    return SetParametersResult(successful=not reason, reason=reason)


def test_declare_leaves_a_parameter_declared_first_as_it_is():
    with RosOwner() as ros:
        node = ros.create_node('schema_first_test',
                               parameter_overrides=[Parameter('mode', value='hw')])
        spec = SCHEMA.specs['mode']
        node.declare_parameter(spec.name, spec.default, descriptor(spec))
        declare(node, SCHEMA)
        assert node.get_parameter('mode').value == 'hw'
        assert set(node_values(node, SCHEMA)) == set(SCHEMA.specs)


@pytest.mark.parametrize('overrides, reason', [
    ({'low': 0.7, 'high': 0.9}, ''),          # refused one at a time against high's default
    ({'low': 0.7}, 'must be below high'),
    ({'mode': 'hw'}, ''),                     # startup only: taken at startup
    ({'gain': float('nan')}, 'gain must be finite'),   # no range: only the check refuses it
])
def test_startup_reason_checks_the_declared_values_as_a_whole(overrides, reason):
    with RosOwner() as ros:
        node = ros.create_node('schema_startup_test', parameter_overrides=[
            Parameter(n, value=v) for n, v in overrides.items()])
        declare(node, SCHEMA)
        assert reason in startup_reason(node, SCHEMA) and bool(reason) == bool(
            startup_reason(node, SCHEMA))
